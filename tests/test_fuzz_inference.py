"""Bad input, tried systematically, on `UniDepthV1.infer` and its host-side checks (issue 16).

Every XLA compile costs ~10 s on CI's CPUs, so the search is split by cost: the host checks
(`check_image`, `check_intrinsics`) and the letterbox arithmetic see many arbitrary inputs
(no model), while the real tiny_a model runs on a few fixed device shapes: sizes (1x1 and
the 2x3000 strip that used to divide by zero) and, at one (2, 7, 9, 3) batch, arbitrary
values, dtypes, memory layouts and intrinsics. The network-shape path of `predict`, where
every image size shares one compile, runs the model on arbitrary sizes (test_fuzz_predict).
"""

import numpy as np
import pytest
from _fuzz import assert_named, call, check_result, examples
from conftest import fixture_path
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from unidepth_jax import geometry
from unidepth_jax import predict as P
from unidepth_jax.inference import Letterbox, UniDepthV1, check_image

NET_SHAPES = [(56, 70), (70, 56), (462, 616), (64, 96), (32, 32)]
DTYPES = [np.uint8, np.uint16, np.float16, np.float32, np.float64, np.bool_, np.int8, np.int32]
DTYPES += [np.int64, np.complex64]


@pytest.fixture(scope="module")
def model():
    return UniDepthV1.from_pretrained(fixture_path("tiny_a"))


def with_layout(arr: np.ndarray, layout: str) -> np.ndarray:
    """The same values as a reversed (non-contiguous) view, a read-only array, or as is."""
    if layout == "reversed":
        return np.ascontiguousarray(arr[..., ::-1, :])[..., ::-1, :]
    if layout == "readonly":
        arr = arr.copy()
        arr.flags.writeable = False
    return arr


# ---------------------------------------------------------------------------------------
# Host checks: any array.
# ---------------------------------------------------------------------------------------

any_shape = hnp.array_shapes(min_dims=0, max_dims=5, min_side=0, max_side=5)


@examples(60)
@given(
    arr=st.sampled_from(DTYPES).flatmap(lambda dt: hnp.arrays(dt, any_shape)),
    layout=st.sampled_from(["plain", "reversed", "readonly"]),
)
@example(arr=np.zeros((0, 4, 4, 3), np.uint8), layout="plain")  # batch 0
@example(arr=np.full((2, 2, 3), 1e300), layout="plain")  # beyond float32: was Inf silently
def test_check_image_any_array(arr, layout):
    if arr.ndim >= 2 and layout != "plain":
        arr = with_layout(arr, layout)
    x = call(check_image, arr, needles=("rgb",))
    if x is not None:
        assert x.ndim == 4 and x.shape[-1] == 3 and min(x.shape) > 0
        assert x.dtype in (np.uint8, np.float32)
        assert np.isfinite(x).all()


@examples(20)
@given(obj=st.one_of(st.none(), st.text(max_size=5), st.lists(st.integers(), max_size=3)))
@example(obj=[[[1, 2, 3]], [[1, 2]]])  # ragged: numpy's own error named nothing
def test_check_image_not_an_array(obj):
    with pytest.raises(ValueError) as e:
        check_image(obj)
    assert_named(e.value, "rgb")


finite = st.floats(allow_nan=False, allow_infinity=False)
k_entry = st.one_of(finite, st.sampled_from([0.0, -1.0, 1e-30, 1e39, np.nan, np.inf, 1e12]))


