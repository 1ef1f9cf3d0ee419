"""Optimiser recipe: parameter groups, schedules, AdamW, clipping, EMA.

Official behaviour: docs/official_behaviour.md §6.

`optimizer.variant` picks between two set-ups of the same AdamW (docs: README, "Optimiser"):

- "official" (default): what the official `scripts/train.py` does, quirks included, since the
  released weights were trained that way (docs/official_behaviour.md §6.1-6.2, §9.1):
  * schedules lag one step: update 1 uses AdamW's constructor values (beta1 0.9, each group's
    initial lr and weight decay); update k >= 2 uses entry k - 2 of each schedule array;
  * beta1 is cycled 0.95 -> 0.85 (linear over the warm-up) -> 0.95 (cosine);
  * with the DINOv2 encoder, its no-decay groups (norms, biases, LayerScale, cls_token,
    pos_embed) are decayed with the global weight decay from update 2 on (the weight-decay
    scheduler finds no per-group values for them); ConvNeXt groups carry their own and stay 0;
  * the encoder's lr does not take the warm-up factor (its groups set their own initial lr).
- "textbook": the paper's / a textbook AdamW set-up: update k uses schedule entry k - 1, a
  constant beta1 (`optimizer.b1`), no decay on the no-decay groups ever.

Frozen parameters (the patch embedding) get exactly zero updates in both, and their gradients
are left out of the clipping norm (as PyTorch, where they have no gradient).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import traverse_util

from unidepth_jax.models.layers import kernel_family

VARIANTS = ("official", "textbook")


@dataclasses.dataclass(frozen=True)
class ParamGroup:
    """What a parameter group is: encoder or decoder part, weight-decayed or not."""

    encoder: bool
    decay: bool


# Label (the leaf value of `param_labels`) -> group. Labels are only ever looked up here,
# never parsed; "frozen" params belong to no group (they get exactly zero updates).
GROUPS = {
    "enc_decay": ParamGroup(encoder=True, decay=True),
    "enc_no_decay": ParamGroup(encoder=True, decay=False),
    "dec_decay": ParamGroup(encoder=False, decay=True),
    "dec_no_decay": ParamGroup(encoder=False, decay=False),
}
FROZEN = "frozen"
_LABEL_OF = {group: label for label, group in GROUPS.items()}
# The official beta1 cycle (hard-coded in scripts/train.py; `cycle_betas` defaults to true).
B1_CYCLE = (0.95, 0.85, 0.95)

# Official no-decay keywords, decoder and DINOv2 encoder (docs/official_behaviour.md §6.1).
_NO_DECAY_WORDS = ("latents_pos", "level_embeds", "cls_token", "pos_embed")
# Flax leaf names of the official ".bias", ".gamma" (LayerScale / ConvNeXt) and LN weights.
_NO_DECAY_LEAVES = ("bias", "gamma", "scale")


def param_group(path: tuple[str, ...], value: Any) -> str:
    """Group label of one param: a key of `GROUPS`, or `FROZEN`."""
    encoder = path[0] == "pixel_encoder"
    if encoder and "patch_embed" in path:
        return FROZEN  # official: patch embedding under no_grad, requires_grad=False
    name = "/".join(path)
    no_decay = (
        jnp.ndim(value) <= 1
        or path[-1] in _NO_DECAY_LEAVES
        or any(w in name for w in _NO_DECAY_WORDS)
    )
    return _LABEL_OF[ParamGroup(encoder=encoder, decay=not no_decay)]


def param_labels(params: Mapping) -> dict:
    """Tree of group labels matching `params`."""
    flat = traverse_util.flatten_dict(dict(params))
    return traverse_util.unflatten_dict({k: param_group(k, v) for k, v in flat.items()})


def is_dinov2(params: Mapping) -> bool:
    """Whether the encoder of `params` is the DINOv2 ViT (it has a class token)."""
    return "cls_token" in params.get("pixel_encoder", {})


def schedule_array(init: float, base: float, final: float, warm: int, total: int) -> optax.Schedule:
    """Entry k of the official `CosineScheduler` array: linear init -> base over entries
    0..warm-1 (both ends included), cosine base -> final over warm..total, then held."""
    decay_steps = max(total - warm, 1)

    def entry(k: jax.Array) -> jax.Array:
        s = jnp.asarray(k, jnp.float32)
        w = init + (base - init) * s / max(warm - 1, 1)
        t = jnp.clip((s - warm) / decay_steps, 0.0, 1.0)
        c = final + 0.5 * (base - final) * (1 + jnp.cos(math.pi * t))
        return jnp.where(s < warm, w, c)

    return entry


def _warmup_steps(opt_config: Mapping[str, Any], total_steps: int) -> int:
    return int(round(opt_config["warmup_fraction"] * total_steps))


def lr_schedule(
    base: float, opt_config: Mapping[str, Any], total_steps: int, warmup_factor: float | None = None
) -> optax.Schedule:
    """Learning-rate array of one group, indexed by schedule entry.

    official: from base * warmup_factor to base over `warmup_fraction` of the steps (factor
    1.0 = flat, as the shipped recipe), then cosine to `lr_final` (absolute, all groups).
    paper: flat until `warmup_fraction` (0.3) of the steps, then cosine to base * 0.1.
    """
    factor = opt_config["warmup_factor"] if warmup_factor is None else warmup_factor
    warm = _warmup_steps(opt_config, total_steps)
    if opt_config["schedule"] == "official":
        return schedule_array(base * factor, base, opt_config["lr_final"], warm, total_steps)
    if opt_config["schedule"] == "paper":
        return schedule_array(
            base, base, base * opt_config["paper_final_factor"], warm, total_steps
        )
    if opt_config["schedule"] == "constant":
        return optax.constant_schedule(base)
    raise ValueError(
        f"unknown optimizer.schedule {opt_config['schedule']!r}: "
        "use 'official', 'paper' or 'constant'"
    )


def b1_schedule(opt_config: Mapping[str, Any], total_steps: int) -> optax.Schedule:
    """The official beta1 array: 0.95 -> 0.85 over the warm-up, cosine back to 0.95."""
    return schedule_array(*B1_CYCLE, _warmup_steps(opt_config, total_steps), total_steps)


class Hyperparams(NamedTuple):
    """Functions of the optimiser's update count c (0 for the first update)."""

    lr: dict[str, Callable[[jax.Array], jax.Array]]  # per group label
    weight_decay: dict[str, Callable[[jax.Array], jax.Array]]  # per group label
    b1: Callable[[jax.Array], jax.Array]


