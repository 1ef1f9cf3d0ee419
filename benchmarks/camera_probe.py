"""Does the camera head tell one camera from another? Two probes, numbers printed.

    python benchmarks/camera_probe.py --ckpt runs/tiny                 # a trained run
    python benchmarks/camera_probe.py --overfit --lr 1e-4,1e-3         # capacity / stability

`--ckpt`: on the config's held-out scenes, the correlation of predicted and GT log focal
length, their spreads (a head that predicts one camera for every image has spread ~0) and
the mean ARel_C against the best constant camera (evaluate.py's ARel_C0).

`--overfit`: one fixed training batch (the config's pipeline, `--crop` mode), the camera loss
alone, Adam on every parameter from a fresh init, for each learning rate: the loss and the
spread of the predicted focal lengths every 50 steps. If the network can fit per-image cameras
the loss falls to the 0.01 floor (sqrt of the loss's 1e-4) and the spread matches the GT's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from unidepth_jax import UniDepthV1, geometry, losses  # noqa: E402
from unidepth_jax import metrics as M  # noqa: E402
from unidepth_jax.config import ModelConfig, load_experiment  # noqa: E402
from unidepth_jax.data import pipeline  # noqa: E402
from unidepth_jax.models.unidepth import UniDepthNet  # noqa: E402


def probe_checkpoint(ckpt: str, config: object, limit: int) -> None:
    """Print per-dataset log-f correlation, spreads and ARel_C vs the constant camera."""
    model = UniDepthV1.from_pretrained(ckpt)
    print(f"{'dataset':20s} {'corr(log f)':>11s} {'std pred':>9s} {'std GT':>7s} "
          f"{'ARel_C':>7s} {'ARel_C0':>8s}")  # fmt: skip
    for name, src in pipeline.make_eval_sources(config.data).items():
        gt_K, pred_K, hw = [], [], []
        for b in pipeline.eval_batches(src, batch_size=16, limit=min(limit, len(src))):
            gt_K.append(np.asarray(b["K"]))
            pred_K.append(np.asarray(model.infer(b["rgb"])["intrinsics_pred"]))
            hw += [b["depth"].shape[1:3]] * len(b["K"])
        K, P = np.concatenate(gt_K), np.concatenate(pred_K)
        lg, lp = np.log(K[:, 0, 0]), np.log(P[:, 0, 0])
        corr = float(np.corrcoef(lg, lp)[0, 1]) if lp.std() > 0 else float("nan")
        arel = float(np.mean(M.camera_metrics(K, P)["ARel_C"]))
        const = float(np.mean(M.camera_metrics(K, M.best_constant_camera(K, hw))["ARel_C"]))
        print(f"{name:20s} {corr:11.3f} {lp.std():9.4f} {lg.std():7.3f} {arel:7.4f} {const:8.4f}")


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

        step = _adam_step(loss_fn, opt)
        for i in range(steps + 1):
            params, state, loss, f = step(params, state)
            if i % 50 == 0:
                print(f"lr {lr:g} step {i:4d}: camera loss {float(loss):.4f}, "
                      f"pred log-f std {float(jnp.log(f).std()):.3f}")  # fmt: skip


def _adam_step(loss_fn, opt: optax.GradientTransformation):
    """A jitted (params, state) -> (params, state, loss, aux) step of `opt` on `loss_fn`."""

    @jax.jit
    def step(p, s):
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, loss, aux

    return step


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
    args = ap.parse_args()
    config = load_experiment(args.config)
    if args.ckpt:
        probe_checkpoint(args.ckpt, config, args.limit)
    if args.overfit:
        overfit(config, [float(v) for v in args.lr.split(",")], args.steps, args.batch, args.crop)
    if not (args.ckpt or args.overfit):
        ap.error("give --ckpt WORKDIR and/or --overfit")


if __name__ == "__main__":
    main()
