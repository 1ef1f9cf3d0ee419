"""Train state, the loss of one batch of paired views, the train step and the eval step."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax

from unidepth_jax import geometry, losses
from unidepth_jax.config import ModelConfig
from unidepth_jax.models.unidepth import UniDepthNet
from unidepth_jax.train import optim


@flax.struct.dataclass
class TrainState:
    """Everything a resumed run needs besides the data iterator."""

    step: jax.Array
    params: Any
    opt_state: Any
    ema_params: Any
    ema_updates: jax.Array
    rng: jax.Array
    # Non-finite guard: consecutive and total skipped updates.
    bad_streak: jax.Array
    bad_total: jax.Array


def init_state(params: Any, tx: optax.GradientTransformation, rng: jax.Array) -> TrainState:
    """Fresh train state around `params` (EMA starts as a copy)."""

    # Distinct buffers per field: the jitted step donates the whole state.
    def zero() -> jax.Array:
        return jnp.zeros((), jnp.int32)

    return TrainState(
        step=zero(),
        params=params,
        opt_state=tx.init(params),
        ema_params=jax.tree.map(jnp.copy, params),
        ema_updates=zero(),
        rng=rng,
        bad_streak=zero(),
        bad_total=zero(),
    )


def step_settings(config: Any) -> dict[str, Any]:
    """The static settings `train_step` reads, taken from an experiment config."""
    return {
        "loss": dict(config.loss),
        "ema": dict(config.ema),
        "grad_accum_steps": int(config.grad_accum_steps),
        "compute_dtype": str(config.compute_dtype),
        "optimizer": dict(config.optimizer),
        "total_steps": int(config.total_steps),
    }


# Keys of a training batch the step consumes (see unidepth_jax/data/pipeline.py).
BATCH_KEYS = ("image", "depth", "depth_mask", "K", "flip", "si")


def loss_fn(
    params: Any,
    batch: Mapping[str, jax.Array],
    cfg: ModelConfig,
    loss_config: Mapping[str, Any],
    compute_dtype: Any = jnp.float32,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Weighted sum of the three losses on a batch of 2n images (views of a sample adjacent)."""
    if compute_dtype != jnp.float32:
        # Mixed precision: bf16 matmul operands, float32 params, activations and losses.
        cfg = dataclasses.replace(cfg, matmul_dtype="bfloat16")
    rays = None
    if depth_camera(loss_config) == "gt":
        # The "given camera" oracle: depth conditioned on the GT rays; the camera head still
        # learns from its own loss (its rays are the output, not the condition).
        rays = geometry.generate_rays(batch["K"], batch["image"].shape[1:3])[0]
    out = UniDepthNet(cfg).apply({"params": params}, batch["image"], rays)
    return combine_losses(out, batch, loss_config, cfg.feature_stride)


DEPTH_CAMERAS = ("predicted", "gt")


def depth_camera(loss_config: Mapping[str, Any]) -> str:
    """Which camera's rays condition the depth in training: `loss.depth_camera`, checked."""
    kind = loss_config.get("depth_camera", "predicted")
    if kind not in DEPTH_CAMERAS:
        raise ValueError(
            f"--config.loss.depth_camera must be one of {DEPTH_CAMERAS}, got {kind!r}: "
            "'predicted' is the official training, 'gt' the given-camera oracle"
        )
    return kind


