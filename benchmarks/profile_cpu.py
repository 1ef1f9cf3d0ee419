"""Where a forward pass spends its time on this CPU: XLA op time grouped by Flax module.

    python benchmarks/profile_cpu.py                  # vit_l at 462x616, fp32
    python benchmarks/profile_cpu.py --config vit_s --depth 4 --matmul bfloat16 --ops 20
    python benchmarks/profile_cpu.py --config tiny --train --per-device 8 --depth 4   # train step

Runs one traced forward of `UniDepthNet` (after a warm-up) under `jax.profiler.trace`, reads
the XLA:CPU op events back with `jax.profiler.ProfileData`, maps every executed op to the
Flax module path in its HLO metadata and prints the op time per module (block indices folded,
so `pixel_encoder/blocks_*/attn` sums all 24 blocks). It also prints the achieved GFLOP/s of
the encoder's linear layers next to a plain matmul of the same shape, the ceiling XLA reaches
here. `--train` profiles the config's whole train step instead (as the trainer compiles it, on
`--per-device` random images at the config's network shape, 5 steps): each module's forward
("F", which under autodiff also computes what the backward keeps) and backward ("B", XLA's
transpose of it) are listed apart, the optimiser, EMA and loss as "O". Weights are random.
Op times are summed over XLA's threads' own events, so they add up to about the wall time
minus idle threads; treat them as shares, not exact seconds.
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

_FORWARD = re.compile(r"^.*?UniDepthNet\)*/")
_INDEX = re.compile(r"_\d+(?=/|$)")


def module_of(op_name: str, depth: int) -> str:
    """'jit(f)/UniDepthNet/pixel_encoder/blocks_3/attn/...' ->
    'pixel_encoder/blocks_*/attn' (first `depth` components, indices folded)."""
    path = _FORWARD.sub("", op_name)
    parts = [p for p in path.split("/") if not p.startswith(("jit(", "while", "body", "closed"))]
    parts = [_INDEX.sub("_*", p) for p in parts[:depth]]
    return "/".join(parts) if parts else "(top level)"


def op_modules(hlo_text: str) -> dict[str, str]:
    """HLO instruction name -> its metadata op_name, for every instruction that has one; a
    fusion XLA built without one (e.g. a convert it added) takes the op_name of the last
    instruction with one in its fused computation."""
    out = {}
    pat = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{op_name=\"([^\"]+)\"", re.M)
    for m in pat.finditer(hlo_text):
        out[m.group(1)] = m.group(2)
    inner = {}  # computation name -> last op_name in its body
    for m in re.finditer(r"^%?([\w.\-]+) \(.*?\{\n(.*?)^\}", hlo_text, re.M | re.S):
        names = re.findall(r'op_name="([^"]+)"', m.group(2))
        if names:
            inner[m.group(1)] = names[-1]
    fusion = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?calls=%?([\w.\-]+)", re.M)
    for m in fusion.finditer(hlo_text):
        if m.group(1) not in out and m.group(2) in inner:
            out[m.group(1)] = inner[m.group(2)]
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
    ap.add_argument("--config", default="vit_l", help="configs/ name or .py path")
    ap.add_argument("--depth", type=int, default=3, help="module path components to group by")
    ap.add_argument("--matmul", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--ops", type=int, default=0, help="also list the N costliest single ops")
    ap.add_argument("--train", action="store_true", help="profile the train step, not infer")
    ap.add_argument("--per-device", type=int, default=8, help="--train: images per step")
    args = ap.parse_args()
    if args.train:
        return profile_train_step(args)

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
        # Per op kind inside a module (e.g. ".../mlp/fc1/convert_element_type ::
        # wrapped_convert"): finds work such as weight conversions that a module total hides.
        per_module, per_op, unmapped = op_seconds(
            d, names, lambda op_name, depth: module_of(op_name, depth or args.depth)
        )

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


def op_seconds(
    trace_dir: str, names: dict[str, str], label, runs: int = 1
) -> tuple[collections.Counter, collections.Counter, float]:
    """(seconds per label, per label :: kernel, unmapped seconds) of one traced run's XLA ops,
    divided by `runs`; `label(op_name, depth)` names an op's group."""
    data = jax.profiler.ProfileData.from_file(str(next(Path(trace_dir).rglob("*.xplane.pb"))))
    per, per_op, unmapped = collections.Counter(), collections.Counter(), 0.0
    for plane in data.planes:
        for line in plane.lines:
            if not line.name.startswith("tf_XLAEigen"):
                continue
            for ev in line.events:
                sec = ev.duration_ns / 1e9 / runs
                if ev.name in names:
                    per[label(names[ev.name], None)] += sec
                    per_op[f"{label(names[ev.name], 99)} :: {ev.name.split('.')[0]}"] += sec
                elif not ev.name.startswith(("ThunkExecutor", "SlinkyThreadPool")):
                    unmapped += sec
                    per_op[f"(no module) :: {ev.name.split('.')[0]}"] += sec
    return per, per_op, unmapped


