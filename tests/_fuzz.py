"""Helpers of the bad-input property tests (tests/test_fuzz_*.py): example budgets and oracles.

Every case must end in a valid result or a *named* error: a ValueError subclass (the project's
CheckpointError, DataError, ConfigError, ... or a ValueError raised by the project) whose
message names the input and the problem. Bare ZeroDivisionError, IndexError, KeyError,
TypeError, shape errors and XLA tracebacks are failures, and so is a ValueError whose message
does not mention the input (e.g. numpy's own "could not broadcast ...").
"""

from __future__ import annotations

import numpy as np
from hypothesis import event, settings

# Library messages that must never reach a user unwrapped.
FOREIGN = (
    "could not broadcast",
    "cannot reshape",
    "division by zero",
    "index out of",
    "XlaRuntimeError",
    "INVALID_ARGUMENT",
    "setting an array element",
    "invalid literal",
)


def examples(n: int) -> settings:
    """`n` examples under the "ci" profile, scaled with the loaded profile (25x for "long")."""
    return settings(max_examples=max(1, round(n * settings.default.max_examples / 10)))


def assert_named(err: BaseException, *needles: str) -> str:
    """Assert `err` is a ValueError whose message contains one of `needles`; returns it."""
    msg = str(err)
    assert isinstance(err, ValueError), f"{type(err).__name__} is not a ValueError: {msg}"
    named = [msg.find(n) for n in needles if n in msg]
    assert named, f"message names none of {needles}: {msg}"
    # A library's words may follow ours as detail, never stand alone or come first.
    leaked = [msg.find(f) for f in FOREIGN if f in msg]
    assert not leaked or min(named) < min(leaked), f"library message leaked: {msg}"
    return msg


def call(fn, *args, needles: tuple[str, ...], **kwargs):
    """fn(*args, **kwargs), or None if it raised a named error (see `assert_named`)."""
    try:
        out = fn(*args, **kwargs)
    except ValueError as e:
        assert_named(e, *needles)
        outcome(e)
        return None
    outcome(None)
    return out


def outcome(err: BaseException | None) -> None:
    """Count the case's outcome in hypothesis' statistics (--hypothesis-show-statistics)."""
    event("valid result" if err is None else f"named error ({type(err).__name__})")


def check_result(out: dict, b: int, h: int, w: int, K: np.ndarray | None = None) -> None:
    """The `infer` output contract: shapes, finite positive depth, points consistent with K."""
    depth, points = out["depth"], out["points"]
    assert depth.shape == (b, h, w) and points.shape == (b, h, w, 3)
    assert out["intrinsics"].shape == out["intrinsics_pred"].shape == (b, 3, 3)
    assert np.isfinite(depth).all() and (depth > 0).all()
    assert np.isfinite(points).all() and np.isfinite(out["intrinsics"]).all()
    np.testing.assert_allclose(points[..., 2], depth, rtol=1e-5)
    Ku = out["intrinsics"].astype(np.float64)
    assert (Ku[:, 0, 0] > 0).all() and (Ku[:, 1, 1] > 0).all()
    if K is not None:
        np.testing.assert_array_equal(out["intrinsics"], np.broadcast_to(np.float32(K), (b, 3, 3)))
    # Back-projection with the K used: x = z (u + 0.5 - cx) / fx, y = z (v + 0.5 - cy) / fy.
    fx, fy, cx, cy = (Ku[:, i, j][:, None, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    u = np.arange(w)[None, None, :] + 0.5
    v = np.arange(h)[None, :, None] + 0.5
    x, y = depth * (u - cx) / fx, depth * (v - cy) / fy
    # The official angle route (atan2, arccos, tan) loses precision far off the axis.
    slope = np.maximum(np.abs(u - cx) / fx, np.abs(v - cy) / fy)
    tol = 2e-5 * depth * (1 + slope) ** 2  # observed <= 5e-6 (tiny_a, slopes <= 126)
    assert (np.abs(points[..., 0] - x) <= tol).all(), np.abs(points[..., 0] - x).max()
    assert (np.abs(points[..., 1] - y) <= tol).all(), np.abs(points[..., 1] - y).max()
