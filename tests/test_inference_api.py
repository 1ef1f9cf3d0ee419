"""The public inference API: input forms, value rules, clear errors, strict checkpoint loading."""

import shutil

import numpy as np
import pytest
from conftest import fixture_path, load_npz
from safetensors.numpy import load_file, save_file

from unidepth_jax.inference import IMAGENET_MEAN, IMAGENET_STD, UniDepthV1, build_infer_fn
from unidepth_jax.keymap import CheckpointMismatchError


@pytest.fixture(scope="module")
def model():
    return UniDepthV1.from_pretrained(fixture_path("tiny_a"))


@pytest.fixture(scope="module")
def rgb():
    return np.moveaxis(load_npz("tiny_a", "infer_noK.npz")["rgb"], 0, -1)  # (50, 90, 3) uint8


def test_output_contract(model, rgb):
    out = model.infer(rgb)
    assert set(out) == {"depth", "points", "intrinsics", "intrinsics_pred", "rays"}
    assert out["depth"].shape == (1, 50, 90) and out["depth"].dtype == np.float32
    assert out["points"].shape == (1, 50, 90, 3)
    assert out["rays"].shape == (1, 50, 90, 3)
    np.testing.assert_allclose(np.linalg.norm(out["rays"], axis=-1), 1.0, atol=1e-5)
    # z of the points is the depth; rays and points are parallel.
    np.testing.assert_allclose(out["points"][..., 2], out["depth"], rtol=1e-6)
    assert np.all(out["depth"] > 0)


def test_value_rules_and_batch_forms(model, rgb):
    """uint8, float in [0,1], float in [0,255] and pre-normalised input agree; HWC == BHWC."""
    ref = model.infer(rgb[None])["depth"]  # BHWC uint8: same compiled shape as HWC
    np.testing.assert_array_equal(model.infer(rgb)["depth"], ref)
    as_unit = model.infer(rgb.astype(np.float32) / 255)["depth"]
    np.testing.assert_allclose(as_unit, ref, rtol=1e-5)
    as_255 = model.infer(rgb.astype(np.float32))["depth"]
    np.testing.assert_allclose(as_255, ref, rtol=1e-5)
    normed = (rgb.astype(np.float32) / 255 - IMAGENET_MEAN) / IMAGENET_STD
    np.testing.assert_allclose(model.infer(normed)["depth"], ref, rtol=1e-5)


def test_intrinsics_given_and_batch(model, rgb):
    K = np.array([[60.0, 0, 45], [0, 60, 25], [0, 0, 1]], np.float32)
    batch = np.stack([rgb, rgb[:, ::-1]])
    out = model.infer(batch, K)  # (3, 3) broadcast over the batch
    assert out["depth"].shape == (2, 50, 90)
    np.testing.assert_allclose(out["intrinsics"], np.broadcast_to(K, (2, 3, 3)))
    # Points use the given K: x = z (u + 0.5 - cx) / fx.
    u = np.arange(90) + 0.5
    np.testing.assert_allclose(
        out["points"][0, 10, :, 0], out["depth"][0, 10] * (u - 45) / 60, rtol=2e-5, atol=1e-6
    )
    # The camera head still predicts its own K.
    assert not np.allclose(out["intrinsics_pred"], out["intrinsics"])
    single = model.infer(rgb, K)
    np.testing.assert_allclose(single["depth"][0], out["depth"][0], rtol=1e-5)
    with pytest.raises(ValueError, match="does not match the image batch"):
        model.infer(batch, np.stack([K, K, K]))


def test_one_compile_per_shape(model, rgb):
    fn = build_infer_fn(model.config)
    model.infer(rgb)
    n = fn._cache_size()
    for _ in range(3):
        model.infer(rgb)
    assert fn._cache_size() == n


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((50, 90), np.uint8), "HWC"),
        (np.zeros((3, 50, 90), np.uint8), "channels-first"),
        (np.zeros((50, 90, 4), np.uint8), "3 channels"),
        (np.zeros((0, 90, 3), np.uint8), "empty"),
        (np.full((50, 90, 3), np.nan, np.float32), "NaN"),
        (np.zeros((50, 90, 3), np.int32), "uint8 or float"),
        (np.zeros((50, 90, 3), np.uint16), "uint8 or float"),
        (np.zeros((2, 2, 50, 90, 3), np.uint8), "HWC"),
    ],
)
def test_bad_images_get_clear_errors(model, bad, match):
    with pytest.raises(ValueError, match=match):
        model.infer(bad)


@pytest.mark.parametrize(
    "K, match",
    [
        (np.eye(4), "shape"),
        (np.array([[0.0, 0, 45], [0, 60, 25], [0, 0, 1]]), "focal"),
        (np.array([[60.0, 0, 45], [0, 60, 25], [0, 0, 0]]), "singular"),
        (np.array([[np.inf, 0, 45], [0, 60, 25], [0, 0, 1]]), "NaN or Inf"),
    ],
)
def test_bad_intrinsics_get_clear_errors(model, rgb, K, match):
    with pytest.raises(ValueError, match=match):
        model.infer(rgb, K)


@pytest.fixture()
def ckpt_copy(tmp_path):
    dst = tmp_path / "ckpt"
    dst.mkdir()
    shutil.copy(fixture_path("tiny_a", "config.json"), dst / "config.json")
    return dst, load_file(fixture_path("tiny_a", "model.safetensors"))


def test_checkpoint_renamed_key(ckpt_copy):
    dst, sd = ckpt_copy
    key = "pixel_decoder.depth_layer.layers_16.0.q.weight"
    sd["pixel_decoder.depth_layer.layers_16.0.query.weight"] = sd.pop(key)
    save_file(sd, dst / "model.safetensors")
    with pytest.raises(CheckpointMismatchError) as e:
        UniDepthV1.from_pretrained(dst)
    msg = str(e.value)
    assert "missing" in msg and key in msg
    assert "unknown" in msg and "layers_16.0.query.weight" in msg


def test_checkpoint_missing_key(ckpt_copy):
    dst, sd = ckpt_copy
    del sd["pixel_encoder.blocks.2.attn.qkv.bias"]
    save_file(sd, dst / "model.safetensors")
    with pytest.raises(CheckpointMismatchError, match=r"blocks\.2\.attn\.qkv\.bias"):
        UniDepthV1.from_pretrained(dst)


def test_checkpoint_wrong_shape(ckpt_copy):
    dst, sd = ckpt_copy
    sd["pixel_decoder.camera_layer.latents_pos"] = np.zeros((1, 5, 64), np.float32)
    save_file(sd, dst / "model.safetensors")
    with pytest.raises(CheckpointMismatchError, match=r"latents_pos: checkpoint \(1, 5, 64\)"):
        UniDepthV1.from_pretrained(dst)


def test_checkpoint_path_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        UniDepthV1.from_pretrained(tmp_path / "nope")
    with pytest.raises(ValueError, match="not a checkpoint folder"):
        UniDepthV1.from_pretrained(tmp_path)
