"""Convention mapping: the fixed rotation between the learned canonical frame and a dataset's.

With ``R = R_cam_obj`` (``x_cam = R @ x_obj``), a prediction expressed in the learned frame and
the ground truth in the dataset's object frame satisfy
``x_cam = R_pred @ x_learned = R_gt @ x_dataset``, so ``x_learned = B @ x_dataset`` with
``B = R_pred^T R_gt = R_learned_dataset``: the difference is a right factor,
``R_gt ~ R_pred @ B`` (docs/design.md section 10; the paper writes the same mapping as a left factor
because it uses the transposed convention). One ``B`` per category is fitted on a dataset's
training split and applied to its test predictions with :func:`apply_mapping`.

Fitting (:func:`convention_mapping`) minimises the chordal distance
``sum_i || R_pred_i @ B - R_gt_i ||_F^2 = const - 2 trace(B^T sum_i R_pred_i^T R_gt_i)``,
whose minimiser over SO(3) is ``B = proj_SO3(sum_i R_pred_i^T R_gt_i)`` (the chordal L2 mean
of the per-sample mappings ``A_i = R_pred_i^T R_gt_i``). Wild predictions (a failed PnP, a
flipped frame) are handled by a one-sample RANSAC over candidate ``A_i`` followed by refits on
the inliers, so the mean is taken over inliers only.

Symmetric categories (object-side symmetry, see :mod:`lightning_canon.eval.metrics`):

- s in {2, 4}: ``R_gt`` is only known up to ``R_gt @ S_k``, ``S_k = R_y(2 pi k / s)``. The fit
  alternates between choosing for each sample the equivalent ``R_gt_i @ S_k`` closest to
  ``R_pred_i @ B`` and re-averaging ``B = proj_SO3(sum_i R_pred_i^T R_gt_i S_k(i))``. The
  result is defined up to ``B @ S_k`` (every such B scores the same).
- s = 0 (continuous about up): the metric only compares up axes,
  ``angle(R_gt_i e_y, R_pred_i B e_y) = angle(u_i, B e_y)`` with ``u_i = R_pred_i^T R_gt_i e_y``
  the dataset's up axis seen in the learned frame. Wahba's problem on the pairs
  ``(e_y -> u_i)``, ``min_B sum_i ||u_i - B e_y||^2``, only constrains ``b = B e_y`` and is
  solved by ``b = normalize(sum_i u_i)``; ``B`` is returned as the smallest rotation taking
  ``e_y`` to ``b`` (any ``B @ R_y(theta)`` is equally good).

The class belongs to each sample, not to the category: a mug is symmetric about up only when
its handle is hidden. A category whose samples mix classes sums each sample's own term of the
same chordal cost, ``||R_pred_i B - R_gt_i S_k(i)||_F^2`` for s_i in {1, 2, 4} (``S_k = I``
for s_i = 1) and ``||B e_y - u_i||^2`` for s_i = 0, which is
``const - 2 trace(B^T M)`` with ``M = sum_{s_i > 0} A_i S_k(i) + sum_{s_i = 0} u_i e_y^T``:
``B = proj_SO3(M)``, alternating with the choice of ``S_k(i)`` as above. Every sample weighs
on the up axis ``B e_y`` (the second column of ``A_i S_k`` is ``u_i`` too); only those with
s_i > 0 fix the rotation about it. A category with one class throughout is fitted exactly as
that class alone.

:func:`oracle_cube_mapping` is the research code's protocol: per category, on the TEST set,
pick the best of the 24 cube rotations (by Acc@30, as :mod:`lightning_canon.eval.protocol`).
It is tuned on the data it is scored on, so its numbers are an ORACLE and must be reported
separately from the train-split mapping.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from lightning_canon.eval.metrics import (
    _vector_angle_deg,
    accuracy_at,
    symmetric_rotation_error_deg,
)
from lightning_canon.geometry.rotations import geodesic_deg, project_to_so3, rotation_y

__all__ = [
    "OracleMapping",
    "apply_category_mappings",
    "apply_mapping",
    "convention_mapping",
    "cube_rotations",
    "fit_category_mappings",
    "oracle_cube_mapping",
]


def _check_pairs(R_pred: Tensor, R_gt: Tensor) -> None:
    for name, R in (("R_pred", R_pred), ("R_gt", R_gt)):
        if not isinstance(R, Tensor) or R.ndim != 3 or tuple(R.shape[-2:]) != (3, 3):
            shape = tuple(R.shape) if isinstance(R, Tensor) else type(R).__name__
            raise ValueError(f"{name} must be a tensor of shape (N, 3, 3), got {shape}")
    if R_pred.shape != R_gt.shape:
        raise ValueError(
            f"R_pred and R_gt must both have shape (N, 3, 3), got {tuple(R_pred.shape)} and "
            f"{tuple(R_gt.shape)}"
        )
    if R_pred.shape[0] == 0:
        raise ValueError("R_pred and R_gt must hold at least one pair, got N = 0")


def apply_mapping(R_pred: Tensor, B: Tensor) -> Tensor:
    """Express predictions in the dataset's convention: ``R_pred @ B``.

    Args:
        R_pred: (..., 3, 3) predicted ``R_cam_learned``.
        B: (3, 3) or broadcastable ``R_learned_dataset``.

    Returns:
        (..., 3, 3) ``R_cam_dataset`` estimates.
    """
    return R_pred @ B.to(R_pred)


def cube_rotations(dtype: torch.dtype = torch.float64, device=None) -> Tensor:
    """The 24 proper rotations of the cube: signed permutation matrices with det +1.

    Args:
        dtype: Output dtype.
        device: Output device.

    Returns:
        (24, 3, 3) rotations, the identity first.

    Example:
        >>> cube_rotations().shape
        torch.Size([24, 3, 3])
    """
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            M = torch.zeros(3, 3, dtype=torch.float64)
            for row, col in enumerate(perm):
                M[row, col] = signs[row]
            if torch.det(M) > 0:
                mats.append(M)
    return torch.stack(mats).to(dtype=dtype, device=device)


def _min_rotation_from_y(b: Tensor) -> Tensor:
    """Smallest rotation R with ``R @ e_y = b`` for a unit 3-vector b (pi about x if b = -e_y)."""
    e_y = torch.tensor([0.0, 1.0, 0.0], dtype=b.dtype, device=b.device)
    axis = torch.linalg.cross(e_y, b, dim=-1)
    s, c = axis.norm(), torch.dot(e_y, b)
    if s < 1e-9:
        if c > 0:
            return torch.eye(3, dtype=b.dtype, device=b.device)
        return torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=b.dtype, device=b.device))
    k = axis / s
    Kx = torch.zeros(3, 3, dtype=b.dtype, device=b.device)
    Kx[0, 1], Kx[0, 2], Kx[1, 2] = -k[2], k[1], -k[0]
    Kx = Kx - Kx.T
    return torch.eye(3, dtype=b.dtype, device=b.device) + s * Kx + (1 - c) * (Kx @ Kx)


def _candidate_indices(n: int, max_candidates: int, generator: torch.Generator) -> Tensor:
    if n <= max_candidates:
        return torch.arange(n)
    return torch.randperm(n, generator=generator)[:max_candidates]


def _fit_up_axis(
    A: Tensor, inlier_deg: float, iterations: int, max_candidates: int, gen: torch.Generator
) -> Tensor:
    u = A[:, :, 1]  # (N, 3): u_i = A_i e_y, the dataset up axis in the learned frame
    cand = u[_candidate_indices(u.shape[0], max_candidates, gen)]  # (C, 3)
    ang = _vector_angle_deg(cand[:, None, :], u[None, :, :])  # (C, N)
    scores = (ang < inlier_deg).sum(dim=1)
    b = cand[int(scores.argmax())]
    for _ in range(iterations):
        inl = _vector_angle_deg(u, b[None]) < inlier_deg
        if int(inl.sum()) == 0:
            break
        b_new = torch.nn.functional.normalize(u[inl].sum(dim=0), dim=0)
        converged = float(_vector_angle_deg(b_new, b)) < 1e-9
        b = b_new
        if converged:
            break
    return _min_rotation_from_y(b)


def convention_mapping(
    R_pred: Tensor,
    R_gt: Tensor,
    symmetry: int | Tensor = 1,
    robust: bool = True,
    inlier_deg: float = 30.0,
    iterations: int = 10,
    max_candidates: int = 256,
    max_score_samples: int = 2048,
    seed: int = 0,
) -> Tensor:
    """Fit B with ``R_gt ~ R_pred @ B`` (chordal mean, symmetry-aware, robust to outliers).

    Without ``robust``: ``B = proj_SO3(sum_i R_pred_i^T R_gt_i)`` for s = 1, ``b =
    normalize(sum_i u_i)`` for s = 0, and for s in {2, 4} the alternation over all samples,
    started from the candidate ``A_i`` with the least total symmetric error (a plain
    chordal mean would average incompatible symmetric copies); samples of mixed classes use
    the same alternation on ``M`` (module docstring). With ``robust``: the initial B is the
    candidate ``A_i`` (or up axis ``u_i``) among up to ``max_candidates`` samples (of class
    1, 2 or 4 where classes are mixed) with the least truncated cost
    ``sum_i min(err_i, inlier_deg)``, ``err_i`` each sample's symmetric error under its own
    class (most inliers, then tightest); each refit averages over the current inliers only,
    until B stops moving.

    Args:
        R_pred: (N, 3, 3) predicted ``R_cam_learned``.
        R_gt: (N, 3, 3) ground-truth ``R_cam_dataset``.
        symmetry: Symmetry class, one of 0, 1, 2, 4: an int for all samples, or an (N,)
            integer tensor with each sample's own class (mixed classes are fitted jointly, see
            the module docstring).
        robust: Trim outliers (RANSAC initialisation + inlier refits).
        inlier_deg: Inlier threshold on the symmetric error, in degrees.
        iterations: Maximum number of refits.
        max_candidates: Samples tried as one-sample hypotheses.
        max_score_samples: Samples used to score the hypotheses.
        seed: Seed for subsampling the candidates when N > max_candidates.

    Returns:
        (3, 3) B in the dtype of ``R_pred``; apply with :func:`apply_mapping`.
    """
    _check_pairs(R_pred, R_gt)
    classes = _sample_classes(symmetry, R_pred.shape[0])
    dtype = R_pred.dtype
    R_pred64, R_gt64 = R_pred.double(), R_gt.double()
    A = R_pred64.transpose(-1, -2) @ R_gt64  # (N, 3, 3): per-sample B estimates
    gen = torch.Generator().manual_seed(seed)
    trim = inlier_deg if robust else 360.0  # 360 deg: every sample is an inlier

    if isinstance(classes, int) and classes == 0:
        if not robust:
            b = torch.nn.functional.normalize(A[:, :, 1].sum(dim=0), dim=0)
            return _min_rotation_from_y(b).to(dtype)
        return _fit_up_axis(A, inlier_deg, iterations, max_candidates, gen).to(dtype)
    if isinstance(classes, int) and classes == 1 and not robust:
        return project_to_so3(A.sum(dim=0)).to(dtype)
    classes = torch.full((A.shape[0],), classes) if isinstance(classes, int) else classes
    fit = _fit_classes(A, classes, trim, iterations, max_candidates, max_score_samples, gen)
    return fit.to(dtype)


def _sample_classes(symmetry: int | Tensor, n: int) -> int | Tensor:
    """The one class of all n samples as an int, or their (n,) classes where they differ."""
    if isinstance(symmetry, Tensor):
        if symmetry.is_floating_point() or symmetry.dtype == torch.bool:
            raise ValueError(f"symmetry must hold integers in (0, 1, 2, 4), got {symmetry.dtype}")
        if tuple(symmetry.shape) not in ((), (n,)):
            raise ValueError(
                f"symmetry must be an int or have shape ({n},), got {tuple(symmetry.shape)}"
            )
        classes = symmetry.long().cpu().reshape(-1).expand(n)
        bad = sorted(set(classes.tolist()) - {0, 1, 2, 4})
        if bad:
            raise ValueError(f"symmetry must hold values in (0, 1, 2, 4), got {bad}")
        if bool((classes == classes[0]).all()):
            return int(classes[0])
        return classes
    if isinstance(symmetry, bool) or symmetry not in (0, 1, 2, 4):
        raise ValueError(f"symmetry must be one of 0, 1, 2, 4, got {symmetry!r}")
    return int(symmetry)


def _fit_classes(
    A: Tensor,
    classes: Tensor,
    trim: float,
    iterations: int,
    max_candidates: int,
    max_score_samples: int,
    gen: torch.Generator,
) -> Tensor:
    """B for samples of classes 1, 2 and 4 (and 0 among them), ``B = proj_SO3(M)``.

    See the module docstring. Samples of class 0 are scored and averaged on their up axis
    ``u_i`` only; the one-sample hypotheses come from the samples of class 1, 2 or 4, which
    are never absent here (a single class is not 0, and of two classes at most one is 0).
    """
    n, device = A.shape[0], A.device
    classes = classes.to(device)
    full = classes != 0  # (N,): the class fixes the rotation about up
    order = torch.where(full, classes, torch.ones_like(classes)).double()  # s_i, 1 for class 0
    steps = torch.arange(4, dtype=torch.float64, device=device)
    k = torch.remainder(steps[None], order[:, None])  # (N, 4)
    # (N, 4, 3, 3): A_i R_y(2 pi (k mod s_i) / s_i), the symmetric copies, repeated up to 4
    A_sym = A[:, None] @ rotation_y(k * (2 * math.pi) / order[:, None])
    u = A[:, :, 1]  # (N, 3)
    e_y = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64, device=device)

    def errors(B: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
        """Symmetric error of B (..., 3, 3) on each sample of rows, and the chosen copy k.

        Returns (..., R) errors and copies (k is 0 for class 0, whose error is on up only).
        """
        best_err, best_k = geodesic_deg(A_sym[rows], B[..., None, None, :, :]).min(dim=-1)
        up_err = _vector_angle_deg(*torch.broadcast_tensors(u[rows], B[..., None, :, 1]))
        return torch.where(full[rows], best_err, up_err), best_k

    full_idx = torch.nonzero(full).reshape(-1).cpu()
    picked = full_idx[_candidate_indices(full_idx.numel(), max_candidates, gen)]
    cand = A[picked.to(device)]  # (C, 3, 3): one-sample hypotheses
    scored = _candidate_indices(n, max_score_samples, gen).to(device)
    costs = torch.cat(
        [
            errors(cand[i : i + 16], scored)[0].clamp_max(trim).sum(dim=-1)
            for i in range(0, cand.shape[0], 16)
        ]
    )  # (C,): truncated cost, 16 candidates at a time
    B = cand[int(costs.argmin())]

    rows = torch.arange(n, device=device)
    for _ in range(iterations):
        err, best_k = errors(B, rows)
        inl = err < trim
        if not bool((inl & full).any()):
            break
        chosen = A_sym[rows, best_k]  # (N, 3, 3)
        M = chosen[inl & full].sum(dim=0) + torch.outer(u[inl & ~full].sum(dim=0), e_y)
        B_new = project_to_so3(M)
        moved = float(geodesic_deg(B_new, B))
        B = B_new
        if moved < 1e-9:
            break
    return B


class OracleMapping(NamedTuple):
    """ORACLE convention mapping: chosen on the evaluation set itself (report separately).

    Attributes:
        B: (3, 3) the chosen cube rotation, ``R_gt ~ R_pred @ B``.
        index: Its index in :func:`cube_rotations`.
        median_deg: Median symmetric error after mapping, on the same set.
        acc30: Acc@30 after mapping, on the same set.
        criterion: "median" or "acc30", what was optimised.
    """

    B: Tensor
    index: int
    median_deg: float
    acc30: float
    criterion: str


def oracle_cube_mapping(
    R_pred: Tensor,
    R_gt: Tensor,
    symmetry: Tensor | int = 1,
    criterion: str = "acc30",
) -> OracleMapping:
    """ORACLE: the cube rotation that best maps predictions to ground truth ON THIS SET.

    The research code's protocol: per category, evaluate ``R_pred @ C`` for each of the 24 cube
    rotations C and keep the one with the highest Acc@30 (the protocol's criterion, see
    :mod:`lightning_canon.eval.protocol`) or the lowest median symmetric error.
    Because it is tuned on the test set, numbers obtained with it are an upper bound, not a
    transfer result.

    Args:
        R_pred: (N, 3, 3) predicted ``R_cam_learned``.
        R_gt: (N, 3, 3) ground-truth ``R_cam_dataset``.
        symmetry: Symmetry class, an int or an (N,) integer tensor.
        criterion: "acc30" (ties broken by the median) or "median" (ties broken by Acc@30).

    Returns:
        An :class:`OracleMapping`.
    """
    _check_pairs(R_pred, R_gt)
    if criterion not in ("median", "acc30"):
        raise ValueError(f"criterion must be 'median' or 'acc30', got {criterion!r}")
    cubes = cube_rotations(dtype=R_pred.dtype, device=R_pred.device)  # (24, 3, 3)
    best = None
    for index, C in enumerate(cubes):
        errors = symmetric_rotation_error_deg(R_gt, R_pred @ C, symmetry)
        errors = torch.nan_to_num(errors.double(), nan=180.0)
        median, acc30 = float(errors.median()), float(accuracy_at(errors, 30.0))
        key = (median, -acc30) if criterion == "median" else (-acc30, median)
        if best is None or key < best[0]:
            best = (key, index, median, acc30)
    _, index, median, acc30 = best
    return OracleMapping(cubes[index], index, median, acc30, criterion)


def fit_category_mappings(
    R_pred: Tensor,
    R_gt: Tensor,
    categories: Sequence[str],
    symmetry: Tensor | Callable[[str], int] | Mapping[str, int],
    ok: Tensor | None = None,
    **kwargs,
) -> dict[str, Tensor]:
    """One :func:`convention_mapping` per category, each sample with its own symmetry class.

    Args:
        R_pred: (N, 3, 3) predicted ``R_cam_learned`` (the dataset's training split).
        R_gt: (N, 3, 3) ground truth.
        categories: N category names.
        symmetry: (N,) integer tensor, each sample's symmetry class (a category may mix
            classes, e.g. a mug whose handle is visible in some images only); or category
            name -> class (e.g. :func:`lightning_canon.eval.symmetry.symmetry_of` or its
            table) when the class is the category's.
        ok: (N,) bool, the samples to fit on (e.g. those with a pose); None uses all. A
            category without any such sample gets no mapping.
        **kwargs: Passed to :func:`convention_mapping`.

    Returns:
        Category name -> (3, 3) B, for the categories with at least one sample in ``ok``.
    """
    _check_pairs(R_pred, R_gt)
    n = R_pred.shape[0]
    if len(categories) != n:
        raise ValueError(f"categories must have N = {n} entries, got {len(categories)}")
    if isinstance(symmetry, Tensor):
        if tuple(symmetry.shape) != (n,):
            raise ValueError(f"symmetry must have shape ({n},), got {tuple(symmetry.shape)}")
        classes = symmetry.long().cpu()
    else:
        lookup = symmetry.__getitem__ if isinstance(symmetry, Mapping) else symmetry
        table = {name: int(lookup(name)) for name in set(categories)}
        classes = torch.tensor([table[c] for c in categories], dtype=torch.long)
    use = torch.ones(n, dtype=torch.bool) if ok is None else torch.as_tensor(ok).bool().cpu()
    if tuple(use.shape) != (n,):
        raise ValueError(f"ok must have shape ({n},), got {tuple(use.shape)}")
    mappings = {}
    for name in sorted(set(categories)):
        mask = torch.tensor([c == name for c in categories], dtype=torch.bool) & use
        if bool(mask.any()):
            mappings[name] = convention_mapping(
                R_pred[mask], R_gt[mask], symmetry=classes[mask], **kwargs
            )
    return mappings


def apply_category_mappings(
    R_pred: Tensor,
    categories: Sequence[str],
    mappings: Mapping[str, Tensor],
    default: Tensor | None = None,
) -> Tensor:
    """Apply each sample's category mapping: ``R_pred_i @ B_{c(i)}``.

    Args:
        R_pred: (N, 3, 3) predictions.
        categories: N category names.
        mappings: Category name -> (3, 3) B, e.g. from :func:`fit_category_mappings`.
        default: B for categories without a mapping; None raises ``KeyError`` for them.

    Returns:
        (N, 3, 3) mapped predictions.
    """
    if R_pred.ndim != 3 or tuple(R_pred.shape[-2:]) != (3, 3):
        raise ValueError(f"R_pred must have shape (N, 3, 3), got {tuple(R_pred.shape)}")
    if len(categories) != R_pred.shape[0]:
        raise ValueError(
            f"categories must have N = {R_pred.shape[0]} entries, got {len(categories)}"
        )
    Bs = []
    for name in categories:
        if name in mappings:
            Bs.append(mappings[name])
        elif default is not None:
            Bs.append(default)
        else:
            raise KeyError(f"no convention mapping for category {name!r}; pass default=")
    return R_pred @ torch.stack(Bs).to(R_pred)
