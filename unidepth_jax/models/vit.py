"""DINOv2 ViT encoder as used by UniDepth V1 (docs/official_behaviour.md §1.1).

Parameter tree mirrors the official `pixel_encoder.*` keys: `patch_embed/proj`, `cls_token`,
`pos_embed`, `blocks_{i}/{norm1, attn/qkv, attn/proj, ls1, norm2, mlp/fc1, mlp/fc2, ls2}`.
The official `mask_token`, `register_tokens` and final `norm` are never read by V1 and are
not parameters here (the converter keeps them aside, see keymap.py).
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from unidepth_jax import geometry
from unidepth_jax.config import EncoderConfig
from unidepth_jax.models.layers import (
    LayerNorm,
    LayerScale,
    ParamsWithoutRetrace,
    PlainMlp,
    Policy,
    softmax_attention,
)

# DINOv2 pretraining init (timm ViT): trunc-normal 0.02 for linears.
_init = nn.initializers.truncated_normal(0.02)


class PatchEmbed(nn.Module):
    """Non-overlapping patch x patch convolution: (B, H, W, 3) -> (B, H/p, W/p, C)."""

    embed_dim: int
    patch_size: int
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        p = self.patch_size
        conv = self.policy.conv(
            self.embed_dim, (p, p), strides=(p, p), padding="VALID", kernel_init=_init, name="proj"
        )
        return conv(x)


class Attention(nn.Module):
    """Multi-head self-attention with a fused qkv projection split as (3, heads, head_dim)."""

    num_heads: int
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, t, c = x.shape
        dense = functools.partial(self.policy.dense, kernel_init=_init)
        qkv = dense(3 * c, name="qkv")(x)
        qkv = qkv.reshape(b, t, 3, self.num_heads, c // self.num_heads)
        o = softmax_attention(qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2], self.policy)
        return dense(c, name="proj")(o.reshape(b, t, c))


class Block(nn.Module):
    """Pre-norm transformer block with LayerScale (LayerNorm eps 1e-6)."""

    num_heads: int
    mlp_ratio: float
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c, policy = x.shape[-1], self.policy
        y = Attention(self.num_heads, policy, name="attn")(LayerNorm(epsilon=1e-6, name="norm1")(x))
        x = x + LayerScale(name="ls1")(y)
        ffn = PlainMlp(int(c * self.mlp_ratio), kernel_init=_init, policy=policy, name="mlp")
        y = ffn(LayerNorm(epsilon=1e-6, name="norm2")(x))
        return x + LayerScale(name="ls2")(y)


def interpolate_pos_embed(
    pos_embed: jax.Array, h: int, w: int, offset: float = 0.1, banded: bool = False
) -> jax.Array:
    """Resample the (1, 1+M*M, C) table to an h x w token grid exactly as DINOv2 does.

    PyTorch bicubic (A=-0.75, clamped taps) driven by scale factors (n + offset) / M, which is
    not the same sampling grid as resizing to (h, w) (docs/official_behaviour.md §1.1). The table is
    used unchanged only for an M x M grid on a square input, as the official shortcut.
    """
    n = pos_embed.shape[1] - 1
    m = int(round(math.sqrt(n)))
    if h * w == n and h == w:
        return pos_embed
    cls_pos, grid = pos_embed[:, :1], pos_embed[0, 1:].reshape(m, m, -1)
    wh = geometry.torch_bicubic_weights(m, h, (h + offset) / m)
    ww = geometry.torch_bicubic_weights(m, w, (w + offset) / m)
    grid = geometry.apply_separable(grid[None].astype(jnp.float32), wh, ww, banded)
    return jnp.concatenate([cls_pos, grid.reshape(1, h * w, -1).astype(pos_embed.dtype)], axis=1)


class DinoViT(ParamsWithoutRetrace, nn.Module):
    """DINOv2 ViT returning every block's patch tokens (B, h, w, C) and class token (B, C)."""

    cfg: EncoderConfig
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[list[jax.Array], list[jax.Array]]:
        cfg, policy = self.cfg, self.policy
        b, hh, ww, _ = x.shape
        p = cfg.patch_size
        if hh % p or ww % p:
            raise ValueError(f"ViT input {hh}x{ww} must be a multiple of the patch size {p}")
        h, w = hh // p, ww // p
        tokens = PatchEmbed(cfg.embed_dim, p, policy, name="patch_embed")(x)
        if cfg.freeze_patch_embed:
            # Official training computes the patch embedding under no_grad
            # (docs/official_behaviour.md §1.3).
            tokens = jax.lax.stop_gradient(tokens)
        tokens = tokens.reshape(b, h * w, cfg.embed_dim)
        m = cfg.img_size // p
        cls = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, cfg.embed_dim))
        pos = self.param("pos_embed", _init, (1, 1 + m * m, cfg.embed_dim))
        tokens = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, cfg.embed_dim)), tokens], axis=1)
        tokens = tokens + interpolate_pos_embed(pos, h, w, cfg.interpolate_offset, policy.banded)
        if policy.scan_blocks and cfg.depth > 1 and not self.is_initializing():
            outs = self._scanned_blocks(tokens)
        else:
            outs = []
            block = policy.remat_module(Block)
            for i in range(cfg.depth):
                tokens = block(cfg.num_heads, cfg.mlp_ratio, policy, name=f"blocks_{i}")(tokens)
                outs.append(tokens)
        feats = [t[:, 1:].reshape(b, h, w, cfg.embed_dim) for t in outs]
        return feats, [t[:, 0] for t in outs]

    def _scanned_blocks(self, tokens: jax.Array) -> list[jax.Array]:
        """Every block's output tokens, the blocks run as one lax.scan over stacked params.

        The parameters stay `blocks_{i}` (the official layout the converter and the optimiser
        groups use); they are stacked inside the trace, which costs one copy of the encoder
        weights per call but lets XLA compile one block body instead of `depth`.
        """
        cfg, policy = self.cfg, self.policy
        params = self.variables["params"]
        per_block = [params[f"blocks_{i}"] for i in range(cfg.depth)]
        stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *per_block)
        block = Block(cfg.num_heads, cfg.mlp_ratio, policy, parent=None)

        def body(x: jax.Array, p: dict) -> tuple[jax.Array, jax.Array]:
            y = block.apply({"params": p}, x)
            return y, y

        _, ys = jax.lax.scan(policy.remat_fn(body), tokens, stacked)
        return [ys[i] for i in range(cfg.depth)]
