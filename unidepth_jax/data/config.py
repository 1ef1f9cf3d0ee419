"""The data pipeline's knobs: the `data` field of an experiment config (not `config.py`'s model).

`default_data_config()` is the official recipe (docs/official_behaviour.md §5) on the built-in
synthetic scenes; experiment files in `configs/` override fields, e.g.::

    config.data = default_data_config()
    config.data.global_batch_size = 2
    config.data.shape.mode = "fixed"
    config.data.shape.fixed_shapes = [(56, 70)]
    config.data.datasets = [dataset_entry("nyu", path="/data/nyu/sync", split_file="...")]
"""

from __future__ import annotations

from typing import Any

import ml_collections

# Defaults per reader kind; `dataset_entry` fills an entry from these.
_ENTRY_DEFAULTS: dict[str, dict[str, Any]] = {
    "synthetic": dict(
        scene="indoor",  # indoor | outdoor | mixed
        split="train",
        num_samples=100000,
        image_size=(240, 320),  # (h0, w0) of the rendered images
        hfov_deg=(40.0, 110.0),
        max_range=None,  # depth beyond it is 0 (default: 20 m indoor, 80 m outdoor)
        min_depth=0.01,
        max_depth=None,  # evaluation cap (default: max_range)
        # (lo, hi) degrees: cameras turned that far off the walls / the street, so that two
        # vanishing points are in view (a stronger field-of-view cue); None: the default views.
        oblique_deg=None,
        # Balls per scene resting on the floor / road (0: none, the default scenes): their
        # images elongate with the angle off the axis, a direct field-of-view cue.
        spheres=0,
        # Every ball's radius in metres, or a (lo, hi) range; None: 0.12-0.4 m indoors and
        # 0.3-0.8 m outdoors. One size shows each view's scale (docs/camera_learning.md §20).
        sphere_radius=None,
        # Keep rendered samples in memory (~100 KB each at 96x128): for a num_samples small
        # enough to be drawn several times in a run, each scene is rendered once.
        cache=False,
    ),
    "folder": dict(
        path="",
        split_file=None,  # one name per line; default root/split.txt or all of rgb/
        depth_scale=1000.0,
        min_depth=0.01,
        max_depth=1000.0,
        # A held-out part of the same folder (fine-tuning, configs/finetune.py): `holdout` of
        # the images, picked by a hash of their names, and which part this entry reads.
        holdout=0.0,
        part="all",  # all | train | heldout
    ),
    "nyu": dict(
        path="",
        split_file="",
        depth_path=None,  # default: path
        depth_scale=1000.0,
        eigen_crop=True,
        min_depth=0.005,
        max_depth=10.0,
    ),
    "kitti": dict(
        path="",  # raw KITTI root with <date>/<drive>_sync/image_02/data
        depth_path="",  # annotated depth root with <drive>_sync/proj_depth/groundtruth
        calib_path=None,  # default: path (raw KITTI keeps <date>/calib_cam_to_cam.txt)
        split_file="",
        crop="garg",  # garg | eigen | None
        precrop=True,  # bottom-centre 352x1216
        depth_scale=256.0,
        min_depth=0.05,
        max_depth=80.0,
    ),
}


def dataset_entry(kind: str, **overrides: Any) -> dict[str, Any]:
    """A complete dataset entry of `kind` (synthetic, folder, nyu, kitti) with overrides.

    Common fields: `name` (default: the kind, or synthetic_<scene>), `weight` (relative
    sampling mass when mixing), `si` (scale-invariant dataset flag for the depth loss).
    """
    if kind not in _ENTRY_DEFAULTS:
        raise ValueError(f"unknown dataset kind {kind!r}; choose from {sorted(_ENTRY_DEFAULTS)}")
    entry = dict(kind=kind, name=None, weight=1.0, si=False, **_ENTRY_DEFAULTS[kind])
    unknown = set(overrides) - set(entry)
    if unknown:
        raise ValueError(f"unknown fields {sorted(unknown)} for a {kind!r} dataset entry")
    entry.update(overrides)
    if entry["name"] is None:
        entry["name"] = f"synthetic_{entry['scene']}" if kind == "synthetic" else kind
    return entry


