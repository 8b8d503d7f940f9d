"""Training: the LightningModule, the per-sequence aligner, callbacks and the CLI."""

from lightning_canon.training.alignment import AlignmentResult, SequenceAligner
from lightning_canon.training.callbacks import (
    AugmentationSchedule,
    CorrespondenceImageLogger,
    CpuThreads,
    PnPValidation,
    TemperatureSchedule,
)
from lightning_canon.training.module import CanonModule

__all__ = [
    "AlignmentResult",
    "AugmentationSchedule",
    "CanonModule",
    "CorrespondenceImageLogger",
    "CpuThreads",
    "PnPValidation",
    "SequenceAligner",
    "TemperatureSchedule",
]
