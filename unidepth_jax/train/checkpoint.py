"""Training checkpoints: Orbax CheckpointManager over the train state and the data iterator.

Layout of a workdir:
    WORKDIR/config.json          the experiment config (written once, at start)
    WORKDIR/checkpoints/<step>/  state/ (Orbax PyTree of TrainState) + data/ (Grain iterator)
Orbax writes each step into a temporary directory and renames it when complete, so a
killed run leaves only complete checkpoints behind; a restart resumes from the latest.
On several hosts every process writes its shards of the state and its own data-iterator
state (`data/process_<i>-of-<n>.json`); a checkpoint restores onto any mesh and any number
of processes (see `restore`). The layout constants are the loader's: `unidepth_jax.checkpoints`
(`load_workdir`) reads a workdir's params back for inference without importing training code.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp
from etils import epath

from unidepth_jax.checkpoints import CKPT_DIR, STATE_ITEM


def make_manager(workdir: str | Path, keep: int, async_save: bool = True) -> ocp.CheckpointManager:
    """CheckpointManager for `workdir/checkpoints` with items "state" and "data"."""
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=True,
        enable_async_checkpointing=async_save,
        cleanup_tmp_directories=True,
    )
    return ocp.CheckpointManager(
        Path(workdir).absolute() / CKPT_DIR,
        options=options,
        item_handlers={
            STATE_ITEM: ocp.StandardCheckpointHandler(),
            "data": grain.checkpoint.CheckpointHandler(),
        },
    )


def save(
    mgr: ocp.CheckpointManager, step: int, state: Any, data_iter: Any | None, force: bool = False
) -> bool:
    """Save state (+ data iterator state) at `step`; async unless the manager is sync."""
    args = {STATE_ITEM: ocp.args.StandardSave(state)}
    if data_iter is not None:
        args["data"] = grain.checkpoint.CheckpointSave(data_iter)
    return mgr.save(step, args=ocp.args.Composite(**args), force=force)


def restore(
    mgr: ocp.CheckpointManager, abstract_state: Any, data_iter: Any | None, step: int | None = None
) -> tuple[Any, int]:
    """Restore the latest (or `step`) checkpoint onto the shardings of `abstract_state`.

    The data iterator resumes from its own file when the checkpoint was written by as many
    processes as now run; otherwise from the position any process saved, which is the same
    for all: every process's batch k is its block of global batch k (data/pipeline.py).
    """
    step = mgr.latest_step() if step is None else step
    args = {STATE_ITEM: ocp.args.StandardRestore(abstract_state)}
    moved = None
    if data_iter is not None:
        data_dir = epath.Path(mgr.directory) / str(step) / "data"  # local or gs://
        own = data_dir / f"process_{jax.process_index()}-of-{jax.process_count()}.json"
        if own.is_file():
            args["data"] = grain.checkpoint.CheckpointRestore(data_iter)
        else:
            moved = _data_position(data_dir, data_iter, step)
    out = mgr.restore(step, args=ocp.args.Composite(**args))
    if moved is not None:
        data_iter.set_state(moved)
    return out[STATE_ITEM], step


def _data_position(data_dir: epath.Path, data_iter: Any, step: int) -> dict:
    """The saved data-iterator state of another process count, if it is a plain position."""
    files = sorted(data_dir.glob("process_*-of-*.json"))
    if not files:
        raise FileNotFoundError(f"checkpoint step {step} has no data-iterator state in {data_dir}")
    saved = json.loads(files[0].read_text())
    if set(saved) != {"next_index"} or set(data_iter.get_state()) != {"next_index"}:
        raise ValueError(
            f"checkpoint step {step} was written by another number of processes "
            f"({files[0].name}) with Grain worker processes; the data position cannot be moved "
            f"to {jax.process_count()} processes. Resume with the original number of processes, "
            "or run both with --config.data.num_workers=0."
        )
    return saved


def abstract(tree: Any, shardings: Any) -> Any:
    """ShapeDtypeStructs of `tree` placed on `shardings` (restore target)."""
    return jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings
    )


def write_config(workdir: str | Path, config: Any) -> None:
    """Write the experiment config as JSON (atomically) once per run."""
    p = Path(workdir) / "config.json"
    tmp = p.with_suffix(".json.tmp")
    tmp.write_text(
        json.dumps(
            config.to_dict() if hasattr(config, "to_dict") else config, indent=2, default=str
        )
    )
    tmp.replace(p)
