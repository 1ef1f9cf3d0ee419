"""State-dict conversion without running the model: manifests, strictness, dtypes, file IO.

Manifest state dicts are lazy: each tensor is a zero-cost broadcast (a per-tensor tag plus
the index along axis 0, so swapped keys and wrong transposes both show), materialised only
when the converter reads it; ViT-L is never held whole.
"""

import dataclasses
import importlib.util
import json
import sys
import types
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest
from conftest import fixture_path
from flax import traverse_util
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from unidepth_jax import cli, formats, keymap
from unidepth_jax.config import ConfigError, ModelConfig, load_config

CONFIGS = Path(__file__).parent.parent / "configs"
MANIFESTS = {
    "config_v1_vitl14": "vit_l",
    "config_v1_vitb14": "vit_b",
    "config_v1_vits14": "vit_s",
    "config_v1_cnvnxtl": "convnext_l",
    "dinov2_vitl14_pretrain": "vit_l",
    "dinov2_vitb14_pretrain": "vit_b",
    "dinov2_vits14_pretrain": "vit_s",
}


def repo_config(name: str) -> ModelConfig:
    """ModelConfig of configs/<name>.py."""
    return load_config(CONFIGS / f"{name}.py")


class Tagged:
    """Lazy tensor: tag * 8192 + index along axis 0, broadcast (exact in float32)."""

    def __init__(self, tag: int, shape: tuple, dtype=np.float32):
        self.shape, self.dtype, self.tag = tuple(shape), np.dtype(dtype), tag
        self.reads = 0

    def __getitem__(self, index):
        self.reads += 1
        ramp = np.arange(self.shape[0], dtype=self.dtype) + self.dtype.type(self.tag * 8192)
        return np.broadcast_to(ramp.reshape(-1, *[1] * (len(self.shape) - 1)), self.shape)


def manifest(name: str) -> list[tuple[str, tuple]]:
    m = json.loads(fixture_path("manifests", f"{name}.json").read_text())
    return [(e["key"], tuple(e["shape"])) for e in m["state_dict"]]


def lazy_state_dict(name: str) -> dict[str, Tagged]:
    return {k: Tagged(i, s) for i, (k, s) in enumerate(manifest(name))}


@pytest.mark.parametrize("name", list(MANIFESTS))
def test_manifest_converts_and_back(name):
    """Every manifest key is consumed or kept aside, every param filled, and back again."""
    cfg = repo_config(MANIFESTS[name])
    sd = lazy_state_dict(name)
    backbone = name.startswith("dinov2")
    prefix = "pixel_encoder." if backbone else ""
    assert keymap.is_backbone_only(sd) == backbone
    extras = keymap.check_state_dict(sd, cfg)
    shapes = keymap.param_shapes(cfg)
    if backbone:
        shapes = {p: s for p, s in shapes.items() if p[0] == "pixel_encoder"}
    seen = set()
    for path, arr in keymap.iter_params(sd, cfg):
        src = sd[keymap.flax_path_to_official(path).removeprefix(prefix)]
        assert arr.shape == shapes[path] and arr.dtype == np.float32, path
        # Converting back reproduces the source tensor exactly (keys, layout, values).
        back = keymap.flax_to_official_leaf(arr, path[-1])
        assert np.array_equal(back, src[...]), path
        seen.add(path)
    assert seen == set(shapes), "unfilled params"
    consumed = {prefix + k for k in sd} - {keymap.flax_path_to_official(p) for p in seen}
    assert consumed == set(extras), "leftover keys"
    assert set(extras) <= set(keymap.UNUSED_OFFICIAL_KEYS)
    # Each tensor read once by the converter (and once above); kept-aside ones never.
    assert all(v.reads == (0 if prefix + k in extras else 2) for k, v in sd.items())
    # The whole tree converts back to the manifest's keys and shapes (views only: no copies).
    lazy = {p: np.broadcast_to(np.float32(0), s) for p, s in keymap.param_shapes(cfg).items()}
    unused = keymap.unused_shapes(cfg)
    view = keymap.official_view(
        traverse_util.unflatten_dict(lazy),
        {k: np.broadcast_to(np.float32(0), s) for k, s in unused.items()},
    )
    if not backbone:
        assert {k: v.shape for k, v in view.items()} == dict(manifest(name))
    else:
        ours = {k.removeprefix(prefix): v.shape for k, v in view.items() if k.startswith(prefix)}
        dino = dict(manifest(name))
        assert {k: ours[k] for k in dino} == dino
        assert set(ours) - set(dino) == {"register_tokens"}


