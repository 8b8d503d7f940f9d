"""Correspondence cross-entropy: pixel -> canonical-mesh vertex classification (docs/design.md
section 8)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["correspondence_loss", "masked_image_mean", "tempered_softmax"]

_LOG2_E = 1.0 / math.log(2.0)
_LN_2 = math.log(2.0)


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


@torch.no_grad()
def tempered_softmax(cos_logits: Tensor, tau: float | Tensor) -> tuple[Tensor, Tensor]:
    """``log_softmax_m(cos / tau)`` and ``softmax_m(cos / tau)`` over dim 1, in fp32, no graph.

    One exponential for both (``y = z - max_m z``, ``p = exp(y) / sum_m exp(y)``,
    ``log p = y - log sum_m exp(y)``) instead of a log-softmax and a second ``exp``, taken in
    base 2 (``exp(y) = 2^(y log2 e)``): torch's CPU ``exp2`` is about three times as fast as
    its ``exp``, at a relative difference of a few float32 ulps.

    Args:
        cos_logits: (B, M, ...) logits.
        tau: softmax temperature.

    Returns:
        ``(log_probs, probs)``, both (B, M, ...) float32.
    """
    z = cos_logits.float() * (_LOG2_E / tau)  # base-2 logits
    z.sub_(z.amax(dim=1, keepdim=True))
    p = z.exp2()
    total = p.sum(dim=1, keepdim=True)
    p.div_(total)
    return z.sub_(total.log2()).mul_(_LN_2), p


class _TemperedCrossEntropy(torch.autograd.Function):
    """``-sum_u weight_u log_softmax_m(cos_u / tau)[target_u]`` with its analytic gradient.

    The log-softmax (and its exponential) come in as values: the training step computes them
    once, without a graph, and shares them with the alignment. The gradient with respect to
    the logits is ``weight_u (p_u - onehot(target_u)) / tau``: one pass over the (B, M, h, w)
    probabilities instead of the backward passes of gather, log-softmax and the division.
    No gradient flows to ``tau``.
    """

    @staticmethod
    def forward(ctx, cos_logits, log_probs, probs, target, weight, tau):  # noqa: D102
        picked = log_probs.gather(1, target[:, None])[:, 0]  # (B, h, w)
        ctx.save_for_backward(log_probs if probs is None else probs, target, weight)
        ctx.from_log = probs is None
        ctx.tau = tau
        ctx.dtype = cos_logits.dtype
        return -(weight * picked).sum()

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        probs, target, weight = ctx.saved_tensors
        if ctx.from_log:
            probs = probs.exp()
        scale = (grad * weight / ctx.tau)[:, None]  # (B, 1, h, w)
        grad_logits = probs * scale
        grad_logits.scatter_add_(1, target[:, None], -scale)
        return grad_logits.to(ctx.dtype), None, None, None, None, None


def _argmax_is_target(logits: Tensor, target: Tensor) -> Tensor:
    """``logits.argmax(dim=1) == target`` per pixel, the first maximum winning as in argmax.

    On CPU a reduction to indices over the vertex axis costs several passes; here the target
    is the argmax exactly when it beats every other logit (the max over the logits with the
    target's entry set to -inf, one copy and one ``amax``). Pixels where another logit equals
    the target's (or anything is not finite) are decided by ``argmax`` over their own logits.
    """
    if logits.device.type != "cpu":
        return logits.argmax(dim=1) == target
    at_target = logits.gather(1, target[:, None])  # (B, 1, h, w)
    others = logits.scatter(1, target[:, None], -torch.inf).amax(dim=1)  # (B, h, w)
    hit = others < at_target[:, 0]
    unsure = (others == at_target[:, 0]) | ~torch.isfinite(others + at_target[:, 0])
    b, i, j = unsure.nonzero(as_tuple=True)
    if b.numel() > 0:
        hit[b, i, j] = logits[b, :, i, j].argmax(dim=-1) == target[b, i, j]
    return hit


def correspondence_loss(
    cos_logits: Tensor,
    target: Tensor,
    mask: Tensor,
    tau: float | Tensor,
    log_probs: Tensor | None = None,
    probs: Tensor | None = None,
) -> dict[str, Tensor]:
    """Per-pixel cross-entropy on ``softmax_m(cos / tau)`` against the rendered vertex labels.

    ``L = mean_b [ sum_u mask_bu * (-log softmax(cos_bu / tau)[target_bu]) / sum_u mask_bu ]``:
    averaged per image over its supervised pixels (rendered cube visible AND valid crop
    content), then over the images with at least one such pixel. The gradient reaches
    ``cos_logits`` (analytically, ``(p - onehot) / tau`` per supervised pixel, weighted as in
    the mean); ``log_probs`` and ``probs`` are read as values.

    Args:
        cos_logits: (B, M, h, w) cosine logits in [-1, 1] (any float dtype; computed in fp32).
        target: (B, h, w) int64 target vertex per pixel (``nearest_vertex`` of the rendered
            point under the aligned camera); ignored where ``mask`` is False.
        mask: (B, h, w) bool supervised pixels.
        tau: softmax temperature.
        log_probs: ``log_softmax_m(cos / tau)`` in fp32 when the caller computed it already
            (the training step shares it with the alignment).
        probs: its exponential ``softmax_m(cos / tau)``, likewise (computed in the backward
            pass otherwise).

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
    for name, value in (("log_probs", log_probs), ("probs", probs)):
        if value is not None and value.shape != cos_logits.shape:
            raise ValueError(
                f"{name} {tuple(value.shape)} and cos_logits {tuple(cos_logits.shape)} differ"
            )
    with torch.no_grad():
        if log_probs is None:
            log_probs, probs = tempered_softmax(cos_logits, tau)
        # masked_image_mean as per-pixel weights: mask / (pixels of the image * images).
        m = mask.float()
        count = m.flatten(1).sum(dim=1)  # (B,)
        images = (count > 0).float().sum().clamp_min(1.0)
        weight = m / (count.clamp_min(1.0) * images)[:, None, None]  # (B, h, w)
        safe_target = torch.where(mask, target, torch.zeros_like(target))
    corr_ce = _TemperedCrossEntropy.apply(
        cos_logits,
        log_probs.detach().float(),
        None if probs is None else probs.detach().float(),
        safe_target,
        weight,
        tau.detach() if isinstance(tau, Tensor) else tau,
    )
    with torch.no_grad():
        # The log-probabilities rank the vertices as the logits do, and are float32 (the
        # logits are often bf16, whose scatter and max are several times slower on CPU).
        hit = _argmax_is_target(log_probs, safe_target).float()  # (B, h, w)
        label_acc, _ = masked_image_mean(hit, mask)
    return {"corr_ce": corr_ce, "label_acc": label_acc, "loss": corr_ce}
