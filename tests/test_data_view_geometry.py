"""Paired views are geometrically exact: K updates, back-projection, view-to-view mapping."""

import numpy as np
import pytest

from unidepth_jax import pixels
from unidepth_jax.data import augment, view_geometry
from unidepth_jax.data.config import default_data_config

H0, W0 = 60, 80


def _scene(seed: int):
    """A tilted-plane depth with a unique value per pixel, a smooth RGB pattern and a K."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(40.0, 110.0)
    K = np.array(
        [[f, 0, W0 / 2 + rng.uniform(-4, 4)], [0, f, H0 / 2 + rng.uniform(-3, 3)], [0, 0, 1]]
    )
    u, v = view_geometry.pixel_grid((H0, W0))
    plane = 2.0 + 0.02 * u + 0.01 * v
    # A tiny per-pixel offset makes each depth value identify its source pixel.
    depth = (plane + 1e-4 * rng.permutation(H0 * W0).reshape(H0, W0) / (H0 * W0)).astype(np.float32)
    rgb = _pattern(u, v)
    return dict(rgb=rgb, depth=depth, K=K.astype(np.float32)), K


def _pattern(u, v):
    """Smooth RGB in original-pixel coordinates (steep enough to expose half-pixel errors)."""
    r = 127 + 100 * np.sin(2 * np.pi * u / 40.0)
    g = 127 + 100 * np.cos(2 * np.pi * v / 30.0)
    b = 127 + 60 * np.sin(2 * np.pi * (u + v) / 50.0)
    return np.clip(np.rint(np.stack([r, g, b], -1)), 0, 255).astype(np.uint8)


def _aug(**overrides):
    aug = default_data_config().augment.to_dict()
    aug.update(photometric=False)
    aug.update(overrides)
    return aug


def _unnormalise(image):
    return (image * augment.IMAGENET_STD + augment.IMAGENET_MEAN) * 255.0


def test_intrinsics_updates_follow_the_pixel_convention():
    K = np.array([[100.0, 0, 40.3], [0, 90.0, 30.7], [0, 0, 1]])
    point = np.array([0.3, -0.2, 2.5])
    u, v = view_geometry.project(point, K)
    left, top, zoom, width = 7.0, -3.0, 1.7, 96
    Kv = view_geometry.view_intrinsics(K, zoom, left, top, flip=False, width=width)
    uv, vv = view_geometry.project(point, Kv)
    np.testing.assert_allclose([uv, vv], [(u - left) * zoom, (v - top) * zoom])
    Kf = view_geometry.view_intrinsics(K, zoom, left, top, flip=True, width=width)
    mirrored = point * np.array([-1.0, 1.0, 1.0])
    uf, vf = view_geometry.project(mirrored, Kf)
    np.testing.assert_allclose([uf, vf], [width - (u - left) * zoom, (v - top) * zoom])


@pytest.mark.parametrize("crop_mode", ["official", "paper"])
def test_view_pixels_backproject_onto_the_source_points(crop_mode):
    """Each view pixel, back-projected with the view's K, lands on the pixel it came from."""
    checked = clear_total = 0
    flips = set()
    for seed in range(12):
        sample, K = _scene(seed)
        out_shape = [(42, 56), (56, 42), (84, 112), (28, 70)][seed % 4]
        rng = np.random.default_rng(100 + seed)
        views = augment.make_views(sample, out_shape, rng, _aug(crop_mode=crop_mode), 2)
        for v in range(2):
            Kv = views["K"][v].astype(np.float64)
            depth = views["depth"][v]
            flip = bool(views["flip"][v])
            flips.add(flip)
            pts = pixels.backproject(depth, Kv)
            if flip:
                pts[..., 0] *= -1.0  # a flip mirrors the scene
            sel = depth > 0
            assert sel.sum() > 50
            uo, vo = np.full(depth.shape, np.nan), np.full(depth.shape, np.nan)
            uo[sel], vo[sel] = view_geometry.project(pts[sel], K)
            # The depth value is copied from one of the 4 original pixels around (uo, vo).
            j0 = np.floor(uo[sel] - 0.5).astype(int)
            i0 = np.floor(vo[sel] - 0.5).astype(int)
            found = np.zeros(sel.sum(), bool)
            for di in (0, 1):
                for dj in (0, 1):
                    ii = np.clip(i0 + di, 0, H0 - 1)
                    jj = np.clip(j0 + dj, 0, W0 - 1)
                    found |= sample["depth"][ii, jj] == depth[sel]
            assert found.all(), f"seed {seed} view {v}: {np.mean(~found):.1%} pixels off"
            # Away from the border it is the original pixel containing (uo, vo), the nearest
            # of the 4 (skipping ties on pixel edges, e.g. at zoom 0.5).
            us, vs = uo[sel], vo[sel]
            interior = (us > 1) & (us < W0 - 1) & (vs > 1) & (vs < H0 - 1)
            fu, fv = us - np.floor(us), vs - np.floor(vs)
            clear = interior & (np.abs(fu - 0.5) < 0.49) & (np.abs(fv - 0.5) < 0.49)
            clear_total += int(clear.sum())
            src = sample["depth"][np.floor(vs[clear]).astype(int), np.floor(us[clear]).astype(int)]
            assert (src == depth[sel][clear]).all()
            # The 3D point matches the plane within one original pixel (per axis) of
            # resampling: slope 0.02 + 0.01 per pixel.
            plane = 2.0 + 0.02 * uo[sel] + 0.01 * vo[sel]
            assert np.abs(plane - depth[sel]).max() < 0.0302
            # The image follows the same geometry: compare with the pattern at (uo, vo).
            img = _unnormalise(views["image"][v])
            with np.errstate(invalid="ignore"):
                inner = sel & (uo > 3) & (uo < W0 - 3) & (vo > 3) & (vo < H0 - 3)
            expect = _pattern(uo[inner], vo[inner]).astype(np.float64)
            err = np.abs(img[inner] - expect)
            assert np.percentile(err, 99) < 6.0 and err.mean() < 2.0, (seed, v, err.max())
            checked += int(sel.sum())
    assert checked > 10000 and clear_total > 0.5 * checked
    assert flips == {False, True}


