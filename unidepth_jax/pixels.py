"""Pixel-grid core of host (NumPy) and model (jnp) code alike: centres, back-projection, K maps.

Holds what the model (`geometry.py`), the data pipeline (`data/`), prediction (`predict.py`)
and the metrics (`metrics.py`) used to write each on its own: pixel centres, pinhole
back-projection on the host, K under a letterbox, and the cubic convolution kernel.
`pixel_centres` takes the array namespace `xp` (np or jnp) and `letterbox_k` either kind of
array, so both sides run the same lines; the data pipeline stays NumPy only.

Conventions (docs/official_behaviour.md §3.5, §5.4): K in pixels, pixel centres at
(j + 0.5, i + 0.5), camera axes x right, y down, z forward; depth is z-buffer depth.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np


def pixel_centres(n: int, xp: ModuleType = np, dtype: Any = np.float64) -> Any:
    """(n,) pixel-centre coordinates j + 0.5 along one axis, in `dtype` of namespace `xp`."""
    return xp.arange(n, dtype=dtype) + 0.5


def ray_slopes(K: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """((u - cx) / fx over the W columns, (v - cy) / fy over the H rows), float64, host."""
    h, w = hw
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    return (pixel_centres(w) - cx) / fx, (pixel_centres(h) - cy) / fy


def backproject(depth: np.ndarray, K: np.ndarray, dtype: Any = np.float64) -> np.ndarray:
    """(H, W, 3) camera-frame points from z-buffer depth (H, W) and K (3, 3), host NumPy.

    The slopes are computed in float64 and then cast to `dtype`, as is the depth, before the
    product: float64 for the data pipeline's geometry checks, float32 for `predict.py`'s
    outputs. The model's points take the official angle route instead
    (`geometry.spherical_zbuffer_to_euclidean`) and the metrics the official K⁻¹ route
    (`metrics.backproject_depth`): different float32 roundings, kept for parity.
    """
    sx, sy = ray_slopes(K, depth.shape)
    z = np.asarray(depth).astype(dtype, copy=False)
    out = np.empty(z.shape + (3,), dtype)
    out[..., 0] = z * sx.astype(dtype)[None, :]
    out[..., 1] = z * sy.astype(dtype)[:, None]
    out[..., 2] = z
    return out


def _with_pinhole(K: Any, fx: Any, fy: Any, cx: Any, cy: Any) -> Any:
    """K (..., 3, 3) with its four pinhole entries replaced (a copy for NumPy, `.at` for jnp)."""
    if isinstance(K, np.ndarray):
        out = K.copy()
        out[..., 0, 0], out[..., 1, 1], out[..., 0, 2], out[..., 1, 2] = fx, fy, cx, cy
        return out
    return K.at[..., 0, 0].set(fx).at[..., 1, 1].set(fy).at[..., 0, 2].set(cx).at[..., 1, 2].set(cy)


def letterbox_k(K: Any, ratio: float, pad_left: int, pad_top: int, inverse: bool = False) -> Any:
    """K (..., 3, 3) of input pixels -> network pixels under a letterbox (scale, then pad).

    `inverse=True` maps back. Scalars are float32 so that NumPy and jnp K (float32) give the
    same float32 numbers. Only the four pinhole entries move, unlike the data pipeline's view K
    (`data/view_geometry.py`), which scales whole rows in float64: a checked K has no skew to tell.
    """
    s, left, top = np.float32(ratio), np.float32(pad_left), np.float32(pad_top)
    if inverse:
        return _with_pinhole(
            K,
            K[..., 0, 0] / s,
            K[..., 1, 1] / s,
            (K[..., 0, 2] - left) / s,
            (K[..., 1, 2] - top) / s,
        )
    return _with_pinhole(
        K, K[..., 0, 0] * s, K[..., 1, 1] * s, K[..., 0, 2] * s + left, K[..., 1, 2] * s + top
    )


def cubic_kernel(x: np.ndarray, a: float) -> np.ndarray:
    """Keys cubic convolution kernel (float64, host) with parameter `a`.

    PyTorch's bicubic uses a = -0.75 (`geometry.torch_bicubic_weights`), PIL and torchvision's
    uint8 resize a = -0.5 (`data/resample.py`).
    """
    x = np.abs(x)
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    far = ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    return np.where(x <= 1.0, near, np.where(x < 2.0, far, 0.0))