@examples(80)
@given(
    K=st.one_of(
        hnp.arrays(
            np.float64,
            st.sampled_from([(3, 3), (2, 3, 3), (3, 4), (9,), (1, 3, 3)]),
            elements=k_entry,
        ),
        st.builds(
            lambda fx, fy, cx, cy: np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]),
            k_entry,
            k_entry,
            k_entry,
            k_entry,
        ),
    ),
    hw=st.tuples(st.integers(1, 4096), st.integers(1, 4096)),
)
@example(K=np.array([[1e39, 0, 3], [0, 1e39, 3], [0, 0, 1]]), hw=(5, 7))  # f32 overflow: was inf
@example(K=np.array([[1e-38, 0, 3], [0, 1e38, 3], [0, 0, 1]]), hw=(5, 7))  # 1/fx overflows
@example(K=np.array([[60.0, 5, 3], [0, 60, 3], [0, 0, 1]]), hw=(5, 7))  # skew: was dropped
@example(K=np.array([[60.0, 0, 3], [0, 60, 3], [0.1, 0, 1]]), hw=(5, 7))  # not pinhole
@example(K=np.array([[60.0, 0, 1e9], [0, 60, 3], [0, 0, 1]]), hw=(5, 7))  # pp 1e9 px away
def test_check_intrinsics_any_matrix(K, hw):
    out = call(geometry.check_intrinsics, K, hw=hw, needles=("intrinsics",))
    if out is not None:
        assert out.dtype == np.float32 and np.isfinite(out).all()
        Kb = out.reshape(-1, 3, 3).astype(np.float64)
        assert (Kb[:, 0, 0] > 0).all() and (Kb[:, 1, 1] > 0).all()
        # Only fx, fy, cx, cy are read: anything else accepted would be dropped silently.
        np.testing.assert_allclose(
            Kb[:, [0, 1, 2, 2, 2], [1, 0, 0, 1, 2]], [[0, 0, 0, 0, 1]], atol=1e-5
        )
        # Every pixel's ray is a finite float32 unit vector.
        for Ki in Kb:
            corners = np.array([[0.5, 0.5, 1], [hw[1] - 0.5, hw[0] - 0.5, 1]]).T
            r = np.linalg.inv(Ki) @ corners
            assert np.isfinite(np.float32(r / np.linalg.norm(r, axis=0))).all()


@examples(10)
@given(K=st.one_of(st.text(max_size=4), st.lists(st.text(max_size=2), min_size=9, max_size=9)))
@example(K=[[1, 2, 3], [4, 5], [6]])
@example(K=np.array([[1 + 1j, 0, 0], [0, 1, 0], [0, 0, 1]]))
def test_check_intrinsics_not_numbers(K):
    with pytest.raises(ValueError) as e:
        geometry.check_intrinsics(K)
    assert_named(e.value, "intrinsics")


# ---------------------------------------------------------------------------------------
# Letterbox geometry over every size: where the 2x3000 division by zero was.
# ---------------------------------------------------------------------------------------

sides = st.one_of(st.integers(1, 4096), st.sampled_from([1, 2, 3, 4095, 4096]))


@examples(200)
@given(h0=sides, w0=sides, net=st.sampled_from(NET_SHAPES))
@example(h0=2, w0=3000, net=(56, 70))  # issue 16: resized to 0 rows -> "division by zero"
@example(h0=3000, w0=2, net=(56, 70))
@example(h0=1, w0=4096, net=(462, 616))
def test_letterbox_any_size(h0, w0, net):
    box = Letterbox.fit((h0, w0), net)
    (rh, rw), (h, w) = box.resized, net
    assert 1 <= rh <= h and 1 <= rw <= w
    assert min(box.pad_top, box.pad_bottom, box.pad_left, box.pad_right) >= 0
    assert rh + box.pad_top + box.pad_bottom == h and rw + box.pad_left + box.pad_right == w
    # The aspect-preserving side is exact to rounding; the other one fits inside.
    assert abs(rh - h0 * box.ratio) <= 1 or abs(rw - w0 * box.ratio) <= 1
    # Host resampling both ways (the predict path) at this size: weights exist, rows sum to 1.
    for n_in, n_out in ((h0, rh), (w0, rw), (rh, h0), (rw, w0)):
        idx, wt = P._band(n_in, n_out, True)
        assert idx.shape[0] == n_out and np.allclose(wt.sum(1), 1.0, atol=1e-5)
    K = np.array([[50.0, 0, w0 / 2], [0, 50, h0 / 2], [0, 0, 1]], np.float32)
    # float32 round trip: the pad offset's rounding is magnified by 1 / ratio.
    back = box.to_input(box.to_network(K))
    np.testing.assert_allclose(back, K, rtol=1e-5, atol=1e-6 * max(h0, w0))


