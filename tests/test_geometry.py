"""Geometry, resampling and spherical harmonics against the official values and properties."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import PARITY_TOL, load_npz, nhwc, rel_err

from unidepth_jax import geometry
from unidepth_jax.inference import Letterbox
from unidepth_jax.models.vit import interpolate_pos_embed


@pytest.fixture(scope="module")
def geo():
    return load_npz("tiny_a", "geometry.npz")


def test_spherical_harmonics_match_official(geo):
    ours = geometry.spherical_harmonics(jnp.asarray(geo["rsh_xyz"]), 8)
    assert ours.shape == (70, 81)
    err = rel_err(ours, geo["rsh_out"])
    print(f"\nSH max rel err {err:.1e}")
    assert err < PARITY_TOL


def test_spherical_harmonics_reference_table():
    # docs/official_behaviour.md §3.6 check vector; float64 values, float32 evaluation.
    table = {
        0: 0.282094791774,
        1: -0.234529205713,
        2: 0.390882009522,
        3: -0.175896904285,
        4: 0.188792368806,
        5: -0.419538597347,
        6: 0.290160240032,
        7: -0.314653948011,
        8: -0.055064440902,
        12: 0.059708213214,
        20: -0.197184259450,
        40: 0.477043416872,
        64: 0.011099762626,
        80: 0.005166280307,
    }
    y = np.asarray(geometry.spherical_harmonics(jnp.asarray([[0.36, 0.48, 0.80]]), 8))[0]
    for c, v in table.items():
        assert abs(y[c] - v) < 3e-6, (c, y[c], v)


def _sphere_quadrature(n_theta: int = 40, n_phi: int = 80):
    """Gauss-Legendre in cos(polar) x uniform azimuth: exact for degree < 2*min(n) - 1."""
    t, wt = np.polynomial.legendre.leggauss(n_theta)
    az = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    z = np.repeat(t, n_phi)
    r = np.sqrt(1 - z**2)
    x, y = r * np.cos(np.tile(az, n_theta)), r * np.sin(np.tile(az, n_theta))
    w = np.repeat(wt, n_phi) * (2 * np.pi / n_phi)
    return np.stack([x, y, z], -1), w


def test_spherical_harmonics_orthonormal():
    """The 81 channels are orthonormal on the sphere: sum_q w Y_i Y_j = delta_ij."""
    xyz, w = _sphere_quadrature()
    y = np.asarray(geometry.spherical_harmonics(jnp.asarray(xyz, jnp.float32), 8), np.float64)
    gram = (y * w[:, None]).T @ y
    err = np.abs(gram - np.eye(81)).max()
    print(f"\nSH Gram max |G - I| = {err:.1e}")
    assert err < 1e-5
    # Addition theorem: sum_c Y_c^2 = (L+1)^2 / (4 pi) pointwise.
    assert np.allclose((y**2).sum(-1), 81 / (4 * np.pi), rtol=1e-5)


def test_spherical_harmonics_any_degree():
    xyz, w = _sphere_quadrature()
    for deg in (0, 1, 3, 5):
        y = np.asarray(geometry.spherical_harmonics(jnp.asarray(xyz, jnp.float32), deg), np.float64)
        assert y.shape[-1] == (deg + 1) ** 2
        assert np.abs((y * w[:, None]).T @ y - np.eye((deg + 1) ** 2)).max() < 1e-5


def test_generate_rays_and_points(geo):
    h, w = (int(v) for v in geo["rays_hw"])
    rays, angles = geometry.generate_rays(jnp.asarray(geo["rays_K"]), (h, w))
    assert rel_err(rays.reshape(2, h * w, 3), geo["rays_out"]) < PARITY_TOL
    assert rel_err(angles.reshape(2, h * w, 2), geo["angles_out"]) < PARITY_TOL
    sph = geo["sph_in"]
    pts = geometry.spherical_zbuffer_to_euclidean(
        jnp.asarray(sph[..., :2]), jnp.asarray(sph[..., 2])
    )
    assert rel_err(pts, geo["sph_to_euclid_out"]) < PARITY_TOL


def test_rays_reference_values():
    K = jnp.asarray([[[500.0, 0, 308], [0, 500, 231], [0, 0, 1]]])
    rays, angles = geometry.generate_rays(K, (462, 616))
    np.testing.assert_allclose(rays[0, 0, 0], [-0.487612, -0.365511, 0.792866], atol=2e-6)
    np.testing.assert_allclose(angles[0, 0, 0], [-0.551376, 1.944978], atol=2e-6)
    np.testing.assert_allclose(rays[0, -1, -1], [0.487612, 0.365511, 0.792866], atol=2e-6)
    # Points equal plain pinhole back-projection depth * K^-1 [u+0.5, v+0.5, 1].
    depth = jnp.full((1, 462, 616), 2.5)
    pts = np.asarray(geometry.spherical_zbuffer_to_euclidean(angles, depth))[0]
    u, v = np.meshgrid(np.arange(616) + 0.5, np.arange(462) + 0.5)
    np.testing.assert_allclose(pts[..., 0], 2.5 * (u - 308) / 500, atol=1e-5)
    np.testing.assert_allclose(pts[..., 1], 2.5 * (v - 231) / 500, atol=1e-5)


@pytest.mark.parametrize(
    "case",
    ["down_13x17_to_5x7_aa", "down_13x17_to_5x7_noaa", "up_4x5_to_9x13_aa", "up_4x5_to_9x13_noaa"],
)
def test_flat_interpolate(geo, case):
    oh, ow, nh, nw, aa = (int(v) for v in geo[f"flat_interp_{case}_meta"])
    ours = geometry.flat_resize(
        jnp.asarray(geo[f"flat_interp_{case}_in"]), (oh, ow), (nh, nw), antialias=bool(aa)
    )
    assert rel_err(ours, geo[f"flat_interp_{case}_out"]) < PARITY_TOL


def test_ray_downsampling(geo):
    h, w = (int(v) for v in geo["rays_hw"])
    rays = jnp.asarray(geo["rays_out"])
    for s in ("16", "8", "4"):
        oh, ow, nh, nw, aa = (int(v) for v in geo[f"flat_interp_rays_down{s}_meta"])
        assert (oh, ow) == (h, w)
        ours = geometry.flat_resize(rays, (oh, ow), (nh, nw), antialias=bool(aa))
        assert rel_err(ours, geo[f"flat_interp_rays_down{s}_out"]) < PARITY_TOL


def test_resize_antialias_and_align_corners(geo):
    x = jnp.asarray(nhwc(geo["resize_aa_in"]))
    for hw in ((39, 70), (61, 97)):
        ours = geometry.resize_bilinear(x, hw, antialias=True)
        assert rel_err(ours, nhwc(geo[f"resize_aa_out_{hw[0]}x{hw[1]}"])) < PARITY_TOL
    up = geometry.upsample2x_align_corners(jnp.asarray(nhwc(geo["upsampling_bilinear2d_in"])))
    assert rel_err(up, nhwc(geo["upsampling_bilinear2d_out"])) < PARITY_TOL


def test_pos_embed_interpolation(geo, tiny_a):
    _, params = tiny_a
    table = params["pixel_encoder"]["pos_embed"]
    for hw in ((56, 70), (70, 56), (70, 84), (70, 98), (84, 112), (140, 140), (518, 518)):
        ours = interpolate_pos_embed(jnp.asarray(table), hw[0] // 14, hw[1] // 14, 0.1)
        ref = geo[f"pos_interp_{hw[0]}x{hw[1]}"]
        assert rel_err(ours, ref) < PARITY_TOL, hw
    # The offset matters: size-based resampling (offset 0) is a different grid.
    off0 = interpolate_pos_embed(jnp.asarray(table), 5, 6, 0.0)
    assert rel_err(off0, geo["pos_interp_70x84"]) > 1e-3


def test_bicubic_kernel_weights():
    """PyTorch's A=-0.75 cubic (docs/official_behaviour.md §3.3), not JAX's Keys A=-0.5."""
    a = -0.75
    k1 = lambda s: ((a + 2) * s - (a + 3)) * s * s + 1  # noqa: E731
    k2 = lambda s: ((a * s - 5 * a) * s + 8 * a) * s - 4 * a  # noqa: E731
    np.testing.assert_allclose(
        [k2(1.3), k1(0.3), k1(0.7), k2(1.7)], [-0.11025, 0.83125, 0.32625, -0.04725], atol=1e-9
    )
    w = geometry.torch_bicubic_weights(8, 16, 2.0)
    # Output 3 samples real = (3 + 0.5) / 2 - 0.5 = 1.25, i.e. t = 0.25 over taps 0..3.
    t = 0.25
    np.testing.assert_allclose(w[3, 0:4], [k2(t + 1), k1(t), k1(1 - t), k2(2 - t)], atol=1e-12)
    # Border taps are clamped, not renormalised: output 0 (real = -0.25, t = 0.75) piles
    # the taps at -2, -1 and 0 onto index 0.
    t0 = 0.75
    assert abs(w[0, 0] - (k2(t0 + 1) + k1(t0) + k1(1 - t0))) < 1e-12


def test_sine_position_encoding(geo):
    for hw in ((4, 5), (5, 7)):
        ours = geometry.sine_position_encoding(*hw, 32)
        assert rel_err(ours, nhwc(geo[f"pos_sine_32_{hw[0]}x{hw[1]}"])[0]) < PARITY_TOL


def test_sine_position_reference_values():
    pe = geometry.sine_position_encoding(33, 44, 256)
    np.testing.assert_allclose(
        pe[0, 0, [0, 1, 2, 256, 257]], [0.189251, 0.981929, 0.176255, 0.142315, 0.989821], atol=2e-6
    )
    np.testing.assert_allclose(
        pe[10, 20, [0, 1, 256, 257]], [0.866025, -0.5, 0.142315, -0.989821], atol=2e-6
    )


@pytest.mark.parametrize(
    "hw0, ratio, resized, pads",
    [
        ((480, 640), 0.9625, (462, 616), (0, 0, 0, 0)),
        ((375, 1242), 0.495974, (186, 616), (0, 0, 138, 138)),
        ((352, 1216), 0.506579, (178, 616), (0, 0, 142, 142)),
        ((1080, 1920), 0.320833, (346, 616), (0, 0, 58, 58)),
        ((1216, 1936), 0.318182, (387, 616), (0, 0, 37, 38)),
        ((640, 480), 0.721875, (462, 346), (135, 135, 0, 0)),
        ((97, 151), 4.079470, (396, 616), (0, 0, 33, 33)),
    ],
)
def test_letterbox_table(hw0, ratio, resized, pads):
    box = Letterbox.fit(hw0, (462, 616))
    assert math.isclose(box.ratio, ratio, rel_tol=1e-5)
    assert box.resized == resized
    assert (box.pad_left, box.pad_right, box.pad_top, box.pad_bottom) == pads


def test_letterbox_fixture_values():
    z = load_npz("tiny_a", "infer_K.npz")
    box = Letterbox.fit((50, 90), tuple(int(v) for v in z["image_shape"]))
    assert math.isclose(box.ratio, float(z["ratio"]), rel_tol=1e-12)
    assert box.resized == tuple(int(v) for v in z["resized_hw"])
    assert (box.pad_left, box.pad_right, box.pad_top, box.pad_bottom) == tuple(
        int(v) for v in z["pads_lrtb"]
    )
    K = box.to_network(jnp.asarray(z["K"])[None])
    assert rel_err(K, z["K_network"]) < 1e-6
    assert rel_err(box.to_input(K), z["K"][None]) < 1e-6


def test_check_intrinsics_errors():
    good = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    assert geometry.check_intrinsics(good).dtype == np.float32
    with pytest.raises(ValueError, match="shape"):
        geometry.check_intrinsics(np.eye(4))
    with pytest.raises(ValueError, match="NaN or Inf"):
        geometry.check_intrinsics(np.where(np.eye(3) > 0, np.nan, 0))
    with pytest.raises(ValueError, match="focal"):
        geometry.check_intrinsics(np.diag([0.0, 500.0, 1.0]))
    with pytest.raises(ValueError, match="singular"):
        geometry.check_intrinsics(np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 0]]))