def _to_original(u, v, views, k, width):
    """Original-image position of view k's pixel position (u, v), from zoom/crop_offset/flip."""
    u = width - u if views["flip"][k] else u
    zoom = float(views["zoom"][k])
    left, top = views["crop_offset"][k]
    return u / zoom + left, v / zoom + top


@pytest.mark.parametrize("flip_p", [0.0, 1.0])
def test_view_a_to_b_mapping_sends_matching_pixels_onto_each_other(flip_p):
    for seed in range(8):
        sample, K = _scene(seed)
        out_shape = (42, 56)
        views = augment.make_views(
            sample, out_shape, np.random.default_rng(seed), _aug(flip_p=flip_p), 2
        )
        Ka, Kb = views["K"][0].astype(np.float64), views["K"][1].astype(np.float64)
        fa, fb = bool(views["flip"][0]), bool(views["flip"][1])
        assert fa == fb == (flip_p == 1.0)
        # Exact check against the documented view relation (zoom, crop_offset, flip).
        u, v = view_geometry.pixel_grid(out_shape)
        ub, vb = view_geometry.map_pixels_a_to_b(u, v, Ka, Kb, fa, fb)
        np.testing.assert_allclose(
            _to_original(u, v, views, 0, out_shape[1]),
            _to_original(ub, vb, views, 1, out_shape[1]),
            atol=1e-3,
        )
        # Data check: view A's depth carried onto B's grid agrees with B's depth.
        warped, inside = view_geometry.warp_a_to_b(views["depth"][0], Ka, Kb, out_shape, fa, fb)
        both = inside & (warped > 0) & (views["depth"][1] > 0)
        assert both.sum() > 100
        err = np.abs(warped[both] - views["depth"][1][both])
        zooms = views["zoom"]
        # Nearest-neighbour on both grids: within ~1.5 original pixels of plane slope.
        assert err.max() < 0.03 * (1.0 + 1.0 / zooms.min()), err.max()
        assert np.median(err) < 0.02


def test_mapping_handles_views_flipped_differently():
    sample, K = _scene(3)
    out_shape = (42, 56)
    views = augment.make_views(sample, out_shape, np.random.default_rng(5), _aug(flip_p=0.0), 2)
    # Flip view B by hand (image mirrored, cx -> W - cx), as a one-sided flip would do.
    depth_b = views["depth"][1][:, ::-1]
    Kb = view_geometry.flip_intrinsics(views["K"][1].astype(np.float64), out_shape[1])
    Ka = views["K"][0].astype(np.float64)
    warped, inside = view_geometry.warp_a_to_b(views["depth"][0], Ka, Kb, out_shape, False, True)
    both = inside & (warped > 0) & (depth_b > 0)
    assert both.sum() > 100
    assert np.median(np.abs(warped[both] - depth_b[both])) < 0.02
    # Ignoring the flip would mirror the mapping and break the agreement.
    wrong, inside_w = view_geometry.warp_a_to_b(views["depth"][0], Ka, Kb, out_shape, False, False)
    bad = inside_w & (wrong > 0) & (depth_b > 0)
    assert np.median(np.abs(wrong[bad] - depth_b[bad])) > 0.05


def test_invariance_alignment_matches_the_reference_formula():
    Ka = np.array([[140.0, 0, 300.0], [0, 140.0, 200.0], [0, 0, 1]])
    Kb = np.array([[210.0, 0, 322.0], [0, 210.0, 190.0], [0, 0, 1]])
    out = view_geometry.invariance_alignment(Ka, Kb, (28, 42), downsample=14)
    z = 1.5
    assert out["zoom"] == pytest.approx(z)
    assert out["scaled_shape"] == (42, 63)
    assert out["left"] == int(322 / 14 - (300 / 14 - 0.5) * z - 0.5)
    assert out["top"] == int(190 / 14 - (200 / 14 - 0.5) * z - 0.5)
    assert out["left"] + out["right"] + 63 == 42
    assert out["top"] + out["bottom"] + 42 == 28
    flipped = view_geometry.invariance_alignment(Ka, Kb, (28, 42), flip_a=True, downsample=14)
    assert flipped["left"] == int(322 / 14 - (42 - 300 / 14 - 0.5) * z - 0.5)
