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

A grid too long for one sitting (the 9000-step budget configs/small.py had until 2026-12-25:
~27 min a run alone on 2 cores) is built up run by run: `--record DIR` copies each finished run's
held-out evals, loss curve and wall time (kilobytes, no checkpoints) to DIR/VARIANT/seed_S,
and `--summary_only --out DIR` summarises whatever seeds DIR holds, the seed count per row:

    python benchmarks/train_ablation.py --steps 9000 --eval_every 1500 --variants full \
        --seeds 1 --out /tmp/abl --record benchmarks/results/small_ablation_9000
    python benchmarks/train_ablation.py --summary_only --out benchmarks/results/small_ablation_9000
"""

from __future__ import annotations

import argparse
import json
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


# What --record keeps of a run's metrics.jsonl: every held-out eval's seed-averaged and camera
# metrics, and the training rows the summary reads.
_EVAL_KEYS = ("mean/", "/ARel_C", "/d1", "/silog", "/arel_f")
_TRAIN_KEYS = ("step", "split", "loss", "steps_per_s", "images_per_s", "peak_rss_gb")


def record(out: Path, dest: Path, name: str, seed: int) -> None:
    """Copy the summary's part of OUT/NAME/seed_S (metrics and wall time) to DEST/NAME/seed_S."""
    src, dst = out / name / f"seed_{seed}", dest / name / f"seed_{seed}"
    if not (src / "config.json").exists():
        return
    rows = read_jsonl(src / "metrics.jsonl")
    total = json.loads((src / "config.json").read_text())["total_steps"]
    if not any(r["split"] == "eval" and r["step"] == total for r in rows):
        return  # not finished (or never started): nothing to keep yet
    dst.mkdir(parents=True, exist_ok=True)
    keep = []
    for r in rows:
        if r["split"] == "eval":
            keep.append(
                {
                    k: v
                    for k, v in r.items()
                    if k in ("step", "split") or any(t in k for t in _EVAL_KEYS)
                }
            )
        elif r["split"] == "train":
            keep.append({k: r[k] for k in _TRAIN_KEYS if k in r})
    (dst / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in keep))
    if (src / "wall_seconds.txt").exists():
        (dst / "wall_seconds.txt").write_text((src / "wall_seconds.txt").read_text())


def _mean_std(values: list[float]) -> str:
    v = np.asarray(values, float)
    return f"{v.mean():.4f}+-{v.std(ddof=1) if len(v) > 1 else 0.0:.4f}"


def summarize(
    out: Path, names: list[str], seeds: list[int], walls: dict, partial: bool = False
) -> None:
    """Print before/after metrics (mean +- std over seeds) and throughput; write curves.png.

    With `partial`, runs without evals are left out instead of an error (a grid in progress).
    """
    rows = {
        (n, s): read_jsonl(out / n / f"seed_{s}" / "metrics.jsonl") for n in names for s in seeds
    }
    have = {n: [s for s in seeds if any(x["split"] == "eval" for x in rows[n, s])] for n in names}
    empty = [f"{n}/seed_{s}" for n in names for s in seeds if s not in have[n]]
    if empty and not partial:
        raise SystemExit(
            f"no held-out evals under {out} for {', '.join(empty)}: train them first (drop "
            "--summary_only) or pass the --out of the runs to summarize"
        )
    names = [n for n in names if have[n]]
    if not names:
        raise SystemExit(f"no held-out evals under {out} for any of the requested runs")
    print("\nseeds per variant: " + "; ".join(f"{n} {have[n]}" for n in names))
    print("mean +- sample std over those seeds (+-0 for a single seed)")
    print(f"{'variant':18s} {'n':>2s} {'step':>6s} " + " ".join(f"{k:>16s}" for k in KEYS))
    for n in names:
        evs = [[r for r in rows[n, s] if r["split"] == "eval"] for s in have[n]]
        for at in (0, -1):
            step = evs[0][at]["step"]
            cells = [_mean_std([ev[at]["mean/" + k] for ev in evs]) for k in KEYS]
            print(f"{n:18s} {len(evs):2d} {step:6d} " + " ".join(f"{c:>16s}" for c in cells))
    head = ("variant", "steps/s", "images/s", "peak RSS GB", "wall min")
    print("\n{:18s} {:>8s} {:>9s} {:>12s} {:>9s}".format(*head))
    for n in names:
        tr = [r for s in have[n] for r in [r for r in rows[n, s] if r["split"] == "train"][3:]]
        sps = float(np.median([r["steps_per_s"] for r in tr]))  # [3:]: skip compile-time rows
        ips = float(np.median([r["images_per_s"] for r in tr]))
        rss = max(r.get("peak_rss_gb", 0.0) for s in have[n] for r in rows[n, s])
        wall = np.mean([walls.get((n, s), float("nan")) for s in have[n]]) / 60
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
            for s in have[n]:
                rr = [r for r in rows[n, s] if r["split"] == split and key in r]
                curves.append((np.array([r["step"] for r in rr], float), [r[key] for r in rr]))
            k = min(len(y) for _, y in curves)
            x = curves[0][0][:k]
            y = np.mean([np.asarray(y[:k], float) for _, y in curves], axis=0)
            if key == "loss" and len(y) > 8:
                y = np.convolve(y, np.ones(8) / 8, mode="valid")
                x = x[7:]
            series[n] = (x, y)
        seeds_in = sorted({len(have[n]) for n in names})
        label = f"{seeds_in[0]} seeds" if len(seeds_in) == 1 else "seeds as in the table"
        panels.append(viz.line_plot(series, f"{title}, mean of {label}", "step", log_y=log_y))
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
    p.add_argument("--record", type=Path, help="copy finished runs' metrics here (see above)")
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
            if a.record:
                record(a.out, a.record, n, s)
    summarize(a.out, a.variants, a.seeds, walls, partial=a.summary_only)


if __name__ == "__main__":
    main()
