"""Objectron as OrientAnything V2 crops it: one crop per object with azimuth/elevation/rotation.

This is the Objectron test set the paper scores (OrientAnything V2's absolute-orientation test
data, ``OriAnyV2_Inference``), beside :mod:`.objectron`, which samples the raw videos.

On-disk layouts (both are read; ``ROOT`` as downloaded)::

    ROOT/objectron/objectron_meta.csv + ROOT/objectron/objectron_data/test_crop/<img_idx>.jpg
    ROOT/objectron_meta.csv + ROOT/test_crop/<img_idx>.jpg

``objectron_meta.csv`` has one row per crop with ``img_idx`` (the crop's file stem), ``azi``,
``ele``, ``rot`` (degrees) and the category (``category_name``, or ``cate_name``). Names are
normalised and a plural whose singular is in the symmetry table is made singular (``bottles`` ->
``bottle``).

Angles (OrientAnything V2, ``utils/utils.py`` ``azi_ele_rot_to_Obj_Rmatrix_batch`` and the axis
change of ``relate_azi_ele_rot_to_OneposeRMatrix``; its Blender renderer sets the same rotation
as ``rotation_euler = (rot, ele, -azi)`` in ``ZYX`` mode): the object's rotation in a viewer
frame with +x toward the viewer, +y to the viewer's right and +z up is

    R_view = Rx(rot) Ry(ele) Rz(-azi),

in an object frame with +x front (the side seen at ``azi = 0``), +z up. The viewer frame is the
OpenCV camera through ``L = [[0, 1, 0], [0, 0, -1], [-1, 0, 0]]`` (``x_cv = y``, ``y_cv = -z``,
``z_cv = -x``) and our object frame (+y up, +z front, +x left) maps into OrientAnything's by
``W = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]``, so

    R_gt = L @ R_view @ W,

the azimuth turning the object about its +y axis (``R_gt(azi + d) = R_gt(azi) @ R_y(-d)``),
``ele > 0`` seeing it from above and ``rot > 0`` turning the image counter-clockwise. The crops
carry no intrinsics: ``K`` has the focal length :data:`CROP_FOCAL_PX` (the near-affine camera of
Pascal3D+'s toolbox) and the principal point at the crop centre, the box is the whole crop, and
``t`` is a distance at which a unit object spans the crop (``t_known = False``).

The research code behind the paper reads the same rows through its Pascal3D+ camera with the
in-plane angle negated (``theta = -rot``); with ``rot = 0`` both give the same rotation.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lightning_canon.eval.benchmarks.common import EntryFault, EvalRecord, read_rgb
from lightning_canon.eval.benchmarks.pascal3d import resolve_categories
from lightning_canon.eval.symmetry import load_symmetry_table, normalize_category, symmetry_of

__all__ = [
    "CROP_FOCAL_PX",
    "NAME",
    "OA2ObjectronAdapter",
    "OA2_TO_OPENCV",
    "OBJECT_TO_OA2",
    "oa2_angles_to_opencv",
]

NAME = "objectron"
CROP_FOCAL_PX = 3000.0
META_NAME = "objectron_meta.csv"
# x_cv = OA2_TO_OPENCV @ x_view; x_oa2_object = OBJECT_TO_OA2 @ x_obj
OA2_TO_OPENCV = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
OBJECT_TO_OA2 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_CATEGORY_COLUMNS = ("category_name", "cate_name", "category")


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def oa2_angles_to_opencv(azi: float, ele: float, rot: float) -> np.ndarray:
    """OrientAnything V2 angles (degrees) -> OpenCV object-to-camera rotation, +y-up object frame.

    ``R = OA2_TO_OPENCV @ Rx(rot) @ Ry(ele) @ Rz(-azi) @ OBJECT_TO_OA2`` (module docstring).
    """
    a, e, r = (math.radians(float(v)) for v in (azi, ele, rot))
    return OA2_TO_OPENCV @ _rx(r) @ _ry(e) @ _rz(-a) @ OBJECT_TO_OA2


def _category(raw: str, table: dict[str, int]) -> str:
    name = normalize_category(raw)
    if name in table:
        return name
    for suffix in ("es", "s"):
        if name.endswith(suffix) and name[: -len(suffix)] in table:
            return name[: -len(suffix)]
    return name


class OA2ObjectronAdapter:
    """OrientAnything V2's Objectron crops (one record per CSV row; the split name is a label).

    Args:
        categories: categories to keep: ``"all"`` (the default), a comma-separated string or a
            sequence of names.
        focal_px: focal length given to every crop.
    """

    name = NAME
    category_sets: dict[str, tuple[str, ...]] = {"all": ()}

    def __init__(
        self, categories: str | Sequence[str] | None = None, focal_px: float = CROP_FOCAL_PX
    ) -> None:
        self.categories = resolve_categories(categories, self.category_sets) or None
        self.focal_px = float(focal_px)
        self.split_file: Path | None = None
        self._rows: dict[str, dict[str, str]] = {}
        self._image_dir: Path | None = None

    def _locate(self, root: Path) -> tuple[Path, Path]:
        for meta, images in (
            (root / "objectron" / META_NAME, root / "objectron" / "objectron_data" / "test_crop"),
            (root / META_NAME, root / "test_crop"),
        ):
            if meta.is_file():
                return meta, images
        raise FileNotFoundError(f"no {META_NAME} under {root} or {root / 'objectron'}")

    def entries(self, root: Path, split: str) -> list[str]:
        """The ``img_idx`` of every row (of the kept categories), in file order."""
        meta, images = self._locate(Path(root))
        with open(meta, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = [h.strip() for h in (reader.fieldnames or [])]
            missing = {"img_idx", "azi", "ele", "rot"} - set(header)
            if missing or not set(_CATEGORY_COLUMNS) & set(header):
                raise ValueError(
                    f"{meta}: expected columns img_idx, azi, ele, rot and one of "
                    f"{list(_CATEGORY_COLUMNS)}, got {header}"
                )
            rows = [{k.strip(): (v or "").strip() for k, v in row.items() if k} for row in reader]
        table = load_symmetry_table()
        self._rows, self._image_dir, self.split_file = {}, images, meta
        out = []
        for row in rows:
            raw = next(row[c] for c in _CATEGORY_COLUMNS if c in row)
            row["category"] = _category(raw, table)
            if self.categories is not None and row["category"] not in self.categories:
                continue
            key = row["img_idx"]
            if key and key not in self._rows:
                self._rows[key] = row
                out.append(key)
        if not out:
            raise FileNotFoundError(f"no rows of the chosen categories in {meta}")
        return out

    def load(self, root: Path, entry: str, split: str) -> list[EvalRecord | EntryFault]:
        """The record of one crop."""
        if self._image_dir is None or entry not in self._rows:
            self.entries(root, split)
        row: dict[str, Any] = self._rows.get(entry) or {}
        if not row:
            raise EntryFault("unknown_entry", entry)
        try:
            azi, ele, rot = (float(row[c]) for c in ("azi", "ele", "rot"))
        except ValueError as err:
            raise EntryFault("bad_angles", f"{entry}: {err}") from err
        if not all(math.isfinite(v) for v in (azi, ele, rot)):
            raise EntryFault("bad_angles", f"{entry}: {azi}, {ele}, {rot}")
        path = Path(self._image_dir or Path(root)) / f"{entry}.jpg"
        image = read_rgb(path)
        H, W = image.shape[:2]
        f = self.focal_px
        K = np.array([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]])
        category = row["category"]
        return [
            EvalRecord(
                key=entry,
                category=category,
                source=NAME,
                split=split,
                box=np.array([0.0, 0.0, float(W), float(H)]),
                K=K,
                R_gt=oa2_angles_to_opencv(azi, ele, rot),
                t_gt=np.array([0.0, 0.0, f / max(W, H)]),
                symmetry=symmetry_of(category, default=1),
                image_path=path,
                image=image,
                t_known=False,
                extra={"azi": azi, "ele": ele, "rot": rot, "layout": "oa2_crops"},
            )
        ]
