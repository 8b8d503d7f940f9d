"""A tiny Omni6DPose download (ROPE frames + object metadata) in the owners' format.

Written from the owners' API, Omni6DPose/Omni6DPoseAPI ``common/`` (the ``cutoop`` package):

- ``image_meta.py``: ``ImageMetaData`` (``objects``, ``camera``, ``scene_dataset``, ``env_param``,
  ``face_up``, ``concentrated``, ``comments``, ``runtime_seed``, ``baseline_dis``,
  ``emitter_dist_l``); ``objects`` is a dict whose keys start with the object's mask id
  (``mask_id=int(k.split("_")[0])``), values ``ObjectPoseInfo`` without ``mask_id``
  (``meta``, ``quaternion_wxyz``, ``translation``, ``is_valid``, ``id``, ``material``,
  ``world_quaternion_wxyz``, ``world_translation``); ``meta`` is ``ObjectMetaInfo`` (``oid``,
  ``class_name``, ``class_label``, ``instance_path``, ``scale``, ``is_background``,
  ``bbox_side_len``); ``camera`` is ``ViewInfo`` (a ``Pose``: ``quaternion``, ``translation``;
  ``intrinsics``, ``scene_obj_path``, ``background_image_path``, ``background_depth_path``,
  ``distances``, ``kind``).
- ``data_types.py``: quaternions scalar-first (``Pose.to_affine`` calls scipy's
  ``from_quat([q[1], q[2], q[3], q[0]])``), ``CameraIntrinsicsBase(fx, fy, cx, cy, width,
  height)`` with ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` on integer pixel centres
  (``transform.depth2xyz`` back-projects pixel indices), rescaled by ``w / width``.
- ``data_loader.py``: ``load_mask`` = ``cv2.imread(path, ANYCOLOR | ANYDEPTH)``, channel 2 if
  3-channel, then ``np.array(img * 255, dtype=np.uint8)``; so a mask pixel holds
  ``mask_id / 255``. The truncating ``uint8`` cast recovers every id only from FLOAT (float32)
  storage (from HALF it loses 131 of the 256 ids), so the masks here are FLOAT, in channels
  ``B``, ``G``, ``R`` (the order OpenEXR stores them), written by a raw OpenEXR encoder since
  this machine's OpenCV has no EXR codec.
- ``obj_meta.py``: ``ObjectMetaData(class_list, instance_dict)``, ``ObjectInfo(object_id,
  source, name, obj_path, tag, class_label, class_name, dimensions)``, ``ObjectTag(datatype,
  sceneChanger, symmetry, materialOptions, upAxis)``, ``rotation.SymLabel(any, x, y, z)`` with
  axis tags ``none``/``any``/``half``/``quarter``; the evaluation size is ``scale *
  dimensions`` (``eval_utils`` docs). The file lives at ``Meta/real_obj_meta.json`` beside
  ``ROPE`` (the repository README's layout).

Object ids and class names follow the dataset's ``<source>-<class>_<nnn>`` pattern; all values
are made up. Also planted: one invalid object and one frame whose meta.json is corrupt.
"""

from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

W_IMG, H_IMG = 320, 180  # stored images: half the intrinsics' 640 x 360
INTR = {"fx": 457.5, "fy": 457.1, "cx": 320.6, "cy": 181.7, "width": 640, "height": 360}


@dataclass
class Truth:
    """Known geometry of one fixture object (fields as ``fixtures_benchmarks.Truth``)."""

    points: np.ndarray
    uv: np.ndarray
    R: np.ndarray
    K: np.ndarray
    box: np.ndarray | None = None
    extra: dict | None = None


def sym(any_: bool = False, x: str = "none", y: str = "none", z: str = "none") -> dict:
    return {"any": any_, "x": x, "y": y, "z": z}