def combine_losses(
    out: Mapping[str, jax.Array],
    batch: Mapping[str, jax.Array],
    loss_config: Mapping[str, Any],
    feature_stride: int,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(weighted total, terms) of the network outputs `out` on `batch`, in float32.

    `loss_config["official"]`: average the official broadcast forms (B x B SILog, camera root
    per image row, P x P invariance; docs/official_behaviour.md §4) over the micro-batch instead
    of the per-sample losses.
    `loss_config["invariance_stride"]`: feature-cell size in pixels for the invariance loss;
    0 = the encoder's stride (14 ViT, 16 ConvNeXt), 14 = the official hard-coded value.
    """
    official = bool(loss_config.get("official", False))
    f32 = lambda t: t.astype(jnp.float32)  # noqa: E731
    hw = batch["image"].shape[1:3]
    depth = losses.silog_loss(
        f32(out["depth"]),
        batch["depth"],
        batch["depth_mask"],
        batch["si"],
        integrated=loss_config["silog_integrated"],
        official=official,
    ).mean()
    gt_rays, _ = geometry.generate_rays(batch["K"], hw)
    camera = losses.camera_loss(f32(out["rays"]), gt_rays, official=official).mean()
    terms = {"depth": depth, "camera": camera}
    total = loss_config["depth_weight"] * depth + loss_config["camera_weight"] * camera
    if loss_config["invariance_weight"] > 0:
        inv = losses.invariance_loss(
            f32(out["depth_features"]),
            batch["K"],
            batch["depth_mask"],
            batch["flip"],
            downsample=float(loss_config.get("invariance_stride", 0) or feature_stride),
            official=official,
        ).mean()
        terms["invariance"] = inv
        total = total + loss_config["invariance_weight"] * inv
    return total, terms


def micro_batch_size(
    images: int, grad_accum_steps: int, n_devices: int = 1, views_per_sample: int = 2
) -> int:
    """Images per micro-batch; ValueError naming the knobs when a step's batch cannot split.

    Each micro-batch must hold whole samples (the invariance loss pairs the views of a sample,
    rows 2p and 2p+1) and split evenly over the devices (a smaller one would be resharded
    inside the accumulation scan).
    """
    n_acc = int(grad_accum_steps)
    micro = images // n_acc
    fix = (
        "lower --config.grad_accum_steps (benchmarks/train_step.py: --accum) or raise "
        "--config.data.global_batch_size (benchmarks/train_step.py: --per-device)"
    )
    if images % n_acc or micro % views_per_sample:
        raise ValueError(
            f"{images} images per step in {n_acc} accumulation steps leave micro-batches of "
            f"{images / n_acc:g} images, not whole samples of {views_per_sample} views: {fix}"
        )
    if micro % n_devices:
        raise ValueError(
            f"a micro-batch of {micro} images ({images} / {n_acc} accumulation steps) does not "
            f"split over {n_devices} devices: {fix}"
        )
    return micro


def _split_micro(batch: Mapping[str, jax.Array], n: int) -> dict[str, jax.Array]:
    """(B, ...) -> (n, B/n, ...) keeping the two views of a sample in the same micro-batch."""
    return {k: v.reshape(n, v.shape[0] // n, *v.shape[1:]) for k, v in batch.items()}


def train_step(
    state: TrainState,
    batch: Mapping[str, jax.Array],
    *,
    cfg: ModelConfig,
    tx: optax.GradientTransformation,
    train_config: Mapping[str, Any],
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimiser step (gradient accumulation over micro-batches, NaN guard, EMA)."""
    batch = {k: batch[k] for k in BATCH_KEYS}
    loss_config = train_config["loss"]
    dtype = jnp.bfloat16 if train_config["compute_dtype"] == "bfloat16" else jnp.float32
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    n_acc = train_config["grad_accum_steps"]
    # Static shapes: a batch that cannot split fails here, at trace time, with the knobs named
    # (not as a shape error deep inside the loss's vmap).
    views = 2 if loss_config["invariance_weight"] > 0 else 1
    micro_batch_size(batch["image"].shape[0], n_acc, views_per_sample=views)
    if n_acc == 1:
        (loss, terms), grads = grad_fn(state.params, batch, cfg, loss_config, dtype)
    else:

        def body(carry, micro):
            (l, t), g = grad_fn(state.params, micro, cfg, loss_config, dtype)
            acc = jax.tree.map(jnp.add, carry, (l, t, g))
            return acc, None

        zeros = jax.tree.map(
            jnp.zeros_like, (jnp.zeros(()), _terms_like(loss_config), state.params)
        )
        (loss, terms, grads), _ = jax.lax.scan(body, zeros, _split_micro(batch, n_acc))
        loss, terms, grads = jax.tree.map(lambda x: x / n_acc, (loss, terms, grads))

    gnorm = optim.global_norm(grads, optim.grad_norm_kind(cfg.kernels))
    finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)

    def apply(s: TrainState) -> TrainState:
        updates, opt_state = tx.update(grads, s.opt_state, s.params)
        params = optax.apply_updates(s.params, updates)
        ema, ema_updates = optim.ema_update(
            s.ema_params, params, s.step, s.ema_updates, train_config["ema"]
        )
        return s.replace(
            params=params,
            opt_state=opt_state,
            ema_params=ema,
            ema_updates=ema_updates,
            bad_streak=jnp.zeros_like(s.bad_streak),
        )

    def skip(s: TrainState) -> TrainState:
        return s.replace(bad_streak=s.bad_streak + 1, bad_total=s.bad_total + 1)

    new = jax.lax.cond(finite, apply, skip, state)
    new = new.replace(step=state.step + 1)
    metrics = {
        "loss": loss,
        "grad_norm": gnorm,
        "finite": finite.astype(jnp.float32),
        # Read by the loop one step late (no host sync): the non-finite guard.
        "nonfinite_streak": new.bad_streak,
        **{f"loss_{k}": v for k, v in terms.items()},
        **{
            f"lr_{k}": v
            for k, v in optim.current_lrs(
                train_config["optimizer"], state.step, train_config["total_steps"]
            ).items()
        },
    }
    return new, metrics


def _terms_like(loss_config: Mapping[str, Any]) -> dict[str, jax.Array]:
    names = ["depth", "camera"] + (["invariance"] if loss_config["invariance_weight"] > 0 else [])
    return {k: jnp.zeros(()) for k in names}
