"""Grain training pipeline (mixing, shuffling, per-process shards, workers) and eval batching.

Training (`make_train_dataset` / `make_train_iterator`), one element per global step k:

1. per dataset d: indices 0..len-1, shuffled with a seed derived from (seed, d), repeated
   forever with a fresh shuffle each epoch, tagged (d, index);
2. `MapDataset.mix` with the entries' weights (uniform by default): Grain interleaves the
   datasets deterministically, so every global batch holds each dataset in proportion
   (with equal weights and a batch size divisible by the number of datasets, exactly
   equally: the paper's "each dataset uniformly represented in each batch");
3. `batch(global_batch_size)` of those references, then `map_with_index`: batch k keeps
   this process's contiguous block of `global_batch_size / process_count` references,
   draws the network shape `shape_for_step(seed, k)`, and loads and augments each sample
   with an RNG seeded by (seed, global slot k * global_batch_size + j). A batch is thus a
   pure function of (seed, k, process_index): independent of workers, prefetching and
   restarts, and the union over processes is the same global batch for any process count;
4. `to_iter_dataset` (+ `mp_prefetch` with `num_workers` worker processes).

The iterator is a `grain.DatasetIterator`: `get_state()` / `set_state()` and Orbax
checkpointing through `grain.checkpoint.CheckpointSave/CheckpointRestore` work as is.

Batch contract (n local samples, V = num_copies views each, views of sample p at rows
p * V .. p * V + V - 1; all images share one (H, W)):

    image          (nV, H, W, 3) float32   ImageNet-normalised, filler outside valid_mask
    depth          (nV, H, W) float32      metres, 0 = invalid
    depth_mask     (nV, H, W) bool         depth > 0 (inside valid_mask)
    valid_mask     (nV, H, W) bool         pixel comes from inside the original image
    K              (nV, 3, 3) float32      intrinsics of the view, network pixels
    flip           (nV,) bool              view was flipped horizontally (same for a pair)
    si             (nV,) bool              scale-invariant dataset flag
    dataset        (nV,) int32             index into the config's datasets list
    zoom           (nV,) float32           network pixels per original pixel
    crop_offset    (nV, 2) float32         (left, top) of the window, original pixels:
                                           u_net = (u_orig - left) * zoom, then u -> W - u
                                           if flipped (view_geometry.py)
    orig_K         (nV, 3, 3) float32      K of the original image
    orig_shape     (nV, 2) int32           (h0, w0) of the original image
    sample_index   (nV,) int64             index of the sample in its dataset
    num_bad_skipped (nV,) int32            bad files replaced before this sample
    num_rejected   (nV,) int32             draws rejected for too few valid depth pixels
"""

from __future__ import annotations

import logging
import zlib
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import grain
import numpy as np

from unidepth_jax.data import augment, readers, shapes
from unidepth_jax.data.readers import DataError
from unidepth_jax.data.synthetic import SyntheticScenes

log = logging.getLogger(__name__)

_SAMPLE_STREAM = 0x5A3D
_SHUFFLE_STREAM = 0x5F1E


def _plain(obj: Any) -> Any:
    """ConfigDicts and nested containers as plain dicts (picklable, hashable-free)."""
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    return obj


def process_info(
    process_index: int | None = None, process_count: int | None = None
) -> tuple[int, int]:
    """(process_index, process_count), defaulting to JAX's if JAX is importable, else (0, 1)."""
    if process_index is None or process_count is None:
        try:
            import jax
        except ImportError:
            jax = None
        if process_index is None:
            process_index = jax.process_index() if jax is not None else 0
        if process_count is None:
            process_count = jax.process_count() if jax is not None else 1
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    return int(process_index), int(process_count)


