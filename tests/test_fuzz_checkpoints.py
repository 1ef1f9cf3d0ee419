"""Bad checkpoints, tried systematically: every load ends in params or a named error (issue 16).

safetensors files with damaged headers and data, official folders whose keys, shapes, dtypes
or config.json were changed, config and weights of different architectures, converted Orbax
folders with a file missing or corrupted, and training workdirs with no checkpoint yet. All
on the tiny fixtures (no compile: nothing here runs the model).
"""

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from _fuzz import assert_named, examples, outcome
from conftest import fixture_path
from flax import traverse_util
from hypothesis import example, given
from hypothesis import strategies as st

from unidepth_jax import checkpoints, formats, keymap
from unidepth_jax.formats import CheckpointError

json_value = st.recursive(
    st.one_of(
        st.none(), st.booleans(), st.floats(), st.integers(-(2**70), 2**70), st.text(max_size=4)
    ),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4)
    ),
    max_leaves=12,
)


def load_error(path: Path, *needles: str) -> str | None:
    """checkpoints.load(path): None if it loaded, else the named error's message."""
    try:
        checkpoints.load(path)
    except ValueError as e:
        outcome(e)
        return assert_named(e, *needles)
    outcome(None)
    return None


# ---------------------------------------------------------------------------------------
# safetensors files.
# ---------------------------------------------------------------------------------------


def safetensors_bytes(header: object, data: bytes, n: int | None = None) -> bytes:
    blob = json.dumps(header).encode() if not isinstance(header, bytes) else header
    return struct.pack("<Q", len(blob) if n is None else n) + blob + data


GOOD_HEADER = {
    "a": {"dtype": "F32", "shape": [2, 3], "data_offsets": [0, 24]},
    "b": {"dtype": "I64", "shape": [1], "data_offsets": [24, 32]},
}
GOOD_DATA = np.arange(6, dtype="<f4").tobytes() + np.array([7], "<i8").tobytes()

entry_field = st.sampled_from(["dtype", "shape", "data_offsets"])
field_value = st.one_of(
    json_value,
    st.sampled_from(["F32", "F16", "BF16", "U8", "Q4", "f32"]),
    st.lists(st.integers(-3, 40), max_size=3),
    st.just([True, 2]),
    st.just([2.0, 3.0]),
)


@st.composite
def damaged_safetensors(draw):
    """(bytes, what): a small safetensors file with one kind of damage."""
    kind = draw(st.sampled_from(["field", "header", "length", "truncate", "junk", "not_json"]))
    header = json.loads(json.dumps(GOOD_HEADER))
    data, n, raw = GOOD_DATA, None, None
    if kind == "field":
        header[draw(st.sampled_from(["a", "b"]))][draw(entry_field)] = draw(field_value)
    elif kind == "header":
        header = draw(json_value)
    elif kind == "length":
        n = draw(st.one_of(st.integers(0, 400), st.integers(0, 2**64 - 1)))
    elif kind == "truncate":
        full = safetensors_bytes(header, data)
        return full[: draw(st.integers(0, len(full) - 1))], kind
    elif kind == "junk":
        return draw(st.binary(max_size=64)), kind
    else:
        raw = draw(st.binary(min_size=1, max_size=30))
    return safetensors_bytes(raw if raw is not None else header, data, n), kind


@examples(100)
@given(f=damaged_safetensors())
@example(f=(safetensors_bytes([1, 2], GOOD_DATA), "header"))  # list header: AttributeError
@example(f=(safetensors_bytes({"a": 5}, GOOD_DATA), "header"))  # entry not a dict: TypeError
@example(f=(safetensors_bytes({"a": {"dtype": "F32"}}, GOOD_DATA), "field"))  # KeyError
@example(
    f=(
        safetensors_bytes({"a": {"dtype": "F32", "shape": [2], "data_offsets": [0]}}, b"\0" * 8),
        "field",
    )
)  # data_offsets of one number: "not enough values to unpack"
@example(
    f=(
        safetensors_bytes(
            {"a": {"dtype": "F32", "shape": [-1, 2], "data_offsets": [0, 8]}}, b"\0" * 8
        ),
        "field",
    )
)  # a negative dimension
@example(
    f=(
        safetensors_bytes({"a": {"dtype": "F32", "shape": [2], "data_offsets": [8, 0]}}, b"\0" * 8),
        "field",
    )
)  # end before start
@example(
    f=(
        safetensors_bytes(
            {"a": {"dtype": ["F32"], "shape": [2], "data_offsets": [0, 8]}}, b"\0" * 8
        ),
        "field",
    )
)
def test_read_safetensors_any_damage(tmp_path_factory, f):
    data, _ = f
    path = tmp_path_factory.mktemp("st") / "model.safetensors"
    path.write_bytes(data)
    try:
        tensors = formats.read_safetensors(path)
        arrays = {k: t[...] for k, t in tensors.items()}
    except ValueError as e:
        assert isinstance(e, CheckpointError), repr(e)
        assert_named(e, str(path))
        outcome(e)
        return
    outcome(None)
    for k, t in tensors.items():  # what loads is what the header declares
        assert arrays[k].shape == t.shape and arrays[k].dtype == t.dtype


