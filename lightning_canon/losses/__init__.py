"""Training losses: correspondence cross-entropy and the boundary-weighted mask loss."""

from lightning_canon.losses.correspondence import (
    SoftmaxSummary,
    correspondence_loss,
    masked_image_mean,
    softmax_summary,
)
from lightning_canon.losses.mask import boundary_band, mask_loss, mask_weights

__all__ = [
    "SoftmaxSummary",
    "boundary_band",
    "correspondence_loss",
    "mask_loss",
    "mask_weights",
    "masked_image_mean",
    "softmax_summary",
]
