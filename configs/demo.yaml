# CPU demo: the whole method on the embedded synthetic world, from scratch, in < 10 minutes on
# 2 cores (docs/design.md section 12): configs/base.yaml as it stands, logged to runs/demo.
# Generates data/synthetic_demo/ on first use.
#   python train.py fit --config configs/demo.yaml
#   python train.py validate --config configs/demo.yaml               # untrained baseline
#   python train.py validate --config configs/demo.yaml --ckpt_path runs/demo/version_0/checkpoints/last.ckpt
base: base.yaml

trainer:
  enable_model_summary: true
  check_val_every_n_epoch: null     # validation every 1000 steps, not every epoch: each pass
  val_check_interval: 1000          # costs about 30 s of the 10-minute budget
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
