"""Official checkpoints -> converted Orbax folders -> from_pretrained / torch, end to end."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import ml_dtypes
import numpy as np
import pytest
from conftest import PARITY_TOL, fixture_path, load_npz, nhwc, rel_err
from flax import traverse_util
from safetensors.numpy import load_file, save_file

from unidepth_jax import checkpoints, formats, keymap
from unidepth_jax import cli as unidepth_cli
from unidepth_jax.config import load_config
from unidepth_jax.inference import UniDepthV1

ROOT = Path(__file__).resolve().parent.parent
MODELS = ["tiny_a", "tiny_c"]


def cli(*args) -> int:
    return unidepth_cli.main(["convert", *map(str, args), "--no-progress"])


def flat(tree) -> dict:
    return traverse_util.flatten_dict(dict(tree))


def assert_same_params(a, b):
    fa, fb = flat(a), flat(b)
    assert set(fa) == set(fb)
    for p in fa:
        x, y = np.asarray(fa[p]), np.asarray(fb[p])
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), p


def assert_bitwise_state_dicts(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k


@pytest.fixture(scope="module")
def converted(tmp_path_factory) -> dict[str, Path]:
    """tiny_a and tiny_c converted by the CLI from their official folders."""
    out = {}
    for name in MODELS:
        out[name] = tmp_path_factory.mktemp(name) / "ckpt"
        assert cli(fixture_path(name), out[name]) == 0
    return out


def test_layout(converted):
    out = converted["tiny_a"]
    assert sorted(p.name for p in out.iterdir()) == ["extras", "params", "unidepth.json"]
    meta = json.loads((out / "unidepth.json").read_text())
    assert meta["format"] == "unidepth-jax" and meta["version"] == 1
    assert meta["dtype"] == "float32" and "model.safetensors" in meta["source"]
    assert meta["model"] == load_config(fixture_path("tiny_a")).to_dict()
    extras = formats.read_safetensors(out / "extras" / "official_unused.safetensors")
    assert sorted(extras) == sorted(keymap.UNUSED_OFFICIAL_KEYS)
    assert not list(out.parent.glob("ckpt.*")), "no temporary folders left"


@pytest.mark.parametrize("name", MODELS)
def test_from_pretrained_matches_fixture(name, converted, request):
    """safetensors -> Orbax on disk -> from_pretrained: same params, same `infer` outputs."""
    cfg, params = request.getfixturevalue(name)
    model = UniDepthV1.from_pretrained(converted[name])
    assert model.config == cfg
    assert_same_params(model.params, params)
    z = load_npz(name, "infer_noK.npz")  # the shapes test_model_parity compiles already
    o = model.infer(np.moveaxis(z["rgb"], 0, -1))
    errs = {
        "depth": rel_err(o["depth"], z["depth"][:, 0]),
        "points": rel_err(o["points"], nhwc(z["points"])),
        "intrinsics": rel_err(o["intrinsics"], z["intrinsics"]),
    }
    print(f"\n{name} via Orbax: " + ", ".join(f"{k}={v:.1e}" for k, v in errs.items()))
    assert max(errs.values()) <= PARITY_TOL, errs


@pytest.mark.parametrize("name", MODELS)
def test_torch_export_is_bitwise(name, converted, tmp_path):
    """official -> Orbax -> official: same keys, dtypes and bytes, unused tensors included."""
    dst = tmp_path / "back.safetensors"
    assert cli("--to-torch", dst, converted[name]) == 0
    original = load_file(fixture_path(name, "model.safetensors"))
    assert_bitwise_state_dicts(load_file(dst), original)
    # A folder target gets the official layout, which loads like the original.
    assert cli("--to-torch", tmp_path / "official", converted[name]) == 0
    assert sorted(p.name for p in (tmp_path / "official").iterdir()) == [
        "config.json",
        "model.safetensors",
    ]
    cfg, params, extras = checkpoints.load_official(tmp_path / "official")
    assert cfg == load_config(fixture_path(name))
    assert_bitwise_state_dicts(keymap.params_to_state_dict(params, extras), original)


def test_grid_camera_head_does_not_export_to_torch(tmp_path, capsys):
    """A model with the non-official grid camera head is refused by --to-torch with a message
    that names the head, and writes nothing."""
    import dataclasses

    from unidepth_jax.models.unidepth import init_params

    cfg = load_config(fixture_path("tiny_a"))
    cfg = dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, camera_head="grid"))
    ck = checkpoints.save(tmp_path / "grid", cfg, init_params(cfg, jax.random.PRNGKey(0)))
    assert checkpoints.load(ck)[0].decoder.camera_head == "grid"  # the folder itself is fine
    assert cli("--to-torch", tmp_path / "out.safetensors", ck) != 0
    assert "camera_head='grid'" in capsys.readouterr().err
    assert not (tmp_path / "out.safetensors").exists()


def test_bfloat16_checkpoints(converted, tmp_path):
    """--dtype bfloat16 stores bf16 params; export keeps them or casts on request."""
    out = tmp_path / "bf16"
    assert cli(converted["tiny_a"], out, "--dtype", "bfloat16") == 0  # re-convert a folder
    assert json.loads((out / "unidepth.json").read_text())["dtype"] == "bfloat16"
    cfg, params = checkpoints.load(out)
    assert {x.dtype for x in jax.tree_util.tree_leaves(params)} == {np.dtype(ml_dtypes.bfloat16)}
    # Casting on restore: float32 storage restored as bf16 equals the bf16 conversion.
    _, cast = checkpoints.load(converted["tiny_a"], dtype="bfloat16")
    assert_same_params(cast, params)
    assert cli("--to-torch", tmp_path / "bf16.safetensors", out) == 0
    assert cli("--to-torch", tmp_path / "f32.safetensors", out, "--dtype", "float32") == 0
    bf = formats.read_safetensors(tmp_path / "bf16.safetensors")
    f32 = load_file(tmp_path / "f32.safetensors")
    original = load_file(fixture_path("tiny_a", "model.safetensors"))
    for k, v in original.items():
        assert bf[k].dtype == ml_dtypes.bfloat16
        want = v.astype(ml_dtypes.bfloat16)
        assert bf[k][...].tobytes() == want.tobytes() and np.array_equal(f32[k], want), k


def test_existing_out_and_atomicity(converted, tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("user data")
    assert cli(fixture_path("tiny_a"), out) == 2  # refuses to replace a non-empty folder
    assert (out / "keep.txt").is_file()
    assert cli(fixture_path("tiny_a"), out, "--overwrite") == 0
    assert sorted(p.name for p in out.iterdir()) == ["extras", "params", "unidepth.json"]
    # A failure half-way leaves neither OUT nor a temporary folder behind.
    cfg, params, extras = checkpoints.load_official(fixture_path("tiny_a"))

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(formats, "write_safetensors", boom)
    with pytest.raises(OSError, match="disk full"):
        checkpoints.save(tmp_path / "half", cfg, params, extras)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # Replacing keeps the old folder until the new one is complete.
    with pytest.raises(OSError, match="disk full"):
        checkpoints.save(out, cfg, params, extras, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert checkpoints.read_meta(out)["format"] == "unidepth-jax"


def test_incomplete_and_foreign_folders(converted, tmp_path):
    bad = tmp_path / "copy"
    shutil.copytree(converted["tiny_a"], bad)
    meta = json.loads((bad / "unidepth.json").read_text())
    (bad / "unidepth.json").write_text(json.dumps({**meta, "version": 2}))
    with pytest.raises(formats.CheckpointError, match="format version 2"):
        UniDepthV1.from_pretrained(bad)
    (bad / "unidepth.json").unlink()  # as if the copy stopped before the end
    with pytest.raises(formats.CheckpointError, match="incomplete"):
        UniDepthV1.from_pretrained(bad)
    (tmp_path / "cfg_only").mkdir()
    shutil.copy(fixture_path("tiny_a", "config.json"), tmp_path / "cfg_only")
    with pytest.raises(formats.CheckpointError, match="has no weights"):
        UniDepthV1.from_pretrained(tmp_path / "cfg_only")
    # A params tree that does not match its config is refused, by name.
    cfg, params, _ = checkpoints.load_official(fixture_path("tiny_a"))
    del params["pixel_decoder"]["camera_layer"]["latents_pos"]
    with pytest.raises(keymap.CheckpointMismatchError, match="camera_layer/latents_pos"):
        checkpoints.save(tmp_path / "x", cfg, params)


def test_dinov2_backbone_to_training_init(tiny_a, tmp_path):
    """A DINOv2-style backbone file (no prefix, no decoder, no register_tokens, chunked
    blocks) -> encoder from the file, decoder freshly initialised, exportable to torch."""
    cfg, params = tiny_a
    official = load_file(fixture_path("tiny_a", "model.safetensors"))
    backbone = {}
    for k, v in official.items():
        if k.startswith("pixel_encoder.") and k != "pixel_encoder.register_tokens":
            k = k.removeprefix("pixel_encoder.")
            if k.startswith("blocks."):  # block_chunks=2 naming: blocks.<chunk>.<i>.*
                i = int(k.split(".")[1])
                k = f"blocks.{int(i >= 3)}.{k.removeprefix('blocks.')}"
            backbone[k] = v
    src = tmp_path / "dinov2_tiny_pretrain.safetensors"
    save_file(backbone, str(src))
    out = tmp_path / "init"
    assert cli(src, out, "--config", fixture_path("tiny_a", "config.json")) == 0
    assert "DINOv2 backbone" in checkpoints.read_meta(out)["source"]
    cfg2, got, extras = checkpoints.load_converted(out, to_host=True)
    assert cfg2 == cfg
    assert_same_params(got["pixel_encoder"], params["pixel_encoder"])
    assert_same_params(got["pixel_decoder"], keymap.init_decoder(cfg, jax.random.PRNGKey(0)))
    assert not extras["pixel_encoder.register_tokens"].any()
    # The Python API that training's init calls gives the same tree.
    p2, e2 = keymap.dinov2_to_params(backbone, cfg, jax.random.PRNGKey(0))
    assert_same_params(p2, got)
    assert sorted(e2) == sorted(extras)
    # Exported, it is a complete official state dict (what the official loader would hold).
    assert cli("--to-torch", tmp_path / "init.safetensors", out) == 0
    back = load_file(tmp_path / "init.safetensors")
    assert sorted(back) == sorted(official)
    for k, v in official.items():
        if k.startswith("pixel_encoder.") and k != "pixel_encoder.register_tokens":
            assert back[k].tobytes() == v.tobytes(), k


SHARDING_SCRIPT = r"""
import sys
import jax, ml_dtypes, numpy as np
from flax import traverse_util
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from unidepth_jax import checkpoints
from unidepth_jax.inference import UniDepthV1

