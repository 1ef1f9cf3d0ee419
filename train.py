"""Train UniDepth V1.

    python train.py --config=configs/tiny.py --workdir=/tmp/tiny     # CPU, synthetic scenes
    python train.py --config=configs/vit_l.py --workdir=gs://bucket/run \
        --config.init=dinov2_vitl14_pretrain.pth \
        --config.distributed.enabled=True     # on each host (TPU pod, Slurm, ...); README

Restarting with the same --workdir resumes from its latest checkpoint. Any config field can be
overridden on the command line, e.g. --config.total_steps=100 --config.loss.invariance_weight=0.
"""

import logging
import sys

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from unidepth_jax import compilation
from unidepth_jax.config import validate_experiment
from unidepth_jax.train.memory import MemoryBudgetError
from unidepth_jax.train.trainer import require_init, train_and_evaluate

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config file.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Where checkpoints and metrics go.")
_CACHE = flags.DEFINE_string(
    "compile_cache",
    None,
    "Persistent XLA compilation cache directory, or 'off' (default: $UNIDEPTH_JAX_CACHE or "
    "~/.cache/unidepth_jax/xla).",
)
flags.mark_flags_as_required(["config", "workdir"])


def parse_flags(argv: list[str]) -> list[str]:
    """absl's flag parsing, with a one-line error for an unknown --config.<field> too."""
    try:
        return flags.FLAGS(argv)
    except flags.Error as e:
        sys.exit(f"FATAL Flags parsing error: {e}\nPass --helpshort to see help on flags.")
    except (AttributeError, KeyError) as e:  # ml_collections: the override names no field
        msg = e
        while isinstance(msg, BaseException) and msg.args:  # KeyError wrapped in AttributeError
            msg = msg.args[0]
        msg = " ".join(str(msg).split())
        sys.exit(
            f"FATAL Flags parsing error: no such config field {msg} (in a --config.x override)"
        )


def main(argv: list[str]) -> None:
    """Entry point."""
    del argv
    try:
        validate_experiment(_CONFIG.value)
    except ValueError as e:
        sys.exit(f"FATAL bad config: {e}")
    try:  # before anything heavy is built: which weights to start from
        require_init(_CONFIG.value)
    except ValueError as e:
        sys.exit(f"FATAL {e}")
    # Orbax logs every save at INFO through absl; keep the console for the progress bar.
    absl_logging.set_verbosity(absl_logging.WARNING)
    compilation.enable_cache(_CACHE.value)
    logging.getLogger("unidepth_jax").setLevel(logging.INFO)
    try:
        train_and_evaluate(_CONFIG.value, _WORKDIR.value)
    except MemoryBudgetError as e:  # the numbers and the knobs, not XLA's traceback
        sys.exit(f"FATAL {e}")


if __name__ == "__main__":
    app.run(main, flags_parser=parse_flags)
