"""Load anything: converted folders, official folders, hf://, training workdirs; save ours.

Converted checkpoint layout (`save` writes it, `load` reads it; format version 1):

    OUT/unidepth.json   {"format": "unidepth-jax", "version": 1, "model": ModelConfig.to_dict(),
                         "source": "<what it was converted from>", "dtype": "<params dtype>"}
    OUT/params/         Orbax (StandardCheckpointHandler) checkpoint of the Flax params tree
                        {"pixel_encoder": ..., "pixel_decoder": ...}
    OUT/extras/official_unused.safetensors
                        optional: the official tensors V1 never reads (`UNUSED_OFFICIAL_KEYS`),
                        official names and layout, so exporting back to torch is complete.

`dtype` is the dtype of every params leaf ("mixed" if they differ). The folder is written as
`OUT.tmp-*` beside OUT and renamed at the end, so OUT exists only when complete; a folder
without `unidepth.json` is treated as incomplete. `save` is single-process (training
checkpoints with multi-host arrays go through an Orbax CheckpointManager instead).

A training workdir (written by `unidepth_jax.train.checkpoint`, which takes its layout from
here) is WORKDIR/config.json + WORKDIR/checkpoints/<step>/state/, the Orbax PyTree of the
TrainState; `load_workdir` restores only its `ema_params` (or `params`) subtree.

Files are read by `unidepth_jax.formats`, state dicts mapped by `unidepth_jax.keymap`.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import traverse_util

from unidepth_jax import formats, keymap
from unidepth_jax.config import ModelConfig, load_config
from unidepth_jax.formats import CheckpointError

FORMAT = "unidepth-jax"
VERSION = 1
META_FILE = "unidepth.json"
PARAMS_DIR = "params"
EXTRAS_DIR = "extras"
EXTRAS_FILE = "official_unused.safetensors"
CKPT_DIR = "checkpoints"  # a workdir's Orbax CheckpointManager folder
STATE_ITEM = "state"  # the TrainState item of each step

# A sharding spec: one Sharding for every leaf, a nested dict of Shardings shaped like the
# params, or a callable (flax path, shape) -> Sharding.
ShardingSpec = Any


# --------------------------------------------------------------------------------------------
# Official folders


def load_official(
    path: str | Path, dtype: Any = np.float32, progress: bool = False
) -> tuple[ModelConfig, dict, dict]:
    """Official folder (config.json + model.safetensors | pytorch_model.bin) -> (cfg, params,
    unused tensors), all numpy on the host."""
    path = Path(path)
    cfg = load_config(path / "config.json")
    sd = formats.read_state_dict(formats.official_weights(path))
    return (cfg, *keymap.state_dict_to_params(sd, cfg, dtype=dtype, progress=progress))


# --------------------------------------------------------------------------------------------
# Our converted (Orbax) folders


def dtype_name(params: Any) -> str:
    """The dtype name of every params leaf, or "mixed"."""
    names = {np.dtype(x.dtype).name for x in jax.tree_util.tree_leaves(params)}
    return names.pop() if len(names) == 1 else "mixed"


def save(
    path: str | Path,
    cfg: ModelConfig,
    params: Any,
    extras: Mapping[str, Any] | None = None,
    source: str = "",
    overwrite: bool = False,
) -> Path:
    """Write a converted checkpoint folder (layout in the module docstring), atomically."""
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if path.exists() and not path.is_dir():
        raise CheckpointError(f"{path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise CheckpointError(f"{path} already exists and is not empty (pass overwrite=True)")
    keymap.check_params(cfg, params)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        tmp.mkdir()
        # At most 1 GB in flight: the default (96 GB) stages every array before writing.
        ckptr = ocp.Checkpointer(ocp.StandardCheckpointHandler(save_concurrent_gb=1))
        ckptr.save(tmp / PARAMS_DIR, args=ocp.args.StandardSave(params))
        ckptr.close()
        if extras:
            (tmp / EXTRAS_DIR).mkdir()
            formats.write_safetensors(tmp / EXTRAS_DIR / EXTRAS_FILE, dict(extras))
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "model": cfg.to_dict(),
            "source": str(source),
            "dtype": dtype_name(params),
        }
        # Written last: its presence marks the folder complete.
        (tmp / META_FILE).write_text(json.dumps(meta, indent=1) + "\n")
        old = None
        if path.exists():
            old = path.with_name(f"{path.name}.old-{uuid.uuid4().hex[:8]}")
            path.rename(old)
        try:
            tmp.rename(path)
        except OSError:
            if old is not None:
                old.rename(path)  # put the previous checkpoint back
            raise
        if old is not None:
            shutil.rmtree(old)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return path


def read_meta(path: str | Path) -> dict[str, Any]:
    """The parsed `unidepth.json` of a converted folder (format and version checked)."""
    path = Path(path)
    f = path / META_FILE
    if not f.is_file():
        raise CheckpointError(
            f"{path} has no {META_FILE}: not a converted checkpoint, or incomplete"
        )
    try:
        meta = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"cannot parse {f}: {e}") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{f}: expected a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{f}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise CheckpointError(
            f"{f}: format version {meta.get('version')!r}; this unidepth_jax reads version "
            f"{VERSION} (upgrade unidepth_jax)"
        )
    return meta


def _sharding_fn(sharding: ShardingSpec) -> Callable[[tuple, tuple], Any]:
    """Normalise a sharding spec to a (flax path, shape) -> Sharding | None function."""
    if sharding is None:
        return lambda path, shape: None
    if isinstance(sharding, jax.sharding.Sharding):
        return lambda path, shape: sharding
    if callable(sharding):
        return sharding
    if isinstance(sharding, Mapping):
        flat = traverse_util.flatten_dict(dict(sharding))

        def lookup(path: tuple, shape: tuple) -> Any:
            if path not in flat:
                raise CheckpointError(f"sharding tree has no entry for param {'/'.join(path)}")
            return flat[path]

        return lookup
    raise TypeError(
        "sharding must be None, a jax Sharding, a dict of Shardings shaped like the params, or "
        f"a callable (path, shape) -> Sharding; got {type(sharding).__name__}"
    )


def _place(path: tuple, value: np.ndarray, sharding_fn: Callable) -> jax.Array:
    s = sharding_fn(path, tuple(value.shape))
    # Without a sharding: uncommitted on the default device, like jnp.asarray (jit then
    # shares executables with host-array params instead of compiling a committed variant).
    return jax.device_put(value) if s is None else jax.device_put(value, s)


def load_converted(
    path: str | Path,
    sharding: ShardingSpec = None,
    dtype: Any = None,
    to_host: bool = False,
) -> tuple[ModelConfig, dict, dict[str, np.ndarray]]:
    """A converted folder -> (cfg, params, unused official tensors).

    Params are restored straight onto `sharding` (see `ShardingSpec`); with None they are
    uncommitted arrays on the default device, with `to_host` numpy arrays. `dtype` casts
    floating params and extras on restore (None keeps the stored dtype).
    """
    path = Path(path)
    meta = read_meta(path)
    try:
        cfg = ModelConfig.from_dict(meta["model"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path / META_FILE}: unparseable model config: {e}") from None
    pdir = path.absolute() / PARAMS_DIR  # Orbax resolves relative paths inconsistently
    if not pdir.is_dir():
        raise CheckpointError(f"{path} has {META_FILE} but no {PARAMS_DIR}/ (incomplete copy?)")
    restored = _restore_params(
        pdir,
        (),
        cfg,
        f"{path}: {PARAMS_DIR}/ vs {META_FILE}",  # name the folder: its two halves disagree
        "convert the checkpoint again or restore a complete copy",
        sharding,
        dtype,
        to_host,
    )
    target = keymap.resolve_dtype(dtype)
    extras = {}
    ef = path / EXTRAS_DIR / EXTRAS_FILE
    if ef.is_file():
        extras = {k: keymap.cast(v[...], target) for k, v in formats.read_safetensors(ef).items()}
    return cfg, restored, extras


def _restore_params(
    directory: Path,
    prefix: tuple[str, ...],
    cfg: ModelConfig,
    where: str,
    fix: str,
    sharding: ShardingSpec,
    dtype: Any,
    to_host: bool,
) -> dict:
    """The params tree at `prefix` of the Orbax PyTree in `directory`; nothing else is read.

    Its paths and shapes are checked against `cfg` from the metadata before any array is
    read (a mismatch names `where`); a damaged file is a CheckpointError that suggests `fix`.
    """
    import orbax.checkpoint as ocp

    # The handler itself, not a Checkpointer: a Checkpointer also reads the step's
    # _CHECKPOINT_METADATA, which a CheckpointManager item folder (WORKDIR/checkpoints/<step>/
    # state/) does not have (it is one level up), and it warned on every workdir load.
    # PyTreeRestore takes per-leaf RestoreArgs: numpy targets without allocating them first.
    handler = ocp.PyTreeCheckpointHandler(restore_concurrent_gb=1)
    try:
        try:
            tree = handler.metadata(directory).tree
            for key in prefix:
                tree = tree[key]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise CheckpointError(
                f"{directory} is not a readable Orbax checkpoint"
                + (f" of a tree with {'/'.join(prefix)}" if prefix else "")
                + f": {type(e).__name__}: {_first_line(e)}"
            ) from e
        flat_meta = traverse_util.flatten_dict(tree)
        try:
            keymap.check_params(cfg, traverse_util.unflatten_dict(flat_meta))
        except keymap.CheckpointMismatchError as e:
            raise keymap.CheckpointMismatchError(f"{where}: {e}") from None

        target = keymap.resolve_dtype(dtype)
        fn = _sharding_fn(sharding)

        def args(path: tuple, m: Any) -> Any:
            want = keymap.cast_dtype(np.dtype(m.dtype), target)
            if sharding is None:
                return ocp.RestoreArgs(restore_type=np.ndarray, dtype=want)
            return ocp.ArrayRestoreArgs(sharding=fn(path, tuple(m.shape)), dtype=want)

        def nest(flat: dict) -> dict:
            out = traverse_util.unflatten_dict(flat)
            for key in reversed(prefix):
                out = {key: out}
            return out

        restore = ocp.args.PyTreeRestore(
            # With a prefix: a partial restore of only the leaves named in `item` (the rest
            # of a TrainState, e.g. the optimizer state, is never read).
            item=nest(flat_meta) if prefix else None,
            restore_args=nest({p: args(p, m) for p, m in flat_meta.items()}),
            partial_restore=bool(prefix),
        )
        try:
            restored = handler.restore(directory, args=restore)
        except (OSError, ValueError) as e:  # tensorstore reports damaged files as ValueError
            raise CheckpointError(
                f"{directory}: damaged Orbax checkpoint (a file is missing, truncated or "
                f"corrupted): {_first_line(e)}; {fix}"
            ) from e
    finally:
        handler.close()
    for key in prefix:
        restored = restored[key]
    if sharding is None and not to_host:
        flat = traverse_util.flatten_dict(restored)
        del restored
        for p in list(flat):  # one leaf at a time: at most one leaf is held twice
            flat[p] = _place(p, flat.pop(p), fn)
        restored = traverse_util.unflatten_dict(flat)
    return restored


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:500]


# --------------------------------------------------------------------------------------------
# Training workdirs


def complete_steps(workdir: str | Path) -> list[int]:
    """Steps with a complete checkpoint (Orbax renames a step dir to `<step>` when done)."""
    d = Path(workdir) / CKPT_DIR
    return sorted(int(x.name) for x in d.iterdir() if x.name.isdigit()) if d.is_dir() else []


def load_workdir(
    workdir: str | Path,
    ema: bool = True,
    step: int | None = None,
    sharding: ShardingSpec = None,
    dtype: Any = None,
    to_host: bool = False,
) -> tuple[dict, dict]:
    """(experiment config dict, params) of the latest (or `step`) checkpoint of a workdir.

    Restores only the `ema_params` (`ema=False`: `params`) subtree of the TrainState, not the
    optimizer state and the other copy. `sharding`, `dtype` and `to_host` as in
    `load_converted`; any mesh and number of hosts may have written it.
    """
    p = Path(workdir)
    config = json.loads((p / "config.json").read_text())
    steps = complete_steps(p)
    if not steps:
        raise FileNotFoundError(f"{p / CKPT_DIR} holds no complete checkpoint yet")
    step = steps[-1] if step is None else step
    sdir = p.absolute() / CKPT_DIR / str(step) / STATE_ITEM
    if not sdir.is_dir():
        raise FileNotFoundError(f"checkpoint step {step} has no {STATE_ITEM}/ in {p / CKPT_DIR}")
    cfg = ModelConfig.from_dict(config["model"])
    params = _restore_params(
        sdir,
        ("ema_params" if ema else "params",),
        cfg,
        f"{p}: checkpoint step {step} vs config.json",
        "pass another step, or restore a complete copy",
        sharding,
        dtype,
        to_host,
    )
    return config, params


def checkpoint_kind(path: str | Path) -> str:
    """'converted' (unidepth.json), 'workdir' (training run), 'official' or 'unknown'."""
    path = Path(path)
    if (path / META_FILE).is_file():
        return "converted"
    if (path / "config.json").is_file() and (path / CKPT_DIR).is_dir():
        return "workdir"
    if (path / "config.json").is_file() and any(
        (path / n).is_file() for n in formats.OFFICIAL_WEIGHTS
    ):
        return "official"
    return "unknown"


def load(
    path: str | Path, sharding: ShardingSpec = None, dtype: Any = None, ema: bool = True
) -> tuple[ModelConfig, Any]:
    """(config, params) from any supported checkpoint: converted folder, official folder, hf://,
    or a training workdir (its latest checkpoint; EMA params unless `ema=False`).

    `sharding` places params as they are read (see `ShardingSpec`; None: uncommitted on the
    default device). `dtype` casts floating params; None keeps a converted checkpoint's dtype
    and converts official weights to float32.
    """
    if formats.is_hub_uri(path):
        path = formats.resolve_hub(path)
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint path {path} does not exist")
    kind = checkpoint_kind(path) if path.is_dir() else "file"
    if kind == "unknown" and (path / PARAMS_DIR).is_dir():
        raise CheckpointError(f"{path} has {PARAMS_DIR}/ but no {META_FILE}: incomplete checkpoint")
    if kind == "converted":
        cfg, params, _ = load_converted(path, sharding=sharding, dtype=dtype)
        return cfg, params
    if kind == "official":
        cfg = load_config(path / "config.json")
        sd = formats.read_state_dict(formats.official_weights(path))
        fn = _sharding_fn(sharding)
        params, _ = keymap.state_dict_to_params(
            sd,
            cfg,
            dtype=np.float32 if dtype is None else dtype,
            place=lambda p, v: _place(p, v, fn),
        )
        return cfg, params
    if kind == "workdir":
        try:
            experiment, params = load_workdir(path, ema=ema, sharding=sharding, dtype=dtype)
        except FileNotFoundError as e:
            raise CheckpointError(
                f"{path} is a training workdir without a complete checkpoint yet ({e}); wait "
                "for the first save (config.checkpoint_every steps) or pass another checkpoint"
            ) from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            if isinstance(e, CheckpointError | keymap.CheckpointMismatchError):
                raise
            raise CheckpointError(
                f"{path}: cannot read the training workdir's latest checkpoint or its "
                f"config.json: {type(e).__name__}: {_first_line(e)}"
            ) from e
        return ModelConfig.from_dict(experiment["model"]), params
    if path.is_dir() and (path / "config.json").is_file():
        formats.official_weights(path)  # raises the "no weights" error
    raise CheckpointError(
        f"{path} is not a checkpoint folder: expected a converted checkpoint ({META_FILE} + "
        f"{PARAMS_DIR}/) or the official layout (config.json + model.safetensors or "
        "pytorch_model.bin); convert single weight files with `unidepth-jax convert`"
    )


def load_for_training(
    path: str | Path, cfg: ModelConfig, rng: jax.Array
) -> tuple[ModelConfig, Any]:
    """Initial params for training `cfg` from `path` (train.py's `--config.init`).

    Accepts any checkpoint `load` reads (its architecture must equal `cfg`'s), a single
    official weight file, or a DINOv2 backbone checkpoint (`dinov2_vit*14_pretrain.pth` /
    .safetensors): then the encoder comes from the file and the decoder is freshly
    initialised (docs/official_behaviour.md §6.5).
    """
    path = Path(path)
    if path.is_dir() or formats.is_hub_uri(path):
        loaded_cfg, params = load(path)
    else:
        sd = formats.read_state_dict(path)
        if keymap.is_backbone_only(sd):
            params, _ = keymap.dinov2_to_params(sd, cfg, rng)
            return cfg, params
        loaded_cfg = cfg
        params, _ = keymap.state_dict_to_params(sd, cfg)
    arch = lambda c: (c.encoder, c.decoder)  # noqa: E731
    if arch(loaded_cfg) != arch(cfg):
        raise CheckpointError(
            f"--config.init={path} holds a different architecture than the experiment config:\n"
            f"  checkpoint: {loaded_cfg.encoder}, {loaded_cfg.decoder}\n"
            f"  config:     {cfg.encoder}, {cfg.decoder}\n"
            "Use the matching configs/*.py, or a DINOv2 backbone file for a fresh decoder."
        )
    return cfg, params
