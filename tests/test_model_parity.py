"""Parity of the Flax model with the official PyTorch outputs (tests/fixtures, random weights)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PARITY_TOL, load_npz, nhwc, rel_err

from unidepth_jax.config import ModelConfig
from unidepth_jax.inference import UniDepthV1
from unidepth_jax.models.unidepth import UniDepthNet

ED_CASES = {
    "tiny_a": ["ed_b1_56x70", "ed_b2_70x84", "ed_portrait_b1_70x56", "ed_portrait_fixed_b1_70x56"],
    "tiny_c": ["ed_b1_64x96", "ed_b2_64x128", "ed_portrait_b1_96x64", "ed_portrait_fixed_b1_96x64"],
}


def _forward(cfg, params, image_nhwc):
    return jax.jit(lambda p, x: UniDepthNet(cfg).apply({"params": p}, x))(params, image_nhwc)


def _check_ed(cfg, params, name, case):
    z = load_npz(name, f"{case}.npz")
    if "portrait" in case and "fixed" not in case:
        # The official file reproduces the sorted-token-grid bug; our default fixes it.
        cfg = dataclasses.replace(cfg, quirk_sorted_token_grid=True)
    out = _forward(cfg, params, jnp.asarray(nhwc(z["image"])))
    pairs = {
        "intrinsics": (out["intrinsics"], z["intrinsics"]),
        "out8": (out["depths"][0][..., 0], z["out8"][:, 0]),
        "out4": (out["depths"][1][..., 0], z["out4"][:, 0]),
        "out2": (out["depths"][2][..., 0], z["out2"][:, 0]),
        "depth": (out["depth"], z["depth"][:, 0]),
        "depth_features": (out["depth_features"], nhwc(z["depth_features"])),
        "points": (out["points"], nhwc(z["points"])),
        "rays": (out["rays"], nhwc(z["rays"])),
        "angles": (out["angles"], nhwc(z["angles"])),
    }
    errs = {k: rel_err(a, b) for k, a, b in ((k, *v) for k, v in pairs.items())}
    print(f"\n{name}/{case} max rel err: " + ", ".join(f"{k}={v:.1e}" for k, v in errs.items()))
    bad = {k: v for k, v in errs.items() if v > PARITY_TOL}
    assert not bad, f"{name}/{case}: outputs beyond {PARITY_TOL} relative: {bad}"


@pytest.mark.parametrize("case", ED_CASES["tiny_a"])
def test_encode_decode_parity_vit(tiny_a, case):
    _check_ed(*tiny_a, "tiny_a", case)


@pytest.mark.parametrize("case", ED_CASES["tiny_c"])
def test_encode_decode_parity_convnext(tiny_c, case):
    _check_ed(*tiny_c, "tiny_c", case)


def test_encoder_blocks_and_intermediates(tiny_a):
    """Every encoder block output and the decoder's key intermediates (staged comparison)."""
    cfg, params = tiny_a
    z = load_npz("tiny_a", "ed_b1_56x70.npz")
    inter = load_npz("tiny_a", "intermediates_ed_b1_56x70.npz")
    x = jnp.asarray(nhwc(z["image"]))

    def run(p, x):
        return UniDepthNet(cfg).apply(
            {"params": p}, x, capture_intermediates=True, mutable=["intermediates"]
        )

    out, state = jax.jit(run)(params, x)
    inter_ours = state["intermediates"]
    enc = inter_ours["pixel_encoder"]
    for i in range(cfg.encoder.depth):
        ours = enc[f"blocks_{i}"]["__call__"][0]
        assert rel_err(ours, inter[f"pixel_encoder.blocks.{i}|out"]) < PARITY_TOL, i
    dec = inter_ours["pixel_decoder"]
    cam = dec["camera_layer"]
    assert rel_err(cam["__call__"][0][..., None], inter["pixel_decoder.camera_layer.out|out"]) < (
        PARITY_TOL
    )
    dl = dec["depth_layer"]
    checks = {
        "aggregate_16": "pixel_decoder.depth_layer.aggregate_16|out",
        "prompt_camera": "pixel_decoder.depth_layer.prompt_camera|out",
        "layers_8_0": "pixel_decoder.depth_layer.layers_8.0|out",
        "layers_4_0": "pixel_decoder.depth_layer.layers_4.0|out",
        "project_rays4": "pixel_decoder.depth_layer.project_rays4|out",
    }
    for ours_name, key in checks.items():
        assert rel_err(dl[ours_name]["__call__"][0], inter[key]) < PARITY_TOL, ours_name
    lvl = np.asarray(dec["level_embed_layer_3"]["__call__"][0])
    assert rel_err(lvl, inter["pixel_decoder.level_embed_layer|out"]) < PARITY_TOL


