"""Tests of unidepth_jax.metrics: parity with the official evaluation and hand-made cases."""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from unidepth_jax import metrics as M

FIXTURE = Path(__file__).parent / "fixtures" / "tiny_a" / "metrics.npz"

# Parity tolerance against the official float32 PyTorch numbers. Observed maximum relative error:
# 5.4e-6 (arel_ssi: the 2x2 normal equations in float32), every other metric <= 3.5e-7, and
# the inlier ratios (d*, tau*) equal.
PARITY_RTOL = 1e-5


@pytest.fixture(scope="module")
def official() -> dict[str, np.ndarray]:
    if not FIXTURE.exists():
        pytest.fail(
            f"missing fixture {FIXTURE}: copy ../shared/fixtures/tiny_a/metrics.npz there "
            "(see tests/fixtures/README.md)"
        )
    with np.load(FIXTURE) as f:
        return dict(f)


def _nchw_to_maps(x: np.ndarray) -> np.ndarray:
    return x[:, 0] if x.shape[1] == 1 else np.moveaxis(x, 1, -1)


def _relerr(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(ours - ref) / np.maximum(np.abs(ref), 1e-12)))


# --------------------------------------------------------------------------------------------
# Parity with the official evaluation (fixture computed by unidepth.utils.evaluation_depth)
# --------------------------------------------------------------------------------------------


def test_depth_parity_with_official(official):
    out = M.depth_metrics(
        _nchw_to_maps(official["depth_gt"]),
        _nchw_to_maps(official["depth_pred"]),  # half resolution: exercises the resize
        _nchw_to_maps(official["depth_mask"]),
        max_depth=float(official["depth_max_depth"]),
    )
    names = sorted(k.removeprefix("eval_depth_") for k in official if k.startswith("eval_depth_"))
    assert len(names) == 18 and set(names) <= set(out)
    errors = {}
    for name in names:
        ref = official[f"eval_depth_{name}"]
        errors[name] = _relerr(out[name], ref)
        np.testing.assert_allclose(np.asarray(out[name]), ref, rtol=PARITY_RTOL, err_msg=name)
    print("depth parity, max rel error:", errors)


@pytest.mark.parametrize("blocks", [M._NN_BLOCKS, (16, 8)], ids=["default", "tiny_blocks"])
def test_points_parity_with_official(official, blocks):
    # Tiny blocks split the 125/138 valid points over many partial blocks.
    out = M.point_metrics(
        _nchw_to_maps(official["points_gt"]),
        _nchw_to_maps(official["points_pred"]),
        _nchw_to_maps(official["points_mask"]),
        thresholds=official["points_thresholds"],
        blocks=blocks,
    )
    errors = {}
    for name in M.POINT_METRIC_KEYS:
        ref = official[f"eval_3d_{name}"]
        errors[name] = _relerr(out[name], ref)
        np.testing.assert_allclose(np.asarray(out[name]), ref, rtol=PARITY_RTOL, err_msg=name)
    print("3d parity, max rel error:", errors)


def test_default_thresholds_match_official(official):
    # The fixture's thresholds are the validation defaults (min_depth 0.01, max_depth 1000).
    # Same float32 grid as torch.linspace; torch's vectorised exp then differs by one ulp at 3 of
    # the 100 points, so allow 1 ulp.
    ours = M.default_point_thresholds(0.01, 1000.0)
    ref = official["points_thresholds"]
    assert ours.dtype == ref.dtype == np.float32
    ulps = np.abs(ours.view(np.int32).astype(np.int64) - ref.view(np.int32))
    assert ulps.max() <= 1 and (ulps > 0).sum() <= 3, ulps


def test_points_default_thresholds_give_official_values(official):
    out = M.point_metrics(
        _nchw_to_maps(official["points_gt"]),
        _nchw_to_maps(official["points_pred"]),
        _nchw_to_maps(official["points_mask"]),
    )
    np.testing.assert_allclose(np.asarray(out["F1"]), official["eval_3d_F1"], rtol=PARITY_RTOL)


