"""Does the camera head tell one camera from another? Two probes, numbers printed.

    python benchmarks/camera_probe.py --ckpt runs/tiny                 # a trained run
    python benchmarks/camera_probe.py --overfit --lr 1e-4,1e-3         # capacity / stability
    python benchmarks/camera_probe.py --stream --train head,all --steps 1500  # generalisation
    python benchmarks/camera_probe.py --ridge 1024                     # is the cue linear?
    python benchmarks/camera_probe.py --head-fit 1024 --batch 0 --variants official,linear
    python benchmarks/camera_probe.py --cnn flatten --batch 32 --set data.augment.crop_mode=none
    python benchmarks/camera_probe.py --goal                           # what the goal needs

`--ckpt`: on the config's held-out scenes, the correlation of predicted and GT log focal
length, their spreads (a head that predicts one camera for every image has spread ~0) and
the mean ARel_C against the best constant camera (evaluate.py's ARel_C0); then, over all
held-out views, the RMS log-f error in four GT-hFoV quartiles beside the best constant's
(does the read-out fail where the perspective cues fade, at narrow fields of view?).

`--overfit`: one fixed training batch (the config's pipeline, `--crop` mode), the camera loss
alone, Adam on every parameter from a fresh init, for each learning rate: the loss and the
spread of the predicted focal lengths every 50 steps. If the network can fit per-image cameras
the loss falls to the 0.01 floor (sqrt of the loss's 1e-4) and the spread matches the GT's.

`--stream`: the camera loss alone on the training stream (a fresh batch every step), Adam
from a fresh init on `--train` = `all` parameters or only the `head` (the decoder's camera
layer and the adapters that feed it; the encoder stays at its random init). Every
`--eval-every` steps: held-out corr(log f), ARel_C and ARel_C0. `--loss logf` fits the log
focal lengths directly (squared error of the head's raw outputs) instead of the ray loss.
A head on frozen random features that generalises while the whole network does not points at
the encoder's training, not at the cue. `--set model.decoder.camera_pos_scale=S` multiplies
the camera head's position/level-embedding input by S (0: the head sees the features alone).

`--ridge N`: ridge regression (lambda picked on a fifth of the training views) from the camera
head's inputs at init (the adapted level features and class tokens, flattened) on N augmented
training views to log f on 256 augmented views of the held-out scenes: how much of the cue a
linear read-out of the untrained features holds; then the same from the features' means over
tokens (what an attention pooling with uniform weights, as at init, passes on).

`--head-fit N`: the camera head's call arguments at init for N training views and 256 val
views, computed once; then only a head is trained on them (Adam, log-f squared error, full
batch with `--batch 0`): `official` (the model's CameraHead from its init), `linear` / `mlp`
(a read-out of the token means); a `-nopos` suffix zeroes the position/level embeddings.
Train and val corr show whether a head fits, memorises or generalises the frozen features.

`--cnn mean|flatten`: a plain strided CNN trained on the images alone (the training stream,
log-f loss), no UniDepth part: how much of the field of view the pixels give away at all.
`--cnn vit`: the config's ViT encoder from scratch with the flatten read-out instead.
`--goal`: no network. On the held-out GT cameras, the ARel_C of predictors whose log focal
length has correlation rho with the GT's (Gaussian noise, the best centre and shrinkage for
each rho, principal point at the best constant), against the best constant camera: how well
a head must read the field of view before ARel_C reaches a given fraction of ARel_C0.
`--scale` (with `--ckpt`): where each held-out image's metric scale goes wrong. With the GT
camera given (and again with the predicted one), the per-image log scale error (median of
log pred - log GT depth over the valid pixels), its spread, and how much of it the scene's
own hidden scale explains: the camera height (1.0-1.8 m indoors; replayed from the scene's
random stream) and, indoors, the room height. delta1 is printed as predicted, after
removing the part of each image's scale error that a linear fit on log camera height
explains, after a per-image median scale (the ceiling any scale correction can reach), and
with each image's scale error set to what the hidden height alone forces on a reader that
assumes the mean height ("h only": what the data allows these depth shapes).
`--set key=value` (repeatable) overrides the config, e.g. `data.augment.crop_mode=none`, or
`--set 'data.datasets.*.oblique_deg=(30,60)'` (every training dataset).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from unidepth_jax import UniDepthV1, geometry, losses  # noqa: E402
from unidepth_jax import metrics as M  # noqa: E402
from unidepth_jax.config import ModelConfig, load_experiment  # noqa: E402
from unidepth_jax.data import pipeline  # noqa: E402
from unidepth_jax.data.synthetic import SyntheticScenes  # noqa: E402
from unidepth_jax.models.unidepth import UniDepthNet  # noqa: E402


def probe_checkpoint(ckpt: str, config: object, limit: int) -> None:
    """Print per-dataset log-f correlation, spreads and ARel_C vs the constant camera."""
    model = UniDepthV1.from_pretrained(ckpt)
    print(f"{'dataset':20s} {'corr(log f)':>11s} {'std pred':>9s} {'std GT':>7s} "
          f"{'ARel_C':>7s} {'ARel_C0':>8s}")  # fmt: skip
    rows = []
    for name, src in pipeline.make_eval_sources(config.data).items():
        stats = _camera_stats([src], lambda rgb: model.infer(rgb)["intrinsics_pred"], limit)
        corr, sp, sg, arel, const = stats[:5]
        print(f"{name:20s} {corr:11.3f} {sp:9.4f} {sg:7.3f} {arel:7.4f} {const:8.4f}")
        rows.append(stats[5])
    _print_by_fov(*(np.concatenate(x) for x in zip(*rows, strict=True)))


def _print_by_fov(lg: np.ndarray, lp: np.ndarray, hfov: np.ndarray) -> None:
    """RMS log-f error of the predictions and of the best constant, by GT horizontal FoV: a
    perspective cue weakens as the view narrows, so where the read-out fails says which."""
    centre = lg.mean()  # the constant in log f with the least squared error
    print(f"\n{'GT hFoV (deg)':14s} {'views':>5s} {'RMS err log f':>13s} {'constant':>9s} "
          f"{'mean bias':>9s}")  # fmt: skip
    edges = np.quantile(hfov, np.linspace(0.0, 1.0, 5))
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (hfov >= lo) & (hfov <= hi)
        err, err0 = lp[m] - lg[m], centre - lg[m]
        print(f"{lo:5.0f} - {hi:5.0f}  {m.sum():5d} {np.sqrt(np.mean(err**2)):13.3f} "
              f"{np.sqrt(np.mean(err0**2)):9.3f} {err.mean():+9.3f}")  # fmt: skip


def _camera_stats(sources: list, predict, limit: int) -> tuple:
    """corr(log f), pred and GT log-f std, ARel_C and ARel_C0 of `predict(rgb) -> K` over
    the first `limit` images of each source, then the per-view (GT log f, predicted log f,
    GT hFoV in degrees) arrays."""
    gt_K, pred_K, hw = [], [], []
    for src in sources:
        for b in pipeline.eval_batches(src, batch_size=16, limit=min(limit, len(src))):
            gt_K.append(np.asarray(b["K"]))
            pred_K.append(np.asarray(predict(b["rgb"])))
            hw += [b["depth"].shape[1:3]] * len(b["K"])
    K, P = np.concatenate(gt_K), np.concatenate(pred_K)
    lg, lp = np.log(K[:, 0, 0]), np.log(P[:, 0, 0])
    corr = float(np.corrcoef(lg, lp)[0, 1]) if lp.std() > 0 else float("nan")
    arel = float(np.mean(M.camera_metrics(K, P)["ARel_C"]))
    const = float(np.mean(M.camera_metrics(K, M.best_constant_camera(K, hw))["ARel_C"]))
    hfov = np.degrees(2 * np.arctan(np.array([w for _, w in hw]) / (2 * K[:, 0, 0])))
    return corr, float(lp.std()), float(lg.std()), arel, const, (lg, lp, hfov)


def probe_scale(ckpt: str, config: object, limit: int) -> None:
    """Print, per held-out dataset, how far each image's metric scale is off and why."""
    model = UniDepthV1.from_pretrained(ckpt)
    print(f"{'dataset':17s} {'camera':6s} {'std s':>6s} {'corr(s,log h)':>13s} "
          f"{'R2 h':>5s} {'R2 h+room':>9s} {'+pitch':>6s} {'corr(s,log f)':>13s} "
          f"{'slope m':>7s} {'d1':>6s} {'d1 -h':>6s} {'d1 si':>6s} {'d1 h only':>9s}")  # fmt: skip
    for name, src in pipeline.make_eval_sources(config.data).items():
        if not isinstance(src, SyntheticScenes):
            sys.exit(f"--scale replays the built-in synthetic scenes; {name} is {src!r}")
        hidden = np.array([_hidden_scale(src, i) for i in range(min(limit, len(src)))])
        for camera in ("GT", "pred"):
            s, d1, d1_si, errs, lf, lm = _scale_errors(model, src, limit, camera == "GT")
            lh = np.log(hidden[:, 0])
            r2_h = _r2(s, lh[:, None])
            room = hidden[:, 1]
            both = np.stack([lh, np.log(room)], 1) if np.all(room > 0) else lh[:, None]
            r2_both = _r2(s, both)
            r2_pitch = _r2(s, np.column_stack([both, hidden[:, 2]]))
            # Remove the height-explained part of each image's scale, then re-score delta1.
            a = np.polyfit(lh, s, 1)
            fix = np.polyval(a, lh) - s.mean()
            d1_h = float(np.mean([np.mean(np.abs(e - f) < np.log(1.25)) for e, f in
                                  zip(errs, fix, strict=True)]))  # fmt: skip
            # The same depth shapes with only the error the hidden height forces on a reader
            # that assumes the mean height (log mean h - log h), every other scale exact.
            forced = lh.mean() - lh
            d1_forced = float(np.mean([np.mean(np.abs(e - si + f) < np.log(1.25)) for e, si, f in
                                       zip(errs, s, forced, strict=True)]))  # fmt: skip
            corr, corr_f = (float(np.corrcoef(s, v)[0, 1]) for v in (lh, lf))
            slope = np.polyfit(lm, s, 1)[0]
            print(f"{name:17s} {camera:6s} {s.std():6.3f} {corr:13.3f} {r2_h:5.2f} "
                  f"{r2_both:9.2f} {r2_pitch:6.2f} {corr_f:13.3f} "
                  f"{slope:+7.2f} {d1:6.3f} {d1_h:6.3f} {d1_si:6.3f} {d1_forced:9.3f}")  # fmt: skip


