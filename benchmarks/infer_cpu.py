"""Compile time, median latency and peak RSS of `infer` on this machine's CPU.

    python benchmarks/infer_cpu.py                    # vit_s and vit_l, 480x640 input
    python benchmarks/infer_cpu.py --configs vit_s --runs 5
    python benchmarks/infer_cpu.py --matmul bfloat16  # bf16 operands, float32 accumulation

Each config runs in its own subprocess so its peak RSS is its own. Weights are random (the
numbers do not depend on them). The network input is the config's image_shape (462x616).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run_one(config: str, runs: int, hw: tuple[int, int], batch: int, matmul: str) -> dict:
    """Benchmark one config in this process and return the numbers."""
    import resource
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np
    from _common import random_params

    from unidepth_jax.config import ModelConfig, load_experiment
    from unidepth_jax.inference import build_infer_fn

    model = load_experiment(ROOT / "configs" / f"{config}.py").model
    cfg = ModelConfig.from_dict(dict(model) | {"matmul_dtype": matmul})
    params = random_params(cfg)
    n_params = sum(v.size for v in jax.tree.leaves(params))
    rng = np.random.default_rng(0)
    rgb = jnp.asarray(rng.integers(0, 255, (batch, *hw, 3), dtype=np.uint8))
    fn = build_infer_fn(cfg)
    t0 = time.perf_counter()
    compiled = fn.lower(params, rgb, None).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(params, rgb, None))  # warm-up
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(params, rgb, None))
        times.append(time.perf_counter() - t0)
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    return dict(
        config=config,
        matmul=matmul,
        params=n_params,
        input=f"{batch}x{hw[0]}x{hw[1]}",
        network="x".join(map(str, cfg.image_shape)),
        compile_s=round(compile_s, 1),
        median_s=round(float(np.median(times)), 3),
        min_s=round(min(times), 3),
        runs=runs,
        peak_rss_gb=round(rss_gb, 2),
        device=str(jax.devices()[0]),
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--configs", nargs="+", default=["vit_s", "vit_l"])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--hw", default="480,640", help="input image H,W")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument(
        "--matmul",
        default="float32",
        choices=["float32", "bfloat16"],
        help="ModelConfig.matmul_dtype (bfloat16: bf16 operands, f32 accumulation)",
    )
    p.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    hw = tuple(int(v) for v in a.hw.split(","))
    if a.one:
        print(json.dumps(run_one(a.configs[0], a.runs, hw, a.batch, a.matmul)))
        return
    rows = []
    for c in a.configs:
        cmd = [
            sys.executable,
            __file__,
            "--one",
            "--configs",
            c,
            "--runs",
            str(a.runs),
            "--hw",
            a.hw,
            "--batch",
            str(a.batch),
            "--matmul",
            a.matmul,
        ]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    print(
        f"\n{'config':8s} {'params':>12s} {'compile s':>10s} {'median s':>9s} {'peak RSS GB':>12s}"
    )
    for r in rows:
        print(
            f"{r['config']:8s} {r['params']:>12,} {r['compile_s']:>10} {r['median_s']:>9} "
            f"{r['peak_rss_gb']:>12}"
        )


if __name__ == "__main__":
    main()