INFER_MODELS = ["tiny_a", "tiny_c"]


@pytest.mark.parametrize("name", INFER_MODELS)
def test_infer_parity(name, request):
    """`infer` without K, with K (official quirk on) and with K (fixed points, our default)."""
    cfg, params = request.getfixturevalue(name)
    model = UniDepthV1(cfg, params)
    quirky = UniDepthV1(dataclasses.replace(cfg, quirk_points_network_k=True), params)

    z = load_npz(name, "infer_noK.npz")
    rgb = np.moveaxis(z["rgb"], 0, -1)  # CHW uint8 -> HWC
    o = model.infer(rgb)
    errs = {
        "noK/depth": rel_err(o["depth"], z["depth"][:, 0]),
        "noK/points": rel_err(o["points"], nhwc(z["points"])),
        "noK/intrinsics": rel_err(o["intrinsics"], z["intrinsics"]),
        "noK/intrinsics_pred": rel_err(o["intrinsics_pred"], z["intrinsics"]),
    }
    zk = load_npz(name, "infer_K.npz")
    o = quirky.infer(rgb, zk["K"])
    errs |= {
        "K/depth": rel_err(o["depth"], zk["depth"][:, 0]),
        "K/points(official)": rel_err(o["points"], nhwc(zk["points"])),
        "K/intrinsics_pred": rel_err(o["intrinsics_pred"], zk["intrinsics"]),
        "K/K_network": rel_err(o["intrinsics"], zk["K_network"]),
    }
    zf = load_npz(name, "infer_K_fixed.npz")
    o = model.infer(rgb, zf["K"])
    errs |= {
        "Kfixed/depth": rel_err(o["depth"], zf["depth"][:, 0]),
        "Kfixed/points": rel_err(o["points"], nhwc(zf["points_fixed"])),
        "Kfixed/intrinsics_pred": rel_err(o["intrinsics_pred"], zf["intrinsics_pred"]),
        "Kfixed/intrinsics": rel_err(o["intrinsics"], np.broadcast_to(zf["K"], (1, 3, 3))),
    }
    print(f"\n{name} infer max rel err: " + ", ".join(f"{k}={v:.1e}" for k, v in errs.items()))
    bad = {k: v for k, v in errs.items() if v > PARITY_TOL}
    assert not bad, bad
    # The quirk matters here (ratio != 1, padding): the fixed points must differ from it.
    assert rel_err(zf["points_fixed"], zk["points"]) > 1e-2


def test_bfloat16_matmul_mode_is_close_and_distinct(tiny_a):
    """matmul_dtype="bfloat16" (bf16 operands, f32 accumulation) stays near float32."""
    cfg, params = tiny_a
    z = load_npz("tiny_a", "ed_b1_56x70.npz")
    low = dataclasses.replace(cfg, matmul_dtype="bfloat16")
    out = _forward(low, params, jnp.asarray(nhwc(z["image"])))
    err = rel_err(out["depth"], z["depth"][:, 0])
    print(f"\nbfloat16 matmuls: depth max rel err {err:.1e} (float32: ~3e-6)")
    assert 1e-4 < err < 5e-2  # really low precision, still the same model


