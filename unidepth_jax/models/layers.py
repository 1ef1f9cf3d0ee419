"""Decoder building blocks shared by the camera and depth heads (docs/official_behaviour.md §1.4).

Module and parameter names mirror the official PyTorch tree (`norm`, `proj1`, `q`, `kv`,
`ls1.gamma`, ...) so that checkpoint conversion is a mechanical renaming; a list index `i`
becomes a `_i` suffix (`convs.0` -> `convs_0`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from unidepth_jax import geometry

# Decoder Linear/Conv init of the official recipe (docs/official_behaviour.md §6.5): N(0, 0.02),
# bias 0. timm's trunc_normal_ truncates at +-2 absolute, i.e. effectively untruncated for std 0.02.
dense_init = nn.initializers.normal(0.02)

# Kernel families (ModelConfig.kernels): which implementation each op uses on a backend.
# Every family computes the same function; they differ only in speed and memory per backend
# (all are tested against the fixtures on CPU, see tests/test_kernels.py).
KERNEL_FAMILIES: dict[str, dict[str, str]] = {
    # XLA:CPU: attention one head at a time (the logits of all heads at once are memory-bound
    # there), depthwise conv as shifted multiply-adds (its grouped conv is ~20x slower), and
    # resampling through the few non-zero taps of each row (dense matrices do ~100x the work).
    "cpu": dict(attention="head_loop", depthwise="shifts", resample="banded"),
    # GPU: cuDNN flash attention where it applies (bf16 operands, head_dim <= 128), else
    # XLA's fused attention; cuDNN's grouped convolution.
    "gpu": dict(attention="cudnn", depthwise="conv", resample="banded"),
    # TPU: everything as dense contractions for the MXU; gathers are slow there.
    "tpu": dict(attention="xla", depthwise="conv", resample="dense"),
}
KERNEL_CHOICES = ("auto", *KERNEL_FAMILIES)
# Rematerialisation policies (ModelConfig.remat), least to most recomputation in the backward:
# "attention" recomputes only the softmax attention (never stores a tokens x tokens matrix),
# "blocks_save_dots" stores only the non-batched matmul outputs of each block, "blocks"
# stores only block inputs (encoder blocks, decoder attention blocks, upsampler blocks).
REMAT_CHOICES = ("none", "attention", "blocks_save_dots", "blocks")
_SAVE_DOTS = jax.checkpoint_policies.dots_with_no_batch_dims_saveable


@dataclasses.dataclass(frozen=True)
class Policy:
    """How one trace of the network computes: matmul precision, kernels and remat.

    A hashable module attribute passed down explicitly (as Flax modules take `dtype`), built
    from a ModelConfig by `policy_for`. `matmul_dtype="bfloat16"` is mixed precision as
    torch.autocast does it: matmul/conv operands and outputs in bf16 (accumulated in float32),
    while LayerNorm, softmax, the residual streams and the heads' final outputs stay float32.
    """

    matmul_dtype: str = "float32"
    attention: str = "head_loop"
    # "head_loop" runs heads one at a time only above this many logits per head.
    head_loop_min_logits: int = 256 * 256
    # ... and each head's queries in this many blocks (2 was fastest for the released
    # encoders' shapes on a 2-core CPU, float32 and bf16; see `_head_loop_attention`).
    head_loop_query_blocks: int = 2
    depthwise: str = "shifts"
    # "shifts" sums the 49 taps in one fusion on maps of at least this many positions
    # (below it, a loop over the kernel rows; see `_depthwise_shifts`).
    depthwise_taps_min_positions: int = 128 * 128
    resample: str = "banded"
    remat: str = "none"
    # Run the ViT's identical blocks as one lax.scan (one compiled body, same parameters).
    scan_blocks: bool = False

    @property
    def low_precision(self) -> bool:
        """Whether matmul operands are bf16."""
        return self.matmul_dtype == "bfloat16"

    @property
    def banded(self) -> bool:
        """Whether resampling uses each row's non-zero taps instead of dense matrices."""
        return self.resample == "banded"

    def dense(self, features: int, f32_out: bool = False, **kwargs: Any) -> nn.Dense:
        """nn.Dense with the decoder init and this policy's matmul precision.

        In bf16 mode the output is bf16 too (as under torch.autocast), except with
        `f32_out=True` (heads whose outputs are exponentiated or read as numbers).
        """
        kwargs.setdefault("kernel_init", dense_init)
        if self.low_precision:
            if f32_out:
                kwargs["dot_general"] = _bf16_dot_general
            else:
                kwargs.update(dtype=jnp.bfloat16, dot_general=_bf16_dot_general_bf16_out)
        return Dense(features, **kwargs)

    def conv(
        self, features: int, kernel_size: tuple[int, ...], f32_out: bool = False, **kwargs: Any
    ) -> nn.Conv:
        """nn.Conv with the decoder init and this policy's matmul precision (see `dense`)."""
        kwargs.setdefault("kernel_init", dense_init)
        if self.low_precision:
            if f32_out:
                kwargs["conv_general_dilated"] = _bf16_conv
            else:
                kwargs.update(dtype=jnp.bfloat16, conv_general_dilated=_bf16_conv_bf16_out)
        return Conv(features, kernel_size, **kwargs)

    def einsum(self, spec: str, a: jax.Array, b: jax.Array) -> jax.Array:
        """Two-operand einsum with this policy's matmul precision (float32 result)."""
        if self.low_precision:
            return jnp.einsum(
                spec,
                a.astype(jnp.bfloat16),
                b.astype(jnp.bfloat16),
                preferred_element_type=jnp.float32,
            )
        return jnp.einsum(spec, a, b)

    def remat_module(self, cls: type[nn.Module]) -> type[nn.Module]:
        """`cls` wrapped in nn.remat when the remat policy rematerialises whole blocks."""
        if self.remat == "blocks":
            return nn.remat(cls)
        if self.remat == "blocks_save_dots":
            return nn.remat(cls, policy=_SAVE_DOTS)
        return cls

    def remat_fn(self, fn: Callable) -> Callable:
        """`fn` under jax.checkpoint when the remat policy rematerialises whole blocks."""
        if self.remat == "blocks":
            return jax.checkpoint(fn)
        if self.remat == "blocks_save_dots":
            return jax.checkpoint(fn, policy=_SAVE_DOTS)
        return fn