def profile_train_step(args: argparse.Namespace) -> None:
    """`--train`: op time of the config's train step per module, forward and backward apart."""
    from unidepth_jax.train import memory, sharding
    from unidepth_jax.train.step import init_state

    config = load_experiment(args.config)
    cfg = ModelConfig.from_dict(config.model)
    mesh = sharding.make_mesh(config.mesh)
    step_fn, tx, _, _ = memory.build_step(config, mesh)
    state = init_state(random_params(cfg), tx, jax.random.PRNGKey(0))
    n, hw = args.per_device, cfg.image_shape
    rng = np.random.default_rng(0)
    K = np.tile(np.array([[hw[1], 0, hw[1] / 2], [0, hw[1], hw[0] / 2], [0, 0, 1]]), (n, 1, 1))
    batch = {
        "image": jnp.asarray(rng.standard_normal((n, *hw, 3)), jnp.float32),
        "depth": jnp.asarray(rng.uniform(1.0, 5.0, (n, *hw)), jnp.float32),
        "depth_mask": jnp.ones((n, *hw), bool),
        "K": jnp.asarray(K, jnp.float32),
        "flip": jnp.zeros((n,), bool),
        "si": jnp.zeros((n,), bool),
    }
    compiled = step_fn.lower(state, batch).compile()
    names = op_modules(compiled.as_text())
    for _ in range(2):
        state, _ = compiled(state, batch)
    jax.block_until_ready(state)

    def label(op_name: str, depth: int | None) -> str:
        if "UniDepthNet" not in op_name:
            return "O " + module_of(op_name, depth or args.depth)
        kind = "B " if "transpose(" in op_name else "F "
        return kind + module_of(op_name, depth or args.depth)

    runs = 5
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t0 = time.perf_counter()
            for _ in range(runs):
                state, _ = compiled(state, batch)
            jax.block_until_ready(state)
            wall = (time.perf_counter() - t0) / runs
        per, per_op, unmapped = op_seconds(d, names, label, runs)
    total = sum(per.values()) + unmapped
    print(
        f"{args.config} train step, {n} images at {hw[0]}x{hw[1]}: {1e3 * wall:.1f} ms wall, ",
        end="",
    )
    print(f"{1e3 * total:.1f} ms of XLA op time (mean of {runs} steps)\n")
    print(f"{'F/B/O module':58s} {'op ms':>7s} {'share':>6s}")
    for name, sec in per.most_common(args.top):
        print(f"{name:58s} {1e3 * sec:7.2f} {100 * sec / total:5.1f}%")
    for kind, what in (("F", "forward"), ("B", "backward"), ("O", "optimiser, EMA, loss")):
        sec = sum(v for k, v in per.items() if k.startswith(kind))
        print(f"{'(all ' + what + ')':58s} {1e3 * sec:7.2f} {100 * sec / total:5.1f}%")
    share = 100 * unmapped / total
    print(f"{'(ops without module metadata)':58s} {1e3 * unmapped:7.2f} {share:5.1f}%")
    if args.ops:
        print("\ncostliest ops (F/B/O module/op :: XLA kernel):")
        for name, sec in per_op.most_common(args.ops):
            print(f"{1e3 * sec:7.2f} ms  {name}")


if __name__ == "__main__":
    main()
