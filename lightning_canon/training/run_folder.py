"""One folder per training run, claimed atomically, holding everything the run writes.

Lightning numbers a logger's run folder ``<save_dir>/<name>/version_N`` by listing the folder
and taking the next number, so two runs started together in one ``runs/`` both take
``version_0``: one run's ``config.yaml`` beside the other's ``last.ckpt``, and both writing
``metrics.csv``. :func:`claim_run_folder` instead claims the version with ``os.mkdir``, which
exactly one process can win for a given name (the loser tries the next number), and points
every logger at the claimed folder before any of them writes:

* CSV and TensorBoard loggers without an explicit ``version`` (loggers sharing one
  ``<save_dir>/<name>`` share one claimed version); the first logger's folder is the run
  folder, where LightningCLI saves ``config.yaml`` and ``ModelCheckpoint`` its ``checkpoints/``;
* W&B loggers write into the run folder (``<run>/wandb/offline-run-*`` and its debug logs),
  and W&B's cache (which also receives the W&B service's own debug logs) and data folders
  default to ``<run>/wandb/cache`` and ``<run>/wandb/data`` (``WANDB_CACHE_DIR``,
  ``WANDB_DATA_DIR``; values already set in the environment are kept). W&B's config folder,
  which a run only reads (the user's settings and server), is left where it is.

Only global rank zero claims: the other ranks of a DDP run receive the run folder from rank
zero (Lightning broadcasts ``trainer.log_dir`` and the checkpoint folder) and never write logs.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from lightning.pytorch import Trainer
from lightning.pytorch.loggers import CSVLogger, Logger, TensorBoardLogger, WandbLogger

__all__ = ["WANDB_FOLDER_VARIABLES", "claim_run_folder", "claim_version"]

# Environment variable -> sub-folder of ``<run>/wandb``.
WANDB_FOLDER_VARIABLES = {"WANDB_CACHE_DIR": "cache", "WANDB_DATA_DIR": "data"}
_VERSION_RE = re.compile(r"version_(\d+)")


def claim_version(root: str | os.PathLike) -> int:
    """Create ``root/version_N`` for the next free ``N`` and return ``N``.

    ``N`` starts after the highest existing ``version_*``; ``os.mkdir`` fails for a name that
    exists, so of several processes claiming at once each gets its own ``N``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    taken = [int(m.group(1)) for p in root.iterdir() if (m := _VERSION_RE.fullmatch(p.name))]
    version = max(taken, default=-1) + 1
    while True:
        try:
            (root / f"version_{version}").mkdir()
        except FileExistsError:
            version += 1
            continue
        return version


def _versioned(logger: Logger) -> bool:
    return isinstance(logger, (CSVLogger, TensorBoardLogger))


def claim_run_folder(trainer: Trainer) -> Path | None:
    """Claim the run folder of ``trainer``'s loggers (see the module docstring).

    Call after the trainer is built and before it runs (LightningCLI: after the classes are
    instantiated), on every rank; ranks other than zero return without touching anything.

    Returns:
        The run folder, or None (no logger, a rank other than zero, or no folder to claim).
    """
    if trainer.global_rank != 0 or not trainer.loggers:
        return None
    claimed: dict[str, int] = {}
    for logger in trainer.loggers:
        # An unset version is resolved lazily by listing the folder; set it before any use.
        if _versioned(logger) and logger._version is None:
            root = os.path.realpath(logger.root_dir)
            if root not in claimed:
                claimed[root] = claim_version(root)
            logger._version = claimed[root]
    first = trainer.loggers[0]
    run: Path | None = Path(first.log_dir) if _versioned(first) else None
    wandb_loggers = [lg for lg in trainer.loggers if isinstance(lg, WandbLogger)]
    for logger in wandb_loggers:
        if run is not None and logger._experiment is None:
            # Not started yet: wandb.init reads its folder from here.
            logger._save_dir = logger._wandb_init["dir"] = str(run)
    if wandb_loggers:
        base = run if run is not None else Path(wandb_loggers[0].save_dir or ".")
        for variable, sub in WANDB_FOLDER_VARIABLES.items():
            os.environ.setdefault(variable, str((base / "wandb" / sub).resolve()))
    return run
