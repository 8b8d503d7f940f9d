# Data preset: uCO3D shards written by data_prep.uco3d (UCO3D_SHARDS, default data/uco3d).
data:
  class_path: lightning_canon.data.datamodule.SequenceGroupDataModule
  init_args:
    train_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/train-*.tar
    val_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/val-*.tar
    mapping_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/mapping-*.tar
    heldout_shards: ${oc.env:UCO3D_SHARDS,data/uco3d}/heldout-*.tar
    synthetic: null
