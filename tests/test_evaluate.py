"""evaluate.py end to end on a checkpoint written by the training code."""

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import jax
import pytest
from test_train import tiny_config

from unidepth_jax.config import ConfigError
from unidepth_jax.data import pipeline
from unidepth_jax.inference import UniDepthV1
from unidepth_jax.train import checkpoint as ckpt
from unidepth_jax.train import optim, trainer
from unidepth_jax.train.step import init_state

ROOT = Path(__file__).parent.parent


def test_evaluate_cli_on_training_checkpoint(tmp_path, tiny_a):
    cfg, params = tiny_a
    c = tiny_config()
    workdir = tmp_path / "run"
    workdir.mkdir()
    ckpt.write_config(workdir, c)
    tx = optim.make_optimizer(c.optimizer, params, c.total_steps)
    mgr = ckpt.make_manager(workdir, keep=1, async_save=False)
    ckpt.save(mgr, 7, init_state(params, tx, jax.random.PRNGKey(0)), None, force=True)
    mgr.close()
    # from_pretrained(WORKDIR) restores the training checkpoint's (EMA) params.
    model = UniDepthV1.from_pretrained(workdir)
    assert model.config == cfg
    out = tmp_path / "eval"
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "evaluate.py"),
            f"--config={ROOT / 'configs/tiny.py'}",
            f"--ckpt={workdir}",
            f"--out={out}",
            "--num_images=3",
            "--batch_size=3",
            "--save_images=2",
            "--dataset=synthetic_indoor",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    table_row = next(line for line in r.stdout.splitlines() if line.startswith("synthetic_"))
    assert "F_A" in r.stdout and table_row.split()[0] == "synthetic_indoor"  # full name
    report = json.loads((out / "metrics.json").read_text())
    agg = report["datasets"]["synthetic_indoor"]
    assert agg["num_images"] == 3 and len(report["per_image"]["synthetic_indoor"]) == 3
    for k in ("d1", "arel", "silog", "F1", "chamfer", "ARel_C", "d05"):
        assert k in agg and agg[k] == agg[k], k  # present and not NaN
    assert 0.0 <= agg["d1"] <= 1.0 and agg["arel"] > 0
    # The constant-camera yardstick: the best one camera for these 3 images, so no better
    # than any per-image prediction could be, and > 0 (their focal lengths differ).
    assert 0.0 < agg["ARel_C_const"] < 1.0
    head = next(line for line in r.stdout.splitlines() if line.startswith("dataset"))
    col = head.split().index("ARel_C0")  # the column is printed, with this value
    assert float(table_row.split()[col]) == pytest.approx(agg["ARel_C_const"], abs=1e-4)
    pngs = sorted(out.glob("synthetic_indoor_0*.png"))
    assert [p.name for p in pngs] == ["synthetic_indoor_000.png", "synthetic_indoor_001.png"]
    img = cv2.imread(str(pngs[0]))
    assert img.shape[0] >= 240 and img.shape[1] > 4 * img.shape[0]  # RGB | GT | pred | error
    rows = cv2.imread(str(out / "synthetic_indoor_rows.png"))  # the two panels stacked
    assert rows.shape == (2 * img.shape[0], img.shape[1], 3)
    # The trainer's held-out evaluation is the same loop: the same numbers as evaluate.py.
    sources = pipeline.make_eval_sources(c.data)
    ev = trainer.evaluate(params, {"synthetic_indoor": sources["synthetic_indoor"]}, cfg, 3, 3)
    for k in ("d1", "arel", "silog", "ARel_C", "ARel_C_const"):
        assert ev[f"synthetic_indoor/{k}"] == pytest.approx(agg[k], rel=1e-5), k


def test_evaluate_defaults_to_the_training_runs_held_out_scenes(tmp_path):
    """Without --config, a workdir is scored on the held-out sets its trainer reported."""
    from unidepth_jax import evaluation

    c = tiny_config()
    c.data.eval_datasets[0]["name"] = "my_heldout"
    c.data.eval_datasets[0]["spheres"] = 3
    workdir = tmp_path / "run"
    (workdir / ckpt.CKPT_DIR).mkdir(parents=True)
    ckpt.write_config(workdir, c)
    data = evaluation.run_data_config(workdir)
    entries = {e["name"]: e for e in data.eval_datasets}
    assert "my_heldout" in entries and entries["my_heldout"]["spheres"] == 3
    # The JSON round trip keeps what build_source needs (lists where the config had tuples).
    source = pipeline.build_source(entries["my_heldout"], data.seed)
    want = pipeline.build_source(c.data.eval_datasets[0], c.data.seed)
    assert len(source) == len(want)
    assert (source[0]["rgb"] == want[0]["rgb"]).all()
    # Not a training workdir (an official/converted folder's config.json, or none): defaults.
    (tmp_path / "official").mkdir()
    (tmp_path / "official" / "config.json").write_text('{"model": {}}')
    assert evaluation.run_data_config(tmp_path / "official") is None
    assert evaluation.run_data_config(tmp_path / "missing") is None
    # A training run whose config.json is unreadable is an error, not the default scenes.
    (workdir / "config.json").write_text('{"data": {"eval_datasets": [')
    with pytest.raises(ConfigError, match="cannot read the training run's .*--config="):
        evaluation.run_data_config(workdir)
