"""Training: optimiser recipe, train step semantics, sharding equivalence, kill -9 resume."""

import functools
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

from unidepth_jax import checkpoints, geometry, losses
from unidepth_jax.config import ModelConfig, load_experiment
from unidepth_jax.data import pipeline
from unidepth_jax.models.unidepth import UniDepthNet
from unidepth_jax.train import checkpoint as ckpt
from unidepth_jax.train import optim
from unidepth_jax.train.step import (
    BATCH_KEYS,
    combine_losses,
    init_state,
    loss_fn,
    micro_batch_size,
    step_settings,
    train_step,
)

ROOT = Path(__file__).parent.parent


def tiny_config():
    """configs/tiny.py, shortened for tests, with the official camera head: the tests train
    the official fixture weights (tests/fixtures/tiny_a), which have no grid head."""
    c = load_experiment(ROOT / "configs" / "tiny.py")
    c.model.decoder.camera_head = "attention"
    c.total_steps = 12
    c.eval_every = 0
    c.log_every = 1
    return c


@pytest.fixture(scope="module")
def setup(tiny_a):
    cfg, params = tiny_a
    c = tiny_config()
    batches = []
    it = pipeline.make_train_iterator(c.data)
    for _ in range(3):
        b = next(it)
        batches.append({k: b[k] for k in BATCH_KEYS})
    tc = step_settings(c)
    # Clipped SGD: parameter changes are linear in the (clipped) gradients, so the
    # accumulation test can compare them tightly; the AdamW recipe is tested separately
    # (test_weight_decay_and_frozen) and end to end by the train.py runs below.
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.sgd(0.05))
    step = jax.jit(functools.partial(train_step, cfg=cfg, tx=tx, train_config=tc))
    return cfg, params, c, batches, tx, tc, step


def test_param_groups(tiny_a):
    _, params = tiny_a
    flat = traverse_util.flatten_dict(optim.param_labels(params))
    get = lambda *p: flat[p]  # noqa: E731
    assert get("pixel_encoder", "patch_embed", "proj", "kernel") == "frozen"
    assert get("pixel_encoder", "patch_embed", "proj", "bias") == "frozen"
    assert get("pixel_encoder", "cls_token") == "enc_no_decay"
    assert get("pixel_encoder", "pos_embed") == "enc_no_decay"
    assert get("pixel_encoder", "blocks_0", "attn", "qkv", "kernel") == "enc_decay"
    assert get("pixel_encoder", "blocks_0", "ls1", "gamma") == "enc_no_decay"
    assert get("pixel_encoder", "blocks_0", "norm1", "scale") == "enc_no_decay"
    assert get("pixel_decoder", "camera_layer", "latents_pos") == "dec_no_decay"
    assert get("pixel_decoder", "level_embeds") == "dec_no_decay"
    assert get("pixel_decoder", "depth_layer", "up8", "up_2", "kernel") == "dec_decay"
    assert get("pixel_decoder", "depth_layer", "up8", "convs_0", "gamma") == "dec_no_decay"


