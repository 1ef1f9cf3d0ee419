"""The laptop learning config: configs/tiny.py trained for ~30 minutes on 2 CPU cores.

python train.py --config=configs/small.py --workdir=/tmp/small

The same ~1M-parameter network, scenes (balls, oblique views) and grid camera head as
configs/tiny.py, with a schedule 4.5x as long: the tiny run's held-out camera error is still
falling at 2000 and 4000 steps (docs/camera_learning.md §13-14). What it reaches against the
goal (camera ARel at most 0.6x the best constant camera, delta1 >= 0.6, SI_log <= 20) is in
docs/camera_learning.md §14.
"""

from pathlib import Path

import ml_collections

from unidepth_jax.config import load_experiment


def get_config() -> ml_collections.ConfigDict:
    """configs/tiny.py with 9000 steps (27.4 min alone on 2 Zen 3 cores, compile included)."""
    config = load_experiment(Path(__file__).with_name("tiny.py"))
    config.total_steps = 9000
    config.eval_every = 1500
    config.checkpoint_every = 500
    return config
