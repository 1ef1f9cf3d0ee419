"""Where a forward pass spends its time on this CPU: XLA op time grouped by Flax module.

    python benchmarks/profile_cpu.py                  # vit_l at 462x616, fp32
    python benchmarks/profile_cpu.py --config vit_s --depth 4 --matmul bfloat16 --ops 20

Runs one traced forward of `UniDepthNet` (after a warm-up) under `jax.profiler.trace`, reads
the XLA:CPU op events back with `jax.profiler.ProfileData`, maps every executed op to the
Flax module path in its HLO metadata and prints the op time per module (block indices folded,
so `pixel_encoder/blocks_*/attn` sums all 24 blocks). It also prints the achieved GFLOP/s of
the encoder's linear layers next to a plain matmul of the same shape, the ceiling XLA reaches
here. Weights are random. Op times are summed over XLA's threads' own events, so they add up
to about the wall time minus idle threads; treat them as shares, not exact seconds.
"""

from __future__ import annotations

import argparse
import collections
import os
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# Ops emit profiler events only with this flag; it must be set before jax starts.
os.environ["XLA_FLAGS"] = (
    os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true"
).strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _common import random_params  # noqa: E402

from unidepth_jax.config import ModelConfig, load_experiment  # noqa: E402
from unidepth_jax.inference import cast_bf16_operands  # noqa: E402
from unidepth_jax.models.unidepth import UniDepthNet  # noqa: E402

_FORWARD = re.compile(r"^.*?UniDepthNet/")
_INDEX = re.compile(r"_\d+(?=/|$)")


def module_of(op_name: str, depth: int) -> str:
    """'jit(f)/UniDepthNet/pixel_encoder/blocks_3/attn/...' ->
    'pixel_encoder/blocks_*/attn' (first `depth` components, indices folded)."""
    path = _FORWARD.sub("", op_name)
    parts = [p for p in path.split("/") if not p.startswith(("jit(", "while", "body", "closed"))]
    parts = [_INDEX.sub("_*", p) for p in parts[:depth]]
    return "/".join(parts) if parts else "(top level)"


def op_modules(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> its metadata op_name, for every instruction that has one."""
    out = {}
    pat = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{op_name=\"([^\"]+)\"", re.M)
    for m in pat.finditer(hlo_text):
        out[m.group(1)] = m.group(2)
    return out


def matmul_gflops(m: int, k: int, n: int) -> float:
    """GFLOP/s of a jitted float32 (m,k)x(k,n) matmul, best of 5."""
    x, w = jnp.ones((m, k)), jnp.ones((k, n))
    f = jax.jit(lambda a, b: a @ b)
    jax.block_until_ready(f(x, w))
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        jax.block_until_ready(f(x, w))
        best = min(best, time.perf_counter() - t0)
    return 2 * m * k * n / best / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="vit_l")
    ap.add_argument("--depth", type=int, default=3, help="module path components to group by")
    ap.add_argument("--matmul", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--ops", type=int, default=0, help="also list the N costliest single ops")
    args = ap.parse_args()

    model = load_experiment(args.config).model
    cfg = ModelConfig.from_dict(dict(model) | {"matmul_dtype": args.matmul})
    # As UniDepthV1 holds them: in bf16 mode the bf16-only weights are stored in bf16.
    params = cast_bf16_operands(cfg, random_params(cfg))
    x = jnp.asarray(np.random.default_rng(0).standard_normal((1, *cfg.image_shape, 3), np.float32))
    compiled = (
        jax.jit(lambda p, im: UniDepthNet(cfg).apply({"params": p}, im)).lower(params, x).compile()
    )
    names = op_modules(compiled.as_text())
    jax.block_until_ready(compiled(params, x))

    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(params, x))
            wall = time.perf_counter() - t0
        trace = next(Path(d).rglob("*.xplane.pb"))
        data = jax.profiler.ProfileData.from_file(str(trace))

    per_module: collections.Counter[str] = collections.Counter()
    # Per op kind inside a module (e.g. ".../mlp/fc1/convert_element_type :: wrapped_convert"):
    # finds work such as weight conversions that a module total hides.
    per_op: collections.Counter[str] = collections.Counter()
    unmapped = 0.0
    for plane in data.planes:
        for line in plane.lines:
            if not line.name.startswith("tf_XLAEigen"):
                continue
            for ev in line.events:
                if ev.name in names:
                    per_module[module_of(names[ev.name], args.depth)] += ev.duration_ns / 1e9
                    op = f"{module_of(names[ev.name], 99)} :: {ev.name.split('.')[0]}"
                    per_op[op] += ev.duration_ns / 1e9
                elif not ev.name.startswith(("ThunkExecutor", "SlinkyThreadPool")):
                    unmapped += ev.duration_ns / 1e9
    total = sum(per_module.values()) + unmapped
    shape = "x".join(map(str, cfg.image_shape))
    print(f"{args.config} {args.matmul} {shape}: traced forward {wall:.2f} s wall, ", end="")
    print(f"{total:.2f} s of XLA op time\n")
    print(f"{'module':58s} {'op s':>7s} {'share':>6s}")
    for name, s in per_module.most_common(args.top):
        print(f"{name:58s} {s:7.3f} {100 * s / total:5.1f}%")
    rest = total - unmapped - sum(s for _, s in per_module.most_common(args.top))
    print(f"{'(other modules)':58s} {rest:7.3f} {100 * rest / total:5.1f}%")
    print(
        f"{'(ops without module metadata: copies, loop control)':58s} {unmapped:7.3f} "
        f"{100 * unmapped / total:5.1f}%"
    )

    if args.ops:
        print(f"\ncostliest ops (module/op :: XLA kernel), of {total:.2f} s:")
        for name, sec in per_op.most_common(args.ops):
            print(f"{sec:7.3f}  {name}")

    if cfg.encoder.kind == "vit":
        e = cfg.encoder
        t = (cfg.image_shape[0] // e.patch_size) * (cfg.image_shape[1] // e.patch_size) + 1
        c, hidden = e.embed_dim, int(e.embed_dim * e.mlp_ratio)
        lin = 2 * t * c * (3 * c + c + 2 * hidden) * e.depth / 1e9
        spent = sum(
            s
            for n, s in per_module.items()
            if n.startswith("pixel_encoder/blocks_*/") and n.split("/")[2] in ("mlp", "attn")
        )
        print(f"\nencoder linear layers: {lin:.0f} GFLOP per image")
        print(f"encoder blocks' attn + mlp op time: {spent:.2f} s (attention itself included)")
        ceiling = matmul_gflops(t, c, hidden)
        print(f"plain f32 matmul ({t}x{c})x({c}x{hidden}): {ceiling:.0f} GFLOP/s")


if __name__ == "__main__":
    main()
