"""Reader of the on-disk uCO3D layout, and the one camera adapter out of its conventions.

Layout, as defined by its owner (facebookresearch/uco3d: ``uco3d/dataset_utils/orm_types.py``,
``orm_utils.py``, ``uco3d_dataset.py``, ``uco3d_frame_data_builder.py`` and the README)::

    ROOT/metadata.sqlite                    tables frame_annots, sequence_annots
    ROOT/set_lists/set_lists_<name>.sqlite  table set_lists(frame_number, sequence_name, subset)
    ROOT/<super_category>/<category>/<sequence>/rgb_video.mp4
                                               mask_video.mkv
                                               segmented_point_cloud.ply

The columns read (:data:`FRAME_COLUMNS`, :data:`SEQUENCE_COLUMNS`) are checked when the file is
opened: a missing one is a :class:`MetadataError`. Array columns are the owner's
``TupleTypeFactory`` blobs (:func:`decode_blob`). Cameras are PyTorch3D row-vector cameras in
isotropic NDC, ``X_cam = X_world @ R + T`` (+X left, +Y up); :func:`pytorch3d_ndc_to_opencv`
is the only place converted from. The 12 distortion coefficients are OpenCV's, in OpenCV's
order (:data:`DISTORTION_ORDER`). Frames live in the videos only, at ``frame_timestamp``
seconds (:class:`VideoReader`). Pixels are continuous, centres at integer + 0.5; OpenCV's image
functions put them on integers, so intrinsics shift by half a pixel on the way into ``cv2``.
Details and sources: docs/uco3d.md.
"""

from __future__ import annotations

import math
import os
import sqlite3
import struct
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import trimesh

__all__ = [
    "DISTORTION_ORDER",
    "FRAME_TABLE",
    "SEQUENCE_TABLE",
    "SET_LISTS_TABLE",
    "FRAME_COLUMNS",
    "SEQUENCE_COLUMNS",
    "SET_LIST_COLUMNS",
    "FrameAnnotation",
    "MetadataError",
    "SequenceAnnotation",
    "SequenceFault",
    "SetListIndex",
    "UCO3DMetadata",
    "SEEK_BACKOFF",
    "VideoReader",
    "decode_blob",
    "distort_normalized",
    "encode_blob",
    "keyframe_indices",
    "open_capture",
    "plan_reads",
    "opencv_to_pytorch3d_ndc",
    "pytorch3d_ndc_to_opencv",
    "read_ply_points",
    "check_columns",
    "check_set_list",
    "safe_join",
    "seek_cost",
    "set_list_path",
    "undistort_pixels",
    "undistortion_maps",
    "write_ply_points",
]

FRAME_TABLE = "frame_annots"
SEQUENCE_TABLE = "sequence_annots"
SET_LISTS_TABLE = "set_lists"
DISTORTION_ORDER = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4")

FRAME_COLUMNS = tuple(
    """
    sequence_name frame_number frame_timestamp _image_size _mask_mass _viewpoint_R _viewpoint_T
    _viewpoint_focal_length _viewpoint_principal_point _viewpoint_colmap_distortion_coeffs
    _viewpoint_intrinsics_format
    """.split()
)
SEQUENCE_COLUMNS = tuple(
    """
    sequence_name category super_category _video_path _mask_video_path
    _segmented_point_cloud_path _alignment_R _alignment_T _alignment_scale
    """.split()
)
SET_LIST_COLUMNS = ("sequence_name", "frame_number", "subset")


class MetadataError(Exception):
    """The metadata or a set list is unreadable as a whole (a missing table or column, a broken
    sqlite file): nothing can be converted, so the converter stops instead of skipping."""


class SequenceFault(Exception):
    """A sequence cannot be converted; the converter skips it and reports ``kind`` and the text.

    Args:
        kind: short machine-readable class of the fault ("missing_point_cloud", "missing_video",
            "unreadable_frame", "empty_mask", "bad_annotation", "unsafe_path", ...).
        message: human-readable detail.
    """

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message


# ----------------------------------------------------------------------------------- blobs


