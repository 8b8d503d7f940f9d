"""Omni6DPose ROPE (real test set): ``*_meta.json`` poses, masks, per-object symmetry labels.

On-disk layout (``ROOT`` = the ``Omni6DPose`` folder holding ``ROPE`` and ``Meta``, or the
``ROPE`` folder itself with ``Meta`` beside it)::

    ROPE/<scene>/<frame>_color.png    RGB
    ROPE/<scene>/<frame>_mask.exr     instance mask: every channel holds ``mask_id / 255``
    ROPE/<scene>/<frame>_meta.json    per-frame metadata (below)
    Meta/real_obj_meta.json           per-object metadata of the ROPE objects (below)

These are the formats of the owners' API (``cutoop``: ``image_meta.ImageMetaData``,
``obj_meta.ObjectMetaData``, ``data_loader.Dataset.load_mask``):

- ``meta.json``: ``objects`` maps ``"<mask_id>_<name>"`` to ``{"meta": {"oid", "class_name",
  "class_label", "instance_path", "scale", "is_background", "bbox_side_len"},
  "quaternion_wxyz", "translation", "is_valid", "id", "material", "world_quaternion_wxyz",
  "world_translation"}`` (a list of such objects with a ``mask_id`` field is read too). The
  pose maps the centred object frame to the camera, an OpenCV ("cv space") camera, in metres;
  quaternions are scalar-first ``(w, x, y, z)``. ``camera.intrinsics`` holds ``fx, fy, cx, cy,
  width, height`` in pixels with pixel centres on integers (``+0.5`` here), rescaled where the
  stored image has another size.
- The mask: ``load_mask`` reads the EXR's third channel (OpenCV order, i.e. ``R``) and
  multiplies it by 255, so the pixels of object ``mask_id`` hold ``mask_id / 255``; here the
  product is rounded to the nearest integer. 0 and 255 are background.
- ``real_obj_meta.json``: ``instance_dict`` maps the object id (``meta.oid``) to ``{"object_id",
  "source", "name", "obj_path", "tag": {"datatype", "sceneChanger", "symmetry": {"any", "x",
  "y", "z"}, "materialOptions", "upAxis"}, "class_label", "class_name", "dimensions"}``.

The records are the ``is_valid`` objects that are not ``is_background``, are listed in the
object metadata and visible in the mask. The stored points are the corners of the box of side
``scale * dimensions`` (the owners' evaluation size). The symmetry class is the object's own
label mapped by :func:`symmetry_class`.

The mask is read with OpenCV when its build decodes OpenEXR, else with the small reader
:func:`read_exr_channel` (single-part scanline files, NONE/ZIPS/ZIP compression).
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix

from lightning_canon.data import crops
from lightning_canon.eval.benchmarks.common import (
    EntryFault,
    EvalRecord,
    box_corners,
)
from lightning_canon.eval.symmetry import normalize_category

__all__ = [
    "NAME",
    "Omni6DPoseAdapter",
    "find_object_meta",
    "read_exr_channel",
    "read_mask_ids",
    "symmetry_class",
    "symmetry_name",
]

NAME = "omni6dpose"
OBJECT_META = Path("Meta") / "real_obj_meta.json"
BACKGROUND_IDS = (0, 255)
_AXIS_TAGS = ("none", "any", "half", "quarter")


def symmetry_name(label: dict[str, Any]) -> str:
    """The owners' name of a symmetry label ``{"any", "x", "y", "z"}`` (``cutoop`` ``SymLabel``).

    Each axis tag is ``none``, ``any`` (free rotation about it), ``half`` (180 deg) or
    ``quarter`` (90 deg). Names: ``any``, ``cube``, ``box``, ``none``, ``{x,y,z}-flip``,
    ``{x,y,z}-square-tube``, ``{x,y,z}-square-pyramid``, ``{x,y,z}-cylinder``, ``{x,y,z}-cone``.

    Raises:
        ValueError: a tag outside the four above.
    """
    tags = {a: str(label[a]) for a in "xyz"}
    if any(v not in _AXIS_TAGS for v in tags.values()):
        raise ValueError(f"symmetry tags must be in {_AXIS_TAGS}, got {tags}")
    axes = {tag: [a for a in "xyz" if tags[a] == tag] for tag in _AXIS_TAGS[1:]}
    n_any, n_half, n_quarter = (len(axes[t]) for t in ("any", "half", "quarter"))
    if bool(label["any"]) or n_any > 1 or (n_any and n_quarter):
        return "any"
    if n_any:
        return f"{axes['any'][0]}-{'cylinder' if n_half else 'cone'}"
    if n_quarter > 1:
        return "cube"
    if n_quarter:
        return f"{axes['quarter'][0]}-square-{'tube' if n_half else 'pyramid'}"
    if n_half > 1:
        return "box"
    return f"{axes['half'][0]}-flip" if n_half else "none"


def symmetry_class(label: dict[str, Any]) -> int:
    """Our yaw-symmetry class (about the object's +y, its up axis) of an owners' symmetry label.

    The class is the largest of ours whose rotations all belong to the label's group: its ``y``
    tag gives it (``any`` -> 0, ``quarter`` -> 4, ``half`` -> 2, ``none`` -> 1), and a label
    named ``any`` gives 0. So the error we score is never below the owners' symmetric error and
    equals it for ``none``, ``y-cone``, ``y-flip`` and ``y-square-pyramid``; symmetries about
    x or z alone (``x-flip``, ``z-cone``, ...) are scored as asymmetric.
    """
    if symmetry_name(label) == "any":
        return 0
    return {"any": 0, "quarter": 4, "half": 2, "none": 1}[str(label["y"])]


def find_object_meta(root: Path) -> Path:
    """``Meta/real_obj_meta.json`` in ``root`` or beside it.

    Raises:
        FileNotFoundError: in neither place.
    """
    root = Path(root)
    for path in (root / OBJECT_META, root.parent / OBJECT_META):
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"no Omni6DPose object metadata {OBJECT_META} in {root} or {root.parent} "
        "(it ships with the dataset's Meta folder)"
    )


_EXR_DTYPES = {0: ("<u4", 4), 1: ("<f2", 2), 2: ("<f4", 4)}
_EXR_LINES = {0: 1, 2: 1, 3: 16}  # compression -> scanlines per chunk (NONE, ZIPS, ZIP)


def _unzip_exr(data: bytes, expected: int) -> bytes:
    raw = np.frombuffer(zlib.decompress(data), np.uint8).astype(np.int32)
    # undo the predictor t[i] = d[i] - d[i-1] + 128 (mod 256), then the byte interleaving
    pred = (np.cumsum(np.concatenate([[raw[0]], raw[1:] - 128])) % 256).astype(np.uint8)
    half = (len(pred) + 1) // 2
    out = np.empty_like(pred)
    out[0::2], out[1::2] = pred[:half], pred[half:]
    if len(out) != expected:
        raise ValueError(f"EXR chunk decompressed to {len(out)} bytes, expected {expected}")
    return out.tobytes()


def read_exr_channel(path: Path, prefer: tuple[str, ...] = ("R", "Y", "V")) -> np.ndarray:
    """First preferred channel of a single-part scanline OpenEXR file as float64 (H, W).

    Supports NONE, ZIPS and ZIP compression and UINT/HALF/FLOAT channels (what renderers write
    for instance masks); anything else raises ``ValueError``. Not ``cv2.imread``: OpenCV reads EXR
    only when built with OpenEXR and with ``OPENCV_IO_ENABLE_OPENEXR=1`` set before ``import
    cv2``, and the ``opencv-python-headless`` wheels this project installs are built without it
    (``cv2.getBuildInformation()`` lists ``OpenEXR: NO``; ``imread`` returns None).
    """
    buf = Path(path).read_bytes()
    if buf[:4] != b"\x76\x2f\x31\x01":
        raise ValueError("not an OpenEXR file")
    if buf[5] & 0x1E:  # tiled, long names, deep or multi-part
        raise ValueError("only single-part scanline EXR files are supported")
    pos, header = 8, {}
    while buf[pos] != 0:
        end = buf.index(b"\0", pos)
        name = buf[pos:end].decode()
        tend = buf.index(b"\0", end + 1)
        (size,) = struct.unpack_from("<i", buf, tend + 1)
        header[name] = buf[tend + 5 : tend + 5 + size]
        pos = tend + 5 + size
    pos += 1
    channels, c = [], 0
    chl = header["channels"]
    while chl[c] != 0:
        end = chl.index(b"\0", c)
        ptype, _, xs, ys = struct.unpack_from("<iB3xii", chl, end + 1)
        channels.append((chl[c:end].decode(), ptype))
        c = end + 17
    compression = header["compression"][0]
    if compression not in _EXR_LINES:
        raise ValueError(f"EXR compression {compression} is not supported")
    x0, y0, x1, y1 = struct.unpack("<4i", header["dataWindow"])
    W, H = x1 - x0 + 1, y1 - y0 + 1
    lines = _EXR_LINES[compression]
    n_chunks = (H + lines - 1) // lines
    offsets = struct.unpack_from(f"<{n_chunks}Q", buf, pos)
    planes = {name: np.zeros((H, W)) for name, _ in channels}
    for off in offsets:
        y, size = struct.unpack_from("<ii", buf, off)
        data = buf[off + 8 : off + 8 + size]
        n_rows = min(lines, y1 - y + 1)
        expected = n_rows * W * sum(_EXR_DTYPES[p][1] for _, p in channels)
        if compression != 0 and size < expected:
            data = _unzip_exr(data, expected)
        p = 0
        for r in range(n_rows):
            for name, ptype in channels:
                dt, nb = _EXR_DTYPES[ptype]
                planes[name][y - y0 + r] = np.frombuffer(data, dt, W, p)
                p += W * nb
    for name in prefer:
        if name in planes:
            return planes[name]
    return planes[channels[0][0]]


def read_mask_ids(path: Path) -> np.ndarray:
    """Object ids of an Omni6DPose mask EXR: ``rint(channel * 255)`` as int64 (H, W).

    The channel is the third in OpenCV's order (``R``), as the owners' ``load_mask`` reads it.

    Raises:
        EntryFault: ``missing_mask`` / ``unreadable_mask``.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise EntryFault("missing_mask", str(path))
    img = cv2.imread(str(path), cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH)  # None without EXR
    if img is not None:
        plane = img[..., 2] if img.ndim == 3 else img
    else:
        try:
            plane = read_exr_channel(path, prefer=("R", "Y", "V"))
        except (ValueError, KeyError, struct.error, zlib.error, IndexError) as err:
            raise EntryFault("unreadable_mask", f"{path}: {err}") from err
    return np.rint(np.asarray(plane, np.float64) * 255).astype(np.int64)


class Omni6DPoseAdapter:
    """Omni6DPose ROPE frames (one record per valid object).

    Args:
        object_meta: the object metadata file; None looks for ``Meta/real_obj_meta.json`` in
            the root or beside it (:func:`find_object_meta`).
    """

    name = NAME
    symmetry_per_object = True  # classes come from each object's label, not the category table

    def __init__(self, object_meta: str | Path | None = None) -> None:
        self.object_meta = None if object_meta is None else Path(object_meta)
        self._instances: dict[Path, dict[str, dict[str, Any]]] = {}

    @staticmethod
    def _frames_root(root: Path) -> Path:
        return root / "ROPE" if (root / "ROPE").is_dir() else root

    def _instance_dict(self, root: Path) -> dict[str, dict[str, Any]]:
        """``instance_dict`` of the object metadata, read once per file."""
        path = self.object_meta or find_object_meta(self._frames_root(Path(root)))
        if path not in self._instances:
            try:
                self._instances[path] = dict(json.loads(path.read_text())["instance_dict"])
            except (OSError, ValueError, KeyError, TypeError) as err:
                raise FileNotFoundError(
                    f"unreadable Omni6DPose object metadata {path}: {err}"
                ) from err
        return self._instances[path]

    def entries(self, root: Path, split: str) -> list[str]:
        """``*_meta.json`` paths relative to ``root``, without the ``_meta.json`` suffix."""
        root = Path(root)
        frames = self._frames_root(root)
        found = sorted(frames.rglob("*_meta.json"))
        if not found:
            raise FileNotFoundError(f"no Omni6DPose *_meta.json under {frames}")
        self._instance_dict(root)  # fail before any frame is read
        return [str(p.relative_to(root))[: -len("_meta.json")] for p in found]

    def load(self, root: Path, entry: str, split: str) -> list[EvalRecord | EntryFault]:
        """Records of one frame."""
        instances = self._instance_dict(Path(root))
        prefix = str(Path(root) / entry)
        try:
            meta = json.loads(Path(f"{prefix}_meta.json").read_text())
            intr = meta["camera"]["intrinsics"]
            objects = meta["objects"]
            if isinstance(objects, dict):  # "<mask_id>_<name>" keys, as ImageMetaData reads them
                objects = [dict(o, mask_id=int(str(k).split("_")[0])) for k, o in objects.items()]
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise EntryFault("unreadable_annotation", f"{prefix}_meta.json: {err}") from err
        color = Path(f"{prefix}_color.png")
        if not color.is_file():
            raise EntryFault("missing_image", str(color))
        mask_ids = read_mask_ids(Path(f"{prefix}_mask.exr"))
        H, W = mask_ids.shape
        sx, sy = W / float(intr["width"]), H / float(intr["height"])
        K = np.array(
            [
                [float(intr["fx"]) * sx, 0.0, (float(intr["cx"]) + 0.5) * sx],
                [0.0, float(intr["fy"]) * sy, (float(intr["cy"]) + 0.5) * sy],
                [0.0, 0.0, 1.0],
            ]
        )
        out: list[EvalRecord | EntryFault] = []
        for obj in objects:
            name = f"{obj.get('mask_id', '?')}_{obj.get('meta', {}).get('oid', '')}"
            try:
                info = obj["meta"]
                mask_id = int(obj["mask_id"])
                if not obj["is_valid"] or info.get("is_background", False):
                    raise EntryFault("invalid_object", f"{entry} {name}")
                if mask_id in BACKGROUND_IDS:
                    raise EntryFault("invalid_object", f"{entry} {name}: background mask id")
                if info["oid"] not in instances:
                    raise EntryFault("unknown_object", f"{entry} {name}: not in object metadata")
                described = instances[info["oid"]]
                label = described["tag"]["symmetry"]
                symmetry = symmetry_class(label)
                q = np.asarray(obj["quaternion_wxyz"], dtype=np.float64).reshape(4)
                # normalised here, so a zero quaternion gives NaN (a bad rotation), not identity
                q = torch.from_numpy(q / np.linalg.norm(q))
                R = quaternion_to_rotation_matrix(q).numpy()
                t = np.asarray(obj["translation"], dtype=np.float64).reshape(3)
                size = np.asarray(info["scale"], np.float64) * np.asarray(
                    described["dimensions"], np.float64
                )
                mask = mask_ids == mask_id
                if not mask.any():
                    raise EntryFault("empty_mask", "the object mask has no pixel")
                box = crops.mask_box(mask, threshold=0)
                category = normalize_category(str(info["class_name"]))
            except EntryFault as fault:
                out.append(fault)
                continue
            except (KeyError, ValueError, TypeError, AttributeError) as err:
                out.append(EntryFault("unreadable_annotation", f"{entry} {name}: {err}"))
                continue
            out.append(
                EvalRecord(
                    key=f"{entry}_{mask_id}",
                    category=category,
                    source=NAME,
                    split=split,
                    box=box,
                    K=K,
                    R_gt=R,
                    t_gt=t,
                    symmetry=symmetry,
                    image_path=color,
                    mask=mask.astype(np.uint8) * 255,
                    points=box_corners(size),
                    extra={"oid": str(info["oid"]), "symmetry_label": symmetry_name(label)},
                )
            )
        return out
