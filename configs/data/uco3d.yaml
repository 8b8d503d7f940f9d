# Data preset: training on uCO3D shards written by data_prep.uco3d (UCO3D_SHARDS, default
# data/uco3d), validation on Pascal3D+ shards written by data_prep.benchmarks (PASCAL3D_SHARDS,
# default data/pascal3d: train/ fits the convention mapping, val/ gives val/acc30) and on the
# unlabelled uCO3D val sequences (val/view_agree30). As configs/paper.yaml.
data:
  class_path: lightning_canon.data.datamodule.SequenceGroupDataModule
  init_args:
    train_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/train-*.tar
    val_shards: ${oc.env:PASCAL3D_SHARDS,data/pascal3d}/val/val-*.tar
    mapping_shards: ${oc.env:PASCAL3D_SHARDS,data/pascal3d}/train/train-*.tar
    frames_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/val-*.tar
    heldout_shards: ${oc.env:PASCAL3D_SHARDS,data/pascal3d}/val/val-*.tar
    max_eval_groups: null
    max_frames_groups: 2048
    synthetic: null