def decode_blob(blob: bytes | None, count: int, kind: str = "f") -> np.ndarray | None:
    """Unpack an array blob of uCO3D's ``TupleTypeFactory`` into a flat array of ``count`` values.

    Args:
        blob: the column value (``None`` for SQL NULL).
        count: expected number of values (9 for a 3x3 rotation, 12 for the distortion, ...).
        kind: ``"f"`` (float32) for float columns, ``"i"`` (int32) for int columns.

    Returns:
        ``None`` for NULL, else the values (float64 for ``"f"``, int64 for ``"i"``).

    Raises:
        SequenceFault: ``bad_annotation`` if the blob is not ``4 * count`` bytes.
    """
    if blob is None:
        return None
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise SequenceFault("bad_annotation", f"expected a blob of {count} values, got {blob!r}")
    blob = bytes(blob)
    if len(blob) != 4 * count:
        raise SequenceFault("bad_annotation", f"blob of {len(blob)} bytes for {count} values")
    values = struct.unpack("<" + kind * count, blob)
    return np.asarray(values, dtype=np.float64 if kind == "f" else np.int64)


def encode_blob(values: np.ndarray | list | tuple, kind: str = "f") -> bytes:
    """Pack values the way uCO3D stores them (row-major, float32 ``"f"`` or int32 ``"i"``)."""
    flat = np.asarray(values).reshape(-1).tolist()
    return struct.pack("<" + kind * len(flat), *flat)


# ------------------------------------------------------------------------------ annotations


@dataclass(frozen=True)
class FrameAnnotation:
    """One ``frame_annots`` row, decoded (PyTorch3D conventions, as stored).

    Attributes:
        frame_number: 0-based number of the frame in its sequence.
        timestamp: seconds from the video start.
        image_size_hw: (H, W) of the original frame.
        mask_mass: soft foreground pixel count (may be None).
        R: (3, 3) PyTorch3D rotation, ``X_cam = X_world @ R + T``.
        T: (3,) PyTorch3D translation.
        focal_length: (2,) NDC focal length.
        principal_point: (2,) NDC principal point.
        distortion: (12,) OpenCV-order distortion coefficients (zeros if NULL).
        intrinsics_format: the stored format tag (uCO3D's loader ignores it; see module doc).
    """

    frame_number: int
    timestamp: float
    image_size_hw: tuple[int, int]
    mask_mass: float | None
    R: np.ndarray
    T: np.ndarray
    focal_length: np.ndarray
    principal_point: np.ndarray
    distortion: np.ndarray
    intrinsics_format: str | None


@dataclass(frozen=True)
class SequenceAnnotation:
    """The ``sequence_annots`` columns the converter needs.

    Attributes:
        sequence_name: the sequence's unique name (untrusted text: never a path by itself).
        category: LVIS category.
        super_category: super-category.
        video_path, mask_video_path, segmented_point_cloud_path: relative to the dataset root.
        alignment_R: (3, 3) row-vector ``R_a`` (``_alignment_R``) or None.
        alignment_T: (3,) ``T_a`` (``_alignment_T``) or None.
        alignment_scale: ``s`` (``_alignment_scale``) or None.
    """

    sequence_name: str
    category: str | None
    super_category: str | None
    video_path: str | None
    mask_video_path: str | None
    segmented_point_cloud_path: str | None
    alignment_R: np.ndarray | None
    alignment_T: np.ndarray | None
    alignment_scale: float | None


def _connect_read_only(path: Path, what: str) -> sqlite3.Connection:
    if not path.is_file():
        raise MetadataError(f"no {what} at {path}")
    try:
        db = sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)
        db.execute("SELECT name FROM sqlite_master LIMIT 1").fetchall()
    except sqlite3.Error as e:
        raise MetadataError(f"{what} {path} is not a readable sqlite file: {e}") from e
    return db


