"""UniDepth V1 with a DINOv2 ViT-S/14 encoder (official factory; no released weights)."""

import ml_collections

from unidepth_jax.train.recipe import official_recipe


def get_config() -> ml_collections.ConfigDict:
    """ViT-S/14 encoder with the released decoder."""
    config = official_recipe()
    config.model = dict(
        image_shape=(462, 616),
        encoder=dict(
            kind="vit",
            embed_dim=384,
            depth=12,
            num_heads=6,
            mlp_ratio=4.0,
            patch_size=14,
            img_size=518,
            output_idx=(3, 6, 9, 12),
        ),
        decoder=dict(hidden_dim=512, depths=(3, 2, 1), num_heads=8, expansion=4),
        remat="none",  # a field here, so --config.model.remat=attention|blocks overrides it
    )
    # Without --config.init train.py stops and names this (--config.init=scratch: random).
    config.init_from = (
        "the DINOv2 ViT-S/14 backbone dinov2_vits14_pretrain.pth "
        "(https://dl.fbaipublicfiles.com/dinov2/dinov2_vits14/dinov2_vits14_pretrain.pth, "
        "github.com/facebookresearch/dinov2; the decoder starts fresh)"
    )
    return config
