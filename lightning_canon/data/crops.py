"""Sequence group -> K object crops with consistent cameras (one training/evaluation example).

A stored view (``H x W``, intrinsics ``K``) becomes a ``S x S`` crop by one pixel affine
``A = A_rot o A_crop``: ``A_crop`` is the aspect-preserving crop-and-resize of the (padded,
optionally re-cropped) mask box, ``A_rot`` an optional in-plane rotation about the crop centre.
The image is warped with ``A`` and the camera updated with the same ``A`` through
:mod:`lightning_canon.geometry.cameras`, so ``project(points, K', R', t') == A(project(points, K,
R, t))`` holds by construction. Pixels outside the stored image are border fill and are not
``valid``; ``valid`` is also false where the stored view's valid mask is, and under occluders.

Randomness is not drawn here: :class:`CropParams` holds every random choice
(:mod:`lightning_canon.data.augment` samples it; :func:`deterministic_params` is the evaluation
choice), so these functions are deterministic given their arguments.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch

from lightning_canon.data import schema
from lightning_canon.geometry import cameras

__all__ = [
    "CropParams",
    "crop_group",
    "deterministic_params",
    "mask_box",
    "pad_box",
    "recrop_box",
    "resample_points",
    "square_box",
    "stratified_view_indices",
    "warp_view",
]

GREY = 128


class CropParams(NamedTuple):
    """Every choice that turns a group into crops (K = number of selected views).

    Attributes:
        views: (K,) int indices into the stored views.
        padding: (K,) box padding as a fraction of the box side.
        recrop: (K, 3) ``(scale, ox, oy)``: keep a sub-box of ``scale`` times the padded box side at
            relative offset ``(ox, oy)`` in [0, 1]; ``scale = 1`` keeps the whole box.
        angle: (K,) in-plane rotation in radians about the crop centre (0 = none).
        occluders: (K, N, 4) occluder boxes ``(x0, y0, x1, y1)`` in crop pixels; all-zero = unused.
        occluder_rgb: (K, N, 3) uint8 colour painted into each occluder.
    """

    views: np.ndarray
    padding: np.ndarray
    recrop: np.ndarray
    angle: np.ndarray
    occluders: np.ndarray
    occluder_rgb: np.ndarray


def stratified_view_indices(
    frame_index: Sequence[int], k: int, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Pick ``k`` views spread over time: one per temporal stratum, jittered within it.

    The stored views are ordered by ``frame_index`` and split into ``k`` contiguous strata of
    (near) equal size; ``rng`` picks one view uniformly inside each stratum, ``rng=None`` the
    middle one (evaluation). With fewer than ``k`` stored views, views repeat (in time order).

    Args:
        frame_index: (V,) temporal index of each stored view.
        k: number of views to pick.
        rng: numpy generator, or None for the deterministic choice.

    Returns:
        (k,) int64 view indices in temporal order.
    """
    order = np.argsort(np.asarray(frame_index), kind="stable")
    V = len(order)
    if V == 0 or k <= 0:
        raise ValueError(f"need V > 0 stored views and k > 0, got V={V}, k={k}")
    if V < k:
        pick = np.sort(rng.integers(0, V, size=k)) if rng is not None else (np.arange(k) * V) // k
        return order[pick]
    # floor of evenly spaced edges: every stratum [lo, hi) is non-empty because V / k >= 1.
    edges = np.floor(np.linspace(0, V, k + 1)).astype(np.int64)
    lo, hi = edges[:-1], edges[1:]
    pick = (lo + hi - 1) // 2 if rng is None else rng.integers(lo, hi)
    return order[np.clip(pick, 0, V - 1)]


def mask_box(mask: np.ndarray, threshold: int = 127) -> np.ndarray:
    """Tight box of ``mask > threshold`` in continuous coordinates (pixel edges on integers).

    Args:
        mask: (H, W) uint8 (or bool with ``threshold=0``).
        threshold: pixels above it are the object.

    Returns:
        (4,) float64 ``(x0, y0, x1, y1)``: covered columns ``x0 .. x1 - 1``; the whole image when
        the mask is empty.
    """
    rows = np.flatnonzero((mask > threshold).any(axis=1))
    cols = np.flatnonzero((mask > threshold).any(axis=0))
    if rows.size == 0:
        H, W = mask.shape
        return np.array([0.0, 0.0, W, H])
    return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float64)


def pad_box(box: np.ndarray, padding: np.ndarray | float) -> np.ndarray:
    """Grow each side by ``padding`` times the box's larger side: (..., 4) -> (..., 4)."""
    box = np.asarray(box, dtype=np.float64)
    side = np.maximum(box[..., 2] - box[..., 0], box[..., 3] - box[..., 1])
    p = (np.asarray(padding, dtype=np.float64) * side)[..., None]
    return box + np.concatenate([-p, -p, p, p], axis=-1)


