"""Dataset readers: Grain random-access sources (`__len__`, `__getitem__`) over files on disk.

Every reader returns, per index, a dict with

    rgb        (H, W, 3) uint8                 the image, original resolution (after any
                                               dataset pre-crop, e.g. KITTI's 352x1216)
    depth      (H, W) float32 metres           0 = no measurement
    K          (3, 3) float32                  pinhole intrinsics in pixels of `rgb`
    eval_mask  (H, W) bool                     gt > 0, gt < max_depth, and the dataset's
                                               evaluation crop (docs/official_behaviour.md §7.2)
    dataset    str                             the dataset name
    min_depth, max_depth  float                the dataset's depth caps
    path       str                             the RGB file, for error messages and logs

Bad input raises `DataError` naming the file and what to do about it.

Generic folder format (`FolderDataset`)
---------------------------------------
::

    root/
      rgb/<name>.png|.jpg|.jpeg            8-bit RGB (any sub-folders under rgb/ are kept)
      depth/<name>.png                     single-channel 16-bit PNG, metres = value / depth_scale
        or depth/<name>.npy                float32 (H, W) metres
      intrinsics/<name>.txt|.npy|.json     per-image intrinsics, or
      intrinsics.txt|.npy|.json            one file for every image of the folder
      split.txt                            optional: one <name> per line (else all of rgb/)

`<name>` is the path under `rgb/` without its extension. In every depth format 0 means
invalid; non-finite depth is an error. An intrinsics file holds either a 3x3 matrix (9
numbers in row-major order; `.txt` whitespace separated, `.npy` shape (3, 3)), or the four
numbers fx fy cx cy (`.txt`/`.npy` shape (4,)); a `.json` file holds
{"fx":..., "fy":..., "cx":..., "cy":...} or {"K": [[...], [...], [...]]}.

NYUv2 (`NYUv2`), the BTS / "nyu_depth_v2" layout
------------------------------------------------
``root/<scene>/rgb_00045.jpg`` and ``root/<scene>/sync_depth_00045.png`` (16-bit, mm),
listed by a split file of ``rgb_path depth_path focal`` lines relative to ``root`` (a
leading "/" is ignored), e.g. BTS's ``nyudepthv2_test_files_with_gt.txt`` with
``root = .../official_splits/test``. K is the official NYU K (docs/official_behaviour.md §7.2); the
focal column is checked against it. Evaluation crop: Eigen, rows 45:H-9, cols 41:W-39 (45:471,
41:601 on 480x640).

KITTI (`KITTI`), the BTS Eigen layout
-------------------------------------
``rgb_root/<date>/<drive>_sync/image_02/data/<frame>.png`` (raw KITTI),
``depth_root/<drive>_sync/proj_depth/groundtruth/image_02/<frame>.png`` (annotated depth,
16-bit, metres = value / 256), listed by ``image_path depth_path focal`` lines (e.g.
``eigen_test_files_with_gt.txt``; lines whose depth is ``None`` have no ground truth and are
dropped and counted in `num_without_depth`). K is `P_rect_02` (or `P_rect_03` for
``image_03``) of ``calib_root/<date>/calib_cam_to_cam.txt`` (raw KITTI's per-date calibration;
`calib_root` defaults to `rgb_root`). Images and depth are first cropped bottom-centre to
352x1216 (docs/official_behaviour.md §7.1, K follows); evaluation crop `garg` (default) or `eigen`.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
# NYUv2 RGB intrinsics of the NYU toolbox, as the official code uses them
# (docs/official_behaviour.md §7.2).
NYU_K = np.array(
    [
        [518.85790117450188, 0.0, 325.58244941119034],
        [0.0, 519.46961112127485, 253.73616633400465],
        [0.0, 0.0, 1.0],
    ],
    np.float64,
)
KITTI_CROP = (352, 1216)


class DataError(ValueError):
    """A sample that cannot be used, with the file at fault and how to fix it."""


# ----------------------------------------------------------------------------------------
# File readers.
# ----------------------------------------------------------------------------------------


def is_truncated_jpeg(data: bytes) -> bool:
    """Whether a JPEG stream ends before its end-of-image marker (cv2 decodes it anyway,
    filling the missing rows with grey). Walks the marker segments to the first scan, so an
    EXIF thumbnail's own end marker is skipped; 0xFFD9 cannot occur inside scan data."""
    if data[:2] != b"\xff\xd8":
        return False
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return False  # not a marker stream this walk understands: cv2 judges
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
        elif marker == 0xDA:  # start of scan: the end marker must follow
            return data.find(b"\xff\xd9", i) < 0
        elif marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
        else:
            i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return True


