"""Sequences: one camera for a whole video or folder of frames (`predict --shared-camera`).

A monocular model predicts the camera anew on every frame, and the metric scale of the
depth follows the focal it predicts: with a camera that wobbles from frame to frame, the
scale drifts along a video. The remedy (the one UniDepth's authors give) is to predict the
camera on some frames, take the median, and prompt every frame with it:

1. camera pass: the camera head runs on N frames spread evenly over the sequence (default
   all of them, batched); the sequence's K is the median of their fx, fy, cx, cy;
2. depth pass: every frame runs prompted with that K (a K from `--intrinsics` wins over it).

Frames stream through both passes (decoded one at a time, a bounded number in flight, outputs
written by background threads), so memory does not grow with the length of the video. A
video is read twice, once per pass; frames are never all held.

Frames come from a video file (OpenCV, in stream order) or from image files (a folder, a glob
or a list), sorted in natural order (`frame2` before `frame10`). All frames must share one size.
Outputs in `out/`: the per-frame files of `unidepth-jax predict` (`predict.write_outputs`),
`sequence.json` (the shared K, the spread of the per-frame predictions, the frames used),
`predict_summary.json`, and for a video `<stem>_depth.mp4`: the colourised depth on one
fixed colour scale (from the camera pass's depths) with its legend.
"""

from __future__ import annotations

import collections
import concurrent.futures as cf
import dataclasses
import queue
import re
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from unidepth_jax import predict as P
from unidepth_jax.inference import UniDepthV1

VIDEO_EXTENSIONS = frozenset(
    ".mp4 .m4v .mov .avi .mkv .webm .mpg .mpeg .wmv .flv .3gp .ogv .mts .ts".split()
)
SEQUENCE_NAME = "sequence"


class SequenceError(ValueError):
    """A sequence that cannot be processed as asked (the message says why and what to do)."""


def is_video(path: str | Path) -> bool:
    """Whether `path` names a file with a video extension."""
    return Path(path).suffix.lower() in VIDEO_EXTENSIONS and Path(path).is_file()


def natural_key(text: str) -> list:
    """Sort key that orders digit runs by value: frame2 < frame10."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)]


@dataclasses.dataclass
class Frame:
    """One frame: its position in the sequence, output name, pixels (None if unreadable)."""

    index: int
    name: str
    rgb: np.ndarray | None
    source: Path
    error: str | None = None


class VideoFrames:
    """Frames of a video file, decoded one at a time with OpenCV (RGB uint8)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise SequenceError(
                    f"{self.path}: OpenCV cannot open this video; re-encode it (e.g. ffmpeg -i "
                    f"{self.path.name} -c:v libx264 out.mp4) or extract its frames into a folder"
                )
            self.fps = float(cap.get(cv2.CAP_PROP_FPS)) or 0.0
            reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        finally:
            cap.release()
        # Containers without a frame count (some streams) are counted by decoding once.
        self._count = reported if reported > 0 else None

    @property
    def stem(self) -> str:
        """Name prefix of the outputs."""
        return self.path.stem

    def __len__(self) -> int:
        if self._count is None:
            cap = cv2.VideoCapture(str(self.path))
            n = 0
            while cap.grab():
                n += 1
            cap.release()
            self._count = n
        return self._count

    def __iter__(self) -> Iterator[Frame]:
        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                rgb = np.ascontiguousarray(bgr[..., ::-1]) if bgr.ndim == 3 else bgr
                yield Frame(i, f"{self.stem}_{i:06d}", rgb, self.path)
                i += 1
        finally:
            cap.release()

    def skip(self, keep: set[int]) -> Iterator[Frame]:
        """Frames whose index is in `keep`, the others grabbed but not decoded to RGB."""
        cap = cv2.VideoCapture(str(self.path))
        try:
            i, last = 0, max(keep, default=-1)
            while i <= last and cap.grab():
                if i in keep:
                    ok, bgr = cap.retrieve()
                    if ok:
                        rgb = np.ascontiguousarray(bgr[..., ::-1])
                        yield Frame(i, f"{self.stem}_{i:06d}", rgb, self.path)
                i += 1
        finally:
            cap.release()