def test_bfloat16_mode_stores_bf16_operands_once(tiny_a):
    """In bf16 mode UniDepthV1 keeps the weights it only reads as bf16 operands in bf16: the
    outputs are bit for bit those of float32 weights converted on every call."""
    from unidepth_jax.inference import build_infer_fn

    cfg, params = tiny_a
    low = dataclasses.replace(cfg, matmul_dtype="bfloat16")
    model = UniDepthV1(low, params)
    dtypes = {
        jax.tree_util.keystr(p): v.dtype
        for p, v in jax.tree_util.tree_flatten_with_path(model.params)[0]
    }
    bf16 = {k for k, d in dtypes.items() if d == jnp.bfloat16}
    # The encoder's and decoder's matmul kernels (and the biases of layers with bf16 outputs)
    # are stored in bf16; what the network reads in float32 (the CPU path's depthwise kernels,
    # norms, embeddings) stays float32.
    assert any("['attn']['qkv']['kernel']" in k for k in bf16)
    assert any("['depth_layer']" in k and k.endswith("['kernel']") for k in bf16)
    f32_only = ("dwconv", "norm", "pos_embed", "cls_token")
    assert not any(n in k for k in bf16 for n in f32_only), bf16
    assert all(d == jnp.float32 for d in dtypes.values() if d != jnp.bfloat16)
    rgb = np.moveaxis(load_npz("tiny_a", "infer_noK.npz")["rgb"], 0, -1)[None]  # CHW -> BHWC
    K = load_npz("tiny_a", "infer_K_fixed.npz")["K"]
    fn = build_infer_fn(low)
    K = np.broadcast_to(K, (1, 3, 3))  # the path with given rays: the camera head runs too
    got = model.infer(rgb, K)
    for name, v in fn(params, jnp.asarray(rgb), jnp.asarray(K)).items():
        np.testing.assert_array_equal(got[name], np.asarray(v), err_msg=name)
    assert UniDepthV1(cfg, params).params is params  # float32 mode: untouched


def test_camera_pos_scale_zero_feeds_the_camera_head_features_alone(tiny_a):
    """decoder.camera_pos_scale=0 (a from-scratch option) removes the position and level
    embeddings from the camera head's input and from nowhere else; the default keeps them."""
    cfg, params = tiny_a
    x = jnp.asarray(nhwc(load_npz("tiny_a", "ed_b1_56x70.npz")["image"]))
    dec = dict(params["pixel_decoder"], level_embeds=params["pixel_decoder"]["level_embeds"] + 1)
    moved = dict(params, pixel_decoder=dec)
    zero = dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, camera_pos_scale=0.0))
    fwd = jax.jit(lambda p, x: UniDepthNet(zero).apply({"params": p}, x))
    base, z0, z1 = _forward(cfg, params, x), fwd(params, x), fwd(moved, x)
    assert rel_err(z0["camera_raw"], base["camera_raw"]) > 1e-3  # the scale reaches the head
    np.testing.assert_array_equal(z0["camera_raw"], z1["camera_raw"])  # no level embedding in
    # Given the same rays, the depth head still reads the level embeddings.
    rays = jnp.asarray(base["rays"])
    with_rays = jax.jit(lambda p: UniDepthNet(zero).apply({"params": p}, x, rays=rays)["depth"])
    assert rel_err(with_rays(params), with_rays(moved)) > 1e-3
    for bad in (-1.0, float("nan"), "0"):
        with pytest.raises(ValueError, match="decoder.camera_pos_scale must be a finite number"):
            ModelConfig.from_dict({"decoder": {"camera_pos_scale": bad}})


