"""The model's camera maths (jnp): rays from K, PyTorch-exact resamplers, SH and sine encodings.

Not the data pipeline's view K maths (`data/view_geometry.py`, NumPy); the pixel-grid core
both use (pixel centres, host back-projection, letterbox K, cubic kernel) is `pixels.py`.

Official behaviour: docs/official_behaviour.md §1.6, §3.

Conventions: pinhole K in pixels, pixel centres at (j + 0.5, i + 0.5), camera axes x right,
y down, z forward; depth is z-buffer depth. Images and ray maps are NHWC / (B, H, W, 3).

The resamplers are applied as separable dense matrices built in NumPy (float64) at trace
time: shapes are static under jit, so the weights are compile-time constants, and the exact
PyTorch semantics (antialiased bilinear, align-corners bilinear, scale-factor bicubic with
A=-0.75 and clamped taps) need no approximation.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from unidepth_jax import pixels

# ---------------------------------------------------------------------------------------
# Resampling weight matrices (rows: output index, columns: input index).
# ---------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=256)
def linear_weights(n_in: int, n_out: int, antialias: bool = True) -> np.ndarray:
    """(n_out, n_in) bilinear half-pixel weights, optionally antialiased.

    Official behaviour: docs/official_behaviour.md §3.1.
    """
    c = n_in / n_out
    w = np.zeros((n_out, n_in), np.float64)
    if antialias and c > 1.0:
        support = c
        for i in range(n_out):
            centre = c * (i + 0.5)
            j0 = max(int(centre - support + 0.5), 0)
            j1 = min(int(centre + support + 0.5), n_in)
            j = np.arange(j0, j1)
            k = np.maximum(0.0, 1.0 - np.abs(j + 0.5 - centre) / c)
            w[i, j0:j1] = k / k.sum()
        return w
    return _two_tap_weights([max(c * (i + 0.5) - 0.5, 0.0) for i in range(n_out)], n_in)


@functools.lru_cache(maxsize=256)
def align_corners_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) bilinear weights with align_corners=True (docs/official_behaviour.md §3.2)."""
    scale = (n_in - 1) / (n_out - 1) if n_out > 1 else 0.0
    return _two_tap_weights([i * scale for i in range(n_out)], n_in)


def _two_tap_weights(sources: list[float], n_in: int) -> np.ndarray:
    """Linear interpolation rows at non-negative source positions, clamped at the last input."""
    w = np.zeros((len(sources), n_in), np.float64)
    for i, src in enumerate(sources):
        j0 = min(int(math.floor(src)), n_in - 1)
        j1 = min(j0 + 1, n_in - 1)
        lam = src - j0
        w[i, j0] += 1.0 - lam
        w[i, j1] += lam
    return w


@functools.lru_cache(maxsize=256)
def torch_bicubic_weights(n_in: int, n_out: int, scale_factor: float) -> np.ndarray:
    """(n_out, n_in) PyTorch bicubic (A=-0.75) weights driven by a scale factor.

    Official behaviour: docs/official_behaviour.md §3.3.

    Taps outside the input are clamped to the border and the weights are not renormalised.
    """
    c = 1.0 / scale_factor
    w = np.zeros((n_out, n_in), np.float64)
    for i in range(n_out):
        real = c * (i + 0.5) - 0.5
        f = math.floor(real)
        t = real - f
        taps = pixels.cubic_kernel(np.array([t + 1, t, 1 - t, 2 - t]), -0.75)
        for off, wt in zip((-1, 0, 1, 2), taps):
            w[i, min(max(f + off, 0), n_in - 1)] += wt
    return w


