# The paper's run: DINOv3 ViT-L/16 + LoRA, M = 1016 cube, 256 crops, K = 4 views, 8 sequences per
# GPU on 4 GPUs (effective 32), bf16-mixed, 15 epochs (~75k steps), uCO3D shards; the method's
# other settings are configs/base.yaml's.
# Validated where labels exist: Pascal3D+ val (val/acc30, through the per-category convention
# mapping fitted on Pascal3D+ train), plus uCO3D val sequences, unlabelled (val/view_agree30).
#   export DINOV3_WEIGHTS=/path/to/dinov3_vitl16_pretrain_lvd1689m-8aa4cbdd.pth  # Meta's file, or a
#                                                    # save_pretrained folder (README: DINOv3 weights)
#   export UCO3D_SHARDS=/path/to/uco3d_shards        # train-*.tar, val-*.tar from data_prep.uco3d
#   export PASCAL3D_SHARDS=/path/to/pascal3d_shards  # train/, val/ from data_prep.benchmarks
#   python train.py fit --config configs/paper.yaml [--config configs/ablations/<row>.yaml]
# Every command, from a download: docs/uco3d.md, "From a download to the paper's run".
base: base.yaml

trainer:
  accelerator: gpu
  strategy: ddp
  devices: 4
  num_nodes: 1
  precision: bf16-mixed
  max_epochs: 15
  max_steps: -1
  log_every_n_steps: 50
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
  callbacks:                         # the base's eleven, item by item: only the longer run's values
    - class_path: lightning_canon.training.CpuThreads    # GPU runs: leaves the threads alone
    - class_path: lightning_canon.training.TemperatureSchedule
    - class_path: lightning_canon.training.AugmentationSchedule
    - class_path: lightning_canon.training.PnPValidation
    - class_path: lightning_canon.training.CorrespondenceImageLogger
      init_args:
        every_n_steps: 1000
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # best by held-out Acc@30
      init_args:
        save_top_k: 2
        filename: "best-step{step:07d}-acc30{val/acc30:.3f}"
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # last.ckpt
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # last-steps.ckpt: a kill loses < 1000 steps
      init_args:
        every_n_train_steps: 1000
    - class_path: lightning_canon.training.reliability.NonFiniteGuard
    - class_path: lightning_canon.training.reliability.DataHealthMonitor
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor

model:
  init_args:
    net:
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
        norm: group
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
      init_args:
        start_step: 1000           # PCA frame for the first 1000 of ~75k steps, then refined
    n_per_edge: 14                   # M = 1016, 2028 faces
    lr: 1.0e-4
    min_lr: 1.0e-5
    fused_optimizer: false
    warmup_steps: 0
    readout: argmax

data:
  init_args:
    train_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/train-*.tar
    val_shards: ${oc.env:PASCAL3D_SHARDS,data/pascal3d}/val/val-*.tar          # labelled, V = 1
    mapping_shards: ${oc.env:PASCAL3D_SHARDS,data/pascal3d}/train/train-*.tar  # fits B_c
    frames_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/val-*.tar                 # no labels
    heldout_shards: ${oc.env:PASCAL3D_SHARDS,data/pascal3d}/val/val-*.tar      # train.py test
    groups_per_batch: 8              # per GPU
    crop_size: 256
    num_points: 1024
    num_workers: 8
    shuffle_buffer: 1024
    epoch_groups: 160000             # x 15 epochs / 32 groups per step = 75k steps
    geometric_aug_start_step: 7500
    photometric_aug: true
    max_eval_groups: null            # all of Pascal3D+ train and val (sorted by category)
    max_frames_groups: 2048          # the first 2048 uCO3D val groups
    synthetic: null
