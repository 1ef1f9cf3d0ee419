"""Batched prediction on image files: depth maps, point clouds and the camera (issue 7).

Design (one compile for any mix of image sizes). `infer_fn` compiles once per input shape,
so the host does what `infer` would do on the device before the network: it resizes each
image with the very same antialiased-bilinear weights (`geometry.linear_weights`) into the
region `Letterbox.fit` gives it and pads with the ImageNet mean colour, which is exactly 0
after normalisation, the official pad value. Every image thus reaches the device as a float
(B, H, W, 3) batch at the network shape (H, W), where the letterbox is the identity; the
network sees the same input as `infer` at the original size. On the way back the host crops
the pads and resizes the depth to the original size with the same weights, maps the
intrinsics back with the official scale `s` and pads, and back-projects at the original
resolution. Only float rounding separates this from `infer` (tests/test_predict.py measures
it). `exact=True` instead runs `infer` on each image at its own size (one compile per size).
Points always use the given K in image pixels, i.e. the fixed behaviour: a config with
`quirk_points_network_k` (parity mode) differs from this path, not from `exact=True`.

Images come in as RGB float32 in [0, 1]: 8-bit / 255, 16-bit / 65535, float clipped to [0, 1];
grayscale is repeated to 3 channels and alpha is dropped (not composited). Files are decoded
with cv2 including their EXIF orientation; given intrinsics are in pixels of the image as
displayed (after that rotation).

Outputs per image, `<out>/<name>_*` with `<name>` the file stem (made unique by a suffix):
`_depth_mm.png` uint16 millimetres (0 = invalid, clipped at 65535), `_depth.npy` float32
metres, `_depth_color.png` (TURBO on inverse depth with a legend in metres), `.ply` (binary,
x y z float32 + red green blue uchar per valid pixel, camera frame in metres: x right, y down,
z forward) and `.json` (sizes, intrinsics used and predicted, depth statistics, timing).
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import functools
import glob
import json
import os
import re
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import cv2
import jax.numpy as jnp
import numpy as np

from unidepth_jax import geometry, pixels
from unidepth_jax.data.readers import is_truncated_jpeg
from unidepth_jax.inference import IMAGENET_MEAN, Letterbox, UniDepthV1, build_infer_fn
from unidepth_jax.viz import colorize_depth

IMAGE_EXTENSIONS = frozenset(
    ".png .jpg .jpeg .jpe .bmp .dib .tif .tiff .webp .ppm .pgm .pnm .pbm .jp2 .ras .sr".split()
)
SUMMARY_NAME = "predict_summary"
# What `write_outputs` writes per image: `<name><suffix>`.
OUTPUT_SUFFIXES = ("_depth_mm.png", "_depth.npy", "_depth_color.png", ".ply", ".json")
FRAME = "camera frame, metres: x right, y down, z forward; pixel centres at (u + 0.5, v + 0.5)"


class ImageReadError(ValueError):
    """An input file that cannot be decoded as an image."""


# ---------------------------------------------------------------------------------------
# Reading images.
# ---------------------------------------------------------------------------------------


def as_rgb_float(img: np.ndarray) -> np.ndarray:
    """RGB(A)/gray uint8, uint16 or float array -> (H, W, 3) RGB float32 in [0, 1]."""
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[-1] == 1:
        img = img[..., 0]
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] not in (2, 3, 4):
        raise ImageReadError(f"expected a gray, RGB or RGBA image, got shape {img.shape}")
    if img.shape[-1] == 2:  # gray + alpha
        img = np.repeat(img[..., :1], 3, axis=-1)
    img = img[..., :3]
    if min(img.shape[:2]) == 0:
        raise ImageReadError(f"image is empty: shape {img.shape}")
    if img.dtype == np.uint8:
        return img.astype(np.float32) / np.float32(255)
    if img.dtype == np.uint16:
        return img.astype(np.float32) / np.float32(65535)
    if np.issubdtype(img.dtype, np.floating):
        out = img.astype(np.float32)
        if not np.all(np.isfinite(out)):
            raise ImageReadError("image contains NaN or Inf values")
        return np.clip(out, 0.0, 1.0)
    raise ImageReadError(f"unsupported image dtype {img.dtype} (need uint8, uint16 or float)")


def read_image(path: str | Path) -> np.ndarray:
    """Decode an image file to (H, W, 3) RGB float32 in [0, 1], EXIF orientation applied."""
    path = Path(path)
    try:
        # Not np.fromfile: it reports a read error (EIO, EINVAL) as an empty file.
        raw = path.read_bytes()
    except OSError as e:
        raise ImageReadError(f"cannot read file: {e.strerror or e}") from e
    if not raw:
        raise ImageReadError("empty file")
    if is_truncated_jpeg(raw):
        raise ImageReadError("truncated JPEG (no end-of-image marker): the file is incomplete")
    data = np.frombuffer(raw, np.uint8)
    # ANYDEPTH keeps 16 bits; ANYCOLOR keeps gray as gray and drops alpha. Unlike
    # IMREAD_UNCHANGED, these flags let cv2 apply the EXIF orientation.
    try:
        img = cv2.imdecode(data, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    except cv2.error as e:  # e.g. a header claiming more than cv2's 2^30 pixel limit
        raise ImageReadError(f"not a decodable image ({_cv2_reason(e)})") from None
    if img is None:
        raise ImageReadError("not a decodable image (cv2 could not read it)")
    if img.ndim == 3 and img.shape[-1] >= 3:
        img = img[..., 2::-1]  # BGR -> RGB
    return as_rgb_float(img)


def _cv2_reason(e: Exception) -> str:
    """The last line of a cv2.error: its assertion, without the C++ source location."""
    return str(e).strip().splitlines()[-1].split(") ")[-1][:200]


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """RGB float in [0, 1] -> uint8 (for point colours)."""
    return np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------
# Host resampling with the device's weights.
# ---------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=64)
def _band(n_in: int, n_out: int, antialias: bool) -> tuple[np.ndarray, np.ndarray]:
    # The dense (n_out, n_in) weights are banded; gathering the band keeps a 12 MP photo's
    # resize at ~10 taps per output instead of a 3000-wide dense matmul. float32 weights: the
    # host resize runs in float32, as the device's.
    idx, wt = geometry.band_of(geometry.linear_weights(n_in, n_out, antialias))
    return idx, wt.astype(np.float32)


def resize_linear(x: np.ndarray, size: tuple[int, int], antialias: bool = True) -> np.ndarray:
    """Host twin of `geometry.resize_bilinear` for (H, W[, C]) float arrays (same weights)."""
    x = np.asarray(x, np.float32)
    if tuple(x.shape[:2]) == tuple(size):
        return x
    # Height first, then width: the device's order.
    idx, wt = _band(x.shape[0], int(size[0]), antialias)
    extra = (None,) * (x.ndim - 1)
    y = wt[:, 0][(slice(None), *extra)] * x[idx[:, 0]]
    for k in range(1, idx.shape[1]):
        y += wt[:, k][(slice(None), *extra)] * x[idx[:, k]]
    idx, wt = _band(x.shape[1], int(size[1]), antialias)
    extra = (None,) * (x.ndim - 2)
    z = wt[None, :, 0][(slice(None), slice(None), *extra)] * y[:, idx[:, 0]]
    for k in range(1, idx.shape[1]):
        z += wt[None, :, k][(slice(None), slice(None), *extra)] * y[:, idx[:, k]]
    return z


def letterbox_image(rgb: np.ndarray, net_hw: tuple[int, int]) -> tuple[np.ndarray, Letterbox]:
    """(H0, W0, 3) RGB in [0, 1] -> (H, W, 3) network-shape input padded with the mean colour."""
    box = Letterbox.fit(rgb.shape[:2], net_hw)
    h, w = net_hw
    out = np.empty((h, w, 3), np.float32)
    out[...] = IMAGENET_MEAN
    rh, rw = box.resized
    # Clip: float rounding of the (non-negative, unit-sum) weights may step a hair past 1,
    # which would flip the batch-global value rule of `normalize_image`.
    x = np.clip(resize_linear(rgb, (rh, rw)), 0.0, 1.0)
    out[box.pad_top : box.pad_top + rh, box.pad_left : box.pad_left + rw] = x
    return out, box


# ---------------------------------------------------------------------------------------
# The predictor.
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class Prepared:
    """One image ready for the device, plus what maps the result back to it."""

    x: np.ndarray  # (H, W, 3) float32 in [0, 1]: network shape, or the image itself if exact
    image_hw: tuple[int, int]
    box: Letterbox | None  # None in exact mode
    K: np.ndarray | None  # given intrinsics (3, 3) in image pixels

    @property
    def key(self) -> tuple:
        """Items with equal keys can share one device call."""
        return (self.x.shape, self.K is not None)


@dataclasses.dataclass
class Prediction:
    """Depth (H, W) metres, points (H, W, 3), K used and predicted (3, 3), in image pixels."""

    depth: np.ndarray
    points: np.ndarray
    intrinsics: np.ndarray
    intrinsics_pred: np.ndarray
    intrinsics_given: bool


class Predictor:
    """Runs a `UniDepthV1` on prepared images in fixed-size batches (one compile per key)."""

    def __init__(self, model: UniDepthV1, batch_size: int = 4, exact: bool = False):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.model = model
        self.batch_size = batch_size
        self.exact = exact
        self.net_hw = tuple(model.config.image_shape)
        self.fn = build_infer_fn(model.config)
        self._cache_start = self.fn._cache_size()
        self.signatures: set[tuple] = set()

    @property
    def compiles(self) -> int:
        """Compiles of the jitted function since this predictor was made (0 if all cached)."""
        return self.fn._cache_size() - self._cache_start

    def prepare(self, rgb: np.ndarray, intrinsics: np.ndarray | None = None) -> Prepared:
        """Host preprocessing of one RGB image (any layout `as_rgb_float` takes); thread-safe."""
        rgb = as_rgb_float(rgb)
        hw = (int(rgb.shape[0]), int(rgb.shape[1]))
        K = None if intrinsics is None else geometry.check_intrinsics(intrinsics, hw=hw)
        if K is not None and K.shape != (3, 3):
            raise ValueError(f"intrinsics for one image must be (3, 3), got {K.shape}")
        if self.exact:
            return Prepared(rgb, hw, None, K)
        x, box = letterbox_image(rgb, self.net_hw)
        return Prepared(x, hw, box, K)

    def run(self, items: Sequence[Prepared]) -> list[dict[str, np.ndarray]]:
        """Device outputs for items sharing one key, in batches padded to `batch_size`."""
        if not items:
            return []
        if len({p.key for p in items}) != 1:
            raise ValueError("run() needs items with one key (shape, intrinsics given or not)")
        size = 1 if self.exact else self.batch_size
        out = []
        for i in range(0, len(items), size):
            out.extend(self._call(items[i : i + size], size))
        return out

    def _call(self, items: Sequence[Prepared], size: int) -> list[dict[str, np.ndarray]]:
        n = len(items)
        # Pad by repeating the last item: same shape, valid values, no extra compile.
        padded = list(items) + [items[-1]] * (size - n)
        x = np.stack([p.x for p in padded])
        K = None
        if items[0].K is not None:
            K = np.stack([p.K if self.exact else p.box.to_network(p.K) for p in padded])
        self.signatures.add((x.shape, str(x.dtype), K is not None))
        res = self.fn(self.model.params, jnp.asarray(x), None if K is None else jnp.asarray(K))
        keys = ("depth", "intrinsics_pred") if not self.exact else tuple(res)
        res = {k: np.asarray(res[k]) for k in keys}
        return [{k: v[i] for k, v in res.items()} for i in range(n)]

    def finish(self, item: Prepared, raw: dict[str, np.ndarray]) -> Prediction:
        """Host postprocessing of one device output back to the image's size; thread-safe."""
        given = item.K is not None
        if self.exact:
            return Prediction(
                raw["depth"], raw["points"], raw["intrinsics"], raw["intrinsics_pred"], given
            )
        b, (h, w) = item.box, self.net_hw
        d = raw["depth"][b.pad_top : h - b.pad_bottom, b.pad_left : w - b.pad_right]
        depth = resize_linear(d, item.image_hw, antialias=True)
        K_pred = b.to_input(raw["intrinsics_pred"])
        K_used = item.K if given else K_pred
        return Prediction(
            depth, pixels.backproject(depth, K_used, np.float32), K_used, K_pred, given
        )

    def predict(
        self, images: Sequence[np.ndarray], intrinsics: Sequence[np.ndarray | None] | None = None
    ) -> list[Prediction]:
        """Predict a list of RGB images of any sizes (optional per-image K) in input order."""
        Ks = list(intrinsics) if intrinsics is not None else [None] * len(images)
        if len(Ks) != len(images):
            raise ValueError(f"{len(Ks)} intrinsics for {len(images)} images")
        items = [self.prepare(im, K) for im, K in zip(images, Ks)]
        out: list[Prediction | None] = [None] * len(items)
        groups: dict[tuple, list[int]] = collections.defaultdict(list)
        for i, p in enumerate(items):
            groups[p.key].append(i)
        for idx in groups.values():
            for i, raw in zip(idx, self.run([items[i] for i in idx])):
                out[i] = self.finish(items[i], raw)
        return out


