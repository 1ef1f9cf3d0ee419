"""The training loop: `train_and_evaluate(config, workdir)` (called by train.py).

Sections: setup (devices, mesh, model) -> data -> state (init or resume) -> compiled step
-> loop (log, evaluate, checkpoint, preemption) -> final checkpoint.
"""

from __future__ import annotations

import logging
import resource
import signal
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from tqdm import tqdm

from unidepth_jax import evaluation
from unidepth_jax.config import ModelConfig
from unidepth_jax.data import pipeline, shapes
from unidepth_jax.inference import UniDepthV1
from unidepth_jax.models.unidepth import init_params
from unidepth_jax.train import checkpoint as ckpt
from unidepth_jax.train import memory, optim, sharding
from unidepth_jax.train.step import TrainState, depth_camera, init_state, micro_batch_size
from unidepth_jax.train.writer import MetricWriter

log = logging.getLogger("unidepth_jax.train")


class TrainingError(RuntimeError):
    """Training cannot continue (e.g. too many non-finite steps in a row)."""


class _Preemption:
    """SIGTERM -> "checkpoint and stop", decided at a step boundary.

    One process: a Python signal handler sets a flag the loop reads. Several: JAX's
    preemption service (started by `jax.distributed.initialize`) catches SIGTERM on any host,
    tells the others, and `reached_preemption_sync_point(step)` turns True on every host at
    the same step (the first one all hosts have yet to finish), so all save that step and
    exit. It costs no communication per step until a notice arrives. No Python handler then:
    it would replace the service's.
    """

    def __init__(self, multi_process: bool):
        self.multi = multi_process
        self.requested = False
        self._old = None

    def __enter__(self):
        def handler(signum, frame):
            self.requested = True
            log.warning("SIGTERM received: checkpointing at the next step and exiting")

        if not self.multi:
            try:
                self._old = signal.signal(signal.SIGTERM, handler)
            except ValueError:  # not the main thread: no signal handling
                self._old = None
        return self

    def stop_at(self, step: int) -> bool:
        """Whether to checkpoint `step` (just finished) and stop; same answer on all hosts."""
        if self.multi:
            self.requested = multihost_utils.reached_preemption_sync_point(step)
        return self.requested

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)


def sync_hosts(name: str, timeout_s: int = 1800) -> None:
    """Wait until every process gets here (no-op on one process).

    Uses the coordination service, which waits as long as `timeout_s`: CPU collectives
    (Gloo) give up when peers arrive more than 30 s apart, which uneven compile or restore
    times easily exceed.
    """
    if jax.process_count() == 1:
        return
    from jax._src import distributed  # the client jax.distributed.initialize created

    distributed.global_state.client.wait_at_barrier(f"unidepth_jax:{name}", timeout_s * 1000)


def init_distributed(dist_config: Any) -> None:
    """`jax.distributed.initialize` from `config.distributed` (no-op unless enabled).

    Empty coordinator fields: JAX auto-detects the cluster (Cloud TPU, Slurm, ...).
    """
    if (
        isinstance(dist_config, bool) or dist_config is None
    ):  # older configs: distributed=True/False
        dist_config = {"enabled": bool(dist_config)}
    if not dist_config.get("enabled", False):
        return
    kwargs: dict[str, Any] = {
        "heartbeat_timeout_seconds": int(dist_config.get("heartbeat_timeout_s", 100) or 100)
    }
    if dist_config.get("coordinator_address"):
        n, pid = int(dist_config.get("num_processes", 0)), int(dist_config.get("process_id", -1))
        if n < 1 or not 0 <= pid < n:
            raise ValueError(
                f"distributed.coordinator_address is set but num_processes={n}, "
                f"process_id={pid}: give --config.distributed.num_processes=N and "
                "--config.distributed.process_id=0..N-1 on each host"
            )
        kwargs.update(
            coordinator_address=dist_config["coordinator_address"], num_processes=n, process_id=pid
        )
    jax.distributed.initialize(**kwargs)


SCRATCH = "scratch"  # --config.init=scratch: random weights, said explicitly