def default_data_config() -> ml_collections.ConfigDict:
    """The official training-data recipe on the built-in synthetic rooms and streets."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    # Samples per global batch, over all processes; each sample gives `num_copies` images,
    # so the model sees global_batch_size * num_copies images (official: 8 images = 4 x 2).
    c.global_batch_size = 4
    c.num_copies = 2
    c.shuffle = True
    # Grain parallelism: worker processes (0 = in-process) and in-process prefetch threads.
    c.num_workers = 0
    c.worker_buffer_size = 2
    c.read_threads = 1
    c.prefetch_buffer_size = 2
    # Bad files (missing, undecodable, wrong depth shape, non-finite K): raise DataError, or
    # replace by another sample of the same dataset and count it in batch["num_bad_skipped"].
    c.skip_bad_samples = False
    c.max_bad_skips = 20  # per sample, then DataError anyway
    # Views with fewer valid depth pixels are redrawn from another sample (official: 50),
    # counted in batch["num_rejected"]; after `max_rejections` the last draw is kept.
    c.min_valid_depth_pixels = 50
    c.max_rejections = 20
    # Official training keeps all depth > 0; set True to zero depth above each max_depth.
    c.cap_train_depth = False

    c.datasets = [
        dataset_entry("synthetic", scene="indoor"),
        dataset_entry("synthetic", scene="outdoor"),
    ]
    c.eval_datasets = [
        dataset_entry("synthetic", scene="indoor", split="val", num_samples=200),
        dataset_entry("synthetic", scene="outdoor", split="val", num_samples=200),
    ]

    # Per-batch network shape (docs/official_behaviour.md §5.2); see shapes.py for the three modes.
    c.shape = ml_collections.ConfigDict(
        dict(
            mode="continuous",  # continuous | buckets | fixed
            multiple=14,
            ratio_bounds=(0.66, 2.0),
            pixels_min=200000,
            pixels_max=400000,
            height_min=15,  # in units of `multiple`
            width_min=15,
            buckets=(),  # mode=buckets: allowed (H, W); empty = automatic 3x2 grid
            fixed_shapes=(),  # mode=fixed: allowed (H, W), one drawn per step
        )
    )

    # Augmentations (docs/official_behaviour.md §5.3-5.7), official probabilities.
    c.augment = ml_collections.ConfigDict(
        dict(
            crop_mode="official",  # official (ContextCrop) | paper (r ~ s^U[-1,1]) | none
            random_scale=2.0,
            shift_px=7,  # official: random shift of each window, pixels, both axes
            paper_x_shift=0.1,  # paper: x-translation ~ U[-t, t] image widths
            min_valid_fraction=0.5,
            max_fov_deg=150.0,
            max_attempts=100,
            ctx_decay=0.96,
            # half_pixel: exact with K; align_corners: the official depth sampling grid.
            depth_resample="half_pixel",
            flip_p=0.5,
            photometric=True,
            jitter=0.4,
            jitter_p=0.8,
            saturation_scale=0.5,  # official passes f / 2 as the saturation factor
            hue_scale=0.25,  # hue shift = (f - 1) * hue_scale
            gamma=0.2,
            gamma_p=0.8,
            blur_p=0.2,
            blur_sigma_min=0.1,
            blur_sigma_max=2.0,
            blur_kernel=13,
            grayscale_p=0.2,
            fillers=("noise", "minus4", "plus4", "zero"),
            filler_noise_std=2.0,
        )
    )
    return c


# ----------------------------------------------------------------------------------------
# Validation (train.py runs it before anything is built).
# ----------------------------------------------------------------------------------------


def check_number(
    config: Any, key: str, where: str, low: float, integer: bool, high: float | None = None
) -> None:
    """ValueError unless `c[key]` is a finite int (or number) in [low, high]."""
    v = config[key]
    ok = not isinstance(v, bool) and isinstance(v, int if integer else int | float)
    if not ok or not (low <= v < float("inf")) or (high is not None and v > high):
        kind = "an integer" if integer else "a number"
        bound = f"in [{low:g}, {high:g}]" if high is not None else f">= {low:g}"
        raise ValueError(f"{where}.{key} must be {kind} {bound}, got {v!r}")


def _shape_list(v: Any, where: str) -> None:
    try:
        ok = all(len(s) == 2 and all(type(x) is int and x >= 1 for x in s) for s in v)
    except TypeError:
        ok = False
    if not ok:
        raise ValueError(f"{where} must be a list of (H, W) pairs of positive integers, got {v!r}")


def validate_data_config(config: Any, where: str = "config.data") -> None:
    """Raise ValueError naming the first field of a data config that cannot work."""
    for key, low in dict(
        global_batch_size=1, num_copies=1, num_workers=0, worker_buffer_size=1, read_threads=0,
        prefetch_buffer_size=0, max_bad_skips=0, min_valid_depth_pixels=0, max_rejections=0,
    ).items():  # fmt: skip
        check_number(config, key, where, low, integer=True)
    for group in ("datasets", "eval_datasets"):
        entries = list(config[group])
        if group == "datasets" and not entries:
            raise ValueError(f"{where}.datasets is empty: add dataset_entry(...) items")
        for i, e in enumerate(entries):
            w = f"{where}.{group}[{i}]"
            if not hasattr(e, "keys"):
                raise ValueError(f"{w} must be a dataset_entry(...) dict, got {e!r}")
            if e.get("kind") not in _ENTRY_DEFAULTS:
                raise ValueError(
                    f"{w}.kind must be one of {sorted(_ENTRY_DEFAULTS)}, got {e.get('kind')!r}"
                )
            unknown = set(e) - {"kind", "name", "weight", "si", *_ENTRY_DEFAULTS[e["kind"]]}
            if unknown:
                raise ValueError(f"{w}: unknown fields {sorted(unknown)} for a {e['kind']!r} entry")
            e = {**_ENTRY_DEFAULTS[e["kind"]], "weight": 1.0, **e}
            if not _positive(e["weight"]):
                raise ValueError(f"{w}.weight must be > 0, got {e['weight']!r}")
            check_number(e, "min_depth", w, 0.0, integer=False)
            if e.get("max_depth") is not None:
                check_number(e, "max_depth", w, 0.0, integer=False)
                if e["max_depth"] <= e["min_depth"]:
                    raise ValueError(
                        f"{w}: max_depth {e['max_depth']} <= min_depth {e['min_depth']}"
                    )
            if "depth_scale" in e and not (_positive(e["depth_scale"])):
                raise ValueError(f"{w}.depth_scale must be > 0, got {e['depth_scale']!r}")
            if e["kind"] == "synthetic":
                check_number(e, "num_samples", w, 1, integer=True)
                _shape_list([e["image_size"]], f"{w}.image_size")
                from unidepth_jax.data.synthetic import (
                    _check_cache,
                    _check_oblique,
                    _check_sphere_radius,
                    _check_spheres,
                )

                try:
                    _check_oblique(e.get("oblique_deg"))
                    _check_spheres(e.get("spheres", 0))
                    _check_sphere_radius(e.get("sphere_radius"))
                    _check_cache(e.get("cache", False))
                except ValueError as err:
                    raise ValueError(f"{w}.{err}") from None
    s = config["shape"]
    if s["mode"] not in ("continuous", "buckets", "fixed"):
        raise ValueError(
            f"{where}.shape.mode must be continuous, buckets or fixed, got {s['mode']!r}"
        )
    for key in ("multiple", "pixels_min", "pixels_max", "height_min", "width_min"):
        check_number(s, key, f"{where}.shape", 1, integer=True)
    r = s["ratio_bounds"]
    if not (len(r) == 2 and _positive(r[0]) and _positive(r[1]) and r[0] <= r[1]):
        raise ValueError(
            f"{where}.shape.ratio_bounds must be (low, high), 0 < low <= high, got {r}"
        )
    _shape_list(s["buckets"], f"{where}.shape.buckets")
    _shape_list(s["fixed_shapes"], f"{where}.shape.fixed_shapes")
    if s["mode"] == "fixed" and not s["fixed_shapes"]:
        raise ValueError(f"{where}.shape.mode 'fixed' needs shape.fixed_shapes, e.g. [(56, 70)]")
    a = config["augment"]
    for key in ("flip_p", "jitter_p", "gamma_p", "blur_p", "grayscale_p", "min_valid_fraction"):
        check_number(a, key, f"{where}.augment", 0.0, integer=False, high=1.0)
    check_number(a, "random_scale", f"{where}.augment", 1.0, integer=False)  # in [1 / s, s]
    if not _positive(a["max_fov_deg"]):
        raise ValueError(f"{where}.augment.max_fov_deg must be > 0, got {a['max_fov_deg']!r}")
    for key in ("blur_sigma_min", "blur_sigma_max"):
        check_number(a, key, f"{where}.augment", 0.0, integer=False)
    check_number(a, "max_attempts", f"{where}.augment", 1, integer=True)
    check_number(a, "blur_kernel", f"{where}.augment", 1, integer=True)
    if a["blur_kernel"] % 2 == 0:
        raise ValueError(f"{where}.augment.blur_kernel must be odd, got {a['blur_kernel']}")


def _positive(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, int | float) and 0 < v < float("inf")