def kernel_family(kernels: str, backend: str | None = None) -> str:
    """The key of KERNEL_FAMILIES that `kernels` (a ModelConfig.kernels value) names;
    "auto": the family of `backend` (default: the default JAX backend)."""
    family = kernels
    if family == "auto":
        family = backend or jax.default_backend()
        family = family if family in KERNEL_FAMILIES else "gpu" if family == "cuda" else "cpu"
    if family not in KERNEL_FAMILIES:
        raise ValueError(f"kernels must be one of {KERNEL_CHOICES}, got {kernels!r}")
    return family


def policy_for(cfg: Any, backend: str | None = None) -> Policy:
    """The Policy of a ModelConfig; `kernels="auto"` picks the family of `backend` (default:
    the default JAX backend, read at trace time)."""
    kinds = dict(KERNEL_FAMILIES[kernel_family(cfg.kernels, backend)])
    if kinds["attention"] == "cudnn" and cfg.matmul_dtype != "bfloat16":
        kinds["attention"] = "xla"  # cuDNN's flash attention has no float32 kernel
    return Policy(
        matmul_dtype=cfg.matmul_dtype, remat=cfg.remat, scan_blocks=cfg.scan_blocks, **kinds
    )


def _bf16_dot_general(lhs, rhs, dims, precision=None, preferred_element_type=None):
    del preferred_element_type
    return lax.dot_general(
        lhs.astype(jnp.bfloat16),
        rhs.astype(jnp.bfloat16),
        dims,
        precision=precision,
        preferred_element_type=jnp.float32,
    )


def _bf16_conv(lhs, rhs, *args, **kwargs):
    kwargs["preferred_element_type"] = jnp.float32
    return lax.conv_general_dilated(
        lhs.astype(jnp.bfloat16), rhs.astype(jnp.bfloat16), *args, **kwargs
    )


# Accumulate in float32 whatever the backend's default, round the result to bf16 once.
def _bf16_dot_general_bf16_out(lhs, rhs, dims, precision=None, preferred_element_type=None):
    out = _bf16_dot_general(lhs, rhs, dims, precision, preferred_element_type)
    return out.astype(jnp.bfloat16)


