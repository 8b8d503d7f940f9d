"""Reading sequence-group shards: schema, webdataset pipeline, crops, augmentation, DataModule.

Submodules are imported where they are used (``from lightning_canon.data.datamodule import
SequenceGroupDataModule``) so that importing the package stays light and free of side effects.
"""
