"""Bad configs and datasets, tried systematically: a valid object or a named error (issue 16).

Model configs with any field changed, experiment configs with wrong types and negative
sizes (a config that passes `validate_experiment` must then build its data pipeline and give
a batch), `train.py --config.x` overrides, and folder datasets with missing, corrupt,
mismatched and wrongly-scaled depth and K files of every malformed kind.
"""

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from _data_layouts import write_folder_dataset
from _fuzz import assert_named, examples, outcome
from hypothesis import event, example, given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from unidepth_jax import keymap
from unidepth_jax.config import ModelConfig, load_experiment, validate_experiment
from unidepth_jax.data import pipeline, readers
from unidepth_jax.data.readers import DataError

ROOT = Path(__file__).resolve().parent.parent


TINY = load_experiment(ROOT / "configs" / "tiny.py")
TINY_MODEL = TINY.model.to_dict()

wrong_value = st.one_of(
    st.integers(-3, 3),
    st.sampled_from([-1, 0, 10**6, 1.5, -0.5, float("nan"), float("inf"), True, "64", None]),
    st.lists(st.integers(-2, 80), max_size=5).map(tuple),
    st.dictionaries(st.sampled_from(["a", "kind"]), st.integers(0, 2), max_size=2),
)
MODEL_FIELDS = [
    ("image_shape",), ("matmul_dtype",), ("camera_stop_gradient",), ("quirk_sorted_token_grid",),
    ("encoder",), ("encoder", "kind"), ("encoder", "embed_dim"), ("encoder", "depth"),
    ("encoder", "num_heads"), ("encoder", "mlp_ratio"), ("encoder", "patch_size"),
    ("encoder", "img_size"), ("encoder", "output_idx"), ("encoder", "interpolate_offset"),
    ("decoder",), ("decoder", "hidden_dim"), ("decoder", "depths"), ("decoder", "num_heads"),
    ("decoder", "expansion"), ("decoder", "camera_pos_scale"), ("decoder", "camera_head"),
    ("decoder", "camera_grid"), ("decoder", "nonexistent"),
    ("nonexistent",),
]  # fmt: skip


def set_path(d: dict, path: tuple, value) -> dict:
    d = copy.deepcopy(d)
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return d


@examples(40)
@given(
    changes=st.lists(st.tuples(st.sampled_from(MODEL_FIELDS), wrong_value), min_size=1, max_size=2)
)
@example(changes=[(("encoder", "num_heads"), 0)])  # embed_dim % 0: ZeroDivisionError
@example(changes=[(("decoder", "hidden_dim"), 0)])  # passed validate, then shape errors
@example(changes=[(("encoder", "embed_dim"), "64")])  # "64" % 2: TypeError
@example(changes=[(("encoder", "patch_size"), -14)])
@example(changes=[(("encoder",), None)])  # dict(None): TypeError
@example(changes=[(("encoder", "output_idx"), 0)])  # tuple(int(v) for v in 0): TypeError
@example(changes=[(("image_shape",), {"a": 0})])  # int("a"): a message naming nothing
@example(changes=[(("encoder", "patch_size"), 3)])  # named "(patch size)", not the field
def test_model_config_any_change(changes):
    d = TINY_MODEL
    for path, value in changes:
        if isinstance(d.get(path[0]), dict) or len(path) == 1:
            d = set_path(d, path, value)
    try:
        cfg = ModelConfig.from_dict(d)
    except ValueError as e:
        assert_named(e, *{p[-1] for p, _ in changes}, "encoder", "decoder", "unknown", "mapping")
        outcome(e)
        return
    outcome(None)
    shapes = keymap.param_shapes(cfg)  # a config that validates builds its model
    assert shapes and all(min(s, default=1) >= 1 for s in shapes.values())


EXPERIMENT_FIELDS = [
    "total_steps", "grad_accum_steps", "log_every", "eval_every", "eval_images",
    "eval_batch_size", "checkpoint_every", "keep_checkpoints", "optimizer.lr",
    "optimizer.warmup_fraction", "optimizer.b1", "ema.every", "ema.decay", "loss.depth_weight",
    "data.global_batch_size", "data.num_copies", "data.max_rejections",
    "data.min_valid_depth_pixels", "data.shape.mode", "data.shape.multiple",
    "data.shape.fixed_shapes", "data.shape.ratio_bounds", "data.augment.flip_p",
    "data.augment.random_scale", "data.augment.blur_kernel", "data.augment.max_attempts",
    "data.datasets", "model.image_shape",
]  # fmt: skip


