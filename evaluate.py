"""Evaluate a checkpoint with the paper's metrics (docs/official_behaviour.md §7).

    python evaluate.py --ckpt=/tmp/tiny                               # the run's held-out scenes
    python evaluate.py --config=configs/tiny.py --ckpt=DIR --camera=gt --dataset=synthetic_indoor
    python evaluate.py --ckpt=DIR --dataset=folder:/data/my_set       # generic folder format

--ckpt is a training workdir, a converted Orbax checkpoint or an official folder. Datasets are
the config's `data.eval_datasets` (NYUv2 / KITTI entries included, see unidepth_jax/data), or
`folder:PATH`; without --config, a training workdir's own held-out datasets (its config.json),
else the default synthetic scenes. Writes OUT/metrics.json (per dataset and per image) and
OUT/<dataset>_NNN.png.
"""

import sys
from pathlib import Path

from absl import app, flags
from absl import logging as absl_logging
from ml_collections import config_flags

from unidepth_jax import compilation, evaluation
from unidepth_jax.config import ConfigError
from unidepth_jax.data import pipeline
from unidepth_jax.data.config import dataset_entry, default_data_config
from unidepth_jax.inference import UniDepthV1

_CONFIG = config_flags.DEFINE_config_file("config", None, "Experiment config (for datasets).")
_CKPT = flags.DEFINE_string("ckpt", None, "Checkpoint folder or training workdir.")
_CAMERA = flags.DEFINE_enum(
    "camera",
    "predicted",
    ["predicted", "gt"],
    "Predicted camera (universal setting) or prompt with the GT K.",
)
_DATASETS = flags.DEFINE_multi_string("dataset", [], "Dataset names, or folder:PATH.")
_OUT = flags.DEFINE_string("out", None, "Output folder (default: CKPT/eval_<camera>).")
_LIMIT = flags.DEFINE_integer("num_images", None, "Images per dataset (default: all).")
_BATCH = flags.DEFINE_integer("batch_size", 1, "Images per forward (equal sizes only).")
_POINTS = flags.DEFINE_bool("points", True, "Compute the point-cloud metrics (F_A, CD).")
_DIODE = flags.DEFINE_multi_string(
    "diode_refine",
    [],
    "Datasets whose GT boundaries get the DIODE refinement mask (paper supp. Alg. 1).",
)
_SAVE = flags.DEFINE_integer("save_images", 4, "Panels (RGB|GT|pred|error) per dataset.")
_RAW = flags.DEFINE_bool("raw_params", False, "Training workdirs: raw params instead of EMA.")
_CACHE = flags.DEFINE_string(
    "compile_cache",
    None,
    "Persistent XLA compilation cache directory, or 'off' (default: $UNIDEPTH_JAX_CACHE or "
    "~/.cache/unidepth_jax/xla).",
)
flags.mark_flags_as_required(["ckpt"])


def main(argv: list[str]) -> None:
    """Entry point."""
    del argv
    absl_logging.set_verbosity(absl_logging.WARNING)
    compilation.enable_cache(_CACHE.value)
    if _CONFIG.value is not None:
        data_cfg = _CONFIG.value.data
    else:
        try:
            data_cfg = evaluation.run_data_config(_CKPT.value)
        except ConfigError as e:
            sys.exit(f"FATAL {e}")
        if data_cfg is not None:
            print(f"held-out datasets: the training run's {Path(_CKPT.value) / 'config.json'}")
        else:
            data_cfg = default_data_config()
    entries = {e["name"]: e for e in data_cfg.eval_datasets}
    chosen = {}
    for spec in _DATASETS.value or list(entries):
        if spec.startswith("folder:"):
            path = spec.split(":", 1)[1]
            entry = dataset_entry("folder", path=path, name=Path(path).name)
        elif spec in entries:
            entry = entries[spec]
        else:
            raise app.UsageError(
                f"unknown dataset {spec!r}; known: {sorted(entries)} or folder:PATH"
            )
        chosen[entry["name"]] = pipeline.build_source(entry, data_cfg.seed)
    model = UniDepthV1.from_pretrained(_CKPT.value, ema=not _RAW.value)
    out = Path(_OUT.value or Path(_CKPT.value) / f"eval_{_CAMERA.value}")
    report = evaluation.run(
        model,
        chosen,
        out,
        camera=_CAMERA.value,
        limit=_LIMIT.value,
        batch_size=_BATCH.value,
        points=_POINTS.value,
        diode_refine=_DIODE.value,
        save_images=_SAVE.value,
        checkpoint=str(_CKPT.value),
    )
    print(
        f"\ncamera: {_CAMERA.value}   checkpoint: {_CKPT.value}   "
        f"network input: {tuple(model.config.image_shape)}"
    )
    print(evaluation.format_table(report["datasets"]))
    print(f"\nwrote {out / 'metrics.json'} and panels {out}/<dataset>_NNN.png")


if __name__ == "__main__":
    app.run(main)
