"""Built-in synthetic rooms and streets: determinism, valid depth, camera, metric scale."""

import math

import numpy as np
import pytest

from unidepth_jax import pixels
from unidepth_jax.data.synthetic import SyntheticScenes

SIZE = (48, 64)


def test_samples_are_deterministic_per_seed_split_and_index():
    a = SyntheticScenes("mixed", num_samples=10, seed=3, image_size=SIZE)
    b = SyntheticScenes("mixed", num_samples=10, seed=3, image_size=SIZE)
    for i in (0, 7):
        x, y = a[i], b[i]
        for k in ("rgb", "depth", "K", "eval_mask"):
            np.testing.assert_array_equal(x[k], y[k])
    assert not np.array_equal(a[0]["rgb"], a[1]["rgb"])
    other_seed = SyntheticScenes("mixed", num_samples=10, seed=4, image_size=SIZE)
    assert not np.array_equal(a[0]["rgb"], other_seed[0]["rgb"])
    val = SyntheticScenes("mixed", split="val", num_samples=10, seed=3, image_size=SIZE)
    assert not np.array_equal(a[0]["rgb"], val[0]["rgb"])


def test_random_access_source_interface():
    ds = SyntheticScenes("indoor", num_samples=5, image_size=SIZE)
    assert len(ds) == 5
    x = ds[4]
    assert x["rgb"].shape == (*SIZE, 3) and x["rgb"].dtype == np.uint8
    assert x["depth"].shape == SIZE and x["depth"].dtype == np.float32
    assert x["K"].shape == (3, 3) and x["K"].dtype == np.float32
    assert x["dataset"] == "synthetic_indoor"
    with pytest.raises(IndexError):
        ds[5]
    with pytest.raises(ValueError, match="scene"):
        SyntheticScenes("forest")


def test_cache_renders_each_sample_once_and_returns_what_rendering_returns():
    plain = SyntheticScenes("mixed", num_samples=4, image_size=SIZE, spheres=2)
    cached = SyntheticScenes("mixed", num_samples=4, image_size=SIZE, spheres=2, cache=True)
    rendered = []
    render = cached._render_sample
    cached._render_sample = lambda i: rendered.append(i) or render(i)
    for i in (0, 3, 0, 3):
        x, y = plain[i], cached[i]
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert rendered == [0, 3]  # the second reads came from memory
    # What a reader does to its sample (augmentation in place) never reaches the cache.
    y = cached[3]
    y["rgb"][:] = 0
    y["depth"][:] = -1.0
    np.testing.assert_array_equal(cached[3]["rgb"], plain[3]["rgb"])
    np.testing.assert_array_equal(cached[3]["depth"], plain[3]["depth"])
    with pytest.raises(ValueError, match="cache must be True or False"):
        SyntheticScenes("indoor", cache="yes")
    from unidepth_jax.data.config import dataset_entry, default_data_config, validate_data_config

    c = default_data_config()
    c.datasets = [dataset_entry("synthetic", cache=1)]
    with pytest.raises(ValueError, match=r"datasets\[0\]\.cache"):
        validate_data_config(c)


def test_cameras_span_the_fov_and_principal_point_ranges():
    ds = SyntheticScenes("mixed", num_samples=40, image_size=SIZE)
    fovs, offsets = [], []
    for i in range(40):
        K = ds[i]["K"].astype(np.float64)
        fovs.append(2 * math.degrees(math.atan(SIZE[1] / 2 / K[0, 0])))
        offsets.append((K[0, 2] / SIZE[1] - 0.5, K[1, 2] / SIZE[0] - 0.5))
    fovs, offsets = np.array(fovs), np.abs(np.array(offsets))
    assert 40 <= fovs.min() < 55 and 95 < fovs.max() <= 110
    assert offsets.max() <= 0.05 and offsets.max() > 0.02


def test_indoor_depth_is_valid_and_bounded_by_the_room():
    ds = SyntheticScenes("indoor", num_samples=20, image_size=SIZE)
    for i in range(8):
        x = ds[i]
        assert (x["depth"] > 0).all()  # walls everywhere: no sky indoors
        pts = pixels.backproject(x["depth"], x["K"].astype(np.float64))
        # Rooms are at most 8 x 3.2 x 10 m.
        assert np.linalg.norm(pts, axis=-1).max() < math.sqrt(8**2 + 3.2**2 + 10**2)
        assert x["depth"].min() > 0.05
        np.testing.assert_array_equal(x["eval_mask"], x["depth"] < x["max_depth"])