def check_columns(
    db: sqlite3.Connection, table: str, columns: tuple[str, ...], where: Path
) -> None:
    """Raise :class:`MetadataError` naming ``table`` or its columns absent from ``db``."""
    present = {str(r[1]).lower() for r in db.execute(f"PRAGMA table_info({table})")}
    if not present:
        raise MetadataError(f"{where.name} has no table {table!r} (not the uCO3D schema)")
    missing = [c for c in columns if c.lower() not in present]
    if missing:
        raise MetadataError(
            f"{where.name} table {table!r} lacks column(s) {', '.join(missing)} "
            "(not the uCO3D schema of facebookresearch/uco3d orm_types.py)"
        )


class UCO3DMetadata:
    """Read-only access to ``metadata.sqlite`` by sequence name (one connection per process).

    Args:
        path: the ``metadata.sqlite`` file.

    Raises:
        MetadataError: the file is missing or unreadable, or a table or column read here is
            absent (checked once, on opening).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._db = _connect_read_only(self.path, "uCO3D metadata")
        check_columns(self._db, SEQUENCE_TABLE, SEQUENCE_COLUMNS, self.path)
        check_columns(self._db, FRAME_TABLE, FRAME_COLUMNS, self.path)

    def close(self) -> None:
        self._db.close()

    def _query(self, sql: str, args: tuple) -> list[tuple]:
        try:
            return self._db.execute(sql, args).fetchall()
        except sqlite3.Error as e:  # the file itself is broken: every sequence would fail
            raise MetadataError(f"{self.path.name}: {type(e).__name__}: {e}") from e

    def sequence(self, name: str) -> SequenceAnnotation:
        """The sequence row; raises :class:`SequenceFault` if absent or malformed."""
        rows = self._query(
            f"SELECT {', '.join(SEQUENCE_COLUMNS)} FROM {SEQUENCE_TABLE} WHERE sequence_name = ?",
            (name,),
        )
        if not rows:
            raise SequenceFault("bad_annotation", f"no {SEQUENCE_TABLE} row")
        d = dict(zip(SEQUENCE_COLUMNS, rows[0], strict=True))
        rot = decode_blob(d["_alignment_R"], 9)
        trans = decode_blob(d["_alignment_T"], 3)
        scale = d["_alignment_scale"]
        return SequenceAnnotation(
            sequence_name=d["sequence_name"],
            category=d["category"],
            super_category=d["super_category"],
            video_path=d["_video_path"],
            mask_video_path=d["_mask_video_path"],
            segmented_point_cloud_path=d["_segmented_point_cloud_path"],
            alignment_R=None if rot is None else rot.reshape(3, 3),
            alignment_T=trans,
            alignment_scale=None if scale is None else float(scale),
        )

    def frames(self, name: str) -> list[FrameAnnotation]:
        """All annotated frames of a sequence with a camera, sorted by (timestamp, number)."""
        rows = self._query(
            f"SELECT {', '.join(FRAME_COLUMNS)} FROM {FRAME_TABLE} WHERE sequence_name = ?",
            (name,),
        )
        frames = []
        for row in rows:
            d = dict(zip(FRAME_COLUMNS, row, strict=True))
            if d["_viewpoint_R"] is None or d["frame_timestamp"] is None:
                continue  # no camera or no timestamp: unusable, as in the uCO3D loader
            size = decode_blob(d["_image_size"], 2, "i")
            dist = decode_blob(d["_viewpoint_colmap_distortion_coeffs"], 12)
            focal = decode_blob(d["_viewpoint_focal_length"], 2)
            pp = decode_blob(d["_viewpoint_principal_point"], 2)
            T = decode_blob(d["_viewpoint_T"], 3)
            if size is None or focal is None or pp is None or T is None:
                raise SequenceFault(
                    "bad_annotation", f"frame {d['frame_number']}: camera or size is NULL"
                )
            frames.append(
                FrameAnnotation(
                    frame_number=int(d["frame_number"]),
                    timestamp=float(d["frame_timestamp"]),
                    image_size_hw=(int(size[0]), int(size[1])),
                    mask_mass=None if d["_mask_mass"] is None else float(d["_mask_mass"]),
                    R=decode_blob(d["_viewpoint_R"], 9).reshape(3, 3),
                    T=T,
                    focal_length=focal,
                    principal_point=pp,
                    distortion=np.zeros(12) if dist is None else dist,
                    intrinsics_format=d["_viewpoint_intrinsics_format"],
                )
            )
        frames.sort(key=lambda f: (f.timestamp, f.frame_number))
        return frames


def set_list_path(root: str | os.PathLike, set_list: str) -> Path:
    """``ROOT/set_lists/set_lists_<set_list>.sqlite`` (``set_list`` must be a plain name)."""
    if not set_list or any(c in set_list for c in "/\\") or set_list.startswith("."):
        raise ValueError(f"set list name must be a plain name, got {set_list!r}")
    return Path(root) / "set_lists" / f"set_lists_{set_list}.sqlite"


def check_set_list(set_list_file: Path, subset: str) -> None:
    """Raise :class:`MetadataError` unless ``set_list_file`` is a set list holding ``subset``.

    The error names the subsets the file does hold. (The ``subset`` column has no index in the
    release, so an absent subset costs one scan of the table.)
    """
    db = _connect_read_only(set_list_file, "set list")
    try:
        check_columns(db, SET_LISTS_TABLE, SET_LIST_COLUMNS, set_list_file)
        query = f"SELECT 1 FROM {SET_LISTS_TABLE} WHERE subset = ? LIMIT 1"
        if db.execute(query, (subset,)).fetchone() is None:
            rows = db.execute(f"SELECT DISTINCT subset FROM {SET_LISTS_TABLE}").fetchall()
            have = ", ".join(sorted(str(r[0]) for r in rows)) or "none"
            raise MetadataError(
                f"subset {subset!r} is not in {set_list_file.name} (it has: {have})"
            )
    except sqlite3.Error as e:
        raise MetadataError(f"{set_list_file.name}: {type(e).__name__}: {e}") from e
    finally:
        db.close()


class SetListIndex:
    """The frames of one subset of a set list, copied into an indexed sqlite file.

    The uCO3D set-list table has no index; looking a sequence up in it scans ~34M rows. The
    subset's ``(sequence_name, frame_number)`` pairs are therefore copied once into
    ``index_path`` (under the output folder, or a local stage folder when the output is a URL)
    with an index on ``sequence_name``; a finished copy is reused by later (resumed) runs and by
    the other parts of a conversion. Building is safe when several processes race to build it.

    Args:
        set_list_file: ``set_lists_<name>.sqlite``.
        subset: e.g. ``"train"``.
        index_path: where the indexed copy lives.
    """

    def __init__(self, set_list_file: Path, subset: str, index_path: Path) -> None:
        self.index_path = index_path
        if not index_path.is_file():
            self._build(set_list_file, subset, index_path)
        self._db = _connect_read_only(index_path, "set-list index")

    @staticmethod
    def _build(set_list_file: Path, subset: str, index_path: Path) -> None:
        _connect_read_only(set_list_file, "set list").close()
        # A unique temporary name: processes racing to build the same index (the parts of one
        # conversion on several machines) each build their own copy and rename it; the last
        # rename wins and every copy is the same.
        token = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        partial = index_path.with_name(f"{index_path.name}.{token}.partial")
        db = sqlite3.connect(partial)
        try:
            db.execute("ATTACH DATABASE ? AS src", (f"file:{set_list_file.resolve()}?mode=ro",))
            db.execute(
                "CREATE TABLE frames AS SELECT sequence_name, frame_number "
                f"FROM src.{SET_LISTS_TABLE} WHERE subset = ?",
                (subset,),
            )
            db.execute("CREATE INDEX frames_by_sequence ON frames(sequence_name)")
            db.commit()
            db.execute("DETACH DATABASE src")
        except sqlite3.Error as e:
            raise MetadataError(f"{set_list_file.name}: {type(e).__name__}: {e}") from e
        except BaseException:
            db.close()
            partial.unlink(missing_ok=True)
            raise
        db.close()
        os.replace(partial, index_path)

    def sequence_names(self) -> list[str]:
        """Sorted (by code point) distinct names of the subset's sequences."""
        rows = self._db.execute("SELECT DISTINCT sequence_name FROM frames").fetchall()
        return sorted(str(r[0]) for r in rows)

    def frame_numbers(self, name: str) -> set[int]:
        rows = self._db.execute(
            "SELECT frame_number FROM frames WHERE sequence_name = ?", (name,)
        ).fetchall()
        return {int(r[0]) for r in rows}

    def close(self) -> None:
        self._db.close()