def test_vit_l_state_dict_counts():
    """698 tensors, 347,004,802 elements, four never read (docs/official_behaviour.md §8.3)."""
    cfg = repo_config("vit_l")
    sd = lazy_state_dict("config_v1_vitl14")
    assert len(sd) == 698
    assert sum(int(np.prod(v.shape)) for v in sd.values()) == 347_004_802
    assert sorted(keymap.check_state_dict(sd, cfg)) == sorted(keymap.UNUSED_OFFICIAL_KEYS)
    sd = lazy_state_dict("config_v1_cnvnxtl")
    assert len(sd) == 695
    assert keymap.check_state_dict(sd, repo_config("convnext_l")) == ["pixel_encoder.mask_token"]


@pytest.mark.parametrize("dtype", [np.float32, ml_dtypes.bfloat16, np.int64])
def test_contiguous_copies_transposed_kernels_exactly(dtype):
    """The banded copy of a transposed kernel equals numpy's, at sizes that are not a
    multiple of the band, and leaves other layouts to numpy."""
    rng = np.random.default_rng(0)
    for shape in [(300, 130), (129, 1), (1, 257), (128, 256)]:
        base = rng.standard_normal(shape).astype(dtype)
        for view in (base.T, base, base[:, ::2], base[None]):
            out = keymap.contiguous(view, block=64)
            assert out.flags.c_contiguous and out.dtype == view.dtype
            np.testing.assert_array_equal(out, view)
    # Flax kernels made from official Linear weights (out, in) are (in, out), contiguous.
    w = rng.standard_normal((96, 40)).astype(np.float32)
    got = keymap._convert_one(w, "kernel", np.dtype(np.float32))
    assert got.flags.c_contiguous
    np.testing.assert_array_equal(got, w.T)


# ---- strictness: named, grouped errors ----


def test_renamed_key_is_named():
    cfg = repo_config("vit_l")
    sd = lazy_state_dict("config_v1_vitl14")
    key = "pixel_decoder.depth_layer.layers_16.0.q.weight"
    sd["pixel_decoder.depth_layer.layers_16.0.query.weight"] = sd.pop(key)
    with pytest.raises(keymap.CheckpointMismatchError) as e:
        keymap.check_state_dict(sd, cfg)
    msg = str(e.value)
    assert "1 key(s) the model needs are missing" in msg and f"{key} (expected (512, 512))" in msg
    assert "1 unknown key(s)" in msg and "layers_16.0.query.weight (512, 512)" in msg
    assert "[pixel_decoder.depth_layer.layers_16] 1 key(s)" in msg  # grouped by module


def test_missing_key_is_named():
    cfg = repo_config("convnext_l")
    sd = lazy_state_dict("config_v1_cnvnxtl")
    del sd["pixel_encoder.stages.2.blocks.26.gamma"]
    with pytest.raises(keymap.CheckpointMismatchError, match=r"blocks\.26\.gamma \(expected"):
        list(keymap.iter_params(sd, cfg))
    assert all(v.reads == 0 for v in sd.values()), "nothing is read before the check"


def test_wrong_shape_is_named():
    cfg = repo_config("vit_b")
    sd = lazy_state_dict("config_v1_vitb14")
    sd["pixel_encoder.blocks.7.mlp.fc1.weight"] = Tagged(0, (3072, 1024))
    sd["pixel_encoder.mask_token"] = Tagged(0, (1, 1024))  # kept-aside keys are checked too
    with pytest.raises(keymap.CheckpointMismatchError) as e:
        keymap.state_dict_to_params(sd, cfg)
    msg = str(e.value)
    assert "2 key(s) have the wrong shape" in msg
    assert "blocks.7.mlp.fc1.weight: checkpoint (3072, 1024) vs model (3072, 768)" in msg
    assert "mask_token: checkpoint (1, 1024) vs model (1, 768)" in msg