@functools.lru_cache(maxsize=256)
def _band(w_key: bytes, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    w = np.frombuffer(w_key, np.float64).reshape(shape)
    n_out, n_in = shape
    nz = w != 0
    first = nz.argmax(axis=1)
    last = n_in - 1 - nz[:, ::-1].argmax(axis=1)
    taps = int((last - first).max()) + 1
    idx = np.minimum(first[:, None] + np.arange(taps), n_in - 1)
    band = np.take_along_axis(w, idx, axis=1)
    # Taps clipped at the border repeat the last index: their weight is counted once.
    band = np.where(first[:, None] + np.arange(taps) <= last[:, None], band, 0.0)
    return idx.astype(np.int32), band


def band_of(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n_out, n_in) weights -> (n_out, K) input indices and weights of each row's non-zero
    run of taps (K = the widest run; narrower rows padded with zero weights)."""
    weights = np.ascontiguousarray(weights, np.float64)
    return _band(weights.tobytes(), weights.shape)


# When the banded form pays. XLA:CPU compiles every tap's gather as its own kernel, so a wide
# band (the rays' 14x antialiased downsample has 28 taps) costs seconds of compile and runs
# no faster than one dense contraction over a short input axis (README, "Cold compiles"). A
# long input axis (a photo-sized input) keeps the band: there dense would do n_in / taps
# times the work.
BANDED_MAX_TAPS = 4
BANDED_MIN_INPUT_PER_TAP = 100


def use_band(weights: np.ndarray) -> bool:
    """Whether `apply_separable(banded=True)` gathers the band of these (n_out, n_in) weights."""
    taps, n_in = band_of(weights)[0].shape[1], weights.shape[1]
    return taps < n_in and (taps <= BANDED_MAX_TAPS or n_in >= BANDED_MIN_INPUT_PER_TAP * taps)


def _apply_banded(x: jax.Array, w: np.ndarray, axis: int) -> jax.Array:
    idx, band = band_of(w)
    shape = [1] * x.ndim
    shape[axis] = idx.shape[0]
    out = None
    for t in range(idx.shape[1]):
        term = jnp.take(x, idx[:, t], axis=axis) * jnp.asarray(band[:, t].reshape(shape), x.dtype)
        out = term if out is None else out + term
    return out


def _apply_dense(x: jax.Array, w: np.ndarray, axis: int) -> jax.Array:
    spec = "ph,bhwc->bpwc" if axis == 1 else "qw,bpwc->bpqc"
    return jnp.einsum(spec, jnp.asarray(w, x.dtype), x, precision="highest")


def apply_separable(
    x: jax.Array, weights_h: np.ndarray, weights_w: np.ndarray, banded: bool = False
) -> jax.Array:
    """Resample the two spatial axes of NHWC `x` with (h_out, H) and (w_out, W) matrices.

    `banded=True` computes each output from only its row's non-zero taps (gathers and
    multiply-adds) where `use_band` says that pays; otherwise, and always with
    `banded=False`, dense contractions (the form for matrix units, e.g. TPU). Same weights
    either way; identity axes are skipped.
    """
    dtype = x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.float32
    x = x.astype(dtype)
    for axis, w in ((1, weights_h), (2, weights_w)):
        if w.shape[0] == w.shape[1] and np.array_equal(w, np.eye(w.shape[0])):
            continue
        if banded and use_band(w):
            x = _apply_banded(x, w, axis)
        else:
            x = _apply_dense(x, w, axis)
    return x


def resize_bilinear(
    x: jax.Array, size: tuple[int, int], antialias: bool = True, banded: bool = False
) -> jax.Array:
    """PyTorch `interpolate(bilinear, align_corners=False[, antialias])` on NHWC `x`."""
    h, w = x.shape[1:3]
    if (h, w) == tuple(size):
        return x
    return apply_separable(
        x,
        linear_weights(h, size[0], antialias),
        linear_weights(w, size[1], antialias),
        banded=banded,
    )


def upsample2x_align_corners(x: jax.Array, banded: bool = False) -> jax.Array:
    """PyTorch `UpsamplingBilinear2d(scale_factor=2)` (align_corners=True) on NHWC `x`."""
    h, w = x.shape[1:3]
    return apply_separable(
        x, align_corners_weights(h, 2 * h), align_corners_weights(w, 2 * w), banded=banded
    )


def flat_resize(
    tokens: jax.Array,
    old: tuple[int, int],
    new: tuple[int, int],
    antialias: bool = True,
    banded: bool = False,
) -> jax.Array:
    """Resize row-major token sequences (B, h*w, C) from grid `old` to grid `new`."""
    if tuple(old) == tuple(new):
        return tokens
    b, _, c = tokens.shape
    x = resize_bilinear(tokens.reshape(b, old[0], old[1], c), new, antialias, banded)
    return x.reshape(b, new[0] * new[1], c)


# ---------------------------------------------------------------------------------------
# Rays, angles and points.
# ---------------------------------------------------------------------------------------


def normalize(v: jax.Array, eps: float = 1e-12) -> jax.Array:
    """Unit vectors along the last axis, `v / max(|v|, eps)` as PyTorch's F.normalize."""
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), eps)


