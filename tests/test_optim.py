"""The optimiser against the official one (fixture `optim_official`), and the official EMA."""

import importlib.util
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import fixture_path
from flax import traverse_util

from unidepth_jax import keymap
from unidepth_jax.config import load_experiment
from unidepth_jax.train import optim

ROOT = Path(__file__).parent.parent
TOL = 5e-3  # max |ours - official| <= TOL * max |official| per tensor (float32)

_spec = importlib.util.spec_from_file_location(
    "optim_vs_official", ROOT / "benchmarks" / "optim_vs_official.py"
)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


@pytest.fixture(scope="module")
def official_errors():
    return bench.replay(fixture_path("tiny_a"), "official")


def test_default_recipe_reproduces_official_optimizer(official_errors):
    """8 AdamW updates with fixed gradients: every parameter delta (after updates 1 and 8)
    matches the official optimiser, groups and schedulers; frozen params exactly still."""
    worst = max(official_errors, key=official_errors.get)
    print(f"\nofficial variant: worst per-tensor error {official_errors[worst]:.2e} ({worst})")
    assert len(official_errors) == 792
    bad = {k: v for k, v in official_errors.items() if not v <= TOL}
    assert not bad, sorted(bad.items(), key=lambda kv: -kv[1])[:10]


def test_textbook_variant_is_measurably_different():
    """The textbook variant (no decay on norms/biases/embeddings, constant beta1, no lag) is
    far from the official run: the fixture tells the two apart."""
    errors = bench.replay(fixture_path("tiny_a"), "textbook")
    pos = errors["delta8/pixel_encoder.pos_embed"]
    print(f"\ntextbook variant vs official: pos_embed {pos:.3f}, worst {max(errors.values()):.3f}")
    assert pos > 0.3
    # Frozen params stay exactly still in this variant too.
    assert errors["delta8/pixel_encoder.patch_embed.proj.weight"] == 0.0


def test_benchmark_cli_contract(capsys, monkeypatch, official_errors):
    """`python benchmarks/optim_vs_official.py DIR`: last line = worst error; exit 0 / 1."""
    args = ["optim_vs_official.py", str(fixture_path("tiny_a")), "--top", "3"]
    monkeypatch.setattr("sys.argv", args)
    assert bench.main() == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("worst per-tensor error: ")
    assert float(last.split()[3]) == pytest.approx(max(official_errors.values()), rel=1e-3)
    monkeypatch.setattr("sys.argv", args + ["--tol", "1e-9"])
    assert bench.main() == 1


def test_hyperparams_of_every_group_and_step(tiny_a):
    """lr, weight decay and beta1 of each official parameter group at updates 1..8 (as the
    fixture's JSON records them) equal ours for every parameter of that group."""
    cfg, params = tiny_a
    meta = json.loads(fixture_path("tiny_a", "optim_official.json").read_text())
    o, total = bench.recipe(meta, "official")
    hp = optim.hyperparams(o, total, optim.is_dinov2(params))
    key_map = {keymap.flax_path_to_official(p): p for p in keymap.param_shapes(cfg)}
    labels = traverse_util.flatten_dict(optim.param_labels(params))
    for key in meta["frozen"]:
        assert key not in key_map or labels[key_map[key]] == "frozen", key
    for t, used in enumerate(meta["hyperparams_used_at_step"]):
        for group, h in zip(meta["groups"], used):
            for label in {labels[key_map[k]] for k in group["params"]}:
                got = (hp.lr[label](t), hp.weight_decay[label](t), hp.b1(t))
                want = (h["lr"], h["weight_decay"], h["betas"][0])
                np.testing.assert_allclose(got, want, rtol=1e-6, err_msg=f"{label} step {t + 1}")


class OfficialEMA:
    """numpy model of the official `ExponentialMovingAverage` and how scripts/train.py calls
    it (docs/official_behaviour.md §6.3): update() after the optimiser step when
    step % interval == 0 (step counted before its increment); decay from the update count
    before incrementing it."""

    def __init__(self, params, decay, update_after_step, tau):
        self.shadow = [np.array(p, np.float64) for p in params]
        self.decay, self.after, self.tau = decay, update_after_step, tau
        self.num_updates = 0

    def update(self, params):
        epoch = max(self.num_updates - self.after - 1, 0.0)
        decay = 0.0 if epoch <= 0 else np.tanh(epoch / self.tau) * self.decay
        self.num_updates += 1
        for s, p in zip(self.shadow, params):
            s -= (1.0 - decay) * (s - p)


