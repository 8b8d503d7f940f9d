"""Robust PCA frame of a point cloud: the sequence normalisation of docs/design.md section 3.

A :class:`PCAFrame` is a similarity transform from the input (SfM) frame to the normalised,
PCA-aligned sequence frame:

    x_norm = scale * R @ (x - center)

with R (3, 3) a proper rotation (det +1) whose rows are the principal axes sorted by
decreasing variance, ``center`` the centre of the robust box in the input frame, and ``scale``
chosen so that the robust box (per-axis 10th/90th quantiles in the rotated frame) has diagonal
1, the diagonal of the canonical cube. Cameras follow with :func:`normalize_camera`.

Batching rule: a frame's batch shape (...) must be the *leading* dims of whatever it is applied
to, e.g. a (B,) frame applies to (B, N, 3) points or to (B, K, 3, 3) cameras.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["PCAFrame", "apply_similarity", "normalize_camera", "pca_frame"]


class PCAFrame(NamedTuple):
    """Similarity ``x_norm = scale * R @ (x - center)`` from the input frame to the PCA frame.

    Attributes:
        R: (..., 3, 3) rotation, det +1, rows = principal axes by decreasing variance.
        center: (..., 3) robust box centre, in the input frame.
        scale: (...,) inverse of the robust box diagonal.
        ok: (...,) bool; False for degenerate batch elements, which get R = I, the weighted
            mean (or 0) as centre and scale 1.
    """

    R: Tensor
    center: Tensor
    scale: Tensor
    ok: Tensor


def _weighted_quantile(values: Tensor, weights: Tensor, q: float) -> Tensor:
    """Weighted quantile along the last dim, midpoint ("Hazen") interpolation.

    Sorted values v_j with weights w_j sit at plotting positions ``P_j = (C_j - w_j / 2) / W``
    (C the cumulative weight, W the total); the quantile interpolates linearly between them and
    is clamped to the extreme values. With unit weights this is numpy's ``method="hazen"``.
    Entries with weight <= 0 are ignored; rows without any weight give 0.

    Args:
        values: (..., N) values.
        weights: (..., N) non-negative weights, broadcastable to values.
        q: quantile in [0, 1].

    Returns:
        (...,) quantiles.
    """
    weights = weights.expand_as(values)
    keep = weights > 0
    big = torch.full_like(values, torch.finfo(values.dtype).max)
    v, order = torch.where(keep, values, big).sort(dim=-1)
    ws = torch.where(keep, weights, torch.zeros_like(weights)).gather(-1, order)
    n = keep.sum(-1, keepdim=True)  # (..., 1)
    cum = ws.cumsum(-1)
    total = cum[..., -1:]
    pos = (cum - 0.5 * ws) / total.clamp_min(torch.finfo(values.dtype).tiny)  # (..., N)
    last = (n - 1).clamp_min(0)
    j = torch.searchsorted(pos.contiguous(), torch.full_like(total, q).contiguous())  # (..., 1)
    lo = torch.minimum((j - 1).clamp_min(0), last)
    hi = torch.minimum(j, last)
    p_lo, p_hi = pos.gather(-1, lo), pos.gather(-1, hi)
    v_lo, v_hi = v.gather(-1, lo), v.gather(-1, hi)
    gap = p_hi - p_lo
    t = torch.where(gap > 0, (q - p_lo) / gap.clamp_min(torch.finfo(values.dtype).tiny), 0.0)
    out = v_lo + t.clamp(0.0, 1.0) * (v_hi - v_lo)
    return torch.where(n > 0, out, torch.zeros_like(out))[..., 0]


def _check_points(points: Tensor, weights: Tensor | None) -> None:
    if not isinstance(points, Tensor) or points.ndim not in (2, 3) or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"points must be a tensor of shape (N, 3) or (B, N, 3), got {shape}")
    if not points.is_floating_point():
        raise ValueError(f"points must be floating point, got {points.dtype}")
    if weights is not None and (
        not isinstance(weights, Tensor) or weights.shape != points.shape[:-1]
    ):
        shape = tuple(weights.shape) if isinstance(weights, Tensor) else type(weights).__name__
        raise ValueError(
            f"weights must be a tensor of shape {tuple(points.shape[:-1])} (points without the "
            f"last dim), got {shape}"
        )


def pca_frame(
    points: Tensor,
    quantiles: tuple[float, float] = (0.1, 0.9),
    weights: Tensor | None = None,
) -> PCAFrame:
    """Robust PCA frame and box normalisation of a point cloud (docs/design.md section 3).

    Steps, per cloud (weights w, zero weight = padding, ignored):

    1. Robust core: points within the ``quantiles[1]`` quantile of the distances to the
       per-coordinate weighted median (drops far outliers; a ball keeps the principal axes of
       an elliptical cloud).
    2. R: eigenvectors of the weighted covariance of the core, rows by decreasing eigenvalue.
       Sign rule: axes 0 and 1 point so the core's third moment along them is >= 0 (the long
       tail on the positive side); axis 2 = axis 0 x axis 1, so det R = +1 (PCA axes alone may
       form a left-handed frame). For clouds symmetric along an axis the sign is whatever
       the data's noise gives.
    3. In the rotated frame ``z = R @ x``, the per-axis weighted ``quantiles`` of all valid
       points give the robust box [lo, hi]; ``center = R^T @ (lo + hi) / 2`` and
       ``scale = 1 / ||hi - lo||``.

    Then ``x_norm = scale * R @ (x - center)`` has its robust box centred at 0 with diagonal 1.

    Args:
        points: (N, 3) or (B, N, 3) points in the input frame.
        quantiles: (low, high) quantiles of the robust box, 0 <= low < high <= 1.
        weights: optional (N,) or (B, N) non-negative weights or 0/1 validity mask.

    Returns:
        PCAFrame with R (..., 3, 3), center (..., 3), scale (...,), ok (...,), where ... is ()
        for (N, 3) input and (B,) for (B, N, 3) input.

    Raises:
        ValueError: bad shapes or quantiles; for unbatched input also a degenerate cloud (fewer
            than 4 valid points, or all points identical so the box diagonal is 0). Batched
            input never raises on data: degenerate elements get ``ok = False``, R = I,
            center = weighted mean (0 if no valid point) and scale = 1.

    >>> x = torch.tensor([[4.0, 0, 0], [-4, 0, 0], [0, 2, 0], [0, -2, 0], [0, 0, 1], [0, 0, -1]])
    >>> f = pca_frame(x.double(), quantiles=(0.0, 1.0))
    >>> f.R.abs().round().tolist(), round(float(f.scale) * 84**0.5, 6)  # box 8 x 4 x 2
    ([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], 1.0)
    """
    _check_points(points, weights)
    q_lo, q_hi = float(quantiles[0]), float(quantiles[1])
    if not 0.0 <= q_lo < q_hi <= 1.0:
        raise ValueError(f"quantiles must satisfy 0 <= low < high <= 1, got {quantiles}")
    unbatched = points.ndim == 2
    x = points[None] if unbatched else points  # (B, N, 3)
    if weights is None:
        w = torch.ones(x.shape[:-1], dtype=x.dtype, device=x.device)
    else:
        w = (weights[None] if unbatched else weights).to(x.dtype)
    valid = (w > 0) & torch.isfinite(w) & torch.isfinite(x).all(-1)
    w = torch.where(valid, w, torch.zeros_like(w))
    x = torch.where(valid[..., None], x, torch.zeros_like(x))
    n_valid = valid.sum(-1)  # (B,)
    tiny = torch.finfo(x.dtype).tiny
    eps = torch.finfo(x.dtype).eps

    # 1. robust core
    xt = x.transpose(1, 2)  # (B, 3, N)
    median = _weighted_quantile(xt, w[:, None, :], 0.5)  # (B, 3)
    dist = (x - median[:, None]).norm(dim=-1)  # (B, N)
    radius = _weighted_quantile(dist, w, q_hi)  # (B,)
    wc = torch.where(dist <= radius[:, None], w, torch.zeros_like(w))
    wsum = wc.sum(-1).clamp_min(tiny)
    mu = (wc[..., None] * x).sum(1) / wsum[:, None]  # (B, 3)
    xc = x - mu[:, None]
    cov = torch.einsum("bn,bni,bnj->bij", wc, xc, xc) / wsum[:, None, None]  # (B, 3, 3)

    # 2. axes; eigh must not see garbage from empty or degenerate clouds
    spread = cov.diagonal(dim1=-2, dim2=-1).sum(-1)  # (B,)
    pre_ok = (n_valid >= 4) & (spread > 0) & torch.isfinite(cov).flatten(1).all(-1)
    eye = torch.eye(3, dtype=x.dtype, device=x.device).expand_as(cov)
    _, evecs = torch.linalg.eigh(torch.where(pre_ok[:, None, None], cov, eye))
    R = evecs.flip(-1).transpose(-1, -2)  # (B, 3, 3) rows by decreasing variance
    m3 = (wc[..., None] * (xc @ R.transpose(-1, -2)) ** 3).sum(1)  # (B, 3) third moments
    sign = torch.where(m3[:, :2] < 0, -1.0, 1.0).to(x.dtype)  # (B, 2)
    a0, a1 = R[:, 0] * sign[:, :1], R[:, 1] * sign[:, 1:]
    R = torch.stack([a0, a1, torch.linalg.cross(a0, a1, dim=-1)], dim=1)  # det +1

    # 3. robust box in the rotated frame
    z = (x @ R.transpose(-1, -2)).transpose(1, 2)  # (B, 3, N)
    lo = _weighted_quantile(z, w[:, None, :], q_lo)  # (B, 3)
    hi = _weighted_quantile(z, w[:, None, :], q_hi)
    diag = (hi - lo).norm(dim=-1)  # (B,)
    magnitude = torch.maximum(lo.abs().amax(-1), hi.abs().amax(-1))
    ok = pre_ok & (diag > 64 * eps * magnitude) & (diag > tiny)
    center = ((lo + hi) / 2)[:, None, :] @ R  # R^T c as a row vector: (B, 1, 3)
    center = center[:, 0]
    mean = (w[..., None] * x).sum(1) / w.sum(-1).clamp_min(tiny)[:, None]
    R = torch.where(ok[:, None, None], R, eye)
    center = torch.where(ok[:, None], center, mean)
    scale = torch.where(ok, 1.0 / diag.clamp_min(tiny), torch.ones_like(diag))

    if unbatched:
        n = int(n_valid[0])
        if n < 4:
            raise ValueError(f"pca_frame needs at least 4 valid points, got {n}")
        if not bool(ok[0]):
            raise ValueError(
                "pca_frame got a degenerate cloud: all points (nearly) identical, so the robust "
                "box has zero diagonal"
            )
        return PCAFrame(R=R[0], center=center[0], scale=scale[0], ok=ok[0])
    return PCAFrame(R=R, center=center, scale=scale, ok=ok)


def _lead(t: Tensor, frame_dims: int, total_dims: int) -> Tensor:
    """View a frame field with batch dims (F...) + core as (F..., 1, ..., 1) + core."""
    core = t.shape[frame_dims:]
    extra = total_dims - frame_dims - len(core)
    if extra < 0:
        raise ValueError(
            f"frame batch shape {tuple(t.shape[:frame_dims])} has more dims than the input allows"
        )
    return t.reshape(t.shape[:frame_dims] + (1,) * extra + core)


def apply_similarity(points: Tensor, frame: PCAFrame) -> Tensor:
    """Map points into the normalised frame: ``x_norm = scale * R @ (x - center)``.

    Args:
        points: (..., 3) points in the input frame; the frame's batch shape must be the
            leading dims of ``points.shape[:-1]`` (a () frame applies to any points).
        frame: PCAFrame.

    Returns:
        (..., 3) normalised points.
    """
    if not isinstance(points, Tensor) or points.ndim < 1 or points.shape[-1] != 3:
        shape = tuple(points.shape) if isinstance(points, Tensor) else type(points).__name__
        raise ValueError(f"points must be a tensor of shape (..., 3), got {shape}")
    fd = frame.scale.ndim
    if points.shape[:fd] != frame.scale.shape or points.ndim < fd + 1:
        raise ValueError(
            f"points of shape {tuple(points.shape)} must start with the frame's batch shape "
            f"{tuple(frame.scale.shape)}"
        )
    R = _lead(frame.R, fd, points.ndim + 1)  # (F..., 1.., 3, 3)
    c = _lead(frame.center, fd, points.ndim)  # (F..., 1.., 3)
    s = _lead(frame.scale, fd, points.ndim - 1)[..., None]  # (F..., 1.., 1)
    return s * ((R @ (points - c)[..., None])[..., 0])


def normalize_camera(
    R_cam_src: Tensor, t_cam_src: Tensor, frame: PCAFrame
) -> tuple[Tensor, Tensor]:
    """Express world-to-camera extrinsics in the normalised frame of ``frame``.

    With ``x_cam = R_cam_src @ x + t_cam_src`` and ``x = R^T @ x_norm / scale + center``,

        scale * x_cam = (R_cam_src @ R^T) @ x_norm + scale * (t_cam_src + R_cam_src @ center),

    so ``R_cam_norm = R_cam_src @ R^T`` and ``t_cam_norm = scale * (t_cam_src + R_cam_src @
    center)``. The new camera coordinates are the old ones times ``scale``, hence every pixel
    ``K @ x_cam / z`` is unchanged (intrinsics untouched).

    Args:
        R_cam_src: (..., 3, 3) rotations, input (source) frame to camera.
        t_cam_src: (..., 3) translations.
        frame: PCAFrame whose batch shape is the leading dims of ``R_cam_src.shape[:-2]``
            (e.g. a (B,) frame for (B, K) cameras).

    Returns:
        (R_cam_norm (..., 3, 3), t_cam_norm (..., 3)).
    """
    if not isinstance(R_cam_src, Tensor) or R_cam_src.ndim < 2 or R_cam_src.shape[-2:] != (3, 3):
        shape = tuple(R_cam_src.shape) if isinstance(R_cam_src, Tensor) else type(R_cam_src)
        raise ValueError(f"R_cam_src must be a tensor of shape (..., 3, 3), got {shape}")
    if not isinstance(t_cam_src, Tensor) or t_cam_src.shape != R_cam_src.shape[:-1]:
        shape = tuple(t_cam_src.shape) if isinstance(t_cam_src, Tensor) else type(t_cam_src)
        raise ValueError(
            f"t_cam_src must be a tensor of shape {tuple(R_cam_src.shape[:-1])}, got {shape}"
        )
    fd = frame.scale.ndim
    if R_cam_src.shape[:fd] != frame.scale.shape:
        raise ValueError(
            f"camera batch shape {tuple(R_cam_src.shape[:-2])} must start with the frame's "
            f"batch shape {tuple(frame.scale.shape)}"
        )
    R = _lead(frame.R, fd, R_cam_src.ndim)  # (F..., 1.., 3, 3)
    c = _lead(frame.center, fd, t_cam_src.ndim)  # (F..., 1.., 3)
    s = _lead(frame.scale, fd, t_cam_src.ndim - 1)[..., None]
    R_cam_norm = R_cam_src @ R.transpose(-1, -2)
    t_cam_norm = s * (t_cam_src + (R_cam_src @ c[..., None])[..., 0])
    return R_cam_norm, t_cam_norm
