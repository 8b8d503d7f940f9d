"""ImageNet3D: per-image ``.npz`` annotations with Pascal3D+-style viewpoints in radians.

On-disk layouts (both are read)::

    <ROOT>/<cat>/<id>.JPEG + <ROOT>/<cat>/<id>.npz                 (the release zip)
    <ROOT>/images/<cat>/<id>.JPEG, <ROOT>/annotations/<cat>/<id>.npz,
    <ROOT>/lists/<cat>_imagenet_{train,val}.txt                    (split lists)

Each ``.npz`` holds ``annotations``: an object array of per-object dicts with ``azimuth``,
``elevation``, ``theta`` (radians), ``distance``, ``focal`` (optional, 1 if absent),
``viewport``, ``px``, ``py``, ``bbox`` (x1, y1, x2, y2), ``class``, ``cad_index``,
``object_status`` (``status_good`` /
``status_partially`` / ``status_barely`` / ``status_bad``), ``ignore``, ``height``, ``width``.
Objects kept: those with ``distance > 0``, ``ignore == 0`` (where the field is present; the
release's own preprocessing skips ``ignore > 0`` and ``distance <= 0``) and a status other than
``status_bad``; ``status_partially`` and ``status_barely`` are kept (the status is stored in
``extra``). Poses use the Pascal3D+ camera model (:func:`.pascal3d.viewpoint_to_opencv` with
``degrees=False``, the projection of the release's ``render_utils.proj2d``); pixel coordinates are
taken as continuous (no MATLAB offset). The CAD meshes ``CAD/<cat>/<cad_index:02d>.off`` are in
the z-up Pascal3D+ CAD frame, so poses and the stored 3D points (the optional meshes' vertices)
are expressed in the +y-up object frame with :func:`.pascal3d.cad_to_object_frame`.
``categories`` keeps only the named category folders (default: all).

Security: the per-object dicts are pickled inside the ``.npz``, so reading them needs
``allow_pickle=True``, which can execute code from the file. That happens only here, in the
offline converter, and converting therefore requires trusting the ImageNet3D download. Nothing
downstream ever unpickles: the shards hold only jpg/png/json/npy (no pickle).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lightning_canon.eval.benchmarks.common import EntryFault, EvalRecord
from lightning_canon.eval.benchmarks.pascal3d import (
    resolve_categories,
    viewpoint_record,
    viewpoint_to_opencv,
)
from lightning_canon.eval.symmetry import normalize_category

__all__ = ["NAME", "ImageNet3DAdapter", "read_off_vertices"]

NAME = "imagenet3d"
MAX_POINTS = 512


def read_off_vertices(path: Path) -> np.ndarray | None:
    """Vertices (N, 3) of an ``.off`` mesh file; None if missing or malformed."""
    try:
        tokens = path.read_text().split()
    except OSError:
        return None
    if not tokens:
        return None
    if tokens[0] == "OFF":
        tokens = tokens[1:]
    elif tokens[0].startswith("OFF"):  # "OFF<n>" written without a newline
        tokens = [tokens[0][3:], *tokens[1:]]
    try:
        n = int(tokens[0])
        verts = np.asarray(tokens[3 : 3 + 3 * n], dtype=np.float64).reshape(n, 3)
    except (ValueError, IndexError):
        return None
    return verts


def _get(obj: dict[str, Any], name: str) -> Any:
    if name not in obj:
        raise EntryFault("missing_field", name)
    return obj[name]


class ImageNet3DAdapter:
    """ImageNet3D objects (``--split test`` reads the ``val`` lists).

    Args:
        categories: category folders to keep: ``"all"`` (the default), a comma-separated string
            or a sequence of names.
    """

    name = NAME
    split_files = {"test": "val", "val": "val", "train": "train"}
    category_sets: dict[str, tuple[str, ...]] = {"all": ()}

    def __init__(self, categories: str | Sequence[str] | None = None) -> None:
        self.categories = resolve_categories(categories, self.category_sets) or None

    def _keep(self, folder: Path) -> bool:
        return folder.is_dir() and (
            self.categories is None or normalize_category(folder.name) in self.categories
        )

    def _layout(self, root: Path) -> str:
        return "split" if (root / "annotations").is_dir() else "flat"

    def entries(self, root: Path, split: str) -> list[str]:
        """Entry ids ``"<cat>/<id>"``."""
        root = Path(root)
        out: list[str] = []
        if self._layout(root) == "split":
            suffix = self.split_files.get(split, split)
            for cat_dir in sorted(p for p in (root / "annotations").iterdir() if self._keep(p)):
                lst = root / "lists" / f"{cat_dir.name}_imagenet_{suffix}.txt"
                if lst.is_file():
                    ids = [s.strip() for s in lst.read_text().splitlines() if s.strip()]
                else:
                    ids = sorted(p.stem for p in cat_dir.glob("*.npz"))
                out += [f"{cat_dir.name}/{i}" for i in ids]
        else:
            for cat_dir in sorted(p for p in root.iterdir() if self._keep(p)):
                out += [f"{cat_dir.name}/{p.stem}" for p in sorted(cat_dir.glob("*.npz"))]
        if not out:
            raise FileNotFoundError(f"no ImageNet3D annotations under {root}")
        return out

    def _paths(self, root: Path, entry: str) -> tuple[Path, Path, Path]:
        cat, sample = entry.split("/", 1)
        if self._layout(root) == "split":
            return (
                root / "annotations" / cat / f"{sample}.npz",
                root / "images" / cat / f"{sample}.JPEG",
                root / "CAD" / cat,
            )
        return root / cat / f"{sample}.npz", root / cat / f"{sample}.JPEG", root / "CAD" / cat

    def load(self, root: Path, entry: str, split: str) -> list[EvalRecord | EntryFault]:
        """Records of the objects of one image."""
        root = Path(root)
        annot_path, image_path, cad_dir = self._paths(root, entry)
        if not annot_path.is_file():
            raise EntryFault("missing_annotation", str(annot_path))
        try:
            # Trust boundary: the object arrays are pickles (see the module docstring).
            with np.load(annot_path, allow_pickle=True) as data:
                objects = list(np.asarray(data["annotations"]).reshape(-1))
        except Exception as err:  # corrupt zip, missing key, bad pickle
            raise EntryFault("unreadable_annotation", f"{annot_path}: {err}") from err
        cat = entry.split("/", 1)[0]
        out: list[EvalRecord | EntryFault] = []
        for k, obj in enumerate(objects):
            try:
                if not isinstance(obj, dict):
                    raise EntryFault("unreadable_annotation", f"object {k} is not a dict")
                if obj.get("object_status", "status_good") == "status_bad":
                    raise EntryFault("bad_status", f"{entry} object {k}")
                if float(obj.get("ignore", 0) or 0) > 0:
                    raise EntryFault("ignored", f"{entry} object {k}: ignore > 0")
                if float(_get(obj, "distance")) <= 0:
                    raise EntryFault("no_viewpoint", f"{entry} object {k}: distance <= 0")
                cam = viewpoint_to_opencv(
                    *(float(_get(obj, n)) for n in _ANGLES),
                    float(_get(obj, "distance")),
                    float(obj.get("focal", 1.0)),  # the release's proj2d uses viewport only
                    float(_get(obj, "viewport")),
                    float(_get(obj, "px")),
                    float(_get(obj, "py")),
                    degrees=False,
                    pixel_offset=0.0,
                )
                box = np.asarray(_get(obj, "bbox"), dtype=np.float64).reshape(-1)
                if box.size != 4:
                    raise EntryFault("bad_box", f"{entry} object {k}")
            except EntryFault as fault:
                out.append(fault)
                continue
            category = normalize_category(str(obj.get("class", cat)))
            points = None
            cad_index = obj.get("cad_index")
            if cad_index is not None:
                verts = read_off_vertices(cad_dir / f"{int(cad_index):02d}.off")
                if verts is not None and len(verts):
                    step = max(1, len(verts) // MAX_POINTS)
                    points = verts[::step][:MAX_POINTS]
            out.append(
                viewpoint_record(
                    cam,
                    points,
                    key=f"{entry.replace('/', '_')}_{k:02d}",
                    category=category,
                    source=NAME,
                    split=split,
                    box=box,
                    image_path=image_path,
                    extra={"object_status": str(obj.get("object_status", ""))},
                )
            )
        return out


_ANGLES = ("azimuth", "elevation", "theta")
