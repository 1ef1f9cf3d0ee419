"""UniDepth V1 training losses: SILog depth, camera rays, geometric invariance.

Official behaviour: docs/official_behaviour.md §4.

Every loss is computed per sample (per image, or per pair of views) as the official code
intends. The official implementation mixes samples through broadcasting (a B x B matrix for
SILog, a P x P matrix for the invariance loss, a square root per image row for the camera);
each function can return those raw official values with `official=True`, for parity checks
and to document the difference (README, "Training", the **Losses** item).

Layouts: depth and masks (B, H, W); rays (B, H, W, 3); features (B, h, w, C); K (B, 3, 3).
All losses run in float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# The official helpers add 1e-4 inside log and sqrt ("input_fn=log", "output_fn=sqrt").
_EPS_FN = 1e-4


def _masked_mean_var(e: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-sample mean and biased variance over the spatial axes of (B, H, W) `e`."""
    m = mask.astype(jnp.float32)
    n = jnp.maximum(m.sum(axis=(1, 2)), 1.0)
    mean = (e * m).sum(axis=(1, 2)) / n
    var = (m * (e - mean[:, None, None]) ** 2).sum(axis=(1, 2)) / n
    return mean, var


def silog_loss(
    pred: jax.Array,
    target: jax.Array,
    mask: jax.Array,
    si: jax.Array | None = None,
    integrated: float = 0.15,
    official: bool = False,
) -> jax.Array:
    """Scale-invariant log loss per image: sqrt(Var[e] + 0.15 E[e]^2 (1 - si) + 1e-4), (B,).

    e = log(pred + 1e-4) - log(target + 1e-4) over the valid pixels. With `official=True`
    returns the official (B, B) broadcast matrix L[i, j] = sqrt(v_j + 0.15 mu_i^2 (1-si_j)).
    """
    pred, target = pred.astype(jnp.float32), target.astype(jnp.float32)
    e = jnp.log(pred + _EPS_FN) - jnp.log(target + _EPS_FN)
    mean, var = _masked_mean_var(e, mask)
    keep = 1.0 if si is None else 1.0 - si.astype(jnp.float32)
    keep = jnp.broadcast_to(jnp.asarray(keep, jnp.float32), mean.shape)
    if official:
        return jnp.sqrt(var[None, :] + integrated * mean[:, None] ** 2 * keep[None, :] + _EPS_FN)
    return jnp.sqrt(var + integrated * mean**2 * keep + _EPS_FN)


def camera_loss(pred_rays: jax.Array, target_rays: jax.Array, official: bool = False) -> jax.Array:
    """Ray regression per image: sqrt(mean over pixels of mean_c (r - r*)^2 + 1e-4), (B,).

    With `official=True` returns the official (B, H) values: the square root is taken per
    image row (the reduction runs over the last axis only).
    """
    err = jnp.mean((pred_rays.astype(jnp.float32) - target_rays.astype(jnp.float32)) ** 2, -1)
    if official:
        return jnp.sqrt(err.mean(axis=-1) + _EPS_FN)
    return jnp.sqrt(err.mean(axis=(1, 2)) + _EPS_FN)


def legacy_nearest_indices(n_in: int, n_out: int, scale: float | jax.Array) -> jax.Array:
    """PyTorch legacy "nearest" source indices min(floor(i * scale), n_in - 1).

    Official behaviour: docs/official_behaviour.md §3.4.
    """
    i = jnp.arange(n_out, dtype=jnp.float32)
    return jnp.minimum(jnp.floor(i * scale).astype(jnp.int32), n_in - 1)