def test_many_mismatches_are_grouped_and_truncated():
    """A ViT-L checkpoint against the ViT-B config: grouped by module, long lists cut."""
    with pytest.raises(keymap.CheckpointMismatchError) as e:
        keymap.check_state_dict(lazy_state_dict("config_v1_vitl14"), repo_config("vit_b"))
    msg = str(e.value)
    assert "ViT embed_dim=768 depth=12" in msg and "... and" in msg
    assert "[pixel_encoder.blocks.*] (* = 12-23) 168 key(s):" in msg  # unknown blocks
    assert "pixel_encoder.blocks.12.norm1.weight (1024,)" in msg
    assert "[pixel_encoder.blocks.*] (* = 0-11) 168 key(s):" in msg  # wrong widths
    assert len(msg.splitlines()) < 120


def test_dinov2_registers_checkpoint_is_rejected():
    """A registers DINOv2 (reg4) has (1, 4, D) register_tokens: V1 runs without registers."""
    sd = lazy_state_dict("dinov2_vits14_pretrain")
    sd["register_tokens"] = Tagged(0, (1, 4, 384))
    with pytest.raises(keymap.CheckpointMismatchError, match=r"register_tokens: checkpoint"):
        keymap.check_state_dict(sd, repo_config("vit_s"))


def test_dinov2_needs_a_vit_config():
    with pytest.raises(keymap.CheckpointMismatchError, match="needs a ViT model config"):
        keymap.check_state_dict(
            lazy_state_dict("dinov2_vits14_pretrain"), repo_config("convnext_l")
        )


def test_dinov2_through_state_dict_to_params_hints():
    with pytest.raises(keymap.CheckpointMismatchError, match="dinov2_to_params"):
        keymap.state_dict_to_params(lazy_state_dict("dinov2_vits14_pretrain"), repo_config("vit_s"))


# ---- normalisation ----


def test_block_chunks_and_wrappers():
    """DINOv2 `block_chunks` naming, `module.` prefixes and a "model" wrapper all map back."""
    cfg = repo_config("vit_s")
    plain = lazy_state_dict("dinov2_vits14_pretrain")
    chunked = {}
    for k, v in plain.items():
        if k.startswith("blocks."):
            i = int(k.split(".")[1])
            k = f"blocks.{i // 3}.{k.removeprefix('blocks.')}"  # 4 chunks of 3 blocks
        chunked[f"module.{k}"] = v
    wrapped = {"model": chunked, "epoch": 3}
    assert "blocks.3.2.attn.qkv.weight" not in keymap.normalize_state_dict(wrapped)
    assert keymap.check_state_dict(wrapped, cfg) == keymap.check_state_dict(plain, cfg)
    a = dict(keymap.iter_params(wrapped, cfg))
    for path, arr in keymap.iter_params(plain, cfg):
        assert np.array_equal(a[path], arr)
    assert formats.unwrap_state_dict({"state_dict": {"a": 1}}) == {"a": 1}


# ---- docs/official_behaviour.md §6.5: the fresh decoder ----


def test_init_decoder_follows_reference_9_5():
    """The fresh decoder (what init_params gives) has the official init of
    docs/official_behaviour.md §6.5.

    (That `init_decoder` equals `jax.jit(init_params)(rng)["pixel_decoder"]` bitwise was
    checked once; not repeated here because each of the two inits costs a ~10 s compile.)
    """
    import jax

    cfg = load_config(fixture_path("tiny_a", "config.json"))
    dec = keymap.init_decoder(cfg, jax.random.PRNGKey(0))  # the DINOv2 test's seed: one compile
    flat = traverse_util.flatten_dict(dec)
    want = {p[1:]: s for p, s in keymap.param_shapes(cfg).items() if p[0] == "pixel_decoder"}
    assert {p: v.shape for p, v in flat.items()} == want
    for path, v in flat.items():
        name, leaf = "/".join(path), path[-1]
        if leaf == "kernel":  # Linear and Conv2d: N(0, 0.02), never beyond timm's +-2 cut
            assert abs(v.std() - 0.02) < 0.02 * (0.1 + 3 / np.sqrt(v.size)), name
            assert abs(v.mean()) < 0.02 * 4 / np.sqrt(v.size) + 1e-4, name
            assert np.abs(v).max() < 2.0, name
        elif leaf == "bias":
            assert not v.any(), name
        elif leaf in ("scale", "gamma"):  # LayerNorm weights, LayerScale / ConvNeXt gammas
            assert np.all(v == 1.0), name
        elif leaf in ("level_embeds", "latents_pos"):  # N(0, 1)
            assert 0.8 < v.std() < 1.2, name
        else:
            raise AssertionError(f"unclassified decoder param {name}")


