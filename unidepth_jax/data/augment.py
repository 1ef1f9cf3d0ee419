"""Paired training views: context crops, flips, photometric jitter, normalisation (NumPy).

Implements docs/official_behaviour.md §5.3-5.7 for one sample and one batch shape (H, W):

1. each of the `num_copies` views gets its own crop window (`crop_mode='official'`: the
   ContextCrop parametrisation with ctx ~ U(1/s, s), +-7 px shifts, acceptance test;
   `crop_mode='paper'`: r ~ s^U[-1,1], x-shift ~ U[-0.1, 0.1] image widths) and is resampled
   onto the (H, W) grid (see `resample.py`), K updated exactly;
2. one flip decision, one set of photometric parameters and one filler pattern per sample,
   shared by all its views (so the views differ only geometrically);
3. ImageNet normalisation, then the filler outside the validity mask.

Layouts: images HWC, per-sample outputs carry a leading view axis (V, H, W, ...).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from unidepth_jax.data import resample, view_geometry

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
# ITU-R 601 luma, as torchvision's rgb_to_grayscale.
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)
FILLERS = ("noise", "minus4", "plus4", "zero")


@dataclasses.dataclass(frozen=True)
class CropWindow:
    """Where a view looks: original-pixel offset (left, top), zoom, integer window size."""

    zoom: float
    left: float
    top: float
    height: int
    width: int
    context: float
    attempts: int


def official_context_window(
    h0: int,
    w0: int,
    out_shape: tuple[int, int],
    K: np.ndarray,
    rng: np.random.Generator,
    *,
    random_scale: float = 2.0,
    shift_px: int = 7,
    min_valid_fraction: float = 0.5,
    max_fov_deg: float = 150.0,
    max_attempts: int = 100,
    ctx_decay: float = 0.96,
) -> CropWindow:
    """The official ContextCrop window for an (h0, w0) image and network shape.

    Official behaviour: docs/official_behaviour.md §5.3.

    ctx >= 1 zooms out (window larger than the image, zero padding), ctx < 1 zooms in. A
    window is rejected when the image covers less than `min_valid_fraction` of the padded
    canvas or a new FoV exceeds `max_fov_deg`; ctx then shrinks by `ctx_decay`. If every
    attempt fails the last window is kept (the official code then forgets to update K; here
    K always follows the window that is used).
    """
    h, w = out_shape
    r_in, r_out = w0 / h0, w / h
    ctx = rng.uniform(1.0 / random_scale, random_scale)
    for attempt in range(1, max_attempts + 1):
        if r_out <= r_in:
            if ctx >= 1.0:
                wc = w0 * math.sqrt(ctx)
            elif r_out / r_in * ctx > 1.0:
                wc = w0 * ctx
            else:
                wc = w0 * math.sqrt(ctx * r_out / r_in)
            hc = wc / r_out
        else:
            if ctx >= 1.0:
                hc = h0 * math.sqrt(ctx)
            elif r_in / r_out * ctx > 1.0:
                hc = h0 * ctx
            else:
                hc = h0 * math.sqrt(ctx * r_in / r_out)
            wc = hc * r_out
        height, width = math.ceil(hc - 0.5), math.ceil(wc - 0.5)
        top = (h0 - height) // 2 + int(rng.integers(-shift_px, shift_px + 1))
        left = (w0 - width) // 2 + int(rng.integers(-shift_px, shift_px + 1))
        pad_h = max(0, -top) + max(0, top + height - h0)
        pad_w = max(0, -left) + max(0, left + width - w0)
        valid_fraction = h0 * w0 / ((h0 + pad_h) * (w0 + pad_w))
        fov_x = 2.0 * math.degrees(math.atan(K[0, 2] / K[0, 0] * width / w0))
        fov_y = 2.0 * math.degrees(math.atan(K[1, 2] / K[1, 1] * height / h0))
        if valid_fraction >= min_valid_fraction and max(fov_x, fov_y) < max_fov_deg:
            break
        if attempt < max_attempts:
            ctx *= ctx_decay
    return CropWindow(h / height, float(left), float(top), height, width, ctx, attempt)


def paper_window(
    h0: int,
    w0: int,
    out_shape: tuple[int, int],
    rng: np.random.Generator,
    *,
    random_scale: float = 2.0,
    x_shift: float = 0.1,
) -> CropWindow:
    """The paper's geometric augmentation: rescale r ~ s^U[-1,1], x-shift ~ U[-t, t] widths.

    r = 1 is the largest centred window of the network aspect inside the image; r > 1 zooms
    in, r < 1 zooms out (padding). Offsets are continuous, which `resample.py` supports.
    """
    h, w = out_shape
    r = random_scale ** rng.uniform(-1.0, 1.0)
    if w / h >= w0 / h0:
        wc, hc = w0 / r, w0 / r * h / w
    else:
        hc, wc = h0 / r, h0 / r * w / h
    left = (w0 - wc) / 2.0 + rng.uniform(-x_shift, x_shift) * w0
    top = (h0 - hc) / 2.0
    return CropWindow(h / hc, left, top, max(1, round(hc)), max(1, round(wc)), r, 1)


def sample_window(
    h0: int,
    w0: int,
    out_shape: tuple[int, int],
    K: np.ndarray,
    rng: np.random.Generator,
    aug: Mapping[str, Any],
) -> CropWindow:
    """A crop window per `aug['crop_mode']` ('official', 'paper' or 'none' = centred fit)."""
    mode = aug["crop_mode"]
    if mode == "official":
        return official_context_window(
            h0,
            w0,
            out_shape,
            K,
            rng,
            random_scale=aug["random_scale"],
            shift_px=aug["shift_px"],
            min_valid_fraction=aug["min_valid_fraction"],
            max_fov_deg=aug["max_fov_deg"],
            max_attempts=aug["max_attempts"],
            ctx_decay=aug["ctx_decay"],
        )
    if mode == "paper":
        return paper_window(
            h0, w0, out_shape, rng, random_scale=aug["random_scale"], x_shift=aug["paper_x_shift"]
        )
    if mode == "none":
        # The test-time window (docs/official_behaviour.md §7.1): ctx = 1, no shift.
        return official_context_window(
            h0, w0, out_shape, K, rng, random_scale=1.0, shift_px=0, max_attempts=1
        )
    raise ValueError(f"data.augment.crop_mode must be official, paper or none, not {mode!r}")


def render_view(
    rgb: np.ndarray,
    depth: np.ndarray,
    window: CropWindow,
    out_shape: tuple[int, int],
    geometry_mode: str = "half_pixel",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image uint8 HWC, depth HW, valid HW) of `window` resampled onto `out_shape`."""
    image = resample.resample_image(rgb, out_shape, window.zoom, window.left, window.top)
    ys, xs = resample.source_positions(
        out_shape,
        window.zoom,
        window.left,
        window.top,
        geometry_mode,
        (window.height, window.width),
    )
    view_depth = resample.resample_nearest_valid(depth, ys, xs)
    valid = resample.inside_mask(depth.shape, ys, xs)
    # Zero padding outside the image, as the official pad-then-resize leaves it.
    image = image * valid[..., None].astype(np.uint8)
    return image, view_depth.astype(np.float32), valid