def predict_images(
    model: UniDepthV1,
    images: Sequence[np.ndarray],
    intrinsics: Sequence[np.ndarray | None] | None = None,
    batch_size: int = 4,
    exact: bool = False,
) -> list[Prediction]:
    """Depth, points and camera for RGB arrays of mixed sizes (see `Predictor`)."""
    return Predictor(model, batch_size, exact).predict(images, intrinsics)


# ---------------------------------------------------------------------------------------
# Inputs and intrinsics.
# ---------------------------------------------------------------------------------------


def _exists_as(p: Path, kind: str) -> bool:
    """p.is_file() / p.is_dir(), False instead of OSError (e.g. a name longer than NAME_MAX)."""
    try:
        return p.is_file() if kind == "file" else p.is_dir()
    except OSError:
        return False


def expand_inputs(
    inputs: Iterable[str | Path], recursive: bool = False
) -> tuple[list[Path], list[str]]:
    """Files named by paths, folders (image extensions only) and globs; and unmatched inputs."""
    files, missing, seen = [], [], set()

    def add(p: Path) -> None:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            files.append(p)

    for spec in inputs:
        p = Path(spec)
        if _exists_as(p, "file"):
            add(p)
        elif _exists_as(p, "dir"):
            found = p.rglob("*") if recursive else p.iterdir()
            for f in sorted(found):
                if f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS:
                    add(f)
        else:
            matches = sorted(glob.glob(str(spec), recursive=True))
            matched = [Path(m) for m in matches if _exists_as(Path(m), "file")]
            if not matched:
                missing.append(str(spec))
            for f in matched:
                add(f)
    return files, missing