# ---- dtypes ----


@pytest.fixture(scope="module")
def tiny_sd():
    return load_file(fixture_path("tiny_a", "model.safetensors"))


@pytest.mark.parametrize("low", ["bfloat16", "float16"])
def test_low_precision_sources(tiny_sd, low, tmp_path):
    """fp16/bf16 checkpoints: float32 params by default (exact), or kept; export is bitwise."""
    cfg = load_config(fixture_path("tiny_a", "config.json"))
    dt = keymap.resolve_dtype(low)
    src = {k: v.astype(dt) for k, v in tiny_sd.items()}
    formats.write_safetensors(tmp_path / "low.safetensors", src)
    sd = formats.read_safetensors(tmp_path / "low.safetensors")
    p32, e32 = keymap.state_dict_to_params(sd, cfg)
    keep, ekeep = keymap.state_dict_to_params(sd, cfg, dtype="keep")
    f32, fk = traverse_util.flatten_dict(p32), traverse_util.flatten_dict(keep)
    assert {v.dtype for v in f32.values()} == {np.dtype(np.float32)}
    assert {v.dtype for v in fk.values()} == {dt}
    for p in f32:
        assert np.array_equal(f32[p], fk[p].astype(np.float32))
    # Kept: bitwise back. Upcast to float32: bitwise back after casting down on export.
    for params, extras, export_dtype in ((keep, ekeep, None), (p32, e32, low)):
        back = keymap.params_to_state_dict(params, extras, dtype=export_dtype)
        assert set(back) == set(src)
        for k in src:
            assert back[k].dtype == dt and back[k].tobytes() == src[k].tobytes(), k
    back32 = keymap.params_to_state_dict(p32, e32)
    assert {v.dtype for v in back32.values()} == {np.dtype(np.float32)}


def test_resolve_dtype():
    assert keymap.resolve_dtype("keep") is None and keymap.resolve_dtype(None) is None
    assert keymap.resolve_dtype("bfloat16") == ml_dtypes.bfloat16
    with pytest.raises(ValueError, match="unknown dtype"):
        keymap.resolve_dtype("float8")
    ints = np.arange(3)
    assert keymap.cast(ints, "bfloat16").dtype == ints.dtype  # only floating tensors cast


# ---- safetensors IO without torch ----


def test_safetensors_writer_and_reader_match_the_library(tmp_path):
    rng = np.random.default_rng(0)
    tensors = {
        "f32": rng.standard_normal((3, 5)).astype(np.float32),
        "f16": rng.standard_normal((7,)).astype(np.float16),
        "bf16": rng.standard_normal((2, 2, 3)).astype(ml_dtypes.bfloat16),
        "i64": np.arange(4, dtype=np.int64),
        "scalar": np.array(1.5, np.float32),
        "empty": np.zeros((0, 3), np.float32),
    }
    ours = tmp_path / "ours.safetensors"
    formats.write_safetensors(ours, tensors, metadata={"format": "pt"})
    with safe_open(str(ours), framework="numpy") as f:  # the reference reader
        assert f.metadata() == {"format": "pt"}
        assert sorted(f.keys()) == sorted(tensors)
        for k in ("f32", "f16", "i64", "scalar", "empty"):
            assert f.get_tensor(k).tobytes() == tensors[k].tobytes()
        assert f.get_slice("bf16").get_dtype() == "BF16"
    lib = tmp_path / "lib.safetensors"
    save_file(tensors, str(lib))  # the reference writer (it can write bf16, not read it)
    for path in (ours, lib):
        back = formats.read_safetensors(path)
        assert sorted(back) == sorted(tensors)
        for k, v in tensors.items():
            got = back[k][...]
            assert got.dtype == v.dtype and got.shape == v.shape and got.tobytes() == v.tobytes()
    assert not list(tmp_path.glob("*.tmp-*"))