def _bf16_conv_bf16_out(lhs, rhs, *args, **kwargs):
    return _bf16_conv(lhs, rhs, *args, **kwargs).astype(jnp.bfloat16)


class ParamsWithoutRetrace:
    """Mixin for Flax modules: an existing parameter is returned after a plain shape check.

    Flax's `param` re-traces the initializer under `jax.eval_shape` on every `apply` to
    check the shape, ~1.5 ms per parameter: about half of tracing the tiny model (README,
    "Performance": tracing; `benchmarks/trace_time.py`). Here the shape argument (`init(key,
    shape, ...)`, as every initializer of these modules takes it) is compared directly; any
    other call falls back to Flax's own path. Init (the parameter is missing) is unchanged.
    """

    def param(self, name: str, init_fn: Callable[..., Any], *init_args: Any, **kwargs: Any) -> Any:
        """`nn.Module.param`, without re-tracing `init_fn` when the parameter exists."""
        shape = init_args[0] if init_args else None
        is_shape = isinstance(shape, tuple | list) and all(isinstance(d, int) for d in shape)
        if not is_shape or kwargs or self.scope is None or not self.has_variable("params", name):
            return super().param(name, init_fn, *init_args, **kwargs)
        shape = tuple(shape)  # nn.LayerNorm passes a list
        value = self.variable("params", name).value  # exists: `variable` never calls init
        if jnp.shape(value) != shape:
            raise flax.errors.ScopeParamShapeError(
                name, self.scope.path_text, jnp.shape(value), shape
            )
        return value


class Dense(ParamsWithoutRetrace, nn.Dense):
    """`nn.Dense` (same parameters, init and numerics), traced faster in `apply`."""


class Conv(ParamsWithoutRetrace, nn.Conv):
    """`nn.Conv` (same parameters, init and numerics), traced faster in `apply`."""


class LayerNorm(ParamsWithoutRetrace, nn.Module):
    """`nn.LayerNorm(use_fast_variance=False)` over the last axis, its operations written out.

    The exact two-pass variance because DINOv2's residual streams carry large-magnitude
    channels. Flax's general version (any axes, masks, cross-device means) costs ~12 ms of
    tracing per call in a gradient, a third of tracing the tiny train step; these are the
    same primitives in the same order (`tests/test_kernels.py` checks it against Flax's).
    """

    epsilon: float = 1e-6

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (c,), jnp.float32)
        xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))  # statistics in float32
        mean = jnp.mean(xf, axis=-1, keepdims=True)
        var = jnp.mean(lax.square(xf - mean), axis=-1, keepdims=True)
        y = (x - mean) * (lax.rsqrt(var + self.epsilon) * scale) + bias
        return y.astype(jnp.result_type(x, scale, bias))


_SQRT_HALF = 0.7071067811865476


def gelu(x: jax.Array) -> jax.Array:
    """Exact (erf) GELU, as torch.nn.GELU(); Flax's default is the tanh approximation."""
    if x.dtype == jnp.bfloat16:
        # bf16 mode (a bf16 matmul output): in float32 and rounded once, with torch's
        # formula, as torch computes GELU of a bf16 tensor. jax.nn.gelu on bf16 rounds after
        # every op, and its erfc form evaluates two rational approximations and an exp per
        # element: on a 2-core Zen 5, 3.0 ms against 1.4 ms for the ViT-S MLP's 1453x1536,
        # 19.2 against 7.8 ms for the decoder's 132x176x512 (one-off timings).
        xf = x.astype(jnp.float32)
        return (0.5 * xf * (1.0 + lax.erf(xf * _SQRT_HALF))).astype(jnp.bfloat16)
    # Float32 keeps Flax's form, not x/2 (1 + erf(x / sqrt 2)), which made the tiny train
    # step ~6 % faster on XLA:CPU: with it the README's main job ended at held-out ARel_C
    # 0.1718 and 0.1745 (seeds 0, 1), against 0.1661 +- 0.0028 over three seeds of this form
    # (README, "The tiny training loop").
    return nn.gelu(x, approximate=False)


