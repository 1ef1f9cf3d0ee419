"""Every kernel family and remat policy computes the official function (forced on CPU)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PARITY_TOL, fixture_path, load_npz, nhwc, rel_err
from jax.extend import core as jcore
from safetensors.numpy import load_file

from unidepth_jax import geometry, keymap
from unidepth_jax.models import layers
from unidepth_jax.models.unidepth import UniDepthNet

# Kernel choices the CPU default never takes at fixture sizes: the head loop only runs above
# a logits threshold, so force it with threshold 0.
FORCED = {
    "gpu": dict(kernels="gpu"),
    "tpu": dict(kernels="tpu"),
    # Its query blocks (2 by default) leave a padded row at tiny_a's 31 encoder tokens.
    "cpu_head_loop": dict(policy=layers.Policy(head_loop_min_logits=0)),
    # The depthwise 7x7 as one fusion of its 49 taps, which by default only large maps take.
    "cpu_depthwise_taps": dict(policy=layers.Policy(depthwise_taps_min_positions=0)),
    # The ViT blocks as one lax.scan over the stacked blocks_i params.
    "scan_blocks": dict(scan_blocks=True),
}


def _forward(cfg, params, x, policy=None):
    fn = jax.jit(lambda p, im: UniDepthNet(cfg, policy).apply({"params": p}, im))
    return fn(params, x)


@pytest.mark.parametrize("variant", sorted(FORCED))
@pytest.mark.parametrize("name,case", [("tiny_a", "ed_b2_70x84"), ("tiny_c", "ed_b1_64x96")])
def test_forced_kernels_match_official(variant, name, case, request):
    cfg, params = request.getfixturevalue(name)
    opts = dict(FORCED[variant])
    policy = opts.pop("policy", None)
    cfg = dataclasses.replace(cfg, **opts)
    z = load_npz(name, f"{case}.npz")
    out = _forward(cfg, params, jnp.asarray(nhwc(z["image"])), policy)
    errs = {
        "depth": rel_err(out["depth"], z["depth"][:, 0]),
        "intrinsics": rel_err(out["intrinsics"], z["intrinsics"]),
        "depth_features": rel_err(out["depth_features"], nhwc(z["depth_features"])),
    }
    print(
        f"\n{name}/{case} kernels={variant}: " + ", ".join(f"{k}={v:.1e}" for k, v in errs.items())
    )
    assert max(errs.values()) < PARITY_TOL, errs


def test_bfloat16_head_loop_stays_near_float32(tiny_a):
    """The CPU head loop in bf16 mode (float32 logits and softmax, the weights rounded to bf16
    for the second matmul) is low precision, yet the same attention and the same model."""
    q, k, v = (
        jax.random.normal(s, (1, 300, 3, 16)) for s in jax.random.split(jax.random.key(0), 3)
    )
    bf16 = layers.Policy(matmul_dtype="bfloat16", head_loop_min_logits=0)
    exact = layers.softmax_attention(q, k, v, layers.Policy(attention="xla"))
    err = float(jnp.abs(layers.softmax_attention(q, k, v, bf16) - exact).max())
    assert 1e-4 < err < 2e-2, err
    cfg, params = tiny_a
    cfg = dataclasses.replace(cfg, matmul_dtype="bfloat16")
    z = load_npz("tiny_a", "ed_b2_70x84.npz")
    x = jnp.asarray(nhwc(z["image"]))
    loop = _forward(
        cfg, params, x, dataclasses.replace(layers.policy_for(cfg), head_loop_min_logits=0)
    )
    xla = _forward(cfg, params, x, dataclasses.replace(layers.policy_for(cfg), attention="xla"))
    vs_f32, vs_xla = rel_err(loop["depth"], z["depth"][:, 0]), rel_err(loop["depth"], xla["depth"])
    xla_f32 = rel_err(xla["depth"], z["depth"][:, 0])
    print(f"\nbf16 head loop: attention max abs err {err:.1e}, depth vs float32 {vs_f32:.1e}, "
          f"vs bf16 XLA attention {vs_xla:.1e}, XLA vs float32 {xla_f32:.1e}")  # fmt: skip
    # The tiny random-weight model amplifies bf16 rounding: the head loop and XLA's bf16
    # attention are both ~2e-2 off float32 here (max error; 2.2e-2 and 2.3e-2) and 2.1e-2
    # from each other; a broken softmax would be O(1) off, bf16 not applied ~1e-7.
    assert 1e-4 < vs_f32 < 5e-2 and 1e-4 < xla_f32 < 5e-2 and vs_xla < 5e-2


def test_policy_selection():
    """ "auto" picks the backend's family; cuDNN attention only with bf16 operands."""
    from unidepth_jax.config import ModelConfig

    f32 = ModelConfig()
    bf16 = dataclasses.replace(f32, matmul_dtype="bfloat16")
    assert layers.policy_for(f32, backend="cpu") == layers.Policy()
    gpu = layers.policy_for(f32, backend="gpu")
    assert (gpu.attention, gpu.depthwise, gpu.resample) == ("xla", "conv", "banded")
    assert layers.policy_for(bf16, backend="gpu").attention == "cudnn"
    assert layers.policy_for(dataclasses.replace(bf16, kernels="gpu"), backend="cpu") == (
        layers.policy_for(bf16, backend="gpu")
    )
    tpu = layers.policy_for(f32, backend="tpu")
    assert (tpu.attention, tpu.depthwise, tpu.resample) == ("xla", "conv", "dense")
    with pytest.raises(ValueError, match="kernels"):
        dataclasses.replace(f32, kernels="fpga").validate()
    with pytest.raises(ValueError, match="remat"):
        dataclasses.replace(f32, remat="everything").validate()


