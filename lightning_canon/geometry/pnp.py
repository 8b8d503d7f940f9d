"""Perspective-n-Point: a camera pose from 2D-3D correspondences, robust to outliers.

Conventions (docs/design.md section 3):

- Column vectors, OpenCV camera (+x right, +y down, +z forward). The recovered pose maps the
  points' frame (the canonical mesh frame at inference) to the camera:
  ``x_cam = R @ X + t``, i.e. ``R = R_cam_obj`` and ``t = t_cam_obj``.
- Pixel coordinates are continuous with pixel centres at integer + 0.5: the centre of the
  top-left pixel is (0.5, 0.5) and the image spans [0, W] x [0, H]. ``K`` must be expressed in
  the same convention, so that ``u = fx * x / z + cx`` and ``v = fy * y / z + cy``.
- PoseLib's and OpenCV's pinhole models both apply exactly ``u = fx * x / z + cx`` without a
  half-pixel shift; they are agnostic to where pixel centres sit as long as points and ``K``
  agree. So points and ``K`` in the continuous convention pass through unchanged, and no offset
  is added or removed here. Mixing conventions (integer pixel indices with a continuous ``K``)
  biases the pose by half a pixel, which is why :func:`grid_pixel_centers` and
  :func:`feature_grid_intrinsics` exist.

PoseLib (LO-RANSAC with P3P hypotheses, then Levenberg-Marquardt bundle refinement with a
Cauchy loss on the inliers) is the primary solver; OpenCV's RANSAC with SQPnP hypotheses plus
Levenberg-Marquardt refinement is the fallback when PoseLib is not importable or fails. EPnP is
avoided on purpose: it is unstable on quantised, nearly planar point sets such as argmax
vertices that all lie on one cube face (docs/design.md section 12).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

__all__ = [
    "PnPBatchResult",
    "PnPResult",
    "feature_grid_intrinsics",
    "grid_pixel_centers",
    "solve_pnp",
    "solve_pnp_batch",
]

ArrayLike = torch.Tensor | np.ndarray

# Minimal sample of P3P plus one point to pick among its up to four solutions.
_MIN_DISTINCT_POINTS = 4


class PnPResult(NamedTuple):
    """Pose of one PnP solve. On failure ``ok`` is False, ``R`` is the identity, ``t`` is zero.

    Attributes:
        R: (3, 3) float64 rotation, ``x_cam = R @ X + t``.
        t: (3,) float64 translation (in the units of the 3D points).
        inliers: (N,) bool, correspondences within the reprojection threshold of the pose.
        ok: Whether a pose was found.
        num_inliers: Number of inliers.
        inlier_ratio: ``num_inliers / N`` (0 when N is 0); a confidence for the pose.
        reproj_error: Mean reprojection error of the inliers in pixels (``inf`` on failure).
    """

    R: torch.Tensor
    t: torch.Tensor
    inliers: torch.Tensor
    ok: bool
    num_inliers: int = 0
    inlier_ratio: float = 0.0
    reproj_error: float = math.inf


class PnPBatchResult(NamedTuple):
    """Poses of a batch of PnP solves, stacked; failed entries hold identity R and zero t.

    Attributes:
        R: (B, 3, 3) float64, ``x_cam = R[b] @ X + t[b]``.
        t: (B, 3) float64.
        inliers: (B, N) bool, False at padded (invalid) entries.
        ok: (B,) bool.
        num_inliers: (B,) int64.
        inlier_ratio: (B,) float64, inliers over valid correspondences.
        reproj_error: (B,) float64, mean inlier reprojection error in pixels (inf on failure).
    """

    R: torch.Tensor
    t: torch.Tensor
    inliers: torch.Tensor
    ok: torch.Tensor
    num_inliers: torch.Tensor
    inlier_ratio: torch.Tensor
    reproj_error: torch.Tensor


def grid_pixel_centers(
    h: int,
    w: int,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Continuous coordinates of the pixel centres of an h x w grid.

    ``centers[i, j] = (j + 0.5, i + 0.5)``, i.e. (x, y) = (column, row) with centres at +0.5.

    Args:
        h: Number of rows.
        w: Number of columns.
        dtype: Output dtype.
        device: Output device.

    Returns:
        (h, w, 2) tensor of (x, y) pixel-centre coordinates.

    Example:
        >>> grid_pixel_centers(2, 3)[1, 2].tolist()
        [2.5, 1.5]
    """
    if h <= 0 or w <= 0:
        raise ValueError(f"h and w must be positive, got h={h}, w={w}")
    ys = torch.arange(h, dtype=dtype, device=device) + 0.5
    xs = torch.arange(w, dtype=dtype, device=device) + 0.5
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")  # (h, w) each
    return torch.stack([grid_x, grid_y], dim=-1)  # (h, w, 2)


