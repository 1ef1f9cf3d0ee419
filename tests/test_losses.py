"""Training losses and gradient flow against the official fixtures."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import fixture_path, load_npz, nhwc, rel_err
from safetensors.numpy import load_file

from unidepth_jax import keymap
from unidepth_jax import losses as L
from unidepth_jax.models.unidepth import UniDepthNet

TOL = 1e-5  # float32 reductions over a few thousand pixels (fixture README)


@pytest.fixture(scope="module")
def z():
    return load_npz("tiny_a", "losses.npz") | {
        f"intended/{k}": v for k, v in load_npz("tiny_a", "losses_intended.npz").items()
    }


def test_silog(z):
    args = (z["silog_input"][:, 0], z["silog_target"][:, 0], z["silog_mask"][:, 0], z["silog_si"])
    assert rel_err(L.silog_loss(*args), z["intended/silog_intended"]) < TOL
    assert rel_err(L.silog_loss(*args, official=True), z["silog_out"]) < TOL
    mean = float(jnp.mean(L.silog_loss(*args)))
    assert abs(mean - float(z["intended/silog_intended_weighted_mean"])) < 1e-5


def test_camera(z):
    pred, gt = nhwc(z["regression_input"]), nhwc(z["regression_target"])
    assert rel_err(L.camera_loss(pred, gt), z["intended/regression_intended"]) < TOL
    assert rel_err(L.camera_loss(pred, gt, official=True), z["regression_out"]) < TOL
    w = 0.25 * float(jnp.mean(L.camera_loss(pred, gt)))
    assert abs(w - float(z["intended/regression_intended_weighted_mean"])) < 1e-6


def test_invariance(z):
    f = nhwc(z["selfdistill_input"])
    args = (f, z["selfdistill_intrinsics"], z["selfdistill_mask"][:, 0], z["selfdistill_flips"])
    assert rel_err(L.invariance_loss(*args), z["intended/selfdistill_intended"]) < TOL
    assert rel_err(L.invariance_loss(*args, official=True), z["selfdistill_out"][..., 0, 0]) < TOL
    pair0 = L.invariance_loss(*(a[:2] for a in args), official=True)
    assert rel_err(pair0, z["selfdistill_pair0_out"][..., 0, 0]) < TOL
    w = 0.1 * float(jnp.mean(L.invariance_loss(*args)))
    assert abs(w - float(z["intended/selfdistill_intended_weighted_mean"])) < 1e-6


def test_invariance_zero_for_consistent_views():
    """Two views related exactly by the crop/zoom the loss undoes give (almost) zero loss."""
    rng = np.random.default_rng(0)
    h, w = 8, 10
    base = rng.standard_normal((h, w, 4)).astype(np.float32)
    # View B = view A shifted by 2 cells right and 1 down (same focal): a pure crop offset.
    K_a = np.array([[140.0, 0, 70], [0, 140, 56], [0, 0, 1]], np.float32)
    K_b = K_a.copy()
    K_b[0, 2] += 2 * 14
    K_b[1, 2] += 1 * 14
    feat_b = np.zeros_like(base)
    feat_b[1:, 2:] = base[:-1, :-2]
    mask_b = np.zeros((h * 14, w * 14), bool)
    mask_b[14:, 28:] = True
    feats = np.stack([base, feat_b])
    masks = np.stack([np.ones((h * 14, w * 14), bool), mask_b])
    loss = L.invariance_loss(feats, np.stack([K_a, K_b]), masks, np.zeros(2, bool))
    np.testing.assert_allclose(loss, np.sqrt(1e-5 + 1e-4), rtol=1e-5)
    # A wrong relation is detected.
    K_b[0, 2] += 14
    loss = L.invariance_loss(feats, np.stack([K_a, K_b]), masks, np.zeros(2, bool))
    assert float(loss[0]) > 0.5


def test_gradients_match_official(tiny_a):
    """dS/dparam for S = <w, depth> + <w, K[:2]> + <w, F16>, every parameter (fixture README)."""
    cfg, params = tiny_a
    z = load_npz("tiny_a", "grads_b2_56x70.npz")
    ref = load_file(fixture_path("tiny_a", "grads_b2_56x70.safetensors"))
    x = jnp.asarray(nhwc(z["image"]))

    def S(p):
        out = UniDepthNet(cfg).apply({"params": p}, x)
        return (
            jnp.sum(z["w_depth"][:, 0] * out["depth"])
            + jnp.sum(z["w_int"] * out["intrinsics"][:, :2, :])
            + jnp.sum(nhwc(z["w_feat"]) * out["depth_features"])
        )

    s, grads = jax.jit(jax.value_and_grad(S))(params)
    assert abs(float(s) - float(z["S"])) <= 1e-7 * float(np.sum(z["S_abs_terms"]))
    ours = keymap.params_to_state_dict(jax.device_get(grads))
    errs = {}
    for key, g in ref.items():
        if key in keymap.UNUSED_OFFICIAL_KEYS:
            assert not np.any(g), key  # never read, so never a gradient
            continue
        if not np.any(g):
            # Exactly zero where the official code detaches/freezes (patch embedding).
            assert np.all(ours[key] == 0), f"{key} must get exactly zero gradient"
            continue
        errs[key] = rel_err(ours[key], g)
    worst = max(errs, key=errs.get)
    print(f"\ngradients: {len(errs)} tensors, worst {worst} {errs[worst]:.1e}")
    assert errs[worst] < 1e-4
    zero = [k for k, g in ref.items() if not np.any(g) and k not in keymap.UNUSED_OFFICIAL_KEYS]
    assert sorted(zero) == [
        "pixel_encoder.patch_embed.proj.bias",
        "pixel_encoder.patch_embed.proj.weight",
    ]
