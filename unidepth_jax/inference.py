"""Inference: the jitted functional core and the user-facing `UniDepthV1`.

Official behaviour: docs/official_behaviour.md §2.

`build_infer_fn(cfg)` returns a pure, jitted `infer_fn(params, rgb, intrinsics)`: rgb is a
(B, H0, W0, 3) uint8 or float batch, intrinsics None or (B, 3, 3) in input pixels. It traces
once per (input shape, dtype, intrinsics given or not); keep those fixed (e.g. resize or
bucket images on the host) to avoid recompiles. `UniDepthV1.infer` adds input checks and numpy
conversion on top.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from unidepth_jax import geometry, pixels
from unidepth_jax.config import ModelConfig
from unidepth_jax.models.layers import policy_for
from unidepth_jax.models.unidepth import UniDepthNet

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


@dataclasses.dataclass(frozen=True)
class Letterbox:
    """How an (H0, W0) image maps into the (H, W) network input: scale, resized size, pads."""

    ratio: float
    resized: tuple[int, int]
    pad_left: int
    pad_right: int
    pad_top: int
    pad_bottom: int

    @staticmethod
    def fit(image_hw: tuple[int, int], net_hw: tuple[int, int]) -> Letterbox:
        """Aspect-preserving fit with the official rounding (ceil(x - 0.5)) and pad split."""
        h0, w0 = image_hw
        h, w = net_hw
        if min(h0, w0) < 1:
            raise ValueError(f"image size {h0}x{w0} is empty")
        ratio = h / h0 if w / h > w0 / h0 else w / w0
        # At least one row and column: a 2x3000 strip would round to 0 rows (issue 16).
        rh = max(1, math.ceil(h0 * ratio - 0.5))
        rw = max(1, math.ceil(w0 * ratio - 0.5))
        top, left = (h - rh) // 2, (w - rw) // 2
        return Letterbox(ratio, (rh, rw), left, w - rw - left, top, h - rh - top)

    def to_network(self, K: Any) -> Any:
        """Input-pixel K (..., 3, 3) -> network-pixel K' (jnp, or NumPy cast to float32)."""
        return pixels.letterbox_k(_float32_host(K), self.ratio, self.pad_left, self.pad_top)

    def to_input(self, K: Any) -> Any:
        """Network-pixel K (..., 3, 3) -> input-pixel K (jnp, or NumPy cast to float32)."""
        return pixels.letterbox_k(
            _float32_host(K), self.ratio, self.pad_left, self.pad_top, inverse=True
        )


def _float32_host(K: Any) -> Any:
    # Host K (predict.py) may come as float64; the device path is float32 throughout.
    return K if isinstance(K, jax.Array) else np.array(K, np.float32)


def normalize_image(rgb: jax.Array) -> jax.Array:
    """Official value rule: /255 if uint8 or max > 5, then ImageNet-normalise.

    Official behaviour: docs/official_behaviour.md §2.1.

    Normalisation happens only if the values lie in [0, 1]; already normalised input passes.
    Decisions are global over the whole batch, as in the official code.
    """
    if rgb.dtype == jnp.uint8:
        x = rgb.astype(jnp.float32) / 255.0
    else:
        x = rgb.astype(jnp.float32)
        x = jnp.where(jnp.max(x) > 5.0, x / 255.0, x)
    in_unit = (jnp.min(x) >= 0.0) & (jnp.max(x) <= 1.0)
    return jnp.where(in_unit, (x - IMAGENET_MEAN) / IMAGENET_STD, x)


def preprocess(
    rgb: jax.Array, net_hw: tuple[int, int], banded: bool = False
) -> tuple[jax.Array, Letterbox]:
    """(B, H0, W0, 3) -> normalised, resized and zero-padded (B, H, W, 3) network input."""
    box = Letterbox.fit(rgb.shape[1:3], net_hw)
    x = geometry.resize_bilinear(normalize_image(rgb), box.resized, True, banded)
    # The pad value is 0 in normalised space, i.e. the ImageNet mean colour.
    x = jnp.pad(x, ((0, 0), (box.pad_top, box.pad_bottom), (box.pad_left, box.pad_right), (0, 0)))
    return x, box