def unique_names(
    paths: Sequence[Path], reserved: Iterable[str] = (), taken: Iterable[str] = ()
) -> list[str]:
    """Output name per path: its stem, with `_2`, `_3`... for stems seen before.

    `taken` are file names in the output folder that no output may overwrite (the inputs,
    when reading from and writing to one folder).
    """
    used = set(reserved)
    taken = set(taken)
    out = []
    for p in paths:
        name, k = p.stem, 1
        while name in used or any(f"{name}{s}" in taken for s in OUTPUT_SUFFIXES):
            k += 1
            name = f"{p.stem}_{k}"
        used.add(name)
        out.append(name)
    return out


def _inputs_in(files: Sequence[Path], out_dir: Path) -> set[str]:
    """Names of the input files that lie in `out_dir` itself."""
    out = out_dir.resolve()
    return {f.name for f in files if f.resolve().parent == out}


def _k_from_values(v: Any, where: str) -> np.ndarray:
    if isinstance(v, np.ndarray) and v.dtype.kind not in "iuf":  # complex would drop .imag
        raise ValueError(f"{where}: expected real numbers, got an array of dtype {v.dtype}")
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as e:
        raise ValueError(f"{where}: expected numbers (a 3x3 matrix or fx,fy,cx,cy): {e}") from None
    if a.size == 9:
        a = a.reshape(3, 3)
    elif a.size == 4:
        fx, fy, cx, cy = a.reshape(-1)
        a = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    if a.shape != (3, 3):
        raise ValueError(f"{where}: expected a 3x3 matrix or fx,fy,cx,cy, got shape {a.shape}")
    return geometry.check_intrinsics(a, name=f"intrinsics ({where})")