def square_box(box: np.ndarray, padding: float) -> np.ndarray:
    """Square box centred on ``box``, side ``(1 + 2 padding) * max(w, h)``: (4,) -> (4,)."""
    box = np.asarray(box, dtype=np.float64)
    side = max(box[2] - box[0], box[3] - box[1]) * (1.0 + 2.0 * padding)
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    return np.array([cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2])


def recrop_box(box: np.ndarray, recrop: np.ndarray) -> np.ndarray:
    """Sub-box of side ``scale * side`` at relative offset ``(ox, oy)``; (..., 4) -> (..., 4)."""
    box = np.asarray(box, dtype=np.float64)
    scale, ox, oy = recrop[..., 0], recrop[..., 1], recrop[..., 2]
    w, h = box[..., 2] - box[..., 0], box[..., 3] - box[..., 1]
    x0 = box[..., 0] + ox * (1 - scale) * w
    y0 = box[..., 1] + oy * (1 - scale) * h
    return np.stack([x0, y0, x0 + scale * w, y0 + scale * h], axis=-1)


def resample_points(
    points: np.ndarray, num: int, rng: np.random.Generator | None = None
) -> np.ndarray:
    """Resample a (P, 3) cloud to exactly ``num`` points (with replacement only when P < num).

    ``rng=None`` takes evenly spaced indices (deterministic). An empty cloud gives zeros.
    """
    P = points.shape[0]
    if P == 0:
        return np.zeros((num, 3), np.float32)
    if rng is None:
        idx = np.linspace(0, P - 1, num).round().astype(np.int64) if P != num else np.arange(P)
    else:
        idx = rng.choice(P, size=num, replace=P < num)
    return np.ascontiguousarray(points[idx], dtype=np.float32)


def deterministic_params(
    group: schema.SequenceGroup, views: str | int, padding: float
) -> CropParams:
    """Evaluation choice: ``views="all"`` (stored order) or ``k`` middle-of-stratum views."""
    if views == "all":
        idx = np.arange(group.meta.num_views)
    else:
        idx = stratified_view_indices(group.meta.frame_index, int(views), None)
    k = len(idx)
    return CropParams(
        views=idx,
        padding=np.full(k, padding),
        recrop=np.tile([1.0, 0.5, 0.5], (k, 1)),
        angle=np.zeros(k),
        occluders=np.zeros((k, 0, 4)),
        occluder_rgb=np.zeros((k, 0, 3), np.uint8),
    )


def _fill_colour(rgb: np.ndarray, valid: np.ndarray, fill: str) -> tuple[int, int, int]:
    if fill == "grey":
        return (GREY, GREY, GREY)
    if fill == "mean":
        px = rgb[valid > 127]
        mean = px.mean(axis=0) if px.size else np.full(3, GREY)
        return tuple(int(round(c)) for c in mean)
    raise ValueError(f"fill must be 'grey' or 'mean', got {fill!r}")


