"""Tiny checkpoints and shards for the inference tests (evaluate, predict, the notebook).

A checkpoint is built the way ``train.py`` (LightningCLI) builds one, so that its
hyperparameters hold the network's ``class_path``/``init_args`` config and it loads with
``torch.load(weights_only=True)``; ``trusted=False`` mimics a hand-built module whose
hyperparameters hold the network object itself (a pickle).
"""

from __future__ import annotations

import inspect
from pathlib import Path

CROP_SIZE = 32

TINY_MODEL = {
    "_class_path": "lightning_canon.training.CanonModule",
    "net": {
        "class_path": "lightning_canon.models.CanonNet",
        "init_args": {
            "backbone": {
                "class_path": "lightning_canon.models.ConvBackbone",
                "init_args": {"channels": [8, 16], "first_stride": 2, "convs_per_stage": 0},
            },
            "num_vertices": 56,
            "decoder_channels": 16,
            "pool_scales": [1, 2],
            "mesh_dim": 16,
            "mesh_depth": 1,
            "mesh_heads": 2,
            "mesh_ffn": 32,
            "dropout": 0.0,
            "embed_dim": 16,
            "mask_hidden": 8,
        },
    },
    "n_per_edge": 4,
    "readout": "expected",
    "pnp_min_points": 10,
}


def build_module(seed: int = 0, cli_style: bool = True):
    """A tiny CanonModule (M = 56, stride-2 features), as LightningCLI would build it."""
    import torch
    from lightning.pytorch.cli import instantiate_module
    from lightning.pytorch.core.mixins.hparams_mixin import _given_hyperparameters_context

    from lightning_canon.training import CanonModule

    torch.manual_seed(seed)
    if not cli_style:
        return instantiate_module(CanonModule, dict(TINY_MODEL))
    # LightningCLI stores every init argument, defaults included.
    hparams = {
        name: p.default
        for name, p in inspect.signature(CanonModule.__init__).parameters.items()
        if p.default is not inspect.Parameter.empty
    }
    hparams.update(TINY_MODEL)
    with _given_hyperparameters_context(
        hparams=hparams, instantiator="lightning.pytorch.cli.instantiate_module"
    ):
        return instantiate_module(CanonModule, dict(TINY_MODEL))


def make_checkpoint(
    folder: Path, seed: int = 0, cli_style: bool = True, datamodule: bool = True, **tweaks
) -> Path:
    """Write ``folder/checkpoints/last.ckpt``, crop settings included as a training run does.

    Args:
        folder: the run folder (created).
        seed: weights seed.
        cli_style: hyperparameters as configs (loads with weights_only) or as objects.
        datamodule: store the datamodule's hyperparameters (``crop_size`` :data:`CROP_SIZE`),
            as Lightning does for every checkpoint of a run with a SequenceGroupDataModule;
            False gives a checkpoint that does not record its crop settings.
        **tweaks: ``mask_bias`` (float) sets the mask head's last bias, to force every pixel
            to foreground (large positive) or background (large negative).
    """
    import lightning as L
    import torch
    from torch.utils.data import DataLoader

    module = build_module(seed, cli_style)
    if "mask_bias" in tweaks:
        layers = [m for m in module.net.mask_head.modules() if getattr(m, "bias", None) is not None]
        target = layers[-1]
        with torch.no_grad():
            target.bias.fill_(float(tweaks["mask_bias"]))
    K = torch.tensor([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]])
    batch = {"image": torch.rand(1, 3, CROP_SIZE, CROP_SIZE), "K": K[None]}
    trainer = L.Trainer(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.predict(module, dataloaders=DataLoader([batch], batch_size=None))
    folder = Path(folder)
    (folder / "checkpoints").mkdir(parents=True, exist_ok=True)
    path = folder / "checkpoints" / "last.ckpt"
    trainer.save_checkpoint(path)
    if datamodule:
        from lightning_canon.data.datamodule import SequenceGroupDataModule

        data = SequenceGroupDataModule("data/train-*.tar", crop_size=CROP_SIZE, crop_padding=0.1)
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        ckpt["datamodule_hyper_parameters"] = dict(data.hparams)  # as Lightning writes it
        torch.save(ckpt, path)
    return path


def make_shards(
    folder: Path, sequences: int = 12, frames: int = 2, size: int = 48, shard_size: int = 64
) -> Path:
    """A tiny synthetic world: ``folder/{train,val,heldout}-*.tar`` with ground truth, at most
    ``shard_size`` sequences per shard."""
    from lightning_canon.data.synthetic import generate_dataset

    generate_dataset(
        out_dir=folder,
        sequences=sequences,
        frames_per_sequence=frames,
        image_size=size,
        seed=0,
        val_fraction=0.2,
        shard_size=shard_size,
        workers=1,
        progress=False,
    )
    return Path(folder)


def make_category_shards(folder: Path, categories: list[str], sequences: int) -> Path:
    """A tiny transfer world of ``categories``, its train and val splits written one category
    per shard (two sequences per shard, 32 px, two views), the held-out ones mixed."""
    from lightning_canon.data.synthetic import generate_dataset

    generate_dataset(
        folder,
        sequences=sequences,
        frames_per_sequence=2,
        image_size=32,
        seed=0,
        world="transfer",
        categories=categories,
        val_fraction=0.3,
        shard_size=2,
        shard_by_category=True,
        progress=False,
    )
    return Path(folder)


def category_datamodule(folder: Path, stage: str | None = None, **overrides):
    """A ``SequenceGroupDataModule`` of two-view groups, two per batch, over a
    :func:`make_category_shards` world (train, val and mapping from its shards), set up for
    ``stage``; ``overrides`` are further or replacing constructor arguments."""
    from lightning_canon.data.datamodule import SequenceGroupDataModule

    args = dict(
        train_shards=f"{folder}/train-*.tar",
        val_shards=f"{folder}/val-*.tar",
        mapping_shards=f"{folder}/train-*.tar",
        views_per_group=2,
        groups_per_batch=2,
        crop_size=32,
        num_points=20,
        num_workers=0,
        shuffle_buffer=2,
    )
    dm = SequenceGroupDataModule(**{**args, **overrides})
    dm.setup(stage)
    return dm
