"""Pascal3D+ (release 1.1), ImageNet part: viewpoint annotations -> OpenCV object-to-camera poses.

On-disk layout (``ROOT = PASCAL3D+_release1.1``)::

    Annotations/<cls>_imagenet/<id>.mat   MATLAB struct ``record``
    Images/<cls>_imagenet/<id>.JPEG
    Image_sets/<cls>_imagenet_{train,val}.txt   one image id per line
    CAD/<cls>.mat                         optional: struct array ``<cls>`` of CAD models with
                                          ``vertices``, ``faces`` and one field per keypoint

``record.objects(k)`` has ``class``, ``bbox`` (x1 y1 x2 y2, 1-based inclusive MATLAB pixels),
``cad_index`` (1-based), ``truncated``/``occluded``/``difficult``, ``anchors`` (one field per
keypoint with ``location`` (x, y) and ``status``, 1 = visible) and ``viewpoint`` with
``azimuth``, ``elevation``, ``theta`` (degrees), ``distance``, ``focal``, ``px``, ``py``,
``viewport``. Objects whose viewpoint has ``distance == 0`` carry only a coarse azimuth and are
skipped.

The camera model of the Pascal3D+ toolbox (OpenGL-style, looking down -z): the camera centre is
``C = d (cos e sin a, -cos e cos a, sin e)``, ``x_gl = R_gl (x - C)`` with

    R_gl = Rz(theta) Rx(e - pi/2) Rz(-a),

and ``u = px + f M x_gl / (-z_gl)``, ``v = py - f M y_gl / (-z_gl)`` (``M = viewport``; the
in-plane ``theta`` rotates the projected point, which is the ``Rz(theta)`` factor). In OpenCV
form (``F = diag(1, -1, -1)``): ``R = F R_gl``, ``t = F R_gl (-C) = (0, 0, d)``,
``K = [[f M, 0, px], [0, f M, py], [0, 0, 1]]``. MATLAB pixel coordinates are 1-based with pixel
centres on integers, so every 2D quantity is shifted by ``-0.5`` into our continuous pixels
(edges on integers).

The CAD frame is z-up: the azimuth turns the camera about the CAD +z axis and the camera height
is ``d sin e``; azimuth 0 views the model from its -y side. The evaluation's object frame is
+y up, +z front (the symmetry-aware error and the convention mapping turn about +y), so every
record is expressed in it once, here: ``x_obj = CAD_TO_OBJECT @ x_cad`` with ``CAD_TO_OBJECT =
Rx(-90 deg)`` (CAD +z -> +y, CAD -y -> +z, +x stays), hence ``R_gt = R_cad @ CAD_TO_OBJECT.T``
and the stored keypoints are ``CAD_TO_OBJECT @ x_cad``. A turn of the azimuth by ``delta`` is then
``R_gt @ R_y(-delta)``: a bottle seen at azimuths ``a`` and ``a + 90`` and a dining table at ``a``
and ``a + 180`` score 0 deg under their symmetry classes (0 and 2).

Objects kept: every object of the entry's class whose viewpoint is fine (``distance > 0``);
the ``truncated``, ``occluded`` and ``difficult`` flags are kept in ``extra`` and filter nothing.
:data:`CATEGORY_SETS` names the category selections: ``all`` (the 12 categories, the default)
and ``common3d`` (the 7-category protocol of Common3D: bicycle, bus, car, chair, motorbike,
sofa, tvmonitor).

The same ``record`` format is used by ObjectNet3D (:mod:`.objectnet3d`) and the same angles (in
radians) by ImageNet3D (:mod:`.imagenet3d`); both reuse :func:`viewpoint_to_opencv` and
:func:`cad_to_object_frame`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from lightning_canon.eval.benchmarks.common import EntryFault, EvalRecord
from lightning_canon.eval.symmetry import normalize_category, symmetry_of

__all__ = [
    "CAD_TO_OBJECT",
    "CATEGORIES",
    "CATEGORY_SETS",
    "COMMON3D_CATEGORIES",
    "MATLAB_TO_CONTINUOUS",
    "NAME",
    "Pascal3DAdapter",
    "ViewpointCamera",
    "cad_to_object_frame",
    "load_cads",
    "load_mat",
    "mat_field",
    "objects_from_record",
    "read_ids",
    "resolve_categories",
    "viewpoint_record",
    "viewpoint_to_opencv",
]

NAME = "pascal3d"
CATEGORIES = tuple(
    "aeroplane bicycle boat bottle bus car chair diningtable motorbike sofa train tvmonitor".split()
)
# The 7 categories of Common3D's Pascal3D+ protocol (the paper's category-level comparison).
COMMON3D_CATEGORIES = ("bicycle", "bus", "car", "chair", "motorbike", "sofa", "tvmonitor")
CATEGORY_SETS: dict[str, tuple[str, ...]] = {"all": CATEGORIES, "common3d": COMMON3D_CATEGORIES}
MATLAB_TO_CONTINUOUS = -0.5  # MATLAB pixel (1-based, centres on integers) -> continuous pixel
# x_obj = CAD_TO_OBJECT @ x_cad: Rx(-90 deg) takes the z-up CAD frame to the +y-up object frame.
CAD_TO_OBJECT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class ViewpointCamera(NamedTuple):
    """OpenCV intrinsics ``K`` (3, 3), object-to-camera rotation ``R`` (3, 3), translation ``t``."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def viewpoint_to_opencv(
    azimuth: float,
    elevation: float,
    theta: float,
    distance: float,
    focal: float,
    viewport: float,
    px: float,
    py: float,
    *,
    degrees: bool = True,
    pixel_offset: float = MATLAB_TO_CONTINUOUS,
) -> ViewpointCamera:
    """Pascal3D+-style viewpoint -> OpenCV camera ``x_cam = R @ x_obj + t``, ``u ~ K x_cam``.

    ``R = diag(1, -1, -1) @ Rz(theta) @ Rx(elevation - pi/2) @ Rz(-azimuth)``, ``t = (0, 0, d)``,
    ``K = [[focal * viewport, 0, px + o], [0, focal * viewport, py + o], [0, 0, 1]]`` with the
    pixel offset ``o`` (``-0.5`` for 1-based MATLAB pixels, 0 for continuous ones).

    Args:
        azimuth, elevation, theta: the viewpoint angles (degrees unless ``degrees=False``).
        distance: camera distance ``d`` from the object origin (CAD units).
        focal, viewport: focal length and viewport; the pixel focal length is their product.
        px, py: principal point in the annotation's pixel coordinates.
        degrees: angles are in degrees (Pascal3D+, ObjectNet3D) or radians (ImageNet3D).
        pixel_offset: added to ``px``, ``py`` to reach continuous pixel coordinates.

    Returns:
        :class:`ViewpointCamera` ``(K, R, t)`` in float64, ``R`` of the z-up CAD frame
        (:func:`cad_to_object_frame` turns it into the object frame of the records).
    """
    a, e, th = np.deg2rad([azimuth, elevation, theta]) if degrees else (azimuth, elevation, theta)
    R_gl = _rz(th) @ _rx(e - np.pi / 2) @ _rz(-a)
    R = np.diag([1.0, -1.0, -1.0]) @ R_gl
    t = np.array([0.0, 0.0, float(distance)])
    f = float(focal) * float(viewport)
    K = np.array([[f, 0.0, px + pixel_offset], [0.0, f, py + pixel_offset], [0.0, 0.0, 1.0]])
    return ViewpointCamera(K, R, t)