def _hidden_scale(src: object, index: int) -> tuple[float, float, float]:
    """(camera height, room height or 0, pitch in degrees, + looks down) of a synthetic
    view, replayed from its random stream exactly as `SyntheticScenes.__getitem__` draws
    them (no rendering)."""
    from unidepth_jax.data import synthetic as S

    rng = np.random.default_rng([S._STREAM, src.seed, S._SPLITS[src.split], index])
    kind = src.scene if src.scene != "mixed" else S.SCENES[int(rng.integers(2))]
    h, w = src.image_size
    S._random_intrinsics(rng, h, w, src.hfov_deg)
    build = S._build_room if kind == "indoor" else S._build_street
    scene, R, origin = build(rng, oblique_deg=src.oblique_deg)
    room = float(scene.room[1]) if scene.room is not None else 0.0
    return float(origin[1]), room, float(np.degrees(np.arcsin(-R[1, 2])))


def _scale_errors(model, src: object, limit: int, given: bool) -> tuple:
    """Per-image log scale errors (N,), mean delta1, mean median-scaled delta1, and each image's
    valid log errors (a list) and GT log focal lengths (N,), with the GT camera `given` or
    the predicted one."""
    s, d1, d1_si, errs, lf, lm = [], [], [], [], [], []
    for b in pipeline.eval_batches(src, batch_size=16, limit=min(limit, len(src))):
        out = model.infer(b["rgb"], b["K"] if given else None)
        lf += list(np.log(b["K"][:, 0, 0]))
        for pred, gt, m in zip(out["depth"], b["depth"], b["eval_mask"], strict=True):
            e = np.log(np.maximum(pred[m], 1e-6)) - np.log(gt[m])
            s.append(float(np.median(e)))
            d1.append(float(np.mean(np.abs(e) < np.log(1.25))))
            d1_si.append(float(np.mean(np.abs(e - s[-1]) < np.log(1.25))))
            errs.append(e)
            lm.append(float(np.median(np.log(gt[m]))))
    return np.array(s), float(np.mean(d1)), float(np.mean(d1_si)), errs, np.array(lf), np.array(lm)