def _const(v: float) -> Callable[[jax.Array], jax.Array]:
    return lambda c: jnp.full((), v, jnp.float32)


def _lagged(first: float, array: optax.Schedule) -> Callable[[jax.Array], jax.Array]:
    """Official one-step lag: update c = 0 uses `first`, update c >= 1 uses entry c - 1."""
    return lambda c: jnp.where(c == 0, first, array(jnp.maximum(c - 1, 0))).astype(jnp.float32)


def hyperparams(opt_config: Mapping[str, Any], total_steps: int, dinov2: bool) -> Hyperparams:
    """Per-group lr and weight decay, and beta1, as functions of the update count."""
    variant = opt_config.get("variant", "official")
    if variant not in VARIANTS:
        raise ValueError(f"unknown optimizer.variant {variant!r}: use one of {VARIANTS}")
    wd = float(opt_config["weight_decay"])
    if variant == "textbook":
        enc = lr_schedule(opt_config["lr_encoder"], opt_config, total_steps)
        dec = lr_schedule(opt_config["lr"], opt_config, total_steps)
        lr = {label: enc if g.encoder else dec for label, g in GROUPS.items()}
        decay = {label: _const(wd if g.decay else 0.0) for label, g in GROUPS.items()}
        return Hyperparams(lr, decay, _const(opt_config["b1"]))
    # Encoder groups define their own initial lr (no warm-up factor); decoder groups do not.
    enc = _lagged(
        opt_config["lr_encoder"],
        lr_schedule(opt_config["lr_encoder"], opt_config, total_steps, 1.0),
    )
    dec = _lagged(opt_config["lr"], lr_schedule(opt_config["lr"], opt_config, total_steps))
    lr = {label: enc if g.encoder else dec for label, g in GROUPS.items()}

    def decay_of(g: ParamGroup) -> Callable[[jax.Array], jax.Array]:
        if g.decay:
            return _const(wd)
        # DINOv2's no-decay groups take the global weight decay from update 2 on (the official
        # scheduler finds no per-group value); ConvNeXt's carry their own 0.
        return _lagged(0.0, _const(wd)) if g.encoder and dinov2 else _const(0.0)

    decay = {label: decay_of(g) for label, g in GROUPS.items()}
    return Hyperparams(lr, decay, _lagged(opt_config["b1"], b1_schedule(opt_config, total_steps)))


