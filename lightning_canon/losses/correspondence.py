"""Correspondence cross-entropy: pixel -> canonical-mesh vertex classification (docs/design.md
section 8)."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from lightning_canon import kernels
from lightning_canon.geometry.vectors import normalize

__all__ = ["SoftmaxSummary", "correspondence_loss", "masked_image_mean", "softmax_summary"]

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


def _kernel_tau(logits: Tensor, tau: float | Tensor) -> float | None:
    """``tau`` as a float when the compiled kernels take these logits, else None."""
    if not kernels.available(logits):
        return None
    if isinstance(tau, Tensor) and tau.device.type != "cpu":
        return None
    return float(tau)


class SoftmaxSummary(NamedTuple):
    """What the training step needs of ``p = softmax_m(cos / tau)`` at every pixel.

    The loss, its gradient, the label accuracy and the alignment read only these per-pixel
    numbers (and the logits). The compiled CPU path never stores the (B, M, h, w)
    probabilities; the torch path keeps them (``probs``) for the gradient, which would
    otherwise recompute them in several more passes.

    Attributes:
        max_logit: (B, h, w) float32 ``max_m cos_m``.
        log_norm2: (B, h, w) float32 ``log2 sum_m 2^((cos_m - max_logit) log2(e) / tau)``, so
            that ``log p_m = (cos_m - max_logit) / tau - log_norm2 ln 2``.
        entropy: (B, h, w) float32 ``H(p) / log M``.
        argmax: (B, h, w) int64 first vertex with the largest logit, or None where the torch
            path was not asked for it (an index reduction over the vertex axis is slow on
            the CPU; the loss then tests the labels against the logits directly).
        direction: (B, h, w, 3) float32 ``normalize(sum_m p_m normalize(V_m))`` when vertices
            were given, else None.
        probs: (B, M, h, w) float32 ``p`` (torch path), or None (compiled path).
    """

    max_logit: Tensor
    log_norm2: Tensor
    entropy: Tensor
    argmax: Tensor | None
    direction: Tensor | None
    probs: Tensor | None = None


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


@torch.no_grad()
def softmax_summary(
    cos_logits: Tensor,
    tau: float | Tensor,
    vertices: Tensor | None = None,
    argmax: bool = True,
) -> SoftmaxSummary:
    """The :class:`SoftmaxSummary` of ``softmax_m(cos / tau)`` over dim 1, in float32, no graph.

    On the CPU (float32 or bfloat16 logits) one compiled pass per block of pixels computes
    everything (:mod:`lightning_canon.kernels`); elsewhere, or without a C compiler, torch
    operations compute the same numbers, the exponentials in base 2 as the kernel does.

    Args:
        cos_logits: (B, M, ...) logits.
        tau: softmax temperature.
        vertices: optional (M, 3) mesh vertices, for the expected direction.
        argmax: compute the argmax vertex on the torch path too (the kernels always do).

    Returns:
        A :class:`SoftmaxSummary` whose tensors have shape (B, ...).
    """
    if cos_logits.ndim < 2:
        raise ValueError(f"cos_logits must be (B, M, ...), got {tuple(cos_logits.shape)}")
    M = cos_logits.shape[1]
    directions = None
    if vertices is not None:
        if vertices.shape != (M, 3):
            raise ValueError(
                f"cos_logits has {M} vertices, vertices has shape {tuple(vertices.shape)}"
            )
        directions = torch.nn.functional.normalize(vertices.float(), dim=-1)
    tau_f = _kernel_tau(cos_logits, tau)
    if tau_f is not None:
        max_logit, index, log_norm2, entropy, direction = kernels.softmax_summary(
            cos_logits, _LOG2_E / tau_f, directions
        )
        if direction is not None:
            direction = normalize(direction)
        return SoftmaxSummary(max_logit, log_norm2, entropy, index, direction)
    x = cos_logits.detach().float()
    max_logit = x.amax(dim=1)
    y = (x - max_logit[:, None]) * (_LOG2_E / tau)  # base-2 logits minus their maximum
    e = y.exp2()
    total = e.sum(dim=1)
    log_norm2 = total.log2()
    p = e.div_(total[:, None])
    entropy = (log_norm2 - (p * y).sum(dim=1)) * (_LN_2 / math.log(M))
    direction = None
    if directions is not None:
        # (3, M) @ (B, M, pixels): a product over the vertex axis in place.
        d = torch.matmul(directions.T.to(p.device), p.flatten(2)).unflatten(-1, p.shape[2:])
        direction = normalize(d, dim=1).movedim(1, -1)
    index = x.argmax(dim=1) if argmax else None
    return SoftmaxSummary(max_logit, log_norm2, entropy, index, direction, p)


class _TemperedCrossEntropy(torch.autograd.Function):
    """``-sum_u weight_u log_softmax_m(cos_u / tau)[target_u]`` with its analytic gradient.

    The softmax comes in summarised (:class:`SoftmaxSummary`, computed once without a graph
    and shared with the alignment). The gradient with respect to the logits is
    ``weight_u (p_u - onehot(target_u)) / tau``: one pass over the logits (compiled on the CPU)
    instead of the backward passes of gather, log-softmax and the division. No gradient flows
    to ``tau``.
    """

    @staticmethod
    def forward(ctx, cos_logits, max_logit, log_norm2, probs, target, weight, tau):  # noqa: D102
        at_target = cos_logits.gather(1, target[:, None])[:, 0].float()  # (B, h, w)
        picked = (at_target - max_logit) / tau - log_norm2 * _LN_2
        ctx.save_for_backward(cos_logits, max_logit, log_norm2, probs, target, weight)
        ctx.tau = tau
        return -(weight * picked).sum()

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        cos_logits, max_logit, log_norm2, probs, target, weight = ctx.saved_tensors
        tau = ctx.tau
        coef = grad * weight / tau  # (B, h, w)
        tau_f = _kernel_tau(cos_logits, tau)
        if tau_f is not None and probs is None:
            grad_logits = kernels.softmax_ce_grad(
                cos_logits, _LOG2_E / tau_f, max_logit, log_norm2, target, coef
            )
            return grad_logits, None, None, None, None, None, None
        if probs is None:
            y = (cos_logits.float() - max_logit[:, None]) * (_LOG2_E / tau) - log_norm2[:, None]
            probs = y.exp2_()
        grad_logits = probs * coef[:, None]
        grad_logits.scatter_add_(1, target[:, None], -coef[:, None])
        return grad_logits.to(cos_logits.dtype), None, None, None, None, None, None


def correspondence_loss(
    cos_logits: Tensor,
    target: Tensor,
    mask: Tensor,
    tau: float | Tensor,
    summary: SoftmaxSummary | None = None,
) -> dict[str, Tensor]:
    """Per-pixel cross-entropy on ``softmax_m(cos / tau)`` against the rendered vertex labels.

    ``L = mean_b [ sum_u mask_bu * (-log softmax(cos_bu / tau)[target_bu]) / sum_u mask_bu ]``:
    averaged per image over its supervised pixels (rendered cube visible AND valid crop
    content), then over the images with at least one such pixel. The gradient reaches
    ``cos_logits`` (analytically, ``(p - onehot) / tau`` per supervised pixel, weighted as in
    the mean).

    Args:
        cos_logits: (B, M, h, w) cosine logits in [-1, 1] (any float dtype; computed in fp32).
        target: (B, h, w) int64 target vertex per pixel (``nearest_vertex`` of the rendered
            point under the aligned camera); ignored where ``mask`` is False.
        mask: (B, h, w) bool supervised pixels.
        tau: softmax temperature.
        summary: :func:`softmax_summary` of these logits at this ``tau`` when the caller has
            it already (the training step shares it with the alignment); computed otherwise.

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
    if summary is None:
        summary = softmax_summary(cos_logits, tau, argmax=False)
    elif summary.max_logit.shape != (B, h, w):
        raise ValueError(
            f"summary is of shape {tuple(summary.max_logit.shape)}, the logits' pixels {(B, h, w)}"
        )
    with torch.no_grad():
        # masked_image_mean as per-pixel weights: mask / (pixels of the image * images).
        m = mask.float()
        count = m.flatten(1).sum(dim=1)  # (B,)
        images = (count > 0).float().sum().clamp_min(1.0)
        weight = m / (count.clamp_min(1.0) * images)[:, None, None]  # (B, h, w)
        safe_target = torch.where(mask, target, torch.zeros_like(target))
    corr_ce = _TemperedCrossEntropy.apply(
        cos_logits,
        summary.max_logit,
        summary.log_norm2,
        summary.probs,
        safe_target,
        weight,
        tau.detach() if isinstance(tau, Tensor) else tau,
    )
    with torch.no_grad():
        if summary.argmax is not None:
            hit = (summary.argmax == safe_target).float()  # (B, h, w)
        else:
            hit = _argmax_is_target(cos_logits.detach().float(), safe_target).float()
        label_acc, _ = masked_image_mean(hit, mask)
    return {"corr_ce": corr_ce, "label_acc": label_acc, "loss": corr_ce}
