"""Evaluation metrics of UniDepth V1, at parity with the official evaluation.

Official behaviour: docs/official_behaviour.md §7.

Layouts: depth maps and masks are (B, H, W); point maps are (B, H, W, 3) (NHWC, x y z in the
last axis); intrinsics are (B, 3, 3) pinhole matrices in pixels. Every metric is computed per
image and returned as a (B,) array; `aggregate` averages them over a dataset.

Units follow the official code: depth errors in metres, ratios (`arel`, `d1`, ...) as fractions,
`silog` and `medianlog` multiplied by 100 (as the paper reports SI_log). The paper's tables print
δ, A.Rel and F_A in percent; multiply those by 100 to compare.

Masks are applied with masked reductions (never boolean indexing), so every function here keeps
static shapes under `jax.jit`. An image with no valid pixel yields NaN.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from unidepth_jax import pixels

__all__ = [
    "DEPTH_METRIC_KEYS",
    "POINT_METRIC_KEYS",
    "aggregate",
    "backproject_depth",
    "camera_metrics",
    "default_point_thresholds",
    "depth_metrics",
    "diode_boundary_mask",
    "nearest_sq_dists",
    "point_metrics",
    "subsample_for_points",
    "torch_linspace",
]

DEPTH_METRIC_KEYS = (
    "d05",
    "d1",
    "d2",
    "d3",
    "rmse",
    "rmselog",
    "arel",
    "sqrel",
    "log10",
    "silog",
    "medianlog",
    "d_auc",
    "tau",
    "d1_ssi",
    "arel_ssi",
    "tau_ssi",
    "d1_si",
    "arel_si",
    "tau_si",
)
POINT_METRIC_KEYS = ("MSE_3d", "chamfer", "F1")

# The official 3D evaluation resizes the maps so that about 240*320 valid points remain.
_POINTS_BUDGET = 240 * 320
# (query, reference) block sizes of the brute-force nearest-neighbour search.
_NN_BLOCKS = (4096, 256)


# --------------------------------------------------------------------------------------------
# Small numerical building blocks
# --------------------------------------------------------------------------------------------


def torch_linspace(start: float, end: float, steps: int) -> np.ndarray:
    """`torch.linspace` in float32 as its CPU kernel evaluates it (first half from `start`)."""
    # torch fills the lower half as start + i*step and the upper half as end - (n-1-i)*step, in
    # float32 with fused multiply-adds; np.linspace, or the same formula unfused, is off by a
    # few ulp, which moves the F-score thresholds.
    start32, end32 = np.float32(start), np.float32(end)
    step = np.float64((end32 - start32) / np.float32(steps - 1))
    idx = np.arange(steps, dtype=np.float64)
    # float32 x float32 is exact in float64, so rounding the float64 sum to float32 emulates the
    # fma (up to a rare double rounding).
    lower = (step * idx + np.float64(start32)).astype(np.float32)
    upper = (np.float64(end32) - step * (steps - 1 - idx)).astype(np.float32)
    return np.where(idx < steps // 2, lower, upper)


def default_point_thresholds(min_depth: float = 0.01, max_depth: float = 1000.0) -> np.ndarray:
    """F-score thresholds exp(linspace(ln min_depth, ln(max_depth/20), 100)), float32 (100,)."""
    lin = torch_linspace(math.log(min_depth), math.log(max_depth / 20), 100)
    # Correctly rounded exp; torch's vectorised float32 exp differs by one ulp at a few points.
    return np.exp(lin.astype(np.float64)).astype(np.float32)


# d_auc integrates δ(1.25^e) over these exponents; the thresholds are float32 powers, as torch
# raises a Python float to a float32 tensor.
_AUC_EXPONENTS = torch_linspace(0.01, 5.0, 100)
_AUC_THRESHOLDS = np.power(np.float32(1.25), _AUC_EXPONENTS).astype(np.float32)


def _masked_mean(x: jax.Array, mask: jax.Array, n: jax.Array) -> jax.Array:
    # `where`, not multiply: masked-out garbage (log of 0, 0/0) must not leak NaN into the sum.
    return jnp.sum(jnp.where(mask, x, 0.0)) / n


def _lower_median(x: jax.Array, mask: jax.Array, n: jax.Array) -> jax.Array:
    # torch.median returns the lower of the two middle values for even counts.
    ordered = jnp.sort(jnp.where(mask, x, jnp.inf))
    k = jnp.maximum(n.astype(jnp.int32) - 1, 0) // 2
    return jnp.where(n > 0, ordered[k], jnp.nan)


def _count_below(d: jax.Array, thresholds: jax.Array) -> jax.Array:
    # #(d < t) for every t by one sort, instead of an (N, T) comparison table.
    return jnp.searchsorted(jnp.sort(d), thresholds, side="left")


def _trapz_unit(y: jax.Array) -> jax.Array:
    # torch.trapz with unit spacing: sum minus half of both ends.
    return jnp.sum(y) - 0.5 * (y[0] + y[-1])


def _trapz(y: jax.Array, x: jax.Array) -> jax.Array:
    return jnp.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1])) / 2.0


# --------------------------------------------------------------------------------------------
# Depth metrics (docs/official_behaviour.md §7.3)
# --------------------------------------------------------------------------------------------


def _delta_ratio(g: jax.Array, p: jax.Array) -> jax.Array:
    return jnp.maximum(g / p, p / g)


def _single_depth_metrics(g: jax.Array, p: jax.Array, m: jax.Array) -> dict[str, jax.Array]:
    """All depth metrics of one image; g, p, m are flat (N,)."""
    n = jnp.sum(m).astype(jnp.float32)
    mean = functools.partial(_masked_mean, mask=m, n=n)

    def inlier(ratio: jax.Array, thr: float | jax.Array) -> jax.Array:
        return mean((ratio < thr).astype(jnp.float32))

    ratio = _delta_ratio(g, p)
    log_g, log_p = jnp.log(g), jnp.log(p)
    log_err = log_p - log_g
    out = {
        "d05": inlier(ratio, 1.25**0.5),
        "d1": inlier(ratio, 1.25**1.0),
        "d2": inlier(ratio, 1.25**2.0),
        "d3": inlier(ratio, 1.25**3.0),
        "rmse": jnp.sqrt(mean((g - p) ** 2)),
        "rmselog": jnp.sqrt(mean((log_g - log_p) ** 2)),
        "arel": mean(jnp.abs(g - p) / g),
        "sqrel": mean((g - p) ** 2 / g),
        "log10": mean(jnp.abs(jnp.log10(p) - jnp.log10(g))),
        "tau": inlier(ratio, 1.0 + 0.03),
    }
    # torch.std is the unbiased (N-1) estimator.
    centred = jnp.where(m, log_err - mean(log_err), 0.0)
    out["silog"] = 100.0 * jnp.sqrt(jnp.sum(centred**2) / (n - 1.0))
    out["medianlog"] = 100.0 * jnp.abs(_lower_median(log_err, m, n))

    below = _count_below(jnp.where(m, ratio, jnp.inf), jnp.asarray(_AUC_THRESHOLDS))
    deltas = below.astype(jnp.float32) / n
    out["d_auc"] = _trapz(deltas, jnp.asarray(_AUC_EXPONENTS)) / 5.0

    # Scale+shift alignment: the official normal equations with a 1e-9 ridge, explicit inverse.
    spp = jnp.sum(jnp.where(m, p * p, 0.0)) + 1e-9
    sp = jnp.sum(jnp.where(m, p, 0.0))
    snn = n + 1e-9
    spg = jnp.sum(jnp.where(m, p * g, 0.0))
    sg = jnp.sum(jnp.where(m, g, 0.0))
    det = spp * snn - sp * sp
    scale = (snn * spg - sp * sg) / det
    shift = (spp * sg - sp * spg) / det
    p_ssi = p * scale + shift
    # Median scaling, evaluated in the official order (p * median(g)) / median(p).
    p_si = p * _lower_median(g, m, n) / _lower_median(p, m, n)
    for name, aligned in (("ssi", p_ssi), ("si", p_si)):
        r = _delta_ratio(g, aligned)
        out[f"d1_{name}"] = inlier(r, 1.25**1.0)
        out[f"arel_{name}"] = mean(jnp.abs(g - aligned) / g)
        out[f"tau_{name}"] = inlier(r, 1.0 + 0.03)
    return out


@jax.jit
def _depth_metrics_jit(gt, pred, mask, max_depth):
    if pred.shape != gt.shape:
        # The official eval resizes with F.interpolate(bilinear): half-pixel, no antialias.
        pred = jax.image.resize(pred, gt.shape, method="linear", antialias=False)
    # A NaN cap means "no cap" (the official max_depth=None).
    mask = mask & ((gt <= max_depth) | jnp.isnan(max_depth))
    b = gt.shape[0]
    flat = (gt.reshape(b, -1), pred.reshape(b, -1), mask.reshape(b, -1))
    return jax.vmap(_single_depth_metrics)(*flat)


def depth_metrics(
    gt: ArrayLike, pred: ArrayLike, mask: ArrayLike, max_depth: float | None = None
) -> dict[str, jax.Array]:
    """Per-image depth metrics (B,) of gt (B,H,W) vs pred (B,h,w) over mask (B,H,W).

    Official behaviour: docs/official_behaviour.md §7.3.
    """
    gt = _squeeze_channel(jnp.asarray(gt, jnp.float32))
    pred = _squeeze_channel(jnp.asarray(pred, jnp.float32))
    mask = _squeeze_channel(jnp.asarray(mask, bool))
    if gt.ndim != 3 or pred.ndim != 3 or mask.shape != gt.shape or pred.shape[0] != gt.shape[0]:
        raise ValueError(f"expected (B,H,W) maps, got {gt.shape}, {pred.shape}, {mask.shape}")
    cap = jnp.float32(jnp.nan if max_depth is None else max_depth)
    return _depth_metrics_jit(gt, pred, mask, cap)


def _squeeze_channel(x):
    # Accept (B,H,W,1) as well as (B,H,W).
    return x[..., 0] if x.ndim == 4 and x.shape[-1] == 1 else x


# --------------------------------------------------------------------------------------------
# Point-cloud metrics (docs/official_behaviour.md §7.4)
# --------------------------------------------------------------------------------------------


def _nn_compacted(
    q: jax.Array, r: jax.Array, n_q: jax.Array, n_r: jax.Array, blocks: tuple[int, int]
) -> jax.Array:
    """Squared NN distance (N,) from the first n_q rows of q (N,3) to the first n_r rows of r."""
    # Both clouds are compacted (valid points first), so the loops visit only the blocks that
    # hold valid points: time ~ n_q * n_r, memory ~ q_block * r_block whatever the image size.
    q_block, r_block = blocks
    size = q.shape[0]
    # Coordinate planes (3, N) rather than (N, 3): the pairwise loop then vectorises along the
    # queries, about 10x faster on CPU than broadcasting (N, 1, 3) - (1, M, 3).
    q_rows = -(-size // q_block) * q_block
    r_rows = -(-r.shape[0] // r_block) * r_block
    qt = jnp.pad(q.T, ((0, 0), (0, q_rows - size)))
    rt = jnp.pad(r.T, ((0, 0), (0, r_rows - r.shape[0])))
    lane = jnp.arange(r_block)

    def query_block(i, out):
        qb = jax.lax.dynamic_slice_in_dim(qt, i * q_block, q_block, axis=1)

        def ref_block(j, best):
            rb = jax.lax.dynamic_slice_in_dim(rt, j * r_block, r_block, axis=1)
            # Explicit differences, not |q|^2 + |r|^2 - 2 q.r: that form cancels catastrophically
            # for points tens of metres away, and F1 thresholds go down to 1e-2.
            d = sum((rb[k][:, None] - qb[k][None, :]) ** 2 for k in range(3))
            d = jnp.where((j * r_block + lane < n_r)[:, None], d, jnp.inf)
            return jnp.minimum(best, jnp.min(d, axis=0))

        n_rb = (n_r + r_block - 1) // r_block
        best = jax.lax.fori_loop(0, n_rb, ref_block, jnp.full((q_block,), jnp.inf, q.dtype))
        return jax.lax.dynamic_update_slice_in_dim(out, best, i * q_block, axis=0)

    n_qb = (n_q + q_block - 1) // q_block
    out = jax.lax.fori_loop(0, n_qb, query_block, jnp.full((q_rows,), jnp.inf, q.dtype))
    # Rows past n_q were compared too (they share a block with valid rows); mark them invalid.
    return jnp.where(jnp.arange(size) < n_q, out[:size], jnp.inf)


def _compact(points: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Valid points first (stable, raster order); also returns the permutation used."""
    order = jnp.argsort(~mask, stable=True)
    return points[order], order


