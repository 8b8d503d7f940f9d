"""Reliability under faults: data-health logging, non-finite step guard, atomic checkpoints.

* :class:`DataHealthMonitor` logs ``data/skipped``, the corrupt samples the data pipeline skipped
  (``trainer.datamodule.skipped``, summed over ranks, carried over a resume).
* :class:`NonFiniteGuard` skips an optimiser step whose loss or gradients are not finite, on every
  rank alike, counts it as ``train/nonfinite_skipped`` and stops the run after ``max_consecutive``
  such steps in a row with :class:`NonFiniteError`.
* :class:`AtomicCheckpointIO` writes a checkpoint to a hidden temporary file in the target folder
  (a name of its own per save), fsyncs it and renames it over the target, so a crash or
  ``SIGKILL`` during a save never leaves a truncated checkpoint; it loads checkpoints with
  ``torch.load(weights_only=True)`` unless told to trust them.

See ``docs/reliability.md`` for the fault matrix and the YAML that enables them.
"""

from __future__ import annotations

import os
import pickle
import re
import secrets
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_warn
from torch import Tensor

__all__ = [
    "AtomicCheckpointIO",
    "DataHealthMonitor",
    "NonFiniteError",
    "NonFiniteGuard",
    "UntrustedCheckpointError",
]


class DataHealthMonitor(Callback):
    """Logs ``data/skipped``: samples the data pipeline skipped as corrupt, over all ranks.

    Reads ``trainer.datamodule.skipped`` (a count shared by the datamodule's workers, see
    :class:`lightning_canon.data.pipeline.SkipCounter`); does nothing for a datamodule without
    it. Every ``every_n_steps`` optimiser steps the per-rank counts are summed over ranks (one
    scalar all-reduce, at the same steps on every rank) and logged; a warning names the new
    skips. The count includes the validation loaders' skips, which are also summed and warned
    about at the end of each validation. The total is stored in checkpoints, so the count goes
    on across a resume.

    Args:
        every_n_steps: log period in optimiser steps (default: the trainer's
            ``log_every_n_steps``).
        warn: warn (rank zero) when the count has grown since the last log.
    """

    def __init__(self, every_n_steps: int | None = None, warn: bool = True) -> None:
        if every_n_steps is not None and every_n_steps < 1:
            raise ValueError(f"every_n_steps must be >= 1, got {every_n_steps}")
        self.every_n_steps = every_n_steps
        self.warn = warn
        self._offset = 0  # total skipped before a resume
        self.last_total = 0

    @staticmethod
    def _rank_count(trainer: Trainer) -> int | None:
        count = getattr(getattr(trainer, "datamodule", None), "skipped", None)
        return None if count is None else int(count)

    def _total(self, trainer: Trainer, pl_module: LightningModule, count: int, when: str) -> int:
        # The offset is already a sum over ranks: add it once, on rank zero.
        local = count + (self._offset if trainer.global_rank == 0 else 0)
        value = torch.tensor(float(local), device=pl_module.device)
        total = int(trainer.strategy.reduce(value, reduce_op="sum").item())
        if self.warn and total > self.last_total:
            rank_zero_warn(
                f"data: {total - self.last_total} corrupt sample(s) skipped {when} "
                f"({total} in all); see the CorruptSampleWarning lines"
            )
        self.last_total = total
        return total

    def on_train_batch_end(
        self,
        trainer: Trainer,
        pl_module: LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
    ) -> None:
        count = self._rank_count(trainer)
        period = self.every_n_steps or max(1, int(trainer.log_every_n_steps))
        if count is None or trainer.global_step % period != 0:
            return
        total = self._total(trainer, pl_module, count, f"before step {trainer.global_step}")
        pl_module.log("data/skipped", float(total), on_step=True, on_epoch=False)

    def on_validation_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        count = self._rank_count(trainer)
        if count is not None:
            when = f"by the validation at step {trainer.global_step}"
            self._total(trainer, pl_module, count, when)

    def state_dict(self) -> dict[str, Any]:
        return {"skipped": self.last_total}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._offset = self.last_total = int(state_dict.get("skipped", 0))