def _imread(path: str, flags: int) -> np.ndarray | None:
    # Decode from memory: cv2.imread crashes on non-UTF-8 file names.
    try:
        # Not np.fromfile: it reports a read error (EIO, EINVAL) as an empty file.
        raw = Path(path).read_bytes()
    except OSError as e:
        raise DataError(f"{path}: cannot read the file ({e.strerror or e})") from None
    if is_truncated_jpeg(raw):
        raise DataError(f"{path}: truncated JPEG (no end-of-image marker); re-export it")
    data = np.frombuffer(raw, np.uint8)
    try:
        return cv2.imdecode(data, flags) if data.size else None
    except cv2.error as e:  # e.g. a header claiming more than cv2's 2^30 pixel limit
        reason = str(e).strip().splitlines()[-1][:200]
        raise DataError(f"{path}: cannot decode the image ({reason}); re-export it") from None


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an 8-bit image file."""
    path = str(path)
    if not os.path.isfile(path):
        raise DataError(f"{path}: RGB file not found; check the dataset root and split file")
    img = _imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise DataError(f"{path}: cannot decode the image; re-export it as PNG or JPEG")
    return np.ascontiguousarray(img[..., ::-1])


def read_depth(path: str | os.PathLike, depth_scale: float) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit PNG (value / depth_scale) or a float .npy."""
    path = str(path)
    if not os.path.isfile(path):
        raise DataError(f"{path}: depth file not found; check the depth root and split file")
    if path.endswith(".npy"):
        try:
            depth = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise DataError(
                f"{path}: cannot read the .npy depth ({e}); re-save with np.save"
            ) from e
        if not isinstance(depth, np.ndarray) or depth.dtype.kind not in "biuf":
            what = "an .npz archive" if not isinstance(depth, np.ndarray) else depth.dtype
            raise DataError(f"{path}: depth must be a float (H, W) array in metres, got {what}")
        if depth.ndim == 3 and depth.shape[-1] == 1:
            depth = depth[..., 0]
        if depth.ndim != 2:
            raise DataError(f"{path}: depth must be (H, W) metres, got shape {depth.shape}")
        depth = depth.astype(np.float32)
    else:
        raw = _imread(path, cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise DataError(f"{path}: cannot decode the depth PNG; store a 16-bit grayscale PNG")
        if raw.ndim != 2:
            raise DataError(
                f"{path}: depth PNG has {raw.shape[-1]} channels; store single-channel 16-bit"
            )
        if raw.dtype != np.uint16:
            raise DataError(
                f"{path}: depth PNG is {raw.dtype}, not 16-bit; store uint16 value = metres x "
                f"{depth_scale:g}"
            )
        depth = raw.astype(np.float32) / np.float32(depth_scale)
    if not np.isfinite(depth).all():
        raise DataError(f"{path}: depth has NaN/inf values; store 0 for missing depth")
    if (depth < 0).any():
        raise DataError(f"{path}: depth has negative values; store 0 for missing depth")
    return depth


def _k_from_numbers(values: np.ndarray, path: str) -> np.ndarray:
    values = np.asarray(values, np.float64).reshape(-1)
    if values.size == 9:
        K = values.reshape(3, 3)
    elif values.size == 4:
        fx, fy, cx, cy = values
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    else:
        raise DataError(
            f"{path}: intrinsics need 9 numbers (3x3 K) or 4 (fx fy cx cy), got {values.size}"
        )
    return K


def validate_intrinsics(K: np.ndarray, source: str) -> np.ndarray:
    """Check a 3x3 pinhole K (finite, positive focals, last row 0 0 1); returns float32."""
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise DataError(f"{source}: intrinsics must be 3x3, got shape {K.shape}")
    if not np.isfinite(K).all():
        raise DataError(f"{source}: intrinsics have NaN/inf entries; fix the calibration file")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{source}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[2], (0, 0, 1)):
        raise DataError(f"{source}: last row of K must be 0 0 1, got {K[2].tolist()}")
    if np.abs(K).max() > 1e12 or min(K[0, 0], K[1, 1]) < 1e-6:  # float32 rays stay finite
        raise DataError(f"{source}: intrinsics out of range (|entries| <= 1e12, focals >= 1e-6 px)")
    return K.astype(np.float32)