out, official = sys.argv[1:3]
assert jax.device_count() == 8, jax.devices()
mesh = Mesh(np.array(jax.devices()), ("x",))
_, host, _ = checkpoints.load_converted(out, to_host=True)
host = traverse_util.flatten_dict(host)

def spec(path, shape):
    # Shard the last axis where it divides, replicate the rest.
    if shape and shape[-1] % 8 == 0:
        return NamedSharding(mesh, P(*[None] * (len(shape) - 1), "x"))
    return NamedSharding(mesh, P())

tree = traverse_util.unflatten_dict({p: spec(p, v.shape) for p, v in host.items()})
replicated = NamedSharding(mesh, P())
for name, sharding in (("one", replicated), ("tree", tree), ("callable", spec)):
    for src in (out, official):
        _, params = checkpoints.load(src, sharding=sharding)
        split = 0
        for p, v in traverse_util.flatten_dict(params).items():
            want = replicated if name == "one" else spec(p, v.shape)
            assert v.sharding.is_equivalent_to(want, v.ndim), (p, v.sharding, want)
            assert np.array_equal(np.asarray(v), host[p]), p
            split += not v.sharding.is_fully_replicated
        assert (split > 0) == (name != "one"), (name, split)
model = UniDepthV1.from_pretrained(out, sharding=tree, dtype="bfloat16")
for p, v in traverse_util.flatten_dict(model.params).items():
    assert v.dtype == ml_dtypes.bfloat16 and v.sharding.is_equivalent_to(spec(p, v.shape), v.ndim)
print("OK sharded leaves:", split)
"""


@pytest.mark.slow
def test_restore_onto_sharding(converted):
    """8 host devices in a subprocess: NamedSharding, sharding tree and callable, restored
    straight from Orbax and converted from the official folder."""
    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=8 --xla_backend_optimization_level=0",
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            SHARDING_SCRIPT,
            str(converted["tiny_a"]),
            str(fixture_path("tiny_a")),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "OK sharded leaves:" in r.stdout
