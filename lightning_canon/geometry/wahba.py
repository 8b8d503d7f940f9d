"""Weighted Wahba / Kabsch rotation fitting and its batched RANSAC variant.

Conventions: column vectors, rotations act as ``dst ≈ R @ src``. For the per-sequence alignment
(docs/design.md section 7) ``src`` holds directions in the sequence (SfM) frame and ``dst`` the
matched directions in the cube frame, so the estimate is ``R_cube_seq`` with
``x_cube = R_cube_seq @ x_seq``.

Everything here is batched over G independent groups (one group = one sequence, its K views'
pixels concatenated along N, padded points carrying zero weight). Nothing branches on tensor
values, calls ``.item()`` or moves data to the host, so the functions can run inside a training
step; ``torch.linalg.svd`` of the (G, 3, 3) cross-covariances is the only LAPACK/cuSOLVER call
(note that on CUDA PyTorch's SVD itself waits for its convergence flag). RANSAC's hypotheses
(hundreds of tiny solves per group) and its global weighted solution get the same optimum in
closed form instead (:func:`_rotation_closed_form`): a few dozen elementwise operations over
all of them at once cost less than one LAPACK call per matrix.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from lightning_canon import kernels

__all__ = [
    "KabschResult",
    "RansacWahbaResult",
    "WahbaResult",
    "kabsch",
    "ransac_wahba",
    "weighted_wahba",
]


class WahbaResult(NamedTuple):
    """Output of :func:`weighted_wahba`.

    Attributes:
        R: (G, 3, 3) rotations with ``dst ≈ R @ src``; identity where ``ok`` is False.
        ok: (G,) bool, False for all-zero weights, non-finite input, negative weights, or a
            rank-deficient cross-covariance (rotation not unique).
    """

    R: Tensor
    ok: Tensor


class KabschResult(NamedTuple):
    """Output of :func:`kabsch`.

    Attributes:
        R: (G, 3, 3) rotations with ``dst ≈ R @ src + t``; identity where ``ok`` is False.
        t: (G, 3) translations.
        ok: (G,) bool, as :attr:`WahbaResult.ok` of the centred points.
    """

    R: Tensor
    t: Tensor
    ok: Tensor


class RansacWahbaResult(NamedTuple):
    """Output of :func:`ransac_wahba`.

    Attributes:
        R: (G, 3, 3) rotations with ``dst ≈ R @ src``.
        inlier_ratio: (G,) weighted inlier ratio of ``R``,
            ``sum_i w_i [angle_i < inlier_deg] / sum_i w_i``.
        ok: (G,) bool; False where the group has fewer than ``sample_size`` positive-weight
            points, invalid input, or no valid fit at all. Such groups get the global weighted
            solution (identity where even that fails); never NaN.
        inliers: (G, N) bool inlier mask of ``R`` (positive-weight points only).
        mean_cosine: (G,) weighted mean of ``dst_i · R src_i`` over all positive-weight points.
        converged: (G,) bool, True where the last refinement refit reproduced its own inlier set
            (a fixed point of "refit on the inliers of the current rotation").
    """

    R: Tensor
    inlier_ratio: Tensor
    ok: Tensor
    inliers: Tensor
    mean_cosine: Tensor
    converged: Tensor


def _check_pairs(src: Tensor, dst: Tensor, weights: Tensor) -> None:
    if not isinstance(src, Tensor) or src.ndim != 3 or src.shape[-1] != 3:
        shape = tuple(src.shape) if isinstance(src, Tensor) else type(src).__name__
        raise ValueError(f"src must be a tensor of shape (G, N, 3), got {shape}")
    if not isinstance(dst, Tensor) or dst.shape != src.shape:
        shape = tuple(dst.shape) if isinstance(dst, Tensor) else type(dst).__name__
        raise ValueError(f"dst must have the shape of src {tuple(src.shape)}, got {shape}")
    if not isinstance(weights, Tensor) or weights.shape != src.shape[:2]:
        shape = tuple(weights.shape) if isinstance(weights, Tensor) else type(weights).__name__
        raise ValueError(
            f"weights must be a tensor of shape (G, N) = {tuple(src.shape[:2])}, got {shape}"
        )
    if not src.is_floating_point() or dst.dtype != src.dtype or weights.dtype != src.dtype:
        raise ValueError(
            "src, dst and weights must share one floating dtype, got "
            f"{src.dtype}, {dst.dtype}, {weights.dtype}"
        )


def _sanitize(src: Tensor, dst: Tensor, weights: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Zero out ignored points and flag invalid groups.

    A point is ignored when its weight is exactly 0 (whatever its coordinates, so padding may
    hold garbage). A used point with a non-finite weight or coordinate, or a negative weight,
    invalidates its whole group, which then gets all-zero weights. (Finite coordinates so large
    that their sum overflows count as non-finite.)

    Returns:
        src, dst with non-finite entries replaced by 0 (G, N, 3), weights (G, N), valid (G,).
    """
    used = weights != 0  # NaN != 0 is True: a NaN weight counts as used, hence invalid
    # One pass instead of three isfinite().all(): NaN and inf survive the sum.
    finite = torch.isfinite(src.sum(-1) + dst.sum(-1) + weights)
    bad = used & (~finite | (weights < 0))
    valid = ~bad.any(-1)  # (G,)
    keep = used & valid[:, None]
    w = torch.where(keep, weights, torch.zeros_like(weights))
    src = torch.where(keep[..., None], src, torch.zeros_like(src))
    dst = torch.where(keep[..., None], dst, torch.zeros_like(dst))
    return src, dst, w, valid


