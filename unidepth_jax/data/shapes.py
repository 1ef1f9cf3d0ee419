"""The per-batch network shape, as a pure function of (seed, step).

Official behaviour: docs/official_behaviour.md §5.2.

Every JAX process calls `shape_for_step(seed, step, constraints)` and gets the same (H, W)
without talking to the others; a resumed run gets the shapes it would have had. Because JAX
compiles once per input shape, three modes are offered (`constraints.mode`):

* `continuous`: the official sampler (aspect ~ U(ratio bounds), token count between the pixel
  bounds, both sides multiples of `multiple`);
* `buckets`: the official sampler, then snapped to the nearest of a few allowed shapes
  (`constraints.buckets`, or an automatic grid over the bounds when empty);
* `fixed`: one of `constraints.fixed_shapes`, drawn uniformly per step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

# Distinguishes the shape stream from the per-sample streams derived from the same seed.
_SHAPE_STREAM = 0x5EA7


def sample_official_shape(
    rng: np.random.Generator, constraints: Mapping[str, Any]
) -> tuple[int, int]:
    """One draw of the official shape sampler: (H, W), both multiples of `c['multiple']`.

    The official config names its pixel bounds the other way round (min 400000 > max
    200000); the sampled distribution is the same as drawing between the ordered bounds.
    """
    m = int(constraints["multiple"])
    lo_ratio, hi_ratio = constraints["ratio_bounds"]
    p_lo = min(constraints["pixels_min"], constraints["pixels_max"]) // (m * m)
    p_hi = max(constraints["pixels_min"], constraints["pixels_max"]) // (m * m)
    ratio = rng.uniform(lo_ratio, hi_ratio)
    if ratio > 1.0:
        lo = max(constraints["height_min"], math.sqrt(p_lo / ratio))
        h_t = rng.uniform(lo, max(lo, math.sqrt(p_hi / ratio)))
        w_t = h_t * ratio
    else:
        lo = max(constraints["width_min"], math.sqrt(p_lo * ratio))
        w_t = rng.uniform(lo, max(lo, math.sqrt(p_hi * ratio)))
        h_t = w_t / ratio
    return int(h_t) * m, int(w_t) * m


def auto_buckets(
    constraints: Mapping[str, Any], n_ratios: int = 3, n_sizes: int = 2
) -> list[tuple[int, int]]:
    """A small grid of shapes spanning the ratio and pixel bounds (multiples of `multiple`)."""
    m = int(constraints["multiple"])
    p_lo = min(constraints["pixels_min"], constraints["pixels_max"])
    p_hi = max(constraints["pixels_min"], constraints["pixels_max"])
    ratios = np.geomspace(*constraints["ratio_bounds"], n_ratios)
    pixels = np.geomspace(p_lo, p_hi, n_sizes + 2)[1:-1]
    out = []
    for r in ratios:
        for p in pixels:
            h = max(int(constraints["height_min"]), round(math.sqrt(p / r) / m))
            w = max(int(constraints["width_min"]), round(math.sqrt(p * r) / m))
            if (h * m, w * m) not in out:
                out.append((h * m, w * m))
    return out


def snap_to_bucket(shape: tuple[int, int], buckets: Sequence[Sequence[int]]) -> tuple[int, int]:
    """The bucket closest to `shape` in log-height / log-width distance."""
    b = np.asarray(buckets, np.float64)
    d = (np.log(b[:, 0] / shape[0])) ** 2 + (np.log(b[:, 1] / shape[1])) ** 2
    h, w = b[int(np.argmin(d))]
    return int(h), int(w)


def shape_for_step(seed: int, step: int, constraints: Mapping[str, Any]) -> tuple[int, int]:
    """Network shape (H, W) of global batch `step`; a pure function of (seed, step, c)."""
    rng = np.random.default_rng([_SHAPE_STREAM, int(seed), int(step)])
    mode = constraints["mode"]
    if mode == "fixed":
        shapes = list(constraints["fixed_shapes"])
        if not shapes:
            raise ValueError("shape mode 'fixed' needs data.shape.fixed_shapes, e.g. [(56, 70)]")
        h, w = shapes[int(rng.integers(len(shapes)))]
        return int(h), int(w)
    shape = sample_official_shape(rng, constraints)
    if mode == "continuous":
        return shape
    if mode == "buckets":
        return snap_to_bucket(shape, list(constraints["buckets"]) or auto_buckets(constraints))
    raise ValueError(f"data.shape.mode must be continuous, buckets or fixed, not {mode!r}")


def possible_shapes(
    constraints: Mapping[str, Any], seed: int = 0, draws: int = 20000
) -> list[tuple[int, int]]:
    """Every network shape the policy can produce (continuous: those seen in `draws` draws of
    the official sampler), largest pixel count first."""
    mode = constraints["mode"]
    if mode == "fixed":
        found = {tuple(int(v) for v in s) for s in constraints["fixed_shapes"]}
    elif mode == "buckets":
        found = {
            tuple(int(v) for v in s)
            for s in (list(constraints["buckets"]) or auto_buckets(constraints))
        }
    else:
        rng = np.random.default_rng([_SHAPE_STREAM, int(seed), 0x0A11])
        found = {sample_official_shape(rng, constraints) for _ in range(draws)}
        # The largest shapes sit at the sampler's upper size bound and are rare in draws
        # (20000 draws missed 518x770, which 300000 steps of seed 13 reach): add them.
        found.add(_continuous_largest(constraints))
    return sorted(found, key=lambda s: (-s[0] * s[1], s))


def _continuous_largest(c: Mapping[str, Any], n: int = 200001) -> tuple[int, int]:
    """The most-pixel shape of the official sampler: each ratio at its upper size bound."""
    m = int(c["multiple"])
    p_lo = min(c["pixels_min"], c["pixels_max"]) // (m * m)
    p_hi = max(c["pixels_min"], c["pixels_max"]) // (m * m)
    r = np.linspace(*c["ratio_bounds"], n)
    wide = r > 1.0
    lo = np.where(wide, np.maximum(c["height_min"], np.sqrt(p_lo / r)),
                  np.maximum(c["width_min"], np.sqrt(p_lo * r)))  # fmt: skip
    up = np.where(wide, np.sqrt(p_hi / r), np.sqrt(p_hi * r))
    t = np.maximum(lo, up) * (1 - 1e-12)  # uniform(lo, up) stays below up
    h = np.floor(np.where(wide, t, t / r))
    w = np.floor(np.where(wide, t * r, t))
    k = int(np.argmax(h * w))
    return int(h[k]) * m, int(w[k]) * m


def largest_shape(constraints: Mapping[str, Any]) -> tuple[int, int]:
    """The shape with the most pixels the policy can produce (sizes the memory preflight)."""
    return possible_shapes(constraints)[0]


def distinct_shapes(seed: int, steps: int, constraints: Mapping[str, Any], start: int = 0) -> int:
    """How many distinct shapes (= train-step compiles) steps start..start+steps-1 draw."""
    return len({shape_for_step(seed, k, constraints) for k in range(start, start + steps)})