def safe_join(root: str | os.PathLike, relative: str | None, what: str) -> Path:
    """``root / relative`` if it stays inside ``root``; otherwise a :class:`SequenceFault`.

    Paths come from the metadata, i.e. from data; a crafted ``../../x`` or absolute path must not
    reach outside the dataset (reading) -- and nothing derived from it is ever written.
    """
    if not relative:
        raise SequenceFault(f"missing_{what}", "no path in the metadata")
    root_resolved = Path(root).resolve()
    path = (root_resolved / relative).resolve()
    if os.path.isabs(relative) or not path.is_relative_to(root_resolved):
        raise SequenceFault("unsafe_path", f"{what} path {relative!r} leaves the dataset root")
    return path


# --------------------------------------------------------------------------------- cameras


def pytorch3d_ndc_to_opencv(
    R: np.ndarray,
    T: np.ndarray,
    focal_length: np.ndarray,
    principal_point: np.ndarray,
    image_size_hw: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """THE adapter: PyTorch3D row-vector isotropic-NDC camera -> OpenCV column-vector camera.

    PyTorch3D: ``X_cam = X_world @ R + T`` (+X left, +Y up). OpenCV flips x and y:
    ``R_cam_world = diag(-1, -1, 1) @ R.T`` (R with columns 0, 1 negated, transposed),
    ``t_cam_world = (-T0, -T1, T2)``. Intrinsics with ``s = min(W, H) / 2``:
    ``f_px = f_ndc * s``, ``c_px = (W / 2, H / 2) - p_ndc * s`` (continuous pixels, centres +0.5).

    Args:
        R: (3, 3) PyTorch3D rotation.
        T: (3,) PyTorch3D translation.
        focal_length: (2,) NDC focal length (fx, fy).
        principal_point: (2,) NDC principal point (px, py).
        image_size_hw: (H, W) of the image the NDC refers to.

    Returns:
        ``(R_cam_world (3, 3), t_cam_world (3,), K (3, 3))`` in float64.
    """
    R = np.asarray(R, np.float64).reshape(3, 3)
    T = np.asarray(T, np.float64).reshape(3)
    H, W = image_size_hw
    flip = np.diag([-1.0, -1.0, 1.0])
    R_cv = flip @ R.T
    t_cv = flip @ T
    s = min(W, H) / 2.0
    f = np.asarray(focal_length, np.float64).reshape(2) * s
    c = np.array([W / 2.0, H / 2.0]) - np.asarray(principal_point, np.float64).reshape(2) * s
    K = np.array([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]])
    return R_cv, t_cv, K