def read_intrinsics(path: str | os.PathLike) -> np.ndarray:
    """(3, 3) float32 K from a .txt, .npy or .json intrinsics file (see module docstring)."""
    path = str(path)
    if not os.path.isfile(path):
        raise DataError(f"{path}: intrinsics file not found")
    try:
        if path.endswith(".npy"):
            values = np.load(path, allow_pickle=False)
            if not isinstance(values, np.ndarray) or values.dtype.kind not in "biuf":
                raise DataError(
                    f"{path}: intrinsics .npy must hold numbers (a 3x3 K or fx fy cx cy)"
                )
            K = _k_from_numbers(values, path)
        elif path.endswith(".json"):
            with open(path) as f:
                obj = json.load(f)
            if "K" in obj:
                K = _k_from_numbers(np.asarray(obj["K"], np.float64), path)
            else:
                K = _k_from_numbers(np.array([obj[k] for k in ("fx", "fy", "cx", "cy")]), path)
        else:
            with warnings.catch_warnings():  # an empty file: reported below as 0 numbers
                warnings.simplefilter("ignore", UserWarning)
                values = np.loadtxt(path, dtype=np.float64, ndmin=1)
            K = _k_from_numbers(values, path)
    except (OSError, ValueError, KeyError, TypeError, EOFError, OverflowError) as e:
        if isinstance(e, DataError):
            raise
        raise DataError(f"{path}: cannot parse intrinsics ({e}); see the folder format") from e
    return validate_intrinsics(K, path)


def _check_shapes(rgb: np.ndarray, depth: np.ndarray, rgb_path: str, depth_path: str) -> None:
    if depth.shape != rgb.shape[:2]:
        raise DataError(
            f"{depth_path}: depth is {depth.shape[0]}x{depth.shape[1]} but the image {rgb_path} "
            f"is {rgb.shape[0]}x{rgb.shape[1]}; depth must be at the image's resolution"
        )


def check_depth_range(depth: np.ndarray, path: str, ds: Any) -> None:
    """DataError if the valid depth lies mostly outside [min_depth, max_depth]: a wrong unit
    (`depth_scale`) would otherwise train and evaluate on silently masked-out or scaled depth."""
    valid = depth[depth > 0]
    if not valid.size:
        return
    median = float(np.median(valid))
    if median > ds.max_depth or median < ds.min_depth:
        raise DataError(
            f"{path}: median depth {median:.4g} m lies outside [{ds.min_depth:g}, "
            f"{ds.max_depth:g}] m; is the depth unit right? (depth_scale={ds.depth_scale:g}: "
            "16-bit PNG value / depth_scale = metres, e.g. 1000 for millimetres; .npy in metres)"
        )


def _depth_mask(depth: np.ndarray, max_depth: float) -> np.ndarray:
    return (depth > 0) & (depth < max_depth)


def _read_split_lines(split_file: str | os.PathLike) -> list[list[str]]:
    split_file = str(split_file)
    if not os.path.isfile(split_file):
        raise DataError(f"{split_file}: split file not found")
    with open(split_file) as f:
        return [line.split() for line in f if line.strip() and not line.startswith("#")]


# ----------------------------------------------------------------------------------------
# Evaluation crops (docs/official_behaviour.md §7.2).
# ----------------------------------------------------------------------------------------


def eigen_crop_nyu(shape: tuple[int, int]) -> np.ndarray:
    """NYU Eigen/BTS evaluation crop of an (H, W) map: rows 45:H-9, cols 41:W-39."""
    h, w = shape
    mask = np.zeros((h, w), bool)
    mask[45 : h - 9, 41 : w - 39] = True
    return mask


def kitti_crop_mask(shape: tuple[int, int], crop: str | None = "garg") -> np.ndarray:
    """KITTI Garg or Eigen evaluation crop of an (H, W) map (all True for None)."""
    h, w = shape
    mask = np.zeros((h, w), bool)
    if crop is None:
        mask[:] = True
    elif crop == "garg":
        mask[
            int(0.40810811 * h) : int(0.99189189 * h), int(0.03594771 * w) : int(0.96405229 * w)
        ] = True
    elif crop == "eigen":
        mask[
            int(0.3324324 * h) : int(0.91351351 * h), int(0.03594771 * w) : int(0.96405229 * w)
        ] = True
    else:
        raise ValueError(f"KITTI crop must be 'garg', 'eigen' or None, not {crop!r}")
    return mask


# ----------------------------------------------------------------------------------------
# Readers.
# ----------------------------------------------------------------------------------------


