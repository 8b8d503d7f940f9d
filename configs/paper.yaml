# The paper's run: DINOv3 ViT-L/16 + LoRA, M = 1016 cube, 256 crops, K = 4 views, 8 sequences per
# GPU on 4 GPUs (effective 32), bf16-mixed, 15 epochs (~75k steps), uCO3D shards.
# Validated where labels exist: Pascal3D+ val (val/acc30, through the per-category convention
# mapping fitted on Pascal3D+ train), plus uCO3D val sequences, unlabelled (val/view_agree30).
#   export DINOV3_WEIGHTS=/path/to/dinov3_vitl16_pretrain_lvd1689m-8aa4cbdd.pth  # Meta's file, or a
#                                                    # save_pretrained folder (README: DINOv3 weights)
#   export UCO3D_SHARDS=/path/to/uco3d_shards        # train-*.tar, val-*.tar from data_prep.uco3d
#   export PASCAL3D_SHARDS=/path/to/pascal3d_shards  # train/, val/ from data_prep.benchmarks
#   python train.py fit --config configs/paper.yaml [--config configs/ablations/<row>.yaml]
# Every command, from a download: docs/uco3d.md, "From a download to the paper's run".
seed_everything: 0

trainer:
  accelerator: gpu
  strategy: ddp
  devices: 4
  num_nodes: 1
  precision: bf16-mixed
  max_epochs: 15
  check_val_every_n_epoch: 1
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  plugins:
    - class_path: lightning_canon.training.reliability.AtomicCheckpointIO  # never a truncated checkpoint
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs
        name: paper
    - class_path: lightning.pytorch.loggers.WandbLogger
      init_args:
        offline: true
        save_dir: runs/paper
        project: lightning_canon
        name: paper
  callbacks:
    - class_path: lightning_canon.training.TemperatureSchedule
      init_args:
        boundaries: [0.3, 0.8]
        values: [0.2, 0.17, 0.13, 0.1]
    - class_path: lightning_canon.training.AugmentationSchedule
    - class_path: lightning_canon.training.PnPValidation
    - class_path: lightning_canon.training.CorrespondenceImageLogger
      init_args:
        every_n_steps: 1000
        num_images: 4
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # best by held-out Acc@30
      init_args:
        monitor: val/acc30
        mode: max
        save_top_k: 2
        filename: "best-step{step:07d}-acc30{val/acc30:.3f}"
        auto_insert_metric_name: false
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # last.ckpt, for --ckpt_path
      init_args:
        filename: last
        save_top_k: 1
        enable_version_counter: false
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # last-steps.ckpt: a kill loses < 1000 steps
      init_args:
        filename: last-steps
        every_n_train_steps: 1000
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
          class_path: lightning_canon.models.DINOv3Backbone
          init_args:
            weights: ${oc.env:DINOV3_WEIGHTS}
            layers: [6, 14, 18, 23]
            lora_rank: 8
            lora_alpha: 8.0
            lora_dropout: 0.1
            lora_targets: [q_proj, v_proj]
            freeze: true
        num_vertices: 1016           # must equal the mesh's M (cube n_per_edge 14)
        decoder_channels: 512
        pool_scales: [1, 2, 3, 6]
        pyramid: vit
        mesh_dim: 512
        mesh_depth: 6
        mesh_heads: 8
        mesh_ffn: 2048
        dropout: 0.1
        embed_dim: 512
        mask_hidden: 128
    aligner:
      class_path: lightning_canon.training.SequenceAligner
      init_args:
        strategy: ransac
        iterations: 100
        sample_size: 4
        inlier_deg: 25.0
        refine_steps: 3
        seed: 0
        start_step: 1000           # PCA frame for the first 1000 of ~75k steps, then refined
    mesh: cube
    n_per_edge: 14                   # M = 1016, 2028 faces
    corr_weight: 1.0
    mask_weight: 1.0
    mask_band_width: 2
    mask_border: 2
    mask_other_weight: 0.1
    lr: 1.0e-4
    min_lr: 1.0e-5
    lora_lr: 1.0e-5
    weight_decay: 0.05
    warmup_steps: 0
    tau: 0.2
    readout: argmax
    pnp_reproj_px: 4.0
    pnp_min_points: 10

data:
  class_path: lightning_canon.data.datamodule.SequenceGroupDataModule
  init_args:
    train_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/train-*.tar
    val_shards: ${oc.env:PASCAL3D_SHARDS,data/pascal3d}/val/val-*.tar          # labelled, V = 1
    mapping_shards: ${oc.env:PASCAL3D_SHARDS,data/pascal3d}/train/train-*.tar  # fits B_c
    frames_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/val-*.tar                 # no labels
    heldout_shards: ${oc.env:PASCAL3D_SHARDS,data/pascal3d}/val/val-*.tar      # train.py test
    views_per_group: 4
    groups_per_batch: 8              # per GPU
    crop_size: 256
    crop_padding: 0.1
    num_points: 1024
    num_workers: 8
    shuffle_buffer: 1024
    epoch_groups: 160000             # x 15 epochs / 32 groups per step = 75k steps
    geometric_aug_start_step: 7500
    photometric_aug: true
    pca_alignment: true
    max_eval_groups: null            # all of Pascal3D+ train and val (sorted by category)
    max_frames_groups: 2048          # the first 2048 uCO3D val groups
    seed: 0
    synthetic: null