def _r2(y: np.ndarray, x: np.ndarray) -> float:
    """Share of the variance of `y` a least-squares linear fit on the columns of `x` explains."""
    a = np.column_stack([x, np.ones(len(y))])
    res = y - a @ np.linalg.lstsq(a, y, rcond=None)[0]
    return float(1.0 - res.var() / y.var())


def _log_focal(K, hw: tuple[int, int]) -> jax.Array:
    """(N, 2) log(fx, fy) in the head's own units (focal / half the longer side)."""
    return jnp.log(jnp.stack([K[:, 0, 0], K[:, 1, 1]], -1) / (max(hw) / 2))


def overfit(config: object, lrs: list[float], steps: int, batch: int, crop: str) -> None:
    """Fit the camera loss on one fixed batch for each learning rate; print the trajectory."""
    config.data.augment.crop_mode = crop
    config.data.global_batch_size = batch // 2  # samples; two views each
    b = next(pipeline.make_train_iterator(config.data))
    x, K = jnp.asarray(b["image"]), jnp.asarray(b["K"])
    gt_rays, _ = geometry.generate_rays(K, x.shape[1:3])
    net = UniDepthNet(ModelConfig.from_dict(config.model))
    print(f"{len(x)} views, GT log-f std {float(jnp.log(K[:, 0, 0]).std()):.3f}")

    def loss_fn(p):
        out = net.apply({"params": p}, x)
        return losses.camera_loss(out["rays"], gt_rays).mean(), out["intrinsics"][:, 0, 0]

    for lr in lrs:
        params = net.init(jax.random.PRNGKey(0), x[:1])["params"]
        opt = optax.adam(lr)
        state = opt.init(params)

        step = _data_step(loss_fn, opt, has_aux=True)
        for i in range(steps + 1):
            params, state, (loss, f) = step(params, state)
            if i % 50 == 0:
                print(f"lr {lr:g} step {i:4d}: camera loss {float(loss):.4f}, "
                      f"pred log-f std {float(jnp.log(f).std()):.3f}")  # fmt: skip