def test_ema_follows_official_schedule():
    """Our EMA over 120 steps (every 10, warm-up 3 updates, tau 2) == the official EMA."""
    e = dict(every=10, warmup_updates=3, tau_updates=2, decay=0.995)
    rng = np.random.default_rng(0)
    params = {"a": rng.normal(size=(3, 4)).astype(np.float32), "b": np.zeros(5, np.float32)}
    ref = OfficialEMA(jax.tree.leaves(params), e["decay"], e["warmup_updates"], e["tau_updates"])
    update = jax.jit(lambda *a: optim.ema_update(*a, e))
    ema, n = jax.tree.map(jnp.asarray, params), jnp.zeros((), jnp.int32)
    lags = []
    for step in range(120):
        params = jax.tree.map(lambda p: p + rng.normal(size=p.shape).astype(np.float32), params)
        ema, n = update(ema, params, jnp.int32(step), n)
        if step % e["every"] == 0:
            ref.update(jax.tree.leaves(params))
        for ours, want in zip(jax.tree.leaves(ema), ref.shadow):
            np.testing.assert_allclose(ours, want, rtol=1e-5, atol=1e-5, err_msg=f"step {step}")
        lags.append(float(np.abs(ema["a"] - params["a"]).max()))
    assert int(n) == ref.num_updates == 12
    # Warm-up: updates 0..warmup+1 (steps 0..40) copy the live weights exactly; in between
    # the EMA holds; from update 5 (step 50) on it lags behind.
    assert [lags[s] for s in range(0, 50, 10)] == [0.0] * 5
    assert lags[41] > 0.0 and lags[50] > 0.0
    assert lags[110] > 1.0


def test_grad_norm_kinds_agree_and_clip_as_optax(tiny_a):
    """Both ways of summing the global norm give optax's value (the CPU one as a single
    reduction over the small leaves), clipping by either equals optax's clip, and the
    optimiser of the CPU family steps as the GPU/TPU one."""
    _, params = tiny_a
    rng = np.random.default_rng(0)
    grads = jax.tree.map(lambda p: jnp.asarray(rng.normal(size=p.shape), p.dtype), params)
    want = float(optax.tree.norm(grads))
    leaves = jax.tree.leaves(grads)
    big = sum(x.size >= optim._CONCAT_BELOW for x in leaves)
    assert 0 < big < len(leaves) // 10  # the tiny model has both kinds of leaf
    for kind, reductions in (("per_leaf", (len(leaves), 0)), ("concat_small", (big, 1))):
        norm = jax.jit(lambda g, k=kind: optim.global_norm(g, k))
        assert float(norm(grads)) == pytest.approx(want, rel=1e-6), kind
        hlo = norm.lower(grads).as_text()
        sums = (hlo.count("stablehlo.reduce"), hlo.count("stablehlo.dot_general"))
        assert sums == reductions, kind
        for max_norm in (want / 3, want * 3):  # clipped, and left as it is
            ref, _ = optax.clip_by_global_norm(max_norm).update(grads, optax.EmptyState())
            tx = optim.clip_by_global_norm(max_norm, kind)
            got, state = jax.jit(tx.update)(grads, tx.init(params))
            assert state == optax.EmptyState()
            for g, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
                if max_norm > want:  # below the threshold: the gradients pass untouched
                    np.testing.assert_array_equal(g, r, err_msg=kind)
                np.testing.assert_allclose(g, r, rtol=2e-6, atol=1e-9, err_msg=kind)
    assert optim.grad_norm_kind("auto", "cpu") == optim.grad_norm_kind("cpu") == "concat_small"
    assert optim.grad_norm_kind("auto", "cuda") == optim.grad_norm_kind("tpu") == "per_leaf"
    with pytest.raises(ValueError, match="global-norm kind 'sum'"):
        optim.global_norm(grads, "sum")
    # One AdamW update, clipped, with each family's optimiser.
    o = {**dict(load_experiment(ROOT / "configs" / "tiny.py").optimizer), "clip_norm": want / 3}
    upd = {}
    for kernels in ("cpu", "gpu"):
        tx = optim.make_optimizer(o, params, 100, kernels)
        upd[kernels], _ = jax.jit(tx.update)(grads, tx.init(params), params)
    for a, b in zip(jax.tree.leaves(upd["cpu"]), jax.tree.leaves(upd["gpu"])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-12)