def test_safetensors_reader_errors(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00{oops")
    with pytest.raises(formats.CheckpointError, match="not a safetensors file"):
        formats.read_safetensors(bad)
    good = tmp_path / "good.safetensors"
    formats.write_safetensors(good, {"a": np.ones((64,), np.float32)})
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(good.read_bytes()[:-16])
    with pytest.raises(formats.CheckpointError, match="truncated"):
        formats.read_safetensors(cut)


# ---- configs ----


def test_load_config_forms(tmp_path):
    ours = load_config(CONFIGS / "vit_l.py")
    official = json.loads(fixture_path("manifests", "config_v1_vitl14.json").read_text())["config"]
    (tmp_path / "official.json").write_text(json.dumps(official))
    # remat is a training setting of configs/vit_l.py, not part of the official config.
    assert load_config(tmp_path / "official.json") == dataclasses.replace(ours, remat="none")
    (tmp_path / "ours.json").write_text(json.dumps(ours.to_dict()))
    assert load_config(tmp_path / "ours.json") == ours
    meta = {"format": "unidepth-jax", "version": 1, "model": ours.to_dict()}
    (tmp_path / "unidepth.json").write_text(json.dumps(meta))
    assert load_config(tmp_path) == ours  # a folder with unidepth.json
    assert load_config(fixture_path("tiny_c")).encoder.kind == "convnext"


@pytest.mark.parametrize(
    "name, text, match",
    [
        ("bad.json", "{not json", "cannot parse config"),
        ("list.json", "[1, 2]", "expected a JSON object"),
        ("odd.json", '{"foo": 1}', "neither an official UniDepth config"),
        ("bad.py", "def get_config(:\n", "cannot load config"),
        (
            "field.py",
            "class C:\n    model = {'encoder': {'embed_dims': 3}}\n"
            "def get_config():\n    return C\n",
            "bad model section",
        ),
        ("shape.json", '{"model": {"pixel_encoder": {"name": "resnet50"}}}', "unknown official"),
    ],
)
def test_unparseable_configs(tmp_path, name, text, match):
    (tmp_path / name).write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(tmp_path / name)


def test_missing_config():
    with pytest.raises(ConfigError, match="does not exist"):
        load_config("/nonexistent/config.py")


# ---- CLI errors (no model is run) ----


def run_cli(*args: str) -> tuple[int, str]:
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(["convert", *map(str, args), "--no-progress"])
    return code, err.getvalue()


def test_cli_errors(tmp_path, tiny_sd):
    out = tmp_path / "out"
    code, err = run_cli(tmp_path / "nope", out)
    assert code == 2 and "does not exist" in err
    (tmp_path / "noweights").mkdir()
    (tmp_path / "noweights" / "config.json").write_text("{}")
    code, err = run_cli(tmp_path / "noweights", out)
    assert code == 2 and "has no weights" in err and "model.safetensors" in err
    (tmp_path / "w.npz").write_bytes(b"")
    code, err = run_cli(tmp_path / "w.npz", out, "--config", CONFIGS / "tiny.py")
    assert code == 2 and "unknown checkpoint file type" in err
    save_file(tiny_sd, str(tmp_path / "w.safetensors"))
    code, err = run_cli(tmp_path / "w.safetensors", out)
    assert code == 2 and "pass --config" in err
    code, err = run_cli(tmp_path / "w.safetensors", out, "--config", fixture_path("tiny_c"))
    assert code == 2 and "checkpoint does not match the model config" in err
    assert "pixel_encoder.stem.0.weight" in err and "pixel_encoder.blocks.0.attn.qkv.weight" in err
    (tmp_path / "bad.json").write_text("{")
    code, err = run_cli(tmp_path / "w.safetensors", out, "--config", tmp_path / "bad.json")
    assert code == 2 and "cannot parse config" in err
    code, err = run_cli(tmp_path / "w.safetensors")
    assert code == 2 and "missing OUT" in err
    assert not out.exists() and not list(tmp_path.glob("out.tmp-*"))


def test_torch_missing_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)  # as if torch were not installed
    (tmp_path / "w.pth").write_bytes(b"PK")
    with pytest.raises(formats.MissingDependencyError, match="pip install torch"):
        formats.read_state_dict(tmp_path / "w.pth")
    code, err = run_cli(tmp_path / "w.pth", tmp_path / "o", "--config", CONFIGS / "tiny.py")
    assert code == 2 and "convert it to .safetensors" in err


# ---- hf:// ----


def test_hub_without_huggingface_hub(monkeypatch):
    monkeypatch.setitem(sys.modules, "huggingface_hub", None)
    with pytest.raises(formats.MissingDependencyError, match="pip install huggingface_hub"):
        formats.resolve_hub("hf://lpiccinelli/unidepth-v1-vitl14")
    with pytest.raises(formats.CheckpointError, match="hf://owner/name"):
        formats.resolve_hub("hf://unidepth-v1-vitl14")


def _fake_hub(raise_for: dict) -> types.ModuleType:
    """A stand-in huggingface_hub whose downloads raise as configured (or return a path)."""
    hub = types.ModuleType("huggingface_hub")
    errors = types.ModuleType("huggingface_hub.errors")

    class EntryNotFoundError(Exception):
        pass

    class LocalEntryNotFoundError(EntryNotFoundError, FileNotFoundError):
        pass

    class RepositoryNotFoundError(Exception):
        pass

    class RevisionNotFoundError(Exception):
        pass

    for c in (EntryNotFoundError, LocalEntryNotFoundError, RepositoryNotFoundError):
        setattr(errors, c.__name__, c)
    errors.RevisionNotFoundError = RevisionNotFoundError
    calls = []

    def hf_hub_download(repo, name, revision=None):
        calls.append((repo, name, revision))
        kind = raise_for.get(name)
        if kind:
            raise getattr(errors, kind)(f"{name}: {kind}")
        return f"/cache/{repo}/snapshots/abc/{name}"

    hub.hf_hub_download, hub.errors, hub.calls = hf_hub_download, errors, calls
    return hub


@pytest.mark.parametrize(
    "raise_for, match",
    [
        ({"config.json": "LocalEntryNotFoundError"}, "unreachable \\(offline\\?\\)"),
        ({"model.safetensors": "LocalEntryNotFoundError"}, "huggingface-cli download"),
        ({"config.json": "RepositoryNotFoundError"}, "no such repository"),
        (
            {"model.safetensors": "EntryNotFoundError", "pytorch_model.bin": "EntryNotFoundError"},
            "has none of model.safetensors, pytorch_model.bin",
        ),
    ],
)
def test_hub_errors(monkeypatch, raise_for, match):
    hub = _fake_hub(raise_for)
    monkeypatch.setitem(sys.modules, "huggingface_hub", hub)
    monkeypatch.setitem(sys.modules, "huggingface_hub.errors", hub.errors)
    with pytest.raises(formats.HubDownloadError, match=match):
        formats.resolve_hub("hf://lpiccinelli/unidepth-v1-vitl14")


def test_hub_download_falls_back_to_bin(monkeypatch):
    hub = _fake_hub({"model.safetensors": "EntryNotFoundError"})
    monkeypatch.setitem(sys.modules, "huggingface_hub", hub)
    monkeypatch.setitem(sys.modules, "huggingface_hub.errors", hub.errors)
    got = formats.resolve_hub("hf://lpiccinelli/unidepth-v1-cnvnxtl@v1")
    assert got == Path("/cache/lpiccinelli/unidepth-v1-cnvnxtl/snapshots/abc")
    assert [c[1] for c in hub.calls] == ["config.json", "model.safetensors", "pytorch_model.bin"]
    assert {c[2] for c in hub.calls} == {"v1"}


@pytest.mark.skipif(
    importlib.util.find_spec("huggingface_hub") is None, reason="huggingface_hub not installed"
)
def test_hub_offline_with_the_real_client(tmp_path):
    """The real client, offline and with an empty cache: the CLI says how to get the files."""
    import os
    import subprocess

    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp_path / "hf")}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "unidepth_jax.convert",
            "hf://lpiccinelli/unidepth-v1-vitl14",
            str(tmp_path / "out"),
            "--no-progress",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2, r.stderr
    assert "offline?" in r.stderr and "huggingface-cli download" in r.stderr
