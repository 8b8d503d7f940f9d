# CPU demo: the whole method on the embedded synthetic world, from scratch, in < 10 minutes on
# 2 cores (docs/design.md section 12): configs/base.yaml as it stands, logged to runs/demo.
# Generates data/synthetic_demo/ on first use. On a CPU without bf16 instructions (AVX512-BF16
# or AMX) bf16 is emulated and slow: add --trainer.precision 32-true.
#   python train.py fit --config configs/demo.yaml
#   python train.py validate --config configs/demo.yaml               # untrained baseline
#   python train.py validate --config configs/demo.yaml --ckpt_path runs/demo/version_0/checkpoints/last.ckpt
base: base.yaml

trainer:
  enable_model_summary: true
  check_val_every_n_epoch: null     # validation at steps 1400 and 2800, not every epoch
  val_check_interval: 1400
  logger:
    - class_path: lightning.pytorch.loggers.CSVLogger
      init_args:
        save_dir: runs
        name: demo
    - class_path: lightning.pytorch.loggers.WandbLogger
      init_args:
        offline: true
        save_dir: runs/demo
        project: lightning_canon
        name: demo