IntrinsicsLookup = Callable[[Path], "np.ndarray | None"]


def parse_intrinsics(spec: str | Path | None) -> IntrinsicsLookup:
    """`--intrinsics` -> lookup(path) -> K (3, 3) or None; raises ValueError on bad K.

    `spec` is `fx,fy,cx,cy` (pixels), or a file: a 3x3 `.npy`/`.txt`, or a `.json` holding a
    3x3 matrix / `[fx, fy, cx, cy]` / `{"fx":..,"fy":..,"cx":..,"cy":..}`, or mapping image
    names (path, file name or stem) to such values. Images missing from a mapping get None.
    """
    if spec is None:
        return lambda _p: None
    s = str(spec)
    path = Path(s)
    if not _exists_as(path, "file"):
        parts = s.split(",")
        if len(parts) == 4:
            try:
                vals = [float(v) for v in parts]
            except ValueError:
                vals = None
            if vals is not None:
                K = _k_from_values(vals, "fx,fy,cx,cy")
                return lambda _p: K
        raise ValueError(f"--intrinsics {s!r} is neither a file nor four numbers fx,fy,cx,cy")
    try:
        return _intrinsics_file(path, s)
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as e:
        # Decoding errors of np.load / json carry no file name; these do.
        raise ValueError(f"--intrinsics {s}: cannot read the file ({type(e).__name__}: {e})") from e