class NonFiniteError(RuntimeError):
    """Too many optimiser steps in a row had a non-finite loss or gradient."""


class NonFiniteGuard(Callback):
    """Skips optimiser steps with a non-finite loss or gradient, identically on every rank.

    Before each optimiser step (after backward, before gradient clipping) the flag
    ``bad = any(!isfinite(loss)) or any(!isfinite(grad))`` is computed on each rank and summed
    over ranks (one scalar all-reduce), so all ranks agree even when only one saw the fault. On
    a bad step every gradient of the optimiser is set to ``None``: ``torch.optim`` optimisers
    (AdamW included) then leave those parameters *and their state* untouched, clipping sees no
    gradient, and the step counter, learning-rate schedule and logging go on as usual. The count
    is logged as ``train/nonfinite_skipped`` (and kept in checkpoints); ``max_consecutive`` bad
    steps in a row raise :class:`NonFiniteError` naming the step.

    With ``precision: 16-mixed`` the GradScaler has already unscaled the gradients, so an fp16
    overflow it would skip is also counted here; allow for it in ``max_consecutive``.

    Args:
        max_consecutive: bad steps in a row that stop the run (0: never stop).
        check_grads: also test the gradients (otherwise the loss only; saves one pass over the
            gradients per step).
    """

    def __init__(self, max_consecutive: int = 20, check_grads: bool = True) -> None:
        if max_consecutive < 0:
            raise ValueError(f"max_consecutive must be >= 0, got {max_consecutive}")
        self.max_consecutive = max_consecutive
        self.check_grads = check_grads
        self.skipped = 0
        self.consecutive = 0
        self._loss_bad: Tensor | None = None

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._loss_bad = None

    def on_before_backward(
        self, trainer: Trainer, pl_module: LightningModule, loss: Tensor
    ) -> None:
        bad = ~torch.isfinite(loss.detach()).all()
        # OR over the micro-batches of an accumulated step; no host sync here.
        self._loss_bad = bad if self._loss_bad is None else self._loss_bad | bad

    @staticmethod
    def _grads(optimizer: torch.optim.Optimizer) -> list[Tensor]:
        return [p.grad for g in optimizer.param_groups for p in g["params"] if p.grad is not None]

    def _local_flag(self, pl_module: LightningModule, optimizer: torch.optim.Optimizer) -> Tensor:
        flag = torch.zeros((), dtype=torch.bool, device=pl_module.device)
        if self._loss_bad is not None:
            flag = flag | self._loss_bad.to(flag.device)
        if self.check_grads:
            grads = self._grads(optimizer)
            if grads:
                finite = torch.stack([torch.isfinite(g).all() for g in grads]).all()
                flag = flag | ~finite.to(flag.device)
        return flag

    def on_before_optimizer_step(
        self, trainer: Trainer, pl_module: LightningModule, optimizer: torch.optim.Optimizer
    ) -> None:
        flag = self._local_flag(pl_module, optimizer).float()
        self._loss_bad = None
        bad = bool(trainer.strategy.reduce(flag, reduce_op="sum").item() > 0)
        if not bad:
            self.consecutive = 0
            return
        for group in optimizer.param_groups:
            for p in group["params"]:
                p.grad = None
        self.skipped += 1
        self.consecutive += 1
        step = trainer.global_step
        if self.max_consecutive and self.consecutive >= self.max_consecutive:
            raise NonFiniteError(
                f"{self.consecutive} optimiser steps in a row (up to step {step}) had a "
                f"non-finite loss or gradient ({self.skipped} skipped in all); stopping. Check "
                "the learning rate, the precision and the data; resume from the last checkpoint"
            )
        rank_zero_warn(
            f"non-finite loss or gradient at step {step}: optimiser step skipped "
            f"({self.consecutive} in a row, {self.skipped} in all)"
        )

    def on_train_batch_end(
        self,
        trainer: Trainer,
        pl_module: LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
    ) -> None:
        pl_module.log("train/nonfinite_skipped", float(self.skipped), on_step=True, on_epoch=False)

    def state_dict(self) -> dict[str, Any]:
        return {"skipped": self.skipped, "consecutive": self.consecutive}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.skipped = int(state_dict.get("skipped", 0))
        self.consecutive = int(state_dict.get("consecutive", 0))