class ImageFrames:
    """Image files as a sequence, in natural order of their paths."""

    def __init__(self, paths: Sequence[str | Path], stem: str = "frames"):
        self.paths = sorted((Path(p) for p in paths), key=lambda p: natural_key(str(p)))
        if not self.paths:
            raise SequenceError("no frames: the sequence has no image files")
        self.names = P.unique_names(self.paths, reserved=[P.SUMMARY_NAME, SEQUENCE_NAME])
        self.stem = stem
        self.fps = 0.0

    def __len__(self) -> int:
        return len(self.paths)

    def _frame(self, i: int) -> Frame:
        try:
            return Frame(i, self.names[i], P.read_image(self.paths[i]), self.paths[i])
        except P.ImageReadError as e:
            return Frame(i, self.names[i], None, self.paths[i], str(e) or "unreadable")

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self.paths)):
            yield self._frame(i)

    def skip(self, keep: set[int]) -> Iterator[Frame]:
        """Only the frames whose index is in `keep` (the others are not read)."""
        for i in sorted(keep):
            if i < len(self.paths):
                yield self._frame(i)


class ArrayFrames:
    """In-memory frames (tests, benchmarks): RGB arrays, optionally named."""

    def __init__(self, frames: Sequence[np.ndarray], names: Sequence[str] | None = None):
        self.frames = list(frames)
        n = len(self.frames)
        self.names = list(names) if names is not None else [f"frame_{i:06d}" for i in range(n)]
        self.stem = "frames"
        self.fps = 0.0

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        for i, rgb in enumerate(self.frames):
            yield Frame(i, self.names[i], rgb, Path(self.names[i]))

    def skip(self, keep: set[int]) -> Iterator[Frame]:
        """Only the frames whose index is in `keep`."""
        for i in sorted(keep):
            if i < len(self.frames):
                yield Frame(i, self.names[i], self.frames[i], Path(self.names[i]))


FrameSource = VideoFrames | ImageFrames | ArrayFrames


def open_sequence(inputs: Sequence[str | Path], recursive: bool = False) -> FrameSource:
    """One video file, or image files / folders / globs making one sequence."""
    videos = [p for p in inputs if is_video(p)]
    if videos:
        if len(inputs) > 1:
            raise SequenceError(
                f"a video is a sequence of its own: give one video per run, not {len(inputs)} "
                "inputs"
            )
        return VideoFrames(videos[0])
    files, missing = P.expand_inputs(inputs, recursive)
    if missing:
        raise SequenceError(f"no such file or no match: {', '.join(missing)}")
    if not files:
        raise SequenceError(f"no image files found in {' '.join(map(str, inputs))}")
    first = Path(inputs[0])
    return ImageFrames(files, stem=first.name if first.is_dir() else first.stem)


def spread_indices(num_frames: int, count: int | None) -> list[int]:
    """`count` frame indices spread evenly over 0..num_frames-1 (all if `count` is None or
    >= num_frames)."""
    if num_frames <= 0:
        return []
    if count is None or count >= num_frames:
        return list(range(num_frames))
    if count < 1:
        raise SequenceError(f"--camera-frames must be >= 1, got {count}")
    return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, count)})


# ---------------------------------------------------------------------------------------
# Streaming.
# ---------------------------------------------------------------------------------------

_DONE = object()


def _background(items: Iterable[Any], fn: Callable[[Any], Any], size: int) -> Iterator[Any]:
    """fn(item) for each item, computed one ahead in a thread; at most `size` results wait."""
    q: queue.Queue = queue.Queue(maxsize=max(1, size))
    stop = threading.Event()

    def produce() -> None:
        try:
            for item in items:
                if stop.is_set():
                    return
                out = fn(item)
                while not stop.is_set():
                    try:
                        q.put(("ok", out), timeout=0.1)
                        break
                    except queue.Full:
                        continue
        except BaseException as e:  # re-raised in the consumer
            q.put(("err", e))
            return
        q.put(("ok", _DONE))

    t = threading.Thread(target=produce, daemon=True)
    t.start()
    try:
        while True:
            kind, value = q.get()
            if kind == "err":
                raise value
            if value is _DONE:
                return
            yield value
    finally:
        stop.set()
        while t.is_alive():  # unblock a producer waiting on a full queue
            try:
                q.get(timeout=0.05)
            except queue.Empty:
                pass
        t.join()


def _batches(items: Iterable[Any], size: int) -> Iterator[list[Any]]:
    batch: list[Any] = []
    for x in items:
        batch.append(x)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


@dataclasses.dataclass
class Item:
    """A frame on its way through the device: prepared input plus what the writer needs."""

    frame: Frame
    prepared: P.Prepared | None
    rgb8: np.ndarray | None