def test_schedules():
    o = dict(
        schedule="official",
        warmup_fraction=0.25,
        warmup_factor=1.0,
        lr_final=1e-6,
        paper_final_factor=0.1,
        b1=0.9,
    )
    s = optim.lr_schedule(1e-4, o, 300_000)
    assert float(s(0)) == pytest.approx(1e-4) and float(s(74_999)) == pytest.approx(1e-4)
    assert float(s(300_000)) == pytest.approx(1e-6)
    assert float(s(187_500)) == pytest.approx(1e-6 + 0.5 * (1e-4 - 1e-6), rel=1e-4)
    p = optim.lr_schedule(1e-4, o | {"schedule": "paper", "warmup_fraction": 0.3}, 1000)
    assert float(p(299)) == pytest.approx(1e-4) and float(p(1000)) == pytest.approx(1e-5)
    b1 = optim.b1_schedule(o, 300_000)
    assert float(b1(0)) == pytest.approx(0.95) and float(b1(74_999)) == pytest.approx(0.85)
    assert float(b1(300_000)) == pytest.approx(0.95)
    # The official variant lags one update: update 0 uses AdamW's beta1, update 1 entry 0.
    hp = optim.hyperparams(o | {"weight_decay": 0.1, "lr": 1e-4, "lr_encoder": 1e-5}, 300_000, True)
    assert [round(float(hp.b1(c)), 6) for c in (0, 1, 75_000)] == [0.9, 0.95, 0.85]
    assert [float(hp.weight_decay["enc_no_decay"](c)) for c in (0, 1)] == [0.0, pytest.approx(0.1)]
    assert float(hp.weight_decay["dec_no_decay"](5)) == 0.0
    tb = optim.hyperparams(
        o | {"variant": "textbook", "weight_decay": 0.1, "lr": 1e-4, "lr_encoder": 1e-5},
        300_000,
        True,
    )
    assert float(tb.b1(1000)) == pytest.approx(0.9)
    assert float(tb.weight_decay["enc_no_decay"](1000)) == 0.0
    with pytest.raises(ValueError, match="optimizer.variant"):
        optim.hyperparams(o | {"variant": "paperish", "weight_decay": 0.1}, 10, True)


def test_weight_decay_and_frozen(tiny_a):
    """Zero gradients: decayed params shrink by lr*wd, no-decay and frozen params stay."""
    _, params = tiny_a
    o = dict(tiny_config().optimizer)
    tx = optim.make_optimizer(o, params, 100)
    update = jax.jit(tx.update)
    zeros = jax.tree.map(jnp.zeros_like, params)
    upd, _ = update(zeros, tx.init(params), params)
    new = traverse_util.flatten_dict(optax.apply_updates(params, upd))
    old = traverse_util.flatten_dict(params)
    labels = traverse_util.flatten_dict(optim.param_labels(params))
    for k, lab in labels.items():
        if lab.endswith("no_decay") or lab == "frozen":
            np.testing.assert_array_equal(new[k], old[k], err_msg=str(k))
        else:
            lr = o["lr_encoder"] if lab.startswith("enc") else o["lr"]
            np.testing.assert_allclose(new[k], old[k] * (1 - lr * o["weight_decay"]), rtol=1e-6)
    # Frozen params ignore their (nonzero) gradient as well.
    ones = jax.tree.map(jnp.ones_like, params)
    upd, _ = update(ones, tx.init(params), params)
    pe = upd["pixel_encoder"]["patch_embed"]["proj"]
    assert not np.any(pe["kernel"]) and not np.any(pe["bias"])


def test_train_step_learns_and_guards(setup):
    cfg, params, c, batches, tx, tc, step = setup
    state = init_state(params, tx, jax.random.PRNGKey(0))
    losses, after = [], []
    for _ in range(3):
        state, m = step(state, batches[0])
        losses.append(float(m["loss"]))
        after.append(jax.device_get(state.params))
        assert m["finite"] == 1.0
    assert losses[-1] < losses[0], losses  # same batch thrice: the loss must go down
    assert int(state.step) == 3 and int(state.bad_total) == 0
    # EMA (every 10 steps from step 0, a copy during warm-up): still the params after step 1.
    assert int(state.ema_updates) == 1
    ema, live = jax.device_get(state.ema_params), after[-1]
    for e, p1 in zip(jax.tree.leaves(ema), jax.tree.leaves(after[0])):
        np.testing.assert_array_equal(e, p1)
    assert any(np.any(e != p) for e, p in zip(jax.tree.leaves(ema), jax.tree.leaves(live)))
    # A non-finite batch skips the update and is counted.
    bad = dict(batches[1])
    bad["image"] = bad["image"].copy()
    bad["image"][0, 0, 0, 0] = np.nan
    before = jax.device_get(state.params)
    state2, m = step(state, bad)
    assert m["finite"] == 0.0
    assert int(state2.bad_streak) == 1 and int(state2.bad_total) == 1 and int(state2.step) == 4
    for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(jax.device_get(state2.params))):
        np.testing.assert_array_equal(a, b)
    state3, _ = step(state2, batches[1])
    assert int(state3.bad_streak) == 0 and int(state3.bad_total) == 1