class GroupState(NamedTuple):
    """Update count for the per-group schedules."""

    count: jax.Array


def _zero_frozen(labels: Any) -> optax.GradientTransformation:
    """Frozen params have no gradient: zero it before anything reads it (clipping norm)."""

    def update_fn(updates, state, params=None):
        del params
        out = jax.tree.map(lambda u, g: jnp.zeros_like(u) if g == FROZEN else u, updates, labels)
        return out, state

    return optax.GradientTransformation(lambda p: optax.EmptyState(), update_fn)


def scale_by_groups(labels: Any, hp: Hyperparams) -> optax.GradientTransformation:
    """-lr_g(c) * (adam update + wd_g(c) * param) per group g (decoupled AdamW decay);
    "frozen" -> exactly 0.

    One elementwise op per leaf: much smaller graphs (and faster compiles) than one masked
    AdamW per group via `optax.multi_transform`.
    """

    def init_fn(params):
        del params
        return GroupState(count=jnp.zeros((), jnp.int32))

    def update_fn(updates, state, params=None):
        if params is None:
            raise ValueError("scale_by_groups needs the params (decoupled weight decay)")
        c = state.count
        lrs = {g: f(c) for g, f in hp.lr.items()}
        wds = {g: f(c) for g, f in hp.weight_decay.items()}

        def one(u, p, g):
            if g == FROZEN:
                return jnp.zeros_like(u)
            return (-lrs[g] * (u + wds[g] * p)).astype(u.dtype)

        out = jax.tree.map(one, updates, params, labels)
        return out, GroupState(count=optax.safe_int32_increment(c))

    return optax.GradientTransformation(init_fn, update_fn)


# How a global gradient norm is summed, per kernel family (ModelConfig.kernels, see
# unidepth_jax/models/layers.py). XLA:CPU compiles one kernel per leaf reduction (two, with
# the squaring) and a train step takes two such norms (the non-finite guard's and the
# clipping's), so "concat_small" sums every leaf below `_CONCAT_BELOW` elements as one
# concatenated vector: the tiny train step (343 leaves, 2 of them larger) compiles ~3 s faster
# of ~22 s, and the copy is bounded by the small leaves (3 MB there). On GPU/TPU "per_leaf"
# (optax's): each leaf is reduced where its FSDP shard lives, nothing is copied.
GRAD_NORMS = {"cpu": "concat_small", "gpu": "per_leaf", "tpu": "per_leaf"}
_CONCAT_BELOW = 1 << 16


def grad_norm_kind(kernels: str = "auto", backend: str | None = None) -> str:
    """The global-norm method of the kernel family that `kernels` names on `backend`."""
    return GRAD_NORMS[kernel_family(kernels, backend)]


def global_norm(tree: Any, kind: str = "per_leaf") -> jax.Array:
    """sqrt of the sum of squares of every element of `tree`, summed as `kind` says."""
    leaves = jax.tree.leaves(tree)
    if kind == "per_leaf":
        return optax.tree.norm(leaves)
    if kind != "concat_small":
        kinds = sorted(set(GRAD_NORMS.values()))
        raise ValueError(f"unknown global-norm kind {kind!r}: use one of {kinds}")
    small = [jnp.ravel(x) for x in leaves if x.size < _CONCAT_BELOW]
    total = jnp.zeros((), jnp.float32)
    if small:
        v = jnp.concatenate(small)
        total = total + jnp.vdot(v, v)
    for x in leaves:
        if x.size >= _CONCAT_BELOW:
            total = total + jnp.sum(jnp.square(x))
    return jnp.sqrt(total)