class LayerScale(ParamsWithoutRetrace, nn.Module):
    """Per-channel scale `x * gamma`."""

    init_value: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        gamma = self.param("gamma", nn.initializers.constant(self.init_value), (x.shape[-1],))
        return x * gamma


class PreNormMlp(nn.Module):
    """LayerNorm `norm` -> Linear `proj1` -> GELU -> Linear `proj2`, no residual: the heads'
    MLP (official `MLP`)."""

    expansion: float = 4.0
    out_dim: int | None = None
    eps: float = 1e-5
    policy: Policy = Policy()
    f32_out: bool = False  # see Policy.dense

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        x = LayerNorm(epsilon=self.eps, name="norm")(x)
        x = gelu(self.policy.dense(int(d * self.expansion), name="proj1")(x))
        return self.policy.dense(self.out_dim or d, self.f32_out, name="proj2")(x)


class PlainMlp(nn.Module):
    """Linear `fc1` -> exact GELU -> Linear `fc2`, no norm: the ViT and ConvNeXt blocks' `mlp`
    (their own norm comes before it; official DINOv2 / timm `Mlp`)."""

    hidden: int
    kernel_init: Any = dense_init
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        dense = functools.partial(self.policy.dense, kernel_init=self.kernel_init)
        return dense(channels, name="fc2")(gelu(dense(self.hidden, name="fc1")(x)))


def _attend_one_head(q: jax.Array, k: jax.Array, v: jax.Array, policy: Policy) -> jax.Array:
    """(B, Tq, d) x (B, Tk, d) -> (B, Tq, d); softmax normalisation applied to the output."""
    # float32 logits in both precisions: XLA:CPU computes a bf16-output dot by upcasting its
    # operands to float32 (2.5x slower; benchmarks/attention_cpu.py), and rounding them
    # after the dot costs a pass over the logits that keeping them float32 saves.
    logits = policy.einsum("bqd,bkd->bqk", q, k)
    e = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
    if policy.low_precision:
        # The weights as the second matmul reads them, written once in bf16 by the exp
        # fusion; the sum below is of these rounded weights, accumulated in float32.
        e = e.astype(jnp.bfloat16)
    denom = jnp.sum(e, axis=-1, keepdims=True, dtype=jnp.float32)
    return policy.einsum("bqk,bkd->bqd", e, v) / denom


