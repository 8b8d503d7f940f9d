# Ablation study base (docs/study.md): the full method on the embedded synthetic world,
# one fixed budget and seed for every row. Rows are this file alone ("full") or this file plus
# one small diff from configs/ablations/ or configs/study/, run and evaluated by
#   python -m lightning_canon.sweep --base configs/study.yaml --grid configs/ablations/ --out results/study
#
# Budget: 8 distinct trainings (full, 5 ablations, mesh n=10 and n=14; mesh n=6 is this file's
# own mesh, the "full" row) must fit in 90 minutes on 2 shared CPU cores. PER-ROW BUDGET:
# max_steps 3200, the demo's 2800 and 400 more (a fixed step count, not a wall-clock limit:
# rows with fewer views per step, K=2 and K=1, finish sooner), then the last checkpoint is
# evaluated; no checkpoint is picked by
# a validation score, which would tune on the split the study reports. The network, mesh and
# world are those of configs/base.yaml, as in the demo (BatchNorm CNN, cube n=6 with M=152,
# alignment from step 200, 1600 sequences x 8 views), in its own folder: generates
# data/synthetic_study/ once (about a minute). Measured durations: docs/study.md.
base: base.yaml

trainer:
  max_steps: 3200                   # the demo's 2800 and 400 more (docs/study.md)
  check_val_every_n_epoch: 8        # the base's epochs of 400 steps: the frame check at 3200
  enable_progress_bar: false        # rows run as subprocesses logging to a file
  enable_model_summary: false
  plugins: null
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs
        name: study
  callbacks:
    - class_path: lightning_canon.training.CpuThreads           # as in base.yaml
    - class_path: lightning_canon.training.TemperatureSchedule
    - class_path: lightning_canon.training.AugmentationSchedule
    - class_path: lightning_canon.training.PnPValidation
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint    # last.ckpt: the evaluated one
      init_args:
        filename: last
        save_top_k: 1
        save_on_train_epoch_end: true  # also when max_steps ends mid-epoch, not at validation
        enable_version_counter: false

data:
  init_args:
    train_shards: data/synthetic_study/train-*.tar
    val_shards: data/synthetic_study/val-*.tar           # held-out instances (study: "val")
    mapping_shards: data/synthetic_study/train-*.tar     # convention mapping: training sequences
    heldout_shards: data/synthetic_study/heldout-*.tar   # held-out categories (truck, sofa)
    views_per_group: 4               # K; the K=2 and K=1 rows change it
    pca_alignment: true              # the no-PCA row turns it off
    max_eval_groups: 160             # the in-training frame check (20 sequences per category)
    synthetic:
      out_dir: data/synthetic_study
      sequences: 1600
      frames_per_sequence: 8
      image_size: 96
      seed: 0
      val_fraction: 0.1
      workers: 2
      progress: false
