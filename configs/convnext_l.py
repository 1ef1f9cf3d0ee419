"""UniDepth-C (released V1): ConvNeXt-L encoder, 462x616 network input."""

import ml_collections

from unidepth_jax.train.recipe import official_recipe


def get_config() -> ml_collections.ConfigDict:
    """The official recipe with the released `unidepth-v1-cnvnxtl` architecture."""
    config = official_recipe()
    config.model = dict(
        image_shape=(462, 616),
        encoder=dict(
            kind="convnext",
            stage_depths=(3, 3, 27, 3),
            dims=(192, 384, 768, 1536),
            output_idx=(3, 6, 33, 36),
        ),
        decoder=dict(hidden_dim=512, depths=(3, 2, 1), num_heads=8, expansion=4),
        remat="none",  # a field here, so --config.model.remat=attention|blocks overrides it
    )
    # Without --config.init train.py stops and names this (--config.init=scratch: random).
    config.init_from = (
        "the released UniDepth checkpoint hf://lpiccinelli/unidepth-v1-cnvnxtl (or a local "
        "copy of it). The official run started from an ImageNet-22k ConvNeXt-L, but backbone-"
        "only files are read for DINOv2 only"
    )
    return config