def build_source(entry: Mapping[str, Any], seed: int = 0) -> Any:
    """The random-access source a dataset entry (config.dataset_entry) describes."""
    kind = entry["kind"]
    if kind == "synthetic":
        return SyntheticScenes(
            scene=entry["scene"],
            split=entry["split"],
            num_samples=entry["num_samples"],
            seed=seed,
            image_size=tuple(entry["image_size"]),
            hfov_deg=tuple(entry["hfov_deg"]),
            max_range=entry["max_range"],
            min_depth=entry["min_depth"],
            max_depth=entry["max_depth"],
            name=entry["name"],
            oblique_deg=entry.get("oblique_deg"),
            spheres=entry.get("spheres", 0),
            sphere_radius=entry.get("sphere_radius"),
            cache=entry.get("cache", False),
        )
    if kind == "folder":
        folder = readers.FolderDataset(
            entry["path"],
            name=entry["name"],
            depth_scale=entry["depth_scale"],
            split_file=entry["split_file"],
            min_depth=entry["min_depth"],
            max_depth=entry["max_depth"],
        )
        return held_out_part(folder, entry.get("holdout", 0.0), entry.get("part", "all"))
    if kind == "nyu":
        return readers.NYUv2(
            entry["path"],
            entry["split_file"],
            name=entry["name"],
            depth_root=entry["depth_path"],
            depth_scale=entry["depth_scale"],
            min_depth=entry["min_depth"],
            max_depth=entry["max_depth"],
            eigen_crop=entry["eigen_crop"],
        )
    if kind == "kitti":
        return readers.KITTI(
            entry["path"],
            entry["depth_path"],
            entry["split_file"],
            name=entry["name"],
            calib_root=entry["calib_path"],
            crop=entry["crop"],
            precrop=entry["precrop"],
            depth_scale=entry["depth_scale"],
            min_depth=entry["min_depth"],
            max_depth=entry["max_depth"],
        )
    raise ValueError(f"unknown dataset kind {kind!r} (synthetic, folder, nyu, kitti)")


class Subset:
    """Random-access view of some indices of a source."""

    def __init__(self, source: Any, indices: Sequence[int], label: str) -> None:
        self.source, self.indices, self.label = source, list(indices), label
        if hasattr(source, "names"):
            self.names = [source.names[i] for i in self.indices]

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.source[self.indices[index]]

    def __repr__(self) -> str:
        return f"{self.label} part of {self.source!r}: {len(self)} images"


def holdout_indices(names: Sequence[str], fraction: float) -> list[int]:
    """Indices of the round(fraction * n) names (at least 1, at most n - 1) held out.

    The names with the smallest CRC32 are held out: a fixed, order-independent pick that
    spreads over the folder (and so over a sequence's frames) without a seed.
    """
    n = len(names)
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"holdout must be a fraction in (0, 1), got {fraction}")
    if n < 2:
        raise DataError(f"holdout needs at least 2 images to hold some out, the folder has {n}")
    k = min(max(1, round(fraction * n)), n - 1)
    order = sorted(range(n), key=lambda i: (zlib.crc32(names[i].encode()), names[i]))
    return sorted(order[:k])


def held_out_part(source: Any, fraction: float, part: str) -> Any:
    """`source` itself (part "all"), or its training or held-out part (`holdout_indices`)."""
    if part not in ("all", "train", "heldout"):
        raise ValueError(f"folder entry part must be all, train or heldout, not {part!r}")
    if part == "all":
        return source
    if not fraction:
        raise ValueError(f"part={part!r} needs holdout > 0 (the fraction held out)")
    held = set(holdout_indices(source.names, float(fraction)))
    keep = [i for i in range(len(source)) if (i in held) == (part == "heldout")]
    return Subset(source, keep, part)