def _rgb8(rgb: np.ndarray) -> np.ndarray:
    # Keep a decoded uint8 frame as is: the writer needs it, and a copy would double it.
    return rgb if rgb.dtype == np.uint8 and rgb.ndim == 3 else P.to_uint8(P.as_rgb_float(rgb))


class _SizeCheck:
    """All frames of a sequence must have one size (a shared K is in pixels)."""

    def __init__(self) -> None:
        self.hw: tuple[int, int] | None = None
        self.first: str | None = None

    def __call__(self, frame: Frame) -> None:
        hw = tuple(frame.rgb.shape[:2])
        if self.hw is None:
            self.hw, self.first = hw, frame.name
        elif hw != self.hw:
            raise SequenceError(
                f"frame {frame.name} is {hw[0]}x{hw[1]} but {self.first} is "
                f"{self.hw[0]}x{self.hw[1]}: a shared camera needs frames of one size (resize "
                "them, or predict them as separate images without --shared-camera)"
            )


def stream_predictions(
    predictor: P.Predictor,
    frames: Iterable[Frame],
    intrinsics: Callable[[Frame], np.ndarray | None] = lambda f: None,
    prefetch: int = 2,
    check: Callable[[Frame], None] | None = None,
    stats: dict[str, float] | None = None,
) -> Iterator[tuple[Item, dict[str, np.ndarray] | None, float]]:
    """(item, raw device output, device seconds per frame) per frame, in order.

    Unreadable frames come with raw None. Frames are read and prepared in a background
    thread, `prefetch` batches ahead; a frame whose K differs in kind (given or not) from the
    batch so far starts a new batch. `stats["compile_s"]` adds up the batches that compiled.
    """

    def prep(frame: Frame) -> Item:
        if frame.rgb is None:
            return Item(frame, None, None)
        if check is not None:
            check(frame)
        return Item(frame, predictor.prepare(frame.rgb, intrinsics(frame)), _rgb8(frame.rgb))

    size = predictor.batch_size if not predictor.exact else 1
    pending: list[Item] = []

    def flush() -> list[tuple[Item, dict[str, np.ndarray] | None, float]]:
        n_before, t0 = predictor.compiles, time.perf_counter()
        raws = predictor.run([it.prepared for it in pending])
        dt = time.perf_counter() - t0
        if stats is not None and predictor.compiles > n_before:
            stats["compile_s"] = stats.get("compile_s", 0.0) + dt
        out = [(it, raw, dt / len(pending)) for it, raw in zip(pending, raws)]
        pending.clear()
        return out

    for item in _background(frames, prep, prefetch * size):
        if item.prepared is None:
            yield from flush() if pending else ()
            yield item, None, 0.0
            continue
        if pending and item.prepared.key != pending[0].prepared.key:
            yield from flush()
        pending.append(item)
        if len(pending) == size:
            yield from flush()
    if pending:
        yield from flush()


