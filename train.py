"""Train UniDepth V1.

    python train.py --config=configs/tiny.py --workdir=/tmp/tiny     # CPU, synthetic scenes
    python train.py --config=configs/vit_l.py --workdir=gs://bucket/run \
        --config.distributed.enabled=True     # on each host (TPU pod, Slurm, ...); README

Restarting with the same --workdir resumes from its latest checkpoint. Any config field can be
overridden on the command line, e.g. --config.total_steps=100 --config.loss.invariance_weight=0.
"""

import logging

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from unidepth_jax.train.trainer import train_and_evaluate

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config file.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Where checkpoints and metrics go.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv: list[str]) -> None:
    """Entry point."""
    del argv
    # Orbax logs every save at INFO through absl; keep the console for the progress bar.
    absl_logging.set_verbosity(absl_logging.WARNING)
    logging.getLogger("unidepth_jax").setLevel(logging.INFO)
    train_and_evaluate(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main)
