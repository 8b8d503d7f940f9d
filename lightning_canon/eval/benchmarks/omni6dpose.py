"""Omni6DPose ROPE (real test set): ``*_meta.json`` poses, boxes from the instance masks.

On-disk layout (``ROOT = ROPE``; any folder depth)::

    <scene>/<frame>_color.png    RGB
    <scene>/<frame>_mask.exr     instance mask: pixel value = the object's ``mask_id``
    <scene>/<frame>_meta.json    per-frame metadata (below)

``meta.json`` (the ``cutoop`` ``ImageMetaData`` format): ``objects`` maps ``"<mask_id>_<name>"``
to ``{"meta": {"oid", "class_name", "class_label", "scale", "is_background",
"bbox_side_len", ...}, "quaternion_wxyz", "translation", "is_valid", ...}``; the pose maps the
centred object frame to the camera, which is an OpenCV ("cv space") camera.
``camera.intrinsics`` holds ``fx, fy, cx, cy, width, height`` in pixels (pixel centres on
integers: ``+0.5`` here; rescaled if the stored image has another size). Quaternions are
scalar-first ``(w, x, y, z)``. Objects that are not ``is_valid``, marked ``is_background`` or
absent from the mask are skipped. The stored points are the corners ``+-bbox_side_len / 2``.

The mask is read with OpenCV when its build has OpenEXR enabled, else with the small reader
:func:`read_exr_channel` (single-part scanline files, NONE/ZIPS/ZIP compression); a
``<frame>_mask.png`` is accepted as well.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from lightning_canon.eval.benchmarks.common import (
    EntryFault,
    EvalRecord,
    box_corners,
    box_from_mask,
)
from lightning_canon.eval.symmetry import normalize_category, symmetry_of

__all__ = ["NAME", "Omni6DPoseAdapter", "quaternion_wxyz_to_matrix", "read_exr_channel"]

NAME = "omni6dpose"


def quaternion_wxyz_to_matrix(q: Any) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` (normalised here) -> rotation matrix (3, 3)."""
    w, x, y, z = np.asarray(q, dtype=np.float64).reshape(4) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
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
    for instance masks); anything else raises ``ValueError``.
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


def _read_mask(prefix: str) -> np.ndarray:
    import cv2

    exr, png = Path(f"{prefix}_mask.exr"), Path(f"{prefix}_mask.png")
    if exr.is_file():
        img = cv2.imread(str(exr), cv2.IMREAD_UNCHANGED)  # None without OpenEXR support
        if img is not None:
            return np.rint(img[..., 2] if img.ndim == 3 else img).astype(np.int64)
        try:
            return np.rint(read_exr_channel(exr)).astype(np.int64)
        except (ValueError, KeyError, struct.error, zlib.error, IndexError) as err:
            raise EntryFault("unreadable_mask", f"{exr}: {err}") from err
    if png.is_file():
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        if img is not None:
            return (img[..., 0] if img.ndim == 3 else img).astype(np.int64)
    raise EntryFault("missing_mask", f"{prefix}_mask.exr")


class Omni6DPoseAdapter:
    """Omni6DPose ROPE frames (one record per valid object)."""

    name = NAME

    def entries(self, root: Path, split: str) -> list[str]:
        """``*_meta.json`` paths relative to ``root``, without the ``_meta.json`` suffix."""
        root = Path(root)
        found = sorted(root.rglob("*_meta.json"))
        if not found:
            raise FileNotFoundError(f"no Omni6DPose *_meta.json under {root}")
        return [str(p.relative_to(root))[: -len("_meta.json")] for p in found]

    def load(self, root: Path, entry: str, split: str) -> list[EvalRecord | EntryFault]:
        """Records of one frame."""
        prefix = str(Path(root) / entry)
        try:
            meta = json.loads(Path(f"{prefix}_meta.json").read_text())
            intr = meta["camera"]["intrinsics"]
            objects = meta["objects"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise EntryFault("unreadable_annotation", f"{prefix}_meta.json: {err}") from err
        color = Path(f"{prefix}_color.png")
        if not color.is_file():
            raise EntryFault("missing_image", str(color))
        mask_ids = _read_mask(prefix)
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
        items = objects.items() if isinstance(objects, dict) else enumerate(objects)
        for name, obj in items:
            try:
                info = obj.get("meta", {})
                if not obj.get("is_valid", True) or info.get("is_background", False):
                    raise EntryFault("invalid_object", f"{entry} {name}")
                mask_id = int(obj.get("mask_id", str(name).split("_")[0]))
                R = quaternion_wxyz_to_matrix(obj["quaternion_wxyz"])
                t = np.asarray(obj["translation"], dtype=np.float64).reshape(3)
                mask = mask_ids == mask_id
                box = box_from_mask(mask)
                category = normalize_category(str(info["class_name"]))
            except EntryFault as fault:
                out.append(fault)
                continue
            except (KeyError, ValueError, TypeError) as err:
                out.append(EntryFault("unreadable_annotation", f"{entry} {name}: {err}"))
                continue
            side = info.get("bbox_side_len")
            out.append(
                EvalRecord(
                    key=f"{entry}_{name}",
                    category=category,
                    source=NAME,
                    split=split,
                    box=box,
                    K=K,
                    R_gt=R,
                    t_gt=t,
                    symmetry=symmetry_of(category, default=1),
                    image_path=color,
                    mask=mask.astype(np.uint8) * 255,
                    points=None if side is None else box_corners(np.asarray(side, np.float64)),
                    extra={"oid": info.get("oid", "")},
                )
            )
        return out
