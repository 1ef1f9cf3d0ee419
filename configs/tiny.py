"""Tiny UniDepth V1 for CPU: tests, the README demo and laptop training on synthetic scenes.

python train.py --config=configs/tiny.py --workdir=/tmp/tiny
python train.py --config=configs/tiny.py --workdir=/tmp/tiny --config.total_steps=200
"""

import ml_collections

from unidepth_jax.data.config import dataset_entry
from unidepth_jax.train.recipe import official_recipe


def get_config() -> ml_collections.ConfigDict:
    """The official recipe, shortened, on a ~1M-parameter ViT (the `tiny_a` fixture sizes)."""
    config = official_recipe()
    config.seed = 0
    config.model = dict(
        image_shape=(56, 70),
        encoder=dict(
            kind="vit",
            embed_dim=64,
            depth=5,
            num_heads=2,
            mlp_ratio=4.0,
            patch_size=14,
            img_size=518,
            output_idx=(1, 2, 4, 5),
        ),
        # The grid camera head, not the official attention head: trained from scratch, the
        # attention head predicts one camera for every image (docs/camera_learning.md §13).
        decoder=dict(hidden_dim=64, depths=(2, 1, 1), num_heads=8, expansion=4, camera_head="grid"),
        remat="none",  # a field here, so --config.model.remat=... overrides it
        camera_stop_gradient=True,  # False: the "no stop-gradient" ablation
    )

    # Data: the built-in synthetic rooms and streets at one network shape (one compile), with
    # balls and oblique views, the field-of-view cues a small network can read (§11-13).
    size = (96, 128)
    cues = dict(image_size=size, spheres=6, oblique_deg=(30.0, 60.0))
    config.data.datasets = [
        dataset_entry("synthetic", scene="indoor", num_samples=20000, **cues),
        dataset_entry("synthetic", scene="outdoor", num_samples=20000, **cues),
    ]
    config.data.eval_datasets = [
        dataset_entry("synthetic", scene="indoor", split="val", num_samples=64, **cues),
        dataset_entry("synthetic", scene="outdoor", split="val", num_samples=64, **cues),
    ]
    # Crops of 0.8-1.25x instead of the recipe's 0.5-2x: the two views still differ
    # geometrically (the invariance loss), and the camera head learns (§13).
    config.data.augment.random_scale = 1.25
    config.data.seed = 0
    config.data.global_batch_size = 4  # samples; x2 views = 8 images per step
    config.data.shape.mode = "fixed"
    config.data.shape.fixed_shapes = ((56, 70),)

    # A short run from scratch (no DINOv2 init): 10x the official learning rates, the EMA
    # schedule rescaled (official: 7500 / 2000 updates), float32, no accumulation.
    config.total_steps = 2000
    config.optimizer.lr = 1e-3
    config.optimizer.lr_encoder = 1e-4
    config.ema.warmup_updates = 50
    config.ema.tau_updates = 20
    # A 50-update (500-step) window instead of the official ~200 updates: that one averaged
    # over the whole of this run while the network was still improving, and lost 2.2 SI_log
    # and 0.034 delta1 over three seeds (docs/camera_learning.md §17).
    config.ema.decay = 0.98
    config.grad_accum_steps = 1
    config.compute_dtype = "float32"

    config.log_every = 25
    config.eval_every = 500
    config.eval_images = 64
    config.eval_batch_size = 16
    config.checkpoint_every = 250
    return config
