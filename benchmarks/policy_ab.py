"""A/B of kernel choices inside the whole `infer`: old and new compiled in one process, run
interleaved.

    python benchmarks/policy_ab.py --config vit_s --matmul bfloat16 \\
        --set depthwise_taps_min_positions=0 --rounds 12
    python benchmarks/policy_ab.py --config vit_l --set head_loop_query_blocks=1 --swap

On a shared VM whose speed drifts by 1.5-2x within minutes, two separate runs of
`infer_cpu.py` cannot resolve a 5 % change; the same two executables alternating in one
process can. `--set FIELD=VALUE` (repeatable) changes fields of the config's
`layers.Policy` (see its docstring) for the network in "new"; "old" is the config's own. Prints each
compile time, how far the depth maps differ, the median seconds of each and in how many
rounds "new" was faster. `--swap` compiles and runs "new" first (order effects). Weights are
random, the input one 480x640 uint8 image.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def parse_sets(items: list[str]) -> dict:
    """['a=1', 'b=x'] -> {'a': 1, 'b': 'x'} against the Policy's field types."""
    from unidepth_jax.models.layers import Policy

    fields = {f.name: f for f in dataclasses.fields(Policy)}
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in fields:
            raise SystemExit(
                f"--set {item!r}: expected FIELD=VALUE with FIELD one of {sorted(fields)}"
            )
        kind = type(getattr(Policy(), name))
        if kind is bool:
            out[name] = value.lower() in ("1", "true", "yes")
        else:
            out[name] = kind(value)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", default="vit_s", help="configs/ name")
    ap.add_argument("--matmul", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--set", action="append", default=[], help="FIELD=VALUE of the new Policy")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--swap", action="store_true", help="compile and run 'new' first")
    args = ap.parse_args()
    changes = parse_sets(args.set)
    if not changes:
        raise SystemExit("nothing to compare: give at least one --set FIELD=VALUE")

    import jax
    import jax.numpy as jnp
    import numpy as np
    from _common import random_params

    from unidepth_jax.config import ModelConfig, load_experiment
    from unidepth_jax.inference import build_infer_fn, cast_bf16_operands
    from unidepth_jax.models import layers

    model = load_experiment(ROOT / "configs" / f"{args.config}.py").model
    cfg = ModelConfig.from_dict(dict(model) | {"matmul_dtype": args.matmul})
    params = cast_bf16_operands(cfg, random_params(cfg))
    rgb = jnp.asarray(np.random.default_rng(0).integers(0, 255, (1, 480, 640, 3), np.uint8))
    config_policy = layers.policy_for

    def changed_policy(c, backend=None):
        return dataclasses.replace(config_policy(c, backend), **changes)

    order = [("old", config_policy), ("new", changed_policy)]
    fns = {}
    for name, policy_fn in reversed(order) if args.swap else order:
        # The model reads layers.policy_for at trace time; each variant traces afresh.
        layers.policy_for = policy_fn
        jax.clear_caches()
        build_infer_fn.cache_clear()
        t0 = time.perf_counter()
        fns[name] = build_infer_fn(cfg).lower(params, rgb, None).compile()
        print(f"{name}: compile {time.perf_counter() - t0:.2f} s", flush=True)
    layers.policy_for = config_policy
    depth = {n: np.asarray(f(params, rgb, None)["depth"], np.float64) for n, f in fns.items()}
    rel = np.abs(depth["new"] / depth["old"] - 1)
    print(f"new vs old depth: max rel {rel.max():.2e}, median {np.median(rel):.2e}")
    times = {n: [] for n in fns}
    for _ in range(args.rounds):
        for n, f in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(params, rgb, None))
            times[n].append(time.perf_counter() - t0)
    old, new = (float(np.median(times[n])) for n in ("old", "new"))
    faster = sum(a < b for a, b in zip(times["new"], times["old"], strict=True))
    sets = " ".join(f"{k}={v}" for k, v in changes.items())
    print(
        f"{args.config} {args.matmul} {sets}: old {old:.3f} s, new {new:.3f} s "
        f"({new / old - 1:+.1%}), new faster in {faster} of {args.rounds} rounds"
    )


if __name__ == "__main__":
    main()
