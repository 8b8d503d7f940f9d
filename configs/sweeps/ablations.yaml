# The ablation study (docs/study.md) as a W&B sweep for GPU clusters: the same rows as
#   python -m lightning_canon.sweep --base configs/study.yaml --grid configs/ablations/ --out results/study
# one agent run per row: the study base, the one-GPU trainer preset, then the row's diff
# (`${args}` expands to `--config=<diff>`, the seed and the fixed budget). The grid runs every
# row at seeds 0, 1 and 2 (27 runs), as `--seeds 0,1,2` does. Row "full" stacks the base onto
# itself, which changes nothing; mesh_n6 is the base's own mesh size, kept so the mesh sweep
# reads as three runs in the W&B table.
#   wandb sweep configs/sweeps/ablations.yaml      # prints the sweep id
#   wandb agent <entity>/<project>/<sweep id>
# The agent logs training and the in-training frame check (val/acc30, mapped, symmetry-aware).
# The held-out-instance and held-out-category table comes from evaluating each run's
# last.ckpt afterwards: python -m lightning_canon.evaluate --ckpt ... --data ... --mapping-from ...
# This is not a LightningCLI config: it is never passed to train.py --config.
program: train.py
name: canon-ablations
method: grid
metric:
  name: val/acc30
  goal: maximize
parameters:
  config:
    values:
      - configs/study.yaml               # full
      - configs/ablations/no_pca.yaml
      - configs/ablations/sphere.yaml
      - configs/ablations/no_alignment.yaml
      - configs/ablations/k2.yaml
      - configs/ablations/k1.yaml
      - configs/study/mesh_n6.yaml       # cube, 6 points per edge, M = 152 (the base's size)
      - configs/study/mesh_n10.yaml      # M = 488
      - configs/study/mesh_n14.yaml      # M = 1016 (the paper's)
  seed_everything:                       # every row at three seeds, as --seeds 0,1,2
    values: [0, 1, 2]
  trainer.max_steps:
    value: 3200                          # configs/study.yaml's budget
command:
  - ${env}
  - python
  - ${program}
  - fit
  - --config
  - configs/study.yaml
  - --config
  - configs/trainer/gpu.yaml
  - --trainer.logger=[{"class_path":"lightning.pytorch.loggers.WandbLogger","init_args":{"project":"lightning_canon","save_dir":"runs/study_sweep","log_model":false}}]
  - ${args}