def test_outdoor_sky_and_far_surfaces_are_invalid():
    ds = SyntheticScenes("outdoor", num_samples=20, image_size=SIZE)
    any_sky = False
    for i in range(8):
        x = ds[i]
        d = x["depth"]
        assert d.max() <= 80.0
        assert (d > 0).mean() > 0.3
        # Invalid pixels are the sky and the far end of the street, above the ground nearby.
        invalid = d == 0
        if invalid.any():
            any_sky = True
            assert np.nonzero(invalid)[0].max() < 0.8 * SIZE[0]
        # The bottom row looks at the road or sidewalk, close by.
        assert (d[-1] > 0).all() and np.median(d[-1]) < 15.0
    assert any_sky


def _ground_plane_height(x):
    """Camera height above the plane fitted to the bottom rows (robust, metres)."""
    pts = pixels.backproject(x["depth"], x["K"].astype(np.float64))[-4:].reshape(-1, 3)
    pts = pts[pts[:, 2] > 0]
    centre = np.median(pts, axis=0)
    _, _, vt = np.linalg.svd(pts - centre)
    normal = vt[-1]
    residual = np.abs((pts - centre) @ normal)
    return abs(centre @ normal), np.median(residual)


def test_metric_scale_camera_height_above_the_street():
    """The ground seen in the bottom rows is 1.3-2.5 m below the camera (car or pedestrian)."""
    ds = SyntheticScenes("outdoor", num_samples=50, image_size=(72, 96))
    heights = []
    for i in range(24):
        height, residual = _ground_plane_height(ds[i])
        if residual < 1e-3:  # bottom rows are one flat surface (no car or kerb in view)
            heights.append(height)
    assert len(heights) >= 8
    assert 1.3 <= min(heights) and max(heights) <= 2.6


def test_images_have_texture_and_both_scene_kinds_occur():
    ds = SyntheticScenes("mixed", num_samples=30, image_size=SIZE)
    kinds = {ds[i]["scene"] for i in range(12)}
    assert kinds == {"indoor", "outdoor"}
    x = ds[0]["rgb"].astype(np.float64)
    assert x.std() > 10  # not flat colour
    assert np.abs(np.diff(x, axis=1)).mean() > 1.0


def test_oblique_cameras_turn_off_the_walls_and_the_street():
    """`oblique_deg` sets the yaw off the scene's axes; the default views are unchanged."""
    from unidepth_jax.data import synthetic

    def off_axis(build, oblique, n=24):
        out = []
        for i in range(n):
            sc, _, _ = build(np.random.default_rng([7, i]), oblique_deg=oblique)
            yaw = math.degrees(sc.path["yaw"])
            out.append(abs((yaw + 45.0) % 90.0 - 45.0))  # degrees off the nearest axis
        return np.array(out)

    for build in (synthetic._build_room, synthetic._build_street):
        # Off by 30-60 degrees from one axis is 30-45 degrees from the nearest one.
        oblique = off_axis(build, (30.0, 60.0))
        assert oblique.min() >= 29.999 and oblique.max() <= 45.0 + 1e-9
        assert (off_axis(build, None) < 25.0).mean() > 0.4  # the default: often near an axis
    default = SyntheticScenes("mixed", num_samples=4, image_size=SIZE)
    turned = SyntheticScenes("mixed", num_samples=4, image_size=SIZE, oblique_deg=(30, 60))
    for i in range(4):
        np.testing.assert_array_equal(default[i]["K"], turned[i]["K"])  # the same cameras
        assert not np.array_equal(default[i]["rgb"], turned[i]["rgb"])  # seen from elsewhere
    with pytest.raises(ValueError, match="oblique_deg"):
        SyntheticScenes("indoor", oblique_deg=(60, 30))
    # The config check names the field before any training starts.
    from unidepth_jax.data.config import dataset_entry, default_data_config, validate_data_config

    c = default_data_config()
    c.datasets = [dataset_entry("synthetic", oblique_deg=(30.0, 95.0))]
    with pytest.raises(ValueError, match=r"datasets\[0\]\.oblique_deg"):
        validate_data_config(c)
    c.datasets = [dataset_entry("synthetic", oblique_deg=(30.0, 60.0))]
    validate_data_config(c)


