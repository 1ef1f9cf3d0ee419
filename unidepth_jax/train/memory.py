"""Memory of a compiled train step per device, and the memory a device has.

The step is lowered on abstract values (`jax.eval_shape`: nothing is allocated) with the same
shardings the trainer uses, compiled, and read back with `compiled.memory_analysis()`, which
reports the partitioned (per-device) program. Used by the trainer's preflight and by
`benchmarks/train_step.py`.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import jax
import jax.numpy as jnp
from jax.sharding import Mesh

from unidepth_jax import compilation
from unidepth_jax.config import ModelConfig
from unidepth_jax.models.unidepth import init_params
from unidepth_jax.train import optim, sharding
from unidepth_jax.train.step import init_state, step_settings, train_step

GiB = 2**30


@dataclasses.dataclass(frozen=True)
class StepMemory:
    """Bytes per device of one compiled train step (XLA's buffer assignment)."""

    arguments: int  # state + batch shards
    outputs: int
    aliased: int  # outputs written into donated arguments
    temp: int  # activations kept for the backward pass, workspace

    @property
    def peak(self) -> int:
        """Arguments, outputs and temporaries alive at once (donated outputs counted once)."""
        return self.arguments + self.outputs - self.aliased + self.temp

    def describe(self) -> str:
        """One line in GiB."""
        return (
            f"{self.peak / GiB:.2f} GiB per device (temp {self.temp / GiB:.2f}, "
            f"arguments {self.arguments / GiB:.2f}, outputs {self.outputs / GiB:.2f}, "
            f"aliased {self.aliased / GiB:.2f})"
        )


def abstract_batch(images: int, hw: tuple[int, int]) -> dict[str, jax.ShapeDtypeStruct]:
    """Shapes and dtypes of a training batch of `images` images at network size `hw`."""
    s = jax.ShapeDtypeStruct
    h, w = hw
    return {
        "image": s((images, h, w, 3), jnp.float32),
        "depth": s((images, h, w), jnp.float32),
        "depth_mask": s((images, h, w), jnp.bool_),
        "K": s((images, 3, 3), jnp.float32),
        "flip": s((images,), jnp.bool_),
        "si": s((images,), jnp.bool_),
    }


def build_step(config: Any, mesh: Mesh, total_steps: int | None = None):
    """(jitted step, tx, abstract state, state shardings) exactly as the trainer builds them."""
    cfg = ModelConfig.from_dict(config.model)
    total = int(total_steps or config.total_steps)
    rng = jax.random.PRNGKey(0)
    abstract_params = jax.eval_shape(lambda: init_params(cfg, rng))
    tx = optim.make_optimizer(config.optimizer, abstract_params, total, cfg.kernels)
    abstract_state = jax.eval_shape(lambda p: init_state(p, tx, rng), abstract_params)
    state_shardings = sharding.tree_shardings(abstract_state, mesh)
    step_fn = jax.jit(
        functools.partial(train_step, cfg=cfg, tx=tx, train_config=step_settings(config)),
        in_shardings=(state_shardings, sharding.batch_sharding(mesh)),
        out_shardings=(state_shardings, sharding.replicated(mesh)),
        donate_argnums=(0,),
        compiler_options=compilation.xla_options(cfg.kernels, cfg.remat, training=True),
    )
    return step_fn, tx, abstract_state, state_shardings


def compile_step(config: Any, mesh: Mesh, hw: tuple[int, int], images: int, built: Any = None):
    """Compile the train step for `images` global images at `hw`; (compiled, StepMemory).

    `built`: build_step's result, to compile the very step function the trainer calls.
    """
    step_fn, _, abstract_state, _ = built or build_step(config, mesh)
    compiled = step_fn.lower(abstract_state, abstract_batch(images, hw)).compile()
    return compiled, step_memory(compiled)


def step_memory(compiled: Any) -> StepMemory:
    """StepMemory of a compiled (jitted and lowered) function."""
    m = compiled.memory_analysis()
    return StepMemory(
        arguments=int(m.argument_size_in_bytes),
        outputs=int(m.output_size_in_bytes),
        aliased=int(m.alias_size_in_bytes),
        temp=int(m.temp_size_in_bytes),
    )


def device_memory(device: Any | None = None) -> tuple[int | None, str]:
    """(bytes one device can hold, where the number comes from); None if unknown.

    Accelerators report `bytes_limit` in `memory_stats()`; on CPU all forced devices share
    the host, so the host's available memory is divided among them.
    """
    device = device or jax.local_devices()[0]
    try:
        stats = device.memory_stats() or {}
    except Exception:  # noqa: BLE001 (not every backend implements it)
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"{device.device_kind} memory_stats()"
    available = _host_available()
    if available is None:
        return None, "unknown"
    n = max(1, len(jax.local_devices()))
    return available // n, f"host MemAvailable / {n} local devices"


def _host_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return None


class MemoryBudgetError(RuntimeError):
    """A train step does not fit in device memory; the message names the numbers and knobs."""


# Leave this share of the device for the runtime, fragmentation and the data pipeline.
HEADROOM = 0.9


def knobs(config: Any, n_devices: int) -> str:
    """What lowers per-device memory, largest effect first, as command-line overrides."""
    remat = config.model.get("remat", "none")
    fsdp = int(config.mesh.get("fsdp", 1))
    images = int(config.data.global_batch_size) * int(config.data.num_copies)
    lines = []
    if remat != "blocks":
        lines.append(
            f"rematerialisation: --config.model.remat=blocks (now {remat!r}; 'attention' "
            "keeps everything but the attention matrices)"
        )
    lines.append(
        f"per-device batch: {images} images over {n_devices} devices; raise "
        f"--config.grad_accum_steps (now {config.grad_accum_steps}) or lower "
        f"--config.data.global_batch_size (now {config.data.global_batch_size} samples)"
    )
    lines.append(
        f"FSDP: shard params and optimiser state over more devices, --config.mesh.fsdp=N "
        f"(now {fsdp}; N must divide the {n_devices} devices)"
    )
    lines.append(
        "smaller shapes: --config.data.shape.pixels_max / pixels_min (official 200000-400000), "
        "or explicit --config.data.shape.buckets"
    )
    return "\n".join(f"  {i + 1}. {line}" for i, line in enumerate(lines))


def budget(config: Any) -> tuple[int | None, str]:
    """(bytes one device may use, where the number comes from): `config.memory_budget_gb`
    when set (> 0), else what the device reports (device_memory)."""
    gb = float(config.get("memory_budget_gb", 0) or 0)
    if gb > 0:
        return int(gb * GiB), "config.memory_budget_gb"
    return device_memory()


def preflight(
    config: Any, mesh: Mesh, shape: tuple[int, int], built: Any = None
) -> tuple[Any, str]:
    """Compile the step at `shape` (the policy's largest) and check it fits one device.

    Returns (compiled step, the estimate line); raises MemoryBudgetError when it cannot fit.
    `built`: build_step's result, so the compiled step can be reused by the trainer.
    """
    images = int(config.data.global_batch_size) * int(config.data.num_copies)
    n_dev = mesh.devices.size
    compiled, mem = compile_step(config, mesh, shape, images, built)
    limit, source = budget(config)
    per_dev = images / n_dev / int(config.grad_accum_steps)
    line = (
        f"memory preflight at the largest shape {shape[0]}x{shape[1]} ({per_dev:g} images per "
        f"device per micro-batch): {mem.describe()}"
    )
    if limit is not None:
        line += f"; the device has {limit / GiB:.1f} GiB ({source})"
        if mem.peak > HEADROOM * limit:
            raise MemoryBudgetError(
                f"the train step does not fit: {line}.\nWays to make it fit:\n"
                + knobs(config, n_dev)
                + "\n(--config.preflight=False skips this check.)"
            )
    return compiled, line


def oom_message(config: Any, n_devices: int, err: BaseException, saved: str) -> str:
    """The MemoryBudgetError text for an allocation failure during training."""
    first = next((ln for ln in str(err).splitlines() if ln.strip()), type(err).__name__)
    return (
        f"out of device memory during training: {first.strip()[:400]}\n{saved}\n"
        "Ways to make it fit (then restart with the same --workdir to resume):\n"
        + knobs(config, n_devices)
    )


def is_out_of_memory(err: BaseException) -> bool:
    """Whether an exception from XLA is an allocation failure."""
    text = str(err)
    return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text
