"""The laptop learning config: configs/tiny.py trained for ~30 minutes on 2 CPU cores.

python train.py --config=configs/small.py --workdir=/tmp/small

The same ~1M-parameter network, kinds of scene (balls, oblique views) and grid camera head
as configs/tiny.py, with a schedule 6x as long: the tiny run's held-out camera error is still
falling at 2000 and 4000 steps (docs/camera_learning.md §13-14). What it reaches against the
goal (camera ARel at most 0.6x the best constant camera, delta1 >= 0.6, SI_log <= 20) is in
docs/camera_learning.md §14 and §19.
"""

from pathlib import Path

import ml_collections

from unidepth_jax.config import load_experiment


def get_config() -> ml_collections.ConfigDict:
    """configs/tiny.py with 12000 steps on 10000 cached scenes (21-23 min alone on 2 cores)."""
    config = load_experiment(Path(__file__).with_name("tiny.py"))
    config.total_steps = 12000
    config.eval_every = 3000
    config.checkpoint_every = 1000
    # 5000 scenes of each kind, each rendered once and kept in memory (~1 GB): rendering was
    # ~40 % of the CPU time of a step, and 12000 on-the-fly steps took 28 min; drawn ~5 times
    # each, the scenes teach as much as 40000 fresh ones (docs/camera_learning.md §19).
    for entry in (*config.data.datasets, *config.data.eval_datasets):
        entry["cache"] = True
    for entry in config.data.datasets:
        entry["num_samples"] = 5000
    return config
