"""Images/s and compile count of `predict` on a folder of mixed-size images, on this CPU.

    python benchmarks/predict_cpu.py                     # vit_s, 8 images of 7 sizes, batch 4
    python benchmarks/predict_cpu.py --config vit_s --images 12 --batch 2 --exact

Weights are random (throughput does not depend on them); params come from
`keymap.param_shapes` as in `benchmarks/infer_cpu.py`. The folder is predicted twice in one
process: the cold run includes the compile(s), the warm run shows steady-state throughput.
Both runs write every output (PNG, NPY, colourised PNG, PLY, JSON), as the CLI does.
`--exact` adds a run of `infer` at each image's own size (one compile per distinct size).
A last `device` row times the jitted function alone on one batch at the network shape.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SIZES = [(480, 640), (720, 1280), (640, 480), (768, 1024), (375, 1242), (600, 600), (1080, 1920)]


def make_model(config: str):
    """A `UniDepthV1` for `configs/<config>.py` with random weights."""
    from _common import random_params

    from unidepth_jax.config import ModelConfig, load_experiment
    from unidepth_jax.inference import UniDepthV1

    cfg = ModelConfig.from_dict(load_experiment(ROOT / "configs" / f"{config}.py").model)
    return UniDepthV1(cfg, random_params(cfg))


def make_folder(root: Path, n: int) -> list[tuple[int, int]]:
    """`n` JPEGs cycling through SIZES, with some texture; returns their sizes."""
    rng = np.random.default_rng(0)
    sizes = [SIZES[i % len(SIZES)] for i in range(n)]
    for i, (h, w) in enumerate(sizes):
        small = rng.integers(0, 255, (h // 16 + 1, w // 16 + 1, 3), dtype=np.uint8)
        img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(root / f"img{i:03d}_{h}x{w}.jpg"), img)
    return sizes


def stage_means(out: Path) -> dict[str, float]:
    """Mean per-image seconds of each stage (read, compute, postprocess, write) of a run."""
    stages: dict[str, list[float]] = {}
    for f in out.glob("*.json"):
        for k, v in json.loads(f.read_text()).get("timing_s", {}).items():
            stages.setdefault(k, []).append(v)
    return {k: round(float(np.mean(v)), 3) for k, v in stages.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--config", default="vit_s")
    p.add_argument("--images", type=int, default=8)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--exact", action="store_true", help="also time --exact (slow: compiles)")
    a = p.parse_args()

    import jax

    from unidepth_jax.predict import predict_files

    model = make_model(a.config)
    rows = []
    with tempfile.TemporaryDirectory(prefix="predict_bench_") as tmp:
        tmp = Path(tmp)
        (tmp / "in").mkdir()
        sizes = make_folder(tmp / "in", a.images)
        runs = [("cold", False), ("warm", False)] + ([("exact", True)] if a.exact else [])
        for name, exact in runs:
            s = predict_files([tmp / "in"], model, tmp / name, batch_size=a.batch,
                              exact=exact, progress=False)  # fmt: skip
            rows.append(
                dict(
                    run=name,
                    config=a.config,
                    images=s.written,
                    distinct_sizes=len(set(sizes)),
                    batch=a.batch,
                    seconds=round(s.seconds, 2),
                    images_per_s=round(s.images_per_s, 3),
                    compiles=s.compiles,
                    compile_s=round(s.compile_s, 1),
                    device_shapes=s.device_shapes,
                    mean_stage_s=stage_means(tmp / name),
                    device=str(jax.devices()[0]),
                    cpus=os.cpu_count(),
                )
            )
            print(json.dumps(rows[-1]), flush=True)
    # The device alone on one batch, same process and moment: what predict adds on top.
    import jax.numpy as jnp

    from unidepth_jax.inference import build_infer_fn

    fn = build_infer_fn(model.config)
    x = jnp.asarray(np.random.default_rng(0).random((a.batch, *model.config.image_shape, 3),
                                                    np.float32))  # fmt: skip
    jax.block_until_ready(fn(model.params, x, None))
    t0 = time.perf_counter()
    for _ in range(2):
        jax.block_until_ready(fn(model.params, x, None))
    per_image = (time.perf_counter() - t0) / (2 * a.batch)
    rows.append(dict(run="device", images=2 * a.batch, distinct_sizes=1, compiles=0,
                     seconds=round(per_image * 2 * a.batch, 2),
                     images_per_s=round(1 / per_image, 3)))  # fmt: skip
    print(json.dumps(rows[-1]), flush=True)
    print(f"\n{'run':6s} {'images':>6s} {'sizes':>5s} {'compiles':>8s} {'s':>8s} {'images/s':>9s}")
    for r in rows:
        print(
            f"{r['run']:6s} {r['images']:>6d} {r['distinct_sizes']:>5d} {r['compiles']:>8d} "
            f"{r['seconds']:>8.2f} {r['images_per_s']:>9.3f}"
        )


if __name__ == "__main__":
    main()