def require_init(config: Any) -> None:
    """Refuse to start a config that names its pretrained weights (`init_from`) without
    `--config.init`: the official recipe starts from DINOv2 / a released checkpoint, and a
    silent start from random weights wastes the run."""
    wanted = config.get("init_from", "") or ""
    if wanted and not (config.get("init", "") or ""):
        raise ValueError(
            f"this config starts from pretrained weights; pass --config.init=FILE with {wanted}\n"
            f"or --config.init={SCRATCH} to train from random weights (not the official recipe)"
        )


def initial_params(config: Any, cfg: ModelConfig, rng: jax.Array) -> Any:
    """Fresh params (no `config.init`, or `scratch`), or params from `config.init`
    (converted/official/DINOv2 checkpoint)."""
    init = config.get("init", "") or ""
    if not init or init == SCRATCH:
        return init_params(cfg, rng)
    from unidepth_jax import checkpoints

    _, params = checkpoints.load_for_training(init, cfg, rng)
    return params


def evaluate(
    params: Any,
    sources: Mapping[str, Any],
    cfg: ModelConfig,
    num_images: int,
    batch_size: int,
    camera: str = "predicted",
) -> dict[str, float]:
    """Depth and camera metrics of `params` over the first `num_images` of each source, by
    `evaluation.evaluate_source` (as evaluate.py); depth with the `camera` ("predicted": the
    universal setting, "gt": the given-camera oracle's)."""
    model = UniDepthV1(cfg, params)  # infers through the cached, jitted build_infer_fn
    out: dict[str, float] = {}
    for name, src in sources.items():
        agg, _ = evaluation.evaluate_source(
            model,
            src,
            name,
            camera=camera,
            limit=num_images,
            batch_size=batch_size,
            points=False,
            progress=False,
        )
        out.update({f"{name}/{k}": v for k, v in agg.items()})
    if sources:
        for k in ("silog", "d1", "arel", "ARel_C", "ARel_C_const"):
            out[f"mean/{k}"] = float(np.mean([out[f"{n}/{k}"] for n in sources]))
    return out


def state_spec(config: Any, mesh: jax.sharding.Mesh) -> tuple[Any, TrainState, Any]:
    """(optimizer, abstract TrainState, its shardings on `mesh`) of an experiment config."""
    cfg = ModelConfig.from_dict(config.model)
    rng = jax.random.PRNGKey(int(config.seed))
    abstract_params = jax.eval_shape(lambda: init_params(cfg, rng))
    tx = optim.make_optimizer(
        config.optimizer, abstract_params, int(config.total_steps), cfg.kernels
    )
    abstract_state = jax.eval_shape(lambda p: init_state(p, tx, rng), abstract_params)
    return tx, abstract_state, sharding.tree_shardings(abstract_state, mesh)