def test_spheres_rest_on_the_floor_and_leave_the_rest_of_the_scene_unchanged():
    """`spheres=n` adds balls in view; every ball pixel lies on a ball; nothing else moves."""
    from unidepth_jax.data import synthetic

    plain = SyntheticScenes("mixed", num_samples=4, image_size=SIZE)
    balls = SyntheticScenes("mixed", num_samples=4, image_size=SIZE, spheres=6)
    covered = []
    for i in range(4):
        a, b = plain[i], balls[i]
        np.testing.assert_array_equal(a["K"], b["K"])
        same = a["depth"] == b["depth"]
        np.testing.assert_array_equal(a["rgb"][same], b["rgb"][same])  # untouched pixels
        both = (a["depth"] > 0) & (b["depth"] > 0)
        assert (b["depth"][both] <= a["depth"][both] + 1e-4).all()  # balls only occlude
        covered.append(1.0 - same.mean())
    assert min(covered) > 0.0 and max(covered) < 0.6, covered

    hw = (96, 128)
    for build in (synthetic._build_room, synthetic._build_street):
        rng = np.random.default_rng([11, 0])
        K = synthetic._random_intrinsics(rng, *hw, (40.0, 110.0))
        sc, R, origin = build(rng)
        synthetic._add_spheres(sc, np.random.default_rng(3), K, R, origin, hw, 6)
        assert len(sc.spheres) >= 3
        _, depth = synthetic._render(sc, K, R, origin, hw, 80.0, 0)
        world = synthetic._rotate(pixels.backproject(depth, K).reshape(-1, 3), R) + origin
        gap = np.stack([np.linalg.norm(world - c, axis=1) - r for c, r, _ in sc.spheres])
        on_ball = np.abs(gap).min(0) < 1e-6 * np.maximum(depth.reshape(-1), 1.0)
        for c, r, _ in sc.spheres:
            assert abs(c[1] - r) < 1e-9  # resting on the floor / road
        # Placed where nothing blocks the view; a far ball may still fall between pixel
        # centres or behind a nearer ball.
        seen = (np.abs(gap) < 1e-6 * 80).any(1)
        assert seen.mean() >= 0.5, seen
        assert on_ball.sum() > 0.02 * depth.size
    with pytest.raises(ValueError, match="spheres"):
        SyntheticScenes("indoor", spheres=-1)
    from unidepth_jax.data.config import dataset_entry, default_data_config, validate_data_config

    c = default_data_config()
    c.datasets = [dataset_entry("synthetic", spheres=2.5)]
    with pytest.raises(ValueError, match=r"datasets\[0\]\.spheres"):
        validate_data_config(c)