def _intrinsics_file(path: Path, s: str) -> IntrinsicsLookup:
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            data = np.load(path, allow_pickle=False)
        except ValueError as e:
            raise ValueError(f"--intrinsics {s}: not a numeric .npy file ({e})") from None
        if not isinstance(data, np.ndarray):  # an .npz archive under a .npy name
            raise ValueError(f"--intrinsics {s}: an .npz archive, expected one 3x3 array")
        K = _k_from_values(data, s)
        return lambda _p: K
    if suffix == ".json":
        data = json.loads(path.read_text())
        if isinstance(data, dict) and not {"fx", "fy", "cx", "cy"} <= set(data):
            table = {
                str(k): _k_from_values(_json_k(v, f"{s}[{k!r}]"), f"{s}[{k!r}]")
                for k, v in data.items()
            }

            def lookup(p: Path) -> np.ndarray | None:
                for key in (str(p), str(p.resolve()), p.name, p.stem):
                    if key in table:
                        return table[key]
                return None

            lookup.table = table  # type: ignore[attr-defined]
            return lookup
        K = _k_from_values(_json_k(data, s), s)
        return lambda _p: K
    try:
        vals = [float(v) for v in path.read_text().replace(",", " ").split()]
    except ValueError as e:
        raise ValueError(f"--intrinsics {s}: cannot parse numbers ({e})") from e
    K = _k_from_values(vals, s)
    return lambda _p: K


def _json_k(v: Any, where: str) -> Any:
    if isinstance(v, dict):
        try:
            return [v["fx"], v["fy"], v["cx"], v["cy"]]
        except KeyError as e:
            raise ValueError(f"{where}: intrinsics entry {v} lacks {e}") from e
    return v


# ---------------------------------------------------------------------------------------
# Writing outputs.
# ---------------------------------------------------------------------------------------


def valid_mask(depth: np.ndarray) -> np.ndarray:
    """Pixels with a finite, positive depth."""
    return np.isfinite(depth) & (depth > 0)


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """Depth in metres -> uint16 millimetres, 0 where invalid, clipped to 65535."""
    mm = np.where(valid_mask(depth), np.rint(np.nan_to_num(depth) * 1000.0), 0.0)
    return np.clip(mm, 0, 65535).astype(np.uint16)