# ---------------------------------------------------------------------------------------
# Official folders: keys, shapes, dtypes, config.json.
# ---------------------------------------------------------------------------------------


_SD = {}


def official_sd() -> dict:
    """The tiny_a state dict, read once (not a fixture: hypothesis would print it on failure)."""
    if not _SD:
        path = fixture_path("tiny_a", "model.safetensors")
        _SD.update({k: v[...] for k, v in formats.read_safetensors(path).items()})
    return _SD


KEYS = sorted(k for k in formats.read_safetensors(fixture_path("tiny_a", "model.safetensors")))


@st.composite
def state_dict_change(draw):
    """(what, key, detail): one change to the tiny_a state dict."""
    what = draw(st.sampled_from(["rename", "delete", "extra", "shape", "dtype", "scalar"]))
    key = draw(st.sampled_from(KEYS))
    if what == "rename":
        detail = draw(st.sampled_from([key + "_x", key.replace(".", "_", 1), key.upper(), "x"]))
    elif what == "shape":
        detail = (draw(st.integers(0, 3)), draw(st.sampled_from([-1, 1])))
    elif what == "dtype":
        detail = draw(st.sampled_from([np.float16, np.float64, np.int32, np.uint8, np.bool_]))
    else:
        detail = None
    return what, key, detail


@examples(20)
@given(change=state_dict_change())
@example(change=("rename", "pixel_decoder.depth_layer.layers_16.0.q.weight", "x"))
@example(change=("shape", "pixel_encoder.pos_embed", (1, 1)))  # off by one
@example(change=("dtype", "pixel_encoder.cls_token", np.int32))  # ints: was cast silently
@example(change=("rename", "pixel_encoder.mask_token", "pixel_encoder_mask_token"))
def test_official_folder_any_key_change(tmp_path_factory, change):
    what, key, detail = change
    sd = dict(official_sd())
    v = sd[key]
    if what == "rename":
        sd[detail] = sd.pop(key)
    elif what == "delete":
        del sd[key]
    elif what == "extra":
        sd["pixel_decoder.unknown_extra.weight"] = np.zeros(3, np.float32)
    elif what == "shape":
        axis, d = detail
        axis = min(axis, v.ndim - 1) if v.ndim else 0
        shape = list(v.shape) or [1]
        shape[axis] = max(0, shape[axis] + d)
        sd[key] = np.zeros(shape, v.dtype)
    elif what == "dtype":
        sd[key] = v.astype(detail)
    else:
        sd[key] = np.float32(0)
    d = tmp_path_factory.mktemp("off")
    shutil.copy(fixture_path("tiny_a", "config.json"), d / "config.json")
    formats.write_safetensors(d / "model.safetensors", sd)
    try:
        checkpoints.load(d)
    except keymap.CheckpointMismatchError as e:
        # A renamed unused tensor (mask_token) is reported under its new, unknown name.
        renamed = [detail] if what == "rename" else []
        assert_named(e, key, "pixel_decoder.unknown_extra", *renamed)
        outcome(e)
        return
    outcome(None)
    # Loads: a float dtype change, or a tensor V1 never reads deleted (register_tokens).
    benign = what == "delete" and key in keymap.UNUSED_OFFICIAL_KEYS
    assert benign or (what == "dtype" and np.issubdtype(detail, np.floating)), f"{change} loaded"


CONFIG_PATHS = [
    ("model", "pixel_encoder", "name"),
    ("model", "pixel_encoder", "embed_dim"),
    ("model", "pixel_encoder", "depth"),
    ("model", "pixel_encoder", "num_heads"),
    ("model", "pixel_encoder", "output_idx"),
    ("model", "pixel_decoder", "hidden_dim"),
    ("model", "pixel_decoder", "depths"),
    ("model", "num_heads"),
    ("model", "expansion"),
    ("model", "name"),
    ("data", "image_shape"),
    ("model",),
    ("model", "pixel_encoder"),
]


