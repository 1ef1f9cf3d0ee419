"""How many distinct network shapes (= train-step compiles) a shape policy draws.

    python benchmarks/shape_compiles.py --config configs/vit_l.py --steps 200

Prints, for the config's policy and for the official continuous sampler, the number of
distinct shapes over steps 0..N-1 of the config's seed and the largest shape (pixels).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    """One line per shape mode."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/vit_l.py")
    ap.add_argument("--steps", type=int, default=200)
    a = ap.parse_args()

    from unidepth_jax.config import load_experiment
    from unidepth_jax.data import shapes

    config = load_experiment(a.config)
    policy = config.data.shape.to_dict()
    modes = [policy["mode"]] + [m for m in ("buckets", "continuous") if m != policy["mode"]]
    for mode in modes:
        c = dict(policy, mode=mode)
        drawn = {shapes.shape_for_step(config.seed, k, c) for k in range(a.steps)}
        big = max(drawn, key=lambda s: s[0] * s[1])
        print(
            f"{mode:10s} {len(drawn):4d} distinct shapes in {a.steps} steps (seed "
            f"{config.seed}); largest drawn {big[0]}x{big[1]}; largest possible "
            f"{'x'.join(map(str, shapes.largest_shape(c)))}"
            + (" (config default)" if mode == policy["mode"] else "")
        )


if __name__ == "__main__":
    main()
