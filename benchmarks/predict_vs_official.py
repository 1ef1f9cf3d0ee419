"""One photo, one command, fresh processes: `unidepth-jax predict` against the official code.

    python benchmarks/predict_vs_official.py --encoder vits14 --bench ../shared/tools/official_bench

What a user feels: each run is a new process that loads the weights, reads one 480x640 JPEG,
predicts and writes the depth. Ours runs twice: the first fills the persistent compilation
cache (a fresh temporary directory), the second finds it. The official job, also in a fresh
process of the torch venv: build `UniDepthV1` from its config, load the same weights
(`model.safetensors`), read the JPEG, `infer`, save the depth as `.npy`. The weights are the
random ones of the released architecture that the official bench's `compare.py ENCODER` writes
(run it once first; `--weights` points elsewhere). Prints the three wall times and the ratio.

Needs the official bench's set-up (the official source tree and a torch venv; its README).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent

# Runs in the torch venv; only the official package's public API is used.
OFFICIAL_JOB = r"""
import json, sys
sys.path.insert(0, sys.argv[1])
import refenv
refenv.setup()
import numpy as np, torch
from PIL import Image
from safetensors.torch import load_file
from unidepth.models.unidepthv1.unidepthv1 import UniDepthV1
weights, photo, out = sys.argv[2:5]
cfg = json.load(open(weights + "/config.json"))
model = UniDepthV1(cfg).eval()
model.load_state_dict(load_file(weights + "/model.safetensors"), strict=True)
rgb = torch.from_numpy(np.asarray(Image.open(photo).convert("RGB"))).permute(2, 0, 1)
with torch.no_grad():
    depth = model.infer(rgb)["depth"]
np.save(out, depth.squeeze().numpy())
"""


def wall(cmd: list[str], env: dict[str, str] | None = None) -> float:
    """Seconds one command takes; raises with its output if it fails."""
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env)
    dt = time.perf_counter() - t
    if r.returncode != 0:
        sys.exit(f"{' '.join(cmd[:3])} ... failed:\n{r.stdout[-1500:]}\n{r.stderr[-3000:]}")
    return dt


def main() -> None:
    """Time ours twice and the official job once, each in a fresh process."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--encoder", default="vits14", help="vits14 | vitb14 | vitl14 | cnvnxtl")
    p.add_argument("--bench", required=True, help="the official bench folder (refenv.py)")
    p.add_argument("--weights", default=None, help="config.json + model.safetensors folder")
    p.add_argument("--refpy", default=str(Path(tempfile.gettempdir()) / "refenv/bin/python"))
    a = p.parse_args()
    weights = Path(a.weights or Path(tempfile.gettempdir()) / f"official-bench-{a.encoder}")
    if not (weights / "model.safetensors").is_file():
        sys.exit(f"no weights in {weights}: run `compare.py {a.encoder}` once, or pass --weights")
    cli = str(Path(sys.executable).with_name("unidepth-jax"))
    with tempfile.TemporaryDirectory(prefix="predict_vs_official_") as tmp:
        tmp = Path(tmp)
        rng = np.random.default_rng(0)
        small = rng.integers(0, 255, (31, 41, 3), dtype=np.uint8)
        photo = tmp / "photo.jpg"
        cv2.imwrite(str(photo), cv2.resize(small, (640, 480), interpolation=cv2.INTER_CUBIC))
        env = dict(os.environ, UNIDEPTH_JAX_CACHE=str(tmp / "xla_cache"))
        ours = [
            wall(
                [cli, "predict", str(photo), "--ckpt", str(weights), "--out", str(tmp / f"o{i}")],
                env,
            )  # fmt: skip
            for i in range(2)
        ]
        official = wall([a.refpy, "-c", OFFICIAL_JOB, a.bench, str(weights), str(photo),
                         str(tmp / "official_depth.npy")])  # fmt: skip
        ours_depth = np.load(tmp / "o1" / "photo_depth.npy")
        ref_depth = np.load(tmp / "official_depth.npy")
    err = float(np.abs(ours_depth - ref_depth).max() / np.abs(ref_depth).max())
    print(f"{a.encoder} one 480x640 JPEG, fresh processes (wall s, incl. start-up and loading):")
    print(f"  unidepth-jax predict, empty compile cache   {ours[0]:6.2f}")
    print(f"  unidepth-jax predict, second run (cached)   {ours[1]:6.2f}")
    print(f"  official load + infer + save                {official:6.2f}")
    print(f"  depth max rel. difference ours vs official  {err:.1e}")
    print(f"ours/official (second run) = {ours[1] / official:.2f}x")


if __name__ == "__main__":
    main()
