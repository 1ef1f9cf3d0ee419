"""The V1 decoder: level aggregation, embeddings, camera head and depth head.

Official behaviour: docs/official_behaviour.md §1.7-1.9.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from unidepth_jax import geometry
from unidepth_jax.config import ModelConfig
from unidepth_jax.models.camera_head import CameraHead, GridCameraHead, intrinsics_from_raw
from unidepth_jax.models.depth_head import DepthHead
from unidepth_jax.models.layers import LayerNorm, ListAdapter, ParamsWithoutRetrace, Policy, gelu


def level_ranges(output_idx: tuple[int, ...]) -> list[tuple[int, int]]:
    """Half-open block ranges max-pooled into each level: (0, d0), (d0, d1), ..."""
    starts = (0, *output_idx[:-1])
    return list(zip(starts, output_idx))


def common_grid(shapes: list[tuple[int, int]]) -> tuple[int, int]:
    """The grid every level is resampled to: the second smallest distinct level shape."""
    distinct = sorted(set(shapes), reverse=True)
    return distinct[-2] if len(distinct) > 1 else distinct[0]


class Decoder(ParamsWithoutRetrace, nn.Module):
    """Encoder outputs -> predicted K, its rays, [D8, D4, D2] and the depth features F16.

    feats: per-block NHWC maps (class tokens already added for DINO encoders); cls: per-block
    (B, C) tokens; hw: network input size. With `rays` (B, H, W, 3) given (known camera), the
    depth head is conditioned on them instead of the predicted camera's rays.
    """

    cfg: ModelConfig
    policy: Policy = Policy()

    @nn.compact
    def __call__(
        self,
        feats: list[jax.Array],
        cls: list[jax.Array],
        hw: tuple[int, int],
        rays: jax.Array | None = None,
    ) -> dict[str, jax.Array]:
        cfg, policy = self.cfg.decoder, self.policy
        d = cfg.hidden_dim
        b = feats[0].shape[0]
        ranges = level_ranges(self.cfg.encoder.output_idx)
        levels = []
        for a, z in ranges:
            lvl = feats[a]
            for f in feats[a + 1 : z]:
                lvl = jnp.maximum(lvl, f)
            levels.append(lvl)
        shapes = [tuple(x.shape[1:3]) for x in levels]
        if self.cfg.quirk_sorted_token_grid:
            # Official bug: each level's (h, w) is sorted, so portrait grids are read as (w, h).
            shapes = [tuple(sorted(s)) for s in shapes]
        grid = common_grid(shapes)
        n = grid[0] * grid[1]
        flat = [
            geometry.flat_resize(x.reshape(b, -1, x.shape[-1]), s, grid, True, policy.banded)
            for x, s in zip(levels, shapes)
        ]
        features = ListAdapter(d, policy, name="input_adapter")(flat)

        # Camera prompts: class tokens of the last four blocks, last block first, detached.
        sg = jax.lax.stop_gradient if self.cfg.camera_stop_gradient else (lambda t: t)
        toks = [sg(cls[len(cls) - 1 - j]) for j in range(len(ranges))]
        toks = jnp.stack(ListAdapter(d, policy, name="token_adapter")(toks), axis=1)

        lvl_emb = self.param("level_embeds", nn.initializers.normal(1.0), (len(ranges), d))
        lvl_emb = policy.dense(d, name="level_embed_layer_0")(lvl_emb)
        lvl_emb = policy.dense(d, name="level_embed_layer_2")(gelu(lvl_emb))
        lvl_emb = LayerNorm(epsilon=1e-5, name="level_embed_layer_3")(lvl_emb)
        lvl = jnp.broadcast_to(jnp.repeat(lvl_emb, n, axis=0)[None], (b, len(ranges) * n, d))
        pe = geometry.sine_position_encoding(grid[0], grid[1], d // 2).reshape(n, d)
        pos = jnp.broadcast_to(jnp.tile(jnp.asarray(pe), (len(ranges), 1))[None], lvl.shape)

        if cfg.camera_head == "grid":  # where each token sits is its place in the read-out
            raw = GridCameraHead(cfg.camera_grid, policy=policy, name="camera_grid")(
                features, toks, grid
            )
        else:
            cam_pos = pos + lvl
            if cfg.camera_pos_scale != 1.0:  # a from-scratch option; 1.0 is the official graph
                cam_pos = cam_pos * cfg.camera_pos_scale
            raw = CameraHead(d, cfg.num_heads, cfg.expansion, policy=policy, name="camera_layer")(
                jnp.concatenate(features, axis=1), toks, cam_pos
            )
        K = intrinsics_from_raw(raw, hw)
        rays_pred, angles_pred = geometry.generate_rays(K, hw)
        cond = rays_pred if rays is None else rays
        # Rays condition the depth head but receive no gradient from it (official detach).
        depths, f16 = DepthHead(cfg, policy, name="depth_layer")(features, sg(cond), pos, lvl, grid)
        return {
            "intrinsics": K,
            "camera_raw": raw,
            "depths": depths,
            "depth_features": f16,
            "rays": rays_pred,
            "angles": angles_pred,
        }