def test_grid_camera_head_replaces_only_the_camera_head(tiny_a):
    """decoder.camera_head="grid" (a from-scratch option) swaps the attention head for a
    position-by-position read-out: it starts every image at f = max(H, W)/2 with the centre as
    principal point, reads any input shape with the same parameters, gives each image its own
    camera once its last layer is not zero, and leaves the depth head's computation given the
    rays untouched."""
    cfg, params = tiny_a
    x = jnp.asarray(nhwc(load_npz("tiny_a", "ed_b1_56x70.npz")["image"]))
    x = jnp.concatenate([x, x[:, ::-1, ::-1]])  # two different images
    grid = dataclasses.replace(cfg, decoder=dataclasses.replace(cfg.decoder, camera_head="grid"))
    net = UniDepthNet(grid)
    fresh = jax.jit(net.init)(jax.random.PRNGKey(1), x)["params"]  # eager: 42 s, jit: 16 s
    assert "camera_layer" not in fresh["pixel_decoder"]
    dec = dict(params["pixel_decoder"], camera_grid=fresh["pixel_decoder"]["camera_grid"])
    dec.pop("camera_layer")
    p = dict(params, pixel_decoder=dec)
    assert jax.tree.structure(p) == jax.tree.structure(fresh)
    fwd = jax.jit(lambda p, x, rays=None: net.apply({"params": p}, x, rays=rays))
    out = fwd(p, x)
    h, w = x.shape[1:3]
    want = np.array([[max(h, w) / 2, 0, w / 2], [0, max(h, w) / 2, h / 2], [0, 0, 1]])
    np.testing.assert_allclose(out["intrinsics"], np.broadcast_to(want, (2, 3, 3)), rtol=1e-6)
    # A trained (here: random) last layer gives each image its own camera.
    head = dict(dec["camera_grid"])
    head["out"] = {
        "kernel": 0.05 * jax.random.normal(jax.random.PRNGKey(2), head["out"]["kernel"].shape),
        "bias": head["out"]["bias"],
    }
    p2 = dict(p, pixel_decoder=dict(dec, camera_grid=head))
    raw = fwd(p2, x)["camera_raw"]
    assert np.abs(raw[0] - raw[1]).max() > 1e-3
    tall = jax.image.resize(x, (2, 84, 56, 3), "linear")  # another grid, same parameters
    assert np.isfinite(fwd(p2, tall)["camera_raw"]).all()
    # Given the official model's rays, depth is the official model's (conditioned on those
    # rays; 1.9e-6 from its run with them given): only the camera head changed.
    official = _forward(cfg, params, x)
    rays = jnp.asarray(official["rays"])
    np.testing.assert_allclose(fwd(p2, x, rays)["depth"], official["depth"], rtol=1e-5)
    # A config read back from JSON has lists where the dataclass has tuples.
    back = ModelConfig.from_dict({"decoder": {"camera_head": "grid", "camera_grid": [3, 5]}})
    assert back.decoder.camera_grid == (3, 5)
    for bad, match in (("mlp", "decoder.camera_head must be"), ((4,), "decoder.camera_grid")):
        key = "camera_head" if isinstance(bad, str) else "camera_grid"
        with pytest.raises(ValueError, match=match):
            ModelConfig.from_dict({"decoder": {key: bad}})


@pytest.mark.parametrize(
    "path",
    [
        ("pixel_encoder", "blocks_0", "attn", "qkv", "kernel"),  # a Dense
        ("pixel_encoder", "patch_embed", "proj", "kernel"),  # a Conv
        ("pixel_encoder", "blocks_0", "norm1", "scale"),  # a LayerNorm
        ("pixel_encoder", "blocks_0", "ls1", "gamma"),  # our own modules' parameters
        ("pixel_decoder", "camera_layer", "latents_pos"),
    ],
)
def test_a_parameter_of_the_wrong_shape_is_named(tiny_a, path):
    """apply() still checks every parameter's shape (without re-tracing its initializer)."""
    import flax

    cfg, params = tiny_a
    leaf = params
    for k in path[:-1]:
        leaf = leaf[k]
    assert path[-1] in leaf, f"{path} is not in the tiny_a tree: {sorted(leaf)}"
    bad = jax.tree.map(lambda x: x, params)  # a copy of the nested dicts
    node = bad
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = jnp.zeros((*node[path[-1]].shape[:-1], node[path[-1]].shape[-1] + 1))
    x = jnp.zeros((1, *cfg.image_shape, 3))
    with pytest.raises(flax.errors.ScopeParamShapeError, match=path[-1]):
        jax.eval_shape(lambda p: UniDepthNet(cfg).apply({"params": p}, x), bad)
