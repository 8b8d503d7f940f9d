"""Pascal3D+, ObjectNet3D and ImageNet3D fixtures in the owners' formats, with the owners' camera.

Sources of the formats:

- Pascal3D+ release 1.1 / ObjectNet3D: ``Annotations/*.mat`` hold a MATLAB struct ``record`` with
  ``filename``, ``imgsize``, ``database`` and the struct array ``objects`` (``class``, ``bbox``,
  ``truncated``, ``occluded``, ``difficult``, ``cad_index``, ``anchors``, ``viewpoint`` with
  ``azimuth``/``azimuth_coarse``, ``elevation``/``elevation_coarse``, ``theta``, ``distance``,
  ``focal``, ``px``, ``py``, ``viewport``, ``error``, ``num_anchor``), as read by the ObjectNet3D
  toolbox (``yuxng/ObjectNet3D_toolbox``: ``show_pose_annotations.m``,
  ``VOCevaldetview_validation.m``) and the Pascal3D+ toolbox; written here with
  ``scipy.io.savemat``. ``CAD/<cls>.mat`` holds a struct array named after the class with
  ``vertices``, ``faces`` and one field per keypoint.
- ImageNet3D (``wufeim/imagenet3d`` README and ``preprocess_data.py``): ``<cat>/<id>.npz`` with
  ``annotations``, an object array of dicts (``azimuth``, ``elevation``, ``theta`` in radians,
  ``distance``, ``viewport``, ``focal``, ``px``, ``py``, ``principal``, ``bbox``, ``class``,
  ``cad_index``, ``object_status``, ``dense``, ``ignore``, ``height``, ``width``) and
  ``CAD/<cat>/<cad_index:02d>.off`` meshes.

The owners' camera, :func:`toolbox_project`, is ``project_3d.m`` of the ObjectNet3D toolbox (the
Pascal3D+ toolbox has the same function) written in numpy line by line; ImageNet3D's
``render_utils.proj2d`` is the same computation in radians with ``focal = 1``
(``P = diag(viewport, viewport, -1) [R, -R C]``). :func:`toolbox_rotation_opencv` is the OpenCV
rotation that projection implies, in the owners' z-up CAD frame.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import scipy.io

W_IMG, H_IMG = 320, 240
KP_NAMES = ("back_left", "back_right", "front_left", "front_right", "top_left", "top_right")
KP_CAD = np.array(  # keypoints in the z-up CAD frame, spread in all three axes
    [
        [-0.4, -0.3, -0.2],
        [0.4, -0.3, -0.2],
        [-0.4, 0.3, -0.1],
        [0.4, 0.3, 0.0],
        [-0.2, 0.1, 0.4],
        [0.3, -0.1, 0.35],
    ]
)
VIEWS = {  # category -> (azimuth, elevation, theta) in degrees of two identical-looking views
    "bottle": [(35.0, 12.0, 4.0), (125.0, 12.0, 4.0)],  # continuous symmetry: +90 deg azimuth
    "diningtable": [(200.0, 25.0, -6.0), (20.0, 25.0, -6.0)],  # 2-fold: +180 deg azimuth
    "car": [(300.0, 8.0, 3.0)],
}


def toolbox_project(
    x3d: np.ndarray,
    a: float,
    e: float,
    d: float,
    f: float,
    theta: float,
    principal: np.ndarray,
    viewport: float,
) -> np.ndarray:
    """``project_3d.m``: angles in degrees, MATLAB image coordinates out (N, 2)."""
    a, e, theta = a * math.pi / 180, e * math.pi / 180, theta * math.pi / 180
    C = np.array([d * math.cos(e) * math.sin(a), -d * math.cos(e) * math.cos(a), d * math.sin(e)])
    a, e = -a, -(math.pi / 2 - e)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, math.cos(e), -math.sin(e)], [0, math.sin(e), math.cos(e)]])
    R = Rx @ Rz
    M = viewport
    P = np.diag([M * f, M * f, -1.0]) @ np.hstack([R, (-R @ C)[:, None]])
    x = P @ np.hstack([x3d, np.ones((len(x3d), 1))]).T
    x = x[:2] / x[2]
    R2d = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    x = (R2d @ x).T
    x[:, 1] = -x[:, 1]
    return x + np.asarray(principal, dtype=np.float64)


def toolbox_rotation_opencv(a: float, e: float, theta: float) -> np.ndarray:
    """The OpenCV object-to-camera rotation ``project_3d.m`` implies (CAD frame, degrees).

    ``project_3d.m`` projects ``X = R (x - C)`` by ``(f M X_1 / -X_3, f M X_2 / -X_3)``, turns the
    result by ``R2d(theta)`` and flips its y, so an OpenCV camera (``u = px + f x / z``, y down)
    has ``x_cv = diag(1, -1, -1) [R2d(theta) 0; 0 1] R (x - C)``.
    """
    a, e, theta = a * math.pi / 180, e * math.pi / 180, theta * math.pi / 180
    a, e = -a, -(math.pi / 2 - e)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, math.cos(e), -math.sin(e)], [0, math.sin(e), math.cos(e)]])
    R3 = np.eye(3)
    R3[:2, :2] = [[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]]
    return np.diag([1.0, -1.0, -1.0]) @ R3 @ Rx @ Rz


def _image(path: Path, seed: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(0, 255, (H_IMG, W_IMG, 3), dtype=np.uint8))


def _struct_array(rows: list[dict]) -> np.ndarray:
    names = list(rows[0])
    arr = np.zeros((1, len(rows)), dtype=[(n, object) for n in names])
    for i, row in enumerate(rows):
        for n in names:
            arr[0, i][n] = row[n]
    return arr


def write_cad_mat(path: Path, category: str) -> None:
    """``CAD/<cls>.mat``: one model with a box of vertices and the keypoint fields."""
    path.parent.mkdir(parents=True, exist_ok=True)
    s = 0.5
    verts = np.array([[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s, s)])
    model = {"vertices": verts, "faces": np.array([[1.0, 2.0, 3.0]])}
    model.update({n: KP_CAD[i] for i, n in enumerate(KP_NAMES)})
    scipy.io.savemat(str(path), {category: _struct_array([model])})


def toolbox_object(
    cls: str, a: float, e: float, theta: float, d: float = 20.0, viewport: float = 3000.0
) -> tuple[dict, dict]:
    """One ``record.objects`` entry (keypoint anchors projected by ``project_3d.m``) and the
    truth the test compares against."""
    f = 1.0
    principal = np.array([W_IMG / 2 + 7.0, H_IMG / 2 - 5.0])
    uv = toolbox_project(KP_CAD, a, e, d, f, theta, principal, viewport)
    lo, hi = np.floor(uv.min(0)), np.ceil(uv.max(0))
    anchors = {n: {"location": uv[i], "status": 1.0} for i, n in enumerate(KP_NAMES)}
    viewpoint = {
        "azimuth_coarse": float(round(a)),
        "elevation_coarse": float(round(e)),
        "azimuth": a,
        "elevation": e,
        "distance": d,
        "focal": f,
        "px": principal[0],
        "py": principal[1],
        "theta": theta,
        "error": 0.0,
        "interval_azimuth": 0.0,
        "interval_elevation": 0.0,
        "num_anchor": float(len(KP_NAMES)),
        "viewport": viewport,
    }
    obj = {
        "class": cls,
        "view": "",
        "bbox": np.array([lo[0], lo[1], hi[0], hi[1]]),
        "bbox_text": "",
        "truncated": 0.0,
        "occluded": 1.0,
        "difficult": 0.0,
        "anchors": anchors,
        "viewpoint": viewpoint,
        "cad_index": 1.0,
    }
    truth = {
        "angles": (a, e, theta),
        "R_owner": toolbox_rotation_opencv(a, e, theta),
        "uv_matlab": uv,
        "category": cls,
    }
    return obj, truth


def write_record(path: Path, filename: str, objects: list[dict]) -> None:
    """``Annotations/<id>.mat`` with the struct ``record``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "filename": filename,
        "folder": "",
        "source": {"database": "ImageNet"},
        "imgsize": np.array([W_IMG, H_IMG, 3], np.float64),
        "database": "ImageNet",
        "objects": _struct_array(objects),
        "segmented": 0.0,
    }
    scipy.io.savemat(str(path), {"record": record})


