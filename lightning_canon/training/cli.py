"""The command line: LightningCLI with subclass-mode model/data and OmegaConf interpolation.

Usage::

    python train.py fit --config configs/demo.yaml
    python train.py fit --config configs/paper.yaml --config configs/ablations/no_pca.yaml
    python train.py validate --config configs/demo.yaml [--ckpt_path runs/demo/version_0/...]
    python train.py fit --config configs/demo.yaml --ckpt_path <last.ckpt>   # resume
    python train.py fit --config configs/demo.yaml --print_config            # resolved run

Configs are parsed in jsonargparse's ``omegaconf+`` mode: ``${...}`` interpolations (and
``${oc.env:VAR}``) are resolved after all ``--config`` files and command-line overrides are
merged, so an ablation file can change a value that the base interpolates. Every run folder
(``<logger save_dir>/<name>/version_N/``) receives the resolved ``config.yaml``. A run claims
its version atomically (:func:`~lightning_canon.training.run_folder.claim_run_folder`), so runs
started together never share a folder, and its loggers, checkpoints and W&B files all live in
that one folder.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from lightning.pytorch import LightningDataModule
from lightning.pytorch.cli import LightningCLI

from lightning_canon.training.module import CanonModule
from lightning_canon.training.run_folder import claim_run_folder

__all__ = ["SUBCOMMANDS", "CanonCLI", "main"]

SUBCOMMANDS = ("fit", "validate", "test", "predict")
PARSER_MODE = "omegaconf+"


def parser_kwargs() -> dict[str, Any]:
    """Parser settings for the main parser and every subcommand parser."""
    kwargs: dict[str, Any] = {"parser_mode": PARSER_MODE}
    kwargs.update({name: {"parser_mode": PARSER_MODE} for name in SUBCOMMANDS})
    return kwargs


class CanonCLI(LightningCLI):
    """LightningCLI for :class:`CanonModule` (or a subclass) and any LightningDataModule."""

    def after_instantiate_classes(self) -> None:
        # Only a run writes: parsing alone (run=False) claims no folder.
        if self.subcommand is not None:
            claim_run_folder(self.trainer)


def main(args: Sequence[str] | None = None, run: bool = True) -> CanonCLI:
    """Build (and by default run) the CLI.

    Args:
        args: command-line arguments (``sys.argv[1:]`` when None).
        run: run the subcommand; False only parses and instantiates (no subcommand).

    Returns:
        The CLI object (``cli.trainer``, ``cli.model``, ``cli.datamodule``).
    """
    return CanonCLI(
        CanonModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        parser_kwargs=parser_kwargs(),
        save_config_kwargs={"overwrite": True},
        args=list(args) if args is not None else None,
        run=run,
    )