def _held_out(infer, config: object, params: dict, limit: int) -> str:
    """corr(log f), ARel_C and ARel_C0 over the held-out scenes, as one line."""
    sources = list(pipeline.make_eval_sources(config.data).values())
    predict = lambda rgb: infer(params, jnp.asarray(rgb), None)["intrinsics_pred"]  # noqa: E731
    corr, sp, _, arel, const, _ = _camera_stats(sources, predict, limit)
    return (
        f"held-out corr(log f) {corr:6.3f}, pred std {sp:.3f}, "
        f"ARel_C {arel:.4f} (ARel_C0 {const:.4f})"
    )


def stream(
    config: object,
    lr: float,
    steps: int,
    train: list[str],
    every: int,
    limit: int,
    loss: str,
    adapter_scale: float = 1.0,
) -> None:
    """Fit the camera loss on the training stream; print held-out camera metrics."""
    for which in train:
        _stream_one(config, which, lr, steps, every, limit, loss, adapter_scale)


def _stream_one(
    config: object,
    which: str,
    lr: float,
    steps: int,
    every: int,
    limit: int,
    loss: str,
    adapter_scale: float = 1.0,
) -> None:
    from unidepth_jax.inference import build_infer_fn

    cfg = ModelConfig.from_dict(config.model)
    net = UniDepthNet(cfg)
    infer = build_infer_fn(cfg)  # built once: every held-out pass reuses its compile
    head = ("camera_layer", "camera_grid", "token_adapter", "input_adapter", "level_embed")
    it = pipeline.make_train_iterator(config.data)
    b = next(it)
    params = net.init(jax.random.PRNGKey(0), jnp.asarray(b["image"][:1]))["params"]
    if adapter_scale != 1.0:  # the level features' scale against the position embeddings
        dec = dict(params["pixel_decoder"])
        dec["input_adapter"] = jax.tree.map(lambda v: v * adapter_scale, dec["input_adapter"])
        params = dict(params, pixel_decoder=dec)

    def label(path, _):
        names = [str(getattr(k, "key", "")) for k in path]
        return "train" if which == "all" or any(n.startswith(head) for n in names) else "freeze"

    labels = jax.tree_util.tree_map_with_path(label, params)
    opt = optax.multi_transform({"train": optax.adam(lr), "freeze": optax.set_to_zero()}, labels)
    state = opt.init(params)

    def loss_fn(p, x, K):
        out = net.apply({"params": p}, x)
        if loss == "logf":  # the focal lengths' log directly, in the head's own units
            return jnp.mean((out["camera_raw"][:, :2] - _log_focal(K, x.shape[1:3])) ** 2)
        gt_rays, _ = geometry.generate_rays(K, x.shape[1:3])
        return losses.camera_loss(out["rays"], gt_rays).mean()

    step = _data_step(loss_fn, opt)
    run = []
    for i in range(steps + 1):
        if i % every == 0:
            tail = f", train loss {np.mean(run):.4f}" if run else ""
            line = _held_out(infer, config, params, limit)
            print(f"{which} lr {lr:g} step {i:5d}: {line}{tail}", flush=True)
            run = []
        if i == steps:
            break
        params, state, value = step(params, state, jnp.asarray(b["image"]), jnp.asarray(b["K"]))
        run.append(float(value))
        b = next(it)