# ---------------------------------------------------------------------------------------
# Pass 1: the shared camera.
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class CameraEstimate:
    """The sequence's K (median of per-frame predictions) and how much those varied."""

    K: np.ndarray  # (3, 3) in pixels of the frames
    frames: list[int]  # indices of the frames the camera was predicted on
    names: list[str]
    per_frame: np.ndarray  # (n, 4): fx, fy, cx, cy of each of those frames
    image_hw: tuple[int, int] | None
    depth_range: tuple[float, float] | None  # 1st / 99th percentile of their depths

    def spread(self) -> dict[str, dict[str, float]]:
        """Per parameter: median, mean, std, relative std, min, max, median abs deviation."""
        out = {}
        for j, k in enumerate(("fx", "fy", "cx", "cy")):
            v = self.per_frame[:, j].astype(np.float64)
            med = float(np.median(v))
            out[k] = {
                "median": med,
                "mean": float(v.mean()),
                "std": float(v.std()),
                "rel_std": float(v.std() / abs(med)) if med else float("nan"),
                "min": float(v.min()),
                "max": float(v.max()),
                "mad": float(np.median(np.abs(v - med))),
            }
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record (the `camera` entry of sequence.json)."""
        return {
            "source": f"median of the camera predicted on {len(self.frames)} frame(s)",
            "K": self.K.astype(float).tolist(),
            **{k: float(self.K[i, j]) for k, (i, j) in _PARAMS.items()},
            "frames_used": self.frames,
            "frame_names": self.names,
            "spread": self.spread(),
            "per_frame": [
                {"frame": i, "name": n, **dict(zip(_PARAMS, map(float, row)))}
                for i, n, row in zip(self.frames, self.names, self.per_frame)
            ],
        }


_PARAMS = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}


def _k_of(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)


def estimate_camera(
    predictor: P.Predictor,
    source: FrameSource,
    camera_frames: int | None = None,
    progress: bool = False,
    stats: dict[str, float] | None = None,
) -> CameraEstimate:
    """Predict the camera on `camera_frames` frames spread over `source`; their median K."""
    from tqdm import tqdm

    wanted = set(spread_indices(len(source), camera_frames))
    check = _SizeCheck()
    rng = np.random.default_rng(0)
    rows, idx, names, samples = [], [], [], []
    bar = tqdm(total=len(wanted), unit="frame", desc="camera", disable=not progress)
    stream = stream_predictions(predictor, source.skip(wanted), check=check, stats=stats)
    for item, raw, _ in stream:
        bar.update(1)
        if raw is None:  # unreadable: reported by the depth pass
            continue
        prep = item.prepared
        if predictor.exact:
            K = np.asarray(raw["intrinsics_pred"], np.float64)
            d = raw["depth"]
        else:
            K = prep.box.to_input(raw["intrinsics_pred"]).astype(np.float64)
            b, (h, w) = prep.box, predictor.net_hw
            d = raw["depth"][b.pad_top : h - b.pad_bottom, b.pad_left : w - b.pad_right]
        rows.append([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        idx.append(item.frame.index)
        names.append(item.frame.name)
        d = d[np.isfinite(d) & (d > 0)]
        if d.size:  # a bounded sample per frame for the video's colour scale
            samples.append(rng.choice(d, size=min(d.size, 4096), replace=False))
    bar.close()
    if not rows:
        raise SequenceError(
            "the camera could not be predicted on any frame (all of them unreadable)"
        )
    per_frame = np.asarray(rows, np.float64)
    K = _k_of(*np.median(per_frame, axis=0))
    pooled = np.concatenate(samples) if samples else np.zeros(0)
    rng_m = tuple(float(v) for v in np.percentile(pooled, [1, 99])) if pooled.size else None
    return CameraEstimate(K, idx, names, per_frame, check.hw, rng_m)


# ---------------------------------------------------------------------------------------
# Pass 2 and the files.
# ---------------------------------------------------------------------------------------


class DepthVideo:
    """Colourised depth frames on one fixed scale, with its legend, into an .mp4."""

    def __init__(self, path: Path, fps: float, image_hw: tuple[int, int], lo: float, hi: float):
        from unidepth_jax.viz import legend

        self.path, self.fps, self.lo, self.hi = path, fps, lo, hi
        # Small frames are enlarged (nearest, integer factor) so the legend stays legible.
        self.k = max(1, -(-240 // image_hw[0]))
        h, w = image_hw[0] * self.k, image_hw[1] * self.k
        self.legend = legend(h, lo, hi, footer="fixed scale")
        self.size = (w + self.legend.shape[1], h)
        # Even sizes: some decoders refuse odd ones.
        self.size = (self.size[0] + self.size[0] % 2, self.size[1] + self.size[1] % 2)
        self.writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, self.size)
        if not self.writer.isOpened():
            raise OSError(f"cv2 cannot write {path} (no mp4v encoder in this OpenCV build)")
        self.frames = 0

    def picture(self, depth: np.ndarray) -> np.ndarray:
        """The BGR video frame of one depth map (thread-safe)."""
        from unidepth_jax.viz import colorize, enlarge

        valid = np.isfinite(depth) & (depth > 0)
        img = enlarge(colorize(depth, valid, self.lo, self.hi), depth.shape[0] * self.k)
        img = np.concatenate([img, self.legend], axis=1)
        out = np.zeros((self.size[1], self.size[0], 3), np.uint8)
        out[: img.shape[0], : img.shape[1]] = img
        return out

    def write(self, picture: np.ndarray) -> None:
        """Append one frame (call in frame order)."""
        self.writer.write(picture)
        self.frames += 1

    def close(self) -> None:
        """Finish the file."""
        self.writer.release()


def predict_sequence(
    source: FrameSource,
    model: UniDepthV1,
    out_dir: str | Path,
    shared_camera: bool = True,
    camera_frames: int | None = None,
    intrinsics: P.IntrinsicsLookup | None = None,
    batch_size: int = 4,
    exact: bool = False,
    ply: bool = True,
    ply_stride: int = 1,
    viewer_points: int | None = None,
    depth_video: bool | None = None,
    workers: int = 2,
    progress: bool = True,
    checkpoint: str | None = None,
) -> P.Summary:
    """Predict every frame of `source` with one shared camera (or each its own) into `out_dir`.

    `intrinsics` (a `predict.parse_intrinsics` lookup, asked with the frame's file or the
    video's path) wins over the shared estimate; if it gives K for every frame, the camera
    pass is skipped. `depth_video` defaults to True for video sources.
    """
    from tqdm import tqdm

    lookup = intrinsics or (lambda _p: None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    is_vid = isinstance(source, VideoFrames)
    depth_video = is_vid if depth_video is None else depth_video
    predictor = P.Predictor(model, batch_size, exact)
    failures: list[tuple[str, str]] = []
    t_start = time.perf_counter()

    def failed(frame: Frame) -> None:
        failures.append((str(frame.source), frame.error or "unreadable"))

    if isinstance(source, ImageFrames):
        given_all = all(lookup(p) is not None for p in source.paths)
    else:
        given_all = lookup(getattr(source, "path", Path(""))) is not None
    if camera_frames is not None and not shared_camera:
        raise SequenceError("--camera-frames needs --shared-camera")
    estimate = None
    stats: dict[str, float] = {}
    if shared_camera and not given_all:
        estimate = estimate_camera(predictor, source, camera_frames, progress, stats=stats)

    def k_for(frame: Frame) -> np.ndarray | None:
        K = lookup(frame.source)
        if K is not None:
            return K
        return estimate.K if estimate is not None else None

    def source_of(frame: Frame) -> str:
        if lookup(frame.source) is not None:
            return "given"
        return "shared" if estimate is not None else "predicted"

    video = None
    n_total = len(source)
    bar = tqdm(total=n_total, unit="frame", desc="predict", disable=not progress)
    written = 0
    predicted: list[list[float]] = []  # the camera head's fx, fy, cx, cy on every frame
    check = _SizeCheck()
    n_frames = 0
    with cf.ThreadPoolExecutor(workers) as writers:
        writes: collections.deque = collections.deque()

        def collect(entry: tuple[Frame, cf.Future]) -> None:
            nonlocal written
            frame, fut = entry
            try:
                picture, k_pred = fut.result()
                written += 1
                predicted.append(k_pred)
                if video is not None and picture is not None:
                    video.write(picture)
            except Exception as e:  # a failed write fails that frame only
                failures.append((str(frame.source), f"writing outputs failed: {e}"))
            bar.update(1)

        try:
            stream = stream_predictions(predictor, source, k_for, check=check, stats=stats)
            for item, raw, dt in stream:
                n_frames += 1
                if raw is None:
                    failed(item.frame)
                    bar.update(1)
                    continue
                if depth_video and video is None:
                    hw = item.prepared.image_hw
                    lo, hi = estimate.depth_range if estimate and estimate.depth_range else (0, 0)
                    if not hi > lo:  # no camera pass: the first frame sets the scale
                        from unidepth_jax.viz import depth_range

                        lo, hi = depth_range(predictor.finish(item.prepared, raw).depth)
                    fps = source.fps if source.fps > 0 else 10.0
                    video = DepthVideo(out_dir / f"{source.stem}_depth.mp4", fps, hw, lo, hi)
                meta = {
                    "source": str(item.frame.source),
                    "frame_index": item.frame.index,
                    "checkpoint": checkpoint,
                    "mode": "exact" if exact else "network-shape batch",
                    "intrinsics_source": source_of(item.frame),
                    "timing_s": {"compute": round(dt, 4)},
                }
                job = (predictor, item, raw, out_dir, meta, ply, ply_stride, viewer_points, video)
                writes.append((item.frame, writers.submit(_write_frame, *job)))
                while len(writes) > 2 * max(batch_size, workers):
                    collect(writes.popleft())
            while writes:
                collect(writes.popleft())
        finally:  # a run stopped by a bad frame still leaves a playable video
            bar.close()
            if video is not None:
                video.close()
    seconds = time.perf_counter() - t_start
    shapes = sorted(
        f"{'x'.join(map(str, s))} {d}{' +K' if k else ''}" for s, d, k in predictor.signatures
    )
    summary = P.Summary(
        images=n_frames,
        written=written,
        failures=failures,
        seconds=seconds,
        compiles=predictor.compiles,
        device_shapes=shapes,
        compile_s=stats.get("compile_s", 0.0),
        out_dir=str(out_dir),
    )
    record: dict[str, Any] = {
        "input": str(getattr(source, "path", source.stem)),
        "kind": "video" if is_vid else "frames",
        "frames": n_frames,
        "written": written,
        "image_size": dict(zip(("height", "width"), check.hw)) if check.hw else None,
        "checkpoint": checkpoint,
        "camera_mode": "shared" if estimate else ("given" if given_all else "per-frame"),
    }
    if estimate is not None:
        record["camera"] = estimate.to_dict()
    elif given_all:
        record["camera"] = {"source": "given (--intrinsics)"}
    if predicted:
        # The camera head's prediction does not depend on the K prompt: this is how much the
        # per-frame camera varies over the whole sequence, whichever K was used.
        every = CameraEstimate(np.eye(3), [], [], np.asarray(predicted), None, None)
        record["predicted_camera_spread"] = {"frames": len(predicted), **every.spread()}
    if video is not None:
        record["depth_video"] = {
            "file": video.path.name,
            "frames": video.frames,
            "fps": video.fps,
            "colour_range_m": [video.lo, video.hi],
        }
    if is_vid:
        record["fps"] = source.fps
    record["seconds"] = round(seconds, 3)
    (out_dir / f"{SEQUENCE_NAME}.json").write_text(P.compact_json(record) + "\n")
    (out_dir / f"{P.SUMMARY_NAME}.json").write_text(P.compact_json(summary.to_dict()) + "\n")
    return summary


def _write_frame(
    predictor: P.Predictor,
    item: Item,
    raw: dict[str, np.ndarray],
    out_dir: Path,
    meta: dict[str, Any],
    ply: bool,
    ply_stride: int,
    viewer_points: int | None,
    video: DepthVideo | None,
) -> tuple[np.ndarray | None, list[float]]:
    """Finish one frame and write its files; its depth-video picture (None without a video)
    and the camera head's fx, fy, cx, cy."""
    t0 = time.perf_counter()
    pred = predictor.finish(item.prepared, raw)
    meta["timing_s"]["postprocess"] = round(time.perf_counter() - t0, 4)
    name = item.frame.name
    P.write_outputs(pred, item.rgb8, out_dir, name, meta, ply, ply_stride)
    if viewer_points:
        from unidepth_jax.viewer import write_viewer

        write_viewer(
            out_dir / f"{name}.html",
            item.rgb8,
            pred.depth,
            pred.points,
            pred.intrinsics,
            max_points=viewer_points,
            title=name,
            info={"source": meta["source"], "intrinsics": meta["intrinsics_source"]},
        )
    Kp = pred.intrinsics_pred
    k_pred = [float(Kp[0, 0]), float(Kp[1, 1]), float(Kp[0, 2]), float(Kp[1, 2])]
    return (video.picture(pred.depth) if video is not None else None), k_pred


# ---------------------------------------------------------------------------------------
# The command line (`unidepth-jax predict ... --shared-camera`).
# ---------------------------------------------------------------------------------------


def wants_sequence(args: Any) -> bool:
    """Whether `predict`'s arguments ask for sequence mode (--shared-camera, or a video)."""
    return bool(getattr(args, "shared_camera", False)) or any(map(is_video, args.inputs))


def open_from_args(args: Any) -> FrameSource:
    """The sequence `predict`'s arguments name (SequenceError on misuse)."""
    if args.camera_frames is not None and not args.shared_camera:
        raise SequenceError("--camera-frames needs --shared-camera")
    return open_sequence(args.inputs, args.recursive)


def run_from_args(
    args: Any, source: FrameSource, model: UniDepthV1, lookup: P.IntrinsicsLookup
) -> P.Summary:
    """`predict_sequence` with `predict`'s command-line arguments."""
    return predict_sequence(
        source,
        model,
        args.out,
        shared_camera=args.shared_camera,
        camera_frames=args.camera_frames,
        intrinsics=lookup,
        batch_size=args.batch,
        exact=args.exact,
        ply=not args.no_ply,
        ply_stride=args.ply_stride,
        viewer_points=args.viewer_points if args.viewer else None,
        workers=args.workers,
        progress=not args.no_progress,
        checkpoint=str(args.ckpt),
    )
