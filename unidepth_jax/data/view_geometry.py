"""Camera maths of the augmented training views (NumPy): K under crop, zoom, flip; view to view.

Not the model's rays and resamplers (`geometry.py`, jnp); the pixel grid and back-projection
both use are `pixels.py`.

Conventions (docs/official_behaviour.md §5.4): K in pixels, pixel centres at (j + 0.5, i + 0.5),
camera axes x right, y down, z forward, depth is z-buffer depth (not range).

A training view is the original image seen through a crop window at offset (left, top) in
original pixels, magnified by `zoom` (network pixels per original pixel), then optionally
flipped horizontally over the network width W:

    u_net = (u_orig - left) * zoom             (before the flip)
    u_net -> W - u_net                          (after the flip)

so K_view = flip(zoom * crop(K_orig)). Two views of one sample are therefore related by a
pure zoom + translation (+ mirror when exactly one is flipped), which `map_pixels_a_to_b`
recovers from the two K's alone, as the invariance loss does (docs/official_behaviour.md §4.4).
"""

from __future__ import annotations

import math

import numpy as np

from unidepth_jax import pixels


def crop_intrinsics(K: np.ndarray, left: float, top: float) -> np.ndarray:
    """K after cropping a window whose top-left corner is at (left, top) original pixels."""
    K = np.array(K, np.float64, copy=True)
    K[..., 0, 2] -= left
    K[..., 1, 2] -= top
    return K


def zoom_intrinsics(K: np.ndarray, zoom: float) -> np.ndarray:
    """K after resizing by `zoom` on both axes (fx, fy, cx, cy all scale)."""
    K = np.array(K, np.float64, copy=True)
    K[..., :2, :] *= zoom
    K[..., 2, :] = (0.0, 0.0, 1.0)
    return K


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """K after a horizontal flip of an image `width` pixels wide (cx -> W - cx)."""
    K = np.array(K, np.float64, copy=True)
    K[..., 0, 2] = width - K[..., 0, 2]
    return K


def view_intrinsics(
    K: np.ndarray, zoom: float, left: float, top: float, flip: bool, width: int
) -> np.ndarray:
    """K of a view: crop at (left, top), zoom, then flip over the network width if asked."""
    K = zoom_intrinsics(crop_intrinsics(K, left, top), zoom)
    return flip_intrinsics(K, width) if flip else K


def pixel_grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) pixel-centre coordinates, each (H, W) float64: u = j + 0.5, v = i + 0.5."""
    h, w = shape
    u = np.broadcast_to(pixels.pixel_centres(w), (h, w))
    v = np.broadcast_to(pixels.pixel_centres(h)[:, None], (h, w))
    return u, v


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of camera-frame points (..., 3) under K (3, 3)."""
    z = points[..., 2]
    u = K[0, 0] * points[..., 0] / z + K[0, 2]
    v = K[1, 1] * points[..., 1] / z + K[1, 2]
    return u, v


def map_pixels_a_to_b(
    u_a: np.ndarray,
    v_a: np.ndarray,
    K_a: np.ndarray,
    K_b: np.ndarray,
    flip_a: bool = False,
    flip_b: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Where pixel positions (u_a, v_a) of view A land in view B of the same sample.

    Both views look through the same camera, so a point's normalised image coordinates
    ((u - cx) / fx, (v - cy) / fy) agree, except that x changes sign when exactly one view is
    flipped. Uses only the two K's (zoom = fB / fA plus principal-point offsets).
    """
    sign = -1.0 if bool(flip_a) != bool(flip_b) else 1.0
    x = sign * (u_a - K_a[0, 2]) / K_a[0, 0]
    y = (v_a - K_a[1, 2]) / K_a[1, 1]
    return K_b[0, 2] + x * K_b[0, 0], K_b[1, 2] + y * K_b[1, 1]


def warp_a_to_b(
    values_a: np.ndarray,
    K_a: np.ndarray,
    K_b: np.ndarray,
    shape_b: tuple[int, int],
    flip_a: bool = False,
    flip_b: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Resample a map of view A (H_a, W_a, ...) onto view B's pixel grid, nearest neighbour.

    Returns (values on B's grid, inside mask) where `inside` marks B pixels whose source
    position falls inside A's grid; other pixels are zero.
    """
    u_b, v_b = pixel_grid(shape_b)
    u_a, v_a = map_pixels_a_to_b(u_b, v_b, K_b, K_a, flip_b, flip_a)
    h_a, w_a = values_a.shape[:2]
    j = np.floor(u_a).astype(np.int64)
    i = np.floor(v_a).astype(np.int64)
    inside = (i >= 0) & (i < h_a) & (j >= 0) & (j < w_a)
    out = values_a[np.clip(i, 0, h_a - 1), np.clip(j, 0, w_a - 1)]
    out = np.where(inside.reshape(inside.shape + (1,) * (out.ndim - 2)), out, 0)
    return out.astype(values_a.dtype, copy=False), inside


def invariance_alignment(
    K_a: np.ndarray,
    K_b: np.ndarray,
    grid_shape: tuple[int, int],
    flip_a: bool = False,
    flip_b: bool = False,
    downsample: int = 14,
) -> dict[str, float | int]:
    """The zoom and integer pad/crop offsets the invariance loss uses.

    Official behaviour: docs/official_behaviour.md §4.4.

    `grid_shape` is the (h, w) feature grid (network shape / downsample). View A's map is
    rescaled by `zoom` to (floor(h * zoom), floor(w * zoom)) and then padded (positive) or
    cropped (negative) by `left`, `right`, `top`, `bottom` cells to land on B's grid. When
    exactly one view is flipped, A's map is assumed to be flipped first, as the loss does.
    """
    h, w = grid_shape
    fa, cxa, cya = K_a[0, 0] / downsample, K_a[0, 2] / downsample, K_a[1, 2] / downsample
    fb, cxb, cyb = K_b[0, 0] / downsample, K_b[0, 2] / downsample, K_b[1, 2] / downsample
    if bool(flip_a) != bool(flip_b):
        cxa = w - cxa
    zoom = float(fb / fa)
    h_z, w_z = math.floor(h * zoom), math.floor(w * zoom)
    left = int(cxb - (cxa - 0.5) * zoom - 0.5)
    top = int(cyb - (cya - 0.5) * zoom - 0.5)
    return dict(
        zoom=zoom,
        scaled_shape=(h_z, w_z),
        left=left,
        top=top,
        right=w - left - w_z,
        bottom=h - top - h_z,
    )
