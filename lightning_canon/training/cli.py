"""The command line: LightningCLI with subclass-mode model/data and OmegaConf interpolation.

Usage::

    python train.py fit --config configs/demo.yaml
    python train.py fit --config configs/paper.yaml --config configs/ablations/no_pca.yaml
    python train.py validate --config configs/demo.yaml [--ckpt_path runs/demo/version_0/...]
    python train.py fit --config configs/demo.yaml --ckpt_path <last.ckpt>   # resume
    python train.py fit --config configs/demo.yaml --print_config            # resolved run

A config file may be a diff over another: a top-level line ``base: base.yaml`` (relative to the
file's folder) stacks that base first, as if it were the ``--config`` before
(:mod:`lightning_canon.config_files`); ``configs/demo.yaml``, ``paper.yaml`` and ``study.yaml``
are such diffs over ``configs/base.yaml``.

Configs are parsed in jsonargparse's ``omegaconf+`` mode: ``${...}`` interpolations (and
``${oc.env:VAR}``) are resolved after all ``--config`` files and command-line overrides are
merged, so an ablation file can change a value that the base interpolates. Every run folder
(``<logger save_dir>/<name>/version_N/``) receives the resolved ``config.yaml``. A run claims
its version atomically (:func:`~lightning_canon.training.run_folder.claim_run_folder`), so runs
started together never share a folder, and its loggers, checkpoints and W&B files all live in
that one folder.

Configs, overrides and the hyperparameters of ``--ckpt_path`` may only name the classes and
functions of :mod:`lightning_canon.allowlist`; any other name is refused before it is imported
(one line on stderr, exit code 2). ``--ckpt_path`` must load with ``torch.load(weights_only=True)``:
LightningCLI reads its hyperparameters before the trainer and its plugins exist, so a checkpoint
that holds pickled objects is refused here whatever ``AtomicCheckpointIO(trust_checkpoint=...)``
says.
"""

from __future__ import annotations

import pickle
import sys
import zipfile
from collections.abc import Sequence
from contextvars import ContextVar
from pathlib import Path
from typing import Any, NoReturn

import lightning.pytorch as pl
import yaml
from jsonargparse import ActionConfigFile
from lightning.pytorch import LightningDataModule
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.utilities import rank_zero_warn

from lightning_canon import allowlist
from lightning_canon.config_files import (
    BASE_KEY,
    ConfigBaseError,
    config_stack,
    without_base_line,
)
from lightning_canon.host_memory import retain_freed_memory
from lightning_canon.training.callbacks import emulated_bf16_warning
from lightning_canon.training.module import CanonModule
from lightning_canon.training.run_folder import claim_run_folder

__all__ = [
    "SUBCOMMANDS",
    "CanonArgumentParser",
    "CanonCLI",
    "ConfigFileWithBase",
    "UnusableCheckpointError",
    "main",
    "run",
]

SUBCOMMANDS = ("fit", "validate", "test", "predict")
PARSER_MODE = "omegaconf+"


def parser_kwargs() -> dict[str, Any]:
    """Parser settings for the main parser and every subcommand parser."""
    kwargs: dict[str, Any] = {"parser_mode": PARSER_MODE}
    kwargs.update({name: {"parser_mode": PARSER_MODE} for name in SUBCOMMANDS})
    return kwargs


# Set while ConfigFileWithBase applies a file whose base it has applied already.
_dropping_base_line: ContextVar[bool] = ContextVar("dropping_base_line", default=False)


class ConfigFileWithBase(ActionConfigFile):
    """``--config FILE``: the ``base:`` chain of FILE first, then FILE (see ``config_files``).

    Every file of the chain is applied as its own ``--config`` would be (paths inside it
    relative to its folder, the same merging onto what came before), without its ``base:`` line.
    """

    def __call__(self, parser, cfg, values, option_string=None):  # noqa: D102
        try:
            top = yaml.safe_load(Path(str(values)).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError):
            top = None  # a config string, or a file that jsonargparse reports on as it reads it
        if not (isinstance(top, dict) and BASE_KEY in top):
            super().__call__(parser, cfg, values, option_string)
            return
        try:
            stack = config_stack(values)
        except (ConfigBaseError, OSError, UnicodeDecodeError, ValueError, yaml.YAMLError) as exn:
            raise TypeError(f'Parser key "{self.dest}": {" ".join(str(exn).split())}') from None
        token = _dropping_base_line.set(True)
        try:
            for path in stack:
                self.apply_config(parser, cfg, self.dest, str(path))
        finally:
            _dropping_base_line.reset(token)


class CanonArgumentParser(LightningArgumentParser):
    """The CLI's parser: a usage error, a name refused by the allow-list included, is one line."""

    def parse_string(self, content: str, *args: Any, **kwargs: Any):  # noqa: D102
        if _dropping_base_line.get():
            content = without_base_line(content)
            if yaml.safe_load(content) is None:  # a diff that only names its base
                content = "{}"
        return super().parse_string(content, *args, **kwargs)

    def error(self, message: str, ex: Exception | None = None) -> NoReturn:  # noqa: D102
        name = allowlist.refused_import(message) if self.exit_on_error else None
        if name is not None:
            raise allowlist.NotAllowedError(
                f"{name} is not allowed ({allowlist.rule()}); nothing was imported from it"
            ) from None
        if self.exit_on_error:  # one line, not jsonargparse's usage screen and indented detail
            print(f"error: {' '.join(str(message).split())} (see --help)", file=sys.stderr)
            raise SystemExit(2)
        super().error(message, ex)


