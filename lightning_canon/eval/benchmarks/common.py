"""The one evaluation record every benchmark adapter produces, and its conversion to a shard sample.

An adapter reads a benchmark in its own on-disk format and yields :class:`EvalRecord` s: one per
annotated object, in the conventions of docs/design.md section 3 — OpenCV camera (+x right, +y down,
+z forward), column vectors, ``x_cam = R_gt @ x_obj + t_gt``, ``K`` in pixels of the original
image with pixel edges on integers (the centre of pixel ``(i, j)`` is ``(i + 0.5, j + 0.5)``).
The object frame is the benchmark's own; the per-category convention mapping of
:mod:`lightning_canon.eval.mapping` absorbs the difference to the learned frame.

:func:`record_to_group` turns a record into the evaluation sample format shared with training
(:mod:`lightning_canon.data.schema`): one shard sample with ``V = 1`` view, the square crop of the
dataset's box grown by 10 % of its longer side on every side (aspect preserved, border fill),
``K`` of the stored crop from :func:`~lightning_canon.geometry.cameras.crop_resize_camera`,
``R_cam_seq``/``t_cam_seq`` = the true object-to-camera pose (the "sequence" frame of an
evaluation sample *is* the benchmark's object frame), ``points`` = the object's 3D box corners or
keypoints in that frame, and ``gt.json`` with ``R_cam_obj = [R_gt]``, ``R_seq_obj = I``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lightning_canon.data import crops, schema

__all__ = [
    "BORDER_FILL",
    "CROP_PADDING",
    "EntryFault",
    "EvalRecord",
    "box_corners",
    "flip_opengl_to_opencv",
    "read_rgb",
    "record_to_group",
    "sanitize_key",
]

CROP_PADDING = 0.1
BORDER_FILL = crops.GREY
DEFAULT_SIZE = 256
# Diagonal OpenGL -> OpenCV camera flip: OpenGL/ARKit cameras look down -z with +y up.
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


class EntryFault(Exception):
    """A benchmark entry (an annotation file or one object of it) cannot be converted.

    Attributes:
        reason: short machine-readable cause, e.g. ``"missing_image"``, ``"no_viewpoint"``.
        detail: human-readable detail.
    """

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass
class EvalRecord:
    """One annotated object of a benchmark image, in OpenCV conventions.

    Attributes:
        key: unique id within the benchmark (sanitised into the sample key).
        category: normalised category name (:func:`~lightning_canon.eval.normalize_category`).
        source: benchmark name, e.g. ``"pascal3d"``.
        split: split name.
        box: (4,) ``(x0, y0, x1, y1)`` object box in continuous pixels of the original image.
        K: (3, 3) pixel intrinsics of the original image.
        R_gt: (3, 3) object-to-camera rotation, OpenCV camera: ``x_cam = R_gt @ x_obj + t_gt``.
        t_gt: (3,) object-to-camera translation (up to scale where ``t_known`` is False).
        symmetry: symmetry class of the category (0, 1, 2, 4).
        image_path: image file; ``image`` is read from it lazily when not given.
        image: uint8 (H, W, 3) RGB, when the benchmark stores frames in a container (videos).
        mask: uint8 (H, W) 0/255 object mask in the original image, when the benchmark has one.
        points: (P, 3) 3D box corners or keypoints in the object frame, when known.
        points_2d: (P, 2) their annotated pixel positions in the original image (NaN where not
            annotated), when the benchmark annotates them.
        t_known: whether ``t_gt`` is metric/annotated (False: a plausible distance was set).
        extra: benchmark-specific values kept in the manifest (flags, file names).
    """

    key: str
    category: str
    source: str
    split: str
    box: np.ndarray
    K: np.ndarray
    R_gt: np.ndarray
    t_gt: np.ndarray
    symmetry: int
    image_path: Path | None = None
    image: np.ndarray | None = None
    mask: np.ndarray | None = None
    points: np.ndarray | None = None
    points_2d: np.ndarray | None = None
    t_known: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    def load_image(self) -> np.ndarray:
        """The original image as uint8 (H, W, 3) RGB (read from ``image_path`` if needed)."""
        if self.image is not None:
            return self.image
        if self.image_path is None:
            raise EntryFault("missing_image", f"record {self.key!r} has no image")
        return read_rgb(self.image_path)


def read_rgb(path: Path) -> np.ndarray:
    """Read an image file as uint8 (H, W, 3) RGB (grayscale and RGBA are converted).

    Raises:
        EntryFault: ``missing_image`` / ``unreadable_image``.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise EntryFault("missing_image", str(path))
    img = cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise EntryFault("unreadable_image", str(path))
    return np.ascontiguousarray(img[..., ::-1])