def _single_nn(q, r, q_mask, r_mask, blocks):
    qc, q_order = _compact(q, q_mask)
    rc, _ = _compact(r, r_mask)
    d = _nn_compacted(qc, rc, jnp.sum(q_mask), jnp.sum(r_mask), blocks)
    # Back to the original slots (invalid queries carry inf).
    return jnp.empty_like(d).at[q_order].set(d)


@functools.partial(jax.jit, static_argnames=("blocks",))
def nearest_sq_dists(
    queries: ArrayLike,
    refs: ArrayLike,
    query_mask: ArrayLike,
    ref_mask: ArrayLike,
    blocks: tuple[int, int] = _NN_BLOCKS,
) -> jax.Array:
    """Squared NN distance (B,N) of valid queries (B,N,3) to valid refs (B,M,3); inf if invalid."""
    return jax.lax.map(lambda a: _single_nn(*a, blocks), (queries, refs, query_mask, ref_mask))


def _single_point_metrics(g, p, m, thresholds, blocks):
    n_int = jnp.sum(m)
    n = n_int.astype(jnp.float32)
    gc, order = _compact(g, m)
    pc = p[order]
    valid = jnp.arange(m.shape[0]) < n_int
    d_gp = _nn_compacted(gc, pc, n_int, n_int, blocks)  # each GT point to the predicted cloud
    d_pg = _nn_compacted(pc, gc, n_int, n_int, blocks)  # each predicted point to the GT cloud
    mean = functools.partial(_masked_mean, mask=valid, n=n)

    mse_3d = mean(jnp.sqrt(jnp.sum((gc - pc) ** 2, axis=-1)))
    chamfer = mean((jnp.sqrt(d_gp) + jnp.sqrt(d_pg)) / 2)
    # The official code compares squared distances with thresholds given in metres.
    precision = _count_below(d_gp, thresholds).astype(jnp.float32) / n
    recall = _count_below(d_pg, thresholds).astype(jnp.float32) / n
    f = 2 * precision * recall / (precision + recall)
    f = jnp.where(jnp.isnan(f), 0.0, f)
    f1 = _trapz_unit(f) / thresholds.shape[0]
    # Images without valid points are skipped by the official code; NaN marks them here.
    empty = n_int == 0
    return {
        "MSE_3d": jnp.where(empty, jnp.nan, mse_3d),
        "chamfer": jnp.where(empty, jnp.nan, chamfer),
        "F1": jnp.where(empty, jnp.nan, f1),
    }