def test_sphere_radius_makes_balls_of_that_size_from_the_same_stream():
    """`sphere_radius=r`: every ball r metres, placed as if the default radius draw had been
    made and then replaced by r; (lo, hi): drawn in that range. The camera and the scene
    behind the balls are the default ones, and the default radii are unchanged."""
    from unidepth_jax.data import synthetic

    class DrawThenReplace:  # the default stream, each radius draw replaced by `r`
        def __init__(self, rng, bounds, r):
            self.rng, self.bounds, self.r = rng, bounds, r

        def uniform(self, lo=0.0, hi=1.0):
            x = self.rng.uniform(lo, hi)
            return self.r if (lo, hi) == self.bounds else x

        def __getattr__(self, name):
            return getattr(self.rng, name)

    hw = (96, 128)
    for build, kind in ((synthetic._build_room, "indoor"), (synthetic._build_street, "outdoor")):
        balls = {}
        for radius in (None, (0.3, 0.3), (0.2, 0.25), "replaced"):
            rng = np.random.default_rng([11, 0])
            K = synthetic._random_intrinsics(rng, *hw, (40.0, 110.0))
            sc, R, origin = build(rng)
            srng = np.random.default_rng(3)
            if radius == "replaced":
                srng, radius = DrawThenReplace(srng, synthetic._SPHERE_RADIUS[kind], 0.3), None
                key = "replaced"
            else:
                key = radius
            synthetic._add_spheres(sc, srng, K, R, origin, hw, 6, radius)
            assert len(sc.spheres) >= 3, key
            balls[key] = sc.spheres
            for c, r, _ in sc.spheres:
                assert abs(c[1] - r) < 1e-9  # resting on the floor / road
        radii = {k: np.array([r for _, r, _ in v]) for k, v in balls.items()}
        lo, hi = synthetic._SPHERE_RADIUS[kind]
        assert lo <= radii[None].min() and radii[None].max() <= hi
        assert np.ptp(radii[None]) > 0.05  # the default sizes vary
        assert (radii[(0.3, 0.3)] == 0.3).all()
        assert (radii[(0.2, 0.25)] >= 0.2).all() and (radii[(0.2, 0.25)] <= 0.25).all()
        assert len(balls["replaced"]) == len(balls[(0.3, 0.3)])
        for (c1, r1, _), (c2, r2, _) in zip(balls["replaced"], balls[(0.3, 0.3)]):
            np.testing.assert_array_equal(c1, c2)
            assert r1 == r2

    bare = SyntheticScenes("mixed", num_samples=3, image_size=SIZE)
    plain = SyntheticScenes("mixed", num_samples=3, image_size=SIZE, spheres=6)
    one = SyntheticScenes("mixed", num_samples=3, image_size=SIZE, spheres=6, sphere_radius=0.5)
    for i in range(3):
        z, a, b = bare[i], plain[i], one[i]
        np.testing.assert_array_equal(a["K"], b["K"])
        assert not np.array_equal(a["depth"], b["depth"])  # other balls
        behind = (a["depth"] == z["depth"]) & (b["depth"] == z["depth"])
        assert behind.mean() > 0.4
        np.testing.assert_array_equal(a["rgb"][behind], b["rgb"][behind])
    given = SyntheticScenes(
        "indoor", num_samples=2, image_size=SIZE, spheres=6, sphere_radius=(0.12, 0.4)
    )
    default = SyntheticScenes("indoor", num_samples=2, image_size=SIZE, spheres=6)
    for i in range(2):  # the default range, given explicitly, is the default
        np.testing.assert_array_equal(default[i]["rgb"], given[i]["rgb"])
    for bad in (0.0, -1.0, 3.0, (0.4, 0.2), "big", True, (0.1, 0.2, 0.3)):
        with pytest.raises(ValueError, match="sphere_radius must be"):
            SyntheticScenes("indoor", spheres=2, sphere_radius=bad)
    from unidepth_jax.data.config import dataset_entry, default_data_config, validate_data_config

    c = default_data_config()
    c.datasets = [dataset_entry("synthetic", spheres=2, sphere_radius=(0.5, 0.1))]
    with pytest.raises(ValueError, match=r"datasets\[0\]\.sphere_radius"):
        validate_data_config(c)
    c.datasets = [dataset_entry("synthetic", spheres=2, sphere_radius=0.26)]
    validate_data_config(c)


def _hash_uint64_reference(ix, iy, seed):
    """The lattice hash written with uint64 products masked to 32 bits: what every scene and
    every number in docs/ was rendered with."""
    m = np.uint64(0xFFFFFFFF)
    h = (ix.astype(np.int64).astype(np.uint64) & m) * np.uint64(0x8DA6B343)
    h ^= (iy.astype(np.int64).astype(np.uint64) & m) * np.uint64(0xD8163841)
    h ^= np.uint64((seed * 0x9E3779B1) & 0xFFFFFFFF)
    h &= m
    h ^= h >> np.uint64(13)
    h = (h * np.uint64(0x5BD1E995)) & m
    h ^= h >> np.uint64(15)
    return h.astype(np.float64) / 4294967296.0


def test_texture_hash_and_noise_keep_their_values():
    """The uint32 hash, and value noise sharing products between lattice neighbours, give the
    bits of the uint64 form: the scenes (and every result trained on them) stay the same."""
    from unidepth_jax.data import synthetic

    rng = np.random.default_rng(0)
    ix = np.floor(rng.uniform(-3e6, 3e6, 4096))
    iy = np.floor(rng.uniform(-3e6, 3e6, 4096))
    for seed in (0, 1, 12345, -7, 2**31 + 5):
        np.testing.assert_array_equal(
            synthetic._hash(ix, iy, seed), _hash_uint64_reference(ix, iy, seed)
        )
    s, t = rng.uniform(-50, 50, 4096), rng.uniform(-50, 50, 4096)
    for scale, seed in ((0.6, 3), (0.07, 11)):
        x, y = s / scale, t / scale
        i, j = np.floor(x), np.floor(y)
        fx, fy = x - i, y - j
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        a, b = _hash_uint64_reference(i, j, seed), _hash_uint64_reference(i + 1, j, seed)
        c, d = _hash_uint64_reference(i, j + 1, seed), _hash_uint64_reference(i + 1, j + 1, seed)
        want = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
        np.testing.assert_array_equal(synthetic._value_noise(s, t, scale, seed), want)
