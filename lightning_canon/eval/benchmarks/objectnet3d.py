"""ObjectNet3D, restricted to the 20 categories of the Common3D split.

On-disk layout (``ROOT = ObjectNet3D``)::

    Annotations/<id>.mat          MATLAB struct ``record`` (the Pascal3D+ format, see
                                  :mod:`.pascal3d`): ``objects(k).class``, ``bbox``,
                                  ``viewpoint`` (azimuth/elevation/theta in degrees, distance,
                                  focal, px, py, viewport), ``cad_index``
    Images/<id>.JPEG
    Image_sets/{train,val,test}.txt
    CAD/mat/<cls>.mat             optional CAD models (keypoint fields, as Pascal3D+)

Poses follow the Pascal3D+ camera model (:func:`.pascal3d.viewpoint_to_opencv`, the same
``project_3d.m`` as the Pascal3D+ toolbox) and are expressed in the +y-up object frame by
:func:`.pascal3d.cad_to_object_frame` (the CAD models are z-up, as Pascal3D+'s). The Common3D
evaluation keeps 20 categories (:data:`COMMON3D_CATEGORIES`, the default; :data:`CATEGORY_SETS`
also has ``all``: every category); ``--split test`` reads ``Image_sets/test.txt`` and falls back
to ``val.txt`` when the release has no test list (the public test images come without
annotations). Objects kept: every object of a kept category with a fine viewpoint
(``distance > 0``); ``truncated``/``occluded``/``difficult`` are kept in ``extra`` and filter
nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lightning_canon.eval.benchmarks.common import EntryFault, EvalRecord
from lightning_canon.eval.benchmarks.pascal3d import (
    load_mat,
    mat_field,
    objects_from_record,
    read_ids,
    resolve_categories,
)

__all__ = ["CATEGORY_SETS", "COMMON3D_CATEGORIES", "NAME", "ObjectNet3DAdapter"]

NAME = "objectnet3d"
COMMON3D_CATEGORIES = tuple(
    """
    backpack bench bicycle bus car cellphone chair cup hair_dryer keyboard laptop microwave
    motorbike mouse remote_control sofa suitcase toaster toilet tvmonitor
    """.split()
)
# "all": an empty selection keeps every category of the release
CATEGORY_SETS: dict[str, tuple[str, ...]] = {"common3d": COMMON3D_CATEGORIES, "all": ()}


class ObjectNet3DAdapter:
    """ObjectNet3D images of the Common3D categories.

    Args:
        categories: categories to keep: a name of :data:`CATEGORY_SETS` (``"common3d"``, the
            default 20; ``"all"``), a comma-separated string or a sequence of names.
    """

    name = NAME
    category_sets = CATEGORY_SETS

    def __init__(self, categories: str | Sequence[str] | None = None) -> None:
        chosen = resolve_categories(categories, CATEGORY_SETS)
        self.categories: tuple[str, ...] | None = (
            COMMON3D_CATEGORIES if chosen is None else (chosen or None)
        )
        self._cads: dict[str, list[dict[str, np.ndarray]] | None] = {}
        self.split_file: Path | None = None

    def entries(self, root: Path, split: str) -> list[str]:
        """Image ids of ``Image_sets/<split>.txt`` (``test`` falls back to ``val``)."""
        sets = Path(root) / "Image_sets"
        candidates = [sets / f"{split}.txt"] + ([sets / "val.txt"] if split == "test" else [])
        for path in candidates:
            if path.is_file():
                self.split_file = path
                return sorted(read_ids(path))
        raise FileNotFoundError(f"no ObjectNet3D image set for split {split!r} under {sets}")

    def load(self, root: Path, entry: str, split: str) -> list[EvalRecord | EntryFault]:
        """Records of the Common3D-category objects of one image."""
        root = Path(root)
        record = load_mat(root / "Annotations" / f"{entry}.mat")
        filename = mat_field(record, "filename") or f"{entry}.JPEG"
        return objects_from_record(
            record,
            source=NAME,
            split=split,
            key_prefix=entry,
            image_path=root / "Images" / Path(str(filename)).name,
            categories=self.categories,
            cads=self._cads,
            cad_path=lambda c: root / "CAD" / "mat" / f"{c}.mat",
        )