def opencv_to_pytorch3d_ndc(
    R_cam_world: np.ndarray, t_cam_world: np.ndarray, K: np.ndarray, image_size_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`pytorch3d_ndc_to_opencv` (used by the fixture and the round-trip test).

    Returns:
        ``(R (3, 3), T (3,), focal_length (2,), principal_point (2,))`` in PyTorch3D NDC.
    """
    H, W = image_size_hw
    flip = np.diag([-1.0, -1.0, 1.0])
    R = (flip @ np.asarray(R_cam_world, np.float64)).T
    T = flip @ np.asarray(t_cam_world, np.float64).reshape(3)
    s = min(W, H) / 2.0
    K = np.asarray(K, np.float64)
    focal = np.array([K[0, 0], K[1, 1]]) / s
    pp = (np.array([W / 2.0, H / 2.0]) - K[:2, 2]) / s
    return R, T, focal, pp


# ------------------------------------------------------------------------------ distortion


def distort_normalized(xy: np.ndarray, D: np.ndarray) -> np.ndarray:
    """OpenCV's rational + thin-prism model on normalised coordinates (x, y) = (X/Z, Y/Z).

    With ``r2 = x^2 + y^2`` and ``D = (k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4)``::

        radial = (1 + k1 r2 + k2 r2^2 + k3 r2^3) / (1 + k4 r2 + k5 r2^2 + k6 r2^3)
        x_d = x radial + 2 p1 x y + p2 (r2 + 2 x^2) + s1 r2 + s2 r2^2
        y_d = y radial + p1 (r2 + 2 y^2) + 2 p2 x y + s3 r2 + s4 r2^2

    Args:
        xy: (..., 2) undistorted normalised coordinates.
        D: (12,) coefficients (shorter vectors are zero-padded, as in OpenCV).

    Returns:
        (..., 2) distorted normalised coordinates.
    """
    d = np.zeros(12)
    d[: len(D)] = np.asarray(D, np.float64).reshape(-1)
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r2 * r2
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r2 * r2
    return np.stack([xd, yd], axis=-1)


def _cv_intrinsics(K: np.ndarray) -> np.ndarray:
    """Continuous-pixel K -> OpenCV's integer-centre K (principal point minus half a pixel)."""
    K_cv = np.array(K, np.float64, copy=True)
    K_cv[0, 2] -= 0.5
    K_cv[1, 2] -= 0.5
    return K_cv


def undistort_pixels(uv: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Distorted continuous pixels -> the pixels of the same rays in the pinhole camera ``K``.

    Args:
        uv: (N, 2) pixels of the original (distorted) frame, continuous coordinates.
        K: (3, 3) intrinsics of the frame (continuous).
        D: (12,) distortion.

    Returns:
        (N, 2) continuous pixels of the undistorted image with the same ``K``.
    """
    import cv2

    K_cv = _cv_intrinsics(K)
    pts = (np.asarray(uv, np.float64).reshape(-1, 1, 2) - 0.5).astype(np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    D = np.asarray(D, np.float64)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4; OpenCV 5 folded it into undistortPoints
        out = cv2.undistortPointsIter(pts, K_cv, D, None, K_cv, criteria)
    else:
        out = cv2.undistortPoints(pts, K_cv, D, R=None, P=K_cv, criteria=criteria)
    return out.reshape(-1, 2) + 0.5


def undistortion_maps(
    K_src: np.ndarray, D: np.ndarray, K_out: np.ndarray, out_size_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps producing a distortion-free ``K_out`` image from a distorted source.

    For every output pixel the ray through ``K_out`` is distorted with ``D`` and projected with
    ``K_src``; crop, resize and undistortion thus happen in one resampling. Outside the source
    the maps point off-image (remap with a constant border to mark them invalid).

    Args:
        K_src: (3, 3) intrinsics of the source image (continuous).
        D: (12,) distortion coefficients of the source.
        K_out: (3, 3) intrinsics of the wanted undistorted output (continuous).
        out_size_hw: (H, W) of the output.

    Returns:
        ``(map_x, map_y)``: float32 (H, W) source pixel indices (OpenCV integer-centre).
    """
    import cv2

    H, W = out_size_hw
    map_x, map_y = cv2.initUndistortRectifyMap(
        _cv_intrinsics(K_src),
        np.asarray(D, np.float64),
        None,
        _cv_intrinsics(K_out),
        (W, H),
        cv2.CV_32FC1,
    )
    return map_x, map_y


# ----------------------------------------------------------------------------------- video

#: OpenCV's seek (``cv2.CAP_PROP_POS_FRAMES``/``_MSEC``) lands on the keyframe at or before
#: ``target - 16`` and decodes forward from there (``CvCapture_FFMPEG::seek``).
SEEK_BACKOFF = 16


def open_capture(path: Path, threads: int = 1) -> Any:
    """``cv2.VideoCapture`` on the FFmpeg backend with at most ``threads`` decoding threads.

    FFmpeg's decoder otherwise starts one thread per core in every capture, so ``W`` converter
    workers on a ``W``-core machine would run ``W x W`` threads. ``cv2.CAP_PROP_N_THREADS`` is an
    open-time parameter of the FFmpeg backend (OpenCV >= 4.8); where the installed OpenCV lacks
    it the capture is opened without the cap. ``threads <= 0`` keeps FFmpeg's default.
    """
    import cv2

    params: list[int] = []
    if threads > 0 and hasattr(cv2, "CAP_PROP_N_THREADS"):
        params = [cv2.CAP_PROP_N_THREADS, int(threads)]
    return cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, params)


def keyframe_indices(path: Path) -> np.ndarray:
    """Indices of the keyframes of a video, from its packets alone (no decoding).

    Reads the stream in OpenCV's raw mode (``CAP_PROP_FORMAT = -1``), where ``read`` returns
    the next encoded packet and ``CAP_PROP_LRF_HAS_KEY_FRAME`` says whether it holds a keyframe.
    Packet ``i`` is taken as frame ``i``: in decode order a keyframe of a closed GOP comes after
    exactly the frames shown before it. Empty when the OpenCV build cannot tell (then every gap
    is decoded forward and no frame is preferred).
    """
    import cv2

    if not hasattr(cv2, "CAP_PROP_LRF_HAS_KEY_FRAME"):
        return np.arange(0)
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_FORMAT, -1])
    keys = []
    try:
        i = 0
        while cap.grab():
            if cap.get(cv2.CAP_PROP_LRF_HAS_KEY_FRAME):
                keys.append(i)
            i += 1
    finally:
        cap.release()
    return np.asarray(keys, np.int64)


