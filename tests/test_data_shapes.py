"""Per-batch network shape: official sampler, bucketed and fixed modes, (seed, step) purity."""

import math

import numpy as np
import pytest

from unidepth_jax.data import shapes
from unidepth_jax.data.config import default_data_config


def _uniform(rng, low, high):
    """Legacy `np.random.uniform`, which accepts low > high."""
    return low + (high - low) * rng.random()


def _official_reference(rng):
    """docs/official_behaviour.md §5.2 written out literally, with the config's swapped bounds."""
    ratio = _uniform(rng, 0.66, 2.0)
    p_lo, p_hi = 400000 // 196, 200000 // 196
    if ratio > 1:
        h_t = _uniform(rng, max(15, math.sqrt(p_lo / ratio)), math.sqrt(p_hi / ratio))
        w_t = h_t * ratio
    else:
        w_t = _uniform(rng, max(15, math.sqrt(p_lo * ratio)), math.sqrt(p_hi * ratio))
        h_t = w_t / ratio
    return int(h_t) * 14, int(w_t) * 14


def _cdf_gap(a, b):
    grid = np.union1d(a, b)
    ca = np.searchsorted(np.sort(a), grid, side="right") / len(a)
    cb = np.searchsorted(np.sort(b), grid, side="right") / len(b)
    return np.abs(ca - cb).max()


def test_official_sampler_reproduces_the_reference_distribution():
    c = default_data_config().shape.to_dict()
    rng_a, rng_b = np.random.default_rng(0), np.random.default_rng(1)
    ours = np.array([shapes.sample_official_shape(rng_a, c) for _ in range(4000)])
    ref = np.array([_official_reference(rng_b) for _ in range(4000)])
    for k in range(2):  # heights, widths: two-sample Kolmogorov-Smirnov distance
        assert _cdf_gap(ours[:, k], ref[:, k]) < 0.04
    assert _cdf_gap(ours[:, 0] * ours[:, 1], ref[:, 0] * ref[:, 1]) < 0.04
    assert (ours % 14 == 0).all()
    assert 170000 <= (ours[:, 0] * ours[:, 1]).min() and (ours[:, 0] * ours[:, 1]).max() <= 400000
    assert 0.6 <= (ours[:, 1] / ours[:, 0]).min() and (ours[:, 1] / ours[:, 0]).max() <= 2.1


def test_shape_is_a_pure_function_of_seed_and_step():
    c = default_data_config().shape.to_dict()
    a = [shapes.shape_for_step(3, k, c) for k in range(20)]
    assert a == [shapes.shape_for_step(3, k, c) for k in range(20)]
    assert len(set(a)) > 10
    assert a != [shapes.shape_for_step(4, k, c) for k in range(20)]


def test_bucket_mode_only_yields_buckets():
    c = default_data_config().shape.to_dict()
    c.update(mode="buckets", buckets=((462, 616), (420, 840), (588, 392)))
    got = {shapes.shape_for_step(0, k, c) for k in range(200)}
    assert got == {(462, 616), (420, 840), (588, 392)}
    c.update(buckets=())
    auto = shapes.auto_buckets(c)
    assert 2 <= len(auto) <= 6 and all(h % 14 == 0 and w % 14 == 0 for h, w in auto)
    assert {shapes.shape_for_step(0, k, c) for k in range(200)} <= set(auto)


def test_fixed_mode_and_small_bounds():
    c = default_data_config().shape.to_dict()
    c.update(mode="fixed", fixed_shapes=((56, 70), (42, 84)))
    got = [shapes.shape_for_step(1, k, c) for k in range(50)]
    assert set(got) == {(56, 70), (42, 84)}
    c.update(fixed_shapes=())
    with pytest.raises(ValueError, match="fixed_shapes"):
        shapes.shape_for_step(1, 0, c)
    # A tiny continuous range, as a CPU config would use: 3-6k pixels, >= 3 patches a side.
    c.update(mode="continuous", pixels_min=3000, pixels_max=6000, height_min=3, width_min=3)
    for k in range(100):
        h, w = shapes.shape_for_step(0, k, c)
        assert h >= 42 and w >= 42 and h * w <= 6000 and h % 14 == w % 14 == 0


def test_largest_shape_bounds_every_draw():
    """The preflight's shape: no step of the continuous sampler draws more pixels, and the
    policy reaches it (a small pixel range, so the largest is drawn within the steps)."""
    c = default_data_config().shape.to_dict()
    c.update(mode="continuous", pixels_min=20000, pixels_max=40000, height_min=3, width_min=3)
    big = shapes.largest_shape(c)
    drawn = {shapes.shape_for_step(0, k, c) for k in range(3000)}
    assert max(h * w for h, w in drawn) == big[0] * big[1]
    c.update(mode="buckets")
    assert shapes.largest_shape(c) == max(shapes.auto_buckets(c), key=lambda s: s[0] * s[1])