# --------------------------------------------------------------------------------------------
# Depth metrics: hand-made cases with known answers
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 20.0, size=(2, 24, 32)).astype(np.float32)
    mask = rng.random((2, 24, 32)) < 0.8
    return gt, mask


def _metrics(gt, pred, mask, **kw):
    return {k: np.asarray(v) for k, v in M.depth_metrics(gt, pred, mask, **kw).items()}


def test_depth_keys():
    assert set(M.DEPTH_METRIC_KEYS) == {
        "d05", "d1", "d2", "d3", "rmse", "rmselog", "arel", "sqrel", "log10", "silog",
        "medianlog", "d_auc", "tau", "d1_ssi", "arel_ssi", "tau_ssi", "d1_si", "arel_si",
        "tau_si",
    }  # fmt: skip


def test_depth_perfect_prediction(scene):
    gt, mask = scene
    out = _metrics(gt, gt, mask)
    assert set(out) == set(M.DEPTH_METRIC_KEYS)
    for name in ("d05", "d1", "d2", "d3", "tau", "d1_ssi", "tau_ssi", "d1_si", "tau_si"):
        np.testing.assert_array_equal(out[name], 1.0, err_msg=name)
    for name in ("rmse", "rmselog", "arel", "sqrel", "log10", "silog", "medianlog", "arel_si"):
        # XLA's log10 of two equal arrays may differ in the last bit (observed 2e-8).
        np.testing.assert_allclose(out[name], 0.0, atol=1e-7, err_msg=name)
    np.testing.assert_allclose(out["arel_ssi"], 0.0, atol=1e-5)
    # δ(1.25^e) = 1 for every e in [0.01, 5]: the trapezoid gives 4.99 / 5.
    np.testing.assert_allclose(out["d_auc"], 4.99 / 5, rtol=1e-6)


def test_depth_constant_scale_error(scene):
    gt, mask = scene
    out = _metrics(gt, 1.1 * gt, mask)
    g = [gt[i][mask[i]].astype(np.float64) for i in range(2)]
    np.testing.assert_allclose(out["arel"], 0.1, rtol=1e-5)
    np.testing.assert_allclose(out["sqrel"], [0.01 * x.mean() for x in g], rtol=1e-5)
    np.testing.assert_allclose(out["rmse"], [0.1 * np.sqrt((x**2).mean()) for x in g], rtol=1e-5)
    np.testing.assert_allclose(out["rmselog"], math.log(1.1), rtol=1e-5)
    np.testing.assert_allclose(out["log10"], math.log10(1.1), rtol=1e-5)
    np.testing.assert_allclose(out["medianlog"], 100 * math.log(1.1), rtol=1e-5)
    # A pure scale is invisible to the scale-invariant log error.
    np.testing.assert_allclose(out["silog"], 0.0, atol=1e-3)
    # 1.1 < 1.25^0.5 = 1.118 < 1.25, but 1.1 > 1.03.
    for name in ("d05", "d1", "d2", "d3"):
        np.testing.assert_array_equal(out[name], 1.0, err_msg=name)
    np.testing.assert_array_equal(out["tau"], 0.0)
    for name in ("d1_si", "tau_si", "d1_ssi", "tau_ssi"):
        np.testing.assert_array_equal(out[name], 1.0, err_msg=name)
    np.testing.assert_allclose(out["arel_si"], 0.0, atol=1e-6)
    np.testing.assert_allclose(out["arel_ssi"], 0.0, atol=1e-5)
    # Just past the paper's δ0.5 threshold 1.25^0.5 = 1.1180.
    out = _metrics(gt, 1.12 * gt, mask)
    np.testing.assert_array_equal(out["d05"], 0.0)
    np.testing.assert_array_equal(out["d1"], 1.0)