def infer_core(
    params: Any, rgb: jax.Array, intrinsics: jax.Array | None, cfg: ModelConfig
) -> dict[str, jax.Array]:
    """Un-jitted inference for one static input shape; see `build_infer_fn`."""
    h0, w0 = rgb.shape[1:3]
    banded = policy_for(cfg).banded
    x, box = preprocess(rgb, cfg.image_shape, banded)
    rays_gt = None
    if intrinsics is not None:
        K_net_gt = box.to_network(intrinsics.astype(jnp.float32))
        rays_gt, _ = geometry.generate_rays(K_net_gt, cfg.image_shape)
    out = UniDepthNet(cfg).apply({"params": params}, x, rays=rays_gt)
    h, w = cfg.image_shape
    depth = out["depth"][:, box.pad_top : h - box.pad_bottom, box.pad_left : w - box.pad_right]
    depth = geometry.resize_bilinear(depth[..., None], (h0, w0), True, banded)[..., 0]
    K_pred = box.to_input(out["intrinsics"])
    if intrinsics is None:
        K_used = K_pred
    elif cfg.quirk_points_network_k:
        # Official bug: network-frame K on the input grid (docs/official_behaviour.md §2.3).
        K_used = K_net_gt
    else:
        K_used = intrinsics.astype(jnp.float32)
    rays, angles = geometry.generate_rays(K_used, (h0, w0))
    points = geometry.spherical_zbuffer_to_euclidean(angles, depth)
    return {
        "depth": depth,
        "points": points,
        "intrinsics": K_used,
        "intrinsics_pred": K_pred,
        "rays": rays,
    }


@functools.lru_cache(maxsize=16)
def build_infer_fn(cfg: ModelConfig):
    """Jitted `infer_fn(params, rgb (B,H0,W0,3), intrinsics None | (B,3,3)) -> dict` for `cfg`."""
    from unidepth_jax import compilation

    options = compilation.xla_options(cfg.kernels)
    return jax.jit(functools.partial(infer_core, cfg=cfg), compiler_options=options)


def _bf16_only_leaves(cfg: ModelConfig, params: Any) -> tuple[bool, ...]:
    """Per params leaf (tree order): whether the network reads it only as a bf16 operand.

    Found from the traced network, not from names: a leaf qualifies when every use of it in
    the forward's jaxpr (with and without given rays) is a convert to bfloat16. The depthwise
    kernels of the CPU "shifts" path, LayerNorms, embeddings and the biases of layers with
    float32 outputs are read in float32 and stay so.
    """
    from jax.extend import core as jcore

    # The unrolled trace reads each block's leaves directly (the scanned one stacks them
    # first); both compute the same function, so the leaf set holds for both.
    net = UniDepthNet(dataclasses.replace(cfg, scan_blocks=False))
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), params)
    n = len(jax.tree.leaves(abstract))
    image = jax.ShapeDtypeStruct((1, *cfg.image_shape, 3), jnp.float32)
    rays = jax.ShapeDtypeStruct((1, *cfg.image_shape, 3), jnp.float32)
    only_bf16 = [True] * n
    for with_rays in (False, True):

        def forward(p, x, r, with_rays=with_rays):
            return net.apply({"params": p}, x, rays=r if with_rays else None)

        jaxpr = jax.make_jaxpr(forward)(abstract, image, rays).jaxpr
        index = {v: i for i, v in enumerate(jaxpr.invars[:n])}
        used = [False] * n
        for eqn in jaxpr.eqns:
            for v in eqn.invars:
                i = index.get(v) if isinstance(v, jcore.Var) else None
                if i is None:
                    continue
                used[i] = True
                cast = eqn.primitive.name == "convert_element_type"
                if not (cast and eqn.params["new_dtype"] == jnp.bfloat16):
                    only_bf16[i] = False
        for v in jaxpr.outvars:
            if isinstance(v, jcore.Var) and v in index:
                only_bf16[index[v]] = False
        only_bf16 = [o and u for o, u in zip(only_bf16, used, strict=True)]
    return tuple(only_bf16)


def cast_bf16_operands(cfg: ModelConfig, params: Any) -> Any:
    """`params` with the leaves that `matmul_dtype="bfloat16"` only reads as bf16 stored in bf16.

    Outputs are bit for bit those of the float32 params (rounding to bf16 once or at every
    call gives the same values), but the forward no longer converts the weights on every call:
    ViT-L at 462x616 on a 2-core CPU, 11.4 -> 8.9 s per image. Identity in float32 mode.
    """
    if cfg.matmul_dtype != "bfloat16":
        return params
    leaves, treedef = jax.tree.flatten(params)
    cast = _bf16_only_leaves(cfg, params)
    return jax.tree.unflatten(
        treedef, [x.astype(jnp.bfloat16) if c else x for x, c in zip(leaves, cast, strict=True)]
    )