def seek_cost(frames: np.ndarray, keyframes: np.ndarray) -> np.ndarray:
    """Frames decoded to reach each of ``frames`` by a seek: ``n - k + 1``, ``k`` the last
    keyframe at or before ``n - SEEK_BACKOFF`` (zeros when the keyframes are unknown).

    >>> seek_cost(np.array([10, 16, 61, 100]), np.array([0, 45, 90]))
    array([11, 17, 17, 56])
    """
    frames = np.asarray(frames, np.int64)
    if len(keyframes) == 0:
        return np.zeros(len(frames), np.int64)
    j = np.searchsorted(keyframes, frames - SEEK_BACKOFF, side="right") - 1
    k = np.where(j >= 0, np.asarray(keyframes)[np.maximum(j, 0)], 0)
    return frames - k + 1


def plan_reads(targets: np.ndarray, keyframes: np.ndarray) -> list[tuple[int, bool]]:
    """Cheapest way through sorted frame indices: ``[(target, seek_first), ...]``.

    Reaching ``n`` from the next undecoded frame ``cur`` costs ``n - cur + 1`` decodes forward,
    or ``n - k + 1`` after a seek, ``k`` the last keyframe at or before ``n - SEEK_BACKOFF``
    (what OpenCV's seek decodes). Each target takes the cheaper; without keyframe information
    (``keyframes`` empty) every target is read forward.

    >>> plan_reads(np.array([5, 100, 104]), np.array([0, 30, 60, 90]))
    [(5, False), (100, True), (104, False)]
    """
    targets = np.asarray(targets, np.int64)
    by_seek = seek_cost(targets, keyframes)
    plan, cur = [], 0
    for n, cost in zip(targets.tolist(), by_seek.tolist(), strict=True):
        seek = bool(len(keyframes)) and n > cur and cost < n - cur + 1
        plan.append((n, seek))
        cur = n + 1
    return plan


