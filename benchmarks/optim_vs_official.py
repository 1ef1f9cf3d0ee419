"""Replay the official optimiser fixture: our AdamW recipe vs the official one, per tensor.

    python benchmarks/optim_vs_official.py tests/fixtures/tiny_a
    python benchmarks/optim_vs_official.py tests/fixtures/tiny_a --variant textbook

The fixture (`optim_official.safetensors` + `.json`, see tests/fixtures/README.md) holds the
parameter deltas after update 1 and update 8 of the official AdamW, parameter groups and
schedulers (12-step schedule, 4 warm-up steps) with fixed gradients C[t] * G. This script
runs `optim.make_optimizer` on the same parameters and gradients in float32 and prints, per
tensor, max |ours - official| / max |official| (deltas after updates 1 and 8). The last line
is the worst error; the exit status is 1 when it exceeds --tol (5e-3: an independent float32
AdamW reaches 1.3e-3, worst on pos_embed, whose values are large next to its updates).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TOL = 5e-3


def recipe(fixture: dict, variant: str) -> tuple[dict, int]:
    """Our optimizer settings (configs' recipe) at the fixture's schedule, and its length."""
    sys.path.insert(0, str(ROOT))
    from unidepth_jax.train.recipe import official_recipe

    t = fixture["training"]
    o = dict(official_recipe().optimizer)
    o.update(
        variant=variant,
        lr=t["lr"],
        lr_encoder=fixture["encoder_lr"],
        lr_final=t["lr_final"],
        weight_decay=t["wd"],
        warmup_fraction=t["warmup_iters"] / t["n_iters"],
        warmup_factor=t["lr_warmup"],
        clip_norm=t["clipping"],
    )
    return o, int(t["n_iters"])


def replay(fixture_dir: str | Path, variant: str = "official") -> dict[str, float]:
    """{"delta<t>/<official key>": relative error} for every tensor of the fixture.

    Keys our model has no parameter for (mask_token, register_tokens, the unused final
    encoder norm) must have a zero official delta; they count as error 0 if so, inf if not.
    Cached per (folder, variant): treat the result as read-only.
    """
    return _replay(str(Path(fixture_dir).resolve()), variant)


@functools.lru_cache(maxsize=4)
def _replay(fixture_dir: str, variant: str) -> dict[str, float]:
    import jax
    import jax.numpy as jnp
    import optax
    from safetensors.numpy import load_file

    from unidepth_jax import checkpoints, keymap
    from unidepth_jax.train import optim

    d = Path(fixture_dir)
    meta = json.loads((d / "optim_official.json").read_text())
    ref = load_file(d / "optim_official.safetensors")
    cfg, params, _ = checkpoints.load_official(d)
    grads, _ = keymap.state_dict_to_params(load_file(d / "grads_b2_56x70.safetensors"), cfg)
    o, total = recipe(meta, variant)
    tx = optim.make_optimizer(o, params, total)

    @jax.jit
    def update(p, s, g, c):
        u, s = tx.update(jax.tree.map(lambda x: c * x, g), s, p)
        return optax.apply_updates(p, u), s

    p, state = params, jax.jit(tx.init)(params)
    errors = {}
    for t in range(1, max(meta["saved_steps"]) + 1):
        p, state = update(p, state, grads, jnp.float32(meta["C"][t - 1]))
        if t not in meta["saved_steps"]:
            continue
        delta = jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), p, params)
        ours = keymap.params_to_state_dict(delta)
        prefix = f"delta{t}/"
        for key, r in ref.items():
            if not key.startswith(prefix):
                continue
            name = key[len(prefix) :]
            r = r.astype(np.float64)
            if name not in ours:
                errors[key] = 0.0 if not np.any(r) else float("inf")
                continue
            diff = np.abs(ours[name].astype(np.float64) - r).max()
            scale = np.abs(r).max()
            errors[key] = float(diff / scale) if scale > 0 else (0.0 if diff == 0 else np.inf)
    return errors


def main() -> int:
    """Print the per-tensor table; the last line is the worst error."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fixture", help="folder with optim_official.* (e.g. tests/fixtures/tiny_a)")
    ap.add_argument("--variant", default="official", help="optimizer.variant to replay")
    ap.add_argument("--tol", type=float, default=TOL)
    ap.add_argument("--top", type=int, default=10, help="rows of the table (worst first)")
    args = ap.parse_args()
    errors = replay(args.fixture, args.variant)
    rows = sorted(errors.items(), key=lambda kv: -kv[1])
    print(f"variant={args.variant}: {len(errors)} tensors, worst {args.top}:")
    for key, err in rows[: args.top]:
        print(f"  {err:10.3e}  {key}")
    worst_key, worst = rows[0]
    print(f"worst per-tensor error: {worst:.3e} ({worst_key})")
    return 0 if worst <= args.tol else 1


if __name__ == "__main__":
    sys.exit(main())
