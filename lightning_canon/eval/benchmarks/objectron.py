"""Objectron: annotation protobufs + videos -> OpenCV object-to-camera poses per sampled frame.

On-disk layout (``ROOT`` as downloaded)::

    annotations/<class>/batch-<i>/<j>.pbdata   a serialized ``Sequence`` message
    videos/<class>/batch-<i>/<j>/video.MOV     the frames
    index/<class>_annotations_{train,test}     optional: "<class>/batch-<i>/<j>" per line

Schema facts used (``objectron/schema/annotation_data.proto``, ``object.proto``,
``a_r_capture_metadata.proto``; field numbers are the wire format): ``Sequence {objects = 1,
frame_annotations = 2}``; ``Object {id = 1, category = 2, rotation = 4 (3x3 row-major, world),
translation = 5, scale = 6, keypoints = 7 (KeyPoint {x, y, z} in the unit box: centre then 8
corners +-0.5)}``; ``FrameAnnotation {frame_id = 1, annotations = 2, camera = 3 (ARCamera),
timestamp = 4}``; ``ObjectAnnotation {object_id = 1, keypoints = 2 (AnnotatedKeyPoint {id,
point_3d = 2 in the camera frame (metres), point_2d = 3 normalised to [0, 1] from the top-left
corner, with depth}), visibility = 3}``; ``ARCamera {transform = 3, image_resolution_width = 5,
image_resolution_height = 6, intrinsics = 7, projection_matrix = 8, view_matrix = 9}``.

The camera frame is ARKit's (OpenGL: +x right, +y up, looking down -z). The object's metric
keypoints are ``scale * keypoint`` in its own frame (the box in the world is ``rotation * scale *
keypoints + translation``), so the per-frame pose is the rigid fit of those to ``point_3d``
(exact for an annotation), then flipped to OpenCV with ``diag(1, -1, -1)``. ``K`` of the decoded
frame is fitted to the annotation itself (``point_2d * (W, H)`` against the OpenCV-projected
``point_3d``), which also absorbs a 90-degree difference between the stored video orientation and
ARKit's sensor orientation (as a camera roll applied to ``R`` and ``t``); the fit's residual is
kept in ``extra["k_fit_px"]`` and entries above 1 px are reported as faults. The box is the
projected 3D box, clipped to the frame.

Objects kept: every annotated object of every ``frame_stride``-th annotated frame. The paper
scores instead OrientAnything V2's Objectron test crops (:mod:`.objectron_oa2`,
``python -m data_prep.benchmarks objectron --objectron-source oa2``).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lightning_canon.eval.benchmarks.common import (
    EntryFault,
    EvalRecord,
    flip_opengl_to_opencv,
)
from lightning_canon.eval.symmetry import normalize_category, symmetry_of
from lightning_canon.geometry.wahba import kabsch

__all__ = ["NAME", "ObjectronAdapter", "fit_intrinsics", "messages"]

NAME = "objectron"
DEFAULT_FRAME_STRIDE = 30
MAX_K_RESIDUAL_PX = 1.0

# One message a line: "field number type", a message type by its name, "*" for repeated (the
# enum ``Object.type`` reads as the varint int32 it is on the wire).
_SCHEMA = """
NormalizedPoint2D: x 1 float, y 2 float, depth 3 float
Point3D: x 1 float, y 2 float, z 3 float
AnnotatedKeyPoint: id 1 int32, point_3d 2 Point3D, point_2d 3 NormalizedPoint2D
ObjectAnnotation: object_id 1 int32, keypoints 2 AnnotatedKeyPoint*, visibility 3 float
ARCamera: transform 3 float*, image_resolution_width 5 int32, image_resolution_height 6 int32,
    intrinsics 7 float*, projection_matrix 8 float*, view_matrix 9 float*
FrameAnnotation: frame_id 1 int32, annotations 2 ObjectAnnotation*, camera 3 ARCamera,
    timestamp 4 double, plane_center 5 float*, plane_normal 6 float*
KeyPoint: x 1 float, y 2 float, z 3 float, confidence_radius 4 float, name 5 string, hidden 6 bool
Object: id 1 int32, category 2 string, type 3 int32, rotation 4 float*, translation 5 float*,
    scale 6 float*, keypoints 7 KeyPoint*, method 8 int32