def feature_grid_intrinsics(
    K: ArrayLike,
    image_size: tuple[int, int],
    feature_size: tuple[int, int],
) -> ArrayLike:
    """Intrinsics of a feature grid that subsamples an image by an integer or real stride.

    Feature pixel j covers image pixels [j * s, (j + 1) * s), so its centre sits at the image
    coordinate ``u = (j + 0.5) * s``: the continuous feature coordinate is ``u / s``. Hence
    ``f_feat = f / s`` and ``c_feat = c / s`` (pixel centres at +0.5 on both grids), with
    ``s_x = W / w`` and ``s_y = H / h``. Skew scales with x.

    Args:
        K: (..., 3, 3) pixel intrinsics of the image, torch tensor or numpy array.
        image_size: (H, W) of the image that ``K`` describes.
        feature_size: (h, w) of the feature grid.

    Returns:
        (..., 3, 3) intrinsics of the feature grid, same type, dtype and device as ``K``.

    Example:
        >>> K = torch.tensor([[256.0, 0, 128], [0, 256, 128], [0, 0, 1]])
        >>> feature_grid_intrinsics(K, (256, 256), (64, 64))[0].tolist()
        [64.0, 0.0, 32.0]
    """
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (..., 3, 3), got {tuple(K.shape)}")
    (H, W), (h, w) = image_size, feature_size
    if min(H, W, h, w) <= 0:
        raise ValueError(
            f"image_size and feature_size must be positive, got {image_size}, {feature_size}"
        )
    row_scale = [w / W, h / H, 1.0]  # rows of K: (fx, skew, cx), (0, fy, cy), (0, 0, 1)
    if isinstance(K, torch.Tensor):
        scale = torch.tensor(row_scale, dtype=K.dtype, device=K.device)
    else:
        scale = np.asarray(row_scale, dtype=np.result_type(K.dtype, np.float32))
    return K * scale[:, None]


def _to_numpy64(x: ArrayLike, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float64).numpy()
    if isinstance(x, np.ndarray):
        return x.astype(np.float64, copy=False)
    raise ValueError(f"{name} must be a torch.Tensor or numpy.ndarray, got {type(x).__name__}")


def _failure(n: int) -> PnPResult:
    return PnPResult(
        R=torch.eye(3, dtype=torch.float64),
        t=torch.zeros(3, dtype=torch.float64),
        inliers=torch.zeros(n, dtype=torch.bool),
        ok=False,
    )


def _count_distinct_rows(x: np.ndarray) -> int:
    """Number of distinct rows; one byte-string sort, ~10x faster than ``unique(axis=0)``."""
    rows = np.ascontiguousarray(x + 0.0)  # + 0.0 maps -0.0 to 0.0 so equal values share bytes
    return len(np.unique(rows.view(np.dtype((np.void, rows.dtype.itemsize * rows.shape[1])))))


def _is_degenerate(p2d: np.ndarray, p3d: np.ndarray, rel_tol: float = 1e-6) -> bool:
    """True if the input cannot determine a pose: too few distinct points, or collinear 3D.

    Argmax-vertex readouts put many pixels on the same vertex, so distinct points, not
    correspondences, are what count. Planar 3D points are fine (P3P and homography-like
    configurations are well posed); a single point or a line is not.
    """
    if _count_distinct_rows(p3d) < _MIN_DISTINCT_POINTS:
        return True
    if _count_distinct_rows(p2d) < _MIN_DISTINCT_POINTS:
        return True
    centred = p3d - p3d.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    return not sv[0] > 0 or sv[1] <= rel_tol * sv[0]


