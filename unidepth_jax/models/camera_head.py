"""Camera head: class-token prompts attend to the encoder features and emit K.

Official behaviour: docs/official_behaviour.md §1.8.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from unidepth_jax import geometry
from unidepth_jax.models.layers import (
    AttentionBlock,
    Dense,
    LayerNorm,
    ParamsWithoutRetrace,
    Policy,
    PreNormMlp,
    gelu,
)


class CameraHead(ParamsWithoutRetrace, nn.Module):
    """Four camera tokens -> raw outputs (B, 4) for (fx, fy, cx, cy).

    `tokens` (B, 4, D) are the adapted class tokens (already stop-gradient'ed by the caller),
    `features` (B, 4N, D) the adapted level tokens and `pos` (B, 4N, D) = sine + level
    embedding, added to the features before the input MLP.
    """

    hidden_dim: int
    num_heads: int
    expansion: int = 4
    depth: int = 2
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, features: jax.Array, tokens: jax.Array, pos: jax.Array) -> jax.Array:
        d, policy = self.hidden_dim, self.policy
        t = LayerNorm(epsilon=1e-5, name="cls_project_0")(tokens)
        t = gelu(policy.dense(d // 2, name="cls_project_1")(t))
        t = policy.dense(d, name="cls_project_3")(t)
        s = PreNormMlp(2, policy=policy, name="in_features")(features + pos)
        # The camera tokens are part of their own cross-attention context.
        ctx = jnp.concatenate([s, t], axis=1)
        q_pos = self.param("latents_pos", nn.initializers.normal(1.0), (1, 4, d))
        q_pos = jnp.broadcast_to(q_pos, t.shape)
        block = policy.remat_module(AttentionBlock)
        t = block(1, self.expansion, policy=policy, name="aggregate")(t, ctx, q_pos)
        for i in range(self.depth):
            t = block(self.num_heads, self.expansion, policy=policy, name=f"layers_{i}")(
                t, None, q_pos
            )
        # float32 out: the raw values are exponentiated into focal lengths.
        return PreNormMlp(2, out_dim=1, policy=policy, f32_out=True, name="out")(t)[..., 0]


class GridCameraHead(nn.Module):
    """Level tokens read position by position -> raw outputs (B, 4); not an official head.

    `features` is a list of (B, N, D) level tokens on the row-major token `grid`, `tokens`
    (B, L, D) the adapted class tokens. Each level is resized to `out_grid` (so every input
    shape gives the same read-out), narrowed to `width` channels and flattened; an MLP maps
    the lot to the four raw camera values. The attention head pools tokens with weights that
    start uniform, averaging away where in the image a cue sits; a field-of-view cue is
    positional (docs/camera_learning.md section 13). The last layer starts at zero: every
    image begins at f = max(H, W)/2 and the principal point at the centre.
    """

    out_grid: tuple[int, int] = (4, 4)
    width: int = 16
    hidden: int = 256
    policy: Policy = Policy()

    @nn.compact
    def __call__(
        self, features: list[jax.Array], tokens: jax.Array, grid: tuple[int, int]
    ) -> jax.Array:
        policy = self.policy
        b = tokens.shape[0]
        parts = []
        for i, x in enumerate(features):
            x = geometry.flat_resize(x, grid, self.out_grid, True, policy.banded)
            x = LayerNorm(epsilon=1e-5, name=f"norm_{i}")(x)
            parts.append(policy.dense(self.width, name=f"narrow_{i}")(x).reshape(b, -1))
        t = LayerNorm(epsilon=1e-5, name="norm_tokens")(tokens)
        parts.append(policy.dense(self.width, name="narrow_tokens")(t).reshape(b, -1))
        h = gelu(policy.dense(self.hidden, name="hidden")(jnp.concatenate(parts, axis=-1)))
        out = Dense(4, kernel_init=nn.initializers.zeros, name="out")
        return out(h.astype(jnp.float32))


def intrinsics_from_raw(raw: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """K (B, 3, 3) in network pixels: f = exp(o) * max(H, W)/2, c = sigmoid(o) * (W, H)."""
    h, w = hw
    half = max(h, w) / 2
    fx = jnp.exp(raw[:, 0]) * half
    fy = jnp.exp(raw[:, 1]) * half
    cx = jax.nn.sigmoid(raw[:, 2]) * w
    cy = jax.nn.sigmoid(raw[:, 3]) * h
    zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
    return jnp.stack(
        [
            jnp.stack([fx, zero, cx], -1),
            jnp.stack([zero, fy, cy], -1),
            jnp.stack([zero, zero, one], -1),
        ],
        axis=1,
    )