def get_config(config, dotted: str):
    node = config
    for k in dotted.split("."):
        node = node[k]
    return node


def set_config(config, dotted: str, value) -> None:
    *parents, leaf = dotted.split(".")
    node = config
    for k in parents:
        node = node[k]
    node[leaf] = value


def same_type(v) -> st.SearchStrategy:
    """Wrong values of the field's own type (the CLI refuses other types itself)."""
    if isinstance(v, bool):
        return st.booleans()
    if isinstance(v, int):
        return st.one_of(st.integers(-3, 3), st.sampled_from([-1, 0, 1000]))
    if isinstance(v, float):
        return st.one_of(st.floats(-2, 2), st.sampled_from([-0.5, 0.0, 1.5, 1e9, float("nan")]))
    if isinstance(v, str):
        return st.sampled_from(["", "fixed", "buckets", "continuous", "nope"])
    return st.lists(st.tuples(st.integers(-2, 80), st.integers(-2, 80)), max_size=2).map(tuple)


@examples(30)
@given(data=st.data(), field=st.sampled_from(EXPERIMENT_FIELDS))
@example(data=None, field="data.global_batch_size")  # -1: grain's "batch_size must be positive"
@example(data=None, field="eval_every")  # -1: a negative period
@example(data=None, field="ema.every")  # -1; 0 would be step % 0
@example(data=None, field="data.shape.fixed_shapes")  # ((-1, -1),)
@example(data=None, field="data.datasets")  # ((-1, -1),): entries that are not dicts
@example(data=None, field="data.shape.ratio_bounds")  # ((-1, -1),): "not enough values to unpack"
@example(data=None, field="data.augment.random_scale")  # 0.0: 1 / 0 in ContextCrop; < 1 too
@example(data=None, field="data.augment.blur_kernel")  # 2: a cv2.error in the Gaussian blur
def test_experiment_config_any_change(data, field):
    config = copy.deepcopy(TINY)
    old = get_config(config, field)
    pinned = ((-1, -1),) if isinstance(old, tuple | list) else 0.0 if isinstance(old, float) else -1
    pinned = {"data.augment.blur_kernel": 2}.get(field, pinned)
    value = data.draw(same_type(old)) if data is not None else pinned
    try:
        set_config(config, field, value)
    except (TypeError, ValueError):
        event("refused by ml_collections (type)")
        return  # the CLI reports a type change as a flag error
    try:
        validate_experiment(config)
    except ValueError as e:
        event("named error")
        assert_named(e, field.split(".")[-1], "config")
        return
    event("valid")
    if isinstance(value, int | float) and value >= 100:
        return  # a legitimately huge batch or step count: not run here
    # It validated: the data pipeline must then build and deliver a batch.
    config.data.datasets = [dict(d, num_samples=8) for d in config.data.datasets]
    batch = next(pipeline.make_train_iterator(config.data, 0, 1))
    assert np.isfinite(batch["image"]).all()


def test_train_cli_overrides(tmp_path):
    """An unknown key and a negative size on train.py's command line: one line each.

    (Wrong types are absl's own flag errors; every other field is covered in-process by
    test_experiment_config_any_change.)"""
    cases = {
        "--config.data.global_batchsize=2": "no such config field 'global_batchsize'",
        "--config.data.global_batch_size=-1": "config.data.global_batch_size must be",
    }
    for arg, match in cases.items():
        wd = tmp_path / "wd"
        r = subprocess.run(
            [sys.executable, str(ROOT / "train.py"), f"--config={ROOT / 'configs' / 'tiny.py'}",
             f"--workdir={wd}", arg],
            capture_output=True, text=True, timeout=300, env={**os.environ, "JAX_PLATFORMS": "cpu"},
        )  # fmt: skip
        assert r.returncode != 0 and match in r.stderr, (arg, r.stderr[-2000:])
        assert "Traceback" not in r.stderr, (arg, r.stderr[-2000:])
        assert not wd.exists(), arg  # nothing was started


