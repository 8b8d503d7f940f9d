"""Vector helpers shared by the network head and the alignment."""

from __future__ import annotations

from torch import Tensor

__all__ = ["normalize"]


def normalize(x: Tensor, dim: int = -1, eps: float = 1e-12) -> Tensor:
    """``x / max(||x||, eps)`` along ``dim``, as ``torch.nn.functional.normalize`` (p = 2).

    The norm comes from an elementwise sum of squares: on the CPU, torch's norm reduction over
    an axis that is not the innermost (the channels of a (B, C, h, w) map, the xyz rows of a
    (B, 3, N) block) runs an order of magnitude slower. Differentiable.

    Args:
        x: any float tensor.
        dim: the axis to normalise.
        eps: lower bound of the divisor.

    Returns:
        A tensor of ``x``'s shape with unit-length slices along ``dim`` (zero stays zero).
    """
    return x / (x * x).sum(dim, keepdim=True).sqrt().clamp_min(eps)