def _head_loop_attention(q: jax.Array, k: jax.Array, v: jax.Array, policy: Policy) -> jax.Array:
    # The (B, H, Tq, Tk) logits of all heads at once are memory-bound on CPU (ViT-L at
    # 462x616: 135 MB per layer); a loop over heads keeps each head's logits in cache and
    # runs 2x faster; splitting each head's queries into `head_loop_query_blocks` blocks
    # takes another 4-6 % off the encoders' attention in float32 and ~30 % in bf16 on a 2-core
    # Zen 5 (benchmarks/attention_cpu.py). Normalising the (Tq, d) output instead of the
    # (Tq, Tk) weights saves one more pass over the logits.
    b, tq, h, d = q.shape
    nb = max(1, min(policy.head_loop_query_blocks, tq))
    bq = -(-tq // nb)
    # (H * nb, B, bq, d), head-major; the padded query rows (zeros) are computed and dropped.
    qh = jnp.moveaxis(q * (1.0 / math.sqrt(d)), 2, 0)
    qh = jnp.pad(qh, ((0, 0), (0, 0), (0, nb * bq - tq), (0, 0)))
    qh = jnp.moveaxis(qh.reshape(h, b, nb, bq, d), 2, 1).reshape(h * nb, b, bq, d)
    kh, vh = (jnp.moveaxis(t, 2, 0) for t in (k, v))

    # One loop over (head, block) pairs: 24 ViT-L-sized calls compile in 0.62 s this way,
    # 0.80-0.97 s as nested loops (0.46-0.54 s for the loop over heads alone).
    def block(args: tuple[jax.Array, jax.Array]) -> jax.Array:
        i, qb = args
        kk, vv = (lax.dynamic_index_in_dim(t, i // nb, keepdims=False) for t in (kh, vh))
        return _attend_one_head(qb, kk, vv, policy).astype(q.dtype)

    out = jax.lax.map(block, (jnp.arange(h * nb), qh))
    out = jnp.moveaxis(out.reshape(h, nb, b, bq, d), 2, 1).reshape(h, b, nb * bq, d)
    return jnp.moveaxis(out[:, :, :tq], 0, 2)


def _xla_attention(q: jax.Array, k: jax.Array, v: jax.Array, policy: Policy) -> jax.Array:
    dtype = q.dtype
    if policy.low_precision:
        q, k, v = (t.astype(jnp.bfloat16) for t in (q, k, v))
    return jax.nn.dot_product_attention(q, k, v, implementation="xla").astype(dtype)


def _cudnn_applies(q: jax.Array) -> bool:
    # cuDNN flash attention: bf16/fp16 operands, head_dim a multiple of 8 up to 128.
    d = q.shape[-1]
    return d % 8 == 0 and d <= 128


def softmax_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, policy: Policy = Policy()
) -> jax.Array:
    """Exact attention over tokens; q (B, Tq, H, d), k/v (B, Tk, H, d) -> (B, Tq, H, d)."""

    def core(q, k, v):
        kind = policy.attention
        if kind == "head_loop":
            if q.shape[1] * k.shape[1] >= policy.head_loop_min_logits:
                return _head_loop_attention(q, k, v, policy)
            kind = "xla"
        if kind == "cudnn" and _cudnn_applies(q):
            qb, kb, vb = (t.astype(jnp.bfloat16) for t in (q, k, v))
            out = jax.nn.dot_product_attention(qb, kb, vb, implementation="cudnn")
            return out.astype(q.dtype)
        if kind not in ("xla", "cudnn"):
            raise ValueError(f"unknown attention kernel {policy.attention!r}")
        return _xla_attention(q, k, v, policy)

    if policy.remat == "attention":
        # Recompute the softmax in the backward pass: no tokens x tokens residuals.
        core = jax.checkpoint(core)
    return core(q, k, v)


def head_mixing_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, policy: Policy = Policy()
) -> jax.Array:
    """Attention across the heads of each token (B, T, H, d); tokens never mix.

    This is what the official V1 "Nystrom" blocks compute: xFormers' NystromAttention reads
    the second-to-last axis as the sequence, which there is the head axis, and with 128
    landmarks >= #heads it takes its exact softmax branch (docs/official_behaviour.md §1.5).
    """
    scale = 1.0 / math.sqrt(q.shape[-1])
    logits = policy.einsum("btid,btjd->btij", q * scale, k)
    weights = jax.nn.softmax(logits, axis=-1)
    return policy.einsum("btij,btjd->btid", weights, v).astype(q.dtype)


class AttentionBlock(nn.Module):
    """Pre-norm attention block with separate query/context norms, LayerScale and an MLP.

    `pos` is added to the projected queries and `pos_ctx` to the projected keys (never to
    the values). `mixing="tokens"` is ordinary attention; `mixing="heads"` attends across the
    heads of each token (the official V1 "Nystrom" blocks, see `head_mixing_attention`).
    """

    num_heads: int
    expansion: float = 4.0
    mixing: str = "tokens"
    policy: Policy = Policy()

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        context: jax.Array | None = None,
        pos: jax.Array | None = None,
        pos_ctx: jax.Array | None = None,
    ) -> jax.Array:
        c, policy = x.shape[-1], self.policy
        ctx = x if context is None else context
        xq = LayerNorm(epsilon=1e-5, name="norm_attnx")(x)
        xc = LayerNorm(epsilon=1e-5, name="norm_attnctx")(ctx)
        q = policy.dense(c, name="q")(xq)
        kv = policy.dense(2 * c, name="kv")(xc)
        # Official layout "(kv h d)": the first C output channels are k, the last C are v.
        k, v = kv[..., :c], kv[..., c:]
        if pos is not None:
            q = q + pos
        if pos_ctx is not None:
            k = k + pos_ctx
        split = lambda t: t.reshape(*t.shape[:-1], self.num_heads, c // self.num_heads)  # noqa: E731
        attend = head_mixing_attention if self.mixing == "heads" else softmax_attention
        o = attend(split(q), split(k), split(v), policy)
        o = o.reshape(*o.shape[:-2], c)
        x = x + LayerScale(name="ls1")(policy.dense(c, name="out")(o))
        return x + LayerScale(name="ls2")(PreNormMlp(self.expansion, policy=policy, name="mlp")(x))


def depthwise_conv(x: jax.Array, kernel: jax.Array, bias: jax.Array, policy: Policy) -> jax.Array:
    """k x k depthwise convolution of NHWC `x` with an HWIO (k, k, 1, C) kernel, zero padding."""
    k = kernel.shape[0]
    p = k // 2
    if policy.depthwise == "conv":
        lhs, rhs = x, kernel
        if policy.low_precision:
            lhs, rhs = x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16)
        out = lax.conv_general_dilated(
            lhs,
            rhs,
            (1, 1),
            ((p, p), (p, p)),
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
            feature_group_count=x.shape[-1],
            preferred_element_type=jnp.float32,
        )
        return out + bias
    if policy.depthwise != "shifts":
        raise ValueError(f"unknown depthwise kernel {policy.depthwise!r}")
    taps = x.shape[1] * x.shape[2] >= policy.depthwise_taps_min_positions
    return _depthwise_shifts(x, kernel[:, :, 0, :], taps) + bias