def check_image(rgb: Any) -> np.ndarray:
    """Validate an HWC / BHWC image batch on the host and return it as (B, H, W, 3).

    Floats come back as float32 (what the network computes in anyway), so float16/64 input
    shares the float32 compile.
    """
    try:
        arr = np.asarray(rgb)
    except (TypeError, ValueError) as e:
        raise ValueError(f"rgb is not an array ({type(rgb).__name__}): {e}") from None
    if arr.dtype == object or not (arr.dtype == np.uint8 or np.issubdtype(arr.dtype, np.floating)):
        hint = (
            "`rgb.astype(np.float32) / 65535` for 16-bit images"
            if arr.dtype == np.uint16
            else "`rgb.astype(np.uint8)` for 8-bit values, or to float32"
        )
        raise ValueError(
            f"rgb must be uint8 or float, got dtype {arr.dtype}; convert e.g. with {hint}"
        )
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4:
        raise ValueError(f"rgb must be HWC (H, W, 3) or BHWC (B, H, W, 3), got shape {arr.shape}")
    if arr.shape[-1] != 3:
        hint = (
            " (it looks channels-first: use rgb.transpose(1, 2, 0) or (0, 2, 3, 1))"
            if arr.shape[1] == 3
            else " (grayscale/RGBA: convert to 3 channels first)"
        )
        raise ValueError(f"rgb must have 3 channels in the last axis, got shape {arr.shape}{hint}")
    if min(arr.shape[:3]) == 0:
        raise ValueError(f"rgb is empty: shape {arr.shape}")
    if arr.dtype != np.uint8:
        with np.errstate(over="ignore"):  # overflow is reported below
            arr = arr.astype(np.float32)
        if not np.all(np.isfinite(arr)):
            raise ValueError("rgb contains NaN or Inf values (or floats beyond float32's range)")
    return arr


class UniDepthV1:
    """UniDepth V1 with parameters: `UniDepthV1.from_pretrained(path).infer(rgb, K=None)`."""

    def __init__(self, config: ModelConfig, params: Any):
        # In bf16 mode the weights only ever read as bf16 operands are kept in bf16 (the same
        # outputs, no per-call conversion, half their memory): see `cast_bf16_operands`.
        self.config = config
        self.params = cast_bf16_operands(config, params)

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        sharding: Any = None,
        dtype: Any = None,
        ema: bool = True,
        compile_cache: str | Path | None = None,
        **overrides: Any,
    ) -> UniDepthV1:
        """Load a checkpoint: converted folder, official folder, hf://owner/name, or a training
        workdir (its latest checkpoint, EMA params unless `ema=False`).

        `sharding` and `dtype` place and cast the params as they are read (see
        `checkpoints.load`). `compile_cache` is a directory or "off" for the persistent
        compilation cache (default on, see `unidepth_jax.compilation`). Keyword overrides
        replace ModelConfig fields (e.g. `quirk_points_network_k=True`).
        """
        from unidepth_jax import checkpoints, compilation

        compilation.enable_cache(compile_cache)

        cfg, params = checkpoints.load(path, sharding=sharding, dtype=dtype, ema=ema)
        if overrides:
            cfg = dataclasses.replace(cfg, **overrides)
            cfg.validate()
        return cls(cfg, params)

    def infer(self, rgb: Any, intrinsics: Any | None = None) -> dict[str, np.ndarray]:
        """Depth (B,H,W) m, points (B,H,W,3), intrinsics used/predicted (B,3,3), rays (B,H,W,3)."""
        x = check_image(rgb)
        K = None
        if intrinsics is not None:
            K = geometry.check_intrinsics(intrinsics, hw=x.shape[1:3])
            if K.ndim == 2:
                K = np.broadcast_to(K, (x.shape[0], 3, 3))
            if K.shape[0] != x.shape[0]:
                raise ValueError(
                    f"intrinsics batch {K.shape[0]} does not match the image batch {x.shape[0]}"
                )
        out = build_infer_fn(self.config)(
            self.params, jnp.asarray(x), None if K is None else jnp.asarray(K)
        )
        return {k: np.asarray(v) for k, v in out.items()}