def write_pascal3d(root: Path) -> dict[str, dict]:
    """``PASCAL3D+_release1.1``: one val image per view of :data:`VIEWS` (``<cls>_imagenet``)."""
    truths: dict[str, dict] = {}
    for cls, views in VIEWS.items():
        ids = []
        for n, (a, e, th) in enumerate(views):
            image_id = f"n0{n}_{cls}"
            obj, truth = toolbox_object(cls, a, e, th)
            write_record(
                root / "Annotations" / f"{cls}_imagenet" / f"{image_id}.mat",
                f"{image_id}.JPEG",
                [obj],
            )
            _image(root / "Images" / f"{cls}_imagenet" / f"{image_id}.JPEG", n)
            ids.append(image_id)
            truths[f"{cls}_{image_id}_00"] = truth
        (root / "Image_sets").mkdir(parents=True, exist_ok=True)
        (root / "Image_sets" / f"{cls}_imagenet_val.txt").write_text("\n".join(ids) + "\n")
        write_cad_mat(root / "CAD" / f"{cls}.mat", cls)
    return truths


def write_objectnet3d(root: Path) -> dict[str, dict]:
    """``ObjectNet3D``: one image holding every view of :data:`VIEWS` as objects, ``val.txt``."""
    objects, truths = [], {}
    image_id = "n03001627_1"
    for cls, views in VIEWS.items():
        for a, e, th in views:
            obj, truth = toolbox_object(cls, a, e, th)
            truths[f"{image_id}_{len(objects):02d}"] = truth
            objects.append(obj)
        write_cad_mat(root / "CAD" / "mat" / f"{cls}.mat", cls)
    write_record(root / "Annotations" / f"{image_id}.mat", f"{image_id}.JPEG", objects)
    _image(root / "Images" / f"{image_id}.JPEG", 0)
    (root / "Image_sets").mkdir(parents=True, exist_ok=True)
    (root / "Image_sets" / "val.txt").write_text(image_id + "\n")
    return truths