# oid -> (class name, class label, dimensions, symmetry label, our expected class)
INSTANCES = {
    "omniobject3d-bottle_001": ("bottle", 3, (0.07, 0.22, 0.07), sym(y="any"), 0),
    "omniobject3d-mug_002": ("mug", 9, (0.12, 0.09, 0.09), sym(), 1),
    "omniobject3d-box_003": ("box", 2, (0.10, 0.05, 0.15), sym(x="half", y="half", z="half"), 2),
    "google_scan-remote_control_004": ("remote_control", 12, (0.05, 0.02, 0.17), sym(z="half"), 1),
    "phocal-can_005": ("can", 4, (0.066, 0.12, 0.066), sym(x="half", y="any", z="half"), 0),
    "omniobject3d-toy_plant_006": ("toy plant", 20, (0.10, 0.16, 0.10), sym(y="quarter"), 4),
}
# frame -> [(mask id, oid, translation, scale, is_valid)]
FRAMES = {
    "000000": [
        (3, "omniobject3d-bottle_001", (-0.12, 0.00, 0.70), 1.0, True),
        (5, "omniobject3d-mug_002", (0.12, 0.02, 0.65), 1.0, True),
        (7, "omniobject3d-mug_002", (0.00, 0.20, 0.90), 1.0, False),
    ],
    "000001": [
        (2, "omniobject3d-box_003", (-0.15, -0.03, 0.80), 1.2, True),
        (9, "google_scan-remote_control_004", (0.00, -0.02, 0.75), 1.0, True),
        (4, "phocal-can_005", (0.15, -0.02, 0.70), 0.9, True),
        (11, "omniobject3d-toy_plant_006", (0.06, 0.22, 0.90), 1.0, True),
    ],
}


def write_exr_channels(path: Path, planes: dict[str, np.ndarray], zip_: bool = False) -> None:
    """A single-part scanline OpenEXR file of FLOAT channels, NONE or ZIP (16 lines) compressed.

    Follows the OpenEXR file layout: magic + version 2, a header of attributes (``channels``
    sorted by name, ``compression``, windows, ...), the chunk offset table, then per chunk its
    first line, its byte size and, per line, each channel's pixels; ZIP applies the byte
    split + delta predictor before zlib.
    """
    names = sorted(planes)
    H, W = planes[names[0]].shape

    def attr(name: str, typ: str, value: bytes) -> bytes:
        return name.encode() + b"\0" + typ.encode() + b"\0" + struct.pack("<i", len(value)) + value

    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", 2, 0, 1, 1) for n in names)
    header = b"".join(
        [
            attr("channels", "chlist", chlist + b"\0"),
            attr("compression", "compression", bytes([3 if zip_ else 0])),
            attr("dataWindow", "box2i", struct.pack("<4i", 0, 0, W - 1, H - 1)),
            attr("displayWindow", "box2i", struct.pack("<4i", 0, 0, W - 1, H - 1)),
            attr("lineOrder", "lineOrder", b"\0"),
            attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
            attr("screenWindowCenter", "v2f", struct.pack("<2f", 0, 0)),
            attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
        ]
    )
    header += b"\0"
    lines = 16 if zip_ else 1
    chunks = []
    for y in range(0, H, lines):
        rows = range(y, min(y + lines, H))
        raw = b"".join(planes[n][r].astype("<f4").tobytes() for r in rows for n in names)
        if zip_:
            b = np.frombuffer(raw, np.uint8)
            split = np.concatenate([b[0::2], b[1::2]]).astype(np.int32)
            pred = split.copy()
            pred[1:] = (split[1:] - split[:-1] + 128) % 256
            raw = zlib.compress(pred.astype(np.uint8).tobytes())
        chunks.append(struct.pack("<ii", y, len(raw)) + raw)
    pos = 8 + len(header) + 8 * len(chunks)
    offsets = []
    for c in chunks:
        offsets.append(pos)
        pos += len(c)
    body = b"\x76\x2f\x31\x01" + struct.pack("<I", 2) + header
    path.write_bytes(body + struct.pack(f"<{len(offsets)}Q", *offsets) + b"".join(chunks))


def object_meta() -> dict:
    """``Meta/real_obj_meta.json`` content (``ObjectMetaData``)."""
    classes: dict[str, dict] = {}
    instance_dict = {}
    for oid, (cname, label, dims, symmetry, _) in INSTANCES.items():
        classes.setdefault(cname, {"name": cname, "label": label, "instance_ids": [], "stat": {}})
        classes[cname]["instance_ids"].append(oid)
        instance_dict[oid] = {
            "object_id": oid,
            "source": oid.split("-")[0],
            "name": oid,
            "obj_path": f"{oid}/Aligned.obj",
            "tag": {
                "datatype": "test",
                "sceneChanger": False,
                "symmetry": symmetry,
                "materialOptions": ["raw"],
                "upAxis": ["y"],
            },
            "class_label": label,
            "class_name": cname,
            "dimensions": list(dims),
        }
    return {"class_list": list(classes.values()), "instance_dict": instance_dict}