# ---------------------------------------------------------------------------------------
# Folder datasets.
# ---------------------------------------------------------------------------------------

DEPTH_DEFECTS = [
    None, "missing", "wrong_size", "millimetres_as_metres", "nan", "negative", "corrupt",
    "rgb8", "gray8", "npy_truncated", "npy_strings", "npy_3d", "empty",
]  # fmt: skip
K_DEFECTS = [None, "missing", "text", "json_any", "npy_any", "values", "empty"]

k_numbers = st.lists(
    st.sampled_from([0.0, -30.0, 30.0, 12.0, 1.0, float("nan"), float("inf"), 1e300]), max_size=12
)
json_any = st.recursive(
    st.one_of(st.none(), st.booleans(), st.floats(), st.integers(-5, 5), st.text(max_size=3)),
    lambda kids: (
        st.lists(kids, max_size=9)
        | st.dictionaries(st.sampled_from(["fx", "fy", "cx", "cy", "K"]), kids, max_size=5)
    ),
    max_leaves=15,
)


def npy_bytes(arr: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


@st.composite
def defect(draw):
    """(target: rgb|depth|K, kind, payload) for one of the dataset's samples."""
    target = draw(st.sampled_from(["rgb", "depth", "K"]))
    if target == "rgb":
        return target, draw(st.sampled_from(["missing", "corrupt", "empty", "truncated"])), None
    if target == "depth":
        return target, draw(st.sampled_from(DEPTH_DEFECTS)), None
    kind = draw(st.sampled_from(K_DEFECTS))
    payload = {
        "text": lambda: draw(st.text(max_size=30)).encode("utf-8", "surrogatepass"),
        "json_any": lambda: json.dumps(draw(json_any)).encode(),
        "npy_any": lambda: npy_bytes(
            draw(
                hnp.arrays(
                    st.sampled_from([np.float64, np.int32, np.complex64, "U3"]),
                    st.sampled_from([(3, 3), (4,), (2, 2), (), (3, 4)]),
                )
            )
        ),  # fmt: skip
        "values": lambda: " ".join(map(str, draw(k_numbers))).encode(),
    }.get(kind, lambda: None)()
    return target, kind, payload


def apply_defect(root: Path, name: str, target: str, kind: str, payload: bytes | None) -> None:
    if kind is None:
        return
    if target == "rgb":
        p = root / "rgb" / f"{name}.png"
        data = p.read_bytes()
        p.unlink()
        if kind != "missing":
            p.write_bytes(
                {"corrupt": b"\x89PNG garbage", "empty": b"", "truncated": data[:60]}[kind]
            )
        return
    if target == "depth":
        p = root / "depth" / f"{name}.png"
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        p.unlink()
        npy = p.with_suffix(".npy")
        if kind == "wrong_size":
            cv2.imwrite(str(p), d[:-1])
        elif kind == "millimetres_as_metres":
            np.save(npy, d.astype(np.float32))  # mm values in a metres .npy
        elif kind in ("nan", "negative"):
            m = d.astype(np.float32) / 1000
            m[0, 0] = np.nan if kind == "nan" else -1.0
            np.save(npy, m)
        elif kind == "corrupt":
            p.write_bytes(b"\x89PNG not really")
        elif kind == "rgb8":
            cv2.imwrite(str(p), np.zeros((*d.shape, 3), np.uint8))
        elif kind == "gray8":
            cv2.imwrite(str(p), (d // 256).astype(np.uint8))
        elif kind == "npy_truncated":
            npy.write_bytes(npy_bytes(d.astype(np.float32))[:100])
        elif kind == "npy_strings":
            np.save(npy, np.full(d.shape, "x"))
        elif kind == "npy_3d":
            np.save(npy, np.zeros((*d.shape, 2), np.float32))
        elif kind == "empty":
            p.write_bytes(b"")
        return
    p = root / "intrinsics" / f"{name}.txt"
    p.unlink()
    if kind in ("text", "values"):
        p.write_bytes(payload)
    elif kind == "json_any":
        p.with_suffix(".json").write_bytes(payload)
    elif kind == "npy_any":
        p.with_suffix(".npy").write_bytes(payload)
    elif kind == "empty":
        p.with_suffix(".npy").write_bytes(b"")


@examples(40)
@given(defects=st.lists(defect(), min_size=1, max_size=3))
@example(defects=[("depth", "millimetres_as_metres", None)])  # was used as 1000x deeper depth
@example(defects=[("depth", "npy_truncated", None)])
@example(defects=[("depth", "npy_strings", None)])  # astype(float32): a bare ValueError
@example(defects=[("K", "empty", None)])  # np.load of 0 bytes: EOFError
@example(defects=[("K", "npy_any", npy_bytes(np.array(["1", "2"])))])
@example(defects=[("rgb", "truncated", None)])
@example(defects=[("K", "values", b"30.0 30.0 0.0 1e+300")])  # cy = inf as float32
def test_folder_dataset_any_defect(tmp_path_factory, defects):
    root = tmp_path_factory.mktemp("ds")
    write_folder_dataset(root, n=3)
    names = readers.FolderDataset(root).names
    bad = set()
    for i, (target, kind, payload) in enumerate(defects):
        if kind is not None:
            apply_defect(root, names[i], target, kind, payload)
            bad.add(names[i])
    try:
        ds = readers.FolderDataset(root, depth_scale=1000.0, max_depth=20.0)
    except DataError as e:
        assert_named(e, str(root))
        outcome(e)
        return
    for i in range(len(ds)):
        try:
            s = ds[i]
        except ValueError as e:
            assert isinstance(e, DataError) and ds.names[i] in bad, (i, repr(e))
            assert_named(e, str(root / "rgb" / ds.names[i]), str(root / "depth" / ds.names[i]),
                         str(root / "intrinsics" / ds.names[i]))  # fmt: skip
            outcome(e)
            continue
        outcome(None)
        h, w = s["rgb"].shape[:2]
        assert s["rgb"].dtype == np.uint8 and s["rgb"].shape == (h, w, 3)
        assert s["depth"].shape == s["eval_mask"].shape == (h, w)
        assert np.isfinite(s["depth"]).all() and (s["depth"] >= 0).all()
        valid = s["depth"][s["depth"] > 0]  # in metres: the unit is right
        assert not valid.size or ds.min_depth <= np.median(valid) <= ds.max_depth
        K = s["K"].astype(np.float64)
        assert K.shape == (3, 3) and np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0
        pipeline.validate_sample(s, s["path"])


def test_folder_dataset_non_utf8_names(tmp_path):
    """File names that are not UTF-8: cv2.imread crashed the process on them (issue 16)."""
    write_folder_dataset(tmp_path, n=1)
    odd = os.fsdecode(b"\xff\xfe")
    for sub, ext in (("rgb", ".png"), ("depth", ".png"), ("intrinsics", ".txt")):
        (tmp_path / sub / "seq0" / f"000000{ext}").rename(tmp_path / sub / "seq0" / f"{odd}{ext}")
    ds = readers.FolderDataset(tmp_path)
    assert ds.names == [f"seq0/{odd}"]
    s = ds[0]
    assert s["rgb"].shape == (24, 32, 3) and s["depth"].shape == (24, 32)


def test_truncated_jpeg_is_a_data_error(tmp_path):
    """cv2 decodes a JPEG cut short (grey rows); the reader refuses it by its missing EOI."""
    img = np.random.default_rng(5).integers(0, 256, (9, 1, 3), dtype=np.uint8)
    full = cv2.imencode(".jpg", img)[1].tobytes()
    assert cv2.imdecode(np.frombuffer(full[:-2], np.uint8), cv2.IMREAD_COLOR) is not None
    (tmp_path / "cut.jpg").write_bytes(full[:-2])
    (tmp_path / "full.jpg").write_bytes(full)
    with pytest.raises(DataError, match="cut.jpg: truncated JPEG"):
        readers.read_rgb(tmp_path / "cut.jpg")
    assert readers.read_rgb(tmp_path / "full.jpg").shape == (9, 1, 3)