def warp_view(
    rgb: np.ndarray,
    mask: np.ndarray,
    valid: np.ndarray,
    M: np.ndarray,
    size: int,
    fill: tuple[int, int, int] = (GREY, GREY, GREY),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Warp one view into an ``S x S`` crop: ``crop(u) = view(M^-1 u)``, bilinear.

    Args:
        rgb: uint8 (H, W, 3).
        mask: uint8 (H, W) object mask (0..255).
        valid: uint8 (H, W) 0/255 map of pixels that hold image content.
        M: (2, 3) ``cv2.warpAffine`` matrix (from
            :func:`~lightning_canon.geometry.cameras.affine_to_cv2`).
        size: S.
        fill: colour of the RGB border (outside the view).

    Returns:
        ``(rgb uint8 (S, S, 3), mask uint8 (S, S), valid bool (S, S))``: mask and valid are 0
        outside the view; a crop pixel is valid where the bilinear mix of ``valid`` exceeds 127,
        so pixels interpolated mostly from outside the view or from invalid pixels are invalid.
    """
    warp = dict(flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    rgb_crop = cv2.warpAffine(rgb, M, (size, size), borderValue=fill, **warp)
    mask_crop = cv2.warpAffine(mask, M, (size, size), borderValue=0, **warp)
    valid_crop = cv2.warpAffine(valid, M, (size, size), borderValue=0, **warp) > 127
    return rgb_crop, mask_crop, valid_crop


def crop_group(
    group: schema.SequenceGroup,
    params: CropParams,
    crop_size: int,
    num_points: int,
    *,
    fill: str = "grey",
    pca_alignment: bool = True,
    with_ground_truth: bool = False,
    rng: np.random.Generator | None = None,
) -> dict[str, Any]:
    """Crop the selected views of a group and update their cameras consistently.

    For view ``v``: ``box = recrop(pad(mask_box(mask_v), padding))``, ``A_crop`` from
    :func:`~lightning_canon.geometry.cameras.crop_resize_camera`, ``A_rot`` from
    :func:`~lightning_canon.geometry.cameras.rotate_camera_inplane` about ``(S/2, S/2)``
    (``R' = Rz @ R``, ``t' = Rz @ t``), warp by ``A = A_rot o A_crop``.

    With ``pca_alignment=False`` the PCA rotation of the normalisation is undone on cameras and
    points (``x_nopca = R_seq_src^T @ x_seq``, so ``R_cam <- R_cam @ R_seq_src``, ``t`` unchanged):
    the no-PCA ablation.

    Args:
        group: decoded sequence group.
        params: the crop choices (K views).
        crop_size: output side ``S``.
        num_points: ``P``, points resampled per group (``rng=None``: evenly spaced).
        fill: border fill, ``"grey"`` (128) or ``"mean"`` (mean colour of the valid pixels).
        pca_alignment: keep the stored (PCA-aligned) sequence frame.
        with_ground_truth: add ``R_cam_obj`` (rolled with the camera) and ``symmetry``.
        rng: generator for the point resampling.

    Returns:
        One unbatched example with the schema's batch keys: ``image`` float32 (K, 3, S, S) in
        [0, 1], ``mask`` float32 (K, S, S), ``valid`` bool (K, S, S), ``K``/``R_cam_seq`` float32
        (K, 3, 3), ``t_cam_seq`` (K, 3), ``points`` (P, 3), ``category`` and ``sequence_id`` str;
        plus ``R_cam_obj`` (K, 3, 3) and ``symmetry`` int with ground truth.
    """
    views = np.asarray(params.views, dtype=np.int64)
    k = len(views)
    S = int(crop_size)
    boxes = np.stack([mask_box(group.mask[v]) for v in views])  # (K, 4)
    boxes = recrop_box(pad_box(boxes, params.padding), np.asarray(params.recrop, dtype=np.float64))

    K_src = torch.from_numpy(group.K[views].astype(np.float64))  # (K, 3, 3)
    R_src = torch.from_numpy(group.R_cam_seq[views].astype(np.float64))
    t_src = torch.from_numpy(group.t_cam_seq[views].astype(np.float64))
    points = group.points
    if not pca_alignment:
        R_seq_src = np.asarray(group.meta.R_seq_src, dtype=np.float64)
        R_src = R_src @ torch.from_numpy(R_seq_src)
        points = (points.astype(np.float64) @ R_seq_src).astype(np.float32)

    crop = cameras.crop_resize_camera(K_src, torch.from_numpy(boxes), S)
    rot = cameras.rotate_camera_inplane(
        crop.K, R_src, t_src, torch.from_numpy(np.asarray(params.angle, np.float64)), (S / 2, S / 2)
    )
    A = cameras.compose_affines(rot.A, crop.A)
    M = cameras.affine_to_cv2(A).numpy()  # (K, 2, 3)

    rgb_out = np.empty((k, S, S, 3), np.uint8)
    mask_out = np.empty((k, S, S), np.float32)
    valid_out = np.empty((k, S, S), bool)
    for i, v in enumerate(views):
        rgb_v, valid_v = group.rgb[v], group.valid[v]
        colour = _fill_colour(rgb_v, valid_v, fill)
        rgb_out[i], mask_v, valid_out[i] = warp_view(rgb_v, group.mask[v], valid_v, M[i], S, colour)
        mask_out[i] = mask_v / np.float32(255)
        for box, colour_occ in zip(params.occluders[i], params.occluder_rgb[i], strict=True):
            x0, y0, x1, y1 = np.clip(np.round(box), 0, S).astype(int)
            if x1 > x0 and y1 > y0:
                valid_out[i, y0:y1, x0:x1] = False
                rgb_out[i, y0:y1, x0:x1] = colour_occ

    out: dict[str, Any] = {
        schema.BATCH_IMAGE: torch.from_numpy(rgb_out).permute(0, 3, 1, 2).float().div_(255.0),
        schema.BATCH_MASK: torch.from_numpy(mask_out),
        schema.BATCH_VALID: torch.from_numpy(valid_out),
        schema.BATCH_K: rot.K.float(),
        schema.BATCH_R: rot.R.float(),
        schema.BATCH_T: rot.t.float(),
        schema.BATCH_POINTS: torch.from_numpy(resample_points(points, num_points, rng)),
        schema.BATCH_CATEGORY: group.meta.category,
        schema.BATCH_SEQUENCE: group.meta.sequence_id,
    }
    if with_ground_truth:
        if group.ground_truth is None:
            raise ValueError(f"group {group.key!r} was decoded without ground truth")
        R_cam_obj = torch.tensor(np.asarray(group.ground_truth.R_cam_obj, np.float64)[views])
        Rz = rot.R @ R_src.transpose(-1, -2)  # the in-plane roll applied to the camera
        out[schema.BATCH_R_GT] = (Rz @ R_cam_obj).float()
        out[schema.BATCH_SYMMETRY] = int(group.ground_truth.symmetry)
    return out