def test_depth_constant_shift(scene):
    gt, mask = scene
    out = _metrics(gt, gt + 0.5, mask)
    g = [gt[i][mask[i]].astype(np.float64) for i in range(2)]
    np.testing.assert_allclose(out["arel"], [np.mean(0.5 / x) for x in g], rtol=1e-5)
    np.testing.assert_allclose(out["rmse"], 0.5, rtol=1e-5)
    # Scale+shift alignment undoes a shift; median scaling does not.
    np.testing.assert_allclose(out["arel_ssi"], 0.0, atol=1e-5)
    np.testing.assert_array_equal(out["tau_ssi"], 1.0)
    assert np.all(out["arel_si"] > 1e-3) and np.all(out["tau_si"] < 1.0)


def test_depth_lower_median_and_bessel():
    # Four valid pixels with log errors 0.1..0.4: torch's lower median is 0.2 (not 0.25) and the
    # unbiased std is sqrt(0.05 / 3).
    gt = np.ones((1, 2, 4), np.float32)
    pred = np.ones_like(gt)
    pred[0, 0] = np.exp([0.1, 0.3, 0.4, 0.2])
    mask = np.zeros_like(gt, bool)
    mask[0, 0] = True
    pred[0, 1] = 1e3  # masked out
    out = _metrics(gt, pred, mask)
    np.testing.assert_allclose(out["medianlog"], 20.0, rtol=1e-5)
    np.testing.assert_allclose(out["silog"], 100 * math.sqrt(0.05 / 3), rtol=1e-5)
    # Median scaling by median(gt)/median(pred) = 1/e^0.2.
    ref = np.mean(np.abs(1 - np.exp(np.array([0.1, 0.3, 0.4, 0.2]) - 0.2)))
    np.testing.assert_allclose(out["arel_si"], ref, rtol=1e-5)


def test_depth_masked_garbage_is_ignored(scene):
    gt, mask = scene
    rng = np.random.default_rng(1)
    pred = (gt * rng.uniform(0.7, 1.4, gt.shape)).astype(np.float32)
    clean = _metrics(gt, pred, mask)
    garbage = np.array([0.0, -1.0, np.nan, np.inf, 1e30], np.float32)
    gt_bad, pred_bad = gt.copy(), pred.copy()
    gt_bad[~mask] = rng.choice(garbage, (~mask).sum())
    pred_bad[~mask] = rng.choice(garbage, (~mask).sum())
    dirty = _metrics(gt_bad, pred_bad, mask)
    for name in M.DEPTH_METRIC_KEYS:
        np.testing.assert_array_equal(dirty[name], clean[name], err_msg=name)
        assert np.all(np.isfinite(clean[name])), name


def test_depth_max_depth_cap(scene):
    gt, mask = scene
    rng = np.random.default_rng(2)
    pred = (gt * rng.uniform(0.7, 1.4, gt.shape)).astype(np.float32)
    gt = gt.copy()
    gt[0, 0, 0], mask[0, 0, 0] = 10.0, True  # exactly at the cap: kept (gt <= max_depth)
    capped = _metrics(gt, pred, mask, max_depth=10.0)
    by_mask = _metrics(gt, pred, mask & (gt <= 10.0))
    uncapped = _metrics(gt, pred, mask)
    for name in M.DEPTH_METRIC_KEYS:
        np.testing.assert_array_equal(capped[name], by_mask[name], err_msg=name)
    assert np.all(capped["rmse"] != uncapped["rmse"])


def test_depth_batch_is_per_image(scene):
    gt, mask = scene
    pred = (gt * 1.05 + 0.2).astype(np.float32)
    batched = _metrics(gt, pred, mask)
    single = _metrics(gt[1:], pred[1:], mask[1:])
    for name in M.DEPTH_METRIC_KEYS:
        np.testing.assert_allclose(batched[name][1], single[name][0], rtol=1e-6, err_msg=name)


