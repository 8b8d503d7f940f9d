# lightning.pytorch==2.6.6
seed_everything: 0
trainer:
  accelerator: cpu
  strategy: auto
  devices: 1
  num_nodes: 1
  precision: 32-true
  logger: false
  callbacks:
  - class_path: lightning_canon.training.TemperatureSchedule
    init_args:
      boundaries:
      - 0.3
      - 0.8
      values:
      - 0.2
      - 0.17
      - 0.13
      - 0.1
  - class_path: lightning_canon.training.AugmentationSchedule
    init_args:
      geometric_start_step: null
  - class_path: lightning_canon.training.PnPValidation
    init_args:
      mapping_dataloader_idx: 0
      eval_dataloader_idx: 1
      per_category: true
      oracle: true
      inlier_deg: 30.0
      prefix: val
  - class_path: lightning_canon.training.CorrespondenceImageLogger
    init_args:
      every_n_steps: 250
      num_images: 4
      size: 128
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: null
      filename: best-step{step:06d}-acc30{val/acc30:.3f}
      monitor: val/acc30
      verbose: false
      save_last: null
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: max
      auto_insert_metric_name: false
      every_n_train_steps: null
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: true
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: null
      filename: last
      monitor: null
      verbose: false
      save_last: null
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: true
      every_n_train_steps: null
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: false
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: null
      filename: last-steps
      monitor: null
      verbose: false
      save_last: null
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: true
      every_n_train_steps: 100
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: false
  - class_path: lightning_canon.training.reliability.NonFiniteGuard
    init_args:
      max_consecutive: 20
      check_grads: true
  - class_path: lightning_canon.training.reliability.DataHealthMonitor
    init_args:
      every_n_steps: null
      warn: true
  - class_path: lightning.pytorch.callbacks.LearningRateMonitor
    init_args:
      logging_interval: step
      log_momentum: false
      log_weight_decay: false
  fast_dev_run: false
  max_epochs: -1
  min_epochs: null
  max_steps: 1000
  min_steps: null
  max_time: null
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: null
  check_val_every_n_epoch: 1
  num_sanity_val_steps: 0
  log_every_n_steps: 10
  enable_checkpointing: null
  enable_progress_bar: null
  enable_model_summary: true
  accumulate_grad_batches: 1
  gradient_clip_val: 1.0
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  inference_mode: true
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins:
  - class_path: lightning_canon.training.reliability.AtomicCheckpointIO
    init_args:
      trust_checkpoint: false
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: null
  enable_autolog_hparams: true
  model_registry: null
model:
  class_path: lightning_canon.training.CanonModule
  init_args:
    net:
      class_path: lightning_canon.models.CanonNet
      init_args:
        backbone:
          class_path: lightning_canon.models.ConvBackbone
          init_args:
            channels:
            - 32
            - 64
            - 96
            - 128
            first_stride: 4
            convs_per_stage: 1
            patch_size: null
            norm: batch
        num_vertices: 296
        decoder_channels: 64
        pool_scales:
        - 1
        - 2
        pyramid: native
        pyramid_channels: null
        mesh_dim: 64
        mesh_depth: 0
        mesh_heads: 4
        mesh_ffn: 128
        dropout: 0.0
        attn_dropout: 0.0
        embed_dim: 64
        mask_hidden: 32
        norm: batch
    aligner:
      class_path: lightning_canon.training.SequenceAligner
      init_args:
        strategy: ransac
        iterations: 100
        sample_size: 4
        inlier_deg: 25.0
        refine_steps: 3
        seed: 0
    mesh: cube
    n_per_edge: 8
    num_vertices: null
    mesh_path: null
    corr_weight: 1.0
    mask_weight: 1.0
    mask_band_width: 2
    mask_border: 2
    mask_other_weight: 0.1
    lr: 0.004
    min_lr: 0.0004
    lora_lr: 1.0e-05
    weight_decay: 0.05
    betas:
    - 0.9
    - 0.999
    warmup_steps: 20
    tau: 0.2
    readout: expected
    mask_threshold: 0.5
    pnp_reproj_px: 4.0
    pnp_min_points: 10
data:
  class_path: lightning_canon.data.datamodule.SequenceGroupDataModule
  init_args:
    train_shards: data/synth_big/train-*.tar
    val_shards: data/synth_big/val-*.tar
    mapping_shards: data/synth_big/train-*.tar
    heldout_shards: data/synth_big/heldout-*.tar
    views_per_group: 4
    groups_per_batch: 8
    crop_size: 64
    crop_padding: 0.1
    num_points: 256
    num_workers: 1
    shuffle_buffer: 64
    epoch_groups: 2000
    geometric_aug_start_step: 100000
    photometric_aug: false
    pca_alignment: true
    max_eval_groups: 24
    seed: 0
    synthetic:
      out_dir: data/synth_big
      sequences: 1600
      frames_per_sequence: 8
      image_size: 96
      seed: 0
      val_fraction: 0.1
      workers: 2
      progress: false
optimizer: null
lr_scheduler: null
ckpt_path: null
verbose: true
weights_only: null
