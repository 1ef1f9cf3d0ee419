"""Compile time, step time, images/s and compiled memory per device of one train step.

    python benchmarks/train_step.py --config configs/vit_s.py --shape 462,616 --per-device 2 \\
        --accum 1
    python benchmarks/train_step.py --config configs/vit_l.py --devices 8 --fsdp 8 \\
        --per-device 1 --remat none,attention,blocks --no-run      # memory only, forced CPUs
    python benchmarks/train_step.py --config configs/vit_l.py --remat blocks --scan 0,1 --no-run

`--devices N` forces N host-platform CPU devices (set before jax starts), so the per-device
memory of a data x FSDP mesh can be read on one machine; `--no-run` only compiles (abstract
inputs, nothing allocated). Per-device batch = images per device per step (2 views per
sample), split into the config's `grad_accum_steps` micro-batches (`--accum` overrides it);
each micro-batch must hold whole samples. With `--run` (default) the step also runs
`--steps` times on random data and prints median step time, images/s and, with
`--peak-tflops`, the model FLOPs utilisation (from XLA's cost analysis of the partitioned
program).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def parse() -> argparse.Namespace:
    """Command-line arguments."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/vit_s.py")
    ap.add_argument("--shape", default="462,616", help="network H,W")
    ap.add_argument("--per-device", type=int, default=2, help="images per device per step")
    ap.add_argument("--devices", type=int, default=0, help="force N CPU devices (0: as is)")
    ap.add_argument("--fsdp", type=int, default=1, help="FSDP axis size (rest is data)")
    ap.add_argument("--remat", default="none", help="comma-separated remat policies to compare")
    ap.add_argument(
        "--scan", default="0", help="comma-separated scan_blocks settings to compare: 0,1"
    )
    ap.add_argument("--accum", type=int, default=None, help="gradient accumulation override")
    ap.add_argument("--compute-dtype", default=None, help="float32 | bfloat16 (default: config)")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--no-run", action="store_true", help="compile and report memory only")
    ap.add_argument("--peak-tflops", type=float, default=0.0, help="per-device peak, for MFU")
    return ap.parse_args()


def main() -> None:
    """Compile (and run) the step for each remat policy (x scan setting), one line each."""
    a = parse()
    if a.devices:
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={a.devices}"
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import numpy as np
    from _common import random_params

    from unidepth_jax.config import load_experiment
    from unidepth_jax.train import memory, sharding
    from unidepth_jax.train.step import init_state

    hw = tuple(int(v) for v in a.shape.split(","))
    n_dev = len(jax.devices())
    images = a.per_device * n_dev
    print(
        f"{a.config} {hw[0]}x{hw[1]}: {n_dev} x {jax.devices()[0].device_kind}, mesh data="
        f"{n_dev // a.fsdp} x fsdp={a.fsdp}, {a.per_device} images/device ({images} per step)"
    )
    for remat, scan in [(r, s) for r in a.remat.split(",") for s in a.scan.split(",")]:
        config = load_experiment(a.config)
        config.model["remat"] = remat
        config.model["scan_blocks"] = scan == "1"
        if a.accum is not None:
            config.grad_accum_steps = a.accum
        if a.compute_dtype:
            config.compute_dtype = a.compute_dtype
        config.mesh = dict(data=-1, fsdp=a.fsdp)
        mesh = sharding.make_mesh(config.mesh)
        step_fn, tx, abstract_state, shardings = memory.build_step(config, mesh)
        t0 = time.perf_counter()
        traced = step_fn.trace(abstract_state, memory.abstract_batch(images, hw))
        t1 = time.perf_counter()
        lowered = traced.lower()
        t2 = time.perf_counter()
        compiled = lowered.compile()
        t3 = time.perf_counter()
        mem = memory.step_memory(compiled)
        line = (
            f"remat={remat:17s} scan={scan} compile {t3 - t0:6.1f} s (trace {t1 - t0:.2f}, "
            f"lower {t2 - t1:.2f}, XLA {t3 - t2:.1f}) | {mem.describe()}"
        )
        if not a.no_run:
            from unidepth_jax.config import ModelConfig

            cfg = ModelConfig.from_dict(config.model)
            params = random_params(cfg)
            state = jax.jit(
                lambda p, tx=tx: init_state(p, tx, jax.random.PRNGKey(0)), out_shardings=shardings
            )(params)
            rng = np.random.default_rng(0)
            h, w = hw
            K = np.tile(
                np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], np.float32), (images, 1, 1)
            )
            local = {
                "image": rng.standard_normal((images, h, w, 3), np.float32),
                "depth": rng.uniform(1, 10, (images, h, w)).astype(np.float32),
                "depth_mask": np.ones((images, h, w), bool),
                "K": K,
                "flip": np.zeros(images, bool),
                "si": np.zeros(images, bool),
            }
            batch = sharding.global_batch(local, mesh)
            state, m = compiled(state, batch)  # warm-up
            jax.block_until_ready(m)
            times = []
            for _ in range(a.steps):
                t0 = time.perf_counter()
                state, m = compiled(state, batch)
                jax.block_until_ready(m)
                times.append(time.perf_counter() - t0)
            step_s = float(np.median(times))
            line += f" | step {step_s:.3f} s, {images / step_s:.2f} images/s"
            if a.peak_tflops:
                cost = compiled.cost_analysis()
                cost = cost[0] if isinstance(cost, list) else cost
                flops = float(cost.get("flops", 0.0))
                line += f", MFU {flops / step_s / (a.peak_tflops * 1e12):.1%}"
        print(line, flush=True)


if __name__ == "__main__":
    main()
