"""Train configs/tiny.py on the synthetic scenes: full recipe, ablations and an oracle, seeds.

    python benchmarks/train_ablation.py --steps 1800 --seeds 0 1 2 --out runs/ablation

Variants: `full` (official losses and stop-gradients), `no_invariance` (invariance weight 0),
`no_stop_gradient` (no detach of the class tokens and rays on the camera path) and
`given_camera` (the oracle: depth conditioned on the GT camera's rays in training and in the
held-out evals, `--config.loss.depth_camera=gt`). Each (variant, seed) trains in
OUT/VARIANT/seed_S with `--config.seed=S` and resumes if it exists. A seed changes the
initialisation only: the training stream and the held-out scenes (both keyed by
`data.seed`) are the same in every run, so the spread is the initialisation's.
Prints held-out SI_log, delta1, ARel, camera ARel and the best constant camera's ARel at step
0 and at the end as mean +- std over the seeds (a difference is one only beyond that
spread), throughput and peak RSS, and writes OUT/curves.png (training loss and held-out
metrics against steps, seed means).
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
    "given_camera": ["--config.loss.depth_camera=gt"],
}
KEYS = ("silog", "d1", "arel", "ARel_C", "ARel_C_const")


def run(name: str, seed: int, args: argparse.Namespace) -> float:
    """Train one variant with one seed (resumes if its workdir exists); return wall seconds."""
    cmd = [
        sys.executable,
        str(ROOT / "train.py"),
        f"--config={ROOT / 'configs/tiny.py'}",
        f"--workdir={args.out / name / f'seed_{seed}'}",
        f"--config.seed={seed}",
        f"--config.total_steps={args.steps}",
        f"--config.eval_every={args.eval_every}",
        "--config.checkpoint_every=600",
        f"--config.log_every={args.log_every}",
        *VARIANTS[name],
    ]
    t = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t


def _mean_std(values: list[float]) -> str:
    v = np.asarray(values, float)
    return f"{v.mean():.4f}+-{v.std(ddof=1) if len(v) > 1 else 0.0:.4f}"


def summarize(out: Path, names: list[str], seeds: list[int], walls: dict) -> None:
    """Print before/after metrics (mean +- std over seeds) and throughput; write curves.png."""
    rows = {
        (n, s): read_jsonl(out / n / f"seed_{s}" / "metrics.jsonl") for n in names for s in seeds
    }
    empty = [
        f"{n}/seed_{s}" for (n, s), r in rows.items() if not any(x["split"] == "eval" for x in r)
    ]
    if empty:
        raise SystemExit(
            f"no held-out evals under {out} for {', '.join(empty)}: train them first (drop "
            "--summary_only) or pass the --out of the runs to summarize"
        )
    print(f"\n{len(seeds)} seeds ({', '.join(map(str, seeds))}); mean +- sample std")
    print(f"{'variant':18s} {'step':>6s} " + " ".join(f"{k:>16s}" for k in KEYS))
    for n in names:
        evs = [[r for r in rows[n, s] if r["split"] == "eval"] for s in seeds]
        for at in (0, -1):
            step = evs[0][at]["step"]
            cells = [_mean_std([ev[at]["mean/" + k] for ev in evs]) for k in KEYS]
            print(f"{n:18s} {step:6d} " + " ".join(f"{c:>16s}" for c in cells))
    head = ("variant", "steps/s", "images/s", "peak RSS GB", "wall min")
    print("\n{:18s} {:>8s} {:>9s} {:>12s} {:>9s}".format(*head))
    for n in names:
        tr = [r for s in seeds for r in [r for r in rows[n, s] if r["split"] == "train"][3:]]
        sps = float(np.median([r["steps_per_s"] for r in tr]))  # [3:]: skip compile-time rows
        ips = float(np.median([r["images_per_s"] for r in tr]))
        rss = max(r.get("peak_rss_gb", 0.0) for s in seeds for r in rows[n, s])
        wall = np.mean([walls.get((n, s), float("nan")) for s in seeds]) / 60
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
            curves = []
            for s in seeds:
                rr = [r for r in rows[n, s] if r["split"] == split and key in r]
                curves.append((np.array([r["step"] for r in rr], float), [r[key] for r in rr]))
            k = min(len(y) for _, y in curves)
            x = curves[0][0][:k]
            y = np.mean([np.asarray(y[:k], float) for _, y in curves], axis=0)
            if key == "loss" and len(y) > 8:
                y = np.convolve(y, np.ones(8) / 8, mode="valid")
                x = x[7:]
            series[n] = (x, y)
        panels.append(
            viz.line_plot(series, f"{title}, mean of {len(seeds)} seeds", "step", log_y=log_y)
        )
    grid = np.concatenate([np.concatenate(panels[:2], 1), np.concatenate(panels[2:], 1)], 0)
    cv2.imwrite(str(out / "curves.png"), grid)
    print(f"\nwrote {out / 'curves.png'}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--steps", type=int, default=1800)
    p.add_argument("--eval_every", type=int, default=300)
    p.add_argument("--log_every", type=int, default=25)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "ablation")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--summary_only", action="store_true")
    a = p.parse_args()
    walls = {}
    for n in a.variants:
        for s in a.seeds:
            f = a.out / n / f"seed_{s}" / "wall_seconds.txt"
            if not a.summary_only:
                walls[n, s] = run(n, s, a)
                f.write_text(f"{walls[n, s]:.1f}\n")
            elif f.exists():
                walls[n, s] = float(f.read_text())
    summarize(a.out, a.variants, a.seeds, walls)


if __name__ == "__main__":
    main()