@pytest.mark.parametrize(
    "n_in,n_out,kind",
    [(37, 12, "aa"), (12, 37, "aa"), (9, 18, "ac"), (16, 23, "bicubic"), (480, 462, "aa")],
)
def test_banded_resampling_equals_dense(n_in, n_out, kind):
    if kind == "aa":
        w = geometry.linear_weights(n_in, n_out, True)
    elif kind == "ac":
        w = geometry.align_corners_weights(n_in, n_out)
    else:
        w = geometry.torch_bicubic_weights(n_in, n_out, (n_out + 0.1) / n_in)
    idx, band = geometry.band_of(w)
    assert idx.shape[1] < n_in  # really banded
    rebuilt = np.zeros_like(w)
    for t in range(idx.shape[1]):
        np.add.at(rebuilt, (np.arange(n_out), idx[:, t]), band[:, t])
    np.testing.assert_array_equal(rebuilt, w)
    x = jnp.asarray(np.random.default_rng(0).standard_normal((2, n_in, 5, 3)), jnp.float32)
    # Both forms directly: apply_separable may choose dense for a wide band (use_band).
    dense = geometry._apply_dense(x, w, 1)
    banded = geometry._apply_banded(x, w, 1)
    np.testing.assert_allclose(banded, dense, rtol=1e-5, atol=1e-6)


def test_wide_bands_resample_dense_photo_sized_inputs_banded():
    """apply_separable(banded=True) gathers short bands and photo-sized inputs only."""

    def program(n_in: int, n_out: int) -> str:
        x = jnp.zeros((1, n_in, 3, 1), jnp.float32)
        w = geometry.linear_weights(n_in, n_out, True)
        # The printed jaxpr, nested jits (jnp.take's) included.
        return str(jax.make_jaxpr(lambda v: geometry.apply_separable(v, w, np.eye(3), True))(x))

    # 480 -> 462 (3 taps): banded; the rays' 462 -> 33 and 462 -> 132 (28 and 7 taps): one
    # dense contraction; a photo's 3000 -> 462 (13 taps over a long axis): banded again.
    cases = {(480, 462): True, (462, 33): False, (462, 132): False, (3000, 462): True}
    for (n_in, n_out), banded in cases.items():
        w = geometry.linear_weights(n_in, n_out, True)
        assert geometry.use_band(w) == banded, (n_in, n_out)
        text = program(n_in, n_out)
        assert ("gather" in text) == banded and ("dot_general" in text) != banded, text