def _views(config: object, split: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """`n` augmented training-pipeline views (network frame) of the train or val scenes."""
    import copy

    c = copy.deepcopy(config.data)
    if split == "val":
        c.datasets = [dict(e, num_samples=max(n, 64)) for e in c.eval_datasets]
        c.seed = c.seed + 1
    it = pipeline.make_train_iterator(c)
    xs, ks = [], []
    while sum(len(x) for x in xs) < n:
        b = next(it)
        xs.append(np.asarray(b["image"]))
        ks.append(np.asarray(b["K"]))
    return np.concatenate(xs)[:n], np.concatenate(ks)[:n]


def _net_and_views(config: object, n_train: int, n_val: int) -> tuple:
    """(ModelConfig, UniDepthNet, init params, train views, val views) for the probes that
    read the network's internals at init."""
    cfg = ModelConfig.from_dict(config.model)
    net = UniDepthNet(cfg)
    train, val = _views(config, "train", n_train), _views(config, "val", n_val)
    params = net.init(jax.random.PRNGKey(0), jnp.asarray(train[0][:1]))["params"]
    return cfg, net, params, train, val


def ridge(config: object, n_train: int, n_val: int, pooled: bool = False) -> None:
    """Ridge regression from the camera head's inputs at init to log f: is the cue there?"""
    cfg, net, params, (x_tr, k_tr), (x_va, k_va) = _net_and_views(config, n_train, n_val)

    @jax.jit
    def inputs(x):
        _, st = net.apply(
            {"params": params},
            x,
            capture_intermediates=lambda m, _: m.name in ("input_adapter", "token_adapter"),
            mutable=["intermediates"],
        )
        feats = jax.tree.leaves(st["intermediates"])
        if pooled:  # what attention with uniform weights sees: the mean over tokens
            return jnp.concatenate([f.mean(1) if f.ndim == 3 else f for f in feats], axis=1)
        return jnp.concatenate([f.reshape(len(x), -1) for f in feats], axis=1)

    def design(x):
        return np.concatenate(
            [np.asarray(inputs(jnp.asarray(x[i : i + 16]))) for i in range(0, len(x), 16)]
        )

    a_tr, a_va = design(x_tr), design(x_va)
    y_tr = np.asarray(_log_focal(k_tr, x_tr.shape[1:3]))[:, 0]
    y_va = np.asarray(_log_focal(k_va, x_va.shape[1:3]))[:, 0]
    mu, sd = a_tr.mean(0), a_tr.std(0) + 1e-6
    a_tr, a_va = (a_tr - mu) / sd, (a_va - mu) / sd
    # Lambda chosen on the last fifth of the training views, then refit on all of them.
    cut = len(a_tr) * 4 // 5

    def fit(a, y, lam):
        gram = a @ a.T + lam * np.eye(len(a))  # dual form: more features than views
        return a.T @ np.linalg.solve(gram, y - y.mean()), y.mean()

    def corr(a, y, w, b):
        return float(np.corrcoef(a @ w + b, y)[0, 1])

    lams = [10.0**e for e in range(0, 7)]
    scores = [corr(a_tr[cut:], y_tr[cut:], *fit(a_tr[:cut], y_tr[:cut], lam)) for lam in lams]
    lam = lams[int(np.argmax(scores))]
    w, b = fit(a_tr, y_tr, lam)
    print(
        f"ridge on the camera head's inputs at init, {'token means' if pooled else 'all tokens'} "
        f"({a_tr.shape[1]} features, "
        f"{len(a_tr)} train views, lambda {lam:g}): held-out corr(log f) "
        f"{corr(a_va, y_va, w, b):.3f} on {len(a_va)} views of the val scenes "
        f"(GT log-f std {y_va.std():.3f})"
    )


def _head_inputs(config: object, n_train: int, n_val: int) -> tuple:
    """The camera head's call arguments (features, tokens, pos) at init for augmented
    train and val views, with the views' target log focal lengths (head units)."""
    cfg, net, params, (x_tr, k_tr), (x_va, k_va) = _net_and_views(config, n_train, n_val)

    @jax.jit
    def inputs(x):
        seen = []

        def grab(next_fun, args, kwargs, context):
            if context.module.name == "camera_layer" and context.method_name == "__call__":
                seen.append(args)
            return next_fun(*args, **kwargs)

        with nn.intercept_methods(grab):
            net.apply({"params": params}, x)
        return seen[0]

    def collect(x):
        parts = [inputs(jnp.asarray(x[i : i + 16])) for i in range(0, len(x), 16)]
        return tuple(np.concatenate([np.asarray(p[j]) for p in parts]) for j in range(3))

    head_params = params["pixel_decoder"]["camera_layer"]
    return (
        collect(x_tr),
        np.asarray(_log_focal(k_tr, x_tr.shape[1:3])),
        collect(x_va),
        np.asarray(_log_focal(k_va, x_va.shape[1:3])),
        cfg,
        head_params,
    )


class _MeanReadout(nn.Module):
    """Variant heads on the token means of the head's inputs: `hidden` 0 = linear."""

    hidden: int = 0

    @nn.compact
    def __call__(self, features, tokens, pos):
        z = jnp.concatenate([features.mean(1), tokens.reshape(len(tokens), -1)], -1)
        if self.hidden:
            z = nn.gelu(nn.Dense(self.hidden)(nn.LayerNorm()(z)))
        return jnp.tile(nn.Dense(2)(z), (1, 2))


def head_fit(
    config: object, n_train: int, variants: list[str], lrs: list[float], steps: int, batch: int
) -> None:
    """Train camera-head variants alone on fixed, precomputed inputs; print train/val corr."""
    from unidepth_jax.models.camera_head import CameraHead

    (f_tr, t_tr, p_tr), y_tr, (f_va, t_va, p_va), y_va, cfg, init_head = _head_inputs(
        config, n_train, 256
    )
    dc = cfg.decoder
    print(
        f"{len(f_tr)} train / {len(f_va)} val views; features {f_tr.shape}, tokens {t_tr.shape};"
        f" GT log-f std train {y_tr[:, 0].std():.3f}, val {y_va[:, 0].std():.3f}"
    )
    for variant in variants:
        kind = variant.removesuffix("-nopos")
        if kind == "official":
            head = CameraHead(dc.hidden_dim, dc.num_heads, dc.expansion)
        elif kind in ("linear", "mlp"):
            head = _MeanReadout(0 if kind == "linear" else 256)
        else:
            raise ValueError(f"unknown head variant {variant!r}")
        for lr in lrs:
            if kind == "official":
                params = init_head
            else:
                probe_args = [jnp.asarray(a[:2]) for a in (f_tr, t_tr, p_tr)]
                params = head.init(jax.random.PRNGKey(0), *probe_args)["params"]
            pos_scale = 0.0 if variant.endswith("-nopos") else 1.0
            train, val = (f_tr, t_tr, p_tr * pos_scale, y_tr), (f_va, t_va, p_va * pos_scale, y_va)
            _fit_head(head, params, f"{variant} lr {lr:g}", lr, steps, batch, train, val)


def _fit_head(head, params, label: str, lr: float, steps: int, batch: int, train, val) -> None:
    """Adam on log-f squared error of `head` over (features, tokens, pos, y) arrays."""

    def predict(p, f, t, pos):
        return head.apply({"params": p}, f, t, pos)[:, :2]

    def loss_fn(p, f, t, pos, y):
        return jnp.mean((predict(p, f, t, pos) - y) ** 2)

    step = _data_step(loss_fn, optax.adam(lr))
    state = step.opt.init(params)
    pred = jax.jit(predict)

    def corr(p, f, t, pos, y):
        out = np.concatenate(
            [
                np.asarray(pred(p, *(a[i : i + 256] for a in (f, t, pos))))
                for i in range(0, len(f), 256)
            ]
        )
        return float(np.corrcoef(out[:, 0], y[:, 0])[0, 1]) if out[:, 0].std() else 0.0

    rng = np.random.default_rng(0)
    for i in range(steps + 1):
        if i % max(steps // 8, 1) == 0:
            print(
                f"{label:24s} step {i:5d}: train corr {corr(params, *train):6.3f}, "
                f"val corr {corr(params, *val):6.3f}",
                flush=True,
            )
        idx = rng.choice(len(train[0]), batch, replace=False) if batch else slice(None)
        params, state, _ = step(params, state, *(a[idx] for a in train))


class _PlainCnn(nn.Module):
    """A small strided CNN regressing (log fx, log fy): an image-only check of the cue.

    `flatten` reads the whole last feature map with an MLP (keeps where things are in the
    image, which vanishing-point geometry needs) instead of averaging it over positions."""

    flatten: bool = False

    @nn.compact
    def __call__(self, x):
        for width in (32, 64, 128, 128):
            x = nn.relu(nn.LayerNorm()(nn.Conv(width, (3, 3), strides=2)(x)))
        x = x.reshape(len(x), -1) if self.flatten else x.mean((1, 2))
        return nn.Dense(2)(nn.relu(nn.Dense(256)(x)) if self.flatten else x)


class _VitReadout(nn.Module):
    """The config's ViT encoder, its last block's patch tokens read by `_PlainCnn`'s flatten
    MLP: does the encoder, trained from scratch, find the cue that a CNN finds?"""

    cfg: object

    @nn.compact
    def __call__(self, x):
        from unidepth_jax.models.vit import DinoViT

        feats, _ = DinoViT(self.cfg.encoder, name="pixel_encoder")(x)
        x = feats[-1].reshape(len(x), -1)
        return nn.Dense(2)(nn.relu(nn.Dense(256)(x)))


def cnn(config: object, lr: float, steps: int, batch: int, every: int, kind: str = "mean") -> None:
    """Train a read-out (`kind`: mean / flatten `_PlainCnn`, or `vit`: `_VitReadout`) on the
    training stream's views, log-f squared error; held-out corr."""
    import copy

    c = copy.deepcopy(config)
    c.data.global_batch_size = max(batch // 2, 1)
    it = pipeline.make_train_iterator(c.data)
    x_va, k_va = _views(config, "val", 256)
    y_va = np.asarray(_log_focal(k_va, x_va.shape[1:3]))[:, 0]
    if kind == "vit":
        net = _VitReadout(ModelConfig.from_dict(config.model))
    elif kind in ("mean", "flatten"):
        net = _PlainCnn(kind == "flatten")
    else:
        raise ValueError(f"--cnn must be mean, flatten or vit, not {kind!r}")
    params = net.init(jax.random.PRNGKey(0), jnp.asarray(x_va[:1]))["params"]

    def loss_fn(p, x, K):
        return jnp.mean((net.apply({"params": p}, x) - _log_focal(K, x.shape[1:3])) ** 2)

    step = _data_step(loss_fn, optax.adam(lr))
    state = step.opt.init(params)

    pred = jax.jit(lambda p, x: net.apply({"params": p}, x)[:, 0])
    run = []
    for i in range(steps + 1):
        if i % every == 0:
            out = np.asarray(pred(params, jnp.asarray(x_va)))
            r = float(np.corrcoef(out, y_va)[0, 1]) if out.std() else 0.0
            tail = f", train loss {np.mean(run):.4f}" if run else ""
            print(f"cnn lr {lr:g} step {i:5d}: held-out corr(log f) {r:6.3f}{tail}", flush=True)
            run = []
        if i == steps:
            break
        b = next(it)
        params, state, value = step(params, state, jnp.asarray(b["image"]), jnp.asarray(b["K"]))
        run.append(float(value))


def _data_step(loss_fn, opt: optax.GradientTransformation, has_aux: bool = False):
    """A jitted (params, state, *batch) -> (params, state, value) step of `opt` on
    `loss_fn(params, *batch)` (value = (loss, aux) with `has_aux`); `step.opt` is `opt`."""

    @jax.jit
    def step(p, s, *batch):
        value, g = jax.value_and_grad(loss_fn, has_aux=has_aux)(p, *batch)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, value

    step.opt = opt
    return step


def _override(config: object, items: list[str]) -> None:
    """Apply `key.path=value` overrides (Python literals, else strings) to the config.

    A path part may be a list index or `*` (every item), e.g. `data.datasets.*.oblique_deg`.
    """
    import ast

    def assign(node, path: list[str], value) -> None:
        name, rest = path[0], path[1:]
        if isinstance(node, list | tuple):
            targets = node if name == "*" else [node[int(name)]]
            if not rest:
                raise ValueError(f"cannot replace list items with --set ({name!r})")
            for item in targets:
                assign(item, rest, value)
        elif rest:
            assign(node[name], rest, value)
        else:
            node[name] = value

    for item in items:
        key, _, text = item.partition("=")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        assign(config, key.split("."), value)


def goal(config: object, limit: int, draws: int = 200) -> None:
    """Print the ARel_C / ARel_C0 that a log-f predictor of correlation rho reaches."""
    K, hw = [], []
    for src in pipeline.make_eval_sources(config.data).values():
        for b in pipeline.eval_batches(src, batch_size=16, limit=min(limit, len(src))):
            K.append(np.asarray(b["K"], np.float64))
            hw += [b["depth"].shape[1:3]] * len(b["K"])
    K = np.concatenate(K)
    const = M.best_constant_camera(K, hw)
    arel0 = float(np.mean(M.camera_metrics(K, const)["ARel_C"]))
    size = np.asarray([max(s) for s in hw], np.float64)
    lf = np.log(K[:, 0, 0] / size)
    mu, sd = lf.mean(), lf.std()
    c0 = float(np.log(const[0, 0, 0] / size[0]))
    z = (lf - mu) / sd
    rng = np.random.default_rng(0)
    noise = rng.standard_normal((draws, len(K)))
    print(f"{len(K)} held-out views, GT log-f std {sd:.3f}, ARel_C0 {arel0:.4f}")
    print(f"{'rho':>5s} {'ARel_C':>7s} {'/ ARel_C0':>9s}")
    for rho in (0.0, 0.3, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0):
        best = np.inf
        # Centre between the constant's log f (ARel's optimum at rho 0) and the GT mean.
        grid = [(c, k) for c in np.linspace(c0, mu, 5) for k in np.linspace(0.0, 1.0, 21)]
        for centre, shrink in grid:
            # All noise draws at once: (draws * N) predicted cameras against the tiled GT.
            pred = np.tile(const, (draws, 1, 1))
            f = np.exp(centre + shrink * sd * (rho * z + np.sqrt(1 - rho**2) * noise)) * size
            pred[:, 0, 0] = pred[:, 1, 1] = f.reshape(-1)
            arel = M.camera_metrics(np.tile(K, (draws, 1, 1)), pred)["ARel_C"]
            best = min(best, float(np.mean(arel)))
        print(f"{rho:5.2f} {best:7.4f} {best / arel0:9.2f}")


def main() -> None:
    """Parse flags and run the chosen probe."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs/tiny.py"))
    ap.add_argument("--ckpt", default="", help="trained workdir or checkpoint to probe")
    ap.add_argument("--limit", type=int, default=64, help="held-out images per dataset")
    ap.add_argument("--overfit", action="store_true")
    ap.add_argument("--lr", default="1e-4,1e-3", help="comma-separated Adam learning rates")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=16, help="views in the fixed batch")
    ap.add_argument("--crop", default="none", help="data.augment.crop_mode of the batch")
    ap.add_argument("--stream", action="store_true")
    ap.add_argument("--train", default="head,all", help="--stream: head and/or all")
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--loss", default="rays", help="--stream: rays (official) or logf")
    ap.add_argument(
        "--adapter-scale", type=float, default=1.0, help="--stream: input_adapter init x this"
    )
    ap.add_argument("--ridge", type=int, default=0, help="train views for the ridge probe")
    ap.add_argument("--head-fit", type=int, default=0, help="train views for --head-fit")
    ap.add_argument("--cnn", default="", help="a read-out of the images alone: mean|flatten|vit")
    ap.add_argument("--variants", default="official,linear", help="--head-fit heads")
    ap.add_argument("--scale", action="store_true", help="with --ckpt: per-image scale errors")
    ap.add_argument("--goal", action="store_true", help="ARel_C reachable at each corr(log f)")
    ap.add_argument("--set", action="append", default=[], help="config override key=value")
    args = ap.parse_args()
    config = load_experiment(args.config)
    _override(config, args.set)
    if args.ckpt and args.scale:
        probe_scale(args.ckpt, config, args.limit)
    elif args.ckpt:
        probe_checkpoint(args.ckpt, config, args.limit)
    if args.overfit:
        overfit(config, [float(v) for v in args.lr.split(",")], args.steps, args.batch, args.crop)
    if args.stream:
        lr = float(args.lr.split(",")[0])
        train = args.train.split(",")
        stream(
            config,
            lr,
            args.steps,
            train,
            args.eval_every,
            args.limit,
            args.loss,
            args.adapter_scale,
        )
    if args.ridge:
        for pooled in (False, True):
            ridge(config, args.ridge, 256, pooled)
    if args.head_fit:
        lrs = [float(v) for v in args.lr.split(",")]
        head_fit(config, args.head_fit, args.variants.split(","), lrs, args.steps, args.batch)
    if args.cnn:
        lr = float(args.lr.split(",")[0])
        cnn(config, lr, args.steps, args.batch, args.eval_every, args.cnn)
    if args.goal:
        goal(config, args.limit)
    if not (
        args.ckpt
        or args.overfit
        or args.stream
        or args.ridge
        or args.head_fit
        or args.cnn
        or args.goal
    ):
        ap.error(
            "give --ckpt WORKDIR, --overfit, --stream, --ridge N, --head-fit N, --cnn KIND "
            "or --goal"
        )


if __name__ == "__main__":
    main()
