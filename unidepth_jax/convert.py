"""What `unidepth-jax convert` runs: official / DINOv2 weights -> a converted folder, or back.

Official behaviour: docs/official_behaviour.md §8.

    unidepth-jax convert SRC OUT [--config CONFIG] [--dtype float32|bfloat16|keep]
    unidepth-jax convert --to-torch OUT.safetensors CKPT
    (`python -m unidepth_jax.convert ...` is the same command; its arguments are in cli.py)

SRC: an official folder (config.json + model.safetensors or pytorch_model.bin), one weights
file (.safetensors, or .bin/.pth/.pt with torch installed; the config comes from --config or a
config.json beside it), `hf://owner/name[@revision]`, or a DINOv2 backbone checkpoint
(`dinov2_vit?14_pretrain.pth`; the decoder is then freshly initialised). OUT: a converted
checkpoint folder (layout in `unidepth_jax.checkpoints`). The key mapping itself is
`unidepth_jax.keymap`; files are read and written by `unidepth_jax.formats`.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from unidepth_jax import checkpoints, formats, keymap
from unidepth_jax.config import ConfigError, load_config


def convert_checkpoint(
    src: str | Path,
    out: str | Path,
    config: Any = None,
    dtype: Any = "float32",
    overwrite: bool = False,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, Any]:
    """Convert SRC (see the module docstring) into the converted folder OUT; return a summary."""
    t0 = time.perf_counter()
    source = str(src)
    if formats.is_hub_uri(src):
        src = formats.resolve_hub(str(src))
    src = Path(src)
    if not src.exists():
        raise FileNotFoundError(f"source {src} does not exist")
    if src.is_dir():
        kind = checkpoints.checkpoint_kind(src)
        if kind == "converted":
            cfg, params, extras = checkpoints.load_converted(src, dtype=dtype)
            if config is not None:
                keymap.check_params(load_config(config), params)
            return _finish(out, cfg, params, extras, f"{source} (converted)", overwrite, t0)
        if not (src / "config.json").is_file() and config is None:
            raise formats.CheckpointError(
                f"{src} is not a checkpoint folder: no config.json (or unidepth.json) in it"
            )
        weights = formats.official_weights(src)
        cfg = load_config(config if config is not None else src / "config.json")
    else:
        weights = src
        if config is None:
            if not (src.parent / "config.json").is_file():
                raise ConfigError(
                    f"{src.name} is a bare weights file: pass --config (one of configs/*.py, "
                    "an official config.json, or a converted folder's unidepth.json)"
                )
            config = src.parent / "config.json"
        cfg = load_config(config)
    sd = formats.read_state_dict(weights)
    # Orbax saves jax arrays with one staging copy but numpy leaves with two: place each
    # leaf on the device as it is converted, so converting holds about two copies in all.
    place = lambda path, x: jax.device_put(x)  # noqa: E731
    if keymap.is_backbone_only(sd):
        params, extras = keymap.dinov2_to_params(
            sd, cfg, jax.random.PRNGKey(seed), dtype=dtype, progress=progress, place=place
        )
        source = f"{source} (DINOv2 backbone; decoder freshly initialised, seed {seed})"
    else:
        params, extras = keymap.state_dict_to_params(
            sd, cfg, dtype=dtype, progress=progress, place=place
        )
        if src.is_dir():
            source = f"{source} ({weights.name})"
    del sd
    return _finish(out, cfg, params, extras, source, overwrite, t0)


def _finish(out, cfg, params, extras, source, overwrite, t0) -> dict[str, Any]:
    leaves = jax.tree_util.tree_leaves(params)
    path = checkpoints.save(out, cfg, params, extras, source=source, overwrite=overwrite)
    return {
        "out": str(path),
        "source": source,
        "tensors": len(leaves),
        "params": int(sum(x.size for x in leaves)),
        "extras": sorted(extras),
        "dtype": checkpoints.dtype_name(params),
        "seconds": time.perf_counter() - t0,
    }


def export_torch(
    ckpt: str | Path, dst: str | Path, dtype: Any = None, progress: bool = False
) -> dict[str, Any]:
    """Write CKPT as an official state dict: DST.safetensors, or a folder DST with
    config.json + model.safetensors (the official layout). `dtype` casts (None keeps)."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    ckpt = Path(ckpt) if not formats.is_hub_uri(ckpt) else formats.resolve_hub(str(ckpt))
    kind = checkpoints.checkpoint_kind(ckpt) if ckpt.is_dir() else "unknown"
    if kind == "converted":
        cfg, params, extras = checkpoints.load_converted(ckpt, to_host=True)
    elif kind == "official":
        cfg, params, extras = checkpoints.load_official(ckpt, dtype=None)
    elif not ckpt.exists():
        raise FileNotFoundError(f"checkpoint {ckpt} does not exist")
    else:
        raise formats.CheckpointError(
            f"{ckpt} is not a converted (unidepth.json) or official checkpoint folder"
        )
    if cfg.decoder.camera_head != "attention":
        # The official code has no grid head: its state dict would not load there.
        raise formats.CheckpointError(
            f"{ckpt} uses decoder.camera_head={cfg.decoder.camera_head!r}, which the official "
            "code does not have; only models with the official attention camera head export "
            "to its state dict (use the converted folder with unidepth_jax instead)"
        )
    dst = Path(dst)
    view = keymap.official_view(params, extras, dtype)
    bar = tqdm(total=len(view), desc="exporting", unit="tensor", disable=not progress, leave=False)
    view = _ProgressMapping(view, bar)
    if dst.suffix == ".safetensors":
        dst.parent.mkdir(parents=True, exist_ok=True)
        target = dst
    else:
        dst.mkdir(parents=True, exist_ok=True)
        target = dst / "model.safetensors"
        (dst / "config.json").write_text(json.dumps(cfg.to_official(), indent=1) + "\n")
    formats.write_safetensors(target, view, metadata={"format": "pt"})
    bar.close()
    return {
        "out": str(target),
        "tensors": len(view),
        "extras": sorted(extras),
        "seconds": time.perf_counter() - t0,
    }


class _ProgressMapping(Mapping):
    """A mapping that ticks a progress bar each time a value is materialised."""

    def __init__(self, inner: Mapping, bar: Any):
        self._inner, self._bar = inner, bar

    def __getitem__(self, key: str) -> Any:
        return self._inner[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._inner)

    def __len__(self) -> int:
        return len(self._inner)

    def items(self):  # type: ignore[override]
        for k, v in self._inner.items():
            yield k, _Ticking(v, self._bar)


class _Ticking:
    def __init__(self, value: Any, bar: Any):
        self._value, self._bar = value, bar
        self.shape, self.dtype = value.shape, value.dtype

    def __getitem__(self, index: Any) -> np.ndarray:
        out = self._value[index]
        self._bar.update(1)
        return out


if __name__ == "__main__":
    # `python -m unidepth_jax.convert ARGS` is `unidepth-jax convert ARGS`: one argument parser,
    # in cli.py (the CLI layer imports this module, not the other way round). cli imports
    # unidepth_jax.convert afresh, not this __main__ copy, so exception classes are shared.
    from unidepth_jax.cli import main

    sys.exit(main(["convert", *sys.argv[1:]]))