Sequence: objects 1 Object*, frame_annotations 2 FrameAnnotation*
"""
_PACKAGE = "lightning_canon.objectron"


@functools.lru_cache(maxsize=1)
def messages() -> dict[str, Any]:
    """Message classes wire-compatible with Objectron's schema (built in a private pool)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fdp = descriptor_pb2.FileDescriptorProto(
        name="lightning_canon_objectron.proto", package=_PACKAGE, syntax="proto3"
    )
    Field = descriptor_pb2.FieldDescriptorProto
    names = []
    for line in _SCHEMA.replace(",\n    ", ", ").strip().splitlines():
        msg_name, fields = line.split(": ")
        msg = fdp.message_type.add(name=msg_name)
        names.append(msg_name)
        for spec in fields.split(", "):
            name, number, kind = spec.split()
            label = Field.LABEL_REPEATED if kind.endswith("*") else Field.LABEL_OPTIONAL
            kind = kind.rstrip("*")
            f = msg.field.add(name=name, number=int(number), label=label)
            if kind[0].isupper():
                f.type, f.type_name = Field.TYPE_MESSAGE, f".{_PACKAGE}.{kind}"
            else:
                f.type = Field.Type.Value(f"TYPE_{kind.upper()}")
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return {
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{_PACKAGE}.{name}"))
        for name in names
    }


