"""Train configs/tiny.py on the synthetic scenes: full recipe and two ablations, same budget.

    python benchmarks/train_ablation.py --steps 1800 --out runs/ablation

Variants: `full` (official losses and stop-gradients), `no_invariance` (invariance weight 0),
`no_stop_gradient` (no detach of the class tokens and rays on the camera path). Prints
held-out SI_log, delta1 and camera ARel before (step 0) and after, throughput and peak RSS,
and writes OUT/curves.png (training loss and held-out metrics against steps).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from unidepth_jax import viz  # noqa: E402
from unidepth_jax.train.writer import read_jsonl  # noqa: E402

VARIANTS = {
    "full": [],
    "no_invariance": ["--config.loss.invariance_weight=0.0"],
    "no_stop_gradient": ["--config.model.camera_stop_gradient=False"],
}
KEYS = ("silog", "d1", "arel", "ARel_C")


def run(name: str, args: argparse.Namespace) -> float:
    """Train one variant (resumes if its workdir exists); return wall seconds."""
    cmd = [
        sys.executable,
        str(ROOT / "train.py"),
        f"--config={ROOT / 'configs/tiny.py'}",
        f"--workdir={args.out / name}",
        f"--config.total_steps={args.steps}",
        f"--config.eval_every={args.eval_every}",
        "--config.checkpoint_every=600",
        f"--config.log_every={args.log_every}",
        *VARIANTS[name],
    ]
    t = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t


def summarize(out: Path, names: list[str], walls: dict[str, float]) -> None:
    """Print before/after metrics and throughput; write curves.png."""
    rows = {n: read_jsonl(out / n / "metrics.jsonl") for n in names}
    print(f"\n{'variant':18s} {'step':>6s} " + " ".join(f"{k:>12s}" for k in KEYS))
    for n in names:
        ev = [r for r in rows[n] if r["split"] == "eval"]
        for r in (ev[0], ev[-1]):
            print(f"{n:18s} {r['step']:6d} " + " ".join(f"{r['mean/' + k]:12.4f}" for k in KEYS))
    head = ("variant", "steps/s", "images/s", "peak RSS GB", "wall min")
    print("\n{:18s} {:>8s} {:>9s} {:>12s} {:>9s}".format(*head))
    for n in names:
        tr = [r for r in rows[n] if r["split"] == "train"][3:]  # skip compile-time rows
        sps = float(np.median([r["steps_per_s"] for r in tr]))
        ips = float(np.median([r["images_per_s"] for r in tr]))
        rss = max(r.get("peak_rss_gb", 0.0) for r in rows[n])
        wall = walls.get(n, float("nan")) / 60
        print(f"{n:18s} {sps:8.2f} {ips:9.1f} {rss:12.2f} {wall:9.1f}")
    panels = []
    plots = (
        ("loss", "training loss (total, smoothed)", True),
        ("mean/silog", "held-out SI_log (lower is better)", False),
        ("mean/d1", "held-out delta1 (higher is better)", False),
        ("mean/ARel_C", "held-out camera ARel (lower is better)", False),
    )
    for key, title, log_y in plots:
        series = {}
        for n in names:
            split = "train" if key == "loss" else "eval"
            rr = [r for r in rows[n] if r["split"] == split and key in r]
            x = np.array([r["step"] for r in rr], float)
            y = np.array([r[key] for r in rr], float)
            if key == "loss" and len(y) > 8:
                k = 8
                y = np.convolve(y, np.ones(k) / k, mode="valid")
                x = x[k - 1 :]
            series[n] = (x, y)
        panels.append(viz.line_plot(series, title, "step", log_y=log_y))
    grid = np.concatenate([np.concatenate(panels[:2], 1), np.concatenate(panels[2:], 1)], 0)
    cv2.imwrite(str(out / "curves.png"), grid)
    print(f"\nwrote {out / 'curves.png'}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--steps", type=int, default=1800)
    p.add_argument("--eval_every", type=int, default=300)
    p.add_argument("--log_every", type=int, default=25)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "ablation")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--summary_only", action="store_true")
    a = p.parse_args()
    walls = {}
    if not a.summary_only:
        for n in a.variants:
            walls[n] = run(n, a)
            (a.out / n / "wall_seconds.txt").write_text(f"{walls[n]:.1f}\n")
    for n in a.variants:
        f = a.out / n / "wall_seconds.txt"
        if n not in walls and f.exists():
            walls[n] = float(f.read_text())
    summarize(a.out, a.variants, walls)


if __name__ == "__main__":
    main()