def generate_rays(K: jax.Array, hw: tuple[int, int]) -> tuple[jax.Array, jax.Array]:
    """Unit camera rays (B, H, W, 3) and angles (B, H, W, 2) = (theta, phi) for K (B, 3, 3)."""
    h, w = hw
    K = K.astype(jnp.float32)
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    # The official code builds K^-1 entry by entry (1/f, -c/f); do the same for bit-parity.
    ifx, ify = 1.0 / fx, 1.0 / fy
    u = pixels.pixel_centres(w, jnp, jnp.float32)
    v = pixels.pixel_centres(h, jnp, jnp.float32)
    rx = u[None, None, :] * ifx[:, None, None] + (-cx * ifx)[:, None, None]
    ry = v[None, :, None] * ify[:, None, None] + (-cy * ify)[:, None, None]
    rx = jnp.broadcast_to(rx, (K.shape[0], h, w))
    ry = jnp.broadcast_to(ry, (K.shape[0], h, w))
    rays = normalize(jnp.stack([rx, ry, jnp.ones_like(rx)], axis=-1))
    theta = jnp.arctan2(rays[..., 0], rays[..., 2])
    phi = jnp.arccos(jnp.clip(rays[..., 1], -1.0, 1.0))
    return rays, jnp.stack([theta, phi], axis=-1)


def spherical_zbuffer_to_euclidean(angles: jax.Array, depth: jax.Array) -> jax.Array:
    """Points (..., 3) from angles (..., 2) = (theta, phi) and z-buffer depth (...)."""
    theta, phi = angles[..., 0], angles[..., 1]
    x = depth * jnp.tan(theta)
    y = depth / jnp.tan(phi) / jnp.cos(theta)
    return jnp.stack([x, y, depth], axis=-1)


# Largest |u - cx| / fx (and |v - cy| / fy) over an image's pixels: rays up to 89.4 degrees
# off the optical axis. The float32 angle route from rays to points
# (`spherical_zbuffer_to_euclidean`, official) loses precision as the slope grows, fastest in
# y (arccos near +-1): ~6e-4 relative error at slope 100 on tiny_a, 7% at 1000.
MAX_RAY_SLOPE = 100.0


def check_intrinsics(
    K: np.ndarray, name: str = "intrinsics", hw: tuple[int, int] | None = None
) -> np.ndarray:
    """Validate pinhole matrices (3, 3) or (B, 3, 3) on the host; raise a clear ValueError.

    A pinhole K is [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]: only those four numbers are read
    (docs/official_behaviour.md §3.5), so skew or another last row would be silently dropped and are
    refused. Entries are bounded so that the float32 rays stay finite; with the image size `hw`,
    every pixel's ray must lie within `MAX_RAY_SLOPE` of the axis.
    """
    try:
        K = np.asarray(K)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} are not a numeric array: {e}") from None
    if K.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be real numbers, got dtype {K.dtype}")
    if K.ndim not in (2, 3) or K.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3) or (B, 3, 3), got {K.shape}")
    Kb = K.reshape(-1, 3, 3).astype(np.float64)
    if not np.all(np.isfinite(Kb)):
        raise ValueError(f"{name} contain NaN or Inf: {K.tolist()}")
    f = np.stack([Kb[:, 0, 0], Kb[:, 1, 1]], -1)
    if np.any(f <= 0):
        raise ValueError(
            f"{name} are not invertible pinhole matrices: focal lengths fx, fy must be > 0, "
            f"got {f.tolist()}"
        )
    det = np.linalg.det(Kb)
    if np.any(np.abs(det) < 1e-12):
        raise ValueError(f"{name} are singular (det={det.tolist()})")
    if np.any(f < 1e-6) or np.any(np.abs(Kb) > 1e12):
        raise ValueError(
            f"{name} are out of range (need fx, fy >= 1e-6 and |entries| <= 1e12 pixels), "
            f"got {K.tolist()}"
        )
    zero = np.abs(Kb[:, [0, 1, 2, 2], [1, 0, 0, 1]])
    if np.any(zero > 1e-6 * f.max(-1, keepdims=True)) or not np.allclose(Kb[:, 2, 2], 1.0):
        raise ValueError(
            f"{name} must be pinhole matrices [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (skew and "
            f"other last rows are not modelled), got {K.tolist()}"
        )
    if hw is not None:
        h, w = hw
        fx, fy, cx, cy = Kb[:, 0, 0], Kb[:, 1, 1], Kb[:, 0, 2], Kb[:, 1, 2]
        sx = np.maximum(np.abs(0.5 - cx), np.abs(w - 0.5 - cx)) / fx
        sy = np.maximum(np.abs(0.5 - cy), np.abs(h - 0.5 - cy)) / fy
        if np.any(np.maximum(sx, sy) > MAX_RAY_SLOPE):
            raise ValueError(
                f"{name} put pixels of the {h}x{w} image more than 89.4 degrees off the optical "
                f"axis (|u - cx| / fx up to {float(np.max(np.maximum(sx, sy))):.3g}): the "
                f"principal point is far outside the image or the focal length is tiny; "
                f"got {K.tolist()}"
            )
    return K.astype(np.float32)


# ---------------------------------------------------------------------------------------
# Real spherical harmonics (docs/official_behaviour.md §3.6).
# ---------------------------------------------------------------------------------------