def sample_photometric(rng: np.random.Generator, aug: Mapping[str, Any]) -> dict[str, Any]:
    """Draw one sample's flip, colour-jitter, gamma, blur, grayscale and filler parameters."""
    jitter = aug["jitter"]
    ops = []
    for name in rng.permutation(["brightness", "contrast", "saturation", "hue"]):
        f = 1.0 + rng.uniform(-jitter, jitter)
        if rng.uniform() < aug["jitter_p"]:
            ops.append((str(name), float(f)))
    gamma = 1.0 + rng.uniform(-aug["gamma"], aug["gamma"])
    sigma = rng.uniform(aug["blur_sigma_min"], aug["blur_sigma_max"])
    enabled = bool(aug["photometric"])
    return dict(
        flip=bool(rng.uniform() < aug["flip_p"]),
        jitter=ops if enabled else [],
        gamma=float(gamma) if enabled and rng.uniform() < aug["gamma_p"] else None,
        blur=float(sigma) if enabled and rng.uniform() < aug["blur_p"] else None,
        grayscale=bool(enabled and rng.uniform() < aug["grayscale_p"]),
        filler=str(rng.choice(list(aug["fillers"]))),
    )


def _gray(x: np.ndarray) -> np.ndarray:
    # Written out rather than `x @ _LUMA`: BLAS threads are a net loss on tiny images.
    return x[..., 0] * _LUMA[0] + x[..., 1] * _LUMA[1] + x[..., 2] * _LUMA[2]