def _object_entry(oid: str, q_wxyz, t, scale: float, valid: bool, index: int) -> dict:
    cname, label, dims, _, _ = INSTANCES[oid]
    return {
        "meta": {
            "oid": oid,
            "class_name": cname,
            "class_label": label,
            "instance_path": f"../PAM/obj_meshes/{oid}/Aligned.obj",
            "scale": [scale] * 3,
            "is_background": False,
            "bbox_side_len": (scale * np.asarray(dims)).tolist(),
        },
        "quaternion_wxyz": list(q_wxyz),
        "translation": list(t),
        "is_valid": valid,
        "id": index,
        "material": [],
        "world_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0],
        "world_translation": [0.0, 0.0, 0.0],
    }


def write_omni6dpose(root: Path, seed: int = 4) -> dict[str, Truth]:
    """``ROPE/000000/<frame>_{color.png,mask.exr,meta.json}`` + ``Meta/real_obj_meta.json``."""
    rng = np.random.default_rng(seed)
    scene = root / "ROPE" / "000000"
    scene.mkdir(parents=True, exist_ok=True)
    (root / "Meta").mkdir(parents=True, exist_ok=True)
    (root / "Meta" / "real_obj_meta.json").write_text(json.dumps(object_meta(), indent=1))
    s = W_IMG / INTR["width"]
    K = np.array(
        [
            [INTR["fx"] * s, 0, (INTR["cx"] + 0.5) * s],
            [0, INTR["fy"] * s, (INTR["cy"] + 0.5) * s],
            [0, 0, 1.0],
        ]
    )
    truths: dict[str, Truth] = {}
    for f_index, (frame, objs) in enumerate(FRAMES.items()):
        mask = np.zeros((H_IMG, W_IMG), np.float32)
        objects, drawn = {}, []
        for i, (mask_id, oid, t, scale, valid) in enumerate(objs):
            rot = Rotation.random(random_state=seed + 10 * f_index + i)
            x, y, z, w = rot.as_quat()  # scipy: scalar last
            objects[f"{mask_id}_{oid.split('-')[1]}"] = _object_entry(
                oid, (w, x, y, z), t, scale, valid, i + 1
            )
            size = scale * np.asarray(INSTANCES[oid][2])
            signs = np.array([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], float)
            corners = signs * size / 2
            cam = corners @ rot.as_matrix().T + np.asarray(t)
            uv = (cam @ K.T)[:, :2] / (cam @ K.T)[:, 2:]
            hull = cv2.convexHull(np.round(uv - 0.5).astype(np.int32))
            alone = np.zeros((H_IMG, W_IMG), np.uint8)
            cv2.fillConvexPoly(alone, hull, 1)
            cv2.fillConvexPoly(mask, hull, mask_id / 255.0)
            if valid:
                drawn.append((mask_id, oid, corners, uv, rot.as_matrix(), alone))
        ids = np.rint(mask.astype(np.float64) * 255).astype(int)
        for mask_id, oid, corners, uv, R, alone in drawn:
            assert np.array_equal(ids == mask_id, alone == 1), f"{frame}: {oid} is occluded"
            ys, xs = np.nonzero(ids == mask_id)
            truths[f"ROPE/000000/{frame}_{mask_id}"] = Truth(
                points=corners,
                uv=uv,
                R=R,
                K=K,
                box=np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64),
                extra={
                    "oid": oid,
                    "mask_id": mask_id,
                    "category": INSTANCES[oid][0],
                    "symmetry": INSTANCES[oid][4],
                },
            )
        meta = {
            "objects": objects,
            "camera": {
                "quaternion": [1.0, 0.0, 0.0, 0.0],
                "translation": [0.0, 0.0, 0.0],
                "intrinsics": dict(INTR),
                "scene_obj_path": "",
                "background_image_path": "",
                "background_depth_path": "",
                "distances": [],
                "kind": "real",
            },
            "scene_dataset": "ROPE",
            "env_param": {},
            "face_up": True,
            "concentrated": False,
            "comments": "",
            "runtime_seed": 0,
            "baseline_dis": 0,
            "emitter_dist_l": 0,
        }
        (scene / f"{frame}_meta.json").write_text(json.dumps(meta, indent=1))
        planes = {c: mask for c in "BGR"}
        write_exr_channels(scene / f"{frame}_mask.exr", planes, zip_=frame == "000001")
        img = rng.integers(0, 255, (H_IMG, W_IMG, 3), dtype=np.uint8)
        cv2.imwrite(str(scene / f"{frame}_color.png"), img)
    (scene / "000002_meta.json").write_text('{"objects": {"3_bottle_001": ')  # truncated
    cv2.imwrite(str(scene / "000002_color.png"), np.zeros((H_IMG, W_IMG, 3), np.uint8))
    return truths
