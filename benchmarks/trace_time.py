"""Python tracing time of the model: the part of every compile that XLA's cache cannot skip.

    python benchmarks/trace_time.py                          # tiny, vit_s and vit_l
    python benchmarks/trace_time.py --configs tiny --runs 5

For each config: `jax.make_jaxpr` of the forward (`UniDepthNet.apply`, batch 2 at the
config's network shape) and of its gradient (the sum of the outputs w.r.t. the params, as a
train step traces it), each a fresh function so nothing is reused from an earlier trace;
the median of `--runs` and the number of jaxpr equations. No compile, no weights (abstract
params), so the numbers are the Python side alone: tracing is paid again on every cold start,
and the persistent compilation cache needs a trace to compute its key.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from unidepth_jax.config import ModelConfig, load_experiment  # noqa: E402
from unidepth_jax.models.unidepth import UniDepthNet  # noqa: E402


def trace_times(config: str, runs: int) -> dict[str, float]:
    """Median forward and gradient trace seconds (and equation counts) of one config."""
    cfg = ModelConfig.from_dict(load_experiment(ROOT / "configs" / f"{config}.py").model)
    net = UniDepthNet(cfg)
    x = jax.ShapeDtypeStruct((2, *cfg.image_shape, 3), jnp.float32)
    params = jax.eval_shape(lambda: net.init(jax.random.PRNGKey(0), jnp.zeros(x.shape)))
    params = params["params"]
    fwd, grad, eqns = [], [], {}
    for _ in range(runs):

        def forward(p, x):
            return net.apply({"params": p}, x)

        def loss(p, x):
            return sum(jnp.sum(v) for v in jax.tree.leaves(forward(p, x)))

        t = time.perf_counter()
        jf = jax.make_jaxpr(forward)(params, x)
        fwd.append(time.perf_counter() - t)
        t = time.perf_counter()
        jg = jax.make_jaxpr(jax.grad(loss))(params, x)
        grad.append(time.perf_counter() - t)
        eqns = dict(forward=len(jf.eqns), grad=len(jg.eqns))
    return dict(
        params=len(jax.tree.leaves(params)),
        forward_s=statistics.median(fwd),
        grad_s=statistics.median(grad),
        **{f"{k}_eqns": v for k, v in eqns.items()},
    )


def main() -> None:
    """Print one line per config."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--configs", nargs="+", default=["tiny", "vit_s", "vit_l"])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    for config in args.configs:
        r = trace_times(config, args.runs)
        print(
            f"{config:8s} {r['params']:4d} params  forward trace {r['forward_s']:.2f} s "
            f"({r['forward_eqns']} top-level eqns)  gradient trace {r['grad_s']:.2f} s "
            f"({r['grad_eqns']} top-level eqns)  [median of {args.runs}]",
            flush=True,
        )


if __name__ == "__main__":
    main()