class VideoReader:
    """The frames of one video shown at given timestamps, decoded in one pass, front to back.

    The frame at ``t`` seconds is frame ``floor(t * fps + 0.5)``, the one
    ``cv2.CAP_PROP_POS_MSEC`` seeks to (the uCO3D loader's reads). All frames a sequence needs are
    asked for at once (:meth:`iter_frames`): frames in between are decoded without colour
    conversion (``grab``), and a gap that a keyframe makes cheaper to jump is jumped with a seek
    (:func:`plan_reads`); the video is never decoded past the last frame asked for.

    Args:
        path: the video file.
        what: name used in fault messages ("video", "mask_video").
        threads: FFmpeg decoding threads of the capture (see :func:`open_capture`).

    Raises:
        SequenceFault: ``missing_<what>`` if the file is absent or cannot be opened.
    """

    def __init__(self, path: Path, what: str, threads: int = 1) -> None:
        import cv2

        self.path = path
        self.what = what
        if not path.is_file():
            raise SequenceFault(f"missing_{what}", f"{path.name} not found")
        self._capture = open_capture(path, threads)
        if not self._capture.isOpened():
            raise SequenceFault(f"missing_{what}", f"{path.name} cannot be opened")
        self._fps = float(self._capture.get(cv2.CAP_PROP_FPS))
        if not self._fps > 0:
            raise SequenceFault("unreadable_frame", f"{path.name} has no frame rate")
        self.keyframes = keyframe_indices(path)
        self._next = 0  # index of the next frame the capture will decode

    def frame_index(self, timestamp: float) -> int:
        """The index of the frame shown at ``timestamp`` seconds."""
        if not math.isfinite(timestamp) or timestamp < 0:
            raise SequenceFault("unreadable_frame", f"bad timestamp {timestamp}")
        return int(math.floor(timestamp * self._fps + 0.5))

    def iter_frames(
        self, timestamps: Sequence[float], channel: int | None = None
    ) -> Iterator[np.ndarray]:
        """Yield the frame at each of ``timestamps`` (non-decreasing; repeats allowed).

        Args:
            timestamps: seconds from the start, sorted.
            channel: None for RGB uint8 (H, W, 3); an RGB channel index for uint8 (H, W)
                (masks: 0).

        Raises:
            SequenceFault: ``unreadable_frame`` if a frame cannot be decoded (e.g. the video is
                shorter than its annotations).
            ValueError: the timestamps go backwards, or a previous call read past them.
        """
        import cv2

        index = [self.frame_index(t) for t in timestamps]
        if any(b < a for a, b in zip(index, index[1:], strict=False)):
            raise ValueError("iter_frames needs non-decreasing timestamps")
        if index and index[0] < self._next:
            raise ValueError("iter_frames reads forward only: open a new reader to go back")
        cap = self._capture
        keyframes = self.keyframes if self._next == 0 else np.arange(0)
        plan = dict(plan_reads(np.unique(np.asarray(index, np.int64)), keyframes))
        last, frame = -1, None
        for n in index:
            if n != last:
                ok = True
                if plan[n]:
                    ok = cap.set(cv2.CAP_PROP_POS_FRAMES, n)
                    self._next = n
                while ok and self._next < n:
                    ok = cap.grab()  # decode without the colour conversion
                    self._next += 1
                bgr = None
                if ok:
                    ok, bgr = cap.read()
                    self._next += 1
                if not ok or bgr is None:
                    raise SequenceFault(
                        "unreadable_frame",
                        f"{self.path.name} has no frame {n} ({n / self._fps:.3f} s)",
                    )
                if channel is None:
                    frame = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                else:
                    frame = np.ascontiguousarray(bgr[..., 2 - channel])
                last = n
            yield frame

    def close(self) -> None:
        self._capture.release()

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