@functools.partial(jax.jit, static_argnames=("blocks",))
def _point_metrics_jit(gt, pred, mask, thresholds, blocks):
    b = gt.shape[0]
    flat = (gt.reshape(b, -1, 3), pred.reshape(b, -1, 3), mask.reshape(b, -1))
    # Sequential over images: one image's working set at a time.
    return jax.lax.map(lambda a: _single_point_metrics(*a, thresholds, blocks), flat)


def point_metrics(
    gt_points: ArrayLike,
    pred_points: ArrayLike,
    mask: ArrayLike,
    thresholds: ArrayLike | None = None,
    max_depth: float = 1000.0,
    min_depth: float = 0.01,
    blocks: tuple[int, int] = _NN_BLOCKS,
) -> dict[str, jax.Array]:
    """Per-image MSE_3d, chamfer and F1 (F_A) (B,) of (B,H,W,3) point maps over mask (B,H,W)."""
    gt = jnp.asarray(gt_points, jnp.float32)
    pred = jnp.asarray(pred_points, jnp.float32)
    mask = _squeeze_channel(jnp.asarray(mask, bool))
    if gt.ndim != 4 or gt.shape[-1] != 3 or pred.shape != gt.shape or mask.shape != gt.shape[:-1]:
        raise ValueError(
            f"expected (B,H,W,3) maps and (B,H,W) mask: {gt.shape} {pred.shape} {mask.shape}"
        )
    if thresholds is None:
        thresholds = default_point_thresholds(min_depth, max_depth)
    return _point_metrics_jit(gt, pred, mask, jnp.asarray(thresholds, jnp.float32), tuple(blocks))


