# What every run shares: the method (loss weights, temperature schedule, per-sequence alignment,
# cube mesh, AdamW with a cosine schedule), the callbacks and the trainer's safety nets, at the
# CPU scale of the embedded synthetic world (docs/design.md section 12): 2800 steps at
# bf16-mixed (on a CPU without bf16 instructions, AVX512-BF16 or AMX, bf16 is emulated and
# slow: add --trainer.precision 32-true), the BatchNorm CNN with the 32-channel neck, the cube with 6 points per edge (M = 6 n^2 - 12 n + 8 = 152 vertices,
# the network's vertex count follows the mesh), 64 px crops, 8 groups x 4 views.
# The runs are small diffs over this file, each starting with the line `base: base.yaml`:
#   demo.yaml    this world and schedule, logged to runs/demo
#   study.yaml   the ablation study's base: a fixed budget, its own data folder, no model picking
#   paper.yaml   DINOv3 ViT-L/16 + LoRA, M = 1016, 256 px crops, 4 GPUs, uCO3D shards
# A diff replaces a list whole unless it gives as many items (then they merge item by item);
# `python train.py fit --config configs/<run>.yaml --print_config` shows the resolved run.
seed_everything: 0

trainer:
  accelerator: cpu
  devices: 1
  precision: bf16-mixed             # bf16 convolutions and matmuls: ~1.8x faster network here
  max_steps: 2800
  max_epochs: -1
  check_val_every_n_epoch: 1        # one epoch = data.epoch_groups / data.groups_per_batch steps
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  plugins:
    - class_path: lightning_canon.training.reliability.AtomicCheckpointIO  # never a truncated checkpoint
  callbacks:
    - class_path: lightning_canon.training.CpuThreads  # a core per loader worker (CPU runs only)
    - class_path: lightning_canon.training.TemperatureSchedule  # tau: its defaults, the paper's
    - class_path: lightning_canon.training.AugmentationSchedule
    - class_path: lightning_canon.training.PnPValidation
    - class_path: lightning_canon.training.CorrespondenceImageLogger
      init_args:
        every_n_steps: 250
        num_images: 4
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # best by held-out Acc@30
      init_args:
        monitor: val/acc30
        mode: max
        save_top_k: 1
        filename: "best-step{step:06d}-acc30{val/acc30:.3f}"
        auto_insert_metric_name: false
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # last.ckpt, for --ckpt_path
      init_args:
        filename: last
        save_top_k: 1
        enable_version_counter: false
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # last-steps.ckpt: a kill loses < 100 steps
      init_args:
        filename: last-steps
        every_n_train_steps: 100
        save_top_k: 1
        enable_version_counter: false
    - class_path: lightning_canon.training.reliability.NonFiniteGuard   # skip NaN/inf steps on all ranks
      init_args:
        max_consecutive: 20
    - class_path: lightning_canon.training.reliability.DataHealthMonitor  # logs data/skipped
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args:
        logging_interval: step

model:
  class_path: lightning_canon.training.CanonModule
  init_args:
    net:
      class_path: lightning_canon.models.CanonNet
      init_args:
        backbone:
          class_path: lightning_canon.models.ConvBackbone
          init_args:
            channels: [32, 64, 96, 128]
            first_stride: 4
            convs_per_stage: 1
            norm: batch              # BatchNorm: a small CNN from scratch learns far faster
        norm: batch                  # (the paper's ViT neck uses GroupNorm, the default)
        decoder_channels: 32         # the neck dominates the network: 32 channels, about 1.3x faster steps
        pool_scales: [1, 2]
        pyramid: native
        mesh_dim: 64
        mesh_depth: 0                # vertex features = norm(query + MLP(xyz)): fastest on the CPU
        mesh_heads: 4
        mesh_ffn: 128
        dropout: 0.0
        embed_dim: 64
        mask_hidden: 32
    aligner:
      class_path: lightning_canon.training.SequenceAligner
      init_args:
        strategy: ransac
        iterations: 100
        sample_size: 4
        inlier_deg: 25.0
        refine_steps: 3
        seed: 0
        start_step: 200            # the PCA frame first, then refined from the predictions
    mesh: cube
    n_per_edge: 6                    # M = 152; the study's mesh sweep (configs/study/) varies it
    corr_weight: 1.0
    mask_weight: 1.0
    mask_band_width: 2
    mask_border: 2
    mask_other_weight: 0.1
    lr: 4.0e-3                       # a small network from scratch (docs/design.md section 12)
    min_lr: 4.0e-4
    lora_lr: 1.0e-5
    weight_decay: 0.05
    fused_optimizer: true            # the fused AdamW kernel (float16 falls back to the for-loop one)
    warmup_steps: 20
    readout: argmax                  # the most probable vertex per pixel, as the paper (docs/design.md section 12)
    pnp_reproj_px: 4.0
    pnp_min_points: 10

data:
  class_path: lightning_canon.data.datamodule.SequenceGroupDataModule
  init_args:
    train_shards: data/synthetic_demo/train-*.tar
    val_shards: data/synthetic_demo/val-*.tar
    mapping_shards: data/synthetic_demo/train-*.tar
    heldout_shards: data/synthetic_demo/heldout-*.tar
    views_per_group: 4
    groups_per_batch: 8
    crop_size: 64
    crop_padding: 0.1
    num_points: 256
    num_workers: 1
    shuffle_buffer: 64
    epoch_groups: 3200               # 400 steps per epoch: validation every 400 steps
    geometric_aug_start_step: 100000 # never within a CPU run (paper: 7500 of ~75k)
    photometric_aug: false           # off for the short CPU schedule (paper: always on)
    pca_alignment: true
    max_eval_groups: 160             # per evaluation loader: 160 sequences x 8 views
    seed: 0
    synthetic:                       # generated on first use (data_prep.synthetic)
      out_dir: data/synthetic_demo
      sequences: 1600                # more instances, fewer frames: less overfitting per step
      frames_per_sequence: 8
      image_size: 96
      seed: 0
      val_fraction: 0.1
      workers: 2
      progress: false
