"""Crop-and-resize primitives: antialiased bicubic images, nearest-valid-corner depth."""

import cv2
import numpy as np

from unidepth_jax.data import resample


def _image(h=40, w=50, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_integer_crop_at_zoom_one_is_an_exact_slice():
    img = _image()
    out = resample.resample_image(img, (20, 30), zoom=1.0, left=7, top=5)
    np.testing.assert_array_equal(out, img[5:25, 7:37])


def _affine_weights(n_out: int, n_in: int, zoom: float, offset: float) -> np.ndarray:
    """The taps of `resample.affine_taps` as a dense (n_out, n_in) matrix."""
    index, weight = resample.affine_taps(n_out, n_in, zoom, offset)
    dense = np.zeros((n_out, n_in))
    np.add.at(dense, (np.repeat(np.arange(n_out), index.shape[1]), index.ravel()), weight.ravel())
    return dense


def test_weights_are_normalised_and_vanish_outside_the_image():
    w = _affine_weights(30, 20, zoom=1.3, offset=-8.0)
    sums = w.sum(axis=1)
    centres = (np.arange(30) + 0.5) / 1.3 - 8.0
    inside = (centres > 0) & (centres < 20)
    np.testing.assert_allclose(sums[inside], 1.0, atol=1e-9)
    # Outputs whose kernel support (2 px) misses the image entirely get no weight.
    assert (sums[centres < -2.0] == 0).all()


def test_upsampling_matches_bicubic_on_a_smooth_image():
    # cv2's bicubic uses A = -0.75 (PIL/torchvision: -0.5), so agreement is only approximate.
    y, x = np.mgrid[0:32, 0:40]
    img = np.stack([127 + 100 * np.sin(x / 6.0), 127 + 100 * np.cos(y / 5.0), 0 * x + 90], -1)
    img = np.rint(img).astype(np.uint8)
    ours = resample.resample_image(img, (64, 80), zoom=2.0, left=0, top=0).astype(float)
    ref = cv2.resize(img, (80, 64), interpolation=cv2.INTER_CUBIC).astype(float)
    assert np.abs(ours - ref)[4:-4, 4:-4].max() <= 3.0


def test_downsampling_is_antialiased():
    # A 1-pixel checkerboard seen at zoom 1/4: without antialiasing the output would be
    # black/white samples; with it, close to the mean grey.
    y, x = np.mgrid[0:64, 0:64]
    board = (((x + y) % 2) * 255).astype(np.uint8)[..., None].repeat(3, -1)
    out = resample.resample_image(board, (16, 16), zoom=0.25, left=0, top=0).astype(float)
    assert np.abs(out[2:-2, 2:-2] - 127.5).max() < 8.0


def test_nearest_valid_corner_picks_the_closest_valid_neighbour():
    values = np.array([[1.0, 2.0], [3.0, 0.0]], np.float32)
    # Position (0.6, 0.6) is closest to the invalid (1, 1): next closest valid wins (a tie
    # between (0, 1) and (1, 0) resolves to the first in scan order).
    out = resample.resample_nearest_valid(values, np.array([0.6]), np.array([0.6]))
    assert out[0, 0] in (2.0, 3.0)
    out = resample.resample_nearest_valid(values, np.array([0.6]), np.array([0.2]))
    assert out[0, 0] == 3.0
    out = resample.resample_nearest_valid(values, np.array([0.1]), np.array([0.9]))
    assert out[0, 0] == 2.0
    # No valid neighbour: 0.
    zero = np.zeros((3, 3), np.float32)
    assert resample.resample_nearest_valid(zero, np.array([1.0]), np.array([1.0]))[0, 0] == 0
    # Outside the map: 0.
    assert resample.resample_nearest_valid(values, np.array([5.0]), np.array([0.0]))[0, 0] == 0


def test_half_pixel_geometry_at_zoom_one_is_the_identity():
    d = np.random.default_rng(1).uniform(0.5, 5.0, (12, 15)).astype(np.float32)
    ys, xs = resample.source_positions((12, 15), zoom=1.0, left=0, top=0)
    np.testing.assert_array_equal(resample.resample_nearest_valid(d, ys, xs), d)


def test_align_corners_geometry_spans_the_integer_window():
    ys, xs = resample.source_positions(
        (10, 20), zoom=10 / 7, left=3, top=2, geometry="align_corners", window=(7, 14)
    )
    assert ys[0] == 2 and ys[-1] == 2 + 6
    assert xs[0] == 3 and xs[-1] == 3 + 13


def test_inside_mask_matches_resampling_an_all_ones_mask():
    ys, xs = resample.source_positions((30, 40), zoom=0.7, left=-9, top=-6)
    ones = np.ones((20, 25), np.float32)
    expect = resample.resample_nearest_valid(ones, ys, xs) > 0
    np.testing.assert_array_equal(resample.inside_mask((20, 25), ys, xs), expect)
    assert 0 < expect.mean() < 1
