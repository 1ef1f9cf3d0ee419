"""configs/finetune.py: fine-tuning a checkpoint on an on-disk folder lowers the held-out loss."""

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import fixture_path

from unidepth_jax.data import pipeline
from unidepth_jax.data.config import dataset_entry
from unidepth_jax.data.readers import DataError
from unidepth_jax.data.synthetic import SyntheticScenes

ROOT = Path(__file__).resolve().parent.parent
N_IMAGES = 16
STEPS = 60


def write_folder(root: Path, n: int = N_IMAGES, size=(60, 80)) -> Path:
    """Synthetic rooms in the folder format: rgb/*.png, depth/*.png (mm), intrinsics/*.txt."""
    src = SyntheticScenes("indoor", "train", n, seed=7, image_size=size)
    for i in range(n):
        x = src[i]
        name = f"room_{i:03d}"
        for sub in ("rgb", "depth", "intrinsics"):
            (root / sub).mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(root / "rgb" / f"{name}.png"), x["rgb"][..., ::-1])
        mm = np.clip(np.rint(x["depth"] * 1000), 0, 65535).astype(np.uint16)
        assert cv2.imwrite(str(root / "depth" / f"{name}.png"), mm)
        np.savetxt(root / "intrinsics" / f"{name}.txt", x["K"])
    return root


def test_holdout_split_is_disjoint_fixed_and_complete(tmp_path):
    root = write_folder(tmp_path / "set", n=10, size=(24, 32))
    entry = dict(path=str(root), holdout=0.3)
    train = pipeline.build_source(dataset_entry("folder", part="train", **entry))
    held = pipeline.build_source(dataset_entry("folder", part="heldout", **entry))
    everything = pipeline.build_source(dataset_entry("folder", **entry))
    assert len(held) == 3 and len(train) == 7 and len(everything) == 10
    assert not set(train.names) & set(held.names)
    assert sorted(train.names + held.names) == everything.names
    assert held[0]["path"].endswith(f"{held.names[0]}.png")
    # The pick depends on the names only, not on their order.
    names = everything.names
    picked = {names[i] for i in pipeline.holdout_indices(names, 0.3)}
    assert {names[::-1][i] for i in pipeline.holdout_indices(names[::-1], 0.3)} == picked
    with pytest.raises(ValueError, match="needs holdout > 0"):
        pipeline.build_source(dataset_entry("folder", path=str(root), part="heldout"))
    with pytest.raises(DataError, match="at least 2 images"):
        pipeline.holdout_indices(["only"], 0.5)


def test_config_arguments_and_errors():
    from ml_collections import config_flags  # noqa: F401  (the loader train.py uses)

    sys.path.insert(0, str(ROOT / "configs"))
    try:
        import finetune
    finally:
        sys.path.pop(0)
    c = finetune.get_config(f"data=/x,init={fixture_path('tiny_a')},holdout=0.25")
    assert c.init == str(fixture_path("tiny_a"))
    assert tuple(c.model["image_shape"]) == (56, 70) and c.model["encoder"]["embed_dim"] == 64
    assert c.data.datasets[0]["part"] == "train" and c.data.eval_datasets[0]["holdout"] == 0.25
    assert c.data.shape.fixed_shapes == ((56, 70),)
    assert c.optimizer.lr == 1e-5 and c.optimizer.lr_encoder == 1e-6
    with pytest.raises(ValueError, match="needs the folder"):
        finetune.get_config("init=x")
    with pytest.raises(ValueError, match="bad argument 'dat=/x'"):
        finetune.get_config("dat=/x")


def test_finetune_lowers_held_out_loss(tmp_path):
    """The README command on a 16-image folder, 4 held out: held-out SI_log (the depth loss),
    delta1 and the camera error all improve in 60 steps.

    The repository's tiny checkpoint (tests/fixtures/tiny_a) has random weights, so the run
    uses the tiny config's from-scratch learning rates instead of the fine-tuning ones.
    """
    data = write_folder(tmp_path / "my_set")
    workdir = tmp_path / "ft"
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    cmd = [
        sys.executable,
        str(ROOT / "train.py"),
        f"--config={ROOT / 'configs' / 'finetune.py'}:data={data},init={fixture_path('tiny_a')}"
        ",holdout=0.25",
        f"--workdir={workdir}",
        f"--config.total_steps={STEPS}",
        f"--config.eval_every={STEPS}",
        "--config.checkpoint_every=1000",
        "--config.optimizer.lr=1e-3",
        "--config.optimizer.lr_encoder=1e-4",
        "--config.compute_dtype=float32",
        "--compile_cache=off",
    ]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    evals = {row["step"]: row for row in rows if row.get("split") == "eval"}
    before, after = evals[0], evals[STEPS]
    keys = ("heldout/silog", "heldout/d1", "heldout/arel", "heldout/ARel_C")
    print("\nheld-out before/after:", {k: (round(before[k], 4), round(after[k], 4)) for k in keys})
    assert after["heldout/silog"] < before["heldout/silog"]
    assert after["heldout/d1"] > before["heldout/d1"]
    assert after["heldout/ARel_C"] < before["heldout/ARel_C"]
    # What was trained: the training part of the folder, from the given checkpoint.
    config = json.loads((workdir / "config.json").read_text())
    assert config["init"] == str(fixture_path("tiny_a"))
    assert config["data"]["datasets"][0]["path"] == str(data)