def cad_to_object_frame(
    R_cad: np.ndarray, points_cad: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """A pose and points in the z-up CAD frame -> the +y-up object frame of the evaluation.

    Args:
        R_cad: (3, 3) object-to-camera rotation of the CAD frame, ``x_cam = R_cad @ x_cad + t``.
        points_cad: (P, 3) points in the CAD frame, or None.

    Returns:
        ``(R_cad @ CAD_TO_OBJECT.T, points_cad @ CAD_TO_OBJECT.T)``: the same camera and points,
        with ``x_cam = R @ x_obj + t`` for ``x_obj = CAD_TO_OBJECT @ x_cad``.
    """
    R = np.asarray(R_cad, dtype=np.float64) @ CAD_TO_OBJECT.T
    if points_cad is None:
        return R, None
    return R, np.asarray(points_cad, dtype=np.float64).reshape(-1, 3) @ CAD_TO_OBJECT.T


def viewpoint_record(cam: ViewpointCamera, points_cad: np.ndarray | None, **fields) -> EvalRecord:
    """The record of an object seen by ``cam``: pose and points in the +y-up object frame."""
    R_obj, points = cad_to_object_frame(cam.R, points_cad)
    symmetry = symmetry_of(fields["category"], default=1)
    return EvalRecord(K=cam.K, R_gt=R_obj, t_gt=cam.t, symmetry=symmetry, points=points, **fields)


def resolve_categories(
    spec: str | Sequence[str] | None,
    sets: dict[str, tuple[str, ...]],
    known: Sequence[str] | None = None,
) -> tuple[str, ...] | None:
    """A category selection: a name of ``sets``, a comma-separated list, or a sequence of names.

    Args:
        spec: the selection; None or ``""`` gives None (the adapter's default).
        sets: named selections (``"all"`` may map to an empty tuple, meaning every category).
        known: the benchmark's category list, when it has a closed one; names outside it raise.

    Returns:
        Normalised category names, ``()`` for "every category", or None.

    Raises:
        ValueError: an unknown name (one line, listing the choices).
    """
    if spec is None or (isinstance(spec, str) and not spec.strip()):
        return None
    if isinstance(spec, str):
        key = spec.strip().lower()
        if key in sets:
            return tuple(sets[key])
        names = [s for s in (part.strip() for part in spec.split(",")) if s]
    else:
        names = list(spec)
    out = tuple(normalize_category(n) for n in names)
    if known is not None:
        unknown = sorted(set(out) - set(known))
        if unknown:
            raise ValueError(
                f"unknown categories {unknown}; choose a set {sorted(sets)} or names from "
                f"{sorted(known)}"
            )
    return out


def mat_field(struct: Any, name: str, default: Any = None) -> Any:
    """Field ``name`` of a loaded MATLAB struct; ``default`` if absent or empty."""
    value = getattr(struct, name, default)
    if isinstance(value, np.ndarray) and value.size == 0:
        return default
    return value


def _scalar(struct: Any, name: str) -> float:
    value = mat_field(struct, name)
    if value is None:
        raise EntryFault("missing_field", f"viewpoint.{name}")
    return float(np.asarray(value, dtype=np.float64).reshape(-1)[0])


def _as_list(value: Any) -> list[Any]:
    if value is None:
        return []
    if isinstance(value, np.ndarray):
        return list(value.reshape(-1))
    return [value]


def load_mat(path: Path) -> Any:
    """``scipy.io.loadmat(path)['record']`` as MATLAB-struct objects (squeezed).

    Raises:
        EntryFault: ``missing_annotation`` / ``unreadable_annotation``.
    """
    import scipy.io

    if not path.is_file():
        raise EntryFault("missing_annotation", str(path))
    try:
        data = scipy.io.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except Exception as err:  # scipy raises several types for corrupt files
        raise EntryFault("unreadable_annotation", f"{path}: {err}") from err
    if "record" not in data:
        raise EntryFault("unreadable_annotation", f"{path}: no 'record' variable")
    return data["record"]


def load_cads(path: Path, category: str) -> list[dict[str, np.ndarray]] | None:
    """CAD models of a category: a list (``cad_index - 1``) of ``{name: (3,) keypoint,
    "vertices": (N, 3)}``; None if the file is missing or unreadable."""
    import scipy.io

    if not path.is_file():
        return None
    try:
        data = scipy.io.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except Exception:
        return None
    if category not in data:
        return None
    models = []
    for cad in _as_list(data[category]):
        entry: dict[str, np.ndarray] = {}
        for name in getattr(cad, "_fieldnames", []):
            value = np.asarray(getattr(cad, name), dtype=np.float64) if name != "faces" else None
            if value is None or value.size == 0:
                continue
            if name == "vertices":
                entry[name] = value.reshape(-1, 3)
            elif value.size == 3:
                entry[name] = value.reshape(3)
        models.append(entry)
    return models


def _keypoints(
    obj: Any, cad: dict[str, np.ndarray] | None
) -> tuple[np.ndarray | None, np.ndarray | None, list[str]]:
    """CAD keypoints (P, 3) and their annotated pixels (P, 2), NaN where not visible."""
    if cad is None:
        return None, None, []
    names = sorted(k for k in cad if k != "vertices")
    if not names:
        return None, None, []
    anchors = mat_field(obj, "anchors")
    pts3, pts2 = [], []
    for name in names:
        pts3.append(cad[name])
        uv = np.full(2, np.nan)
        anchor = mat_field(anchors, name) if anchors is not None else None
        if (
            anchor is not None
            and int(np.asarray(mat_field(anchor, "status", 0)).reshape(-1)[0]) == 1
        ):
            loc = np.asarray(mat_field(anchor, "location"), dtype=np.float64).reshape(-1)
            if loc.size == 2:
                uv = loc + MATLAB_TO_CONTINUOUS
        pts2.append(uv)
    return np.stack(pts3), np.stack(pts2), names


def objects_from_record(
    record: Any,
    *,
    source: str,
    split: str,
    key_prefix: str,
    image_path: Path,
    categories: Sequence[str] | None,
    cads: dict[str, list[dict[str, np.ndarray]] | None],
    cad_path: Any,
) -> list[EvalRecord | EntryFault]:
    """The objects of one Pascal3D+/ObjectNet3D ``record`` as records (or per-object faults).

    Args:
        record: the loaded ``record`` struct.
        source, split: record labels.
        key_prefix: unique prefix (the image id); the object index is appended.
        image_path: the image file.
        categories: keep only these (normalised) categories; None keeps all.
        cads: cache category -> CAD models (filled lazily through ``cad_path``).
        cad_path: callable ``category -> Path`` of the category's CAD file.
    """
    out: list[EvalRecord | EntryFault] = []
    for k, obj in enumerate(_as_list(mat_field(record, "objects"))):
        cls = mat_field(obj, "class")
        if cls is None:
            continue
        category = normalize_category(str(cls))
        if categories is not None and category not in categories:
            continue
        view = mat_field(obj, "viewpoint")
        try:
            if view is None or mat_field(view, "distance") is None:
                raise EntryFault("no_viewpoint", f"{key_prefix} object {k}")
            if _scalar(view, "distance") <= 0:
                raise EntryFault("coarse_viewpoint", f"{key_prefix} object {k}: distance 0")
            cam = viewpoint_to_opencv(
                _scalar(view, "azimuth"),
                _scalar(view, "elevation"),
                _scalar(view, "theta"),
                _scalar(view, "distance"),
                _scalar(view, "focal"),
                _scalar(view, "viewport"),
                _scalar(view, "px"),
                _scalar(view, "py"),
            )
            bbox = np.asarray(mat_field(obj, "bbox"), dtype=np.float64).reshape(-1)
            if bbox.size != 4:
                raise EntryFault("bad_box", f"{key_prefix} object {k}: bbox {bbox.tolist()}")
            # 1-based inclusive pixel indices -> continuous edges
            box = np.array([bbox[0] - 1.0, bbox[1] - 1.0, bbox[2], bbox[3]])
        except EntryFault as fault:
            out.append(fault)
            continue
        if category not in cads:
            cads[category] = load_cads(cad_path(category), category)
        models = cads[category]
        cad_index = mat_field(obj, "cad_index")
        cad = None
        if models is not None and cad_index is not None:
            idx = int(np.asarray(cad_index).reshape(-1)[0]) - 1
            cad = models[idx] if 0 <= idx < len(models) else None
        points, points_2d, names = _keypoints(obj, cad)
        flags = {f: int(np.asarray(mat_field(obj, f, 0)).reshape(-1)[0]) for f in _FLAGS}
        out.append(
            viewpoint_record(
                cam,
                points,
                key=f"{key_prefix}_{k:02d}",
                category=category,
                source=source,
                split=split,
                box=box,
                image_path=image_path,
                points_2d=points_2d,
                extra={**flags, "keypoints": names},
            )
        )
    return out


_FLAGS = ("truncated", "occluded", "difficult")


def read_ids(path: Path) -> list[str]:
    """Image ids of an image-set file (first token of each non-empty line)."""
    return [line.split()[0] for line in path.read_text().splitlines() if line.strip()]


class Pascal3DAdapter:
    """Pascal3D+ ImageNet images (``--split test`` reads the ``val`` image sets).

    Args:
        categories: categories to convert: a name of :data:`CATEGORY_SETS` (``"all"``,
            ``"common3d"``), a comma-separated string or a sequence of names (default: all 12).

    Raises:
        ValueError: a category outside the 12 of Pascal3D+.
    """

    name = NAME
    split_files = {"test": "val", "val": "val", "train": "train"}
    category_sets = CATEGORY_SETS

    def __init__(self, categories: str | Sequence[str] | None = None) -> None:
        chosen = resolve_categories(categories, CATEGORY_SETS, CATEGORIES)
        self.categories = chosen or CATEGORIES
        self._cads: dict[str, list[dict[str, np.ndarray]] | None] = {}

    def entries(self, root: Path, split: str) -> list[str]:
        """Entry ids ``"<cls>/<image id>"`` of the split (sorted)."""
        root = Path(root)
        suffix = self.split_files.get(split, split)
        out = []
        for cls in self.categories:
            set_file = root / "Image_sets" / f"{cls}_imagenet_{suffix}.txt"
            if set_file.is_file():
                out += [f"{cls}/{i}" for i in read_ids(set_file)]
        if not out:
            raise FileNotFoundError(
                f"no Pascal3D+ image sets for split {split!r} under {root / 'Image_sets'}"
            )
        return sorted(out)

    def load(self, root: Path, entry: str, split: str) -> list[EvalRecord | EntryFault]:
        """Records of one image (objects of the entry's class only)."""
        root = Path(root)
        cls, image_id = entry.split("/", 1)
        record = load_mat(root / "Annotations" / f"{cls}_imagenet" / f"{image_id}.mat")
        filename = mat_field(record, "filename") or f"{image_id}.JPEG"
        return objects_from_record(
            record,
            source=NAME,
            split=split,
            key_prefix=f"{cls}_{image_id}",
            image_path=root / "Images" / f"{cls}_imagenet" / Path(str(filename)).name,
            categories=(normalize_category(cls),),
            cads=self._cads,
            cad_path=lambda c: root / "CAD" / f"{c}.mat",
        )