PLY_DTYPE = np.dtype(
    [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
)


def write_ply(
    path: str | Path, points: np.ndarray, colors: np.ndarray, comments: Sequence[str] = ()
) -> None:
    """Binary little-endian PLY of (N, 3) float points and (N, 3) uint8 RGB colours."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    colors = np.asarray(colors, np.uint8).reshape(-1, 3)
    v = np.empty(len(points), PLY_DTYPE)
    for i, c in enumerate("xyz"):
        v[c] = points[:, i]
    for i, c in enumerate(("red", "green", "blue")):
        v[c] = colors[:, i]
    header = ["ply", "format binary_little_endian 1.0"]
    # The header is ASCII lines: escape other characters (file names) and line breaks.
    header += [
        "comment " + " ".join(display(c).encode("ascii", "backslashreplace").decode().split())
        for c in comments
    ]
    header += [
        f"element vertex {len(v)}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "end_header",
    ]
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(v.tobytes())


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Vertex properties of a PLY file (ascii or binary, vertex element only needed) by name."""
    raw = Path(path).read_bytes()
    end = raw.index(b"end_header") + len(b"end_header")
    end = raw.index(b"\n", end) + 1
    lines = raw[:end].decode("ascii").splitlines()
    if lines[0] != "ply":
        raise ValueError(f"{path} is not a PLY file")
    fmt, elements = None, []
    for line in lines[1:]:
        tok = line.split()
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "element":
            elements.append((tok[1], int(tok[2]), []))
        elif tok[0] == "property":
            if tok[1] == "list":
                raise ValueError("list properties are not supported")
            elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
    name, count, props = elements[0]
    if name != "vertex":
        raise ValueError(f"first element is {name!r}, expected 'vertex'")
    if fmt == "ascii":
        rows = np.loadtxt(raw[end:].decode("ascii").splitlines()[:count], ndmin=2)
        return {p: rows[:, i].astype(t) for i, (p, t) in enumerate(props)}
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}[fmt]
    dt = np.dtype([(p, order + t) for p, t in props])
    v = np.frombuffer(raw, dt, count=count, offset=end)
    return {p: v[p].copy() for p, _ in props}


def write_outputs(
    pred: Prediction,
    rgb8: np.ndarray,
    out_dir: str | Path,
    name: str,
    meta: dict[str, Any] | None = None,
    ply: bool = True,
    ply_stride: int = 1,
) -> dict[str, Any]:
    """Write the five per-image files for `pred`; returns the JSON record it wrote."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    depth = np.asarray(pred.depth, np.float32)
    files = {
        "depth_mm_png": f"{name}_depth_mm.png",
        "depth_npy": f"{name}_depth.npy",
        "depth_color_png": f"{name}_depth_color.png",
    }
    _imwrite(out_dir / files["depth_mm_png"], depth_to_mm(depth))
    np.save(out_dir / files["depth_npy"], depth)
    _imwrite(out_dir / files["depth_color_png"], colorize_depth(depth))
    valid = valid_mask(depth)
    n_points = 0
    if ply:
        files["ply"] = f"{name}.ply"
        sel = np.zeros_like(valid)
        sel[::ply_stride, ::ply_stride] = valid[::ply_stride, ::ply_stride]
        n_points = int(sel.sum())
        write_ply(
            out_dir / files["ply"],
            pred.points[sel],
            rgb8[sel],
            comments=[f"UniDepth V1 (unidepth-jax) points of {name}", FRAME],
        )
    d = depth[valid]
    record: dict[str, Any] = dict(meta or {})
    record.update(
        image_size={"height": int(depth.shape[0]), "width": int(depth.shape[1])},
        intrinsics=np.asarray(pred.intrinsics, float).tolist(),
        intrinsics_source=record.get("intrinsics_source")  # e.g. "shared" (sequence.py)
        or ("given" if pred.intrinsics_given else "predicted"),
        intrinsics_pred=np.asarray(pred.intrinsics_pred, float).tolist(),
        depth_m={
            "min": float(d.min()) if d.size else None,
            "median": float(np.median(d)) if d.size else None,
            "max": float(d.max()) if d.size else None,
            "valid_pixels": int(d.size),
        },
        ply_points=n_points,
        frame=FRAME,
        files=files,
    )
    record.setdefault("timing_s", {})["write"] = round(time.perf_counter() - t0, 4)
    (out_dir / f"{name}.json").write_text(compact_json(record) + "\n")
    return record


def compact_json(obj: Any) -> str:
    """Indented JSON with each innermost list (matrix row, shape) on one line."""
    text = json.dumps(obj, indent=2)
    return re.sub(r"\[([^\[\]{}\"]*)\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)


def prepare_out_dir(out_dir: str | Path) -> Path:
    """Create the output folder if missing and check that files can be written into it."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output folder {out} exists and is not a folder; choose another --out")
    probe = out / f".unidepth-write-test-{os.getpid()}-{threading.get_ident()}"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"output folder {out} is not writable: {e.strerror or e}") from None
    return out