def _has_block_scan(jaxpr, depth: int) -> bool:
    """Whether a jaxpr holds a scan over `depth` steps with a carry (the head loop's lax.map
    carries nothing)."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan" and eqn.params["length"] == depth:
            if eqn.params["num_carry"] > 0:
                return True
        for sub in jcore.jaxprs_in_params(eqn.params):
            if _has_block_scan(sub, depth):
                return True
    return False


@pytest.fixture(scope="module")
def grad_case():
    z = load_npz("tiny_a", "grads_b2_56x70.npz")
    ref = load_file(fixture_path("tiny_a", "grads_b2_56x70.safetensors"))
    return z, ref


@pytest.mark.parametrize(
    "remat,scan", [("attention", False), ("blocks", False), ("none", True), ("blocks", True)]
)
def test_remat_keeps_official_gradients(tiny_a, grad_case, remat, scan):
    """Rematerialisation and scanned blocks change memory and compile time, never the
    gradients (the official dS/dparam)."""
    cfg, params = tiny_a
    cfg = dataclasses.replace(cfg, remat=remat, scan_blocks=scan)
    z, ref = grad_case
    x = jnp.asarray(nhwc(z["image"]))
    # Head loop forced so the attention remat wraps the CPU kernel, not only XLA's form.
    policy = dataclasses.replace(layers.policy_for(cfg), head_loop_min_logits=0)

    def S(p):
        out = UniDepthNet(cfg, policy).apply({"params": p}, x)
        return (
            jnp.sum(z["w_depth"][:, 0] * out["depth"])
            + jnp.sum(z["w_int"] * out["intrinsics"][:, :2, :])
            + jnp.sum(nhwc(z["w_feat"]) * out["depth_features"])
        )

    text = str(jax.make_jaxpr(jax.grad(S))(params))
    # Rematerialised regions show up as checkpoint (remat) equations in the jaxpr.
    if remat != "none":
        assert text.count("checkpoint[") + text.count("remat") > 0, f"remat={remat} did nothing"
    depth = cfg.encoder.depth
    assert _has_block_scan(jax.make_jaxpr(S)(params).jaxpr, depth) == scan, f"scan={scan}"
    grads = jax.device_get(jax.jit(jax.grad(S))(params))
    ours = keymap.params_to_state_dict(grads)
    errs = {k: rel_err(ours[k], g) for k, g in ref.items() if np.any(g)}
    worst = max(errs, key=errs.get)
    print(f"\nremat={remat} scan={scan}: worst gradient {worst} {errs[worst]:.1e}")
    assert errs[worst] < 1e-4


@pytest.mark.parametrize("taps", [False, True])
def test_depthwise_custom_vjp_equals_autodiff(taps):
    """The depthwise kernel's hand-written backward equals autodiff of its forward."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((2, 9, 11, 5)), jnp.float32)
    kernel = jnp.asarray(rng.standard_normal((7, 7, 5)), jnp.float32)
    g = jnp.asarray(rng.standard_normal((2, 9, 11, 5)), jnp.float32)
    _, vjp_ours = jax.vjp(lambda a, b: layers._depthwise_shifts(a, b, taps), x, kernel)
    _, vjp_auto = jax.vjp(layers._shift_sum, x, kernel)
    for ours, auto in zip(vjp_ours(g), vjp_auto(g)):
        np.testing.assert_allclose(ours, auto, rtol=1e-5, atol=1e-5)
    # And the forward is the grouped convolution it stands for.
    ref = jax.lax.conv_general_dilated(
        x,
        kernel[:, :, None, :],
        (1, 1),
        ((3, 3), (3, 3)),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=5,
    )
    out = layers._depthwise_shifts(x, kernel, taps)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)


DATA_PARALLEL_DEPTHWISE = r"""
import re
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from unidepth_jax.models import layers

mesh = Mesh(np.array(jax.devices()), ("data",))
x = jax.device_put(jnp.ones((4, 9, 11, 5)), NamedSharding(mesh, P("data")))
kernel = jax.device_put(jnp.ones((7, 7, 5)), NamedSharding(mesh, P()))
loss = lambda x, k: jnp.sum(layers._depthwise_shifts(x, k, False) ** 2)
hlo = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(x, kernel).compile().as_text()
comps, name = {}, None  # computation name -> its lines
for line in hlo.splitlines():
    if line and not line.startswith(" ") and line.rstrip().endswith("{"):
        name = line.split()[1] if line.startswith("ENTRY") else line.split()[0]
        comps[name] = []
    elif name:
        comps[name].append(line)
CALLS = r"(?:body|condition|calls|to_apply|branch_computations)=\{?(%[\w.-]+)"
todo = {b for lines in comps.values() for b in re.findall(r"body=(%[\w.-]+)", "\n".join(lines))}
in_loop = set()  # loop bodies and everything they call
while todo:
    n = todo.pop()
    in_loop.add(n)
    todo |= set(re.findall(CALLS, "\n".join(comps.get(n, [])))) - in_loop
is_ar = lambda line: " all-reduce(" in line or " all-reduce-start(" in line
print(len(in_loop), sum(is_ar(l) for n in in_loop for l in comps.get(n, [])),
      sum(is_ar(l) for lines in comps.values() for l in lines))
"""