def _shift_sum(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """sum_ij pad(x)[:, i:i+h, j:j+w] * kernel[i, j]: a loop over the k kernel rows, each
    row's k multiply-adds fused."""
    k = kernel.shape[0]
    p = k // 2
    h, w = x.shape[1:3]
    xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))

    # A loop rather than k*k unrolled taps: the row body compiles once, where the unrolled
    # taps are one large fusion per layer (`_tap_sum`; all six ViT-S decoder layers that way:
    # `infer` compiles in 8.2 s instead of 6.8 s). Same sums in the same order (rows outer,
    # columns inner).
    def row(i: jax.Array, out: jax.Array) -> jax.Array:
        rows = lax.dynamic_slice_in_dim(xp, i, h, axis=1)
        taps = lax.dynamic_index_in_dim(kernel, i, axis=0, keepdims=False)
        for j in range(k):
            out = out + rows[:, :, j : j + w, :] * taps[j]
        return out

    return lax.fori_loop(0, k, row, jnp.zeros(x.shape, jnp.result_type(x, kernel)))


def _tap_sum(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """`_shift_sum` with its k*k taps unrolled into one fusion (same order of sums)."""
    k = kernel.shape[0]
    p = k // 2
    h, w = x.shape[1:3]
    xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
    out = jnp.zeros(x.shape, jnp.result_type(x, kernel))
    for i in range(k):
        for j in range(k):
            out = out + xp[:, i : i + h, j : j + w, :] * kernel[i, j]
    # A no-op for float32 that XLA:CPU's YNNPACK fusions do not take: without it they pull
    # the taps into the following LayerNorm -> Linear fusion as ~30 separate full-size
    # buffers (the ConvNeXt block at 132x176x128: 31 fusions and 196 ms, against 6 fusions
    # and 138 ms with it, and 159 ms for the row loop). On small maps the row loop is as fast
    # and compiles faster, hence `Policy.depthwise_taps_min_positions`.
    return lax.reduce_precision(out, exponent_bits=8, mantissa_bits=23)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _depthwise_shifts(x: jax.Array, kernel: jax.Array, taps: bool) -> jax.Array:
    """Depthwise correlation of NHWC `x` with a (k, k, C) kernel, zero padding k//2.

    `taps`: all k*k taps in one fusion (`_tap_sum`, faster on large maps) instead of a loop
    over the kernel rows (`_shift_sum`). Float32 in both precisions (it is memory-bound).
    The custom VJP keeps only (x, kernel) for the backward pass; autodiff of the k*k shifts
    would keep k*k shifted copies of the padded map (ViT-S train step at 462x616: ~3 GiB of
    a 8.5 GiB peak).
    """
    fn = _tap_sum if taps else _shift_sum
    return fn(x.astype(jnp.float32), kernel.astype(jnp.float32))


def _depthwise_fwd(x, kernel, taps):
    return _depthwise_shifts(x, kernel, taps), (x, kernel)


def _depthwise_bwd(taps, res, g):
    del taps  # the backward's own kernels do not depend on the forward's form
    x, kernel = res
    k = kernel.shape[0]
    p = k // 2
    h, w = x.shape[1:3]
    g = g.astype(jnp.float32)
    # d/dx of a correlation is the correlation of g with the flipped kernel.
    dx = _shift_sum(g, kernel[::-1, ::-1].astype(jnp.float32))
    xp = jnp.pad(x.astype(jnp.float32), ((0, 0), (p, p), (p, p), (0, 0)))
    b, c = xp.shape[0], xp.shape[3]

    # One loop over the k*k taps rather than k*k unrolled reductions: XLA:CPU compiles one
    # reduction body instead of 49 distinct kernels per layer (README, "Cold compiles"), and
    # each tap still reads x and g once. The batch axis is summed after the loop: summed
    # inside, a data-parallel mesh all-reduces in every iteration (k*k collectives per layer
    # and step, each a round trip over Gloo on a multi-process CPU mesh).
    def tap(ij: jax.Array) -> jax.Array:
        window = lax.dynamic_slice(xp, (0, ij[0], ij[1], 0), (b, h, w, c))
        return jnp.sum(window * g, axis=(1, 2))

    taps = jnp.asarray([(i, j) for i in range(k) for j in range(k)], jnp.int32)
    dk = lax.map(tap, taps).sum(axis=1).reshape(kernel.shape)
    return dx.astype(x.dtype), dk.astype(kernel.dtype)


_depthwise_shifts.defvjp(_depthwise_fwd, _depthwise_bwd)


class DepthwiseConv(ParamsWithoutRetrace, nn.Module):
    """k x k depthwise convolution (groups = C, zero padding k//2) on NHWC maps.

    Same parameters as `nn.Conv(C, (k, k), feature_group_count=C)` (kernel (k, k, 1, C), bias);
    the kernel used is the policy's (`depthwise_conv`).
    """

    kernel_size: int = 7
    kernel_init: Any = dense_init
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k, c = self.kernel_size, x.shape[-1]
        kernel = self.param("kernel", self.kernel_init, (k, k, 1, c))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        return depthwise_conv(x, kernel, bias, self.policy)


class CvnxtBlock(ParamsWithoutRetrace, nn.Module):
    """ConvNeXt block on NHWC maps: depthwise 7x7 -> LN -> MLP -> gamma -> residual."""

    expansion: int = 4
    kernel_size: int = 7
    eps: float = 1e-5
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c, policy = x.shape[-1], self.policy
        y = DepthwiseConv(self.kernel_size, policy=policy, name="dwconv")(x)
        y = LayerNorm(epsilon=self.eps, name="norm")(y)
        y = gelu(policy.dense(self.expansion * c, name="pwconv1")(y))
        y = policy.dense(c, name="pwconv2")(y)
        gamma = self.param("gamma", nn.initializers.ones, (c,))
        return x + gamma * y


class ConvUpsample(nn.Module):
    """Two ConvNeXt blocks, 1x1 conv halving channels, align-corners bilinear x2, 3x3 conv.

    Input an NHWC map (B, h, w, C); output the NHWC map (B, 2h, 2w, C/2).
    """

    expansion: int = 4
    eps: float = 1e-5
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c, policy = x.shape[-1], self.policy
        block = policy.remat_module(CvnxtBlock)
        for i in range(2):
            x = block(self.expansion, eps=self.eps, policy=policy, name=f"convs_{i}")(x)
        x = policy.conv(c // 2, (1, 1), name="up_0")(x)
        # In float32 and rounded once (as torch resamples a bf16 tensor): on bf16 operands
        # XLA rounds after every tap's multiply and add, ~20 converts per element.
        up = geometry.upsample2x_align_corners(x.astype(jnp.float32), banded=policy.banded)
        x = up.astype(x.dtype)
        return policy.conv(c // 2, (3, 3), padding=((1, 1), (1, 1)), name="up_2")(x)


class ListAdapter(nn.Module):
    """Independent LayerNorm -> Linear -> GELU per input (official `ListAdapter`)."""

    hidden_dim: int
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, xs: list[jax.Array]) -> list[jax.Array]:
        out = []
        for i, x in enumerate(xs):
            x = LayerNorm(epsilon=1e-5, name=f"input_adapters_{i}_0")(x)
            out.append(gelu(self.policy.dense(self.hidden_dim, name=f"input_adapters_{i}_1")(x)))
        return out
