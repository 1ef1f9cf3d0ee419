"""Helpers shared by the benchmarks (run as `python benchmarks/X.py`, so this imports as
`_common`)."""

from __future__ import annotations

import numpy as np

from unidepth_jax.config import ModelConfig


def random_params(cfg: ModelConfig, seed: int = 0) -> dict:
    """Cheap random params of the right shapes (host RNG, no init trace): for benchmarks.

    LayerNorm scales and LayerScale gammas are ~1, everything else N(0, 0.02).
    """
    import jax.numpy as jnp
    from flax import traverse_util

    from unidepth_jax import keymap

    rng = np.random.default_rng(seed)
    flat = {}
    for path, shape in keymap.param_shapes(cfg).items():
        one = path[-1] in ("scale", "gamma")
        flat[path] = jnp.asarray(
            float(one) + (1.0 if one else 0.02) * rng.standard_normal(shape, np.float32)
        )
    return traverse_util.unflatten_dict(flat)