def _double_factorial(n: int) -> int:
    return 1 if n <= 0 else n * _double_factorial(n - 2)


def sh_coefficients(degree: int) -> dict[tuple[int, int], float]:
    """Normalisation K_n^m (with sqrt(2) and the Condon-Shortley sign for m > 0)."""
    out = {}
    for n in range(degree + 1):
        for m in range(n + 1):
            ratio = math.factorial(n - m) / math.factorial(n + m)
            k = math.sqrt((2 * n + 1) / (4 * math.pi) * ratio)
            out[(n, m)] = k if m == 0 else (-1) ** m * math.sqrt(2.0) * k
    return out


def spherical_harmonics(xyz: jax.Array, degree: int = 8) -> jax.Array:
    """Real orthonormal SH of unit vectors (..., 3), channels c = n(n+1)+m, z the polar axis.

    Written as the standard recurrences, vectorised over the order m: (x + iy)^m = C_m + i S_m
    for the azimuthal part and Q_n^m = d^m P_n / dz^m for the polar part, so any degree works
    and the traced graph stays small (fast compiles).
    """
    x, y, z = xyz[..., 0:1], xyz[..., 1:2], xyz[..., 2:3]
    L = degree + 1
    C, S = [jnp.ones_like(x)], [jnp.zeros_like(x)]
    for _ in range(1, L):
        C.append(x * C[-1] - y * S[-1])
        S.append(x * S[-1] + y * C[-2])
    C, S = jnp.concatenate(C, -1), jnp.concatenate(S, -1)  # (..., L) over m
    m = np.arange(L)
    dfact = np.array([_double_factorial(2 * k - 1) for k in range(L)], np.float32)
    # Q_n (..., L) over m, zero for m > n: Q_n^n = (2n-1)!!, and for m < n
    # Q_n^m = ((2n-1) z Q_{n-1}^m - (n+m-1) Q_{n-2}^m) / (n-m), which also gives m = n-1.
    q_prev2 = jnp.zeros_like(C)
    q_prev = jnp.broadcast_to(jnp.asarray(np.where(m == 0, 1.0, 0.0), C.dtype), C.shape)
    Q = [q_prev]
    for n in range(1, L):
        rec = ((2 * n - 1) * z * q_prev - (n + m - 1).astype(np.float32) * q_prev2) / np.maximum(
            n - m, 1
        ).astype(np.float32)
        top = jnp.asarray(np.where(m == n, dfact[n], 0.0).astype(np.float32))
        q = jnp.where(jnp.asarray(m < n), rec, top)
        Q.append(q)
        q_prev2, q_prev = q_prev, q
    Q = jnp.stack(Q, -2).reshape(*C.shape[:-1], L * L)  # index n * L + m
    coef = sh_coefficients(degree)
    q_idx, cs_idx, k = [], [], []
    for n in range(L):
        for mm in range(-n, n + 1):
            a = abs(mm)
            q_idx.append(n * L + a)
            cs_idx.append(a if mm >= 0 else L + a)  # C for m >= 0, S for m < 0
            k.append(coef[(n, a)])
    cs = jnp.concatenate([C, S], -1)
    q_sel = jnp.take(Q, np.array(q_idx), axis=-1)
    cs_sel = jnp.take(cs, np.array(cs_idx), axis=-1)
    return jnp.asarray(np.array(k, np.float32)) * q_sel * cs_sel


# ---------------------------------------------------------------------------------------
# Sine positional encoding (docs/official_behaviour.md §1.6).
# ---------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def sine_position_encoding(h: int, w: int, num_feats: int) -> np.ndarray:
    """(h, w, 2*num_feats) DETR-style normalised sine encoding: [y part | x part]."""
    two_pi = 2 * math.pi
    y = (np.arange(h, dtype=np.float32) + 1) / np.float32(h + 1e-6) * np.float32(two_pi)
    x = (np.arange(w, dtype=np.float32) + 1) / np.float32(w + 1e-6) * np.float32(two_pi)
    k = np.arange(num_feats)
    tau = (10000.0 ** (2 * (k // 2) / num_feats)).astype(np.float32)
    ey = y[:, None] / tau
    ex = x[:, None] / tau
    ey = np.where(k % 2 == 0, np.sin(ey), np.cos(ey)).astype(np.float32)
    ex = np.where(k % 2 == 0, np.sin(ex), np.cos(ex)).astype(np.float32)
    ey = np.broadcast_to(ey[:, None], (h, w, num_feats))
    ex = np.broadcast_to(ex[None], (h, w, num_feats))
    pe = np.concatenate([ey, ex], axis=-1)
    return np.ascontiguousarray(pe)