class FolderDataset:
    """The generic folder format of the module docstring."""

    def __init__(
        self,
        root: str | os.PathLike,
        name: str = "folder",
        depth_scale: float = 1000.0,
        split_file: str | os.PathLike | None = None,
        min_depth: float = 0.01,
        max_depth: float = 1000.0,
    ) -> None:
        self.root = Path(root)
        self.name = name
        self.depth_scale = float(depth_scale)
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        rgb_dir = self.root / "rgb"
        if not rgb_dir.is_dir():
            raise DataError(f"{rgb_dir}: no rgb/ folder; see the folder format in readers.py")
        if split_file is None and (self.root / "split.txt").is_file():
            split_file = self.root / "split.txt"
        if split_file is not None:
            names = [line[0] for line in _read_split_lines(split_file)]
            self.rgb_paths = [self._find(rgb_dir, n, IMAGE_EXTS, "RGB") for n in names]
        else:
            files = sorted(p for p in rgb_dir.rglob("*") if p.suffix.lower() in IMAGE_EXTS)
            names = [str(p.relative_to(rgb_dir).with_suffix("")) for p in files]
            self.rgb_paths = [str(p) for p in files]
        if not names:
            raise DataError(f"{rgb_dir}: no images (.png/.jpg) found")
        self.names = names
        self.shared_K = None
        for ext in (".txt", ".npy", ".json"):
            if (self.root / f"intrinsics{ext}").is_file():
                self.shared_K = read_intrinsics(self.root / f"intrinsics{ext}")
                break

    @staticmethod
    def _find(folder: Path, name: str, exts: Sequence[str], what: str) -> str:
        for ext in exts:
            if (folder / f"{name}{ext}").is_file():
                return str(folder / f"{name}{ext}")
        raise DataError(f"{folder / name}.*: no {what} file with extension {'/'.join(exts)}")

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return f"FolderDataset({str(self.root)!r}, {len(self)} images)"

    def __getitem__(self, index: int) -> dict[str, Any]:
        name, rgb_path = self.names[index], self.rgb_paths[index]
        rgb = read_rgb(rgb_path)
        depth_path = self._find(self.root / "depth", name, (".png", ".npy"), "depth")
        depth = read_depth(depth_path, self.depth_scale)
        _check_shapes(rgb, depth, rgb_path, depth_path)
        check_depth_range(depth, depth_path, self)
        if self.shared_K is not None:
            K = self.shared_K
        else:
            K = read_intrinsics(
                self._find(self.root / "intrinsics", name, (".txt", ".npy", ".json"), "intrinsics")
            )
        return dict(
            rgb=rgb,
            depth=depth,
            K=K,
            eval_mask=_depth_mask(depth, self.max_depth),
            dataset=self.name,
            min_depth=self.min_depth,
            max_depth=self.max_depth,
            path=rgb_path,
        )


class NYUv2:
    """NYUv2 in the BTS layout with the official K and the Eigen crop (see module docstring)."""

    def __init__(
        self,
        root: str | os.PathLike,
        split_file: str | os.PathLike,
        name: str = "nyuv2",
        depth_root: str | os.PathLike | None = None,
        depth_scale: float = 1000.0,
        min_depth: float = 0.005,
        max_depth: float = 10.0,
        eigen_crop: bool = True,
    ) -> None:
        self.root = Path(root)
        self.depth_root = Path(depth_root) if depth_root is not None else self.root
        self.name = name
        self.depth_scale = float(depth_scale)
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.eigen_crop = eigen_crop
        self.items = []
        for fields in _read_split_lines(split_file):
            if len(fields) < 2:
                raise DataError(f"{split_file}: line {' '.join(fields)!r} is not 'rgb depth focal'")
            if len(fields) >= 3 and abs(float(fields[2]) - NYU_K[0, 0]) > 1.0:
                raise DataError(
                    f"{split_file}: focal {fields[2]} differs from the official NYU fx "
                    f"{NYU_K[0, 0]}; this reader expects the standard NYUv2 camera"
                )
            self.items.append((fields[0].lstrip("/"), fields[1].lstrip("/")))
        if not self.items:
            raise DataError(f"{split_file}: empty split file")

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        rgb_rel, depth_rel = self.items[index]
        rgb_path, depth_path = str(self.root / rgb_rel), str(self.depth_root / depth_rel)
        rgb = read_rgb(rgb_path)
        depth = read_depth(depth_path, self.depth_scale)
        _check_shapes(rgb, depth, rgb_path, depth_path)
        check_depth_range(depth, depth_path, self)
        mask = _depth_mask(depth, self.max_depth)
        if self.eigen_crop:
            mask &= eigen_crop_nyu(depth.shape)
        return dict(
            rgb=rgb,
            depth=depth,
            K=NYU_K.astype(np.float32),
            eval_mask=mask,
            dataset=self.name,
            min_depth=self.min_depth,
            max_depth=self.max_depth,
            path=rgb_path,
        )