def test_bf16_train_step_within_band_of_float32(setup):
    """The recipe default compute_dtype="bfloat16" (bf16 matmul operands, float32 params and
    losses): one train step's loss, gradient norm and update stay within a band of float32
    (measured: 1.9e-3, 1.8e-3 and 1.4e-2 relative), and really differ from it."""
    cfg, params, c, batches, tx, tc, step32 = setup
    step16 = jax.jit(
        functools.partial(
            train_step, cfg=cfg, tx=tx, train_config=tc | {"compute_dtype": "bfloat16"}
        )
    )
    out = {}
    for name, fn in (("float32", step32), ("bfloat16", step16)):
        new, m = fn(init_state(params, tx, jax.random.PRNGKey(0)), batches[0])
        delta = jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), new.params, params)
        out[name] = (float(m["loss"]), float(m["grad_norm"]), delta)
    (l32, g32, d32), (l16, g16, d16) = out["float32"], out["bfloat16"]
    flat = lambda t: np.concatenate([x.ravel() for x in jax.tree.leaves(t)])  # noqa: E731
    loss_rel, gnorm_rel = abs(l16 - l32) / l32, abs(g16 - g32) / g32
    upd_rel = float(np.linalg.norm(flat(d16) - flat(d32)) / np.linalg.norm(flat(d32)))
    print(
        f"\nbf16 vs float32 step: loss {loss_rel:.1e}, grad norm {gnorm_rel:.1e}, "
        f"update {upd_rel:.1e} (relative)"
    )
    assert 1e-6 < loss_rel < 1e-2  # bf16 is really in use, and close
    assert gnorm_rel < 1e-2
    assert upd_rel < 5e-2


def test_given_camera_oracle_conditions_depth_on_gt_rays(setup):
    """loss.depth_camera="gt" (the ablation's oracle) feeds the GT rays to the depth module;
    the camera loss still scores the head's own prediction; a bad value names the knob."""
    cfg, params, _, batches, _, tc, _ = setup
    b = {k: jnp.asarray(v) for k, v in batches[0].items()}
    lc = tc["loss"]
    assert lc["depth_camera"] == "predicted"  # the official training by default
    _, pred = loss_fn(params, b, cfg, lc)
    _, oracle = loss_fn(params, b, cfg, lc | {"depth_camera": "gt"})
    gt_rays, _ = geometry.generate_rays(b["K"], b["image"].shape[1:3])
    out = UniDepthNet(cfg).apply({"params": params}, b["image"], gt_rays)
    _, want = combine_losses(out, b, lc, cfg.feature_stride)
    for k in ("depth", "camera", "invariance"):
        assert float(oracle[k]) == pytest.approx(float(want[k]), rel=1e-6), k
    assert float(oracle["depth"]) != pytest.approx(float(pred["depth"]), rel=1e-3)
    # The camera term is the head's prediction against GT either way.
    assert float(oracle["camera"]) == pytest.approx(float(pred["camera"]), rel=1e-6)
    with pytest.raises(ValueError, match="loss.depth_camera"):
        loss_fn(params, b, cfg, lc | {"depth_camera": "known"})


