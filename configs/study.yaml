# Ablation study base (docs/study.md): the full method on the embedded synthetic world,
# one fixed budget and seed for every row. Rows are this file alone ("full") or this file plus
# one small diff from configs/ablations/ or configs/study/, run and evaluated by
#   python -m lightning_canon.sweep --base configs/study.yaml --grid configs/ablations/ --out results/study
#
# Budget: 8 distinct trainings (full, 5 ablations, mesh n=10 and n=14; mesh n=6 is this base)
# must fit in 90 minutes on 2 shared CPU cores. PER-ROW BUDGET: max_steps 2000 (a fixed step
# count, not a wall-clock limit: rows with fewer views per step, K=2 and K=1, finish sooner),
# then the last checkpoint is evaluated; no checkpoint is picked by a validation score, which
# would tune on the split the study reports. The network, mesh and world are those of
# configs/demo.yaml (BatchNorm CNN, M=152, alignment from step 200, 1600 sequences x 8 views); generates
# data/synthetic_study/ once (about a minute). Measured durations: docs/study.md.
seed_everything: 0

trainer:
  accelerator: cpu
  devices: 1
  precision: 32-true
  max_steps: 2000
  max_epochs: -1
  check_val_every_n_epoch: 4        # one epoch = 2000 / 8 = 250 steps: a frame check at 1000, 2000
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  log_every_n_steps: 10
  enable_progress_bar: false        # rows run as subprocesses logging to a file
  enable_model_summary: false
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs
        name: study
  callbacks:
    - class_path: lightning_canon.training.TemperatureSchedule
      init_args:
        boundaries: [0.3, 0.8]
        values: [0.2, 0.17, 0.13, 0.1]
    - class_path: lightning_canon.training.AugmentationSchedule
    - class_path: lightning_canon.training.PnPValidation
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # last.ckpt: the evaluated one
      init_args:
        filename: last
        save_top_k: 1
        save_on_train_epoch_end: true  # also when max_steps ends mid-epoch, not at validation
        enable_version_counter: false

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
            norm: batch
        norm: batch
        num_vertices: 152            # must equal the mesh's M (cube n_per_edge 6)
        decoder_channels: 32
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
        start_step: 200            # as configs/demo.yaml: the PCA frame first, then refined
    mesh: cube
    n_per_edge: 6                    # M = 6 n^2 - 12 n + 8 = 152; the mesh sweep varies it
    corr_weight: 1.0
    mask_weight: 1.0
    lr: 4.0e-3                       # as configs/demo.yaml
    min_lr: 4.0e-4
    lora_lr: 1.0e-5
    weight_decay: 0.05
    fused_optimizer: true            # fp32 on the CPU: the fused AdamW kernel, half the time
    warmup_steps: 20
    tau: 0.2
    readout: expected                # expected point sum_m p_m V_m (docs/design.md section 12)
    pnp_reproj_px: 4.0
    pnp_min_points: 10

data:
  class_path: lightning_canon.data.datamodule.SequenceGroupDataModule
  init_args:
    train_shards: data/synthetic_study/train-*.tar
    val_shards: data/synthetic_study/val-*.tar           # held-out instances (study: "val")
    mapping_shards: data/synthetic_study/train-*.tar     # convention mapping: training sequences
    heldout_shards: data/synthetic_study/heldout-*.tar   # held-out categories (truck, sofa)
    views_per_group: 4               # K; the K=2 and K=1 rows change it
    groups_per_batch: 8
    crop_size: 64
    crop_padding: 0.1
    num_points: 256
    num_workers: 1
    shuffle_buffer: 64
    epoch_groups: 2000
    geometric_aug_start_step: 100000 # never within the budget (paper: 7500 of ~75k)
    photometric_aug: false           # off for the short CPU schedule (paper: always on)
    pca_alignment: true              # the no-PCA row turns it off
    max_eval_groups: 160             # the in-training frame check (20 sequences per category)
    seed: 0
    synthetic:
      out_dir: data/synthetic_study
      sequences: 1600
      frames_per_sequence: 8
      image_size: 96
      seed: 0
      val_fraction: 0.1
      workers: 2
      progress: false