def _imwrite(path: Path, img: np.ndarray) -> None:
    # Encode in memory: cv2's own file functions crash on non-UTF-8 names (issue 16).
    ok, buf = cv2.imencode(path.suffix, img)
    if not ok:
        raise OSError(f"cv2 could not encode {display(path)}")
    path.write_bytes(buf.tobytes())


def display(path: Any) -> str:
    """A path as printable text: bytes of non-UTF-8 names as \\xNN escapes."""
    return str(path).encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")


# ---------------------------------------------------------------------------------------
# Files in, files out, with reading and writing overlapping the device.
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class Summary:
    """What a `predict_files` run did."""

    images: int
    written: int
    failures: list[tuple[str, str]]
    seconds: float
    compiles: int
    device_shapes: list[str]
    compile_s: float
    out_dir: str

    @property
    def images_per_s(self) -> float:
        """Written images per second of wall time (reading to last write, compiles included)."""
        return self.written / self.seconds if self.seconds > 0 else 0.0

    @property
    def exit_code(self) -> int:
        """0 if every image was written, 1 if any failed."""
        return 1 if self.failures else 0

    def text(self) -> str:
        """Human-readable summary."""
        lines = [
            f"{self.images} images: {self.written} written, {len(self.failures)} failed, "
            f"{self.seconds:.2f} s, {self.images_per_s:.2f} images/s",
            f"{self.compiles} compile(s) ({self.compile_s:.1f} s in batches that compiled); "
            f"device shapes: {', '.join(self.device_shapes) or 'none'}",
            f"outputs in {display(self.out_dir)}",
        ]
        if self.failures:
            lines.append("failed:")
            lines += [f"  {display(p)}: {display(why)}" for p, why in self.failures]
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        d = dataclasses.asdict(self)
        d["failures"] = [{"path": p, "error": e} for p, e in self.failures]
        d["images_per_s"] = round(self.images_per_s, 4)
        d["exit_code"] = self.exit_code
        return d