def test_loss_config_switches(setup):
    """loss.official=True trains on the official broadcast forms; loss.invariance_stride=14
    is the official hard-coded stride (wrong for ConvNeXt's 16, which is the default)."""
    _, _, _, batches, _, tc, _ = setup
    b = {k: jnp.asarray(v) for k, v in batches[0].items()}
    # Move view 1's principal point by 30 px (2 cells at stride 14, 1 at 16).
    b["K"] = b["K"].at[1::2, 0, 2].add(30.0)
    n, h, w = b["depth"].shape
    rng = np.random.default_rng(0)
    rays = rng.normal(size=(n, h, w, 3)).astype(np.float32)
    out = {
        "depth": b["depth"] * rng.uniform(0.5, 2.0, (n, 1, 1)).astype(np.float32) + 0.5,
        "rays": jnp.asarray(rays / np.linalg.norm(rays, axis=-1, keepdims=True)),
        "depth_features": jnp.asarray(rng.normal(size=(n, h // 14, w // 14, 8)), jnp.float32),
    }
    lc = tc["loss"]
    _, ours = combine_losses(out, b, lc, 16)
    _, official = combine_losses(out, b, lc | {"official": True}, 16)
    _, stride14 = combine_losses(out, b, lc | {"invariance_stride": 14}, 16)
    gt_rays, _ = geometry.generate_rays(b["K"], (h, w))
    args = (out["depth"], b["depth"], b["depth_mask"], b["si"])
    inv = (out["depth_features"], b["K"], b["depth_mask"], b["flip"])
    want = {
        "depth": losses.silog_loss(*args, official=True).mean(),
        "camera": losses.camera_loss(out["rays"], gt_rays, official=True).mean(),
        "invariance": losses.invariance_loss(*inv, downsample=16.0, official=True).mean(),
    }
    for k, v in want.items():
        assert float(official[k]) == pytest.approx(float(v), rel=1e-6), k
        assert float(ours[k]) != pytest.approx(float(v), rel=1e-4), k  # the forms differ
    inv14 = losses.invariance_loss(*inv, downsample=14.0).mean()
    assert float(stride14["invariance"]) == pytest.approx(float(inv14), rel=1e-6)
    assert float(ours["invariance"]) != pytest.approx(float(inv14), rel=1e-4)


def test_gradient_accumulation_matches_full_batch(setup):
    """2 micro-batches of 2 samples == 1 batch of 4 (the losses are per-sample means)."""
    cfg, params, c, batches, tx, tc, full_fn = setup
    acc = jax.jit(
        functools.partial(train_step, cfg=cfg, tx=tx, train_config=tc | {"grad_accum_steps": 2})
    )
    full, mf = full_fn(init_state(params, tx, jax.random.PRNGKey(0)), batches[0])
    two, ma = acc(init_state(params, tx, jax.random.PRNGKey(0)), batches[0])
    assert float(ma["loss"]) == pytest.approx(float(mf["loss"]), rel=1e-5)
    assert float(ma["grad_norm"]) == pytest.approx(float(mf["grad_norm"]), rel=1e-4)
    for a, b in zip(jax.tree.leaves(full.params), jax.tree.leaves(two.params)):
        np.testing.assert_allclose(a, b, atol=1e-7, rtol=1e-5)


def test_micro_batches_that_split_view_pairs_are_refused(setup):
    """A micro-batch must hold whole samples and split over the devices; else a named error."""
    cfg, params, c, batches, tx, tc, _ = setup
    assert micro_batch_size(16, 2, n_devices=8) == 8
    assert micro_batch_size(3, 3, views_per_sample=1) == 1  # no invariance loss: any size
    with pytest.raises(ValueError, match="not whole samples of 2 views.*grad_accum_steps"):
        micro_batch_size(8, 8)
    with pytest.raises(ValueError, match="does not split over 8 devices"):
        micro_batch_size(8, 2, n_devices=8)
    # The step itself refuses at trace time, before XLA sees a shape that splits the pairs.
    n = batches[0]["image"].shape[0]
    odd = functools.partial(train_step, cfg=cfg, tx=tx, train_config=tc | {"grad_accum_steps": n})
    with pytest.raises(ValueError, match="micro-batches of 1 images.*--config.grad_accum_steps"):
        jax.eval_shape(odd, init_state(params, tx, jax.random.PRNGKey(0)), batches[0])


SHARDED_SCRIPT = textwrap.dedent(
    """
    import os, sys, functools, json
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8 " + os.environ.get(
        "XLA_FLAGS", "")
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    from test_train import tiny_config
    import optax
    from unidepth_jax import checkpoints
    from unidepth_jax.data import pipeline
    from unidepth_jax.train import sharding
    from unidepth_jax.train.step import BATCH_KEYS, init_state, step_settings, train_step

    assert jax.device_count() == 8
    cfg, params, _ = checkpoints.load_official(sys.argv[2])
    c = tiny_config()
    tc = step_settings(c)
    # Clipped SGD: parameter changes are linear in the gradients, so summation-order noise
    # in the sharded reductions stays at float32 rounding (Adam would amplify it).
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.sgd(0.05))
    it = pipeline.make_train_iterator(c.data)
    batches = [{k: v for k, v in next(it).items() if k in BATCH_KEYS} for _ in range(3)]
    result = {}
    init = [np.asarray(x) for x in jax.tree.leaves(params)]
    np.savez(os.path.join(sys.argv[3], "init.npz"), *init)
    for name, devs, shape in (("single", jax.devices()[:1], dict(data=1, fsdp=1)),
                              ("mesh2x4", jax.devices(), dict(data=2, fsdp=4))):
        mesh = sharding.make_mesh(shape, devs)
        state = init_state(params, tx, jax.random.PRNGKey(0))
        shards = sharding.tree_shardings(state, mesh, min_size=1024)
        state = jax.device_put(state, shards)
        n_sharded = sum(1 for s in jax.tree.leaves(shards) if "fsdp" in str(s.spec))
        fn = jax.jit(functools.partial(train_step, cfg=cfg, tx=tx, train_config=tc),
                     in_shardings=(shards, sharding.batch_sharding(mesh)),
                     out_shardings=(shards, sharding.replicated(mesh)), donate_argnums=(0,))
        losses = []
        for b in batches:
            state, m = fn(state, sharding.global_batch(b, mesh))
            losses.append(float(m["loss"]))
        leaves = [np.asarray(x) for x in jax.tree.leaves(jax.device_get(state.params))]
        np.savez(os.path.join(sys.argv[3], name + ".npz"), *leaves)
        result[name] = dict(n_sharded=n_sharded, losses=losses)
    print(json.dumps(result))
    """
)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """Environment for train.py subprocesses; they share one persistent compilation cache."""
    e = dict(os.environ)
    e["PYTHONPATH"] = f"{ROOT}{os.pathsep}{e.get('PYTHONPATH', '')}"
    e["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("jax_cache"))
    e["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    return e


def test_sharded_mesh_matches_single_device(tmp_path, env):
    """3 steps on a 2x4 data x fsdp mesh of 8 CPU devices == the same steps on 1 device."""
    script = tmp_path / "sharded.py"
    script.write_text(SHARDED_SCRIPT)
    fixture = ROOT / "tests" / "fixtures" / "tiny_a"
    out = subprocess.run(
        [sys.executable, str(script), str(ROOT / "tests"), str(fixture), str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert info["mesh2x4"]["n_sharded"] > 20  # FSDP really shards the big kernels
    a, b = np.load(tmp_path / "single.npz"), np.load(tmp_path / "mesh2x4.npz")
    p0 = np.load(tmp_path / "init.npz")
    diff = max(float(np.abs(a[k] - b[k]).max()) for k in a)
    moved = max(float(np.abs(a[k] - p0[k]).max()) for k in a)
    loss_rel = max(
        abs(x - y) / abs(x) for x, y in zip(info["single"]["losses"], info["mesh2x4"]["losses"])
    )
    print(
        f"\n2x4 mesh vs 1 device, 3 clipped-SGD steps: max |dparam| {diff:.1e} (params "
        f"moved up to {moved:.1e}), max loss rel diff {loss_rel:.1e}"
    )
    # Sharded reductions change the float32 summation order: ~1e-7 relative in the
    # gradients, which SGD passes on without amplifying.
    assert moved > 1e-3  # the steps really trained
    assert loss_rel < 1e-5
    assert diff < 1e-6


def _train_cmd(workdir, steps=16, extra=(), log_every=1, checkpoint_every=4):
    return [
        sys.executable,
        str(ROOT / "train.py"),
        f"--config={ROOT / 'configs' / 'tiny.py'}",
        f"--workdir={workdir}",
        f"--config.total_steps={steps}",
        "--config.eval_every=0",
        f"--config.log_every={log_every}",
        f"--config.checkpoint_every={checkpoint_every}",
        *extra,
    ]


def _complete_checkpoints(workdir):
    d = workdir / "checkpoints"
    return sorted(int(x.name) for x in d.iterdir() if x.name.isdigit()) if d.exists() else []


def test_kill9_resume_is_bitwise(tmp_path, env):
    # Synchronous saves, so a checkpoint is surely complete before the kill in this short run;
    # Orbax writes sync and async saves alike (a tmp dir, renamed when complete).
    sync = ["--config.async_checkpoints=False"]
    ref = tmp_path / "ref"
    r = subprocess.run(
        _train_cmd(ref, 16, sync), env=env, capture_output=True, text=True, timeout=900
    )
    assert r.returncode == 0, r.stderr[-3000:]
    killed = tmp_path / "killed"
    kill_at = random.Random(os.getpid()).randint(5, 14)
    p = subprocess.Popen(
        _train_cmd(killed, 16, sync), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    log_file = killed / "metrics.jsonl"
    deadline = time.time() + 600
    while time.time() < deadline and p.poll() is None:
        logged = len(log_file.read_text().splitlines()) if log_file.exists() else 0
        if logged >= kill_at and _complete_checkpoints(killed):
            break
        time.sleep(0.02)
    assert p.poll() is None, "the run finished before it could be killed"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    done = _complete_checkpoints(killed)
    assert done and max(done) < 16, done
    r = subprocess.run(
        _train_cmd(killed, 16, sync), env=env, capture_output=True, text=True, timeout=900
    )
    assert r.returncode == 0, r.stderr[-3000:]
    _, pa = checkpoints.load_workdir(ref, ema=False)
    _, pb = checkpoints.load_workdir(killed, ema=False)
    print(f"\nkilled after {kill_at} logged steps (checkpoints then: {sorted(done)})")
    for a, b in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The resumed run continued the step count instead of starting over.
    steps = [json.loads(x)["step"] for x in log_file.read_text().splitlines()]
    assert steps[-1] == 16 and len(steps) < 16 + kill_at


def test_sigterm_checkpoints_and_exits(tmp_path, env):
    wd = tmp_path / "term"
    p = subprocess.Popen(
        _train_cmd(wd, steps=1000),
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    log_file = wd / "metrics.jsonl"
    deadline = time.time() + 600
    while time.time() < deadline and not (
        log_file.exists() and len(log_file.read_text().splitlines()) >= 2
    ):
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err[-2000:]
    done = _complete_checkpoints(wd)
    last = json.loads(log_file.read_text().splitlines()[-1])["step"]
    assert done[-1] == last, (done, last)  # checkpointed exactly where it stopped
    assert "preempted" in err


def test_from_pretrained_workdir_returns_ema_params(tmp_path, tiny_a):
    """A training workdir loads as its EMA params (ema=False: the raw ones)."""
    from unidepth_jax.inference import UniDepthV1

    _, params = tiny_a
    c = tiny_config()
    ckpt.write_config(tmp_path, c)
    tx = optim.make_optimizer(c.optimizer, params, c.total_steps)
    state = init_state(params, tx, jax.random.PRNGKey(0))
    state = state.replace(ema_params=jax.tree.map(lambda p: p + 1.0, params))
    mgr = ckpt.make_manager(tmp_path, keep=1, async_save=False)
    ckpt.save(mgr, 5, state, None, force=True)
    mgr.close()
    ema = UniDepthV1.from_pretrained(tmp_path).params
    raw = UniDepthV1.from_pretrained(tmp_path, ema=False).params
    for e, r, p in zip(jax.tree.leaves(ema), jax.tree.leaves(raw), jax.tree.leaves(params)):
        np.testing.assert_array_equal(np.asarray(e), np.asarray(p) + 1.0)
        np.testing.assert_array_equal(np.asarray(r), np.asarray(p))


def test_nonfinite_streak_stops_between_log_steps(tmp_path, env, tiny_a):
    """Every step is guarded, not only logging steps: from a NaN-poisoned init every update
    is skipped, and the run stops after max_nonfinite_streak (3) steps with a checkpoint,
    long before the first log step (100)."""
    from safetensors.numpy import load_file, save_file

    init = tmp_path / "poisoned"
    init.mkdir()
    fixture = ROOT / "tests" / "fixtures" / "tiny_a"
    (init / "config.json").write_text((fixture / "config.json").read_text())
    sd = load_file(fixture / "model.safetensors")
    sd["pixel_decoder.level_embeds"] = np.full_like(sd["pixel_decoder.level_embeds"], np.nan)
    save_file(sd, init / "model.safetensors")
    wd = tmp_path / "run"
    extra = [
        f"--config.init={init}",
        "--config.max_nonfinite_streak=3",
        "--config.model.decoder.camera_head=attention",  # the fixture's official head
    ]
    cmd = _train_cmd(wd, steps=16, extra=extra, log_every=100, checkpoint_every=1000)
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode != 0
    assert "TrainingError" in r.stderr and "3 consecutive steps" in r.stderr, r.stderr[-3000:]
    done = _complete_checkpoints(wd)
    # Streak 3 after step 3, read one step late: the checkpoint is at step 4 (never 16).
    assert done == [4], done
    _, p = checkpoints.load_workdir(wd, ema=False)
    assert np.isnan(np.asarray(p["pixel_decoder"]["level_embeds"])).all()  # nothing "fixed"


def test_model_config_has_training_switches():
    cfg = ModelConfig.from_dict({"camera_stop_gradient": False})
    assert not cfg.camera_stop_gradient


def test_preflight_refuses_a_step_over_the_budget(tmp_path, env):
    """A device budget below the compiled step's estimate: train.py stops before training
    with the numbers and the knobs (no traceback, no step, no checkpoint)."""
    wd = tmp_path / "small"
    # 16 steps: the same step as test_kill9_resume_is_bitwise, a hit in the shared compile cache.
    cmd = _train_cmd(wd, steps=16, extra=["--config.memory_budget_gb=0.01"])
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode != 0
    err = r.stderr
    assert "the train step does not fit" in err, err[-3000:]
    assert "largest shape 56x70" in err and "0.0 GiB (config.memory_budget_gb)" in err
    assert "1. rematerialisation: --config.model.remat=blocks" in err
    assert "--config.grad_accum_steps" in err and "--config.mesh.fsdp" in err
    assert "Traceback" not in err
    assert not (wd / "metrics.jsonl").exists() and not _complete_checkpoints(wd)


def test_oom_in_the_loop_checkpoints_and_reports(tmp_path, caplog):
    """An allocation failure at step 3 (raised where XLA's would surface, before the step
    runs) checkpoints the state after 3 steps with the data position of batch 3 and stops
    with the knobs; the preflight's compile served every step (one compile logged)."""
    from jax.errors import JaxRuntimeError

    from unidepth_jax.train.memory import MemoryBudgetError
    from unidepth_jax.train.trainer import train_and_evaluate

    c = tiny_config()
    c.total_steps, c.checkpoint_every, c.log_every = 6, 100, 100
    c.async_checkpoints = False

    def on_batch(step, local):
        if step == 3:
            raise JaxRuntimeError(
                "RESOURCE_EXHAUSTED: Out of memory allocating 124780809728 bytes."
            )

    caplog.set_level("INFO", logger="unidepth_jax")
    with pytest.raises(MemoryBudgetError) as info:
        train_and_evaluate(c, tmp_path, on_batch=on_batch)
    msg = str(info.value)
    assert "Out of memory allocating 124780809728 bytes" in msg
    assert "checkpointed the last good state at step 3" in msg
    assert "--config.model.remat=blocks" in msg and "resume" in msg
    assert _complete_checkpoints(tmp_path) == [3]
    data = json.loads(next((tmp_path / "checkpoints" / "3" / "data").glob("*.json")).read_text())
    assert data == {"next_index": 3}  # resumes with the batch that failed
    compiles = [r.getMessage() for r in caplog.records if "compiled shape" in r.getMessage()]
    assert len(compiles) == 1 and compiles[0].startswith("compiled shape 56x70 (1 of 1 shapes")
    assert any(
        "memory preflight at the largest shape 56x70" in r.getMessage() for r in caplog.records
    )
