"""The CPU attention kernel (the head loop) at the released models' shapes, float32 and bf16.

    python benchmarks/attention_cpu.py              # 15 interleaved rounds
    python benchmarks/attention_cpu.py --rounds 5

Times `layers.softmax_attention` with the CPU policy for the encoder's self-attention (ViT-S:
6 heads, ViT-L: 16 heads, 1453 tokens at 462x616, head dim 64) and a decoder aggregation
(1452 queries, 5808 keys, one 512-wide head), in float32 and in bf16 mode, with the bf16 error
against float32. Then the head loop with each head's queries in 1-4 blocks
(`Policy.head_loop_query_blocks`, default 2). Then why bf16 mode keeps float32-output logits
instead of asking the dot for bf16: XLA:CPU computes a bf16-output dot by upcasting its
operands to float32, which the last lines show (time and whether the compiled HLO has float32
operands).
Medians over interleaved rounds: this shared machine's speed drifts by up to 2x in minutes.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from unidepth_jax.models import layers  # noqa: E402

SHAPES = {  # name: (Tq, Tk, heads, head dim)
    "ViT-S encoder": (1453, 1453, 6, 64),
    "ViT-L encoder": (1453, 1453, 16, 64),
    "decoder aggregate": (1452, 5808, 1, 512),
}


def _median_ms(fns: dict, args: dict, rounds: int) -> dict[str, float]:
    """Interleaved timing: every round runs each function once, in turn."""
    for name, f in fns.items():
        jax.block_until_ready(f(*args[name]))
    times = {name: [] for name in fns}
    for _ in range(rounds):
        for name, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f(*args[name]))
            times[name].append(1e3 * (time.perf_counter() - t))
    return {name: float(np.median(v)) for name, v in times.items()}


def attention(rounds: int) -> None:
    """softmax_attention per shape and precision, and bf16's max error against float32."""
    policies = {"float32": layers.Policy(), "bfloat16": layers.Policy(matmul_dtype="bfloat16")}
    fns, args = {}, {}
    for shape, (tq, tk, h, d) in SHAPES.items():
        ks = jax.random.split(jax.random.PRNGKey(0), 3)
        q = jax.random.normal(ks[0], (1, tq, h, d))
        k, v = (jax.random.normal(kk, (1, tk, h, d)) for kk in ks[1:])
        for prec, policy in policies.items():
            fns[shape, prec] = jax.jit(
                lambda q, k, v, p=policy: layers.softmax_attention(q, k, v, p)
            )
            args[shape, prec] = (q, k, v)
    ms = _median_ms(fns, args, rounds)
    print(f"{'attention':20s} {'float32 ms':>10s} {'bf16 ms':>8s} {'bf16 max abs err':>16s}")
    for shape in SHAPES:
        a, b = (np.asarray(fns[shape, p](*args[shape, p])) for p in policies)
        err = float(np.abs(a - b).max())
        print(f"{shape:20s} {ms[shape, 'float32']:10.2f} {ms[shape, 'bfloat16']:8.2f} {err:16.4f}")


def query_blocks(rounds: int) -> None:
    """The head loop with each head's queries split into 1-4 blocks, float32 and bf16."""
    fns, args = {}, {}
    blocks = (1, 2, 3, 4)
    for shape, (tq, tk, h, d) in SHAPES.items():
        ks = jax.random.split(jax.random.PRNGKey(0), 3)
        q = jax.random.normal(ks[0], (1, tq, h, d))
        k, v = (jax.random.normal(kk, (1, tk, h, d)) for kk in ks[1:])
        for prec in ("float32", "bfloat16"):
            for n in blocks:
                policy = layers.Policy(matmul_dtype=prec, head_loop_query_blocks=n)
                fns[shape, prec, n] = jax.jit(
                    lambda q, k, v, p=policy: layers.softmax_attention(q, k, v, p)
                )
                args[shape, prec, n] = (q, k, v)
    ms = _median_ms(fns, args, rounds)
    print(f"\n{'query blocks: ms':28s} " + " ".join(f"{n:>7d}" for n in blocks))
    for shape in SHAPES:
        for prec in ("float32", "bfloat16"):
            row = " ".join(f"{ms[shape, prec, n]:7.2f}" for n in blocks)
            print(f"{shape + ' ' + prec:28s} {row}")


def dot_outputs(rounds: int) -> None:
    """A bf16 x bf16 logits dot with float32 and with bf16 output, and float32 x float32."""
    a = jax.random.normal(jax.random.PRNGKey(0), (1453, 64)).astype(jnp.bfloat16)
    b = jax.random.normal(jax.random.PRNGKey(1), (1453, 64)).astype(jnp.bfloat16)

    def dot(out):
        return jax.jit(lambda x, y: jnp.einsum("qd,kd->qk", x, y, preferred_element_type=out))

    fns = {
        "bf16 operands, float32 out": dot(jnp.float32),
        "bf16 operands, bf16 out": dot(jnp.bfloat16),
        "float32 operands": jax.jit(lambda x, y: jnp.einsum("qd,kd->qk", x, y)),
    }
    args = {n: (a, b) if n.startswith("bf16") else (a.astype(jnp.float32), b.astype(jnp.float32))
            for n in fns}  # fmt: skip
    ms = _median_ms(fns, args, rounds)
    print(f"\n{'(1453x64) x (1453x64)^T':28s} {'ms':>6s}  compiled with float32 operands")
    for n, f in fns.items():
        upcast = "f32[1453,64]" in f.lower(*args[n]).compile().as_text()
        print(f"{n:28s} {ms[n]:6.3f}  {upcast}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=15)
    args = ap.parse_args()
    print(f"jax {jax.__version__}, backend {jax.default_backend()}, {jax.device_count()} device(s)")
    attention(args.rounds)
    query_blocks(args.rounds)
    dot_outputs(args.rounds)


if __name__ == "__main__":
    main()