def _zoom_shift_weights(
    n: int, c: jax.Array, out_len: jax.Array, shift: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """(n, n) bilinear and nearest weights for "zoom by 1/c, then pad/crop by `shift`".

    Row i of the target grid reads position p = i - shift of the zoomed map, which exists for
    0 <= p < out_len; there the bilinear source is max((p + 0.5) c - 0.5, 0) (half-pixel,
    no antialias) and the legacy-nearest source is floor(p c).
    """
    i = jnp.arange(n)
    p = i - shift
    valid = (p >= 0) & (p < out_len)
    pf = p.astype(jnp.float32)
    src = jnp.maximum((pf + 0.5) * c - 0.5, 0.0)
    j0 = jnp.minimum(jnp.floor(src).astype(jnp.int32), n - 1)
    j1 = jnp.minimum(j0 + 1, n - 1)
    lam = src - j0
    cols = jnp.arange(n)[None, :]
    lin = (cols == j0[:, None]) * (1.0 - lam)[:, None] + (cols == j1[:, None]) * lam[:, None]
    near = cols == jnp.minimum(jnp.floor(pf * c).astype(jnp.int32), n - 1)[:, None]
    v = valid[:, None].astype(jnp.float32)
    return lin * v, near * v


def align_views(
    feat_a: jax.Array,
    mask_a: jax.Array,
    K_a: jax.Array,
    K_b: jax.Array,
    flip_a: jax.Array,
    flip_b: jax.Array,
    downsample: float = 14.0,
) -> tuple[jax.Array, jax.Array]:
    """Map view A's feature map (h, w, C) and mask (h, w) onto view B's grid.

    Official behaviour: docs/official_behaviour.md §4.4.

    A is zoomed by fB/fA and shifted by the principal-point offset (in feature cells, K/14),
    after a horizontal flip if the two views' flips differ. Shapes stay static: the zoom and
    crop are applied as data-dependent (h, h) and (w, w) weight matrices.
    """
    h, w = feat_a.shape[:2]
    fa, cxa, cya = K_a[0, 0] / downsample, K_a[0, 2] / downsample, K_a[1, 2] / downsample
    fb, cxb, cyb = K_b[0, 0] / downsample, K_b[0, 2] / downsample, K_b[1, 2] / downsample
    flip = jnp.logical_xor(flip_a, flip_b)
    feat_a = jnp.where(flip, feat_a[:, ::-1], feat_a)
    mask_a = jnp.where(flip, mask_a[:, ::-1], mask_a)
    cxa = jnp.where(flip, w - cxa, cxa)
    z = fb / fa
    c = 1.0 / z
    # Zoomed size floor(n z); shifts int(...) truncate toward zero, as the official code.
    out_h = jnp.floor(h * z).astype(jnp.int32)
    out_w = jnp.floor(w * z).astype(jnp.int32)
    dl = jnp.trunc(cxb - (cxa - 0.5) * z - 0.5).astype(jnp.int32)
    dt = jnp.trunc(cyb - (cya - 0.5) * z - 0.5).astype(jnp.int32)
    wy, ny = _zoom_shift_weights(h, c, out_h, dt)
    wx, nx = _zoom_shift_weights(w, c, out_w, dl)
    feat = jnp.einsum("ih,hwc,jw->ijc", wy, feat_a.astype(jnp.float32), wx, precision="highest")
    mask = jnp.einsum("ih,hw,jw->ij", ny, mask_a.astype(jnp.float32), nx) > 0.5
    return feat, mask


def invariance_loss(
    features: jax.Array,
    K: jax.Array,
    depth_mask: jax.Array,
    flips: jax.Array,
    downsample: float = 14.0,
    official: bool = False,
) -> jax.Array:
    """Geometric invariance between the two views of each sample (rows 2p, 2p+1), (2P,).

    Per pair: view 0's depth features mapped onto view 1's grid; d = mean_c (a0 - a1)^2 on the
    pixels valid in both; l = sqrt(masked mean d + 1e-5 + 1e-4), once with view 1 detached and
    once with view 0 detached (the two halves of the output). `official=True` returns the
    official (2P, P) broadcast matrix (pair j's errors against pair i's mask).
    """
    b, h, w, _ = features.shape
    H, W = depth_mask.shape[1:]
    # Official: legacy nearest resize of the pixel mask to the feature grid.
    iy = legacy_nearest_indices(H, h, H / h)
    ix = legacy_nearest_indices(W, w, W / w)
    m = depth_mask[:, iy][:, :, ix]
    f = features.astype(jnp.float32)
    a0, m0 = jax.vmap(align_views, in_axes=(0, 0, 0, 0, 0, 0, None))(
        f[0::2], m[0::2], K[0::2], K[1::2], flips[0::2], flips[1::2], downsample
    )
    a1 = f[1::2]
    mp = (m0 & m[1::2]).astype(jnp.float32)
    sg = jax.lax.stop_gradient
    d_fwd = jnp.mean((a0 - sg(a1)) ** 2, -1)
    d_bwd = jnp.mean((a1 - sg(a0)) ** 2, -1)
    n = jnp.maximum(mp.sum(axis=(1, 2)), 1.0)
    if official:
        num_f = jnp.einsum("jhw,ihw->ij", d_fwd, mp)
        num_b = jnp.einsum("jhw,ihw->ij", d_bwd, mp)
        lf = jnp.sqrt(num_f / n[:, None] + 1e-5 + _EPS_FN)
        lb = jnp.sqrt(num_b / n[:, None] + 1e-5 + _EPS_FN)
        return jnp.concatenate([lf, lb], axis=0)
    lf = jnp.sqrt((d_fwd * mp).sum(axis=(1, 2)) / n + 1e-5 + _EPS_FN)
    lb = jnp.sqrt((d_bwd * mp).sum(axis=(1, 2)) / n + 1e-5 + _EPS_FN)
    return jnp.concatenate([lf, lb], axis=0)