def apply_photometric(
    images: np.ndarray, params: Mapping[str, Any], aug: Mapping[str, Any]
) -> np.ndarray:
    """Apply one sample's photometric parameters to every view (V, H, W, 3) float32 in [0, 1]."""
    x = images.astype(np.float32, copy=True)
    for name, f in params["jitter"]:
        if name == "brightness":
            x = np.clip(x * f, 0.0, 1.0)
        elif name == "contrast":
            mean = _gray(x).mean(axis=(1, 2), keepdims=True)[..., None]
            x = np.clip(f * x + (1.0 - f) * mean, 0.0, 1.0)
        elif name == "saturation":
            # Official: factor f / 2, always desaturating (docs/official_behaviour.md §5.6).
            s = f * aug["saturation_scale"]
            x = np.clip(s * x + (1.0 - s) * _gray(x)[..., None], 0.0, 1.0)
        elif name == "hue":
            shift = (f - 1.0) * aug["hue_scale"]
            for v in range(x.shape[0]):
                hsv = cv2.cvtColor(x[v], cv2.COLOR_RGB2HSV)  # float32: H in degrees
                hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * shift, 360.0)
                x[v] = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
            x = np.clip(x, 0.0, 1.0)
    if params["gamma"] is not None:
        x = np.clip(x ** params["gamma"], 0.0, 1.0)
    if params["blur"] is not None:
        k = int(aug["blur_kernel"])
        for v in range(x.shape[0]):
            # torchvision's "reflect" padding excludes the edge pixel, i.e. REFLECT_101.
            x[v] = cv2.GaussianBlur(
                x[v], (k, k), params["blur"], params["blur"], borderType=cv2.BORDER_REFLECT_101
            )
    if params["grayscale"]:
        x = np.repeat(_gray(x)[..., None], 3, axis=-1)
    return x


def normalise_and_fill(
    images: np.ndarray,
    valid: np.ndarray,
    filler: str,
    rng: np.random.Generator,
    noise_std: float = 2.0,
) -> np.ndarray:
    """ImageNet-normalise (V, H, W, 3) images in [0, 1] and fill outside `valid` (V, H, W)."""
    x = (images - IMAGENET_MEAN) / IMAGENET_STD
    if filler == "noise":
        fill = rng.normal(0.0, noise_std, x.shape).astype(np.float32)
    elif filler in ("minus4", "plus4", "zero"):
        fill = np.float32({"minus4": -4.0, "plus4": 4.0, "zero": 0.0}[filler])
    else:
        raise ValueError(f"unknown filler {filler!r}; choose from {FILLERS}")
    return np.where(valid[..., None], x, fill).astype(np.float32)


def make_views(
    sample: Mapping[str, Any],
    out_shape: tuple[int, int],
    rng: np.random.Generator,
    aug: Mapping[str, Any],
    num_copies: int = 2,
) -> dict[str, np.ndarray]:
    """The `num_copies` augmented views of one sample on the (H, W) grid, view axis first.

    `sample` holds `rgb` (h0, w0, 3) uint8, `depth` (h0, w0) float32 metres (0 = invalid)
    and `K` (3, 3). Outputs: image (V, H, W, 3) float32 normalised; depth, depth_mask,
    valid_mask (V, H, W); K (V, 3, 3) in network pixels; flip (V,); zoom (V,) network pixels
    per original pixel; crop_offset (V, 2) = (left, top) in original pixels, so that before
    the flip u_net = (u_orig - left) * zoom; orig_K (V, 3, 3); orig_shape (V, 2).
    """
    rgb, depth = sample["rgb"], sample["depth"]
    K = np.asarray(sample["K"], np.float64)
    h0, w0 = depth.shape
    h, w = out_shape
    windows = [sample_window(h0, w0, out_shape, K, rng, aug) for _ in range(num_copies)]
    params = sample_photometric(rng, aug)
    images, depths, valids, Ks = [], [], [], []
    for win in windows:
        image, view_depth, valid = render_view(rgb, depth, win, out_shape, aug["depth_resample"])
        if params["flip"]:
            image, view_depth, valid = image[:, ::-1], view_depth[:, ::-1], valid[:, ::-1]
        images.append(image)
        depths.append(view_depth)
        valids.append(valid)
        Ks.append(view_geometry.view_intrinsics(K, win.zoom, win.left, win.top, params["flip"], w))
    valid = np.stack(valids)
    depth_v = np.stack(depths) * valid
    image = apply_photometric(np.stack(images).astype(np.float32) / 255.0, params, aug)
    image = normalise_and_fill(image, valid, params["filler"], rng, aug["filler_noise_std"])
    return dict(
        image=image,
        depth=depth_v.astype(np.float32),
        depth_mask=depth_v > 0,
        valid_mask=valid,
        K=np.stack(Ks).astype(np.float32),
        flip=np.full((num_copies,), params["flip"]),
        zoom=np.array([win.zoom for win in windows], np.float32),
        crop_offset=np.array([(win.left, win.top) for win in windows], np.float32),
        orig_K=np.repeat(K[None].astype(np.float32), num_copies, axis=0),
        orig_shape=np.repeat(np.array([[h0, w0]], np.int32), num_copies, axis=0),
    )
