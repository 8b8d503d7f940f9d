"""Rotation metrics: geodesic and symmetry-aware errors, accuracies, per-category summaries.

Conventions:

- ``R = R_cam_obj`` maps object coordinates to camera coordinates, ``x_cam = R @ x_obj``
  (column vectors, OpenCV camera). The object's up axis is its +y axis, ``e_y = (0, 1, 0)``.
- A yaw symmetry of the object is a rotation about its own up axis, so it acts on the object
  side: ``R_cam_obj`` and ``R_cam_obj @ R_y(2 pi k / s)`` describe the same observation.
  The paper's Evaluation Protocol writes the group element on the left (``S @ R_pred``); for
  object-to-camera rotations the object-side (right) factor is the one that leaves the object's
  appearance unchanged (docs/design.md section 10), and it is consistent with the continuous case,
  which compares ``R @ e_y``.
- Symmetry classes: 1 = none, 2 = 180 deg about up, 4 = 90 deg about up, 0 = continuous about up
  (the paper's class "infinity"); for 0 only the up axis is compared:
  ``angle(R_gt @ e_y, R_pred @ e_y)``.
- Errors are in degrees. A failed prediction should be passed as NaN: summaries count it as
  a 180 deg error (a miss at every threshold, and it raises the median).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from lightning_canon.geometry.rotations import geodesic_deg, rotation_y

__all__ = [
    "SYMMETRY_CLASSES",
    "accuracy_at",
    "frame_agreement",
    "rotation_error_deg",
    "summarize",
    "symmetric_rotation_error_deg",
    "up_axis_error_deg",
    "view_agreement",
]

SYMMETRY_CLASSES = (0, 1, 2, 4)
FAILED_ERROR_DEG = 180.0


def _check_rotations(R: Tensor, name: str) -> None:
    if not isinstance(R, Tensor) or R.ndim < 2 or tuple(R.shape[-2:]) != (3, 3):
        shape = tuple(R.shape) if isinstance(R, Tensor) else type(R).__name__
        raise ValueError(f"{name} must be a tensor of shape (..., 3, 3), got {shape}")


def rotation_error_deg(R_gt: Tensor, R_pred: Tensor) -> Tensor:
    """Geodesic angle ``arccos((trace(R_gt^T R_pred) - 1) / 2)`` in degrees, batched.

    Evaluated as ``atan2(|vee(R - R^T)| / 2, (trace(R) - 1) / 2)`` with ``R = R_gt^T R_pred``,
    which equals the clamped arccos but keeps full precision near 0 and 180 deg and never
    produces NaN for slightly non-orthonormal inputs.

    Args:
        R_gt: (..., 3, 3) ground-truth rotations.
        R_pred: (..., 3, 3) predicted rotations, broadcastable against ``R_gt``.

    Returns:
        (...) errors in degrees, in [0, 180].

    Example:
        >>> round(float(rotation_error_deg(torch.eye(3), rotation_y(math.pi / 2))), 6)
        90.0
    """
    _check_rotations(R_gt, "R_gt")
    _check_rotations(R_pred, "R_pred")
    return geodesic_deg(R_gt, R_pred)


def _vector_angle_deg(a: Tensor, b: Tensor) -> Tensor:
    """Angle between (..., 3) vectors in degrees, ``atan2(|a x b|, a . b)``."""
    cross = torch.linalg.cross(a, b, dim=-1).norm(dim=-1)
    dot = (a * b).sum(dim=-1)
    return torch.atan2(cross, dot) * (180.0 / math.pi)


def up_axis_error_deg(R_gt: Tensor, R_pred: Tensor) -> Tensor:
    """Angle between the object up axes ``R_gt @ e_y`` and ``R_pred @ e_y``, in degrees.

    The error for continuous yaw symmetry (class 0); ``R @ e_y`` is the second column of R.

    Args:
        R_gt: (..., 3, 3) ground-truth ``R_cam_obj``.
        R_pred: (..., 3, 3) predicted ``R_cam_obj``.

    Returns:
        (...) angles in degrees, in [0, 180].
    """
    _check_rotations(R_gt, "R_gt")
    _check_rotations(R_pred, "R_pred")
    return _vector_angle_deg(R_gt[..., :, 1], R_pred[..., :, 1])


def _symmetry_tensor(symmetry: Tensor | int | Sequence[int], batch_shape, device) -> Tensor:
    sym = torch.as_tensor(symmetry, device=device)
    if sym.is_floating_point() or sym.dtype == torch.bool:
        raise ValueError(f"symmetry must hold integers in {SYMMETRY_CLASSES}, got {sym.dtype}")
    sym = sym.long()
    bad = ~((sym == 0) | (sym == 1) | (sym == 2) | (sym == 4))
    if bool(bad.any()):
        raise ValueError(
            f"symmetry must hold values in {SYMMETRY_CLASSES}, got {sorted(set(sym[bad].tolist()))}"
        )
    try:
        return torch.broadcast_to(sym, batch_shape)
    except RuntimeError as err:
        raise ValueError(
            f"symmetry must be a scalar or have shape {tuple(batch_shape)}, got {tuple(sym.shape)}"
        ) from err


def symmetric_rotation_error_deg(
    R_gt: Tensor, R_pred: Tensor, symmetry: Tensor | int | Sequence[int] = 1
) -> Tensor:
    """Symmetry-aware geodesic error in degrees, per sample.

    For class s in {1, 2, 4}: ``min_k d(R_gt @ R_y(2 pi k / s), R_pred)``, k = 0..s-1 (the yaw
    symmetry acts on the object side, see the module docstring). For s = 0 (continuous about
    up): ``angle(R_gt @ e_y, R_pred @ e_y)``.

    Args:
        R_gt: (..., 3, 3) ground-truth ``R_cam_obj``.
        R_pred: (..., 3, 3) predicted ``R_cam_obj``, same batch shape as ``R_gt``.
        symmetry: Symmetry class per sample, an int or an integer tensor broadcastable to the
            batch shape (...), values in {0, 1, 2, 4}.

    Returns:
        (...) errors in degrees.

    Example:
        >>> R = rotation_y(math.pi)
        >>> float(symmetric_rotation_error_deg(torch.eye(3), R, 2)) < 1e-6
        True
    """
    _check_rotations(R_gt, "R_gt")
    _check_rotations(R_pred, "R_pred")
    if R_gt.shape != R_pred.shape:
        raise ValueError(
            f"R_gt and R_pred must have the same shape (..., 3, 3), got {tuple(R_gt.shape)} "
            f"and {tuple(R_pred.shape)}"
        )
    batch_shape = R_gt.shape[:-2]
    sym = _symmetry_tensor(symmetry, batch_shape, R_gt.device)
    quarter_turns = rotation_y(
        torch.arange(4, dtype=R_gt.dtype, device=R_gt.device) * (math.pi / 2)
    )  # (4, 3, 3): R_y(k pi / 2)
    R_gt_sym = R_gt[..., None, :, :] @ quarter_turns  # (..., 4, 3, 3)
    err_k = geodesic_deg(R_gt_sym, R_pred[..., None, :, :])  # (..., 4)
    err_none = err_k[..., 0]
    err_half = torch.minimum(err_k[..., 0], err_k[..., 2])
    err_quarter = err_k.min(dim=-1).values
    err_up = up_axis_error_deg(R_gt, R_pred)
    err = torch.where(sym == 2, err_half, err_none)
    err = torch.where(sym == 4, err_quarter, err)
    return torch.where(sym == 0, err_up, err)


def _failed_as_worst(errors: Tensor) -> Tensor:
    errors = torch.as_tensor(errors)
    if not errors.is_floating_point():
        errors = errors.double()
    return torch.nan_to_num(errors, nan=FAILED_ERROR_DEG, posinf=FAILED_ERROR_DEG)


def accuracy_at(errors: Tensor, threshold_deg: float) -> Tensor:
    """Fraction of errors within a threshold, ``mean(errors <= threshold_deg)``.

    NaN errors (failed predictions) count as misses.

    Args:
        errors: (N,) errors in degrees.
        threshold_deg: Threshold in degrees (15 and 30 in the paper).

    Returns:
        Scalar tensor in [0, 1]; NaN for an empty input.
    """
    errors = torch.as_tensor(errors)
    if errors.numel() == 0:
        return torch.tensor(float("nan"), dtype=torch.float64)
    hits = _failed_as_worst(errors) <= threshold_deg
    return hits.double().mean()


def _stats(errors: Tensor, thresholds: Sequence[float]) -> dict[str, float]:
    errors = _failed_as_worst(errors).double()
    out = {
        "median": float(errors.median()) if errors.numel() else float("nan"),
        "count": float(errors.numel()),
    }
    for thr in thresholds:
        out[f"acc{thr:g}"] = float(accuracy_at(errors, thr))
    return out


def frame_agreement(
    frames: Tensor,
    categories: Sequence[str],
    symmetry: Tensor | Sequence[int],
    threshold_deg: float = 30.0,
) -> dict[str, float]:
    """Whether the sequences of each category share one frame: the emergence measure.

    ``frames[i]`` is sequence i's rotation between its aligned (cube) frame and the true
    object frame (``R_cube_obj``, from its K views, see ``CanonModule.validation_step``).
    Per category, the reference is the medoid frame (least median symmetry-aware distance to
    the others, so a minority in another frame does not pull it); the agreement is the
    fraction of the other sequences within ``threshold_deg`` of it (symmetry-aware: the object-side
    symmetries of the class are free, and class 0 compares only the up axes). Chance for
    random frames is about 0.01 (class 1) to 0.07 (class 0) at 30 deg.

    Args:
        frames: (N, 3, 3) rotations.
        categories: N category names.
        symmetry: (N,) symmetry classes.
        threshold_deg: agreement threshold.

    Returns:
        dict: ``<category>`` -> agreement in [0, 1], for every category with at least 2
        sequences.
    """
    _check_rotations(frames, "frames")
    sym = torch.as_tensor(symmetry, dtype=torch.long).reshape(-1)
    if frames.shape[0] != len(categories) or sym.shape[0] != len(categories):
        raise ValueError(
            f"{frames.shape[0]} frames, {len(categories)} categories, {sym.shape[0]} symmetries"
        )
    out: dict[str, float] = {}
    for cat in sorted(set(categories)):
        idx = [i for i, c in enumerate(categories) if c == cat]
        if len(idx) < 2:
            continue
        F = frames[idx].double()
        n = len(idx)
        s = sym[idx]
        pair = symmetric_rotation_error_deg(
            F[:, None].expand(n, n, 3, 3), F[None].expand(n, n, 3, 3), s[:, None].expand(n, n)
        )  # (n, n)
        medoid = int(pair.median(dim=1).values.argmin())
        others = torch.arange(n) != medoid  # the medoid agrees with itself: not counted
        out[cat] = float((pair[medoid][others] <= threshold_deg).double().mean())
    return out


def view_agreement(
    R_cam_cube: Tensor, R_cam_seq: Tensor, ok: Tensor, threshold_deg: float = 30.0
) -> Tensor:
    """Whether the views of one sequence give it one frame: label-free, no object frame needed.

    Each view's single-view pose ``R_cam_cube`` is moved into the sequence frame through its
    SfM camera, ``R_seq_cube = R_cam_seq^T R_cam_cube``; a network whose frame is tied to the
    object gives every view of a sequence the same ``R_seq_cube``. Per sequence, the reference
    is the medoid of its posed views (least median geodesic distance to the others); the
    agreement is the fraction of its other ``V - 1`` views whose frame is within
    ``threshold_deg`` of it, a view without a pose counting as disagreeing (a sequence with
    no posed view scores 0). Plain geodesic distance: the symmetry axis of a category is not
    known in the network's frame, so views of a symmetric object may disagree by a symmetry.
    Chance for random frames is about 0.01 at 30 deg.

    Args:
        R_cam_cube: (G, V, 3, 3) single-view poses, ``V >= 2``.
        R_cam_seq: (G, V, 3, 3) the views' SfM cameras (sequence to camera).
        ok: (G, V) bool, the views with a pose.
        threshold_deg: agreement threshold.

    Returns:
        (G,) agreement in [0, 1] per sequence.
    """
    _check_rotations(R_cam_cube, "R_cam_cube")
    _check_rotations(R_cam_seq, "R_cam_seq")
    if R_cam_cube.ndim != 4 or R_cam_seq.shape != R_cam_cube.shape:
        raise ValueError(
            f"R_cam_cube and R_cam_seq must both be (G, V, 3, 3), got "
            f"{tuple(R_cam_cube.shape)} and {tuple(R_cam_seq.shape)}"
        )
    G, V = R_cam_cube.shape[:2]
    ok = torch.as_tensor(ok, dtype=torch.bool).reshape(G, V)
    if V < 2:
        raise ValueError(f"view agreement needs at least 2 views per sequence, got {V}")
    F = R_cam_seq.double().transpose(-1, -2) @ R_cam_cube.double()  # (G, V, 3, 3) R_seq_cube
    pair = geodesic_deg(F[:, :, None].expand(G, V, V, 3, 3), F[:, None].expand(G, V, V, 3, 3))
    both = ok[:, :, None] & ok[:, None, :]
    # Median over the other posed views; views without a pose never become the medoid.
    spread = torch.where(both, pair, torch.full_like(pair, float("nan"))).nanmedian(dim=2).values
    spread = torch.where(ok, spread.nan_to_num(0.0), torch.full_like(spread, float("inf")))
    medoid = spread.argmin(dim=1)  # (G,)
    rows = torch.arange(G)
    agree = both[rows, medoid] & (pair[rows, medoid] <= threshold_deg)
    agree[rows, medoid] = False  # the medoid agrees with itself: not counted
    return agree.double().sum(dim=1) / (V - 1)


def summarize(
    errors: Tensor,
    categories: Sequence[str] | Tensor,
    thresholds: Sequence[float] = (15.0, 30.0),
    category_names: Sequence[str] | None = None,
) -> dict[str, float]:
    """Median and Acc@threshold per category, over all samples, and averaged over categories.

    Keys are flat, ``"<group>/<stat>"`` with group ``overall`` (all samples pooled),
    ``category_mean`` (unweighted mean of the per-category statistics, including the median)
    or a category name, and stat ``median``, ``acc15``, ``acc30`` (one per threshold, formatted
    with ``:g``) and ``count``. ``category_mean/count`` is the number of categories. NaN
    errors count as 180 deg. The median of an even count is the lower middle value (torch).

    Args:
        errors: (N,) errors in degrees.
        categories: N category names, or an (N,) integer tensor of category ids.
        thresholds: Accuracy thresholds in degrees.
        category_names: Names for integer ids (``category_names[id]``); ids print as
            strings when None.

    Returns:
        Flat dict of floats.
    """
    errors = torch.as_tensor(errors).reshape(-1)
    if isinstance(categories, Tensor):
        if categories.reshape(-1).shape[0] != errors.shape[0]:
            raise ValueError(
                f"categories must have shape (N,) = ({errors.shape[0]},), "
                f"got {tuple(categories.shape)}"
            )
        ids = categories.reshape(-1).tolist()
        if category_names is None:
            labels = [str(i) for i in ids]
        else:
            labels = [category_names[i] for i in ids]
    else:
        labels = [str(c) for c in categories]
        if len(labels) != errors.shape[0]:
            raise ValueError(
                f"categories must have N = {errors.shape[0]} entries, got {len(labels)}"
            )

    out: dict[str, float] = {}
    for key, value in _stats(errors, thresholds).items():
        out[f"overall/{key}"] = value
    per_category: dict[str, dict[str, float]] = {}
    for name in sorted(set(labels)):
        mask = torch.tensor([label == name for label in labels], dtype=torch.bool)
        per_category[name] = _stats(errors[mask], thresholds)
        for key, value in per_category[name].items():
            out[f"{name}/{key}"] = value
    stat_keys = ["median"] + [f"acc{thr:g}" for thr in thresholds]
    for key in stat_keys:
        values = [stats[key] for stats in per_category.values()]
        out[f"category_mean/{key}"] = sum(values) / len(values) if values else float("nan")
    out["category_mean/count"] = float(len(per_category))
    return out
