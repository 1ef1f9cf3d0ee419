"""The torch-only path: `.bin`/`.pth` state dicts (skipped when torch is not installed)."""

import pickle

import ml_dtypes
import numpy as np
import pytest
from conftest import fixture_path
from flax import traverse_util
from safetensors.numpy import load_file

from unidepth_jax import checkpoints, cli, formats, keymap
from unidepth_jax.config import load_config

torch = pytest.importorskip("torch", reason="torch is optional: only .bin/.pth need it")


@pytest.fixture(scope="module")
def official():
    return load_file(fixture_path("tiny_a", "model.safetensors"))


def to_torch(sd: dict, dtype=None) -> dict:
    out = {}
    for k, v in sd.items():
        t = torch.from_numpy(np.array(v))
        out[k] = t if dtype is None else t.to(dtype)
    return out


def test_pth_with_wrapper_and_module_prefix(official, tiny_a, tmp_path):
    """A DDP training checkpoint: {"model": {"module.<key>": tensor}, "epoch": ...}."""
    cfg, params = tiny_a
    src = tmp_path / "ckpt.pth"
    torch.save({"model": {f"module.{k}": v for k, v in to_torch(official).items()}, "step": 3}, src)
    out = tmp_path / "out"
    code = cli.main(
        [
            "convert",
            str(src),
            str(out),
            "--config",
            str(fixture_path("tiny_a", "config.json")),
            "--no-progress",
        ]
    )
    assert code == 0
    _, got, extras = checkpoints.load_converted(out, to_host=True)
    a, b = traverse_util.flatten_dict(got), traverse_util.flatten_dict(params)
    assert set(a) == set(b) and all(a[p].tobytes() == b[p].tobytes() for p in a)
    assert sorted(extras) == sorted(keymap.UNUSED_OFFICIAL_KEYS)


def test_official_folder_with_pytorch_model_bin(official, tiny_a, tmp_path):
    """Older mirrors ship pytorch_model.bin instead of model.safetensors."""
    (tmp_path / "config.json").write_text(fixture_path("tiny_a", "config.json").read_text())
    torch.save(to_torch(official), tmp_path / "pytorch_model.bin")
    cfg, params = checkpoints.load(tmp_path)
    assert cfg == tiny_a[0]
    a, b = traverse_util.flatten_dict(params), traverse_util.flatten_dict(tiny_a[1])
    assert all(np.asarray(a[p]).tobytes() == b[p].tobytes() for p in b)


def test_bf16_bin_keeps_bits(official, tmp_path):
    """bf16 torch tensors reach ml_dtypes.bfloat16 bit for bit; export gives them back."""
    src = tmp_path / "bf16.bin"
    sd = to_torch(official, torch.bfloat16)
    torch.save(sd, src)
    lazy = formats.read_torch(src)
    assert {v.dtype for v in lazy.values()} == {np.dtype(ml_dtypes.bfloat16)}
    cfg = load_config(fixture_path("tiny_a", "config.json"))
    params, extras = keymap.state_dict_to_params(lazy, cfg, dtype="keep")
    back = keymap.params_to_state_dict(params, extras)
    for k, t in sd.items():
        assert back[k].dtype == ml_dtypes.bfloat16
        assert back[k].view(np.int16).tobytes() == t.view(torch.int16).numpy().tobytes(), k
    p32, _ = keymap.state_dict_to_params(lazy, cfg)  # default: exact float32 upcast
    for path, v in traverse_util.flatten_dict(p32).items():
        assert v.dtype == np.float32
        assert np.array_equal(v, traverse_util.flatten_dict(params)[path].astype(np.float32))


class Payload:
    """A pickled object whose unpickling would run code."""

    def __reduce__(self):
        return (print, ("pickle code ran",))


def test_weights_only_refuses_pickled_code(tmp_path, capsys):
    src = tmp_path / "evil.pth"
    with open(src, "wb") as f:
        pickle.dump({"x": Payload()}, f, protocol=2)
    with pytest.raises(formats.CheckpointError, match="weights_only=True"):
        formats.read_torch(src)
    assert "pickle code ran" not in capsys.readouterr().out
    torch.save({"a": torch.zeros(2), "note": "text"}, tmp_path / "mixed.pth")
    with pytest.raises(formats.CheckpointError, match="not tensors: \\['note'\\]"):
        formats.read_torch(tmp_path / "mixed.pth")
