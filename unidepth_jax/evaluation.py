"""Zero-shot evaluation of a checkpoint on depth datasets with the paper's metrics.

Official behaviour: docs/official_behaviour.md §7.

Each image goes through `UniDepthV1.infer` at the model's network shape (the training image
shape, no test-time augmentation), with the predicted camera ("predicted", the universal
setting) or the ground-truth camera ("gt"). Depth metrics are computed at the GT resolution
over the dataset's evaluation mask; point metrics compare the prediction's points with the
GT depth back-projected with the GT camera; camera metrics compare the predicted K with the
GT K.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import ml_collections
import numpy as np
from tqdm import tqdm

from unidepth_jax import checkpoints, viz
from unidepth_jax import metrics as M
from unidepth_jax.config import ConfigError
from unidepth_jax.data import pipeline
from unidepth_jax.inference import UniDepthV1

TABLE_KEYS = (
    "d05", "d1", "arel", "rmse", "rmselog", "log10", "silog", "F1", "chamfer", "ARel_C",
    "ARel_C_const",
)  # fmt: skip
TABLE_NAMES = {"F1": "F_A", "chamfer": "CD", "ARel_C_const": "ARel_C0"}


def evaluate_source(
    model: UniDepthV1,
    source: Any,
    name: str,
    camera: str = "predicted",
    limit: int | None = None,
    batch_size: int = 1,
    points: bool = True,
    diode_refine: bool = False,
    save_images: int = 0,
    out_dir: Path | None = None,
    progress: bool = True,
) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """Metrics of one dataset: (mean over images, per-image rows)."""
    if camera not in ("predicted", "gt"):
        raise ValueError(f"camera must be 'predicted' or 'gt', got {camera!r}")
    rows: list[dict[str, Any]] = []
    gt_K, gt_hw, panels = [], [], []
    n = len(source) if limit is None else min(limit, len(source))
    bar = tqdm(total=n, desc=f"eval {name}", unit="img", disable=not progress, dynamic_ncols=True)
    for batch in pipeline.eval_batches(source, batch_size=batch_size, limit=n):
        gt, K, mask = batch["depth"], batch["K"], batch["eval_mask"]
        if diode_refine:
            mask = mask & np.stack([M.diode_boundary_mask(g, valid=m) for g, m in zip(gt, mask)])
        out = model.infer(batch["rgb"], K if camera == "gt" else None)
        max_depth = float(np.max(batch["max_depth"]))
        dm = {
            k: np.asarray(v)
            for k, v in M.depth_metrics(gt, out["depth"], mask, max_depth=max_depth).items()
        }
        cm = {k: np.asarray(v) for k, v in M.camera_metrics(K, out["intrinsics_pred"]).items()}
        pm = {}
        if points:
            gt_pts = M.backproject_depth(gt, K)
            g, p, m = M.subsample_for_points(gt_pts, out["points"], mask, pad_to_input=True)
            th = M.default_point_thresholds(float(np.min(batch["min_depth"])), max_depth)
            pm = {
                k: np.asarray(v)
                for k, v in M.point_metrics(g, p, m, thresholds=th, max_depth=max_depth).items()
            }
        gt_K.append(np.asarray(K))
        gt_hw += [gt.shape[1:3]] * len(gt)
        for i in range(len(gt)):
            row = {"index": int(batch["index"][i]), "path": batch["path"][i]}
            row |= {k: float(v[i]) for k, v in {**dm, **pm, **cm}.items()}
            rows.append(row)
            j = len(rows) - 1
            if out_dir is not None and j < save_images:
                w = gt.shape[2]
                fov_gt, fov_pred = (
                    math.degrees(2 * math.atan(w / (2 * float(k[i, 0, 0]))))
                    for k in (K, np.asarray(out["intrinsics_pred"]))
                )
                title = (
                    f"{name} #{row['index']}  hFoV GT {fov_gt:.1f} deg, predicted "
                    f"{fov_pred:.1f} deg  d1 {row['d1']:.3f}  arel {row['arel']:.3f}  "
                    f"silog {row['silog']:.2f}  depth with the {camera} camera"
                )
                panels.append(
                    viz.eval_panel(batch["rgb"][i], gt[i], out["depth"][i], mask[i], title)
                )
                out_dir.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(out_dir / f"{name}_{j:03d}.png"), panels[-1])
        bar.update(len(gt))
    bar.close()
    if panels:
        # One picture of the first scenes, a row each (narrower rows padded on the right).
        width = max(p.shape[1] for p in panels)
        rows_img = [np.pad(p, ((0, 0), (0, width - p.shape[1]), (0, 0))) for p in panels]
        cv2.imwrite(str(out_dir / f"{name}_rows.png"), np.concatenate(rows_img, axis=0))
    if rows:
        # The yardstick for ARel_C: the best single camera for the whole set, in hindsight.
        K_all = np.concatenate(gt_K)
        const = M.best_constant_camera(K_all, gt_hw)
        for row, v in zip(rows, np.asarray(M.camera_metrics(K_all, const)["ARel_C"])):
            row["ARel_C_const"] = float(v)
    keys = [k for k in rows[0] if k not in ("index", "path")] if rows else []
    agg = M.aggregate([{k: np.asarray([r[k]]) for k in keys} for r in rows]) if rows else {}
    return {k: float(v) for k, v in agg.items()}, rows


def run_data_config(ckpt: str | Path) -> ml_collections.ConfigDict | None:
    """The `data` config of the training run in workdir `ckpt` (its config.json), else None."""
    # Without --config, evaluate.py should score a training run on the held-out scenes the
    # trainer reported (e.g. configs/tiny.py's balls and oblique views), not the defaults.
    if checkpoints.checkpoint_kind(ckpt) != "workdir":
        return None  # an official or converted folder, or no checkpoint: the default scenes
    path = Path(ckpt) / "config.json"
    try:
        run = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(
            f"cannot read the training run's {path} ({type(e).__name__}: {e}); "
            "pass --config=configs/<experiment>.py to choose the held-out datasets"
        ) from None
    data = run.get("data") if isinstance(run, dict) else None
    if not isinstance(data, dict) or not data.get("eval_datasets"):
        return None  # a run written without a data section: the default scenes
    return ml_collections.ConfigDict(data)


def format_table(results: Mapping[str, Mapping[str, float]]) -> str:
    """A plain-text table: one row per dataset, the paper's columns."""
    width = max([len("dataset"), *map(len, results)])
    head = [TABLE_NAMES.get(k, k) for k in TABLE_KEYS]
    lines = ["  ".join([f"{'dataset':<{width}s}", *(f"{h:>10s}" for h in head)])]
    for name, r in results.items():
        cells = [f"{name:<{width}s}"]
        for k in TABLE_KEYS:
            v = r.get(k, float("nan"))
            cells.append(f"{v:10.4f}" if k not in ("silog",) else f"{v:10.3f}")
        lines.append("  ".join(cells))
    return "\n".join(lines)


def run(
    model: UniDepthV1,
    sources: Mapping[str, Any],
    out_dir: str | Path,
    camera: str = "predicted",
    limit: int | None = None,
    batch_size: int = 1,
    points: bool = True,
    diode_refine: Sequence[str] = (),
    save_images: int = 4,
    checkpoint: str = "",
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate every source; write metrics.json and panels to `out_dir`; return the report."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report: dict[str, Any] = {
        "checkpoint": checkpoint,
        "camera": camera,
        "image_shape": list(model.config.image_shape),
        "datasets": {},
        "per_image": {},
    }
    for name, src in sources.items():
        agg, rows = evaluate_source(
            model,
            src,
            name,
            camera=camera,
            limit=limit,
            batch_size=batch_size,
            points=points,
            diode_refine=name in diode_refine,
            save_images=save_images,
            out_dir=out_dir,
            progress=progress,
        )
        report["datasets"][name] = agg | {"num_images": len(rows)}
        report["per_image"][name] = rows
    tmp = out_dir / "metrics.json.tmp"
    tmp.write_text(json.dumps(report, indent=1))
    tmp.replace(out_dir / "metrics.json")
    return report