@examples(40)
@given(
    path=st.sampled_from(CONFIG_PATHS),
    value=st.one_of(
        json_value, st.integers(-70, 70), st.sampled_from(["dinov2_vitl14", "convnext_large"])
    ),
    delete=st.booleans(),
)
@example(path=("model", "pixel_encoder", "num_heads"), value=0, delete=False)  # embed_dim % 0
@example(path=("model", "pixel_decoder", "hidden_dim"), value=0, delete=False)  # passed validate
@example(path=("model", "pixel_encoder", "embed_dim"), value="64", delete=False)  # str % int
@example(path=("model", "pixel_encoder", "name"), value="dinov2_vitl14", delete=False)
@example(path=("data", "image_shape"), value=[-56, 70], delete=False)
@example(path=("model", "pixel_encoder", "name"), value=None, delete=False)  # AttributeError
@example(path=("model", "pixel_encoder"), value=[], delete=False)
def test_official_config_any_change(tmp_path_factory, path, value, delete):
    cfg = json.loads(fixture_path("tiny_a", "config.json").read_text())
    node = cfg
    for k in path[:-1]:
        node = node[k]
    if delete:
        node.pop(path[-1], None)
    else:
        node[path[-1]] = value
    d = tmp_path_factory.mktemp("cfg")
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "model.safetensors").symlink_to(fixture_path("tiny_a", "model.safetensors").resolve())
    # A changed architecture that still parses must then fail on the weights it lacks.
    load_error(d, "config", "missing", "unknown", "checkpoint (")


@pytest.mark.parametrize("config, weights", [("tiny_a", "tiny_c"), ("tiny_c", "tiny_a")])
def test_config_and_weights_of_different_architectures(tmp_path, config, weights):
    shutil.copy(fixture_path(config, "config.json"), tmp_path / "config.json")
    (tmp_path / "model.safetensors").symlink_to(
        fixture_path(weights, "model.safetensors").resolve()
    )
    with pytest.raises(keymap.CheckpointMismatchError) as e:
        checkpoints.load(tmp_path)
    assert_named(e.value, "missing", "unknown")


# ---------------------------------------------------------------------------------------
# Converted Orbax folders and training workdirs.
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    cfg, params, extras = checkpoints.load_official(fixture_path("tiny_a"))
    path = checkpoints.save(tmp_path_factory.mktemp("conv") / "ckpt", cfg, params, extras)
    files = sorted(str(p.relative_to(path)) for p in path.rglob("*") if p.is_file())
    return path, traverse_util.flatten_dict(params), files


@examples(14)
@given(data=st.data(), damage=st.sampled_from(["delete", "truncate", "garble", "empty", "folder"]))
@example(data=None, damage="garble")  # a params data file: tensorstore's ValueError
def test_converted_folder_any_damaged_file(tmp_path_factory, converted, data, damage):
    src, ref, files = converted
    data_files = [f for f in files if "/d/" in f]
    name = data.draw(st.sampled_from(files)) if data is not None else max(data_files)
    dst = tmp_path_factory.mktemp("dmg") / "ckpt"
    shutil.copytree(src, dst)
    f = dst / name
    raw = f.read_bytes()
    f.unlink()
    if damage == "truncate":
        f.write_bytes(raw[: len(raw) // 3])
    elif damage == "garble":
        b = bytearray(raw)
        for i in range(0, len(b), max(1, len(b) // 9)):
            b[i] ^= 0x5A
        f.write_bytes(bytes(b))
    elif damage == "empty":
        f.write_bytes(b"")
    elif damage == "folder":
        f.mkdir()
    try:
        _, params = checkpoints.load(dst)
    except ValueError as e:
        assert isinstance(e, CheckpointError | keymap.CheckpointMismatchError), repr(e)
        assert_named(e, str(dst))
        outcome(e)
        return
    outcome(None)
    got = traverse_util.flatten_dict(params)  # loaded: then exactly the saved values
    assert set(got) == set(ref)
    for k in ref:
        assert np.array_equal(np.asarray(got[k]), ref[k]), (name, damage, k)


@examples(10)
@given(meta=json_value, field=st.sampled_from([None, "model", "format", "version", "dtype"]))
@example(meta=None, field="model")
@example(meta={"encoder": {"num_heads": 0}}, field="model")
@example(meta=[1], field=None)  # not an object: meta.get raised AttributeError
@example(meta={}, field="model")  # the default (ViT-L) config: the error did not name the folder
def test_converted_meta_any_change(tmp_path_factory, converted, meta, field):
    src = converted[0]
    dst = tmp_path_factory.mktemp("meta") / "ckpt"
    shutil.copytree(src, dst)
    m = json.loads((dst / "unidepth.json").read_text())
    if field is None:
        m = meta
    else:
        m[field] = meta
    (dst / "unidepth.json").write_text(json.dumps(m))
    load_error(dst, str(dst))


@pytest.mark.parametrize("steps", [[], ["7"], ["7.orbax-checkpoint-tmp-1"]])
def test_workdir_without_a_checkpoint(tmp_path, steps):
    """A training run that has not saved yet (or only a partial step): a named error."""
    (tmp_path / "config.json").write_text(json.dumps({"model": {}}))
    for s in ["checkpoints", *(f"checkpoints/{s}" for s in steps)]:
        (tmp_path / s).mkdir()
    with pytest.raises(CheckpointError) as e:
        checkpoints.load(tmp_path)
    msg = assert_named(e.value, str(tmp_path))
    assert "without a complete checkpoint" in msg, msg
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError):
        checkpoints.load(tmp_path)
