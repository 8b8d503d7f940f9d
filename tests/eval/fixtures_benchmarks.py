"""Writers of tiny benchmark fixtures in each benchmark's real on-disk format, from known geometry.

Each ``write_<benchmark>(root)`` builds one or two images with a known OpenCV camera (``K`` in
continuous pixels, ``R``, ``t`` object-to-camera), encodes the annotation the way the benchmark
stores it, and returns a :class:`Truth` per object key: the 3D points in the object frame and
where they really project in the original image. The encodings are written here independently of
the adapters (Pascal3D+'s toolbox camera model, a hand-rolled protobuf wire encoder, a raw
OpenEXR writer, scipy quaternions), so a test that re-projects through an adapter checks the
adapter's convention, not a copy of it. Each writer also plants one broken entry.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import scipy.io
from scipy.spatial.transform import Rotation

W_IMG, H_IMG = 320, 240


@dataclass
class Truth:
    """Known geometry of one fixture object.

    Attributes:
        points: (P, 3) points in the benchmark's object frame.
        uv: (P, 2) their true projections, continuous pixels of the original image.
        R: (3, 3) true OpenCV object-to-camera rotation.
        K: (3, 3) true intrinsics, continuous pixels.
        box: (4,) the annotated box (continuous pixels), where the benchmark has one.
        extra: anything else a test needs (scales, quaternions, ...).
    """

    points: np.ndarray
    uv: np.ndarray
    R: np.ndarray
    K: np.ndarray
    box: np.ndarray | None = None
    extra: dict | None = None


def _noise_image(path: Path, rng: np.random.Generator, w: int = W_IMG, h: int = H_IMG) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    cv2.imwrite(str(path), img)


def _project_cv(points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    x = points @ R.T + t
    h = x @ K.T
    return h[:, :2] / h[:, 2:3]


def _cube(size: float = 0.8) -> np.ndarray:
    s = size / 2
    return np.array(
        [[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s * 0.5, s * 0.5)], np.float64
    )


# ------------------------------------------------------------------ Pascal3D+ / ObjectNet3D


def pascal_toolbox_project(
    x3d: np.ndarray,
    a: float,
    e: float,
    d: float,
    f: float,
    theta: float,
    px: float,
    py: float,
    viewport: float,
) -> np.ndarray:
    """The Pascal3D+ toolbox projection (angles in radians), MATLAB 1-based pixel output."""
    C = np.array([d * math.cos(e) * math.sin(a), -d * math.cos(e) * math.cos(a), d * math.sin(e)])
    a_, e_ = -a, -(math.pi / 2 - e)
    Rz = np.array([[math.cos(a_), -math.sin(a_), 0], [math.sin(a_), math.cos(a_), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, math.cos(e_), -math.sin(e_)], [0, math.sin(e_), math.cos(e_)]])
    R = Rx @ Rz
    P = np.diag([viewport * f, viewport * f, -1.0]) @ np.hstack([R, (-R @ C)[:, None]])
    x = P @ np.vstack([x3d.T, np.ones(len(x3d))])
    x = x[:2] / x[2]
    R2d = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    x = (R2d @ x).T
    x[:, 1] *= -1
    return x + np.array([px, py])


_KP_NAMES = ("back_left", "back_right", "front_left", "front_right", "top_left", "top_right")
_KP_3D = np.array(
    [
        [-0.4, -0.3, -0.2],
        [0.4, -0.3, -0.2],
        [-0.4, 0.3, -0.1],
        [0.4, 0.3, 0.0],
        [-0.2, 0.1, 0.4],
        [0.3, -0.1, 0.35],
    ]
)


def _struct_array(rows: list[dict]) -> np.ndarray:
    names = list(rows[0])
    arr = np.zeros((1, len(rows)), dtype=[(n, object) for n in names])
    for i, row in enumerate(rows):
        for n in names:
            arr[0, i][n] = row[n]
    return arr


def _write_cad(path: Path, category: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    model = {"vertices": _cube(1.0), "faces": np.array([[1, 2, 3]], np.float64)}
    model.update({n: _KP_3D[i] for i, n in enumerate(_KP_NAMES)})
    scipy.io.savemat(str(path), {category: _struct_array([model])})


def _pascal_object(rng: np.random.Generator, cls: str, coarse: bool = False) -> tuple[dict, Truth]:
    a, e, th = rng.uniform(0, 360), rng.uniform(-20, 45), rng.uniform(-15, 15)
    d, f, vp = 30.0, 1.0, 3000.0
    px, py = W_IMG / 2 + rng.uniform(-20, 20), H_IMG / 2 + rng.uniform(-20, 20)
    uv_matlab = pascal_toolbox_project(
        _KP_3D, *np.deg2rad([a, e]), d, f, np.deg2rad(th), px, py, vp
    )
    lo, hi = np.floor(uv_matlab.min(0)), np.ceil(uv_matlab.max(0))
    anchors = {n: {"location": uv_matlab[i], "status": 1.0} for i, n in enumerate(_KP_NAMES)}
    viewpoint = {
        "azimuth_coarse": float(round(a)),
        "elevation_coarse": float(round(e)),
        "azimuth": a,
        "elevation": e,
        "distance": 0.0 if coarse else d,
        "focal": f,
        "px": px,
        "py": py,
        "theta": th,
        "error": 0.0,
        "interval_azimuth": 0.0,
        "interval_elevation": 0.0,
        "num_anchor": float(len(_KP_NAMES)),
        "viewport": vp,
    }
    obj = {
        "class": cls,
        "view": "Frontal",
        "bbox": np.array([lo[0], lo[1], hi[0], hi[1]]),
        "bbox_text": "",
        "truncated": 0.0,
        "occluded": 0.0,
        "difficult": 0.0,
        "anchors": anchors,
        "viewpoint": viewpoint,
        "cad_index": 1.0,
    }
    # Independent OpenCV form: the toolbox's continuous projection (-0.5) is the truth.
    truth = Truth(
        points=_KP_3D.copy(),
        uv=uv_matlab - 0.5,
        R=np.eye(3),
        K=np.eye(3),
        box=np.array([lo[0] - 1, lo[1] - 1, hi[0], hi[1]]),
        extra={"azimuth": a, "elevation": e, "theta": th},
    )
    return obj, truth


def _write_record(path: Path, filename: str, objects: list[dict]) -> None:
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


def write_pascal3d(root: Path, seed: int = 0) -> dict[str, Truth]:
    """``PASCAL3D+_release1.1`` with two ``car`` val images (one also has a coarse-only object)
    and one listed image whose annotation is corrupt."""
    rng = np.random.default_rng(seed)
    truths: dict[str, Truth] = {}
    ids = ["n02814533_101", "n02814533_102", "n02814533_999"]
    for n, image_id in enumerate(ids[:2]):
        obj, truth = _pascal_object(rng, "car")
        objects = [obj] + ([_pascal_object(rng, "car", coarse=True)[0]] if n == 1 else [])
        _write_record(
            root / "Annotations" / "car_imagenet" / f"{image_id}.mat", f"{image_id}.JPEG", objects
        )
        _noise_image(root / "Images" / "car_imagenet" / f"{image_id}.JPEG", rng)
        truths[f"car_{image_id}_00"] = truth
    bad = root / "Annotations" / "car_imagenet" / f"{ids[2]}.mat"
    bad.write_bytes(b"MATLAB 5.0 MAT-file, this is not a real one")
    (root / "Image_sets").mkdir(parents=True, exist_ok=True)
    (root / "Image_sets" / "car_imagenet_val.txt").write_text("\n".join(ids) + "\n")
    _write_cad(root / "CAD" / "car.mat", "car")
    return truths


def write_objectnet3d(root: Path, seed: int = 1) -> dict[str, Truth]:
    """``ObjectNet3D`` with one image holding a ``chair`` (Common3D) and a ``teapot`` (not), one
    image listed but missing its annotation, and no ``test.txt`` (falls back to ``val.txt``)."""
    rng = np.random.default_rng(seed)
    chair, truth = _pascal_object(rng, "chair")
    teapot, _ = _pascal_object(rng, "teapot")
    _write_record(root / "Annotations" / "n03001627_7.mat", "n03001627_7.JPEG", [chair, teapot])
    _noise_image(root / "Images" / "n03001627_7.JPEG", rng)
    (root / "Image_sets").mkdir(parents=True, exist_ok=True)
    (root / "Image_sets" / "val.txt").write_text("n03001627_7\nn03001627_8\n")
    _write_cad(root / "CAD" / "mat" / "chair.mat", "chair")
    return {"n03001627_7_00": truth}


# ------------------------------------------------------------------ ImageNet3D


def _opencv_from_angles(a: float, e: float, th: float) -> np.ndarray:
    """Object-to-camera OpenCV rotation of a Pascal3D+-style viewpoint, built from the camera
    centre and a look-at frame (independent of the Rz/Rx product used by the adapters)."""
    C = np.array([math.cos(e) * math.sin(a), -math.cos(e) * math.cos(a), math.sin(e)])
    forward = -C  # the camera looks at the origin
    up_world = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up_world)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R0 = np.stack([right, down, forward])  # rows: camera axes in object coordinates
    c, s = math.cos(th), math.sin(th)
    roll = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])  # theta turns the image (y down)
    return roll @ R0


def write_imagenet3d(root: Path, seed: int = 2) -> dict[str, Truth]:
    """Release layout ``<cat>/<id>.JPEG + .npz`` with a CAD ``.off``; one ``.npz`` is corrupt
    and one object is ``status_bad``."""
    rng = np.random.default_rng(seed)
    truths: dict[str, Truth] = {}
    verts = _cube(1.0) * np.array([1.0, 0.6, 0.8])
    cad = root / "CAD" / "bed" / "01.off"
    cad.parent.mkdir(parents=True, exist_ok=True)
    cad.write_text("OFF\n8 1 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in verts) + "3 0 1 2\n")
    for sample in ("n02818832_13", "n02818832_14"):
        a, e, th = rng.uniform(0, 2 * np.pi), rng.uniform(-0.3, 0.6), rng.uniform(-0.2, 0.2)
        d, f, vp = 12.0, 1.0, 1000.0
        px, py = W_IMG / 2 + rng.uniform(-10, 10), H_IMG / 2 + rng.uniform(-10, 10)
        R = _opencv_from_angles(a, e, th)
        K = np.array([[f * vp, 0, px], [0, f * vp, py], [0, 0, 1.0]])
        uv = _project_cv(verts, K, R, np.array([0, 0, d]))
        box = np.concatenate([uv.min(0), uv.max(0)])
        good = {
            "azimuth": a,
            "elevation": e,
            "theta": th,
            "distance": d,
            "focal": f,
            "viewport": vp,
            "px": px,
            "py": py,
            "principal": np.array([px, py]),
            "bbox": box,
            "class": "bed",
            "cad_index": 1,
            "object_status": "status_good",
            "dense": "dense_no",
            "height": np.uint16(H_IMG),
            "width": np.uint16(W_IMG),
        }
        bad = dict(good, object_status="status_bad")
        annots = np.empty(2, dtype=object)
        annots[0], annots[1] = good, bad
        (root / "bed").mkdir(parents=True, exist_ok=True)
        np.savez(root / "bed" / f"{sample}.npz", annotations=annots)
        _noise_image(root / "bed" / f"{sample}.JPEG", rng)
        truths[f"bed_{sample}_00"] = Truth(points=verts, uv=uv, R=R, K=K, box=box)
    (root / "bed" / "n02818832_15.npz").write_bytes(b"PK\x03\x04 truncated")
    return truths


# ------------------------------------------------------------------ REAL275 / Omni6DPose
# Written from the owners' code in their own files (fixtures_real275.py, fixtures_omni6dpose.py).


def _sibling(name: str):
    import importlib.util
    import sys

    if name not in sys.modules:  # --import-mode=importlib: load by path, not as a package
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def write_real275(root: Path, seed: int = 3) -> dict[str, Truth]:
    """See ``fixtures_real275.write_real275``."""
    return _sibling("fixtures_real275").write_real275(root, seed)


# ------------------------------------------------------------------ Omni6DPose


def write_exr(path: Path, plane: np.ndarray, zip_compression: bool = False) -> None:
    """A single-channel (``R``, FLOAT) scanline OpenEXR file, NONE or ZIP compressed."""
    H, W = plane.shape

    def attr(name: str, typ: str, value: bytes) -> bytes:
        return name.encode() + b"\0" + typ.encode() + b"\0" + struct.pack("<i", len(value)) + value

    chlist = b"R\0" + struct.pack("<iB3xii", 2, 0, 1, 1) + b"\0"
    compression = 3 if zip_compression else 0
    header = (
        b"".join(
            [
                attr("channels", "chlist", chlist),
                attr("compression", "compression", bytes([compression])),
                attr("dataWindow", "box2i", struct.pack("<4i", 0, 0, W - 1, H - 1)),
                attr("displayWindow", "box2i", struct.pack("<4i", 0, 0, W - 1, H - 1)),
                attr("lineOrder", "lineOrder", b"\0"),
                attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
                attr("screenWindowCenter", "v2f", struct.pack("<2f", 0, 0)),
                attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
            ]
        )
        + b"\0"
    )
    lines = 16 if zip_compression else 1
    chunks = []
    for y in range(0, H, lines):
        raw = plane[y : y + lines].astype("<f4").tobytes()
        if zip_compression:
            b = np.frombuffer(raw, np.uint8)
            inter = np.concatenate([b[0::2], b[1::2]]).astype(np.int32)
            pred = inter.copy()
            pred[1:] = (inter[1:] - inter[:-1] + 128) % 256
            raw = zlib.compress(pred.astype(np.uint8).tobytes())
        chunks.append(struct.pack("<ii", y, len(raw)) + raw)
    start = 8 + len(header) + 8 * len(chunks)
    offsets, pos = [], start
    for c in chunks:
        offsets.append(pos)
        pos += len(c)
    body = b"\x76\x2f\x31\x01" + struct.pack("<I", 2) + header
    body += struct.pack(f"<{len(offsets)}Q", *offsets) + b"".join(chunks)
    path.write_bytes(body)


def write_omni6dpose(root: Path, seed: int = 4) -> dict[str, Truth]:
    """See ``fixtures_omni6dpose.write_omni6dpose``."""
    return _sibling("fixtures_omni6dpose").write_omni6dpose(root, seed)


# ------------------------------------------------------------------ Objectron (protobuf wire)


def _varint(n: int) -> bytes:
    out = b""
    n &= (1 << 64) - 1
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out += bytes([b | 0x80])
        else:
            return out + bytes([b])


def _key(field: int, wire: int) -> bytes:
    return _varint(field << 3 | wire)


def _msg(field: int, payload: bytes) -> bytes:
    return _key(field, 2) + _varint(len(payload)) + payload


def _f32(field: int, v: float) -> bytes:
    return _key(field, 5) + struct.pack("<f", v)


def _i32(field: int, v: int) -> bytes:
    return _key(field, 0) + _varint(v)


def _packed_f32(field: int, values: np.ndarray) -> bytes:
    flat = np.asarray(values, np.float64).ravel()  # row-major, as the schema stores matrices
    return _msg(field, struct.pack(f"<{flat.size}f", *flat))


def _str(field: int, s: str) -> bytes:
    return _msg(field, s.encode())


_UNIT_BOX = np.array(
    [[0, 0, 0]] + [[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)],
    np.float64,
)
GL_TO_CV = np.diag([1.0, -1.0, -1.0])


def write_objectron(root: Path, seed: int = 5, frames: int = 3) -> dict[str, Truth]:
    """``annotations/cup/batch-1/0.pbdata`` + ``videos/cup/batch-1/0/video.MOV`` (``frames``
    frames, an orbiting ARKit camera), an index file, and a second listed sequence whose
    annotation is garbage."""
    rng = np.random.default_rng(seed)
    W, H = 192, 256  # portrait, as Objectron videos
    K = np.array([[220.0, 0, W / 2 + 3.0], [0, 220.0, H / 2 - 2.0], [0, 0, 1]])
    R_wo = Rotation.from_euler("y", 30, degrees=True).as_matrix()  # gravity-aligned box
    t_wo = np.array([0.1, 0.0, -0.05])
    scale = np.array([0.10, 0.14, 0.10])
    kp_obj = _UNIT_BOX * scale
    truths: dict[str, Truth] = {}
    frame_msgs = []
    video = root / "videos" / "cup" / "batch-1" / "0"
    video.mkdir(parents=True, exist_ok=True)
    writer = cv2.VideoWriter(str(video / "video.MOV"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (W, H))
    for i in range(frames):
        # ARKit camera: +y up, looks down -z; placed on a circle, looking at the box.
        ang = np.deg2rad(20 * i - 20)
        eye = np.array([0.6 * math.sin(ang), 0.3, 0.6 * math.cos(ang)]) + t_wo
        back = (eye - t_wo) / np.linalg.norm(eye - t_wo)  # camera +z points away from target
        right = np.cross([0.0, 1.0, 0.0], back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        R_wc = np.stack([right, up, back], axis=1)  # camera axes in world (columns)
        T_wc = np.eye(4)
        T_wc[:3, :3], T_wc[:3, 3] = R_wc, eye
        R_cam_obj_gl = R_wc.T @ R_wo
        t_cam_obj_gl = R_wc.T @ (t_wo - eye)
        kp_gl = kp_obj @ R_cam_obj_gl.T + t_cam_obj_gl
        uv = _project_cv(kp_gl @ GL_TO_CV.T, K, np.eye(3), np.zeros(3))
        keypoints = b"".join(
            _msg(
                2,
                _i32(1, j)
                + _msg(2, _f32(1, p[0]) + _f32(2, p[1]) + _f32(3, p[2]))
                + _msg(3, _f32(1, q[0] / W) + _f32(2, q[1] / H) + _f32(3, -p[2])),
            )
            for j, (p, q) in enumerate(zip(kp_gl, uv, strict=True))
        )
        obj_ann = _i32(1, 0) + keypoints + _f32(3, 1.0)
        view = np.linalg.inv(T_wc)
        camera = (
            _packed_f32(3, T_wc)
            + _i32(5, W)
            + _i32(6, H)
            + _packed_f32(7, K)
            + _packed_f32(8, np.eye(4))
            + _packed_f32(9, view)
        )
        frame_msgs.append(
            _msg(
                2,
                _i32(1, i)
                + _msg(2, obj_ann)
                + _msg(3, camera)
                + _key(4, 1)
                + struct.pack("<d", i / 30),
            )
        )
        writer.write(rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        truths[f"cup/batch-1/0_{i:05d}_0"] = Truth(
            points=kp_obj,
            uv=uv,
            R=GL_TO_CV @ R_cam_obj_gl,
            K=K,
            extra={"R_gl": R_cam_obj_gl},
        )
    writer.release()
    obj = (
        _i32(1, 0)
        + _str(2, "cup")
        + _i32(3, 1)
        + _packed_f32(4, R_wo)
        + _packed_f32(5, t_wo)
        + _packed_f32(6, scale)
        + b"".join(_msg(7, _f32(1, k[0]) + _f32(2, k[1]) + _f32(3, k[2])) for k in _UNIT_BOX)
        + _i32(8, 1)
    )
    sequence = _msg(1, obj) + b"".join(frame_msgs)
    ann = root / "annotations" / "cup" / "batch-1"
    ann.mkdir(parents=True, exist_ok=True)
    (ann / "0.pbdata").write_bytes(sequence)
    (ann / "1.pbdata").write_bytes(b"\xff\xff\xff garbage")
    (root / "index").mkdir(parents=True, exist_ok=True)
    (root / "index" / "cup_annotations_test").write_text("cup/batch-1/0\ncup/batch-1/1\n")
    return truths


WRITERS = {
    "pascal3d": write_pascal3d,
    "objectnet3d": write_objectnet3d,
    "imagenet3d": write_imagenet3d,
    "real275": write_real275,
    "omni6dpose": write_omni6dpose,
    "objectron": write_objectron,
}
