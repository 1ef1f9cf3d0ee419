"""timm-style ConvNeXt encoder for UniDepth-C (docs/official_behaviour.md §1.2).

Parameter tree mirrors the official `pixel_encoder.*` keys: `stem_0` (4x4/4 conv), `stem_1`
(LayerNorm), `stages_{s}/downsample_{0,1}` (LayerNorm, 2x2/2 conv; stages 1..3 only) and
`stages_{s}/blocks_{b}/{conv_dw, norm, mlp/fc1, mlp/fc2, gamma}`. The unused `mask_token` is
not a parameter. Convolutions are VALID, as the official floor arithmetic requires.
"""

from __future__ import annotations

import flax.linen as nn
import jax

from unidepth_jax.config import EncoderConfig
from unidepth_jax.models.layers import (
    DepthwiseConv,
    LayerNorm,
    ParamsWithoutRetrace,
    PlainMlp,
    Policy,
)

_init = nn.initializers.truncated_normal(0.02)


class ConvNeXtBlock(ParamsWithoutRetrace, nn.Module):
    """Depthwise 7x7 -> LayerNorm(1e-6) -> MLP(4C) -> gamma -> residual, on NHWC maps."""

    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c = x.shape[-1]
        y = DepthwiseConv(7, kernel_init=_init, policy=self.policy, name="conv_dw")(x)
        y = LayerNorm(epsilon=1e-6, name="norm")(y)
        y = PlainMlp(4 * c, kernel_init=_init, policy=self.policy, name="mlp")(y)
        gamma = self.param("gamma", nn.initializers.constant(1e-6), (c,))
        return x + gamma * y


class ConvNeXtStage(nn.Module):
    """Optional LayerNorm + 2x2/2 conv downsampling, then the stage's blocks."""

    dim: int
    depth: int
    downsample: bool
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> list[jax.Array]:
        if self.downsample:
            x = LayerNorm(epsilon=1e-6, name="downsample_0")(x)
            x = self.policy.conv(
                self.dim,
                (2, 2),
                strides=(2, 2),
                padding="VALID",
                kernel_init=_init,
                name="downsample_1",
            )(x)
        outs = []
        block = self.policy.remat_module(ConvNeXtBlock)
        for b in range(self.depth):
            x = block(self.policy, name=f"blocks_{b}")(x)
            outs.append(x)
        return outs


class ConvNeXt(nn.Module):
    """ConvNeXt returning every block's map (NHWC) and its spatial mean as a "class token"."""

    cfg: EncoderConfig
    policy: Policy = Policy()

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[list[jax.Array], list[jax.Array]]:
        cfg, policy = self.cfg, self.policy
        stem = policy.conv(
            cfg.dims[0], (4, 4), strides=(4, 4), padding="VALID", kernel_init=_init, name="stem_0"
        )
        x = stem(x)
        x = LayerNorm(epsilon=1e-6, name="stem_1")(x)
        feats = []
        for s, (dim, depth) in enumerate(zip(cfg.dims, cfg.stage_depths)):
            outs = ConvNeXtStage(dim, depth, s > 0, policy, name=f"stages_{s}")(x)
            feats.extend(outs)
            x = outs[-1]
        return feats, [f.mean(axis=(1, 2)) for f in feats]
