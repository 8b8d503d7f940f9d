"""Safe loading of a CanonModule checkpoint, with the crop settings inference needs.

Checkpoints are read with ``torch.load(weights_only=True)``: tensors and plain data only, no
code. Checkpoints written by ``train.py`` (LightningCLI) store the network as a
``class_path``/``init_args`` config and load this way; the classes and functions they name must
be on the allow-list of :mod:`lightning_canon.allowlist`. A checkpoint that stores pickled
Python objects (e.g. a CanonModule built by hand with a network instance as a hyperparameter),
or names other code, could run arbitrary code when loaded: it is refused unless ``trust``
(``--trust-checkpoint``), which is only for files you made or trust.

The checkpoint is the record of the crops the network was trained on: the datamodule saves its
arguments, which Lightning stores as ``datamodule_hyper_parameters``, so ``crop_size`` and
``crop_padding`` are read from there (:func:`crop_settings`); nothing beside the file is read.
"""

from __future__ import annotations

import math
import pickle
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from lightning_canon import allowlist
from lightning_canon.command_line import InputError, one_line

__all__ = [
    "DATAMODULE_HPARAMS_KEY",
    "DEFAULT_CROP_PADDING",
    "DEFAULT_CROP_SIZE",
    "GUESSED_CROP_SOURCES",
    "MAX_CROP_SIZE",
    "MIN_CROP_SIZE",
    "CheckpointError",
    "CropSettings",
    "LoadedCheckpoint",
    "check_crop_size",
    "crop_settings",
    "load_checkpoint",
]

#: where Lightning stores the datamodule's saved arguments in a checkpoint
DATAMODULE_HPARAMS_KEY = "datamodule_hyper_parameters"
DEFAULT_CROP_SIZE = 64  # the demo's
DEFAULT_CROP_PADDING = 0.1
MIN_CROP_SIZE = 8
MAX_CROP_SIZE = 4096  # a crop this side is already 200 MB of activations per image
#: ``crop_source`` values that mean the checkpoint does not record its crop size
GUESSED_CROP_SOURCES = frozenset({"backbone", "default"})


class CheckpointError(InputError):
    """A checkpoint that is missing, corrupt, foreign, untrusted or cannot be rebuilt (exit 2)."""


class CropSettings(NamedTuple):
    """The crops a network takes: side ``size``, mask-box ``padding`` fraction, and ``source``.

    ``source`` says where the size came from: ``"argument"``, ``"datamodule"`` (the
    checkpoint's datamodule hyperparameters), ``"module"`` (a ``crop_size`` hyperparameter of
    the module), ``"backbone"`` (a ViT backbone's ``image_size``) or ``"default"``.
    """

    size: int
    padding: float
    source: str


@dataclass
class LoadedCheckpoint:
    """A CanonModule rebuilt from a checkpoint, with what inference needs to know about it.

    Attributes:
        module: the model, in eval mode.
        path: the checkpoint file.
        crop_size: side S of the crops the network was trained on.
        crop_padding: mask-box padding fraction of the training/evaluation crops.
        crop_source: where ``crop_size`` came from (:class:`CropSettings`).
        trusted: True when the file needed full unpickling (``--trust-checkpoint``).
        global_step: the training step the checkpoint was written at (-1 if unknown).
        hyper_parameters: the stored hyperparameters as read (configs, not instances), enough
            to rebuild the module.
        train_categories: the categories the run was restricted to (the datamodule's
            ``train_categories``); None when it trained on every category of its shards.
    """

    module: Any
    path: Path
    crop_size: int
    crop_padding: float
    crop_source: str
    trusted: bool
    global_step: int
    hyper_parameters: dict = field(default_factory=dict)
    train_categories: list[str] | None = None

    def eval_datamodule(
        self, shards: list[str], batch_size: int, limit: int | None, num_workers: int = 2
    ):
        """A ``SequenceGroupDataModule`` over ``shards`` that crops as this checkpoint was
        trained (``crop_size``, ``crop_padding``), reading at most ``limit`` groups."""
        from lightning_canon.data.datamodule import SequenceGroupDataModule

        return SequenceGroupDataModule(
            train_shards=",".join(shards),
            groups_per_batch=batch_size,
            crop_size=self.crop_size,
            crop_padding=self.crop_padding,
            num_workers=num_workers,
            max_eval_groups=limit,
        )

    @property
    def crop_warning(self) -> str | None:
        """Why the crop size is a guess, naming ``--crop-size``; None when it is recorded."""
        if self.crop_source not in GUESSED_CROP_SOURCES:
            return None
        rule = "the backbone's image_size" if self.crop_source == "backbone" else "the default"
        return (
            f"{self.path} does not record the crop size it was trained with; assuming "
            f"{self.crop_size} ({rule}); pass --crop-size to set it"
        )


