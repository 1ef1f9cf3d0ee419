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

import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import traverse_util

VARIANTS = ("official", "textbook")
GROUPS = ("enc_decay", "enc_no_decay", "dec_decay", "dec_no_decay")
# The official beta1 cycle (hard-coded in scripts/train.py; `cycle_betas` defaults to true).
B1_CYCLE = (0.95, 0.85, 0.95)

# Official no-decay keywords, decoder and DINOv2 encoder (docs/official_behaviour.md §6.1).
_NO_DECAY_WORDS = ("latents_pos", "level_embeds", "cls_token", "pos_embed")
# Flax leaf names of the official ".bias", ".gamma" (LayerScale / ConvNeXt) and LN weights.
_NO_DECAY_LEAVES = ("bias", "gamma", "scale")


def param_group(path: tuple[str, ...], value: Any) -> str:
    """Group label of one param: (enc|dec)_(decay|no_decay), or "frozen"."""
    part = "enc" if path[0] == "pixel_encoder" else "dec"
    if part == "enc" and "patch_embed" in path:
        return "frozen"  # official: patch embedding under no_grad, requires_grad=False
    name = "/".join(path)
    no_decay = (
        jnp.ndim(value) <= 1
        or path[-1] in _NO_DECAY_LEAVES
        or any(w in name for w in _NO_DECAY_WORDS)
    )
    return f"{part}_{'no_decay' if no_decay else 'decay'}"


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


def _warmup_steps(o: Mapping[str, Any], total_steps: int) -> int:
    return int(round(o["warmup_fraction"] * total_steps))


def lr_schedule(
    base: float, o: Mapping[str, Any], total_steps: int, warmup_factor: float | None = None
) -> optax.Schedule:
    """Learning-rate array of one group, indexed by schedule entry.

    official: from base * warmup_factor to base over `warmup_fraction` of the steps (factor
    1.0 = flat, as the shipped recipe), then cosine to `lr_final` (absolute, all groups).
    paper: flat until `warmup_fraction` (0.3) of the steps, then cosine to base * 0.1.
    """
    factor = o["warmup_factor"] if warmup_factor is None else warmup_factor
    warm = _warmup_steps(o, total_steps)
    if o["schedule"] == "official":
        return schedule_array(base * factor, base, o["lr_final"], warm, total_steps)
    if o["schedule"] == "paper":
        return schedule_array(base, base, base * o["paper_final_factor"], warm, total_steps)
    if o["schedule"] == "constant":
        return optax.constant_schedule(base)
    raise ValueError(
        f"unknown optimizer.schedule {o['schedule']!r}: use 'official', 'paper' or 'constant'"
    )


def b1_schedule(o: Mapping[str, Any], total_steps: int) -> optax.Schedule:
    """The official beta1 array: 0.95 -> 0.85 over the warm-up, cosine back to 0.95."""
    return schedule_array(*B1_CYCLE, _warmup_steps(o, total_steps), total_steps)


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


def hyperparams(o: Mapping[str, Any], total_steps: int, dinov2: bool) -> Hyperparams:
    """Per-group lr and weight decay, and beta1, as functions of the update count."""
    variant = o.get("variant", "official")
    if variant not in VARIANTS:
        raise ValueError(f"unknown optimizer.variant {variant!r}: use one of {VARIANTS}")
    wd = float(o["weight_decay"])
    if variant == "textbook":
        enc = lr_schedule(o["lr_encoder"], o, total_steps)
        dec = lr_schedule(o["lr"], o, total_steps)
        lr = {"enc_decay": enc, "enc_no_decay": enc, "dec_decay": dec, "dec_no_decay": dec}
        decay = {g: _const(wd if g.endswith("_decay") and "no_" not in g else 0.0) for g in GROUPS}
        return Hyperparams(lr, decay, _const(o["b1"]))
    # Encoder groups define their own initial lr (no warm-up factor); decoder groups do not.
    enc = _lagged(o["lr_encoder"], lr_schedule(o["lr_encoder"], o, total_steps, 1.0))
    dec = _lagged(o["lr"], lr_schedule(o["lr"], o, total_steps))
    lr = {"enc_decay": enc, "enc_no_decay": enc, "dec_decay": dec, "dec_no_decay": dec}
    decay = {
        "enc_decay": _const(wd),
        "enc_no_decay": _lagged(0.0, _const(wd)) if dinov2 else _const(0.0),
        "dec_decay": _const(wd),
        "dec_no_decay": _const(0.0),
    }
    return Hyperparams(lr, decay, _lagged(o["b1"], b1_schedule(o, total_steps)))