def _det3(M: Tensor) -> Tensor:
    """Determinant of (..., 3, 3) matrices as a triple product (no LU, no sync)."""
    return (M[..., 0, :] * torch.linalg.cross(M[..., 1, :], M[..., 2, :], dim=-1)).sum(-1)


def _default_rank_rtol(dtype: torch.dtype) -> float:
    return math.sqrt(torch.finfo(dtype).eps)


def _unit_max_abs(B: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """B scaled to unit max-abs, so tiny or huge weights neither under- nor overflow a solve.

    Non-finite matrices (overflow of huge inputs: LAPACK must not see them) become zero.

    Returns:
        ``(B_scaled, finite (...,), scale (..., 1, 1))``; zero matrices keep scale 0.
    """
    finite = torch.isfinite(B).flatten(-2).all(-1)
    B = torch.where(finite[..., None, None], B, 0.0)
    scale = B.abs().amax(dim=(-2, -1), keepdim=True)
    return B / scale.clamp_min(torch.finfo(B.dtype).tiny), finite, scale


def _rotation_from_cross_covariance(
    B: Tensor, valid: Tensor, rank_rtol: float | None = None
) -> WahbaResult:
    """Solve ``max_R tr(R^T B)`` over SO(3) for B = sum_i w_i dst_i src_i^T.

    With ``B = U diag(s) V^T`` the optimum is ``R = U diag(1, 1, d) V^T``, ``d = det(U V^T)``.
    The optimum is unique iff ``s_2 + d s_3 > 0`` (0-based singular values s_1 >= s_2 >= s_3
    written 1-based here); we require ``s_2 + d s_3 > rank_rtol * s_1`` (relative, so the
    criterion ignores the weights' overall scale). All points collinear or identical give a
    rank-1 B and fail it.

    Args:
        B: (..., 3, 3) cross-covariances.
        valid: (...,) bool, groups known to be valid so far.
        rank_rtol: relative tolerance, default ``sqrt(eps)`` of the dtype.

    Returns:
        WahbaResult with R (..., 3, 3) (identity where not ok) and ok (...,).
    """
    rtol = _default_rank_rtol(B.dtype) if rank_rtol is None else rank_rtol
    Bn, finite, scale = _unit_max_abs(B)
    U, S, Vh = torch.linalg.svd(Bn)
    d = torch.sign(_det3(U) * _det3(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    ones = torch.ones_like(d)
    U = U * torch.stack([ones, ones, d], dim=-1)[..., None, :]  # flip U's last column if d<0
    R = U @ Vh
    unique = (S[..., 1] + d * S[..., 2]) > rtol * S[..., 0]
    ok = valid & finite & unique & (scale[..., 0, 0] > 0) & torch.isfinite(R).flatten(-2).all(-1)
    eye = torch.eye(3, dtype=B.dtype, device=B.device).expand_as(R)
    R = torch.where(ok[..., None, None], R, eye)
    return WahbaResult(R=R, ok=ok)


def _rotation_closed_form(B: Tensor, valid: Tensor, rank_rtol: float | None = None) -> WahbaResult:
    """The optimum of :func:`_rotation_from_cross_covariance` without an SVD, for large batches.

    Same problem, same ``ok`` rule, computed in float64 from the invariants of B: with
    ``b = |B|_F^2``, ``a = |cof B|_F^2`` and ``det B``, the squared singular values are the roots
    of ``mu^3 - b mu^2 + a mu - det(B)^2`` (taken in trigonometric form). The largest eigenvalue
    of Davenport's matrix is ``lam = s_1 + s_2 + d s_3`` with ``d = sign det B``, polished by one
    Newton step on its characteristic quartic ``(lam^2 - b)^2 - 8 lam det B - 4 a``, and the
    rotation follows from FOAM (Markley, 1993):
    ``R = ((kappa + b) B + lam cof(B) - B B^T B) / zeta``, ``kappa = (lam^2 - b) / 2``,
    ``zeta = kappa lam - det B = (s_1 + s_2)(s_1 + d s_3)(s_2 + d s_3)``; unique, as in the SVD
    solution, iff ``s_2 + d s_3 > rank_rtol * s_1``.

    Agrees with the SVD solution to float32 rounding. Every operation is elementwise over the
    batch, so on CPU it is about three times as fast as batched ``torch.linalg.svd`` for
    hundreds of matrices, and slower for a handful (where the SVD path is used).

    Args:
        B: (..., 3, 3) cross-covariances.
        valid: (...,) bool, groups known to be valid so far.
        rank_rtol: relative tolerance, default ``sqrt(eps)`` of B's dtype.

    Returns:
        WahbaResult with R (..., 3, 3) in B's dtype (identity where not ok) and ok (...,).
    """
    rtol = _default_rank_rtol(B.dtype) if rank_rtol is None else rank_rtol
    Bd, finite, scale = _unit_max_abs(B.double())
    cof = torch.linalg.cross(Bd.roll(-1, dims=-2), Bd.roll(-2, dims=-2), dim=-1)  # cofactors
    det = (Bd[..., 0, :] * cof[..., 0, :]).sum(-1)
    b = Bd.square().sum((-2, -1))  # s1^2 + s2^2 + s3^2
    a = cof.square().sum((-2, -1))  # s1^2 s2^2 + s2^2 s3^2 + s3^2 s1^2
    # Roots of the depressed cubic nu^3 + p nu + q (mu = nu + b / 3), all real as B^T B >= 0.
    p = (a - b * b / 3.0).clamp_max(0.0)
    q = a * b / 3.0 - 2.0 * b.pow(3) / 27.0 - det * det
    r = (-p / 3.0).sqrt()
    cos3 = (-q / (2.0 * r.pow(3)).clamp_min(torch.finfo(Bd.dtype).tiny)).clamp(-1.0, 1.0)
    thirds = torch.arange(3, dtype=Bd.dtype, device=Bd.device) * (2.0 * math.pi / 3.0)
    angles = torch.acos(cos3)[..., None] / 3.0 - thirds  # no host-to-device copy
    mu = (b / 3.0)[..., None] + 2.0 * r[..., None] * torch.cos(angles)
    s = mu.clamp_min(0.0).sqrt().sort(dim=-1, descending=True).values  # (..., 3)
    d = torch.where(det < 0, -1.0, 1.0)
    lam = s[..., 0] + s[..., 1] + d * s[..., 2]
    t = lam * lam - b
    slope = 4.0 * lam * t - 8.0 * det
    lam = lam - torch.where(slope > 0, (t * t - 8.0 * det * lam - 4.0 * a) / slope, 0.0)
    kappa = 0.5 * (lam * lam - b)
    unique = (s[..., 1] + d * s[..., 2]) > rtol * s[..., 0]
    ok = valid & finite & unique & (scale[..., 0, 0] > 0)
    zeta = torch.where(ok, kappa * lam - det, 1.0)
    R = (kappa + b)[..., None, None] * Bd + lam[..., None, None] * cof
    R = (R - Bd @ Bd.transpose(-1, -2) @ Bd) / zeta[..., None, None]
    ok = ok & torch.isfinite(R).flatten(-2).all(-1)
    eye = torch.eye(3, dtype=R.dtype, device=R.device).expand_as(R)
    return WahbaResult(R=torch.where(ok[..., None, None], R, eye).to(B.dtype), ok=ok)


def weighted_wahba(
    src: Tensor, dst: Tensor, weights: Tensor, rank_rtol: float | None = None
) -> WahbaResult:
    """Weighted Wahba / Kabsch rotation per group (no translation, no centring).

    Solves, for every group g,

        R_g = argmin_{R in SO(3)} sum_i w_gi || dst_gi - R @ src_gi ||^2,

    i.e. maximises ``tr(R^T B_g)`` with ``B_g = sum_i w_gi dst_gi src_gi^T``, via the SVD of the
    3x3 ``B_g`` and the determinant sign fix. For the alignment, ``src = v`` (sequence frame)
    and ``dst = v_match`` (cube frame) give ``R = R_cube_seq`` (``x_cube = R_cube_seq @ x_seq``).

    Args:
        src: (G, N, 3) source points or directions.
        dst: (G, N, 3) target points or directions, same dtype.
        weights: (G, N) non-negative weights; a zero weight ignores the point (padding may hold
            any value there, NaN included).
        rank_rtol: tolerance of the uniqueness test on B's singular values (see
            ``_rotation_from_cross_covariance``); default ``sqrt(eps)`` of the dtype.

    Returns:
        WahbaResult: R (G, 3, 3) and ok (G,). Where ok is False (all weights zero, a used point
        non-finite or with negative weight, or B rank-deficient, e.g. all points collinear) R is
        the identity; R is never NaN.

    >>> src = torch.eye(3, dtype=torch.float64)[None]
    >>> Rz = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    >>> res = weighted_wahba(src, src @ Rz.T, torch.ones(1, 3, dtype=torch.float64))
    >>> bool(torch.allclose(res.R[0], Rz)), bool(res.ok[0])
    (True, True)
    """
    _check_pairs(src, dst, weights)
    with torch.autocast(device_type=src.device.type, enabled=False):
        src, dst, w, valid = _sanitize(src, dst, weights)
        B = torch.einsum("gn,gni,gnj->gij", w, dst, src)  # (G, 3, 3)
        return _rotation_from_cross_covariance(B, valid, rank_rtol)


def kabsch(src: Tensor, dst: Tensor, weights: Tensor | None = None) -> KabschResult:
    """Weighted rigid fit (Kabsch) per group: ``dst ≈ R @ src + t``, det R = +1.

    Solves ``min_{R, t} sum_i w_gi || dst_gi - (R @ src_gi + t) ||^2``: with the weighted means
    ``c_src``, ``c_dst``, ``R`` is :func:`weighted_wahba` of the centred points and
    ``t = c_dst - R @ c_src``.

    Args:
        src: (G, N, 3) source points.
        dst: (G, N, 3) target points, same dtype.
        weights: (G, N) non-negative weights, or None for all ones.

    Returns:
        KabschResult: R (G, 3, 3), t (G, 3), ok (G,); ``ok`` is False for fewer than three
        non-collinear points (the rotation is not unique), R is then the identity.

    >>> src = torch.eye(3, dtype=torch.float64)[None]
    >>> fit = kabsch(src, src + torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    >>> fit.t[0].tolist(), bool(fit.ok[0])
    ([1.0, 2.0, 3.0], True)
    """
    if weights is None and isinstance(src, Tensor):
        weights = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    _check_pairs(src, dst, weights)
    w = weights[..., None]  # (G, N, 1)
    total = w.sum(-2).clamp_min(torch.finfo(src.dtype).tiny)  # (G, 1)
    c_src = torch.where(w != 0, w * src, 0.0).sum(-2) / total  # (G, 3)
    c_dst = torch.where(w != 0, w * dst, 0.0).sum(-2) / total
    res = weighted_wahba(src - c_src[:, None], dst - c_dst[:, None], weights)
    t = c_dst - (res.R @ c_src[..., None])[..., 0]
    return KabschResult(R=res.R, t=t, ok=res.ok)


def _prepare_directions(src: Tensor, dst: Tensor, weights: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Sanitize, normalise to unit length and drop zero-length vectors (weight -> 0).

    Same validity rules as ``_sanitize``, fused into few passes over the (G, N) data because
    this runs on every training step.

    Returns:
        pairs (G, 9, N): column i is vec(d_i s_i^T) (row-major) for the unit vectors s_i, d_i,
        so ``d_i · R s_i = <vec(R), pairs[:, :, i]>``; weights (G, N); valid (G,).
    """
    used = weights != 0
    finite = torch.isfinite(src.sum(-1) + dst.sum(-1) + weights)  # (G, N)
    valid = ~(used & (~finite | (weights < 0))).any(-1)  # (G,)
    tiny = torch.finfo(src.dtype).tiny
    ns, nd = src.norm(dim=-1), dst.norm(dim=-1)
    keep = used & finite & valid[:, None] & (ns > tiny) & (nd > tiny)
    w = torch.where(keep, weights, 0.0)
    inv = torch.where(keep, 1.0 / (ns * nd).clamp_min(tiny), 0.0)
    G, N, _ = src.shape
    outer = dst.transpose(1, 2)[:, :, None, :] * src.transpose(1, 2)[:, None, :, :]  # (G,3,3,N)
    pairs = (outer * inv[:, None, None, :]).reshape(G, 9, N)
    pairs = pairs.masked_fill_(~keep[:, None, :], 0.0)  # garbage * 0 would be NaN
    return pairs, w, valid


def _uniform_draws(
    weights: Tensor, iterations: int, sample_size: int, generator: torch.Generator | None
) -> Tensor:
    """The (G, I, S) float64 uniform draws behind :func:`_sample_by_weight`."""
    shape = (weights.shape[0], iterations, sample_size)
    return torch.rand(shape, generator=generator, device=weights.device, dtype=torch.float64)


def _sample_by_weight(
    weights: Tensor, iterations: int, sample_size: int, generator: torch.Generator | None
) -> Tensor:
    """Draw ``sample_size`` distinct indices per hypothesis, successively by remaining weight.

    Exact sampling without replacement (the same law as ``torch.multinomial(w, k, False)``) by
    inverse CDF: the k-th index is ``searchsorted(cumsum(w), x)`` for ``x`` uniform on the
    weight left after removing earlier picks, mapped back over the removed intervals. Cost is
    O(iterations * sample_size^2 * log N) per group instead of O(iterations * N) for Gumbel keys.

    Args:
        weights: (G, N) non-negative weights.
        iterations: hypotheses per group, I.
        sample_size: points per hypothesis, S.
        generator: torch.Generator on the weights' device, or None for the default one.

    Returns:
        (G, I, S) int64 indices. Groups with fewer than S positive weights repeat indices.
    """
    G, N = weights.shape
    u = _uniform_draws(weights, iterations, sample_size, generator)
    w = weights.double()
    c_incl = w.cumsum(-1)  # (G, N)
    total = c_incl[:, -1:]  # (G, 1)
    starts: list[Tensor] = []
    widths: list[Tensor] = []
    picks: list[Tensor] = []
    removed = torch.zeros((G, iterations), dtype=w.dtype, device=w.device)
    for k in range(sample_size):  # S is tiny and static: a loop over slots, not data
        x = u[..., k] * (total - removed)  # (G, I) position in the remaining weight
        if k > 0:
            hole_start, order = torch.stack(starts, -1).sort(dim=-1)  # (G, I, k)
            hole_width = torch.stack(widths, -1).gather(-1, order)
            for j in range(k):
                x = x + torch.where(x >= hole_start[..., j], hole_width[..., j], 0.0)
        idx = torch.searchsorted(c_incl, x, right=True).clamp_max(N - 1)  # (G, I)
        wi = w.gather(1, idx)
        starts.append(c_incl.gather(1, idx) - wi)
        widths.append(wi)
        removed = removed + wi
        picks.append(idx)
    return torch.stack(picks, -1)  # (G, I, S)


_CPU_BLOCK_ELEMENTS = 1 << 20


def _point_chunk(groups: int, points: int, iterations: int, device: torch.device) -> int:
    """Points scored per chunk: all at once on accelerators, ~2^20 cosines (4 MB fp32) on CPU."""
    if device.type != "cpu":
        return points
    return max(256, _CPU_BLOCK_ELEMENTS // max(1, groups * iterations))


def _weighted_pair_sum(pairs: Tensor, w: Tensor) -> Tensor:
    """``sum_i w_i pairs[:, :, i]``: (G, 9, N), (G, N) -> (G, 9) cross-covariances.

    A multiply and a reduction over the contiguous point axis: a (G, 9, N) x (G, N, 1) batched
    matrix-vector product costs about three times as much on CPU.
    """
    return (pairs * w[:, None, :]).sum(-1)


def _refit_on_inliers(
    R: Tensor, pairs: Tensor, w: Tensor, cos_thr: float, min_points: int
) -> tuple[Tensor, Tensor, Tensor]:
    """One local step: inliers of R, then the weighted Wahba fit on them.

    Args:
        R: (G, 3, 3); pairs: (G, 9, N) from ``_prepare_directions``; w: (G, N).

    Returns:
        R_fit (G, 3, 3), ok (G,) (fit valid and >= min_points inliers), inliers (G, N) bool.
    """
    G = R.shape[0]
    cos = torch.bmm(R.reshape(G, 1, 9), pairs)[:, 0]  # (G, N)
    inl = (cos > cos_thr) & (w > 0)
    enough = inl.sum(-1) >= min_points
    B = _weighted_pair_sum(pairs, torch.where(inl, w, 0.0)).view(G, 3, 3)
    fit = _rotation_from_cross_covariance(B, enough)
    return fit.R, fit.ok, inl


def _check_ransac_args(iterations: int, sample_size: int, inlier_deg: float, refine_steps: int):
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if sample_size < 2:
        raise ValueError(
            f"sample_size must be >= 2 (two directions fix a rotation), got {sample_size}"
        )
    if not 0.0 < inlier_deg < 180.0:
        raise ValueError(f"inlier_deg must lie in (0, 180), got {inlier_deg}")
    if refine_steps < 0:
        raise ValueError(f"refine_steps must be >= 0, got {refine_steps}")


def ransac_wahba(
    src: Tensor,
    dst: Tensor,
    weights: Tensor,
    iterations: int = 100,
    sample_size: int = 4,
    inlier_deg: float = 25.0,
    refine_steps: int = 3,
    generator: torch.Generator | None = None,
) -> RansacWahbaResult:
    """Robust weighted Wahba by RANSAC with local refinement, all groups and hypotheses at once.

    Directions are normalised first (``src``, ``dst`` unit vectors; zero-length ones ignored).
    Algorithm (docs/design.md section 7), per group g and with ``c_i(R) = dst_i · R src_i``:

    1. ``iterations`` hypotheses, each from ``sample_size`` distinct points drawn successively
       with probability proportional to the remaining weight, fit by Wahba with unit weights
       (the draw already accounts for the weights), in closed form.
    2. Inliers ``c_i(R) > cos(inlier_deg)``; score
       ``sum_i w_i [inlier_i] + 1e-3 * sum_i w_i c_i(R) / sum_i w_i``; best hypothesis wins.
    3. Refit by weighted Wahba on the best hypothesis' inliers if it has >= ``sample_size`` of
       them, else fall back to the global weighted solution.
    4. Local refinement, ``refine_steps`` times: refit on the inliers of the current rotation
       (a step that would leave < ``sample_size`` inliers keeps the current rotation). A fixed
       number of steps keeps it free of host syncs; once the inlier set stops changing the step
       is a fixed point, reported by ``converged``.

    On the CPU, for float32 input, the compiled kernels (:mod:`lightning_canon.kernels`) run
    the same steps group by group in one call, from the same uniform draws, every rotation
    (refits included) in closed form; the result agrees with the tensor version below to
    float32 rounding. The tensor version: scoring is the batched product
    ``(G, I, 9) @ (G, 9, N)`` giving all ``c_i``, as
    ``c_i(R) = <vec(R), vec(dst_i src_i^T)>``; on CPU it runs over fixed-size chunks of points
    of about 2^20 cosines (cache-sized), elsewhere in one product (G * I * N floats, 52 MB in
    fp32 for G=8, I=100, N=16384).

    Args:
        src: (G, N, 3) directions in the source frame (sequence frame for the alignment).
        dst: (G, N, 3) matched directions in the target frame (cube frame).
        weights: (G, N) non-negative weights, zero = ignored (padding).
        iterations: hypotheses per group.
        sample_size: points per hypothesis; also the minimum inlier count for a refit.
        inlier_deg: inlier threshold on the angle between ``R src_i`` and ``dst_i``, degrees.
        refine_steps: local refinement refits after the first refit.
        generator: torch.Generator on the input's device for the hypothesis draws.

    Returns:
        RansacWahbaResult with R (G, 3, 3) such that ``dst ≈ R @ src``.
    """
    _check_pairs(src, dst, weights)
    _check_ransac_args(iterations, sample_size, inlier_deg, refine_steps)
    with torch.autocast(device_type=src.device.type, enabled=False):
        G, N, _ = src.shape
        cos_thr = math.cos(math.radians(inlier_deg))
        if (
            src.dtype == torch.float32
            and kernels.available(src)
            and sample_size <= kernels.MAX_SAMPLE_SIZE
        ):
            # The same algorithm in compiled passes (CPU), group by group, every rotation
            # solved in closed form, from the same uniform draws.
            pairs, w, valid = kernels.direction_pairs(src, dst, weights)
            u = _uniform_draws(w, iterations, sample_size, generator)
            idx = kernels.sample_by_weight(w, u)
            rtol = _default_rank_rtol(pairs.dtype)
            R, ok, inliers, ratio, mean_cos, converged = kernels.ransac_wahba_groups(
                pairs, w, valid, idx, cos_thr, refine_steps, rtol
            )
            return RansacWahbaResult(R, ratio, ok, inliers, mean_cos, converged)
        pairs, w, valid = _prepare_directions(src, dst, weights)  # (G, 9, N), (G, N), (G,)
        # 1. hypotheses
        idx = _sample_by_weight(w, iterations, sample_size, generator)  # (G, I, S)
        denom = w.sum(-1).clamp_min(torch.finfo(w.dtype).tiny)  # (G,) total weight
        positive = w > 0
        enough_points = positive.sum(-1) >= sample_size
        B_all = _weighted_pair_sum(pairs, w)  # (G, 9)
        flat_idx = idx.view(G, iterations * sample_size)
        sample_pairs = pairs.gather(2, flat_idx[:, None, :].expand(-1, 9, -1))  # (G, 9, I*S)
        sample_pairs = sample_pairs.view(G, 9, iterations, sample_size)
        sample_w = (w.gather(1, flat_idx) > 0).to(w.dtype).view(G, iterations, sample_size)
        B_h = torch.einsum("gis,gkis->gik", sample_w, sample_pairs)  # (G, I, 9)
        # The hypotheses and the global weighted solution (the last column) in one solve.
        fits = _rotation_closed_form(
            torch.cat([B_h, B_all[:, None]], dim=1).view(G, iterations + 1, 3, 3),
            valid[:, None].expand(G, iterations + 1),
        )
        hyp = WahbaResult(R=fits.R[:, :iterations], ok=fits.ok[:, :iterations])
        global_fit = WahbaResult(R=fits.R[:, iterations], ok=fits.ok[:, iterations])
        R_h = hyp.R.reshape(G, iterations, 9)

        # 2. scores: hypotheses x points cosines, reduced to inlier weight sums. On CPU in
        # chunks of points so each (G, I, n) block stays in cache and pairs are read once
        # (several times faster there than one (G, I, N) product); elsewhere in one product.
        chunk = _point_chunk(G, N, iterations, pairs.device)
        inlier_sum = torch.zeros((G, 1, iterations), dtype=w.dtype, device=w.device)
        for start in range(0, N, chunk):  # fixed-size chunks of points, not data-dependent
            stop = min(N, start + chunk)
            hit = torch.bmm(R_h, pairs[:, :, start:stop]).gt_(cos_thr)  # (G, I, n) in {0, 1}
            inlier_sum += torch.bmm(w[:, None, start:stop], hit.transpose(1, 2))  # (G, 1, I)
        inlier_sum = inlier_sum[:, 0]  # (G, I)
        mean_cos = (R_h * B_all[:, None]).sum(-1) / denom[:, None]  # sum_i w_i c_i / sum_i w_i
        score = inlier_sum + 1e-3 * mean_cos
        score = torch.where(hyp.ok, score, torch.full_like(score, -math.inf))
        best = score.argmax(-1)  # (G,)
        R_best = hyp.R[torch.arange(G, device=best.device), best]  # (G, 3, 3)
        found = hyp.ok.any(-1)

        # 3. refit on the best inlier set, else the global solution
        R_fit, fit_ok, fit_set = _refit_on_inliers(R_best, pairs, w, cos_thr, sample_size)
        fit_ok = fit_ok & found
        R = torch.where(fit_ok[:, None, None], R_fit, global_fit.R)
        any_ok = fit_ok | global_fit.ok
        fitted = fit_ok

        # 4. local refinement
        for _ in range(refine_steps):
            R_new, new_ok, new_set = _refit_on_inliers(R, pairs, w, cos_thr, sample_size)
            R = torch.where(new_ok[:, None, None], R_new, R)
            fit_set = torch.where(new_ok[:, None], new_set, fit_set)
            fitted = fitted | new_ok

        ok = valid & enough_points & any_ok
        R = torch.where(ok[:, None, None], R, global_fit.R)  # identity if global failed too
        cos_final = torch.bmm(R.reshape(G, 1, 9), pairs)[:, 0]  # (G, N)
        inliers = (cos_final > cos_thr) & positive
        return RansacWahbaResult(
            R=R,
            inlier_ratio=torch.where(inliers, w, 0.0).sum(-1) / denom,
            ok=ok,
            inliers=inliers,
            mean_cosine=(w * cos_final).sum(-1) / denom,
            converged=ok & fitted & (inliers == fit_set).all(-1),
        )
