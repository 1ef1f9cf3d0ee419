"""Per-frame vs shared camera on rendered sequences: accuracy and scale drift along a path.

    python benchmarks/sequence_camera.py --ckpt runs/tiny
    python benchmarks/sequence_camera.py --ckpt ckpt/vitl14 --size 480,640 --frames 32 --sequences 8

Renders `--sequences` synthetic camera paths (`data.synthetic.SyntheticSequence`: a camera
walking through a room, or driving along a street; K fixed per sequence, GT depth per
frame), alternating indoor and outdoor, and predicts every frame three ways:

* per-frame: the camera predicted on each frame (what `predict` does on single images);
* shared: `--shared-camera` (unidepth_jax/sequence.py): the median K of the camera
  predicted on `--camera-frames` frames spread over the sequence (default all), every frame
  prompted with it;
* GT K: every frame prompted with the true K (the bound a perfect camera would reach).

Per frame: ARel, delta1 and s = median(pred / GT) over valid pixels. Per sequence: their
means and the scale drift = std over frames of s (also relative to the mean of s), and the
camera error (mean |f - f_GT| / f_GT). The table gives the mean over sequences, per scene
kind and overall. `--out FILE.json` keeps every number.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from unidepth_jax import metrics as M  # noqa: E402
from unidepth_jax import predict as P  # noqa: E402
from unidepth_jax import sequence as S  # noqa: E402
from unidepth_jax.data.synthetic import SyntheticSequence  # noqa: E402
from unidepth_jax.inference import UniDepthV1  # noqa: E402

MODES = ("per-frame", "shared", "GT K")


def frame_metrics(gt: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """ARel, delta1 and the median scale ratio of one frame."""
    m = M.depth_metrics(gt[None], pred[None], mask[None])
    ratio = float(np.median(pred[mask] / gt[mask]))
    return {"arel": float(m["arel"][0]), "d1": float(m["d1"][0]), "scale": ratio}


def run_mode(predictor, frames, K_of) -> list:
    """Predictions of every frame with K_of(frame) as the prompt (None: predicted)."""
    out = []
    for item, raw, _ in S.stream_predictions(predictor, frames, K_of):
        out.append(predictor.finish(item.prepared, raw))
    return out


def main() -> None:
    """Entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True, help="checkpoint (any layout from_pretrained reads)")
    ap.add_argument("--sequences", type=int, default=8, help="camera paths (half indoor)")
    ap.add_argument("--frames", type=int, default=24, help="frames per sequence")
    ap.add_argument("--size", default="96,128", help="rendered frame size H,W")
    ap.add_argument("--camera-frames", type=int, default=None, help="default: all frames")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write all numbers to this JSON file")
    a = ap.parse_args()
    h, w = (int(v) for v in a.size.split(","))

    model = UniDepthV1.from_pretrained(a.ckpt)
    predictor = P.Predictor(model, a.batch)
    print(f"checkpoint {a.ckpt}; {a.sequences} sequences x {a.frames} frames at {h}x{w}")
    t0 = time.perf_counter()
    rows = []
    for s in range(a.sequences):
        kind = ("indoor", "outdoor")[s % 2]
        seq = SyntheticSequence(kind, s, a.frames, seed=a.seed, image_size=(h, w))
        data = [seq[i] for i in range(len(seq))]
        frames = S.ArrayFrames([d["rgb"] for d in data])
        K_gt = seq.K
        est = S.estimate_camera(predictor, frames, a.camera_frames)
        prompts = {"per-frame": None, "shared": est.K, "GT K": K_gt}
        preds = {m: run_mode(predictor, frames, lambda f, K=K: K) for m, K in prompts.items()}
        row = {"sequence": repr(seq), "kind": kind, "travel_m": seq.travel}
        for mode, ps in preds.items():
            fm = [frame_metrics(d["depth"], p.depth, d["eval_mask"]) for d, p in zip(data, ps)]
            scale = np.array([f["scale"] for f in fm])
            f_used = np.array([p.intrinsics[0, 0] for p in ps])
            row[mode] = {
                "arel": float(np.mean([f["arel"] for f in fm])),
                "d1": float(np.mean([f["d1"] for f in fm])),
                "drift": float(scale.std()),
                "drift_rel": float(scale.std() / scale.mean()),
                "scale_mean": float(scale.mean()),
                "f_err": float(np.mean(np.abs(f_used - K_gt[0, 0]) / K_gt[0, 0])),
                "per_frame": fm,
            }
        row["camera_spread"] = est.spread()
        rows.append(row)
        print(
            f"  {row['sequence']}: drift per-frame {row['per-frame']['drift']:.4f} shared "
            f"{row['shared']['drift']:.4f} GT-K {row['GT K']['drift']:.4f}; "
            f"fx rel. std over frames {row['camera_spread']['fx']['rel_std']:.3f}"
        )
    print(f"{time.perf_counter() - t0:.1f} s\n")

    keys = ("arel", "d1", "drift", "drift_rel", "f_err")
    head = f"{'scenes':<9} {'camera':<10} " + " ".join(f"{k:>9}" for k in keys)
    print(head)
    summary = {}
    for group in ("indoor", "outdoor", "all"):
        sel = [r for r in rows if group in ("all", r["kind"])]
        if not sel:
            continue
        for mode in MODES:
            vals = {k: float(np.mean([r[mode][k] for r in sel])) for k in keys}
            summary[f"{group}/{mode}"] = vals
            print(f"{group:<9} {mode:<10} " + " ".join(f"{vals[k]:>9.4f}" for k in keys))
    print(
        "\narel, d1: mean over frames and sequences; drift: std over frames of median(pred/GT)"
        " (drift_rel: divided by its mean); f_err: mean |fx - fx_GT| / fx_GT of the K used"
    )
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(
            json.dumps({"args": vars(a), "summary": summary, "sequences": rows}, indent=1)
        )
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
