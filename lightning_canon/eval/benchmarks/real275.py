"""REAL275 (NOCS real test set): NOCS ground truth -> OpenCV object-to-camera poses.

On-disk layout (``ROOT`` = the NOCS ``data`` folder, as the NOCS release unpacks)::

    gts/real_test/results_real_test_scene_<s>_<iiii>.pkl   ground-truth poses (gts.zip)
    real/test/scene_<s>/<iiii>_color.png                   RGB, 640 x 480
    real/test/scene_<s>/<iiii>_mask.png                    instance ids (255 = background)
    real/test/scene_<s>/<iiii>_meta.txt                    "<instance id> <class id> <model>"
    obj_models/real_test/<model>.txt                       the model's box extents (3 numbers)

The ground-truth pickle of an image is a dict holding ``gt_RTs`` (N, 4, 4), optionally
``handle_visibility`` (N,) and ``image_path`` (e.g. ``data/real/test/scene_1/0000``). It carries
no class ids or sizes: those come from the image's files, in the order NOCS builds them. The
instances are the ids of the mask (read from its third channel), sorted ascending, without 255,
keeping those that ``_meta.txt`` lists with a class id other than 0 (the background class);
``gt_RTs[k]`` is the pose of the ``k``-th such instance. Class ids are 1..6 = bottle, bowl,
camera, can, laptop, mug. An instance's NOCS box extents are its model's ``.txt`` extents
divided by their norm (a box of diagonal 1).

``gt_RTs`` maps NOCS coordinates (centred, ``coord - 0.5``) to the OpenCV camera in metres and
carries the object's scale in its rotation block, ``RT[:3, :3] = s R``: so ``s = cbrt(det
RT[:3, :3])``, ``R = RT[:3, :3] / s`` (the decomposition NOCS's evaluation uses). The stored
points are the box corners ``s * (+-extents / 2)`` in the metric object frame (none where the
model's ``.txt`` is missing or does not hold 3 numbers). The camera is
fixed: ``fx = 591.0125, fy = 590.16775, cx = 322.525, cy = 244.11084`` with pixel centres on
integers (``+0.5`` here).

Symmetry follows NOCS's evaluation: bottle, bowl and can are symmetric about the object's y
axis (class 0); a mug is too where its ``handle_visibility`` is 0 (absent means visible, as in
NOCS); every other object is asymmetric (class 1). The object frame's +y axis is its up axis.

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

from lightning_canon.data import crops
from lightning_canon.eval.benchmarks.common import (
    EntryFault,
    EvalRecord,
    box_corners,
)

__all__ = [
    "CLASS_NAMES",
    "K_REAL",
    "NAME",
    "Real275Adapter",
    "nocs_instances",
    "read_meta",
    "remove_scale",
]

NAME = "real275"
CLASS_NAMES = ("BG", "bottle", "bowl", "camera", "can", "laptop", "mug")
SYMMETRIC_ABOUT_Y = ("bottle", "bowl", "can")
BACKGROUND_ID = 255
# Intrinsics of the REAL275 camera (NOCS detect_eval), shifted to pixel centres at +0.5.
FX, FY, CX, CY = 591.0125, 590.16775, 322.525, 244.11084
K_REAL = np.array([[FX, 0.0, CX + 0.5], [0.0, FY, CY + 0.5], [0.0, 0.0, 1.0]])


def remove_scale(RT: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Split a NOCS ``sRT`` into ``(R, t, s)`` with ``s = cbrt(det RT[:3, :3])``, ``R = RT/s``."""
    RT = np.asarray(RT, dtype=np.float64)
    s = float(np.cbrt(np.linalg.det(RT[:3, :3])))
    if not np.isfinite(s) or s <= 0:
        raise EntryFault("bad_pose", f"det of RT[:3, :3] gives scale {s}")
    return RT[:3, :3] / s, RT[:3, 3].copy(), s


def read_meta(path: Path) -> dict[int, tuple[int, str]]:
    """``<iiii>_meta.txt`` -> ``{instance id: (class id, model name)}``.

    Raises:
        EntryFault: ``missing_meta`` / ``unreadable_meta``.
    """
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as err:
        raise EntryFault("missing_meta", f"{path}: {err}") from err
    out: dict[int, tuple[int, str]] = {}
    for line in lines:
        words = line.split()
        if not words:
            continue
        try:
            out[int(words[0])] = (int(words[1]), words[2] if len(words) > 2 else "")
        except (ValueError, IndexError) as err:
            raise EntryFault("unreadable_meta", f"{path}: line {line!r}") from err
    return out


def nocs_instances(instance_map: np.ndarray, meta: dict[int, tuple[int, str]]) -> list[int]:
    """Instance ids in NOCS's ground-truth order: mask ids ascending, without the background
    (255), kept where ``meta`` gives them a class other than 0.

    Args:
        instance_map: (H, W) integer instance ids.
        meta: :func:`read_meta` of the image.
    """
    ids = [int(v) for v in np.unique(instance_map) if int(v) != BACKGROUND_ID]
    return [i for i in ids if i in meta and meta[i][0] != 0]


