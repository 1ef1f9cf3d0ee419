"""The UniDepth V1 network: encoder + decoder on a normalised NHWC batch.

Official behaviour: docs/official_behaviour.md §1, §4.1.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from unidepth_jax import geometry
from unidepth_jax.config import ModelConfig
from unidepth_jax.models import layers
from unidepth_jax.models.convnext import ConvNeXt
from unidepth_jax.models.decoder import Decoder
from unidepth_jax.models.vit import DinoViT


class UniDepthNet(nn.Module):
    """Normalised image (B, H, W, 3) -> camera, multi-scale depth, points, depth features.

    Output dict: `intrinsics` (B, 3, 3) predicted K in network pixels; `rays` (B, H, W, 3) and
    `angles` (B, H, W, 2) of that K; `depths` [D8, D4, D2] NHWC; `depth` (B, H, W) the mean of
    the three maps resized to (H, W); `points` (B, H, W, 3) from the predicted camera;
    `depth_features` (B, h, w, D). With `rays` given, the depth head is conditioned on them.
    `policy` overrides the one the config implies (`layers.policy_for`), e.g. to force a kernel.
    """

    cfg: ModelConfig
    policy: layers.Policy | None = None

    @nn.compact
    def __call__(self, image: jax.Array, rays: jax.Array | None = None) -> dict[str, jax.Array]:
        cfg = self.cfg
        policy = self.policy or layers.policy_for(cfg)
        if image.ndim != 4 or image.shape[-1] != 3:
            raise ValueError(f"UniDepthNet expects (B, H, W, 3), got {image.shape}")
        hw = tuple(image.shape[1:3])
        if cfg.encoder.kind == "vit":
            feats, cls = DinoViT(cfg.encoder, policy, name="pixel_encoder")(image)
        else:
            feats, cls = ConvNeXt(cfg.encoder, policy, name="pixel_encoder")(image)
        if cfg.encoder.is_dino:
            feats = [f + c[:, None, None, :] for f, c in zip(feats, cls)]
        out = Decoder(cfg, policy, name="pixel_decoder")(feats, cls, hw, rays)
        depth = sum(
            geometry.resize_bilinear(d, hw, antialias=True, banded=policy.banded)
            for d in out["depths"]
        )
        depth = depth / 3.0
        out["depth"] = depth[..., 0]
        out["points"] = geometry.spherical_zbuffer_to_euclidean(out["angles"], out["depth"])
        return out


def init_params(cfg: ModelConfig, rng: jax.Array, batch: int = 1) -> dict:
    """Fresh parameters (official init scheme) for `cfg` at its network image shape."""
    return _init_fn(cfg, batch)(rng)


@functools.lru_cache(maxsize=8)
def _init_fn(cfg: ModelConfig, batch: int) -> Callable[[jax.Array], dict]:
    """The jitted init of `cfg`, built once per config: one compile instead of hundreds of
    eager op-by-op dispatches (~30x faster), and none for a second call with another rng."""
    shape = (batch, *cfg.image_shape, 3)  # no array captured: it may be built under a trace
    return jax.jit(lambda r: UniDepthNet(cfg).init(r, jnp.zeros(shape, jnp.float32))["params"])