def _torch_bilinear_no_aa(x: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Half-pixel bilinear, source clamped at 0, 2 taps, no AA (docs/official_behaviour.md §3.1)."""

    def taps(n_in, n_out):
        src = np.maximum((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0.0)
        j0 = np.floor(src).astype(int)
        return j0, np.minimum(j0 + 1, n_in - 1), src - j0

    r0, r1, ly = taps(x.shape[-2], out_h)
    c0, c1, lx = taps(x.shape[-1], out_w)
    rows = x[:, r0] * (1 - ly)[:, None] + x[:, r1] * ly[:, None]
    return rows[:, :, c0] * (1 - lx) + rows[:, :, c1] * lx


def test_depth_resizes_larger_prediction_without_antialias(scene):
    # The fixture only upsamples, where antialiasing is a no-op; downsampling tells them apart.
    gt, mask = scene
    rng = np.random.default_rng(7)
    pred_big = rng.uniform(0.5, 20.0, size=(2, 48, 64)).astype(np.float32)
    resized = _torch_bilinear_no_aa(pred_big.astype(np.float64), 24, 32).astype(np.float32)
    ours = _metrics(gt, pred_big, mask)
    ref = _metrics(gt, resized, mask)
    for name in M.DEPTH_METRIC_KEYS:
        np.testing.assert_allclose(ours[name], ref[name], rtol=1e-5, err_msg=name)


def test_depth_accepts_trailing_channel(scene):
    gt, mask = scene
    out = _metrics(gt[..., None], gt[..., None] * 1.1, mask[..., None])
    np.testing.assert_allclose(out["arel"], 0.1, rtol=1e-5)


# --------------------------------------------------------------------------------------------
# Point metrics
# --------------------------------------------------------------------------------------------


def _grid_cloud(h=12, w=16, spacing=1.0):
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    z = 3.0 + 0.1 * u
    return (np.stack([u * spacing, v * spacing, z], -1)[None]).astype(np.float32)


def test_points_identical_clouds():
    g = _grid_cloud()
    m = np.ones(g.shape[:-1], bool)
    out = M.point_metrics(g, g, m)
    np.testing.assert_array_equal(np.asarray(out["chamfer"]), 0.0)
    np.testing.assert_array_equal(np.asarray(out["MSE_3d"]), 0.0)
    # Every F_k = 1; unit-spacing trapezoid over 100 thresholds / 100 = 0.99 (official form).
    np.testing.assert_allclose(np.asarray(out["F1"]), 0.99, rtol=1e-6)


def test_points_known_offset():
    g = _grid_cloud(spacing=10.0)  # neighbours 10 m apart, far more than the offset
    offset = 0.5
    p = g + np.array([offset, 0.0, 0.0], np.float32)
    m = np.ones(g.shape[:-1], bool)
    thr = M.default_point_thresholds(0.01, 1000.0)
    out = M.point_metrics(g, p, m, thresholds=thr)
    np.testing.assert_allclose(np.asarray(out["MSE_3d"]), offset, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out["chamfer"]), offset, rtol=1e-5)
    # Squared distance 0.25 is compared with thresholds in metres: F_k = 1 iff t_k > 0.25.
    f = (thr > offset**2).astype(np.float64)
    expected = (f.sum() - 0.5 * (f[0] + f[-1])) / 100
    np.testing.assert_allclose(np.asarray(out["F1"]), expected, rtol=1e-6)
    assert 0.0 < expected < 0.99


def test_points_masked_garbage_and_empty_image():
    rng = np.random.default_rng(3)
    g = np.concatenate([_grid_cloud(), _grid_cloud()], 0)
    p = g + rng.normal(scale=0.05, size=g.shape).astype(np.float32)
    m = rng.random(g.shape[:-1]) < 0.6
    m[1] = False  # an image without valid points: the official code skips it
    clean = M.point_metrics(g, p, m)
    g_bad, p_bad = g.copy(), p.copy()
    g_bad[~m] = np.nan
    p_bad[~m] = 1e6
    dirty = M.point_metrics(g_bad, p_bad, m)
    for name in M.POINT_METRIC_KEYS:
        np.testing.assert_array_equal(np.asarray(dirty[name]), np.asarray(clean[name]))
        assert np.isfinite(clean[name][0]) and np.isnan(clean[name][1])
    assert set(M.aggregate([clean])) == set(M.POINT_METRIC_KEYS)
    assert M.aggregate([clean])["F1"] == pytest.approx(float(clean["F1"][0]))


def _np_nn(queries: np.ndarray, refs: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Brute-force squared NN distances in numpy, chunked over queries."""
    out = np.empty(len(queries), np.float32)
    for s in range(0, len(queries), chunk):
        q = queries[s : s + chunk]
        d = sum((refs[None, :, k] - q[:, None, k]) ** 2 for k in range(3))
        out[s : s + chunk] = d.min(axis=1)
    return out


def _np_point_metrics(g, p, m, thr):
    G, P = g[m], p[m]
    d_gp, d_pg = _np_nn(G, P), _np_nn(P, G)
    prec = (d_gp[:, None] < thr[None]).mean(0)
    rec = (d_pg[:, None] < thr[None]).mean(0)
    with np.errstate(invalid="ignore"):
        f = np.nan_to_num(2 * prec * rec / (prec + rec), nan=0.0)
    return {
        "MSE_3d": np.linalg.norm(G - P, axis=-1).mean(),
        "chamfer": ((np.sqrt(d_gp) + np.sqrt(d_pg)) / 2).mean(),
        "F1": (f.sum() - 0.5 * (f[0] + f[-1])) / len(thr),
    }


def test_nearest_sq_dists_matches_bruteforce():
    rng = np.random.default_rng(4)
    q = rng.normal(size=(2, 300, 3)).astype(np.float32)
    r = rng.normal(size=(2, 300, 3)).astype(np.float32)
    qm, rm = rng.random((2, 300)) < 0.7, rng.random((2, 300)) < 0.3
    r[~rm] = 0.0  # invalid refs sit at the origin; they must never be picked
    d = np.asarray(M.nearest_sq_dists(q, r, qm, rm, blocks=(64, 16)))
    for b in range(2):
        ref = _np_nn(q[b][qm[b]], r[b][rm[b]])
        np.testing.assert_allclose(d[b][qm[b]], ref, rtol=1e-6)
        assert np.all(np.isinf(d[b][~qm[b]]))


def _nyu_like_points(h, w, rng):
    K = np.array([[[518.86, 0, 325.58], [0, 519.47, 253.74], [0, 0, 1]]], np.float32)
    v, u = np.mgrid[0:h, 0:w]
    depth = (2.0 + 3.0 * v / h + 0.5 * np.sin(u / 40.0)).astype(np.float32)[None]
    pred_depth = depth * rng.uniform(0.9, 1.1, depth.shape).astype(np.float32)
    gt = np.asarray(M.backproject_depth(depth, K))
    pred = np.asarray(M.backproject_depth(pred_depth, K))
    return gt, pred


def test_points_480x640_bounded_memory_and_correct():
    h, w = 480, 640
    blocks = M._NN_BLOCKS
    thr = jnp.asarray(M.default_point_thresholds(0.005, 10.0))
    spec = jax.ShapeDtypeStruct
    compiled = M._point_metrics_jit.lower(
        spec((1, h, w, 3), jnp.float32),
        spec((1, h, w, 3), jnp.float32),
        spec((1, h, w), jnp.bool_),
        thr,
        blocks,
    ).compile()
    stats = compiled.memory_analysis()
    # A dense (N, N) distance matrix over 307,200 points would be 377 GB; the blocked search
    # needs a few small per-point vectors plus one q_block x r_block tile.
    assert stats is not None
    assert stats.temp_size_in_bytes < 64 * 2**20, stats.temp_size_in_bytes

    # Run it for real at 480x640 with a sparse (LiDAR-like) mask and check against numpy.
    rng = np.random.default_rng(5)
    gt, pred = _nyu_like_points(h, w, rng)
    mask = rng.random((1, h, w)) < 0.02
    out = M.point_metrics(gt, pred, mask, thresholds=thr)
    ref = _np_point_metrics(gt[0], pred[0], mask[0], np.asarray(thr))
    for name in M.POINT_METRIC_KEYS:
        np.testing.assert_allclose(np.asarray(out[name])[0], ref[name], rtol=1e-5, err_msg=name)
    assert 0.05 < ref["F1"] < 0.95  # a non-degenerate case


def test_subsample_for_points():
    rng = np.random.default_rng(6)
    g = rng.normal(size=(1, 480, 640, 3)).astype(np.float32)
    p = rng.normal(size=g.shape).astype(np.float32)
    full = np.ones((1, 480, 640), bool)
    gs, ps, ms = M.subsample_for_points(g, p, full)
    # ratio = sqrt(76800 / 307200) = 0.5; nearest-exact picks floor((i + 0.5) * 2) = 2i + 1.
    assert gs.shape == (1, 240, 320, 3) and ms.shape == (1, 240, 320) and ms.all()
    np.testing.assert_array_equal(gs, g[:, 1::2, 1::2])
    np.testing.assert_array_equal(ps, p[:, 1::2, 1::2])

    # At most 76800 valid points over the batch: nothing changes.
    sparse = rng.random((1, 480, 640)) < 0.2
    gs, ps, ms = M.subsample_for_points(g, p, sparse)
    np.testing.assert_array_equal(gs, g)
    np.testing.assert_array_equal(ms, sparse)

    # A non-integer ratio: 100000 valid -> ratio 0.876; the batch count decides it.
    mask = np.zeros((2, 480, 640), bool)
    mask.reshape(-1)[:100000] = True
    gg, pp = np.concatenate([g, g]), np.concatenate([p, p])
    gs, ps, ms = M.subsample_for_points(gg, pp, mask)
    ratio = np.sqrt(np.float32(76800) / np.float32(100000))
    hh, ww = int(np.float32(480) * ratio), int(np.float32(640) * ratio)
    assert gs.shape == (2, hh, ww, 3)
    rows = np.minimum(np.floor((np.arange(hh) + 0.5) * (480 / hh)).astype(int), 479)
    cols = np.minimum(np.floor((np.arange(ww) + 0.5) * (640 / ww)).astype(int), 639)
    np.testing.assert_array_equal(ms, mask[:, rows][:, :, cols])
    np.testing.assert_array_equal(ps, pp[:, rows][:, :, cols])

    # Padded back to the input size: same content, padding masked out.
    gpad, ppad, mpad = M.subsample_for_points(gg, pp, mask, pad_to_input=True)
    assert gpad.shape == gg.shape and mpad.shape == mask.shape
    np.testing.assert_array_equal(gpad[:, :hh, :ww], gs)
    np.testing.assert_array_equal(mpad[:, :hh, :ww], ms)
    assert not mpad[:, hh:].any() and not mpad[:, :, ww:].any()


def test_backproject_depth():
    K = np.array([[[100.0, 0.0, 2.5], [0.0, 50.0, 2.0], [0.0, 0.0, 1.0]]], np.float32)
    depth = np.full((1, 4, 5), 2.0, np.float32)
    depth[0, 3, 4] = -1.0  # negative depth is clipped to 0, as in the official Pinhole camera
    pts = np.asarray(M.backproject_depth(depth, K))
    assert pts.shape == (1, 4, 5, 3)
    v, u = np.mgrid[0:4, 0:5]
    x = (u + 0.5 - 2.5) / 100.0 * 2.0
    y = (v + 0.5 - 2.0) / 50.0 * 2.0
    expected = np.stack([x, y, np.full_like(x, 2.0)], -1)
    expected[3, 4] = 0.0
    np.testing.assert_allclose(pts[0], expected, rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------------------------------------
# Camera, DIODE boundary mask, aggregation
# --------------------------------------------------------------------------------------------


def test_camera_metrics():
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]], np.float32)
    K_pred = K.copy()
    K_pred[0, 0] *= 1.1  # fx +10 %
    K_pred[0, 2] *= 0.9  # cx -10 %
    out = M.camera_metrics(np.stack([K, K]), np.stack([K_pred, K]), image_hw=(480, 640))
    np.testing.assert_allclose(np.asarray(out["arel_fx"]), [0.1, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(out["arel_cx"]), [0.1, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(out["arel_fy"]), [0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(out["ARel_C"]), [0.05, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(out["arel_f"]), [0.05, 0.0], atol=1e-6)
    fov_err = math.degrees(2 * math.atan(320 / 500) - 2 * math.atan(320 / 550))
    np.testing.assert_allclose(np.asarray(out["fov_x_err_deg"]), [fov_err, 0.0], atol=1e-4)
    np.testing.assert_allclose(np.asarray(out["fov_y_err_deg"]), [0.0, 0.0], atol=1e-4)


def test_best_constant_camera_beats_every_other_constant():
    # Brute force over a grid of constants: none may give a lower mean ARel_C than the
    # weighted median, also when the images differ in size (image-relative units).
    rng = np.random.default_rng(0)
    n = 40
    hw = np.where(rng.uniform(size=(n, 1)) < 0.5, [[96, 128]], [[240, 320]]).astype(float)
    f = hw[:, 1] / 2 / np.tan(np.radians(rng.uniform(40, 110, n)) / 2)
    K = np.tile(np.eye(3), (n, 1, 1))
    K[:, 0, 0], K[:, 1, 1] = f, f * rng.uniform(0.98, 1.02, n)
    K[:, 0, 2], K[:, 1, 2] = hw[:, 1] * rng.uniform(0.45, 0.55, n), hw[:, 0] / 2
    const = M.best_constant_camera(K, hw)
    best = float(np.mean(M.camera_metrics(K, const)["arel_fx"]))
    size = hw.max(1)
    assert np.allclose(const[:, 0, 0] / size, const[0, 0, 0] / size[0])  # one shared camera
    for c in np.linspace(0.2, 2.0, 400):
        trial = const.copy()
        trial[:, 0, 0] = c * size
        assert float(np.mean(M.camera_metrics(K, trial)["arel_fx"])) >= best - 1e-6
    assert 0.1 < best < 0.5  # a real spread of focal lengths, not a degenerate set


@pytest.mark.parametrize("element", ["eye", "full"])
def test_diode_boundary_mask(element):
    depth = np.full((64, 64), 5.0, np.float32)
    depth[20:44, 20:44] = 2.0
    ring = np.zeros_like(depth, bool)
    ring[19:45, 19:45] = True
    ring[20:44, 20:44] = False
    depth[ring] = 0.3  # the spurious small depths DIODE has along object boundaries
    depth[0:5, 50:60] = 0.0  # holes: invalid GT, one in the background ...
    depth[30:34, 30:34] = 0.0  # ... and one inside the object, far from the median depth
    keep = M.diode_boundary_mask(depth, structuring_element=element)
    assert keep.dtype == bool and keep.shape == depth.shape
    assert not keep[ring].any()
    assert not keep[depth == 0].any()
    valid = depth > 0
    assert keep[26:38, 26:38][valid[26:38, 26:38]].all()  # foreground, around its hole too
    assert keep[52:64, 0:40].all()  # background far from the object
    assert keep[5:16, 50:60].all()  # right next to a hole: holes are not depth edges


def test_diode_boundary_mask_rejects_unknown_element():
    with pytest.raises(ValueError, match="structuring_element"):
        M.diode_boundary_mask(np.ones((8, 8), np.float32), structuring_element="disk")


def test_aggregate_is_unweighted_mean_over_images():
    batches = [
        {"d1": np.array([1.0, 0.5]), "F1": np.array([np.nan, 0.2])},
        {"d1": jnp.array([0.0]), "F1": 0.4},
    ]
    out = M.aggregate(batches)
    assert out["d1"] == pytest.approx(0.5)
    assert out["F1"] == pytest.approx(0.3)  # the NaN (skipped image) does not count
    assert M.aggregate([{"x": np.array([1 / 3])}], decimals=5)["x"] == 0.33333