class Real275Adapter:
    """REAL275 test images (one record per ground-truth object)."""

    name = NAME
    symmetry_per_object = True  # NOCS's rule per object (mug: handle_visibility)

    def entries(self, root: Path, split: str) -> list[str]:
        """Pickle paths relative to ``root`` (``gts/real_<split>/results_real_<split>_*.pkl``)."""
        root = Path(root)
        folder = root / "gts" / f"real_{split}"
        found = sorted(folder.glob(f"results_real_{split}_*.pkl"))
        if not found:
            raise FileNotFoundError(f"no REAL275 ground-truth pickles in {folder}")
        return [str(p.relative_to(root)) for p in found]

    def _image_prefix(self, root: Path, gt: dict[str, Any], entry: str, split: str) -> Path:
        rel = str(gt.get("image_path", "")).replace("\\", "/")
        candidates = []
        if rel:
            parts = Path(rel).parts
            candidates += [root.joinpath(*parts[i:]) for i in range(len(parts))]
        tokens = Path(entry).stem.split("_")  # results_real_test_scene_<s>_<iiii>
        if len(tokens) >= 3:
            candidates.append(root / "real" / split / f"scene_{tokens[-2]}" / tokens[-1])
        for prefix in candidates:
            if Path(f"{prefix}_color.png").is_file():
                return prefix
        raise EntryFault("missing_image", f"no _color.png for {rel or entry}")

    @staticmethod
    def _extents(root: Path, split: str, model: str) -> np.ndarray | None:
        path = root / "obj_models" / f"real_{split}" / f"{model}.txt"
        if not model or not path.is_file():
            return None
        try:
            ext = np.loadtxt(path, dtype=np.float64).reshape(-1)
        except ValueError:
            return None
        norm = np.linalg.norm(ext)
        return ext / norm if ext.size == 3 and np.isfinite(norm) and norm > 0 else None

    def load(self, root: Path, entry: str, split: str) -> list[EvalRecord | EntryFault]:
        """Records of one image, in the order of its ``gt_RTs``."""
        import cv2

        root = Path(root)
        path = root / entry
        try:
            with open(path, "rb") as f:
                # Trust boundary: REAL275 ground truth exists only as pickles (module docstring).
                gt = pickle.load(f)  # noqa: S301
        except Exception as err:  # truncated or foreign files raise many types
            raise EntryFault("unreadable_annotation", f"{path}: {err}") from err
        if not isinstance(gt, dict) or "gt_RTs" not in gt:
            raise EntryFault("unreadable_annotation", f"{path}: no gt_RTs")
        RTs = np.asarray(gt["gt_RTs"], dtype=np.float64).reshape(-1, 4, 4)
        handle = gt.get("handle_visibility")
        handle = np.ones(len(RTs), np.int64) if handle is None else np.asarray(handle).reshape(-1)
        prefix = self._image_prefix(root, gt, entry, split)
        meta = read_meta(Path(f"{prefix}_meta.txt"))
        inst = cv2.imread(f"{prefix}_mask.png", cv2.IMREAD_UNCHANGED)
        if inst is None:
            raise EntryFault("missing_mask", f"{prefix}_mask.png")
        inst = inst[..., 2] if inst.ndim == 3 else inst  # NOCS reads the third (BGR: red) channel
        order = nocs_instances(inst, meta)
        if not len(order) == len(RTs) == len(handle):
            raise EntryFault(
                "instance_mismatch",
                f"{path}: {len(RTs)} gt_RTs, {len(handle)} handle_visibility, "
                f"{len(order)} annotated instances in the mask",
            )
        out: list[EvalRecord | EntryFault] = []
        for k, inst_id in enumerate(order):
            class_id, model = meta[inst_id]
            try:
                if not 1 <= class_id < len(CLASS_NAMES):
                    raise EntryFault("bad_class", f"instance {inst_id}: class id {class_id}")
                R, t, s = remove_scale(RTs[k])
                mask = inst == inst_id
                if not mask.any():
                    raise EntryFault("empty_mask", "the object mask has no pixel")
                box = crops.mask_box(mask, threshold=0)
            except EntryFault as fault:
                out.append(fault)
                continue
            category = CLASS_NAMES[class_id]
            symmetric = category in SYMMETRIC_ABOUT_Y or (category == "mug" and handle[k] == 0)
            extents = self._extents(root, split, model)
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
                    symmetry=0 if symmetric else 1,
                    image_path=Path(f"{prefix}_color.png"),
                    mask=mask.astype(np.uint8) * 255,
                    points=None if extents is None else box_corners(s * extents),
                    extra={
                        "nocs_scale": s,
                        "instance_id": inst_id,
                        "model": model,
                        "handle_visibility": int(handle[k]),
                    },
                )
            )
        return out