class UntrustedCheckpointError(RuntimeError):
    """A checkpoint holds pickled objects and ``trust_checkpoint`` is not set."""


def _is_local(path: str | os.PathLike) -> bool:
    text = str(path)
    return "://" not in text or text.startswith("file://")


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. a platform without directory fds: the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _process_alive(pid: int) -> bool:
    if os.name != "posix":  # no signal-0 liveness check: keep the file
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def _remove_stale_partials(target: Path) -> None:
    """Remove ``.<name>[.<pid>.<random>].partial`` files of ``target`` whose writer is gone."""
    pattern = re.compile(rf"\.{re.escape(target.name)}(?:\.(\d+)\.[0-9a-f]+)?\.partial")
    for path in target.parent.iterdir():
        match = pattern.fullmatch(path.name)
        if match is None:
            continue
        pid = match.group(1)
        if pid is None or (int(pid) != os.getpid() and not _process_alive(int(pid))):
            path.unlink(missing_ok=True)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoint I/O that never leaves a truncated checkpoint and loads without unpickling.

    Save: ``torch.save`` into ``<folder>/.<name>.<pid>.<random>.partial`` (same folder, so the
    rename cannot cross file systems; created exclusively, so two processes saving the same
    name never write one file), ``fsync``, ``os.replace`` onto ``<folder>/<name>``, ``fsync`` the
    folder. A crash at any point leaves the previous checkpoint intact; a stale ``.partial``
    file from a killed save (never matched by ``--ckpt_path last``) is removed by the next save
    of that name once the process that wrote it is gone. Remote paths (``s3://`` ...) use
    Lightning's own writer.

    Load (``Trainer.fit(..., ckpt_path=...)``): ``torch.load(weights_only=True)`` unless the
    caller asks otherwise or ``trust_checkpoint`` is set; a checkpoint that needs unpickling is
    refused with :class:`UntrustedCheckpointError`. ``train.py --ckpt_path`` never gets here with
    such a file: LightningCLI reads the checkpoint's hyperparameters with ``weights_only=True``
    before the trainer exists, and ``CanonCLI`` refuses the file then (exit 2), so
    ``trust_checkpoint`` only matters from Python.

    Args:
        trust_checkpoint: allow full unpickling of checkpoints (only for files you trust).
    """

    def __init__(self, trust_checkpoint: bool = False) -> None:
        super().__init__()
        self.trust_checkpoint = trust_checkpoint

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options: Any = None
    ) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} does not take storage_options")
        if not _is_local(path):
            super().save_checkpoint(checkpoint, path)
            return
        target = Path(str(path).removeprefix("file://"))
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.partial")
        try:
            fd = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            with os.fdopen(fd, "wb") as f:
                torch.save(checkpoint, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(partial, target)
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
        _remove_stale_partials(target)
        _fsync_dir(target.parent)

    def load_checkpoint(
        self,
        path: str | os.PathLike,
        map_location: Any = lambda storage, loc: storage,
        weights_only: bool | None = None,
    ) -> dict[str, Any]:
        if weights_only is None:
            weights_only = not self.trust_checkpoint
        try:
            return super().load_checkpoint(path, map_location=map_location, weights_only=True)
        except pickle.UnpicklingError as exn:
            if weights_only:
                raise UntrustedCheckpointError(
                    f"checkpoint {path} holds pickled Python objects, which could run code when "
                    "loaded; resume from it only if you trust the file, from Python with "
                    "plugins=[AtomicCheckpointIO(trust_checkpoint=True)] (train.py cannot)"
                ) from exn
        return super().load_checkpoint(path, map_location=map_location, weights_only=False)