def _integer(value: Any) -> int | None:
    return int(value) if isinstance(value, int) and not isinstance(value, bool) else None


def _fraction(value: Any) -> float | None:
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    return float(value) if number and math.isfinite(value) and value >= 0 else None


def _init_args(config: Any) -> dict[str, Any]:
    """The ``init_args`` of a ``class_path``/``init_args`` config (``{}`` if none)."""
    init_args = config.get("init_args") if isinstance(config, dict) else None
    return init_args if isinstance(init_args, dict) else {}


def _backbone_image_size(hparams: dict[str, Any]) -> int | None:
    backbone = _init_args(hparams.get("net")).get("backbone")
    return _integer(_init_args(backbone).get("image_size"))


def crop_settings(
    checkpoint: dict[str, Any], crop_size: int | None = None, crop_padding: float | None = None
) -> CropSettings:
    """The crop size and padding of a checkpoint's network, and where the size came from.

    The size is, in order: ``crop_size``; the checkpoint's datamodule hyperparameters
    (``datamodule_hyper_parameters["crop_size"]``, stored by every training run); a
    ``crop_size`` hyperparameter of the module; for a checkpoint that records neither (written
    before the datamodule saved its arguments), a ViT backbone's ``image_size``, else
    :data:`DEFAULT_CROP_SIZE` (these two are guesses: :attr:`LoadedCheckpoint.crop_warning`).
    The padding is ``crop_padding``, else the datamodule's, else the module's, else
    :data:`DEFAULT_CROP_PADDING`. ``checkpoint`` is the loaded checkpoint dictionary.
    """
    data = checkpoint.get(DATAMODULE_HPARAMS_KEY)
    data = data if isinstance(data, dict) else {}
    module = checkpoint.get("hyper_parameters")
    module = module if isinstance(module, dict) else {}
    padding = crop_padding
    for source in (data, module):
        if padding is None:
            padding = _fraction(source.get("crop_padding"))
    padding = DEFAULT_CROP_PADDING if padding is None else float(padding)
    candidates = (
        ("argument", crop_size),
        ("datamodule", _integer(data.get("crop_size"))),
        ("module", _integer(module.get("crop_size"))),
        ("backbone", _backbone_image_size(module)),
    )
    for source, size in candidates:
        if size is not None:
            return CropSettings(int(size), padding, source)
    return CropSettings(DEFAULT_CROP_SIZE, padding, "default")


def check_crop_size(crop_size: int | None) -> None:
    """Raise :class:`InputError` for a ``--crop-size`` outside [8, :data:`MAX_CROP_SIZE`]."""
    if crop_size is not None and not MIN_CROP_SIZE <= crop_size <= MAX_CROP_SIZE:
        raise InputError(
            f"--crop-size must be in [{MIN_CROP_SIZE}, {MAX_CROP_SIZE}], got {crop_size}"
        )


def _read(path: Path, trust: bool) -> tuple[dict[str, Any], bool]:
    """(the checkpoint dictionary, whether it needed full unpickling); tensors not read yet."""
    import torch

    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    if not path.is_file():
        raise CheckpointError(f"checkpoint is not a file: {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint is empty: {path}")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path} is not a PyTorch checkpoint (expected the zip format written by torch.save)"
        )
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=True), False
    except pickle.UnpicklingError:
        if not trust:
            raise CheckpointError(
                f"{path} stores pickled Python objects (e.g. a network instance as a "
                "hyperparameter), and loading it could run arbitrary code; re-run with "
                "--trust-checkpoint only if you made or trust this file"
            ) from None
        return torch.load(path, map_location="cpu", weights_only=False, mmap=True), True
    except Exception as exn:
        raise CheckpointError(
            f"{path} is a corrupt or unreadable checkpoint ({one_line(exn)})"
        ) from exn