class GroupState(NamedTuple):
    """Update count for the per-group schedules."""

    count: jax.Array


def _zero_frozen(labels: Any) -> optax.GradientTransformation:
    """Frozen params have no gradient: zero it before anything reads it (clipping norm)."""

    def update_fn(updates, state, params=None):
        del params
        out = jax.tree.map(lambda u, g: jnp.zeros_like(u) if g == "frozen" else u, updates, labels)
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
            if g == "frozen":
                return jnp.zeros_like(u)
            return (-lrs[g] * (u + wds[g] * p)).astype(u.dtype)

        out = jax.tree.map(one, updates, params, labels)
        return out, GroupState(count=optax.safe_int32_increment(c))

    return optax.GradientTransformation(init_fn, update_fn)


def make_optimizer(
    o: Mapping[str, Any], params: Mapping, total_steps: int
) -> optax.GradientTransformation:
    """Zero frozen grads -> global-norm clip -> Adam moments (scheduled beta1) -> per-group
    decoupled weight decay and learning rate: AdamW per parameter group as one transform."""
    labels = param_labels(params)
    hp = hyperparams(o, total_steps, is_dinov2(params))
    chain = [_zero_frozen(labels)]
    if o["clip_norm"]:
        chain.append(optax.clip_by_global_norm(o["clip_norm"]))
    chain += [
        optax.inject_hyperparams(optax.scale_by_adam)(b1=hp.b1, b2=o["b2"], eps=o["eps"]),
        scale_by_groups(labels, hp),
    ]
    return optax.chain(*chain)


def current_lrs(o: Mapping[str, Any], count: jax.Array, total_steps: int) -> dict[str, jax.Array]:
    """{"encoder": lr, "decoder": lr} of update `count` (for logging)."""
    hp = hyperparams(o, total_steps, dinov2=True)
    return {"encoder": hp.lr["enc_decay"](count), "decoder": hp.lr["dec_decay"](count)}


def ema_decay(updates: jax.Array, e: Mapping[str, Any]) -> jax.Array:
    """Official EMA decay of the EMA update that follows `updates` earlier ones.

    0 for the first warmup_updates + 2 updates (the EMA is a copy of the live weights), then
    the ramp tanh((updates - warmup_updates - 1) / tau_updates) * decay
    (docs/official_behaviour.md §6.3).
    """
    n = jnp.asarray(updates, jnp.float32) - e["warmup_updates"] - 1
    return jnp.where(n <= 0, 0.0, jnp.tanh(n / e["tau_updates"]) * e["decay"])


def ema_update(
    ema: Any, params: Any, step: jax.Array, updates: jax.Array, e: Mapping[str, Any]
) -> tuple[Any, jax.Array]:
    """(new EMA params, new update count) after train step `step` (counted before it).

    As the official loop: every `e["every"]` steps, starting at step 0, with the params after
    that step's optimiser update; shadow <- decay * shadow + (1 - decay) * params.
    """
    do = (step % e["every"]) == 0
    decay = ema_decay(updates, e)
    new = jax.tree.map(lambda s, p: jnp.where(do, decay * s + (1 - decay) * p, s), ema, params)
    return new, updates + do.astype(jnp.int32)
