"""Fine-tune any checkpoint on your own folder of RGB + depth + K (README: "Fine-tune on
your own data").

python train.py --config=configs/finetune.py:data=/data/my_set,init=ckpt/vitl14 --workdir=runs/ft
python train.py --config=configs/finetune.py:data=/data/my_set,base=tiny --config.init=runs/tiny \
    --workdir=runs/ft --config.total_steps=200

The text after the colon is comma-separated key=value pairs:

  data=PATH         the folder (unidepth_jax/data/readers.py format: rgb/, depth/, intrinsics)
  init=CKPT         the checkpoint to start from: a converted release, an official folder or
                    a training workdir; the model architecture is read from it
  base=NAME         instead of init=: configs/NAME.py gives the architecture, and the
                    checkpoint comes with --config.init= (which must match it)
  holdout=0.1       fraction of the folder's images held out for evaluation
  depth_scale=1000  depth PNG value per metre (1000: millimetres; .npy depth is metres)

Training reads the rest of the folder; held-out SI_log, delta1, ARel and the camera error
are logged at step 0 (the "before"), every `eval_every` steps and at the end. The schedule is
short (1000 steps) at a tenth of the learning rates the checkpoint was trained with: those in
a training workdir's config, else the official ones (so 1e-5 decoder, 1e-6 encoder for the
released models); flat for 10 % of the steps, then cosine to 1/10. The rest is the official
recipe (losses, AdamW, clipping, augmentation) at the model's own network shape (one shape,
one compile).
"""

from __future__ import annotations

import json
from pathlib import Path

import ml_collections

from unidepth_jax.data.config import dataset_entry
from unidepth_jax.train.recipe import official_recipe

_KEYS = {"data", "init", "base", "holdout", "depth_scale"}


def _parse(arg: str | None) -> dict[str, str]:
    out = {}
    for part in filter(None, (arg or "").split(",")):
        key, sep, value = part.partition("=")
        if not sep or key not in _KEYS:
            raise ValueError(
                f"configs/finetune.py: bad argument {part!r}; expected key=value with keys "
                f"{sorted(_KEYS)}, e.g. --config=configs/finetune.py:data=/data/x,init=ckpt/y"
            )
        out[key] = value
    return out


def model_of(init: str) -> dict:
    """The model config stored with a checkpoint (converted, official folder or workdir)."""
    from unidepth_jax import checkpoints
    from unidepth_jax.config import load_config

    path = Path(init)
    kind = checkpoints.checkpoint_kind(path) if path.is_dir() else "file"
    if kind == "converted":
        return dict(checkpoints.read_meta(path)["model"])
    if kind == "workdir":
        return dict(json.loads((path / "config.json").read_text())["model"])
    if kind == "official":
        return load_config(path / "config.json").to_dict()
    raise ValueError(
        f"configs/finetune.py: init={init} is not a checkpoint folder whose architecture can be "
        "read (converted, official or training workdir); for a single weights file give "
        "base=<configs name> and --config.init=FILE"
    )


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    """The fine-tuning experiment for `arg` (see the module docstring)."""
    a = _parse(arg)
    data = a.get("data")
    if not data:
        raise ValueError(
            "configs/finetune.py needs the folder: --config=configs/finetune.py:data=PATH,init=CKPT"
        )
    lr = (1e-4, 1e-5)  # the official training rates (the released checkpoints')
    if "init" in a:
        model = model_of(a["init"])
        trained = Path(a["init"]) / "config.json"
        if (Path(a["init"]) / "checkpoints").is_dir():  # a training workdir: its own rates
            o = json.loads(trained.read_text())["optimizer"]
            lr = (float(o["lr"]), float(o["lr_encoder"]))
    else:
        from unidepth_jax.config import load_experiment

        model = dict(load_experiment(a.get("base", "tiny")).model)
    config = official_recipe()
    config.seed = 0
    config.init = a.get("init", "")
    # remat as a field, so --config.model.remat=... (the memory preflight's first knob) works.
    config.model = dict(model, remat=model.get("remat", "none"))

    holdout = float(a.get("holdout", 0.1))
    scale = float(a.get("depth_scale", 1000.0))
    common = dict(path=data, holdout=holdout, depth_scale=scale)
    config.data.datasets = [dataset_entry("folder", name="train", part="train", **common)]
    config.data.eval_datasets = [dataset_entry("folder", name="heldout", part="heldout", **common)]
    config.data.seed = 0
    config.data.global_batch_size = 4  # samples; x2 views = 8 images, the official batch
    # Train at the network shape the model infers at: one shape, one compile.
    config.data.shape.mode = "fixed"
    config.data.shape.fixed_shapes = (tuple(model.get("image_shape", (462, 616))),)

    config.total_steps = 1000
    config.optimizer.lr = float(f"{lr[0] / 10:.6g}")
    config.optimizer.lr_encoder = float(f"{lr[1] / 10:.6g}")
    config.optimizer.schedule = "paper"  # flat, then cosine to lr / 10
    config.optimizer.warmup_fraction = 0.1
    config.grad_accum_steps = 1
    # EMA as officially (equal to the weights for 7500 updates: all of a short run).
    config.log_every = 10
    config.eval_every = 250
    config.eval_images = 1_000_000  # all held-out images
    config.eval_batch_size = 1
    config.checkpoint_every = 250
    return config