def predict_files(
    inputs: Sequence[str | Path],
    model: UniDepthV1,
    out_dir: str | Path,
    intrinsics: str | Path | IntrinsicsLookup | None = None,
    batch_size: int = 4,
    exact: bool = False,
    recursive: bool = False,
    ply: bool = True,
    ply_stride: int = 1,
    workers: int = 2,
    progress: bool = True,
    checkpoint: str | None = None,
    viewer_points: int | None = None,
) -> Summary:
    """Predict every image named by `inputs` and write its files to `out_dir` (see module doc).

    Unreadable files are recorded as failures and skipped. Bad intrinsics and an output
    folder that is a file or not writable raise ValueError before anything runs.
    `viewer_points` also writes `<name>.html` (unidepth_jax/viewer.py) showing at most that
    many points.
    """
    from tqdm import tqdm

    lookup = intrinsics if callable(intrinsics) else parse_intrinsics(intrinsics)
    if ply_stride < 1:
        raise ValueError(f"ply_stride must be >= 1, got {ply_stride}")
    files, missing = expand_inputs(inputs, recursive)
    out_dir = prepare_out_dir(out_dir)
    names = unique_names(files, reserved=[SUMMARY_NAME], taken=_inputs_in(files, out_dir))
    failures: list[tuple[str, str]] = [(m, "no such file or no match") for m in missing]
    t_start = time.perf_counter()
    Ks = [lookup(p) for p in files]
    # One device signature per group (K given or not); input order within each group.
    groups = [
        [i for i, K in enumerate(Ks) if K is None],
        [i for i, K in enumerate(Ks) if K is not None],
    ]
    # Fewer images than the batch: a smaller batch computes no padding and still compiles once.
    batch_size = max(1, min(batch_size, max(len(g) for g in groups)))
    predictor = Predictor(model, batch_size, exact)
    step = 1 if exact else batch_size
    batches = [g[j : j + step] for g in groups for j in range(0, len(g), step)]

    def load(i: int) -> tuple[Prepared, np.ndarray, float]:
        t0 = time.perf_counter()
        rgb = read_image(files[i])
        return predictor.prepare(rgb, Ks[i]), to_uint8(rgb), time.perf_counter() - t0

    written = 0
    compile_s = 0.0
    bar = tqdm(total=len(files), unit="img", disable=not progress, desc="predict")
    bar_lock = threading.Lock()  # tqdm's counter increment itself is not locked

    def tick(_=None) -> None:
        with bar_lock:
            bar.update(1)

    with cf.ThreadPoolExecutor(workers) as readers, cf.ThreadPoolExecutor(workers) as writers:
        reads: collections.deque = collections.deque()
        writes: collections.deque = collections.deque()
        ahead = 2  # batches read ahead of the device

        def submit_reads(k: int) -> None:
            if k < len(batches):
                reads.append([(i, readers.submit(load, i)) for i in batches[k]])

        def collect_write(fut_i: tuple[int, cf.Future]) -> None:
            nonlocal written
            i, fut = fut_i
            try:
                fut.result()
                written += 1
            except Exception as e:  # a failed write fails that image only
                failures.append((str(files[i]), f"writing outputs failed: {e}"))

        for k in range(ahead):
            submit_reads(k)
        for k in range(len(batches)):
            submit_reads(k + ahead)
            ready = []
            for i, fut in reads.popleft():
                try:
                    ready.append((i, *fut.result()))
                except Exception as e:  # a reader error fails that file only
                    failures.append((str(files[i]), str(e) or type(e).__name__))
                    tick()
            if not ready:
                continue
            n_before = predictor.compiles
            t0 = time.perf_counter()
            raws = predictor.run([r[1] for r in ready])
            dt = time.perf_counter() - t0
            if predictor.compiles > n_before:
                compile_s += dt
            for (i, prep, rgb8, t_read), raw in zip(ready, raws):
                meta = {
                    "source": str(files[i]),
                    "checkpoint": checkpoint,
                    "mode": "exact" if exact else "network-shape batch",
                    "timing_s": {"read": round(t_read, 4), "compute": round(dt / len(ready), 4)},
                }
                job = (predictor, prep, raw, rgb8, out_dir, names[i], meta, ply, ply_stride)
                job += (viewer_points,)
                fut = writers.submit(_finish_write, *job)
                fut.add_done_callback(tick)
                writes.append((i, fut))
            # Bound the outputs held in memory.
            while len(writes) > 2 * max(step, workers):
                collect_write(writes.popleft())
        while writes:
            collect_write(writes.popleft())
    bar.close()
    seconds = time.perf_counter() - t_start
    shapes = sorted(
        f"{'x'.join(map(str, s))} {dt}{' +K' if k else ''}" for s, dt, k in predictor.signatures
    )
    summary = Summary(
        images=len(files) + len(missing),
        written=written,
        failures=failures,
        seconds=seconds,
        compiles=predictor.compiles,
        device_shapes=shapes,
        compile_s=compile_s,
        out_dir=str(out_dir),
    )
    (out_dir / f"{SUMMARY_NAME}.json").write_text(compact_json(summary.to_dict()) + "\n")
    return summary


def _finish_write(
    predictor: Predictor,
    prep: Prepared,
    raw: dict[str, np.ndarray],
    rgb8: np.ndarray,
    out_dir: Path,
    name: str,
    meta: dict[str, Any],
    ply: bool,
    ply_stride: int,
    viewer_points: int | None = None,
) -> dict[str, Any]:
    t0 = time.perf_counter()
    pred = predictor.finish(prep, raw)
    meta["timing_s"]["postprocess"] = round(time.perf_counter() - t0, 4)
    record = write_outputs(pred, rgb8, out_dir, name, meta, ply, ply_stride)
    if viewer_points:
        from unidepth_jax.viewer import write_viewer

        info = {"source": meta["source"], "intrinsics": record["intrinsics_source"]}
        write_viewer(
            out_dir / f"{name}.html", rgb8, pred.depth, pred.points, pred.intrinsics,
            max_points=viewer_points, title=name, info=info,
        )  # fmt: skip
    return record
