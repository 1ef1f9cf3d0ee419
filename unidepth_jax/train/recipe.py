"""The official V1 training recipe: the experiment-config base that `configs/*.py` extend.

Official behaviour: docs/official_behaviour.md §4-§6. The model's architecture is
`config.py`'s ModelConfig, the data knobs `data/config.py`.

Experiment files start from `official_recipe()` and set their model (and override what they
change), e.g. `configs/vit_l.py` is the recipe plus the ViT-L architecture.
"""

from __future__ import annotations

import ml_collections

from unidepth_jax.data.config import default_data_config


def official_recipe() -> ml_collections.ConfigDict:
    """Every field train.py reads, at the values of the official `train_v1_vitl14.json`."""
    c = ml_collections.ConfigDict()
    c.seed = 13
    c.model = dict()  # set by the experiment file
    c.init = ""  # a converted/official checkpoint or a DINOv2 backbone file to start from
    # What the experiment should start from, named in the refusal when `init` is empty
    # (configs/vit_l.py etc.); "" = random weights are fine (configs/tiny.py). `init=scratch`
    # always means random weights.
    c.init_from = ""
    # Memory preflight (unidepth_jax/train/memory.py): compile the step for the largest shape
    # the shape policy draws and refuse to start if it cannot fit one device.
    # memory_budget_gb > 0 replaces what the device reports (e.g. to plan for a smaller card).
    c.preflight = True
    c.memory_budget_gb = 0.0

    # Data: the official pipeline (per-batch shapes, ContextCrop views,
    # photometric augmentation) on the built-in synthetic scenes; point `data.datasets` at
    # real data (unidepth_jax/data/README.md). Official batch: 8 images = 4 samples x 2 views.
    c.data = default_data_config()
    c.data.global_batch_size = 4
    # Shapes: XLA compiles once per shape, and the official continuous sampler draws a new
    # one almost every step (167 distinct in 200 steps, seed 13). Buckets: the official draw
    # snapped to 6 shapes spanning its ratio and pixel bounds (6 compiles in all).
    # data.shape.mode="continuous" is the official sampler (README, "Training").
    c.data.shape.mode = "buckets"

    c.total_steps = 300_000
    # AdamW (docs/official_behaviour.md §6.2): decoder lr 1e-4, encoder 1e-5, flat for 25 % then
    # cosine to 1e-6. variant "official": as scripts/train.py really trains (one-step schedule lag,
    # beta1 cycled 0.95 -> 0.85 -> 0.95 after a first step at `b1`, DINOv2 no-decay groups decayed
    # from step 2); "textbook": constant `b1`, no decay on norms/biases/embeddings
    # (unidepth_jax/train/optim.py, README "Optimiser").
    c.optimizer = dict(
        variant="official",
        lr=1e-4,
        lr_encoder=1e-5,
        lr_final=1e-6,
        weight_decay=0.1,
        b1=0.9,
        b2=0.999,
        eps=1e-8,
        schedule="official",
        warmup_fraction=0.25,
        warmup_factor=1.0,
        paper_final_factor=0.1,
        clip_norm=1.0,
    )
    # official=True trains with the official broadcast loss forms (how the released weights
    # were trained); the default is the intended per-sample forms (README, "Losses").
    # invariance_stride: 0 = the encoder's feature stride (14 ViT, 16 ConvNeXt); the official
    # code hard-codes 14, wrong for ConvNeXt (a fixed bug; set 14 to reproduce it).
    # depth_camera: the camera whose rays condition the depth module in training and in the
    # trainer's evals. "predicted" is the official training; "gt" is the given-camera oracle
    # (benchmarks/train_ablation.py), the camera head still trained by its own loss.
    c.loss = dict(
        depth_weight=1.0,
        camera_weight=0.25,
        invariance_weight=0.1,
        silog_integrated=0.15,
        official=False,
        invariance_stride=0,
        depth_camera="predicted",
    )
    # EMA every 10 steps, a copy of the live weights for the first warmup_updates + 2 = 7502
    # updates (docs/official_behaviour.md §6.3).
    c.ema = dict(every=10, warmup_updates=7500, tau_updates=2000, decay=0.995)
    c.grad_accum_steps = 2
    # The official run uses fp16 autocast; here bf16 matmul operands with float32 params.
    c.compute_dtype = "bfloat16"
    c.mesh = dict(data=-1, fsdp=1)
    c.max_nonfinite_streak = 20

    c.log_every = 50
    c.eval_every = 1000
    c.eval_images = 200
    c.eval_batch_size = 1
    c.eval_ema = True
    c.checkpoint_every = 1000
    c.keep_checkpoints = 3
    c.async_checkpoints = True
    # Multi-host (jax.distributed): enabled=True with empty fields auto-detects the cluster
    # (Cloud TPU, Slurm, ...); otherwise give the coordinator "host:port", the number of
    # processes and this process's id. heartbeat_timeout_s: how long the others wait for a
    # dead process before they abort too (then restart all; the run resumes).
    c.distributed = dict(
        enabled=False,
        coordinator_address="",
        num_processes=0,
        process_id=-1,
        heartbeat_timeout_s=100,
    )
    return c