def load_checkpoint(
    path: str | Path,
    trust: bool = False,
    device: str = "cpu",
    crop_size: int | None = None,
    crop_padding: float | None = None,
) -> LoadedCheckpoint:
    """Load a :class:`~lightning_canon.training.module.CanonModule` checkpoint safely.

    The file is first read with ``torch.load(weights_only=True, mmap=True)`` (nothing is
    executed, tensor data is not read yet) and checked: a Lightning checkpoint of a CanonModule
    whose hyperparameters name (``class_path`` or any other string jsonargparse could import)
    only what :mod:`lightning_canon.allowlist` allows; otherwise refused unless ``trust`` (only
    for trusted files). ``crop_size`` and ``crop_padding`` override :func:`crop_settings`.

    Raises:
        CheckpointError: missing, empty, corrupt, foreign or untrusted checkpoint, or a crop
            size the network cannot take.
    """
    path = Path(path)
    ckpt, needs_trust = _read(path, trust)
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{path} is not a Lightning checkpoint (no 'state_dict')")
    state, hparams = ckpt["state_dict"], ckpt.get("hyper_parameters")
    if (
        not isinstance(hparams, dict)
        or "net" not in hparams
        or not isinstance(state, dict)
        or "vertices" not in state
    ):
        raise CheckpointError(
            f"{path} is not a lightning_canon CanonModule checkpoint (no 'net' hyperparameter "
            "or 'vertices' buffer)"
        )
    foreign = allowlist.refused_names(hparams)
    if foreign and not trust:
        raise CheckpointError(
            f"{path} names code that is not allowed ({', '.join(foreign)}; {allowlist.rule()}), "
            "which loading would import and call; re-run with --trust-checkpoint only if you "
            "trust this file"
        )
    crop = crop_settings(ckpt, crop_size, crop_padding)
    if not MIN_CROP_SIZE <= crop.size <= MAX_CROP_SIZE:  # what a file says is checked too
        raise CheckpointError(
            f"crop size {crop.size} ({crop.source}) is outside [{MIN_CROP_SIZE}, {MAX_CROP_SIZE}]"
        )

    from lightning_canon.training.module import CanonModule

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with allowlist.enforced(not trust):
                # Inference runs eagerly: a run trained with compile_network stores it.
                module = CanonModule.load_from_checkpoint(
                    path, map_location="cpu", weights_only=not needs_trust, compile_network=False
                )
    except Exception as exn:
        if refused := allowlist.refused_import(exn):
            raise CheckpointError(
                f"{path} names code that is not allowed ({refused}; {allowlist.rule()}); "
                "re-run with --trust-checkpoint only if you trust this file"
            ) from None
        raise CheckpointError(f"could not rebuild the model from {path} ({one_line(exn)})") from exn
    patch = int(getattr(module.net.backbone, "patch_size", 1))
    if crop.size % patch:
        raise CheckpointError(
            f"crop size {crop.size} ({crop.source}) is not a multiple of the network's patch "
            f"size {patch}"
        )
    module = module.to(device).eval()
    return LoadedCheckpoint(
        module=module,
        path=path,
        crop_size=crop.size,
        crop_padding=crop.padding,
        crop_source=crop.source,
        trusted=needs_trust or bool(foreign),
        global_step=int(ckpt.get("global_step", -1)),
        hyper_parameters=dict(hparams),
        train_categories=_train_categories(ckpt),
    )


def _train_categories(checkpoint: dict[str, Any]) -> list[str] | None:
    data = checkpoint.get(DATAMODULE_HPARAMS_KEY)
    names = data.get("train_categories") if isinstance(data, dict) else None
    if not isinstance(names, (list, tuple)) or not names:
        return None
    return [str(n) for n in names]