class UnusableCheckpointError(ValueError):
    """``--ckpt_path`` is not a checkpoint that ``train.py`` can read (one line, exit 2)."""


def _check_resumable(path: str) -> None:
    """``--ckpt_path`` must be a checkpoint that loads without unpickling (see the module doc)."""
    import torch

    if not zipfile.is_zipfile(path):
        raise UnusableCheckpointError(f"--ckpt_path {path} is not a PyTorch checkpoint")
    try:
        torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError:
        raise UnusableCheckpointError(
            f"--ckpt_path {path} holds pickled Python objects, which could run code when loaded; "
            "train.py reads its hyperparameters with torch.load(weights_only=True) before the "
            "trainer and its plugins exist, so it cannot resume from this file whatever "
            "trust_checkpoint says (from Python, Trainer(plugins=[AtomicCheckpointIO("
            "trust_checkpoint=True)]).fit(model, ckpt_path=...) can, for a file you trust)"
        ) from None
    except Exception as exn:
        raise UnusableCheckpointError(
            f"--ckpt_path {path} is a corrupt or unreadable checkpoint ({type(exn).__name__})"
        ) from None


class CanonCLI(LightningCLI):
    """LightningCLI for :class:`CanonModule` (or a subclass) and any LightningDataModule.

    Parsing, ``--ckpt_path`` hyperparameters included, runs under
    :func:`lightning_canon.allowlist.enforced`; a refused name or an unusable ``--ckpt_path``
    ends the program with one line on stderr and exit code 2.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("parser_class", CanonArgumentParser)
        try:
            with allowlist.enforced():
                super().__init__(*args, **kwargs)
        except (allowlist.NotAllowedError, UnusableCheckpointError) as exn:
            print(f"error: {exn}", file=sys.stderr)
            raise SystemExit(2) from None

    def init_parser(self, **kwargs: Any) -> LightningArgumentParser:
        """LightningCLI's parser, whose ``--config`` files may name a ``base:``."""
        kwargs.setdefault("dump_header", [f"lightning.pytorch=={pl.__version__}"])
        parser = self.parser_class(**kwargs)
        parser.add_argument(
            "-c",
            "--config",
            action=ConfigFileWithBase,
            help="Path to a configuration file in json or yaml format; a top-level 'base: "
            "<file>' in it (relative to its folder) is applied first.",
        )
        return parser

    def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
        super().parse_arguments(parser, args)
        subcommand = self.config.get("subcommand")
        ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if ckpt_path and Path(ckpt_path).is_dir():
            raise UnusableCheckpointError(f"--ckpt_path {ckpt_path} is a folder, not a checkpoint")
        if ckpt_path and Path(ckpt_path).is_file():
            _check_resumable(ckpt_path)

    def after_instantiate_classes(self) -> None:
        # Only a run writes: parsing alone (run=False) claims no folder.
        if self.subcommand is not None:
            claim_run_folder(self.trainer)
            if message := emulated_bf16_warning(self.trainer):
                rank_zero_warn(message)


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


def run(args: Sequence[str] | None = None) -> int:
    """``train.py``'s entry point: :func:`main`, with user errors as one line and exit code 2.

    A dataset folder that disagrees with its manifest, a shard pattern or file that does not
    exist, a curriculum that cannot run (``data.category_schedule``) and backbone weights that
    cannot be used are user mistakes found once the run starts, and an interpolation OmegaConf
    cannot resolve (``${eval:...}``) one found when the config is parsed, or a config file
    that is not UTF-8 text; they end it with one ``error:`` line on stderr, no traceback.

    Returns:
        The exit code (0 done, 2 bad input or a usage error).
    """
    from omegaconf.errors import OmegaConfBaseException

    from lightning_canon.data.manifest import ManifestError
    from lightning_canon.data.pipeline import StageError
    from lightning_canon.models.backbone import WeightsError

    user_errors = (
        ManifestError,
        StageError,
        FileNotFoundError,
        UnicodeDecodeError,
        WeightsError,
        OmegaConfBaseException,
    )
    retain_freed_memory()  # CPU steps: reuse freed tensors' memory (lightning_canon.host_memory)
    try:
        main(args)
    except SystemExit as exit_:
        return exit_.code if isinstance(exit_.code, int) else 0 if exit_.code is None else 1
    except Exception as exn:
        cause: BaseException | None = exn  # jsonargparse wraps errors raised while building
        while cause is not None and not isinstance(cause, user_errors):
            cause = cause.__cause__ or cause.__context__
        if cause is None:
            raise
        print(f"error: {' '.join(str(cause).split())}", file=sys.stderr)
        return 2
    return 0
