"""REAL275 (NOCS real test set): ground-truth pickles -> OpenCV object-to-camera poses.

On-disk layout (``ROOT`` holds the NOCS downloads)::

    gts/real_test/results_real_test_scene_<s>_<iiii>.pkl   ground truth per image (gts.zip)
    real/test/scene_<s>/<iiii>_color.png                   RGB, 640 x 480
    real/test/scene_<s>/<iiii>_mask.png                    instance ids (255 = background)

Each pickle is a dict with ``image_path`` (e.g. ``data/real/test/scene_1/0000``),
``gt_class_ids`` (N,) in 1..6 = bottle, bowl, camera, can, laptop, mug, ``gt_bboxes`` (N, 4) as
``(y1, x1, y2, x2)``, ``gt_RTs`` (N, 4, 4) and ``gt_scales`` (N, 3). ``gt_RTs`` maps NOCS
coordinates to the camera (OpenCV: projected straight with ``K``) and carries the object's scale
in its rotation block: ``RT[:3, :3] = s R``, so ``s = cbrt(det RT[:3, :3])`` and
``R = RT[:3, :3] / s``; the 3D box corners are ``+-gt_scales / 2`` in NOCS units, i.e.
``s * (+-gt_scales / 2)`` in the metric object frame stored here. The real camera is fixed:
``fx = 591.0125, fy = 590.16, cx = 322.525, cy = 244.11`` (OpenCV, pixel centres on integers;
``+0.5`` here). The box is the mask box of the instance whose mask box best matches
``gt_bboxes`` (the box itself where no mask matches).

Security: the ground truth is only distributed as Python pickles, and unpickling can execute
code from the file. They are read only here, in the offline converter, so converting requires
trusting the source of the NOCS download; nothing downstream ever unpickles (the shards hold
only jpg/png/json/npy).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np

from lightning_canon.eval.benchmarks.common import (
    EntryFault,
    EvalRecord,
    box_corners,
    box_from_mask,
)
from lightning_canon.eval.symmetry import symmetry_of

__all__ = ["CLASS_NAMES", "K_REAL", "NAME", "Real275Adapter", "remove_scale"]

NAME = "real275"
CLASS_NAMES = ("BG", "bottle", "bowl", "camera", "can", "laptop", "mug")
# Fixed intrinsics of the REAL275 camera, OpenCV convention, shifted to pixel centres at +0.5.
K_REAL = np.array([[591.0125, 0.0, 322.525 + 0.5], [0.0, 590.16, 244.11 + 0.5], [0.0, 0.0, 1.0]])


def remove_scale(RT: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Split a NOCS ``sRT`` into ``(R, t, s)`` with ``s = cbrt(det RT[:3, :3])``, ``R = RT/s``."""
    RT = np.asarray(RT, dtype=np.float64)
    s = float(np.cbrt(np.linalg.det(RT[:3, :3])))
    if not np.isfinite(s) or s <= 0:
        raise EntryFault("bad_pose", f"det of RT[:3, :3] gives scale {s}")
    return RT[:3, :3] / s, RT[:3, 3].copy(), s


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


class Real275Adapter:
    """REAL275 test images (one record per ground-truth object)."""

    name = NAME

    def entries(self, root: Path, split: str) -> list[str]:
        """Pickle paths relative to ``root`` (``gts/real_<split>/*.pkl``)."""
        root = Path(root)
        folder = root / "gts" / f"real_{split}"
        found = sorted(folder.glob("results_real_*.pkl"))
        if not found:
            raise FileNotFoundError(f"no REAL275 ground-truth pickles in {folder}")
        return [str(p.relative_to(root)) for p in found]

    def _image_prefix(self, root: Path, gt: dict[str, Any], entry: str) -> Path:
        rel = str(gt.get("image_path", "")).replace("\\", "/")
        candidates = []
        if rel:
            parts = Path(rel).parts
            for i in range(len(parts)):
                candidates.append(root.joinpath(*parts[i:]))
        name = Path(entry).stem  # results_real_test_scene_<s>_<iiii>
        tokens = name.split("_")
        if len(tokens) >= 3:
            candidates.append(root / "real" / "test" / f"scene_{tokens[-2]}" / tokens[-1])
        for prefix in candidates:
            if Path(f"{prefix}_color.png").is_file():
                return prefix
        raise EntryFault("missing_image", f"no _color.png for {rel or name}")

    def load(self, root: Path, entry: str, split: str) -> list[EvalRecord | EntryFault]:
        """Records of one image."""
        import cv2

        root = Path(root)
        path = root / entry
        try:
            with open(path, "rb") as f:
                # Trust boundary: REAL275 ground truth exists only as pickles (module docstring).
                gt = pickle.load(f)  # noqa: S301
        except Exception as err:  # truncated or foreign files raise many types
            raise EntryFault("unreadable_annotation", f"{path}: {err}") from err
        if not isinstance(gt, dict) or not {"gt_RTs", "gt_class_ids", "gt_scales"} <= set(gt):
            raise EntryFault("unreadable_annotation", f"{path}: missing gt_* keys")
        prefix = self._image_prefix(root, gt, entry)
        inst = cv2.imread(f"{prefix}_mask.png", cv2.IMREAD_UNCHANGED)
        if inst is not None and inst.ndim == 3:
            inst = inst[..., 2]  # NOCS masks are stored 3-channel; ids are equal in all
        mask_boxes: dict[int, np.ndarray] = {}
        if inst is not None:
            for v in np.unique(inst):
                if int(v) != 255:
                    mask_boxes[int(v)] = box_from_mask(inst == v)

        class_ids = np.asarray(gt["gt_class_ids"]).reshape(-1)
        RTs = np.asarray(gt["gt_RTs"], dtype=np.float64).reshape(-1, 4, 4)
        scales = np.asarray(gt["gt_scales"], dtype=np.float64).reshape(-1, 3)
        bboxes = np.asarray(gt.get("gt_bboxes", np.zeros((0, 4))), dtype=np.float64).reshape(-1, 4)
        if not len(class_ids) == len(RTs) == len(scales):
            raise EntryFault("unreadable_annotation", f"{path}: gt_* lengths differ")
        out: list[EvalRecord | EntryFault] = []
        for k in range(len(class_ids)):
            try:
                cid = int(class_ids[k])
                if not 1 <= cid < len(CLASS_NAMES):
                    raise EntryFault("bad_class", f"class id {cid}")
                R, t, s = remove_scale(RTs[k])
                mask = None
                box = None
                if k < len(bboxes):
                    y1, x1, y2, x2 = bboxes[k]
                    box = np.array([x1, y1, x2, y2], dtype=np.float64)
                    best = max(mask_boxes, key=lambda v: _iou(mask_boxes[v], box), default=None)
                    if best is not None and _iou(mask_boxes[best], box) > 0.5:
                        box = mask_boxes[best]
                        mask = np.where(inst == best, 255, 0).astype(np.uint8)
                if box is None:
                    raise EntryFault("bad_box", "no gt_bboxes entry")
            except EntryFault as fault:
                out.append(fault)
                continue
            category = CLASS_NAMES[cid]
            out.append(
                EvalRecord(
                    key=f"{Path(entry).stem}_{k:02d}",
                    category=category,
                    source=NAME,
                    split=split,
                    box=box,
                    K=K_REAL.copy(),
                    R_gt=R,
                    t_gt=t,
                    symmetry=symmetry_of(category, default=1),
                    image_path=Path(f"{prefix}_color.png"),
                    mask=mask,
                    points=box_corners(s * scales[k]),
                    extra={"nocs_scale": s},
                )
            )
        return out
