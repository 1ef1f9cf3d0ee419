"""UniDepth-V (released V1): DINOv2 ViT-L/14 encoder, 462x616 network input."""

import ml_collections

from unidepth_jax.train.recipe import official_recipe


def get_config() -> ml_collections.ConfigDict:
    """The official recipe with the released `unidepth-v1-vitl14` architecture."""
    config = official_recipe()
    config.model = dict(
        image_shape=(462, 616),
        encoder=dict(
            kind="vit",
            embed_dim=1024,
            depth=24,
            num_heads=16,
            mlp_ratio=4.0,
            patch_size=14,
            img_size=518,
            output_idx=(5, 12, 18, 24),
        ),
        decoder=dict(hidden_dim=512, depths=(3, 2, 1), num_heads=8, expansion=4),
        # Recompute the attention matrices in the backward pass: the recipe's step (8 images,
        # 2 accumulation steps, largest bucket 700x462) then needs 30.5 GiB on one device
        # instead of 81.5 (compiled on CPU; README "Memory"), so it fits an 80 GB card.
        remat="attention",
    )
    # Without --config.init train.py stops and names this (--config.init=scratch: random).
    config.init_from = (
        "the DINOv2 ViT-L/14 backbone dinov2_vitl14_pretrain.pth (as the official run; "
        "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitl14/dinov2_vitl14_pretrain.pth, "
        "github.com/facebookresearch/dinov2; the decoder starts fresh), or the released "
        "UniDepth checkpoint hf://lpiccinelli/unidepth-v1-vitl14 to fine-tune it"
    )
    return config