def sanitize_key(text: str) -> str:
    """A webdataset-safe sample key: no dots or slashes, only ``[A-Za-z0-9_-]``."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_") or "sample"


def box_corners(size: np.ndarray | float, center: np.ndarray | None = None) -> np.ndarray:
    """The 8 corners ``center + (+-sx/2, +-sy/2, +-sz/2)`` of an axis-aligned box: (8, 3)."""
    size = np.broadcast_to(np.asarray(size, dtype=np.float64), (3,))
    signs = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=np.float64) * 2 - 1
    corners = signs * size / 2
    return corners if center is None else corners + np.asarray(center, dtype=np.float64)


def flip_opengl_to_opencv(R_gl: np.ndarray, t_gl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenGL-style camera pose (looks down -z, +y up) -> OpenCV: ``R_cv = F @ R_gl``, ``t_cv =
    F @ t_gl`` with ``F = diag(1, -1, -1)`` (a rotation by pi about the camera x axis)."""
    return GL_TO_CV @ R_gl, GL_TO_CV @ t_gl


def _check_record(record: EvalRecord) -> None:
    box = np.asarray(record.box, dtype=np.float64)
    if box.shape != (4,) or not np.all(np.isfinite(box)) or box[2] <= box[0] or box[3] <= box[1]:
        raise EntryFault("bad_box", f"box {np.asarray(record.box).tolist()}")
    R = np.asarray(record.R_gt, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise EntryFault("bad_rotation", "R_gt must be a finite (3, 3) matrix")
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise EntryFault("bad_rotation", "R_gt is not a rotation")
    K = np.asarray(record.K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise EntryFault("bad_intrinsics", f"K {K.tolist()}")


def record_to_group(
    record: EvalRecord, size: int = DEFAULT_SIZE, padding: float = CROP_PADDING
) -> schema.SequenceGroup:
    """Crop one record into a ``V = 1`` evaluation :class:`~.schema.SequenceGroup`.

    The crop is :func:`~lightning_canon.data.crops.square_box` of the record's box resized to
    ``size x size`` by the pixel affine ``A`` of
    :func:`~lightning_canon.geometry.cameras.crop_resize_camera`; the image, mask and valid map are
    warped with that ``A`` (:func:`~lightning_canon.data.crops.warp_view`) and ``K_crop = [A; 0 0
    1] @ K``, so ``project(points, K_crop, R_gt, t_gt) == A(project(points, K, R_gt, t_gt))``.
    Pixels outside the image are grey and not ``valid``; without a dataset mask the (unpadded) box
    is filled.

    Args:
        record: the record.
        size: side ``S`` of the stored crop.
        padding: box padding per side as a fraction of the box's longer side.

    Returns:
        A validated group with ground truth (``R_cam_obj = [R_gt]``, ``R_seq_obj = I``).

    Raises:
        EntryFault: bad box, rotation or intrinsics, or an unreadable image.
    """
    import torch

    from lightning_canon.geometry import cameras

    _check_record(record)
    rgb = record.load_image()
    H, W = rgb.shape[:2]
    if record.mask is not None:
        if record.mask.shape != (H, W):
            raise EntryFault("bad_mask", f"mask {record.mask.shape} vs image {(H, W)}")
        mask = np.where(record.mask > 0, 255, 0).astype(np.uint8)
    else:
        mask = np.zeros((H, W), np.uint8)
        x0, y0, x1, y1 = np.asarray(record.box, dtype=np.float64)
        c0, r0 = int(np.clip(np.floor(x0), 0, W)), int(np.clip(np.floor(y0), 0, H))
        c1, r1 = int(np.clip(np.ceil(x1), 0, W)), int(np.clip(np.ceil(y1), 0, H))
        mask[r0:r1, c0:c1] = 255

    square = crops.square_box(record.box, padding)
    K_src = torch.from_numpy(np.asarray(record.K, dtype=np.float64))
    update = cameras.crop_resize_camera(K_src, torch.from_numpy(square), int(size))
    M = cameras.affine_to_cv2(update.A).numpy()  # (2, 3)
    ones = np.full((H, W), 255, np.uint8)
    rgb_crop, mask_crop, valid = crops.warp_view(rgb, mask, ones, M, int(size), (BORDER_FILL,) * 3)
    valid_crop = np.where(valid, 255, 0).astype(np.uint8)
    mask_crop = np.where(mask_crop > 127, 255, 0).astype(np.uint8) & valid_crop
    S = int(size)

    points = (
        np.zeros((0, 3), np.float32)
        if record.points is None
        else np.asarray(record.points, dtype=np.float32).reshape(-1, 3)
    )
    R_gt = np.asarray(record.R_gt, dtype=np.float64)
    meta = schema.SequenceMeta(
        sequence_id=record.key,
        category=record.category,
        num_views=1,
        image_size=(S, S),
        frame_index=[0],
        num_frames=1,
        source=record.source,
        split=record.split,
    )
    group = schema.SequenceGroup(
        key=sanitize_key(f"{record.source}_{record.key}"),
        meta=meta,
        rgb=rgb_crop[None],
        mask=mask_crop[None],
        valid=valid_crop[None],
        K=update.K.numpy().astype(np.float32)[None],
        R_cam_seq=R_gt.astype(np.float32)[None],
        t_cam_seq=np.asarray(record.t_gt, dtype=np.float32).reshape(1, 3),
        points=points,
        ground_truth=schema.GroundTruth(
            R_cam_obj=[R_gt.tolist()],
            R_seq_obj=np.eye(3).tolist(),
            symmetry=int(record.symmetry),
        ),
    )
    group.validate()
    return group