def read_kitti_calibration(path: str | os.PathLike, key: str = "P_rect_02") -> np.ndarray:
    """(3, 3) K = P[:, :3] of the projection `key` in a KITTI calib_cam_to_cam.txt."""
    path = str(path)
    if not os.path.isfile(path):
        raise DataError(
            f"{path}: KITTI calibration not found; it ships with the raw data in each date "
            "folder (set calib_root to the folder holding <date>/calib_cam_to_cam.txt)"
        )
    with open(path) as f:
        for line in f:
            if line.startswith(key + ":"):
                values = np.array(line.split(":", 1)[1].split(), np.float64)
                if values.size != 12:
                    raise DataError(f"{path}: {key} has {values.size} numbers, expected 12")
                return validate_intrinsics(values.reshape(3, 4)[:, :3], f"{path} ({key})")
    raise DataError(f"{path}: no {key} entry")


class KITTI:
    """KITTI Eigen split in the BTS layout, with per-date calibration (see module docstring)."""

    def __init__(
        self,
        rgb_root: str | os.PathLike,
        depth_root: str | os.PathLike,
        split_file: str | os.PathLike,
        name: str = "kitti",
        calib_root: str | os.PathLike | None = None,
        crop: str | None = "garg",
        precrop: bool = True,
        depth_scale: float = 256.0,
        min_depth: float = 0.05,
        max_depth: float = 80.0,
    ) -> None:
        self.rgb_root, self.depth_root = Path(rgb_root), Path(depth_root)
        self.calib_root = Path(calib_root) if calib_root is not None else self.rgb_root
        self.name = name
        self.crop, self.precrop = crop, precrop
        kitti_crop_mask((4, 4), crop)  # validate early
        self.depth_scale = float(depth_scale)
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.items = []
        self.num_without_depth = 0
        for fields in _read_split_lines(split_file):
            if len(fields) < 2:
                raise DataError(f"{split_file}: line {' '.join(fields)!r} is not 'rgb depth focal'")
            if fields[1] == "None":
                self.num_without_depth += 1
                continue
            self.items.append((fields[0].lstrip("/"), fields[1].lstrip("/")))
        if not self.items:
            raise DataError(f"{split_file}: no lines with ground-truth depth")
        self._calib: dict[tuple[str, str], np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.items)

    def intrinsics(self, rgb_rel: str) -> np.ndarray:
        """Rectified K of the camera and date that `rgb_rel` belongs to (original image)."""
        date = rgb_rel.split("/")[0]
        key = "P_rect_03" if "/image_03/" in rgb_rel else "P_rect_02"
        if (date, key) not in self._calib:
            path = self.calib_root / date / "calib_cam_to_cam.txt"
            self._calib[(date, key)] = read_kitti_calibration(path, key)
        return self._calib[(date, key)]

    def __getitem__(self, index: int) -> dict[str, Any]:
        rgb_rel, depth_rel = self.items[index]
        rgb_path, depth_path = str(self.rgb_root / rgb_rel), str(self.depth_root / depth_rel)
        rgb = read_rgb(rgb_path)
        depth = read_depth(depth_path, self.depth_scale)
        _check_shapes(rgb, depth, rgb_path, depth_path)
        check_depth_range(depth, depth_path, self)
        K = self.intrinsics(rgb_rel).astype(np.float64)
        if self.precrop:
            ch, cw = KITTI_CROP
            h0, w0 = depth.shape
            if h0 < ch or w0 < cw:
                raise DataError(f"{rgb_path}: {h0}x{w0} is smaller than KITTI's 352x1216 crop")
            top, left = h0 - ch, int((w0 - cw) / 2)
            rgb = np.ascontiguousarray(rgb[top : top + ch, left : left + cw])
            depth = np.ascontiguousarray(depth[top : top + ch, left : left + cw])
            K[0, 2] -= left
            K[1, 2] -= top
        mask = _depth_mask(depth, self.max_depth) & kitti_crop_mask(depth.shape, self.crop)
        return dict(
            rgb=rgb,
            depth=depth,
            K=K.astype(np.float32),
            eval_mask=mask,
            dataset=self.name,
            min_depth=self.min_depth,
            max_depth=self.max_depth,
            path=rgb_path,
        )