@examples(20)
@given(h0=st.integers(1, 300), w0=st.integers(1, 300), net=st.sampled_from(NET_SHAPES[:2]))
@example(h0=2, w0=300, net=(56, 70))
def test_letterbox_image_any_size(h0, w0, net):
    rgb = np.random.default_rng(h0 * 1000 + w0).random((h0, w0, 3), dtype=np.float32)
    x, box = P.letterbox_image(rgb, net)
    assert x.shape == (*net, 3) and np.isfinite(x).all() and x.min() >= 0 and x.max() <= 1
    back = P.resize_linear(x[box.pad_top : box.pad_top + box.resized[0]], (h0, box.resized[1]))
    assert back.shape[:2] == (h0, box.resized[1])


# ---------------------------------------------------------------------------------------
# The real model on fixed device shapes.
# ---------------------------------------------------------------------------------------


# Each size is a compile: the long profile adds the 4096-pixel sides (and 4096x4096, 0.5 GB).
LONG = settings.default.max_examples > 10
SIZES = [(1, 1), (2, 3000)] + ([(1, 4096), (4096, 1), (3, 4096), (4096, 4096)] if LONG else [])


@pytest.mark.parametrize("hw", SIZES)
def test_infer_extreme_sizes(model, hw):
    """1x1 and a 2x3000 strip (issue 16's `thin.png: division by zero`) give valid output."""
    rgb = np.random.default_rng(0).integers(0, 256, (*hw, 3), dtype=np.uint8)
    check_result(model.infer(rgb), 1, *hw)


# Float values of every kind the value rule sees: [0, 1], [0, 255], normalised, negative,
# huge, tiny; NaN/Inf are injected separately.
values = st.one_of(
    st.floats(0, 1), st.floats(0, 255), st.floats(-3, 3), st.floats(-1e30, 1e30), st.just(0.0)
)


@examples(12)
@given(
    base=hnp.arrays(np.float64, (2, 1, 3, 3), elements=values),
    dtype=st.sampled_from([np.float16, np.float32, np.float64]),  # uint8: extreme sizes
    bad=st.sampled_from([None, np.nan, np.inf, -np.inf]),
    layout=st.sampled_from(["plain", "reversed", "readonly"]),
)
@example(
    base=np.full((2, 1, 3, 3), 7e4), dtype=np.float16, bad=None, layout="plain"
)  # float16 overflows to inf: a named error, not NaN depth
def test_infer_any_values(model, base, dtype, bad, layout):
    """Any float values, dtypes and layouts at batch 2 (all one float32 compile)."""
    x = np.tile(base, (1, 7, 3, 1))  # (2, 7, 9, 3)
    if bad is not None:
        x[1, 3, 4, 0] = bad
    with np.errstate(over="ignore"):  # float16 overflow is part of the test
        x = with_layout(x.astype(dtype), layout)
    out = call(model.infer, x, needles=("rgb",))
    if out is not None:
        check_result(out, 2, 7, 9)


@examples(15)
@given(
    f=st.tuples(st.floats(1e-3, 1e6), st.floats(1e-3, 1e6)),
    c=st.tuples(st.floats(-1e7, 1e7), st.floats(-1e7, 1e7)),
)
@example(f=(60.0, 60.0), c=(4.5, 3.5))
@example(f=(1e6, 1e6), c=(-1e4, 1e4))  # huge focal, principal point far outside
@example(f=(0.01, 0.01), c=(4.5, 3.5))  # 178 degree field of view
@example(f=(60.0, 60.0), c=(5990.0, 3.5))  # about the largest offset allowed (slope 100)
@example(f=(60.0, 60.0), c=(1e6, 3.5))  # rays past 89.4 degrees: named error
@example(f=(1.0, 0.25), c=(0.0, 148.0))  # slope 590 in y: points were 10% off (arccos route)
def test_infer_any_intrinsics(model, f, c):
    K = np.array([[f[0], 0, c[0]], [0, f[1], c[1]], [0, 0, 1]])
    rgb = np.random.default_rng(1).random((2, 7, 9, 3), dtype=np.float32)
    out = call(model.infer, rgb, K, needles=("intrinsics",))
    if out is not None:
        check_result(out, 2, 7, 9, K=K)