def _nearest_exact_index(n_in: int, n_out: int) -> np.ndarray:
    # torch "nearest-exact": float32 scale in/out, floor((i + 0.5) * scale) rounded to float32.
    scale = np.float32(n_in) / np.float32(n_out)
    src = ((np.arange(n_out) + 0.5) * np.float64(scale)).astype(np.float32)
    return np.minimum(np.floor(src).astype(np.int64), n_in - 1)


def subsample_for_points(
    gt_points: ArrayLike,
    pred_points: ArrayLike,
    mask: ArrayLike,
    pad_to_input: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Official pre-NN subsampling of (B,H,W,3) maps and (B,H,W) mask (nearest-exact).

    Official behaviour: docs/official_behaviour.md §7.4.
    """
    gt_points, pred_points = np.asarray(gt_points), np.asarray(pred_points)
    mask = np.asarray(_squeeze_channel(np.asarray(mask))).astype(bool)
    _, h, w = mask.shape
    # ratio = min(1, sqrt(76800 / valid count over the whole batch)), in float32 as torch does.
    with np.errstate(divide="ignore"):
        ratio = np.sqrt(np.float32(_POINTS_BUDGET) / np.float32(mask.sum()))
    ratio = min(np.float32(1.0), ratio)
    h_out, w_out = int(np.float32(h) * ratio), int(np.float32(w) * ratio)
    rows, cols = _nearest_exact_index(h, h_out), _nearest_exact_index(w, w_out)
    sub = [a[:, rows][:, :, cols] for a in (gt_points, pred_points, mask)]
    if pad_to_input:
        # Same results (padding is masked out) but one static shape per input size for jit.
        padded = []
        for a in sub:
            canvas = np.zeros(a.shape[:1] + (h, w) + a.shape[3:], a.dtype)
            canvas[:, :h_out, :w_out] = a
            padded.append(canvas)
        sub = padded
    return sub[0], sub[1], sub[2]


@jax.jit
def backproject_depth(depth: ArrayLike, K: ArrayLike) -> jax.Array:
    """Points (B,H,W,3) = depth (B,H,W) · K⁻¹ [u+0.5, v+0.5, 1] (pixel centres; z = depth)."""
    depth = _squeeze_channel(depth)
    _, h, w = depth.shape
    u = pixels.pixel_centres(w, jnp, jnp.float32)
    v = pixels.pixel_centres(h, jnp, jnp.float32)
    # The official metrics' K⁻¹ route, not `pixels.backproject`'s slopes or the model's angle
    # route (`geometry.spherical_zbuffer_to_euclidean`): each keeps its own float32 rounding.
    uv1 = jnp.stack(jnp.broadcast_arrays(u[None, :], v[:, None], jnp.ones((h, w))), axis=-1)
    rays = jnp.einsum("bij,hwj->bhwi", jnp.linalg.inv(K.astype(jnp.float32)), uv1)
    # As the official Pinhole camera: normalise to z = 1, then scale by the non-negative depth.
    rays = rays / jnp.maximum(rays[..., 2:], 1e-4)
    return rays * jnp.maximum(depth, 0.0)[..., None]


# --------------------------------------------------------------------------------------------
# Camera metrics
# --------------------------------------------------------------------------------------------


def camera_metrics(
    K_gt: ArrayLike, K_pred: ArrayLike, image_hw: tuple[int, int] | None = None
) -> dict[str, jax.Array]:
    """Per-image relative errors (B,) of predicted (B,3,3) intrinsics; ARel_C = their mean."""
    # Neither the official code nor the paper defines a camera error (the paper shows the camera
    # only through depth/3D metrics with GT vs predicted K), so ARel_C is ours
    # (docs/official_behaviour.md §7.7): the mean of |p - g| / |g| over fx, fy, cx, cy, as
    # fractions. Principal-point errors are relative to
    # the GT cx, cy (about half the image size). FoV errors, in degrees, need the image size.
    K_gt, K_pred = jnp.asarray(K_gt, jnp.float32), jnp.asarray(K_pred, jnp.float32)
    params = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}
    out = {}
    for name, (i, j) in params.items():
        g, p = K_gt[..., i, j], K_pred[..., i, j]
        out[f"arel_{name}"] = jnp.abs(p - g) / jnp.abs(g)
    out["ARel_C"] = sum(out[f"arel_{k}"] for k in params) / 4.0
    out["arel_f"] = (out["arel_fx"] + out["arel_fy"]) / 2.0
    if image_hw is not None:
        h, w = image_hw
        for name, size, idx in (("x", w, 0), ("y", h, 1)):
            fov_g = 2 * jnp.arctan(size / (2 * K_gt[..., idx, idx]))
            fov_p = 2 * jnp.arctan(size / (2 * K_pred[..., idx, idx]))
            out[f"fov_{name}_err_deg"] = jnp.degrees(jnp.abs(fov_p - fov_g))
    return out


# --------------------------------------------------------------------------------------------
# DIODE boundary refinement (docs/official_behaviour.md §7.6, paper supplementary Algorithm 1)
# --------------------------------------------------------------------------------------------


def diode_boundary_mask(
    depth_gt: ArrayLike,
    valid: ArrayLike | None = None,
    structuring_element: str = "eye",
    low_percentile: float = 10.0,
    high_percentile: float = 90.0,
) -> np.ndarray:
    """Mask (H,W) bool of DIODE GT depth (H,W) that drops spurious boundary depths (Alg. 1)."""
    depth = np.asarray(depth_gt, np.float64)
    valid = depth > 0 if valid is None else np.asarray(valid, bool) & (depth > 0)
    if not valid.any():
        return valid
    # The paper does not say what the Laplacian sees at holes (log 0 = -inf). Each invalid pixel
    # takes the log depth of its nearest valid pixel, so a hole adds no edge of its own and only
    # real discontinuities (and the spurious boundary depths) give a large |L|.
    log_valid = np.log(depth[valid])
    _, nearest = cv2.distanceTransformWithLabels(
        (~valid).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    # Labels number the valid pixels 1..K in raster order, the order of depth[valid].
    log_depth = log_valid[nearest - 1]
    lap = cv2.Laplacian(log_depth, cv2.CV_64F, ksize=5)
    lo, hi = np.percentile(lap[valid], [low_percentile, high_percentile])
    keep = ((lap >= lo) & (lap <= hi) & valid).astype(np.uint8)
    # The paper writes the 3x3 element as "eye_3": literally the identity pattern ("eye", the
    # default), though a full square ("full") is the usual opening element; both are offered.
    if structuring_element == "eye":
        kernel = np.eye(3, dtype=np.uint8)
    elif structuring_element == "full":
        kernel = np.ones((3, 3), np.uint8)
    else:
        raise ValueError(
            f"structuring_element must be 'eye' or 'full', got {structuring_element!r}"
        )
    keep = cv2.morphologyEx(keep, cv2.MORPH_OPEN, kernel)
    keep = cv2.medianBlur(keep, 3)
    # Z = exp(Z_log) * M leaves invalid pixels at 0, i.e. still invalid.
    return keep.astype(bool) & valid


# --------------------------------------------------------------------------------------------
# Aggregation (docs/official_behaviour.md §7.5)
# --------------------------------------------------------------------------------------------


def best_constant_camera(K_gt: ArrayLike, image_hw: ArrayLike) -> np.ndarray:
    """The constant camera with the lowest mean ARel_C over a set: (N, 3, 3) K, one per image.

    The constant is shared in image-relative units (fx, fy / max(H, W); cx / W; cy / H), so
    it is also defined for sets of mixed image sizes; per unit the minimiser of the mean
    |c - g| / g is the median of g weighted by 1 / g. `image_hw` (N, 2) are the GT sizes.
    """
    K = np.asarray(K_gt, np.float64)
    hw = np.asarray(image_hw, np.float64).reshape(-1, 2)
    h, w = hw[:, 0], hw[:, 1]
    units = {(0, 0): np.maximum(h, w), (1, 1): np.maximum(h, w), (0, 2): w, (1, 2): h}
    out = np.tile(np.eye(3), (len(K), 1, 1))
    for (i, j), size in units.items():
        g = K[:, i, j] / size
        order = np.argsort(g)
        cum = np.cumsum(1.0 / g[order])
        c = g[order][np.searchsorted(cum, cum[-1] / 2.0)]
        out[:, i, j] = c * size
    return out


def aggregate(
    per_image: Sequence[Mapping[str, ArrayLike]],
    decimals: int | None = None,
) -> dict[str, float]:
    """Unweighted mean over images of per-image (or per-batch (B,)) metric dicts; NaN skipped."""
    values: dict[str, list[np.ndarray]] = {}
    for entry in per_image:
        for name, val in entry.items():
            values.setdefault(name, []).append(np.atleast_1d(np.asarray(val, np.float64)))
    out = {}
    for name, chunks in values.items():
        # NaN marks images the official code skips (no valid point in the 3D metrics). A depth
        # image without valid pixels would turn the official mean into NaN; here it is skipped.
        mean = float(np.nanmean(np.concatenate(chunks))) if chunks else math.nan
        out[name] = round(mean, decimals) if decimals is not None else mean
    return out