# ------------------------------------------------------------------------------------- ply


def read_ply_points(path: Path) -> np.ndarray:
    """The vertex positions of a PLY point cloud (``ascii`` or binary), float64 (N, 3).

    Read with trimesh (``process=False``: the points as stored, none merged or dropped).

    Raises:
        SequenceFault: ``missing_point_cloud`` if absent, ``bad_point_cloud`` if unreadable.
    """
    if not path.is_file():
        raise SequenceFault("missing_point_cloud", f"{path.name} not found")
    try:
        cloud = trimesh.load(path, file_type="ply", process=False)
    except Exception as e:  # a malformed file raises whatever the parser trips on
        raise SequenceFault("bad_point_cloud", f"{path.name}: {e}") from e
    vertices = getattr(cloud, "vertices", None)
    if vertices is None:
        raise SequenceFault("bad_point_cloud", f"{path.name}: no vertex element")
    return np.asarray(vertices, np.float64).reshape(-1, 3)


def write_ply_points(path: Path, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY point cloud of N >= 1 float32 ``x, y, z`` (and uchar
    colours, stored as RGBA)."""
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    colors = None if rgb is None else np.asarray(rgb, np.uint8)
    trimesh.PointCloud(xyz, colors=colors).export(path, file_type="ply", encoding="binary")