def write_off(path: Path, verts: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["OFF", f"{len(verts)} 1 0", *(f"{x} {y} {z}" for x, y, z in verts), "3 0 1 2"]
    path.write_text("\n".join(lines) + "\n")


def write_imagenet3d(root: Path) -> dict[str, dict]:
    """Release layout ``<cat>/<id>.JPEG + .npz``; one image per view; one extra object per image
    has ``ignore = 1`` (skipped by the release's preprocessing)."""
    truths: dict[str, dict] = {}
    for cls, views in VIEWS.items():
        write_off(root / "CAD" / cls / "01.off", KP_CAD)
        for n, (a, e, th) in enumerate(views):
            d, vp = 12.0, 1000.0
            px, py = W_IMG / 2 + 4.0, H_IMG / 2 + 3.0
            uv = toolbox_project(KP_CAD, a, e, d, 1.0, th, np.array([px, py]), vp)
            box = np.concatenate([uv.min(0), uv.max(0)])
            good = {
                "azimuth": math.radians(a),
                "elevation": math.radians(e),
                "theta": math.radians(th),
                "distance": d,
                "focal": 1.0,
                "viewport": vp,
                "px": px,
                "py": py,
                "principal": np.array([px, py]),
                "bbox": box,
                "class": cls,
                "cad_index": 1,
                "object_status": "status_partially",
                "dense": "dense_no",
                "ignore": 0,
                "height": np.uint16(H_IMG),
                "width": np.uint16(W_IMG),
            }
            annots = np.empty(2, dtype=object)
            annots[0], annots[1] = good, dict(good, ignore=1)
            sample = f"n0{n}_{cls}"
            (root / cls).mkdir(parents=True, exist_ok=True)
            np.savez(root / cls / f"{sample}.npz", annotations=annots)
            _image(root / cls / f"{sample}.JPEG", n)
            truths[f"{cls}_{sample}_00"] = {
                "angles": (a, e, th),
                "R_owner": toolbox_rotation_opencv(a, e, th),
                "uv_proj2d": uv,  # continuous pixels, as the release draws them
                "category": cls,
            }
    return truths


WRITERS = {
    "pascal3d": write_pascal3d,
    "objectnet3d": write_objectnet3d,
    "imagenet3d": write_imagenet3d,
}
