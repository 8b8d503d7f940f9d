"""Foreground-mask loss: boundary-weighted BCE plus Dice (docs/design.md section 8; the paper's
appendix "Loss")."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["boundary_band", "mask_loss", "mask_weights"]


def _dilate(mask: Tensor, radius: int) -> Tensor:
    """Binary dilation with a (2r+1)^2 square; (B, h, w) bool -> bool.

    Separable: an OR over the 2r + 1 column shifts, then over the 2r + 1 row shifts, of the
    mask padded with False (outside the image is background), i.e. ``max_pool2d`` with
    kernel 2r + 1, stride 1 and padding r, without its per-window index bookkeeping.
    """
    if radius <= 0:
        return mask.clone()
    h, w = mask.shape[-2:]
    x = F.pad(mask, (radius, radius, radius, radius), value=False)  # (B, h + 2r, w + 2r)
    rows = x[..., :, 0:w]
    for k in range(1, 2 * radius + 1):
        rows = rows | x[..., :, k : k + w]
    out = rows[..., 0:h, :]
    for k in range(1, 2 * radius + 1):
        out = out | rows[..., k : k + h, :]
    return out


def _erode(mask: Tensor, radius: int) -> Tensor:
    """Binary erosion with a (2r+1)^2 square (outside the image counts as foreground)."""
    return ~_dilate(~mask, radius)


def boundary_band(mask: Tensor, width: int = 2, border: int = 2) -> Tensor:
    """Pixels within ``width`` px of the mask boundary: ``dilate_w(m) AND NOT erode_w(m)``.

    The outer ``border`` pixels of the image are excluded from the band (a silhouette cut by
    the image edge has no boundary there).

    Args:
        mask: (B, h, w) bool silhouette.
        width: band half-width in pixels (structuring element (2 width + 1)^2).
        border: image-border pixels excluded from the band.

    Returns:
        (B, h, w) bool band.
    """
    if mask.ndim != 3:
        raise ValueError(f"mask must be (B, h, w), got {tuple(mask.shape)}")
    mask = mask.bool()
    if width <= 0:
        return torch.zeros_like(mask)
    band = _dilate(mask, width) & ~_erode(mask, width)
    if border > 0:
        inner = torch.zeros_like(mask)
        inner[:, border:-border, border:-border] = True
        band = band & inner
    return band


def mask_weights(
    target: Tensor,
    valid: Tensor,
    band_width: int = 2,
    border: int = 2,
    band_weight: float = 1.0,
    other_weight: float = 0.1,
) -> Tensor:
    """Per-pixel weights: ``band_weight`` on the boundary band, ``other_weight`` elsewhere,
    0 on invalid (padded or occluded) pixels.

    Args:
        target: (B, h, w) bool target silhouette.
        valid: (B, h, w) bool real image content.
        band_width: see :func:`boundary_band`.
        border: see :func:`boundary_band`.
        band_weight: weight on the band.
        other_weight: weight off the band.

    Returns:
        (B, h, w) float32 weights.
    """
    band = boundary_band(target, band_width, border)
    w = torch.where(band, band_weight, other_weight).float()
    return w * valid.float()


def mask_loss(
    mask_logits: Tensor,
    target: Tensor,
    valid: Tensor,
    band_width: int = 2,
    border: int = 2,
    band_weight: float = 1.0,
    other_weight: float = 0.1,
    dice_weight: float = 1.0,
    eps: float = 1.0,
) -> dict[str, Tensor]:
    """Boundary-weighted BCE + Dice against the rendered silhouette.

    With weights ``w`` from :func:`mask_weights` and ``p = sigmoid(logit)``, per image:
    ``bce = sum_u w_u BCE(logit_u, y_u) / sum_u w_u`` and
    ``dice = 1 - (2 sum_u w_u p_u y_u + eps) / (sum_u w_u p_u + sum_u w_u y_u + eps)``;
    both are averaged over images with any weight, and ``mask_loss = bce + dice_weight * dice``.

    Args:
        mask_logits: (B, h, w) foreground logits.
        target: (B, h, w) bool silhouette of the cube under the aligned camera.
        valid: (B, h, w) bool real image content (padding and occluders excluded).
        band_width: boundary band half-width in pixels.
        border: image-border pixels excluded from the band.
        band_weight: BCE/Dice weight on the band.
        other_weight: weight elsewhere.
        dice_weight: weight of the Dice term.
        eps: Dice smoothing.

    Returns:
        dict: ``mask_bce``, ``mask_dice``, ``mask_loss`` and ``loss`` (= ``mask_loss``).
    """
    if mask_logits.ndim != 3 or target.shape != mask_logits.shape or valid.shape != target.shape:
        raise ValueError(
            "mask_logits, target and valid must all be (B, h, w), got "
            f"{tuple(mask_logits.shape)}, {tuple(target.shape)}, {tuple(valid.shape)}"
        )
    logits = mask_logits.float()
    y = target.float()
    w = mask_weights(target.bool(), valid.bool(), band_width, border, band_weight, other_weight)
    w_sum = w.flatten(1).sum(dim=1)  # (B,)
    has = (w_sum > 0).float()
    n = has.sum().clamp_min(1.0)
    bce = F.binary_cross_entropy_with_logits(logits, y, reduction="none")
    bce_img = (w * bce).flatten(1).sum(dim=1) / w_sum.clamp_min(1e-12)
    p = torch.sigmoid(logits)
    inter = (w * p * y).flatten(1).sum(dim=1)
    denom = (w * p).flatten(1).sum(dim=1) + (w * y).flatten(1).sum(dim=1)
    dice_img = 1.0 - (2.0 * inter + eps) / (denom + eps)
    bce_mean = (bce_img * has).sum() / n
    dice_mean = (dice_img * has).sum() / n
    total = bce_mean + dice_weight * dice_mean
    return {"mask_bce": bce_mean, "mask_dice": dice_mean, "mask_loss": total, "loss": total}