def validate_sample(sample: Mapping[str, Any], where: str) -> None:
    """Raise DataError unless `sample` has uint8 RGB, matching (H, W) depth and finite K."""
    rgb, depth = sample["rgb"], sample["depth"]
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise DataError(f"{where}: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    if depth.shape != rgb.shape[:2]:
        raise DataError(
            f"{where}: depth shape {depth.shape} does not match the image {rgb.shape[:2]}"
        )
    if not np.isfinite(depth).all():
        raise DataError(f"{where}: depth has NaN/inf values; store 0 for missing depth")
    readers.validate_intrinsics(sample["K"], where)


class _Tag:
    """Picklable map index -> (dataset id, index)."""

    def __init__(self, dataset_id: int) -> None:
        self.dataset_id = dataset_id

    def __call__(self, index: int) -> tuple[int, int]:
        return self.dataset_id, int(index)


class TrainBatchBuilder:
    """Global step k and its batch of (dataset, index) references -> this process's batch."""

    def __init__(
        self,
        sources: Sequence[Any],
        entries: Sequence[Mapping[str, Any]],
        config: Mapping[str, Any],
        process_index: int,
        process_count: int,
    ) -> None:
        self.sources = list(sources)
        self.entries = [dict(e) for e in entries]
        self.c = _plain(config)
        self.process_index, self.process_count = process_index, process_count
        self.local_batch = self.c["global_batch_size"] // process_count

    def _load(self, d: int, index: int, rng: np.random.Generator, shape) -> dict[str, Any]:
        """Load and augment one sample; replace bad or too-empty samples as configured."""
        src, entry, c = self.sources[d], self.entries[d], self.c
        bad = rejected = 0
        while True:
            try:
                sample = src[index]
                validate_sample(sample, sample.get("path", f"{entry['name']}[{index}]"))
            except DataError as e:
                if not c["skip_bad_samples"]:
                    raise DataError(
                        f"{e} [dataset {entry['name']!r}, index {index}; set "
                        "data.skip_bad_samples=True to skip and count such samples]"
                    ) from e
                bad += 1
                log.warning("skipping bad sample %d of %s: %s", index, entry["name"], e)
                if bad > c["max_bad_skips"]:
                    raise DataError(
                        f"{entry['name']}: more than {c['max_bad_skips']} bad samples in a row; "
                        f"last: {e}"
                    ) from e
                index = int(rng.integers(len(src)))
                continue
            if c["cap_train_depth"] and sample.get("max_depth") is not None:
                sample = dict(sample)
                sample["depth"] = np.where(
                    sample["depth"] <= sample["max_depth"], sample["depth"], 0
                ).astype(np.float32)
            views = augment.make_views(sample, shape, rng, c["augment"], c["num_copies"])
            enough = views["depth_mask"].sum(axis=(1, 2)).min() >= c["min_valid_depth_pixels"]
            if enough or rejected >= c["max_rejections"]:
                break
            rejected += 1
            index = int(rng.integers(len(src)))
        v = c["num_copies"]
        views["si"] = np.full((v,), bool(entry["si"]))
        views["dataset"] = np.full((v,), d, np.int32)
        views["sample_index"] = np.full((v,), index, np.int64)
        views["num_bad_skipped"] = np.full((v,), bad, np.int32)
        views["num_rejected"] = np.full((v,), rejected, np.int32)
        return views

    def __call__(self, step: int, refs: Sequence[tuple[int, int]]) -> dict[str, np.ndarray]:
        c = self.c
        shape = shapes.shape_for_step(c["seed"], step, c["shape"])
        start = self.process_index * self.local_batch
        per_sample = []
        for j in range(start, start + self.local_batch):
            d, index = refs[j]
            slot = step * c["global_batch_size"] + j
            rng = np.random.default_rng([_SAMPLE_STREAM, c["seed"], slot])
            per_sample.append(self._load(int(d), int(index), rng, shape))
        return {k: np.concatenate([s[k] for s in per_sample]) for k in per_sample[0]}


def _allow_unparsed_absl_flags() -> None:
    """Let Grain's worker processes start outside `absl.app` (scripts, tests, notebooks).

    Grain 0.2.18 reads an absl flag when starting workers and fails with
    UnparsedFlagAccessError if flags were never parsed (google/grain#1355, fixed upstream
    after 0.2.18). Marking them parsed keeps every flag at its default; a program that
    parses its own flags (train.py under absl.app) is unaffected.
    """
    from absl import flags

    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()


def make_train_dataset(
    config: Mapping[str, Any],
    process_index: int | None = None,
    process_count: int | None = None,
    sources: Sequence[Any] | None = None,
) -> grain.IterDataset:
    """The training IterDataset of `config` (default_data_config) for one process."""
    c = _plain(config)
    pi, pc = process_info(process_index, process_count)
    if c["global_batch_size"] % pc:
        raise ValueError(
            f"data.global_batch_size={c['global_batch_size']} is not divisible by the "
            f"{pc} processes"
        )
    entries = list(c["datasets"])
    if not entries:
        raise ValueError("data.datasets is empty")
    if sources is None:
        sources = [build_source(e, c["seed"]) for e in entries]
    per_dataset = []
    for d, src in enumerate(sources):
        if len(src) == 0:
            raise DataError(f"dataset {entries[d]['name']!r} has no samples")
        ds = grain.MapDataset.range(len(src))
        if c["shuffle"]:
            seed = int(np.random.SeedSequence([_SHUFFLE_STREAM, c["seed"], d]).generate_state(1)[0])
            ds = ds.shuffle(seed=seed)
        per_dataset.append(ds.repeat().map(_Tag(d)))
    weights = [float(e["weight"]) for e in entries]
    refs = grain.MapDataset.mix(per_dataset, weights) if len(per_dataset) > 1 else per_dataset[0]
    builder = TrainBatchBuilder(sources, entries, c, pi, pc)
    batches = refs.batch(c["global_batch_size"], drop_remainder=True, batch_fn=list)
    batches = batches.map_with_index(builder)
    it_ds = batches.to_iter_dataset(
        grain.ReadOptions(
            num_threads=c["read_threads"], prefetch_buffer_size=c["prefetch_buffer_size"]
        )
    )
    if c["num_workers"] > 0:
        _allow_unparsed_absl_flags()
        it_ds = it_ds.mp_prefetch(
            grain.MultiprocessingOptions(
                num_workers=c["num_workers"], per_worker_buffer_size=c["worker_buffer_size"]
            )
        )
    return it_ds


def make_train_iterator(
    config: Mapping[str, Any],
    process_index: int | None = None,
    process_count: int | None = None,
) -> grain.DatasetIterator:
    """An iterator over this process's training batches, with get_state()/set_state()."""
    return iter(make_train_dataset(config, process_index, process_count))


def dataset_names(config: Mapping[str, Any]) -> list[str]:
    """Names of the training datasets, indexed by batch["dataset"]."""
    return [e["name"] for e in _plain(config)["datasets"]]


# ----------------------------------------------------------------------------------------
# Evaluation.
# ----------------------------------------------------------------------------------------


def make_eval_sources(config: Mapping[str, Any]) -> dict[str, Any]:
    """{name: source} for the config's eval_datasets."""
    c = _plain(config)
    return {e["name"]: build_source(e, c["seed"]) for e in c["eval_datasets"]}


def eval_batches(
    source: Any, batch_size: int = 1, limit: int | None = None, skip_bad: bool = False
) -> Iterator[dict[str, Any]]:
    """Batches of original-resolution samples, no augmentation, in index order.

    Consecutive samples of equal size are stacked: rgb (B, H, W, 3) uint8, depth and
    eval_mask (B, H, W), K (B, 3, 3), min_depth / max_depth (B,) float32, index (B,) int64,
    dataset and path (lists of B strings). A size change starts a new batch. Bad samples
    raise DataError, or with `skip_bad` are left out and counted in `num_bad_skipped` of the
    next batch.
    """
    n = len(source) if limit is None else min(limit, len(source))
    pending: list[tuple[int, dict[str, Any]]] = []
    skipped = 0

    def emit(items):
        nonlocal skipped
        out = {k: np.stack([s[k] for _, s in items]) for k in ("rgb", "depth", "eval_mask", "K")}
        out["K"] = out["K"].astype(np.float32)
        out["min_depth"] = np.array([s["min_depth"] for _, s in items], np.float32)
        out["max_depth"] = np.array([s["max_depth"] for _, s in items], np.float32)
        out["index"] = np.array([i for i, _ in items], np.int64)
        out["dataset"] = [s["dataset"] for _, s in items]
        out["path"] = [s.get("path", "") for _, s in items]
        out["num_bad_skipped"] = skipped
        skipped = 0
        return out

    for i in range(n):
        try:
            sample = source[i]
            validate_sample(sample, sample.get("path", f"{source!r}[{i}]"))
        except DataError:
            if not skip_bad:
                raise
            skipped += 1
            log.warning("eval: skipping bad sample %d of %r", i, source, exc_info=True)
            continue
        if pending and pending[0][1]["depth"].shape != sample["depth"].shape:
            yield emit(pending)
            pending = []
        pending.append((i, sample))
        if len(pending) == batch_size:
            yield emit(pending)
            pending = []
    if pending:
        yield emit(pending)
