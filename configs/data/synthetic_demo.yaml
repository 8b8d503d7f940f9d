# Data preset: the embedded synthetic world at demo scale (generated on first use).
data:
  class_path: lightning_canon.data.datamodule.SequenceGroupDataModule
  init_args:
    train_shards: data/synthetic_demo/train-*.tar
    val_shards: data/synthetic_demo/val-*.tar
    mapping_shards: data/synthetic_demo/train-*.tar
    heldout_shards: data/synthetic_demo/heldout-*.tar
    synthetic:
      out_dir: data/synthetic_demo
      sequences: 400
      frames_per_sequence: 12
      image_size: 96
      seed: 0
      val_fraction: 0.15
      workers: 2
      progress: false
