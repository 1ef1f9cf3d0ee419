"""How the project compiles: per-backend XLA options, and the persistent compilation cache.

XLA options (`xla_options`) are passed per jitted function (`jax.jit(compiler_options=)`),
never through the process-wide XLA_FLAGS, and only on the backend they are tuned for.

The persistent compilation cache is on by default for the project's entry points.

Compiling the network is most of a one-photo run on CPU (ViT-L: seconds of XLA work); with
the cache on, the second run of the same command loads the compiled program from disk. The
entry points (`UniDepthV1.from_pretrained`, `unidepth-jax predict/export`, `train.py`,
`evaluate.py`) call `enable()`. Where it goes, first match wins:

1. an explicit directory (`--compile_cache=DIR` / `compile_cache=` argument), or "off";
2. the environment variable `UNIDEPTH_JAX_CACHE` (a directory, or "off");
3. a cache directory the user already gave JAX (`JAX_COMPILATION_CACHE_DIR`, `jax.config`);
4. `$XDG_CACHE_HOME/unidepth_jax/xla` (default `~/.cache/unidepth_jax/xla`).

The cache is trusted code (JAX's own warning): keep it in a directory only you can write.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import jax

ENV = "UNIDEPTH_JAX_CACHE"
OFF = ("0", "off", "none", "false", "no")
# Programs faster to compile than this are not worth a disk entry (JAX's default is 1 s).
MIN_COMPILE_SECS = 0.5

log = logging.getLogger("unidepth_jax")
# Set by an explicit choice (a flag or argument): later default calls keep it.
_explicit: list[Path | None] = []


def default_dir() -> Path:
    """The per-user cache directory used when nothing else is configured."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "unidepth_jax" / "xla"


def enable_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent compilation cache on; returns its directory, or None when off.

    `path` None means "the default": the environment variable, JAX's own setting or the
    per-user directory, unless an earlier call in this process chose explicitly.
    """
    if path is None and _explicit:
        return _explicit[-1]
    setting = str(path) if path is not None else os.environ.get(ENV, "")
    if setting.strip().lower() in OFF:
        if path is not None:
            _explicit.append(None)
            if jax.config.jax_compilation_cache_dir:
                jax.config.update("jax_compilation_cache_dir", None)
        return None
    current = jax.config.jax_compilation_cache_dir
    if not setting and current:
        return Path(current)  # the user's own JAX setting wins over our default
    target = Path(setting or default_dir()).expanduser()
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        log.warning("compilation cache disabled: cannot create %s (%s)", target, e)
        return None
    if current != str(target):
        if current:
            # A cache already opened at another directory keeps it until reset.
            from jax.experimental.compilation_cache import compilation_cache

            compilation_cache.reset_cache()
        jax.config.update("jax_compilation_cache_dir", str(target))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECS)
    if path is not None:
        _explicit.append(target)
    return target


# XLA:CPU's YNNPACK fusions absorb element-wise producers of a matmul (e.g. the 49 shifted
# taps of a depthwise conv before LayerNorm -> Linear) and then keep each producer as its own
# buffer for the backward pass; restricting them to plain dots and convolutions lets XLA fuse
# those producers. ViT-S train step at 238x308, 2 images: temp 2.97 -> 1.88 GiB (no remat),
# 1.28 -> 0.96 GiB (remat=blocks). Inference gains nothing from it (ViT-S and ViT-L within 1%
# of the default, measured side by side) and compiles slower, so it is for training only.
_CPU_TRAINING = {
    "xla_cpu_experimental_ynn_fusion_type": (
        "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT,LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"
    ),
}
# XLA:CPU's default scheduler runs rematerialised forward work as early as its inputs allow,
# i.e. in the forward pass, which undoes the memory saving; the memory-optimised scheduler
# keeps recomputation next to its use in the backward pass.
_CPU_REMAT = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}


def xla_options(
    kernels: str = "auto",
    remat: str = "none",
    backend: str | None = None,
    training: bool = False,
) -> dict[str, str] | None:
    """Compiler options for a network function with these ModelConfig settings on `backend`
    (None: XLA's defaults); `training` for a train step."""
    backend = backend or jax.default_backend()
    if backend != "cpu" or kernels not in ("auto", "cpu") or not training:
        return None
    opts = dict(_CPU_TRAINING)
    if remat != "none":
        opts.update(_CPU_REMAT)
    return opts