def train_and_evaluate(
    config: Any,
    workdir: str | Path,
    on_batch: Callable[[int, Mapping[str, np.ndarray]], None] | None = None,
    on_step: Callable[[int, TrainState], None] | None = None,
) -> TrainState:
    """Train `config` in `workdir`, resuming from its latest checkpoint if there is one.

    `on_batch(step, local_batch)` (optional) sees each process's host batch of every step
    before it goes to the devices: to audit what each host reads. `on_step(step, state)`
    (optional) sees the state after every step, as a checkpoint of that step would hold it.
    """
    workdir = Path(workdir)
    require_init(config)
    # --- Setup ----------------------------------------------------------------------------
    init_distributed(config.get("distributed", None))
    pi, pc = jax.process_index(), jax.process_count()
    is_main = pi == 0
    workdir.mkdir(parents=True, exist_ok=True)
    cfg = ModelConfig.from_dict(config.model)
    mesh = sharding.make_mesh(config.mesh)
    total = int(config.total_steps)
    n_dev = mesh.devices.size
    images_per_step = config.data.global_batch_size * config.data.num_copies
    if images_per_step % n_dev:
        raise ValueError(f"{images_per_step} images per step do not split over {n_dev} devices")
    micro_batch_size(images_per_step, config.grad_accum_steps, n_dev, int(config.data.num_copies))
    depth_camera(config.loss)  # a bad value fails here, before anything compiles
    # The step as the preflight and benchmarks/train_step.py compile it (same options).
    built = memory.build_step(config, mesh)
    jitted_step, tx, abstract_state, state_shardings = built

    # --- Memory preflight: compile the largest shape the policy can draw, before anything
    # heavy is loaded; refuse a step that cannot fit (the compile is reused by the loop).
    policy = config.data.shape
    possible = shapes.possible_shapes(policy)  # largest first
    n_shapes = len(possible)
    about = "~" if policy["mode"] == "continuous" else ""  # continuous: shapes seen in draws
    compiled: dict[tuple, Any] = {}
    if config.get("preflight", True):
        biggest = possible[0]
        t0 = time.perf_counter()
        exe, line = memory.preflight(config, mesh, biggest, built)
        compiled[_batch_key(memory.abstract_batch(images_per_step, biggest))] = exe
        if is_main:
            log.info("%s", line)
            log.info(
                "compiled shape %dx%d (1 of %s%d shapes, %.1f s)",
                *biggest, about, n_shapes, time.perf_counter() - t0,
            )  # fmt: skip
        sync_hosts("compiled:1")
    if is_main:
        ckpt.write_config(workdir, config)
    writer = MetricWriter(workdir, enabled=is_main)

    # --- Data: this process's shard of every global batch ---------------------------------
    data_iter = pipeline.make_train_iterator(config.data, pi, pc)
    eval_sources = pipeline.make_eval_sources(config.data) if config.eval_every else {}

    # --- State: fresh, from config.init, or resumed ---------------------------------------
    rng = jax.random.PRNGKey(int(config.seed))
    sync_hosts("setup")
    mgr = ckpt.make_manager(
        workdir,
        keep=int(config.keep_checkpoints),
        async_save=bool(config.get("async_checkpoints", True)),
    )
    if mgr.latest_step() is not None:
        state, start = ckpt.restore(mgr, ckpt.abstract(abstract_state, state_shardings), data_iter)
        log.info("resumed from %s at step %d", workdir / ckpt.CKPT_DIR, start)
    else:
        params = initial_params(config, cfg, rng)
        state = jax.jit(lambda p: init_state(p, tx, rng), out_shardings=state_shardings)(params)
        start = 0

    # --- Compiled step: once per batch shape (the preflight's is the first) --------------
    def step_fn(state: TrainState, batch: dict[str, jax.Array]) -> tuple[TrainState, dict]:
        # Compiled ahead for each batch shape, then all hosts start it together.
        key = _batch_key(batch)
        if key not in compiled:
            t0 = time.perf_counter()
            compiled[key] = jitted_step.lower(state, batch).compile()
            if is_main:
                h, w = batch["image"].shape[1:3]
                log.info(
                    "compiled shape %dx%d (%d of %s%d shapes, %.1f s)",
                    h, w, len(compiled), about, n_shapes, time.perf_counter() - t0,
                )  # fmt: skip
            sync_hosts(f"compiled:{len(compiled)}")
        return compiled[key](state, batch)

    def run_eval(at_step: int) -> None:
        params = state.ema_params if config.get("eval_ema", True) else state.params
        ev = evaluate(
            params,
            eval_sources,
            cfg,
            config.eval_images,
            config.eval_batch_size,
            camera=depth_camera(config.loss),
        )
        writer.write(at_step, ev, prefix="eval")
        if is_main:
            tqdm.write(
                f"[eval step {at_step}] "
                + " ".join(f"{k}={v:.4g}" for k, v in ev.items() if k.startswith("mean/"))
            )

    def guard(at_step: int, metrics: Mapping[str, jax.Array]) -> None:
        # The streak is replicated, so every host reaches the same decision.
        streak = int(metrics["nonfinite_streak"])
        if streak >= config.max_nonfinite_streak:
            ckpt.save(mgr, step, state, data_iter, force=True)
            mgr.wait_until_finished()
            raise TrainingError(
                f"{streak} consecutive steps had a non-finite loss or gradient (step "
                f"{at_step}); updates were skipped and a checkpoint saved at step {step}. "
                "Lower the learning rate, check the data, or use float32 compute."
            )

    if config.eval_every and start == 0:
        run_eval(0)  # the "before" numbers

    # --- Loop -----------------------------------------------------------------------------
    bar = tqdm(
        total=total,
        initial=start,
        disable=not is_main,
        desc="train",
        unit="step",
        dynamic_ncols=True,
    )
    t_last, n_last = time.perf_counter(), start
    step = start
    pending = None  # (step, metrics) of the step before: the guard reads it one step late
    # The data position before the batch in flight (None once its step is done): an OOM
    # checkpoint then resumes with that batch, not the one after it.
    position = None
    try:
        with _Preemption(multi_process=pc > 1) as preempt:
            while step < total:
                position = data_iter.get_state()
                local = next(data_iter)
                if on_batch is not None:
                    on_batch(step, local)
                batch = sharding.global_batch({k: local[k] for k in _BATCH_KEYS}, mesh)
                state, m = step_fn(state, batch)
                step += 1
                position = None
                if on_step is not None:
                    on_step(step, state)
                bar.update(1)
                # Every step, without stalling dispatch: step `step` is already queued when the
                # host waits for the previous step's streak.
                if pending is not None:
                    guard(*pending)
                pending = (step, m)
                last = step == total
                if step % config.log_every == 0 or last:
                    m = jax.device_get(m)
                    dt = time.perf_counter() - t_last
                    m["steps_per_s"] = (step - n_last) / dt
                    m["images_per_s"] = m["steps_per_s"] * images_per_step
                    m["nonfinite_total"] = int(jax.device_get(state.bad_total))
                    m["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
                    writer.write(step, m)
                    bar.set_postfix(loss=f"{m['loss']:.4f}", ips=f"{m['images_per_s']:.1f}")
                    t_last, n_last = time.perf_counter(), step
                if last:
                    guard(*pending)
                if config.eval_every and (step % config.eval_every == 0 or last):
                    run_eval(step)
                stop = preempt.stop_at(step)
                if step % config.checkpoint_every == 0 or last or stop:
                    ckpt.save(mgr, step, state, data_iter, force=True)
                if stop:
                    mgr.wait_until_finished()
                    log.warning(
                        "preempted at step %d; restart with the same workdir to resume", step
                    )
                    break
    except Exception as err:
        if not memory.is_out_of_memory(err):
            raise
        bar.close()
        saved = _checkpoint_after_oom(mgr, step, state, data_iter, position)
        mgr.close()
        writer.close()
        # The numbers and the knobs instead of XLA's traceback (train.py prints this line).
        raise memory.MemoryBudgetError(memory.oom_message(config, n_dev, err, saved)) from None
    bar.close()
    mgr.wait_until_finished()
    mgr.close()
    writer.close()
    return state


_BATCH_KEYS = ("image", "depth", "depth_mask", "K", "flip", "si")


def _batch_key(batch: Mapping[str, Any]) -> tuple:
    """What a compiled step is specialised to: each input's shape and dtype."""
    return tuple(sorted((k, tuple(v.shape), np.dtype(v.dtype).name) for k, v in batch.items()))


def _checkpoint_after_oom(
    mgr: Any, step: int, state: TrainState, data_iter: Any, position: dict | None
) -> str:
    """Save `state` (the last good one unless the failed step consumed it); what happened."""
    if mgr.latest_step() == step:
        return f"the last good state (step {step}) is already checkpointed"
    try:
        if position is not None:
            data_iter.set_state(position)
        ckpt.save(mgr, step, state, data_iter, force=True)
        mgr.wait_until_finished()
        return f"checkpointed the last good state at step {step}"
    except Exception as e:  # noqa: BLE001 (the failed step's donated buffers are gone)
        last = mgr.latest_step()
        where = f"the last checkpoint is step {last}" if last is not None else "no checkpoint yet"
        return f"the state after step {step} was lost with the failed step ({e!r:.120}); {where}"