def test_depthwise_backward_all_reduces_outside_its_loop(tmp_path):
    """On a data-parallel mesh the kernel gradient is all-reduced once, after the tap loop.

    Summed over the (sharded) batch inside the loop, it was k*k collectives per layer and
    step, 294 in the tiny train step, each a Gloo round trip on a 2-process CPU mesh.
    """
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).parent.parent
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env["PYTHONPATH"] = f"{root}{os.pathsep}{env.get('PYTHONPATH', '')}"
    script = tmp_path / "dp_depthwise.py"
    script.write_text(DATA_PARALLEL_DEPTHWISE)
    r = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    loop_computations, in_loops, total = map(int, r.stdout.split())
    assert loop_computations > 0  # the tap loops are there to look into
    assert total >= 1  # the kernel gradient is all-reduced over the batch
    assert in_loops == 0


def test_depthwise_taps_only_on_large_maps():
    """The default CPU policy sums the 49 taps in one fusion from 128x128 positions up."""
    kernel, bias = jnp.ones((7, 7, 1, 2)), jnp.zeros((2,))

    def uses_taps(h: int, w: int) -> bool:
        fn = lambda x: layers.depthwise_conv(x, kernel, bias, layers.Policy())  # noqa: E731
        jaxpr = jax.make_jaxpr(fn)(jnp.zeros((1, h, w, 2)))
        return "reduce_precision" in str(jaxpr)

    assert uses_taps(128, 128) and uses_taps(132, 176)
    assert not uses_taps(127, 128) and not uses_taps(66, 88)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_layernorm_is_flax_layernorm_bitwise(dtype):
    """layers.LayerNorm == nn.LayerNorm(use_fast_variance=False): params, outputs, grads."""
    import flax.linen as nn

    from unidepth_jax.models.layers import LayerNorm

    ref, ours = nn.LayerNorm(epsilon=1e-5, use_fast_variance=False), LayerNorm(epsilon=1e-5)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    # Large-magnitude channels, as in DINOv2's residual stream.
    x = (jax.random.normal(k1, (2, 5, 7, 48)) * 30.0 + 5.0).astype(dtype)
    assert jax.tree.map(jnp.shape, ref.init(k1, x)) == jax.tree.map(jnp.shape, ours.init(k1, x))
    p = {"params": {"scale": jax.random.normal(k2, (48,)), "bias": jax.random.normal(k3, (48,))}}
    for f in (
        lambda m: jax.jit(m.apply)(p, x),
        lambda m: jax.jit(jax.grad(lambda p, x: (m.apply(p, x) ** 2).sum(), (0, 1)))(p, x),
    ):
        for a, b in zip(jax.tree.leaves(f(ref)), jax.tree.leaves(f(ours)), strict=True):
            assert a.dtype == b.dtype
            np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))


def test_bfloat16_gelu_is_float32_gelu_rounded_once():
    """bf16 GELU (lax.erf in float32, one rounding) is torch's exact GELU of the bf16 input to
    within one bf16 rounding, including the tails; float32 keeps Flax's exact form."""
    x = jnp.concatenate([jnp.linspace(-12.0, 12.0, 4001), jnp.array([-40.0, 0.0, 40.0])])
    xb = x.astype(jnp.bfloat16)
    want = np.asarray(jax.nn.gelu(xb.astype(jnp.float32), approximate=False), np.float64)
    got = layers.gelu(xb)
    assert got.dtype == jnp.bfloat16
    # One bf16 rounding of the exact value: |err| <= 2^-8 relative. Below x ~ -5, 1 + erf
    # cancels to 0 in float32 (as in torch's kernel, the same formula): |gelu| < 5e-7 there.
    err = np.abs(np.asarray(got, np.float64) - want)
    assert (err <= 2.0**-8 * np.abs(want) + 5e-7).all(), float(err.max())
    # jax.nn.gelu on bf16 rounds after every op: measurably further off the exact value.
    naive = np.abs(np.asarray(jax.nn.gelu(xb, approximate=False), np.float64) - want)
    assert naive.max() > err.max()
    xf = jnp.linspace(-6.0, 6.0, 101)
    np.testing.assert_array_equal(layers.gelu(xf), jax.nn.gelu(xf, approximate=False))