def _reprojection_errors(
    R: np.ndarray, t: np.ndarray, p2d: np.ndarray, p3d: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """Pixel distance between p2d and K (R X + t) / z; inf for points at or behind z = 0."""
    x_cam = p3d @ R.T + t  # (N, 3)
    z = x_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = x_cam @ K.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        err = np.linalg.norm(uv - p2d, axis=1)
    return np.where(z > 1e-12, err, np.inf)


def _solve_poselib(
    p2d: np.ndarray,
    p3d: np.ndarray,
    K: np.ndarray,
    reproj_px: float,
    min_iterations: int,
    max_iterations: int,
    refine: bool,
    seed: int,
) -> tuple[np.ndarray, np.ndarray] | None:
    import poselib

    # PoseLib ignores width/height for PINHOLE projection; pass a box that holds the points.
    width = max(1, math.ceil(max(2.0 * K[0, 2], float(p2d[:, 0].max()) + 1.0)))
    height = max(1, math.ceil(max(2.0 * K[1, 2], float(p2d[:, 1].max()) + 1.0)))
    camera = {
        "model": "PINHOLE",
        "width": width,
        "height": height,
        "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
    }
    ransac_opt = {
        "max_reproj_error": float(reproj_px),
        "min_iterations": int(min_iterations),
        "max_iterations": int(max_iterations),
        "seed": int(seed),
    }
    # PoseLib refines the RANSAC model on its inliers (robust Cauchy loss); 0 iterations keeps
    # the raw LO-RANSAC estimate.
    bundle_opt = {"loss_scale": 0.5 * float(reproj_px), "max_iterations": 100 if refine else 0}
    pose, _ = poselib.estimate_absolute_pose(
        np.ascontiguousarray(p2d), np.ascontiguousarray(p3d), camera, ransac_opt, bundle_opt
    )
    return np.asarray(pose.R, dtype=np.float64), np.asarray(pose.t, dtype=np.float64)


def _solve_opencv(
    p2d: np.ndarray,
    p3d: np.ndarray,
    K: np.ndarray,
    reproj_px: float,
    max_iterations: int,
    refine: bool,
) -> tuple[np.ndarray, np.ndarray] | None:
    import cv2

    # OpenCV's SQPnP-in-RANSAC fits 5-point samples, then the best model on its inliers.
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        p3d,
        p2d,
        K,
        None,
        iterationsCount=int(max_iterations),
        reprojectionError=float(reproj_px),
        confidence=0.9999,
        flags=cv2.SOLVEPNP_SQPNP,
    )
    if not found or inliers is None or len(inliers) < _MIN_DISTINCT_POINTS:
        return None
    if refine:
        idx = inliers[:, 0]
        rvec, tvec = cv2.solvePnPRefineLM(p3d[idx], p2d[idx], K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return np.asarray(R, dtype=np.float64), np.asarray(tvec, dtype=np.float64).reshape(3)


def _check_correspondences(points2d: ArrayLike, points3d: ArrayLike, K: ArrayLike) -> None:
    if points2d.ndim != 2 or points2d.shape[-1] != 2:
        raise ValueError(f"points2d must have shape (N, 2), got {tuple(points2d.shape)}")
    if points3d.ndim != 2 or points3d.shape[-1] != 3:
        raise ValueError(f"points3d must have shape (N, 3), got {tuple(points3d.shape)}")
    if points2d.shape[0] != points3d.shape[0]:
        raise ValueError(
            f"points2d and points3d must have the same N, got {points2d.shape[0]} and "
            f"{points3d.shape[0]}"
        )
    if tuple(K.shape) != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {tuple(K.shape)}")


def solve_pnp(
    points2d: ArrayLike,
    points3d: ArrayLike,
    K: ArrayLike,
    reproj_px: float = 4.0,
    min_points: int = 6,
    ransac_min_iterations: int = 50,
    ransac_max_iterations: int = 1000,
    refine: bool = True,
    seed: int = 0,
    min_inliers: int = 4,
    backend: str = "auto",
) -> PnPResult:
    """Robust PnP: find (R, t) with ``points2d ~ pi(K (R @ points3d + t))``.

    Never raises on bad data: too few correspondences, non-finite values, degenerate
    geometry (fewer than 4 distinct points, all 3D points collinear or on one point, e.g. every
    pixel on one vertex) or a failed solve give ``ok=False`` with identity ``R`` and zero ``t``.
    Only malformed arguments (wrong shapes or types) raise ``ValueError``.

    RANSAC stops adaptively between ``ransac_min_iterations`` and ``ransac_max_iterations``
    (success probability 0.9999). PoseLib's default minimum of 1000 iterations is far more than
    dense correspondences need; 50 is about 5x faster with the same result on 30% outliers.

    Args:
        points2d: (N, 2) pixel coordinates, continuous convention (pixel centres at +0.5).
        points3d: (N, 3) points in the object (mesh) frame.
        K: (3, 3) pixel intrinsics in the same convention as ``points2d``.
        reproj_px: RANSAC inlier threshold on the reprojection error, in pixels.
        min_points: Fewest valid correspondences to attempt a solve.
        ransac_min_iterations: Minimum RANSAC iterations.
        ransac_max_iterations: Maximum RANSAC iterations.
        refine: Refine the RANSAC pose on its inliers (PoseLib bundle adjustment with a Cauchy
            loss; OpenCV Levenberg-Marquardt in the fallback).
        seed: RANSAC seed (PoseLib); the OpenCV fallback is deterministic on its own.
        min_inliers: Fewest inliers for the pose to count as found.
        backend: "auto" (PoseLib, then OpenCV if PoseLib is missing or fails), "poselib" or
            "opencv".

    Returns:
        A :class:`PnPResult` with float64 CPU tensors; ``x_cam = R @ X + t``.
    """
    _check_correspondences(points2d, points3d, K)
    if backend not in ("auto", "poselib", "opencv"):
        raise ValueError(f"backend must be 'auto', 'poselib' or 'opencv', got {backend!r}")
    p2d = _to_numpy64(points2d, "points2d")
    p3d = _to_numpy64(points3d, "points3d")
    K_np = _to_numpy64(K, "K")
    n = p2d.shape[0]
    if n < max(min_points, _MIN_DISTINCT_POINTS):
        return _failure(n)
    if not (np.isfinite(p2d).all() and np.isfinite(p3d).all() and np.isfinite(K_np).all()):
        return _failure(n)
    if K_np[0, 0] <= 0 or K_np[1, 1] <= 0 or _is_degenerate(p2d, p3d):
        return _failure(n)

    solvers = []
    if backend in ("auto", "poselib"):
        solvers.append("poselib")
    if backend in ("auto", "opencv"):
        solvers.append("opencv")
    for solver in solvers:
        try:
            if solver == "poselib":
                pose = _solve_poselib(
                    p2d,
                    p3d,
                    K_np,
                    reproj_px,
                    ransac_min_iterations,
                    ransac_max_iterations,
                    refine,
                    seed,
                )
            else:
                pose = _solve_opencv(p2d, p3d, K_np, reproj_px, ransac_max_iterations, refine)
        except Exception:  # ImportError, cv2.error, pybind errors: no common narrower base
            pose = None
        if pose is None:
            continue
        R, t = pose
        if not (np.isfinite(R).all() and np.isfinite(t).all()):
            continue
        err = _reprojection_errors(R, t, p2d, p3d, K_np)
        inliers = err < reproj_px
        num_inliers = int(inliers.sum())
        if num_inliers < min_inliers:
            continue
        return PnPResult(
            R=torch.from_numpy(R.copy()),
            t=torch.from_numpy(t.copy()),
            inliers=torch.from_numpy(inliers),
            ok=True,
            num_inliers=num_inliers,
            inlier_ratio=num_inliers / n,
            reproj_error=float(err[inliers].mean()),
        )
    return _failure(n)


def solve_pnp_batch(
    points2d: ArrayLike | Sequence[ArrayLike],
    points3d: ArrayLike | Sequence[ArrayLike],
    K: ArrayLike | Sequence[ArrayLike],
    valid: ArrayLike | None = None,
    **kwargs,
) -> PnPBatchResult:
    """Solve one PnP problem per batch element (a CPU loop; PnP is not batched on GPU).

    Accepts either padded tensors, ``points2d`` (B, N, 2), ``points3d`` (B, N, 3) with an
    optional ``valid`` (B, N) bool mask, or lists of B tensors of shapes (N_b, 2) and (N_b, 3)
    (then ``valid`` must be None). Invalid entries are dropped before solving.

    Args:
        points2d: (B, N, 2) or a list of (N_b, 2) pixel coordinates (centres at +0.5).
        points3d: (B, N, 3) or a list of (N_b, 3) object-frame points.
        K: (3, 3) shared or (B, 3, 3) per-element intrinsics (or a list of (3, 3)).
        valid: (B, N) bool, which padded correspondences to use; None means all.
        **kwargs: Passed to :func:`solve_pnp` (``reproj_px``, ``min_points``, ...).

    Returns:
        A :class:`PnPBatchResult`, tensors on the device of ``points2d`` (CPU for numpy or
        lists); ``inliers`` is (B, N_max) with False at padded entries.
    """
    if isinstance(points2d, (list, tuple)):
        if not isinstance(points3d, (list, tuple)) or len(points3d) != len(points2d):
            raise ValueError("points3d must be a list of the same length as points2d")
        if valid is not None:
            raise ValueError("valid must be None when points are given as lists")
        p2d_list = list(points2d)
        p3d_list = list(points3d)
        device = p2d_list[0].device if p2d_list and isinstance(p2d_list[0], torch.Tensor) else None
    else:
        if points2d.ndim != 3 or points2d.shape[-1] != 2:
            raise ValueError(f"points2d must have shape (B, N, 2), got {tuple(points2d.shape)}")
        if points3d.ndim != 3 or tuple(points3d.shape[:2]) != tuple(points2d.shape[:2]):
            raise ValueError(
                f"points3d must have shape (B, N, 3) matching points2d {tuple(points2d.shape)}, "
                f"got {tuple(points3d.shape)}"
            )
        if valid is not None and tuple(valid.shape) != tuple(points2d.shape[:2]):
            raise ValueError(
                f"valid must have shape (B, N) = {tuple(points2d.shape[:2])}, "
                f"got {tuple(valid.shape)}"
            )
        device = points2d.device if isinstance(points2d, torch.Tensor) else None
        p2d_all = _to_numpy64(points2d, "points2d")  # one device-to-host copy for the batch
        p3d_all = _to_numpy64(points3d, "points3d")
        valid_np = None if valid is None else _to_numpy64(valid, "valid") > 0.5
        p2d_list, p3d_list = [], []
        for b in range(p2d_all.shape[0]):
            mask = slice(None) if valid_np is None else valid_np[b]
            p2d_list.append(p2d_all[b][mask])
            p3d_list.append(p3d_all[b][mask])

    B = len(p2d_list)
    if isinstance(K, (list, tuple)):
        K_list = list(K)
    elif K.ndim == 2:
        K_list = [K] * B
    elif K.ndim == 3 and K.shape[0] == B:
        K_list = [K[b] for b in range(B)]
    else:
        raise ValueError(f"K must have shape (3, 3) or (B, 3, 3) with B={B}, got {tuple(K.shape)}")
    if len(K_list) != B:
        raise ValueError(f"K must hold B={B} intrinsics, got {len(K_list)}")

    results = [solve_pnp(p2d_list[b], p3d_list[b], K_list[b], **kwargs) for b in range(B)]
    n_max = (
        int(points2d.shape[1])
        if not isinstance(points2d, (list, tuple))
        else max((len(p) for p in p2d_list), default=0)
    )
    inliers = torch.zeros(B, n_max, dtype=torch.bool)
    for b, res in enumerate(results):
        if valid is None or isinstance(points2d, (list, tuple)):
            inliers[b, : res.inliers.shape[0]] = res.inliers
        else:
            inliers[b, torch.from_numpy(valid_np[b])] = res.inliers
    stacked = PnPBatchResult(
        R=torch.stack([r.R for r in results]) if B else torch.zeros(0, 3, 3, dtype=torch.float64),
        t=torch.stack([r.t for r in results]) if B else torch.zeros(0, 3, dtype=torch.float64),
        inliers=inliers,
        ok=torch.tensor([r.ok for r in results], dtype=torch.bool),
        num_inliers=torch.tensor([r.num_inliers for r in results], dtype=torch.int64),
        inlier_ratio=torch.tensor([r.inlier_ratio for r in results], dtype=torch.float64),
        reproj_error=torch.tensor([r.reproj_error for r in results], dtype=torch.float64),
    )
    if device is None:
        return stacked
    return PnPBatchResult(*(x.to(device) for x in stacked))
