"""Crop-and-resize of images, depth and masks in one step, exact to the view's K (NumPy).

A view samples the original image at source position `x_src = (u + 0.5) / zoom + left` for
output column u (continuous coordinates, original pixel j covering [j, j + 1)), rows alike.
Resampling straight from the original with that affine map, instead of cropping an integer
window and resizing it to the network shape, makes the same `zoom` hold on both axes, so the
K update of docs/official_behaviour.md §5.4 is exact (the official crop-then-resize stretches
x by W / width, which differs from H / height by up to half a crop pixel).

* Images: PIL-style bicubic (A = -0.5), antialiased by stretching the kernel by 1 / zoom when
  downsampling, as torchvision's `antialias=True` resize of uint8 (docs/official_behaviour.md
  §5.5), with uint8 rounding. Taps outside the image are dropped and the weights renormalised;
  the view's validity mask says where the window left the image.
* Depth and masks: the "nearest valid corner" rule of docs/official_behaviour.md §5.5: of the
  4 integer neighbours of the source position, take the closest one holding a value > 0, else
  0. The source position follows the half-pixel geometry above (exact with K) or, for parity
  with the official pipeline, the align-corners geometry over the integer crop window.
"""

from __future__ import annotations

import numpy as np

from unidepth_jax import pixels


def affine_taps(n_out: int, n_in: int, zoom: float, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Antialiased bicubic taps for `x_src = (i + 0.5) / zoom + offset`, i < n_out.

    Returns (index, weight), both (n_out, T): output i is sum_t weight[i, t] * x[index[i, t]].
    Taps outside [0, n_in) get zero weight and the rest are renormalised; outputs whose whole
    support lies outside the image get all-zero weights.
    """
    centre = pixels.pixel_centres(n_out) / zoom + offset
    stretch = max(1.0, 1.0 / zoom)
    support = 2.0 * stretch
    first = np.floor(centre - support - 0.5).astype(np.int64)
    j = first[:, None] + np.arange(int(np.ceil(2 * support)) + 2)[None, :]
    w = pixels.cubic_kernel((j + 0.5 - centre[:, None]) / stretch, -0.5)  # PIL's a
    w = np.where((j >= 0) & (j < n_in), w, 0.0)
    total = w.sum(axis=1, keepdims=True)
    ok = np.abs(total) > 1e-6
    w = np.where(ok, w / np.where(ok, total, 1.0), 0.0)
    return np.clip(j, 0, n_in - 1), w


def resample_image(
    image: np.ndarray, out_shape: tuple[int, int], zoom: float, left: float, top: float
) -> np.ndarray:
    """Resample an (h0, w0, C) uint8 image onto the (H, W) view grid; returns (H, W, C) uint8.

    Separable gathers of a few taps per output pixel rather than dense matrix products: no
    BLAS, whose thread pool spins and costs several times the work on a busy 2-core host.
    """
    h, w = out_shape
    iy, wy = affine_taps(h, image.shape[0], zoom, top)
    ix, wx = affine_taps(w, image.shape[1], zoom, left)
    src = image.astype(np.float32)
    rows = np.zeros((h, image.shape[1], image.shape[2]), np.float32)
    for t in range(iy.shape[1]):
        rows += wy[:, t, None, None].astype(np.float32) * src[iy[:, t]]
    out = np.zeros((h, w, image.shape[2]), np.float32)
    for t in range(ix.shape[1]):
        out += wx[None, :, t, None].astype(np.float32) * rows[:, ix[:, t]]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def source_positions(
    out_shape: tuple[int, int],
    zoom: float,
    left: float,
    top: float,
    geometry: str = "half_pixel",
    window: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-row and per-column source positions in original index coordinates (pixel j at j).

    `half_pixel` is exact with the view's K; `align_corners` reproduces the official depth
    resampling, which spreads the integer crop `window` (height, width) corner to corner.
    """
    h, w = out_shape
    if geometry == "half_pixel":
        ys = pixels.pixel_centres(h) / zoom + top - 0.5
        xs = pixels.pixel_centres(w) / zoom + left - 0.5
    elif geometry == "align_corners":
        if window is None:
            raise ValueError("align_corners depth resampling needs the integer crop window")
        wh, ww = window
        ys = top + np.arange(h) * ((wh - 1) / max(h - 1, 1))
        xs = left + np.arange(w) * ((ww - 1) / max(w - 1, 1))
    else:
        raise ValueError(f"unknown depth resampling geometry {geometry!r}")
    return ys, xs


def resample_nearest_valid(values: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """Nearest valid (> 0) of the 4 integer neighbours of each (ys[i], xs[j]); 0 if none.

    `values` is an (h0, w0) map; positions outside it count as invalid. Returns (H, W).
    """
    h0, w0 = values.shape
    y0 = np.floor(ys).astype(np.int64)
    x0 = np.floor(xs).astype(np.int64)
    best = np.zeros((ys.size, xs.size), values.dtype)
    best_d2 = np.full((ys.size, xs.size), np.inf)
    for dy in (0, 1):
        yc = y0 + dy
        y_in = (yc >= 0) & (yc < h0)
        ddy = (ys - yc) ** 2
        for dx in (0, 1):
            xc = x0 + dx
            x_in = (xc >= 0) & (xc < w0)
            cand = values[np.clip(yc, 0, h0 - 1)[:, None], np.clip(xc, 0, w0 - 1)[None, :]]
            d2 = ddy[:, None] + ((xs - xc) ** 2)[None, :]
            take = (cand > 0) & y_in[:, None] & x_in[None, :] & (d2 < best_d2)
            best = np.where(take, cand, best)
            best_d2 = np.where(take, d2, best_d2)
    return best


def inside_mask(shape: tuple[int, int], ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """(H, W) bool: the all-ones mask of an (h0, w0) image through `resample_nearest_valid`."""
    h0, w0 = shape
    y0 = np.floor(ys)
    x0 = np.floor(xs)
    rows = ((y0 >= 0) & (y0 < h0)) | ((y0 + 1 >= 0) & (y0 + 1 < h0))
    cols = ((x0 >= 0) & (x0 < w0)) | ((x0 + 1 >= 0) & (x0 + 1 < w0))
    return rows[:, None] & cols[None, :]
