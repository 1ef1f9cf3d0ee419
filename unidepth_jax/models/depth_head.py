"""Depth head: camera-prompted latents decoded in three stages (docs/official_behaviour.md §1.9)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from unidepth_jax import geometry
from unidepth_jax.config import DecoderConfig
from unidepth_jax.models.layers import (
    AttentionBlock,
    ConvUpsample,
    LayerNorm,
    Policy,
    PreNormMlp,
    gelu,
)


class SHEmbedding(nn.Module):
    """Spherical-harmonics embedding (SHE) of unit rays: SH up to `degree`, then an MLP.

    rays (..., 3) -> (..., out_dim). The MLP's LayerNorm normalises across all (degree+1)^2
    harmonics, the constant Y_00 channel included, as the official `project_rays*`.
    """

    out_dim: int
    degree: int = 8
    expansion: int = 4
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, rays: jax.Array, harmonics: jax.Array | None = None) -> jax.Array:
        """`harmonics`: the rays' SH when the caller computed them (several embeddings at once)."""
        sh = geometry.spherical_harmonics(rays, self.degree) if harmonics is None else harmonics
        x = LayerNorm(epsilon=1e-5, name="norm")(sh)
        x = gelu(self.policy.dense(int(sh.shape[-1] * self.expansion), name="proj1")(x))
        return self.policy.dense(self.out_dim, name="proj2")(x)


class DepthHead(nn.Module):
    """Levels + rays -> (D8, D4, D2) metric depth maps (NHWC, 1 channel) and F16.

    features: list of 4 (B, N, D) level tokens on the `grid` (h, w); rays: (B, H, W, 3) unit
    rays at network resolution; pos: (B, 4N, D) sine encoding, lvl: (B, 4N, D) level embedding.
    Returns D8 (B, 2h, 2w, 1), D4 (B, 4h, 4w, 1), D2 (B, 8h, 8w, 1) and F16 (B, h, w, D).
    """

    cfg: DecoderConfig
    policy: Policy = Policy()

    @nn.compact
    def __call__(
        self,
        features: list[jax.Array],
        rays: jax.Array,
        pos: jax.Array,
        lvl: jax.Array,
        grid: tuple[int, int],
    ) -> tuple[list[jax.Array], jax.Array]:
        cfg, policy = self.cfg, self.policy
        d, heads, e = cfg.hidden_dim, cfg.num_heads, cfg.expansion
        h, w = grid
        b = rays.shape[0]
        levels = ((1, "project_rays16"), (2, "project_rays8"), (4, "project_rays4"))
        r = [
            geometry.resize_bilinear(rays, (s * h, s * w), antialias=True, banded=policy.banded)
            for s, _ in levels
        ]
        r = [geometry.normalize(v).reshape(b, -1, 3) for v in r]
        # The three levels' harmonics in one pass: XLA compiles each distinct fusion on its own,
        # and one SH graph instead of three is ~5 % fewer kernels in the whole ViT-S infer.
        sh = geometry.spherical_harmonics(jnp.concatenate(r, axis=1), SHEmbedding.degree)
        sh = jnp.split(sh, np.cumsum([v.shape[1] for v in r])[:-1], axis=1)
        e16, e8, e4 = (
            SHEmbedding(d // s, expansion=e, policy=policy, name=name)(v, x)
            for (s, name), v, x in zip(levels, r, sh)
        )

        z = policy.dense(d, name="features_channel_cat")(jnp.concatenate(features, axis=-1))
        z = PreNormMlp(2, policy=policy, name="to_latents")(z)
        ctx = jnp.concatenate(features, axis=1)
        block = policy.remat_module(AttentionBlock)
        z = block(1, e, policy=policy, name="aggregate_16")(z, ctx, None, pos + lvl)
        z = block(1, e, policy=policy, name="prompt_camera")(z, e16)
        for i in range(cfg.depths[0]):
            z = block(heads, e, policy=policy, name=f"layers_16_{i}")(z, None, e16)
        f16 = z.reshape(b, h, w, d)

        outs = []
        y, e_cur, size, width = z, e16, (h, w), d
        for stage, (name, e_next) in enumerate((("8", e8), ("4", e4), ("2", None))):
            up = ConvUpsample(e, eps=cfg.upsampler_ln_eps, policy=policy, name=f"up{name}")
            y = up((y + e_cur).reshape(b, size[0], size[1], width))
            size, width = (2 * size[0], 2 * size[1]), width // 2
            # The stage output is read before that stage's attention blocks.
            # float32 out: log-depth, exponentiated below.
            out = policy.conv(1, (3, 3), True, padding=((1, 1), (1, 1)), name=f"out{name}")
            outs.append(out(y))
            y = y.reshape(b, size[0] * size[1], width)
            if e_next is not None:
                for i in range(cfg.depths[stage + 1]):
                    n = heads // 2 ** (stage + 1)
                    blk = block(n, e, mixing="heads", policy=policy, name=f"layers_{name}_{i}")
                    y = blk(y, None, e_next)
                e_cur = e_next
        depths = [jnp.exp(jnp.clip(o, -10.0, 10.0)) for o in outs]
        return depths, f16
