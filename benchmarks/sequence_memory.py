"""Peak memory of `predict VIDEO --shared-camera` against the length of the video.

    python benchmarks/sequence_memory.py --ckpt tests/fixtures/tiny_a --frames 50,200,800

Writes a synthetic video (moving colour gradients, `--size`, mp4v) of each length, runs the
command on it in a fresh process (camera on all frames, every frame written, no PLY) and
prints that process's peak RSS. Streaming means the peak should not grow with the length;
holding the decoded video would add H x W x 3 bytes per frame (0.9 MB at 480x640).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

RUN = (
    "import resource, sys\n"
    "from unidepth_jax import cli\n"
    "rc = cli.main(sys.argv[1:])\n"
    "print('MAXRSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, rc)\n"
)


def write_video(path: Path, n: int, h: int, w: int) -> None:
    """n frames of drifting gradients and stripes."""
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (w, h))
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    for i in range(n):
        t = i / 25.0
        frame = np.stack(
            [
                127 + 100 * np.sin(x / 37 + t),
                127 + 100 * np.cos(y / 23 - 0.7 * t),
                127 + 100 * np.sin((x + y) / 51 + 1.3 * t),
            ],
            -1,
        )
        vw.write(np.clip(frame, 0, 255).astype(np.uint8))
    vw.release()


def main() -> None:
    """Entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--frames", default="50,200,800", help="video lengths to try")
    ap.add_argument("--size", default="480,640", help="frame size H,W")
    ap.add_argument("--camera-frames", default=None, help="default: all frames")
    a = ap.parse_args()
    h, w = (int(v) for v in a.size.split(","))
    print(f"checkpoint {a.ckpt}, frames {h}x{w}, decoded frame {h * w * 3 / 2**20:.2f} MiB")
    print(f"{'frames':>7} {'peak RSS MiB':>13} {'whole video MiB':>16} {'seconds':>8}")
    for n in (int(v) for v in a.frames.split(",")):
        tmp = Path(tempfile.mkdtemp(prefix="seqmem-"))
        try:
            video = tmp / "long.mp4"
            write_video(video, n, h, w)
            cmd = [sys.executable, "-c", RUN, "predict", str(video), "--shared-camera"]
            cmd += ["--ckpt", a.ckpt, "--out", str(tmp / "out"), "--no-ply", "--no-progress"]
            if a.camera_frames:
                cmd += ["--camera-frames", a.camera_frames]
            t0 = time.perf_counter()
            r = subprocess.run(cmd, capture_output=True, text=True)
            dt = time.perf_counter() - t0
            line = [x for x in r.stdout.splitlines() if x.startswith("MAXRSS_KB")]
            if r.returncode != 0 or not line:
                sys.exit(f"run failed ({r.returncode}): {r.stderr[-2000:]}")
            rss = int(line[0].split()[1]) / 1024
            print(f"{n:>7} {rss:>13.0f} {n * h * w * 3 / 2**20:>16.0f} {dt:>8.1f}")
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