def fit_intrinsics(x_cam: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Fit ``uv ~ K @ Rz @ x_cam`` (pinhole ``K``, ``Rz`` a camera roll by a multiple of 90 deg).

    Args:
        x_cam: (N, 3) points in an OpenCV camera frame (z > 0), N >= 3.
        uv: (N, 2) their pixels.

    Returns:
        ``(K (3, 3), Rz (3, 3), rms residual in pixels)``.
    """
    xy = x_cam[:, :2] / x_cam[:, 2:3]
    best = None
    for k in range(4):
        c, s = np.round(np.cos(k * np.pi / 2)), np.round(np.sin(k * np.pi / 2))
        P = np.array([[c, -s], [s, c]])
        q = xy @ P.T
        K = np.eye(3)
        res = []
        for axis in range(2):
            A = np.stack([q[:, axis], np.ones(len(q))], 1)
            (f, c0), *_ = np.linalg.lstsq(A, uv[:, axis], rcond=None)
            K[axis, axis], K[axis, 2] = f, c0
            res.append(uv[:, axis] - A @ np.array([f, c0]))
        rms = float(np.sqrt(np.mean(np.square(res))))
        if K[0, 0] > 0 and K[1, 1] > 0 and (best is None or rms < best[2]):
            Rz = np.eye(3)
            Rz[:2, :2] = P
            best = (K, Rz, rms)
    if best is None:
        raise EntryFault("bad_intrinsics", "no pinhole camera fits the keypoints")
    return best


def _read_frames(video: Path, wanted: set[int]) -> dict[int, np.ndarray]:
    import cv2

    if not video.is_file():
        raise EntryFault("missing_video", str(video))
    cap = cv2.VideoCapture(str(video))
    frames: dict[int, np.ndarray] = {}
    index, last = 0, max(wanted) if wanted else -1
    try:
        while index <= last:
            ok, frame = cap.read()
            if not ok:
                break
            if index in wanted:
                frames[index] = np.ascontiguousarray(frame[..., ::-1])
            index += 1
    finally:
        cap.release()
    if not frames and wanted:
        raise EntryFault("unreadable_video", str(video))
    return frames


class ObjectronAdapter:
    """Objectron sequences; every ``frame_stride``-th annotated frame becomes one record per object.

    Args:
        frame_stride: keep annotated frames ``0, stride, 2 stride, ...`` of each sequence.
    """

    name = NAME

    def __init__(self, frame_stride: int = DEFAULT_FRAME_STRIDE) -> None:
        self.frame_stride = max(1, int(frame_stride))

    def entries(self, root: Path, split: str) -> list[str]:
        """Sequence ids ``"<class>/batch-<i>/<j>"``."""
        root = Path(root)
        out: list[str] = []
        for index in sorted((root / "index").glob(f"*_annotations_{split}")):
            out += [s.strip() for s in index.read_text().splitlines() if s.strip()]
        if not out:
            found = sorted((root / "annotations").rglob("*.pbdata"))
            out = [str(p.relative_to(root / "annotations"))[: -len(".pbdata")] for p in found]
        if not out:
            raise FileNotFoundError(f"no Objectron annotations under {root}")
        return sorted(set(out))

    def load(self, root: Path, entry: str, split: str) -> list[EvalRecord | EntryFault]:
        """Records of the sampled frames of one sequence."""
        root = Path(root)
        path = root / "annotations" / f"{entry}.pbdata"
        if not path.is_file():
            raise EntryFault("missing_annotation", str(path))
        seq = messages()["Sequence"]()
        try:
            seq.ParseFromString(path.read_bytes())
        except Exception as err:  # google.protobuf.message.DecodeError and friends
            raise EntryFault("unreadable_annotation", f"{path}: {err}") from err
        objects = {o.id: o for o in seq.objects}
        chosen = list(seq.frame_annotations)[:: self.frame_stride]
        frames = _read_frames(root / "videos" / entry / "video.MOV", {f.frame_id for f in chosen})
        out: list[EvalRecord | EntryFault] = []
        for fa in chosen:
            for ann in fa.annotations:
                try:
                    out.append(self._record(entry, split, fa, ann, objects, frames))
                except EntryFault as fault:
                    out.append(fault)
        return out

    def _record(
        self,
        entry: str,
        split: str,
        fa: Any,
        ann: Any,
        objects: dict[int, Any],
        frames: dict[int, np.ndarray],
    ) -> EvalRecord:
        if fa.frame_id not in frames:
            raise EntryFault("missing_frame", f"{entry} frame {fa.frame_id}")
        obj = objects.get(ann.object_id)
        if obj is None:
            raise EntryFault("unknown_object", f"{entry} object {ann.object_id}")
        image = frames[fa.frame_id]
        H, W = image.shape[:2]
        scale = np.asarray(obj.scale, dtype=np.float64)
        kp_obj = np.array([[k.x, k.y, k.z] for k in obj.keypoints], dtype=np.float64)
        if scale.size != 3 or len(kp_obj) < 4 or len(ann.keypoints) != len(kp_obj):
            raise EntryFault("bad_keypoints", f"{entry} frame {fa.frame_id}")
        kp_obj = kp_obj * scale
        kp_gl = np.array([[k.point_3d.x, k.point_3d.y, k.point_3d.z] for k in ann.keypoints])
        uv = np.array([[k.point_2d.x * W, k.point_2d.y * H] for k in ann.keypoints])
        fit = kabsch(torch.from_numpy(kp_obj)[None], torch.from_numpy(kp_gl)[None])
        R_gl, t_gl = fit.R[0].numpy(), fit.t[0].numpy()
        R, t = flip_opengl_to_opencv(R_gl, t_gl)
        x_cv = kp_obj @ R.T + t
        if np.any(x_cv[:, 2] <= 0):
            raise EntryFault("behind_camera", f"{entry} frame {fa.frame_id}")
        K, Rz, rms = fit_intrinsics(x_cv, uv)
        if rms > MAX_K_RESIDUAL_PX:
            raise EntryFault("inconsistent_keypoints", f"{entry} frame {fa.frame_id}: {rms:.2f} px")
        R, t = Rz @ R, Rz @ t
        lo = np.clip(uv.min(0), 0, [W, H])
        hi = np.clip(uv.max(0), 0, [W, H])
        category = normalize_category(obj.category)
        return EvalRecord(
            key=f"{entry}_{fa.frame_id:05d}_{ann.object_id}",
            category=category,
            source=NAME,
            split=split,
            box=np.concatenate([lo, hi]),
            K=K,
            R_gt=R,
            t_gt=t,
            symmetry=symmetry_of(category, default=1),
            image=image,
            points=kp_obj,
            points_2d=uv,
            extra={"k_fit_px": rms, "visibility": float(ann.visibility)},
        )