def clip_by_global_norm(max_norm: float, kind: str = "per_leaf") -> optax.GradientTransformation:
    """Global-norm clipping as optax's, the norm summed as `kind` says and the clip one product
    per leaf (same state, EmptyState: checkpoints do not depend on the kind)."""

    def update_fn(updates, state, params=None):
        del params
        g_norm = global_norm(updates, kind)
        # One scalar factor, exactly 1 below the threshold: a product, which XLA folds into
        # both consumers of each clipped leaf (Adam's two moments), where optax's per-leaf
        # division is computed once and stored, one more kernel per leaf.
        trigger = g_norm < max_norm
        scale = jnp.where(trigger, 1.0, max_norm / jnp.where(trigger, 1.0, g_norm))
        return jax.tree.map(lambda t: t * scale.astype(t.dtype), updates), state

    return optax.GradientTransformation(lambda p: optax.EmptyState(), update_fn)


def make_optimizer(
    opt_config: Mapping[str, Any], params: Mapping, total_steps: int, kernels: str = "auto"
) -> optax.GradientTransformation:
    """Zero frozen grads -> global-norm clip -> Adam moments (scheduled beta1) -> per-group
    decoupled weight decay and learning rate: AdamW per parameter group as one transform.

    `kernels` (ModelConfig.kernels) picks how the clipping norm is summed (`GRAD_NORMS`).
    """
    labels = param_labels(params)
    hp = hyperparams(opt_config, total_steps, is_dinov2(params))
    chain = [_zero_frozen(labels)]
    if opt_config["clip_norm"]:
        chain.append(clip_by_global_norm(opt_config["clip_norm"], grad_norm_kind(kernels)))
    chain += [
        optax.inject_hyperparams(optax.scale_by_adam)(
            b1=hp.b1, b2=opt_config["b2"], eps=opt_config["eps"]
        ),
        scale_by_groups(labels, hp),
    ]
    return optax.chain(*chain)


def current_lrs(
    opt_config: Mapping[str, Any], count: jax.Array, total_steps: int
) -> dict[str, jax.Array]:
    """{"encoder": lr, "decoder": lr} of update `count` (for logging)."""
    hp = hyperparams(opt_config, total_steps, dinov2=True)
    return {"encoder": hp.lr["enc_decay"](count), "decoder": hp.lr["dec_decay"](count)}


def ema_decay(updates: jax.Array, ema_config: Mapping[str, Any]) -> jax.Array:
    """Official EMA decay of the EMA update that follows `updates` earlier ones.

    0 for the first warmup_updates + 2 updates (the EMA is a copy of the live weights), then
    the ramp tanh((updates - warmup_updates - 1) / tau_updates) * decay
    (docs/official_behaviour.md §6.3).
    """
    n = jnp.asarray(updates, jnp.float32) - ema_config["warmup_updates"] - 1
    return jnp.where(n <= 0, 0.0, jnp.tanh(n / ema_config["tau_updates"]) * ema_config["decay"])


def ema_update(
    ema: Any, params: Any, step: jax.Array, updates: jax.Array, ema_config: Mapping[str, Any]
) -> tuple[Any, jax.Array]:
    """(new EMA params, new update count) after train step `step` (counted before it).

    As the official loop: every `ema_config["every"]` steps, starting at step 0, with the params
    after that step's optimiser update; shadow <- decay * shadow + (1 - decay) * params.
    """
    do = (step % ema_config["every"]) == 0
    decay = ema_decay(updates, ema_config)
    new = jax.tree.map(lambda s, p: jnp.where(do, decay * s + (1 - decay) * p, s), ema, params)
    return new, updates + do.astype(jnp.int32)
