"""Correspondence cross-entropy: pixel -> canonical-mesh vertex classification (DESIGN 8)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["correspondence_loss", "masked_image_mean"]


def masked_image_mean(values: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Mean of ``values`` over each image's masked pixels, then over images that have any.

    ``mean_b [ sum_u mask[b, u] values[b, u] / sum_u mask[b, u] ]`` over the images b with at
    least one masked pixel; 0 (still attached to the graph) when no image has one.

    Args:
        values: (B, h, w) per-pixel values.
        mask: (B, h, w) bool, which pixels count.

    Returns:
        (scalar mean, (B,) bool which images contributed).
    """
    m = mask.to(values.dtype)
    count = m.flatten(1).sum(dim=1)  # (B,)
    per_image = (values * m).flatten(1).sum(dim=1) / count.clamp_min(1.0)  # (B,)
    has = count > 0
    n = has.to(values.dtype).sum()
    mean = (per_image * has.to(values.dtype)).sum() / n.clamp_min(1.0)
    return mean, has


def correspondence_loss(
    cos_logits: Tensor,
    target: Tensor,
    mask: Tensor,
    tau: float | Tensor,
    log_probs: Tensor | None = None,
) -> dict[str, Tensor]:
    """Per-pixel cross-entropy on ``softmax_m(cos / tau)`` against the rendered vertex labels.

    ``L = mean_b [ sum_u mask_bu * (-log softmax(cos_bu / tau)[target_bu]) / sum_u mask_bu ]``:
    averaged per image over its supervised pixels (rendered cube visible AND valid crop
    content), then over the images with at least one such pixel.

    Args:
        cos_logits: (B, M, h, w) cosine logits in [-1, 1] (any float dtype; computed in fp32).
        target: (B, h, w) int64 target vertex per pixel (``nearest_vertex`` of the rendered
            point under the aligned camera); ignored where ``mask`` is False.
        mask: (B, h, w) bool supervised pixels.
        tau: softmax temperature.
        log_probs: ``log_softmax_m(cos / tau)`` in fp32, with its graph, when the caller
            computed it already (the training step shares it with the alignment).

    Returns:
        dict: ``corr_ce`` (the loss term), ``label_acc`` (argmax == target over the same
        pixels, detached), ``loss`` (= ``corr_ce``).
    """
    if cos_logits.ndim != 4:
        raise ValueError(f"cos_logits must be (B, M, h, w), got {tuple(cos_logits.shape)}")
    B, M, h, w = cos_logits.shape
    if target.shape != (B, h, w) or mask.shape != (B, h, w):
        raise ValueError(
            f"target and mask must be {(B, h, w)}, got {tuple(target.shape)}, {tuple(mask.shape)}"
        )
    if log_probs is None:
        log_probs = torch.log_softmax(cos_logits.float() / tau, dim=1)
    elif log_probs.shape != cos_logits.shape:
        raise ValueError(
            f"log_probs {tuple(log_probs.shape)} and cos_logits {tuple(cos_logits.shape)} differ"
        )
    safe_target = torch.where(mask, target, torch.zeros_like(target))
    # log_softmax + gather: the same value as F.cross_entropy, about 30% less CPU time here.
    ce = -log_probs.gather(1, safe_target[:, None])[:, 0]  # (B, h, w)
    corr_ce, _ = masked_image_mean(ce, mask)
    with torch.no_grad():
        hit = (cos_logits.argmax(dim=1) == target).float()  # (B, h, w)
        label_acc, _ = masked_image_mean(hit, mask)
    return {"corr_ce": corr_ce, "label_acc": label_acc, "loss": corr_ce}
