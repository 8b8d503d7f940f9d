"""A tiny fake uCO3D tree in the owner's on-disk format, built from known geometry.

Source of the format: facebookresearch/uco3d, ``uco3d/dataset_utils/orm_types.py`` (the two
tables, every column, their types and indexes, as SQLAlchemy creates them for SQLite),
``uco3d/dataset_utils/orm_utils.py`` (``TupleTypeFactory``: array columns are ``struct``-packed
float32 / int32 blobs, row-major), ``uco3d/dataset_utils/annotation_types.py`` (what each
column means), ``uco3d/uco3d_dataset.py`` and the README (set lists: table ``set_lists`` with
``frame_number, sequence_name, subset`` as ``pandas.to_sql`` writes it; the folder layout).

Usage (tests call :func:`make_fixture`; the CLI makes bigger trees for rate measurements)::

    python -m data_prep.uco3d_fixture --root /tmp/fake_uco3d --sequences 4 --frames 12 \
        --height 180 --width 240
    python -m data_prep.uco3d_fixture --root /tmp/fake_phone --sequences 1 --no-faults \
        --frames 200 --video-frames 720 --fps 30 --height 1080 --width 1920 --codec h264 \
        --gop 45 --mask-codec h264 --render-scale 4 --supersample 1 --val 0

Every sequence films an ellipsoid (radii known, axis-aligned in the dataset's *aligned* frame)
with an orbit of OpenCV cameras through a lens with non-trivial rational + thin-prism distortion.
What is stored is what uCO3D stores: the cloud and the cameras in an unaligned "SfM" frame
(``x_raw = R_a @ (x_aligned / s - T_a)``, so ``X_aligned = s * (X_raw @ R_a + T_a)`` in the
row-vector form of ``sequence_annots._alignment_*``), cameras as PyTorch3D NDC blobs, distortion
as 12 OpenCV coefficients, RGB in ``rgb_video.mp4``, masks (probability x 255) in
``mask_video.mkv``, the object cloud (with 2 % outliers) in ``segmented_point_cloud.ply`` and the
split in ``set_lists/set_lists_<name>.sqlite``. The RGB video is MPEG-4 part 2 written by
OpenCV, or, with ``codec="h264"`` and an ``ffmpeg`` executable (on ``PATH`` or from the
``imageio-ffmpeg`` package), H.264 High profile with B-frames and a keyframe every ``gop``
frames, as phone videos are; the mask video is FFV1 (lossless) or, with ``mask_codec="h264"``,
lossy H.264 of uCO3D's size. A video may hold more frames than are annotated (``video_frames``):
the annotated ones are spread evenly over it, as uCO3D's 200 per video.

Faults (``FAULTS``) make one sequence each: a deleted cloud, a video shorter than its
annotations (unreadable frames), an all-zero mask video whose metadata still claims a mask, a
deleted RGB video, and a video path that leaves the dataset root.
"""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_prep.uco3d_format import (
    FRAME_TABLE,
    SEQUENCE_TABLE,
    SET_LISTS_TABLE,
    encode_blob,
    opencv_to_pytorch3d_ndc,
    undistort_pixels,
    write_ply_points,
)
from lightning_canon.command_line import OneLineArgumentParser

__all__ = [
    "FAULTS",
    "FixtureSequence",
    "ffmpeg_executable",
    "look_at",
    "main",
    "make_fixture",
    "render_ellipsoid",
]

FAULTS = ("missing_point_cloud", "unreadable_frame", "empty_mask", "missing_video", "unsafe_path")
DISTORTION = np.array(
    [-0.18, 0.05, 0.002, -0.0015, -0.01, 0.03, -0.01, 0.002, 0.003, -0.001, -0.002, 0.001]
)  # (k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4): OpenCV's 12-vector order

# The DDL SQLAlchemy emits for SQLite from facebookresearch/uco3d orm_types.py (column order,
# types, NOT NULL, primary keys and indexes as there).
FRAME_SCHEMA = f"""CREATE TABLE {FRAME_TABLE} (
    sequence_name VARCHAR NOT NULL, frame_number INTEGER NOT NULL, frame_timestamp DOUBLE,
    _image_path VARCHAR NOT NULL, _image_size BLOB NOT NULL,
    _depth_path VARCHAR, _depth_scale_adjustment DOUBLE, _depth_mask_path VARCHAR,
    _mask_path VARCHAR, _mask_mass DOUBLE, _mask_bounding_box_xywh BLOB,
    "_viewpoint_R" BLOB, "_viewpoint_T" BLOB, _viewpoint_focal_length BLOB,
    _viewpoint_principal_point BLOB, _viewpoint_colmap_distortion_coeffs BLOB,
    _viewpoint_intrinsics_format VARCHAR,
    PRIMARY KEY (sequence_name, frame_number))"""
SEQUENCE_SCHEMA = f"""CREATE TABLE {SEQUENCE_TABLE} (
    sequence_name VARCHAR NOT NULL, category VARCHAR, super_category VARCHAR,
    _video_path VARCHAR, _video_length DOUBLE,
    _mask_video_path VARCHAR, _mask_video_length DOUBLE,
    _depth_video_path VARCHAR, _depth_video_length DOUBLE,
    _sparse_point_cloud_path VARCHAR, _sparse_point_cloud_n_points INTEGER,
    _point_cloud_path VARCHAR, _point_cloud_n_points INTEGER,
    _segmented_point_cloud_path VARCHAR, _segmented_point_cloud_n_points INTEGER,
    _gaussian_splats_dir VARCHAR, _gaussian_splats_n_gaussians INTEGER,
    _reconstruction_quality_viewpoint DOUBLE, _reconstruction_quality_gaussian_splats DOUBLE,
    _reconstruction_quality_gaussian_splats_psnr DOUBLE,
    _reconstruction_quality_gaussian_splats_ssim DOUBLE,
    _reconstruction_quality_gaussian_splats_lpips DOUBLE,
    _reconstruction_quality_sfm_n_registered_cameras INTEGER,
    _reconstruction_quality_sfm_mean_track_length DOUBLE,
    _reconstruction_quality_sfm_bundle_adjustment_final_cost DOUBLE,
    _caption_text VARCHAR, _caption_clip_score DOUBLE,
    _short_caption_text VARCHAR, _short_caption_clip_score DOUBLE,
    "_alignment_R" BLOB, "_alignment_T" BLOB, _alignment_scale DOUBLE NOT NULL,
    PRIMARY KEY (sequence_name))"""
SCHEMA_INDEXES = (
    f"CREATE INDEX ix_{FRAME_TABLE}_frame_timestamp ON {FRAME_TABLE} (frame_timestamp)",
    f"CREATE INDEX ix_{FRAME_TABLE}__mask_mass ON {FRAME_TABLE} (_mask_mass)",
    f"CREATE INDEX ix_{SEQUENCE_TABLE}_super_category ON {SEQUENCE_TABLE} (super_category)",
    f"CREATE INDEX ix_{SEQUENCE_TABLE}_category ON {SEQUENCE_TABLE} (category)",
)
# pandas.DataFrame.to_sql of the README's (frame_number, sequence_name, subset) frame:
SET_LIST_SCHEMA = (
    f"CREATE TABLE {SET_LISTS_TABLE} (frame_number INTEGER, sequence_name TEXT, subset TEXT)"
)


def _insert(db: sqlite3.Connection, table: str, row: dict[str, object]) -> None:
    """Insert ``row`` and check that it names every column of ``table`` (none left NULL by
    omission: the fixture writes the whole owner schema)."""
    columns = [r[1] for r in db.execute(f"PRAGMA table_info({table})")]
    if set(columns) != set(row):
        missing, extra = set(columns) - set(row), set(row) - set(columns)
        raise AssertionError(f"{table}: row misses {missing}, has extra {extra}")
    names = ", ".join(f'"{c}"' for c in columns)
    db.execute(
        f"INSERT INTO {table} ({names}) VALUES ({', '.join('?' * len(columns))})",
        [row[c] for c in columns],
    )


@dataclass
class FixtureSequence:
    """The truth behind one fake sequence.

    Attributes:
        name: sequence name (as stored).
        category: category.
        super_category: super-category.
        split: set-list subset.
        fault: which fault the sequence carries, or None.
        radii: (3,) ellipsoid radii in the aligned frame.
        R_a: (3, 3) stored row-vector alignment rotation.
        T_a: (3,) stored alignment translation.
        s: stored alignment scale.
        K: (3, 3) pixel intrinsics of the original frame (continuous pixels).
        D: (12,) distortion.
        image_size_hw: (H, W).
        fps: video frame rate.
        video_frame: (F,) video frame shown by annotated frame ``f`` (at ``video_frame[f] / fps``).
        R_cam_aligned: (Fv, 3, 3) OpenCV rotations of the camera of every *video* frame, in the
            aligned frame.
        t_cam_aligned: (Fv, 3) translations.
    """

    name: str
    category: str
    super_category: str
    split: str
    fault: str | None
    radii: np.ndarray
    R_a: np.ndarray
    T_a: np.ndarray
    s: float
    K: np.ndarray
    D: np.ndarray
    image_size_hw: tuple[int, int]
    fps: float
    video_frame: np.ndarray = field(repr=False)
    R_cam_aligned: np.ndarray = field(repr=False)
    t_cam_aligned: np.ndarray = field(repr=False)

    def camera(self, frame_number: int) -> tuple[np.ndarray, np.ndarray]:
        """``(R, t)`` of annotated frame ``frame_number``: ``x_cam = R @ x_aligned + t``."""
        v = int(self.video_frame[frame_number])
        return self.R_cam_aligned[v], self.t_cam_aligned[v]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV camera at ``eye`` looking at ``target``: ``x_cam = R @ x + t`` (+y down ~ -up)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def render_ellipsoid(
    rays_cam: np.ndarray, R: np.ndarray, t: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast an origin-centred axis-aligned ellipsoid.

    Args:
        rays_cam: (N, 3) ray directions in camera coordinates (e.g. ``(x, y, 1)``).
        R: (3, 3) world-to-camera rotation; t: (3,) translation.
        radii: (3,) ellipsoid radii in the world frame.

    Returns:
        ``(hit (N,) bool, normal (N, 3))``, the world-frame unit normal at the first hit.
    """
    origin = -R.T @ t
    dirs = rays_cam @ R  # (N, 3) world directions, rows are R.T @ d
    o, d = origin / radii, dirs / radii
    a = np.sum(d * d, axis=1)
    b = 2 * d @ o
    c = o @ o - 1.0
    disc = b * b - 4 * a * c
    hit = disc > 0
    lam = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    hit &= lam > 0
    p = origin + lam[:, None] * dirs
    n = p / radii**2
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return hit, n


def _pixel_rays(
    K: np.ndarray, D: np.ndarray, size_hw: tuple[int, int], supersample: int = 1
) -> np.ndarray:
    """Undistorted rays ``(x, y, 1)`` through ``supersample**2`` points of every pixel.

    Returns:
        (H * ss, W * ss, 3) rays on the supersampled grid of the distorted frame.
    """
    H, W = size_hw
    ss = supersample
    u = (np.arange(W * ss, dtype=np.float64) + 0.5) / ss  # continuous sub-pixel centres
    v = (np.arange(H * ss, dtype=np.float64) + 0.5) / ss
    jj, ii = np.meshgrid(u, v)
    centres = np.stack([jj.ravel(), ii.ravel()], -1)
    uv = undistort_pixels(centres, K, D)
    xy = (uv - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1).reshape(H * ss, W * ss, 3)


def _render_culled(
    rays: np.ndarray, ray_dirs: np.ndarray, R: np.ndarray, t: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`render_ellipsoid` on the rays inside the cone of the bounding sphere only."""
    centre = t  # the ellipsoid's centre (world origin) in camera coordinates
    dist = np.linalg.norm(centre)
    cos_cone = np.sqrt(max(0.0, 1.0 - (radii.max() / dist) ** 2)) - 1e-3
    cand = ray_dirs @ (centre / dist) >= cos_cone
    hit = np.zeros(len(rays), bool)
    normal = np.zeros((len(rays), 3))
    hit[cand], normal[cand] = render_ellipsoid(rays[cand], R, t, radii)
    return hit, normal


def ffmpeg_executable() -> str | None:
    """An ``ffmpeg`` able to encode H.264: the one on ``PATH``, else ``imageio-ffmpeg``'s, else
    None."""
    found = shutil.which("ffmpeg")
    if found:
        return found
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    return imageio_ffmpeg.get_ffmpeg_exe()


class _VideoWriter:
    """Frames (RGB uint8) -> a video file: OpenCV for ``mp4v``/``FFV1``, ffmpeg for ``h264``.

    ``h264`` is libx264 High profile, 3 B-frames, a closed GOP of ``gop`` frames (no scene-cut
    keyframes), yuv420p, CRF 20: the structure of a phone video.
    """

    def __init__(self, path: Path, codec: str, fps: float, size_hw: tuple[int, int], gop: int):
        H, W = size_hw
        self._proc = self._cv = None
        if codec == "h264":
            exe = ffmpeg_executable()
            if exe is None:
                raise RuntimeError("an H.264 fixture needs ffmpeg (on PATH or imageio-ffmpeg)")
            cmd = [exe, "-loglevel", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24"]
            cmd += ["-s", f"{W}x{H}", "-r", f"{fps}", "-i", "-", "-c:v", "libx264"]
            cmd += ["-profile:v", "high", "-preset", "veryfast", "-crf", "20", "-bf", "3"]
            cmd += ["-g", str(gop), "-keyint_min", str(gop), "-sc_threshold", "0"]
            cmd += ["-pix_fmt", "yuv420p"]
            cmd += ["-movflags", "+faststart"] if path.suffix == ".mp4" else []
            cmd += [str(path)]
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
        else:
            import cv2

            self._cv = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, (W, H))
            if not self._cv.isOpened():
                raise RuntimeError(f"OpenCV cannot write {codec} video {path}")

    def write(self, rgb: np.ndarray) -> None:
        if self._proc is not None:
            self._proc.stdin.write(np.ascontiguousarray(rgb).tobytes())
        else:
            self._cv.write(np.ascontiguousarray(rgb[..., ::-1]))

    def close(self) -> None:
        if self._proc is not None:
            self._proc.stdin.close()
            if self._proc.wait() != 0:
                raise RuntimeError("ffmpeg failed to write the fixture video")
        else:
            self._cv.release()


def _texture(rng: np.random.Generator, size_hw: tuple[int, int]) -> np.ndarray:
    """Blurred colour noise, uint8 (H, W, 3): detail for the encoder, like a real scene."""
    import cv2

    H, W = size_hw
    noise = rng.integers(0, 256, size=(H // 4 + 1, W // 4 + 1, 3)).astype(np.uint8)
    big = cv2.resize(noise, (W, H), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(big, (0, 0), 1.5)


def _make_sequence(
    root: Path,
    db: sqlite3.Connection,
    truth: FixtureSequence,
    rng: np.random.Generator,
    supersample: int,
    codec: str,
    mask_codec: str,
    gop: int,
    render_scale: int,
) -> None:
    import cv2

    H, W = truth.image_size_hw
    fps = truth.fps
    num_frames, video_frames = len(truth.video_frame), len(truth.R_cam_aligned)
    rel_dir = f"{truth.super_category}/{truth.category}/{truth.name}"
    seq_dir = root / rel_dir
    seq_dir.mkdir(parents=True, exist_ok=True)
    # Rendered at (H, W) / render_scale and upscaled (big fast trees); ss x ss rays per pixel
    # give soft masks (probability x 255) like uCO3D's.
    h, w = H // render_scale, W // render_scale
    K_r = truth.K.copy()
    K_r[:2] /= render_scale
    ss = supersample
    rays = _pixel_rays(K_r, truth.D, (h, w), ss).reshape(-1, 3)
    ray_dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    yy, xx = np.mgrid[0:H, 0:W]
    stripes = 90 + 40 * np.sin(xx / 5.0)[..., None] * np.array([1.0, 0.6, 0.3])
    background = np.clip(stripes + (yy[..., None] % 16 < 2) * 30, 0, 255).astype(np.uint8)
    if render_scale > 1:  # big frames: a textured scene, so the video has a phone's bitrate
        background = ((background.astype(np.uint16) + _texture(rng, (H, W))) // 2).astype(np.uint8)
    object_texture = _texture(rng, (H, W)).astype(np.float64) - 128.0

    rgb_frames = video_frames // 2 if truth.fault == "unreadable_frame" else video_frames
    rgb_writer = None
    if truth.fault != "missing_video":
        rgb_writer = _VideoWriter(seq_dir / "rgb_video.mp4", codec, fps, (H, W), gop)
    mask_writer = _VideoWriter(seq_dir / "mask_video.mkv", mask_codec, fps, (H, W), gop)
    annotated = {int(v): f for f, v in enumerate(truth.video_frame)}
    rows = []
    for v in range(video_frames):
        R, t = truth.R_cam_aligned[v], truth.t_cam_aligned[v]
        hit_ss, normal = _render_culled(rays, ray_dirs, R, t, truth.radii)
        prob = hit_ss.reshape(h, ss, w, ss).mean(axis=(1, 3))  # (h, w) coverage
        shade = np.clip(128 + 110 * normal, 0, 255).reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
        if render_scale > 1:
            prob = cv2.resize(prob, (W, H), interpolation=cv2.INTER_LINEAR)
            shade = cv2.resize(shade, (W, H), interpolation=cv2.INTER_LINEAR)
            shade = np.clip(shade + 0.4 * object_texture, 0, 255)
        rgb = (prob[..., None] * shade + (1 - prob[..., None]) * background).astype(np.uint8)
        mask = np.round(prob * 255).astype(np.uint8)
        if rgb_writer is not None and v < rgb_frames:
            rgb_writer.write(rgb)
        mask_out = np.zeros_like(mask) if truth.fault == "empty_mask" else mask
        mask_writer.write(np.repeat(mask_out[..., None], 3, axis=2))
        if v not in annotated:
            continue
        f = annotated[v]
        R_raw = R @ truth.R_a.T  # column-vector rotation of x_aligned = s (R_a.T x_raw + T_a)
        t_raw = R @ truth.T_a + t / truth.s
        R_p3d, T_p3d, focal, pp = opencv_to_pytorch3d_ndc(R_raw, t_raw, truth.K, (H, W))
        ys, xs = np.nonzero(prob > 0.5)
        bbox = [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
        rows.append(
            {
                "sequence_name": truth.name,
                "frame_number": f,
                "frame_timestamp": v / fps,
                "_image_path": f"{rel_dir}/images/frame{f:06d}.jpg",
                "_image_size": encode_blob([H, W], "i"),
                "_depth_path": f"{rel_dir}/depths/frame{f:06d}.png",
                "_depth_scale_adjustment": 1.0,
                "_depth_mask_path": f"{rel_dir}/depth_masks/frame{f:06d}.png",
                "_mask_path": f"{rel_dir}/masks/frame{f:06d}.png",
                "_mask_mass": float(prob.sum()),  # sum of Prob(fg | pixel), as uCO3D
                "_mask_bounding_box_xywh": encode_blob(bbox),
                "_viewpoint_R": encode_blob(R_p3d),
                "_viewpoint_T": encode_blob(T_p3d),
                "_viewpoint_focal_length": encode_blob(focal),
                "_viewpoint_principal_point": encode_blob(pp),
                "_viewpoint_colmap_distortion_coeffs": encode_blob(truth.D),
                "_viewpoint_intrinsics_format": "ndc_isotropic",
            }
        )
    if rgb_writer is not None:
        rgb_writer.close()
    mask_writer.close()
    for row in rows:
        _insert(db, FRAME_TABLE, row)

    n_surface, n_out = 1500, 30
    dirs = rng.normal(size=(n_surface, 3))
    surface = dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * truth.radii
    outliers = rng.uniform(-1.6, 1.6, size=(n_out, 3)) * truth.radii
    x_aligned = np.concatenate([surface, outliers])
    x_raw = (x_aligned / truth.s - truth.T_a) @ truth.R_a.T  # rows: R_a @ (x / s - T_a)
    if truth.fault != "missing_point_cloud":
        colors = rng.integers(0, 256, size=(len(x_raw), 3))
        write_ply_points(seq_dir / "segmented_point_cloud.ply", x_raw, colors)

    video_path = f"{rel_dir}/rgb_video.mp4"
    if truth.fault == "unsafe_path":
        video_path = "../../../outside/rgb_video.mp4"
    length = video_frames / fps
    _insert(
        db,
        SEQUENCE_TABLE,
        {
            "sequence_name": truth.name,
            "category": truth.category,
            "super_category": truth.super_category,
            "_video_path": video_path,
            "_video_length": length,
            "_mask_video_path": f"{rel_dir}/mask_video.mkv",
            "_mask_video_length": length,
            "_depth_video_path": f"{rel_dir}/depth_maps.h5",
            "_depth_video_length": length,
            "_sparse_point_cloud_path": f"{rel_dir}/sparse_point_cloud.ply",
            "_sparse_point_cloud_n_points": 0,
            "_point_cloud_path": f"{rel_dir}/point_cloud.ply",
            "_point_cloud_n_points": 0,
            "_segmented_point_cloud_path": f"{rel_dir}/segmented_point_cloud.ply",
            "_segmented_point_cloud_n_points": len(x_raw),
            "_gaussian_splats_dir": f"{rel_dir}/gaussian_splats",
            "_gaussian_splats_n_gaussians": 0,
            "_reconstruction_quality_viewpoint": 1.0,
            "_reconstruction_quality_gaussian_splats": 1.0,
            "_reconstruction_quality_gaussian_splats_psnr": 30.0,
            "_reconstruction_quality_gaussian_splats_ssim": 0.9,
            "_reconstruction_quality_gaussian_splats_lpips": 0.1,
            "_reconstruction_quality_sfm_n_registered_cameras": num_frames,
            "_reconstruction_quality_sfm_mean_track_length": 5.0,
            "_reconstruction_quality_sfm_bundle_adjustment_final_cost": 0.5,
            "_caption_text": f"A {truth.category} on a table.",
            "_caption_clip_score": 0.3,
            "_short_caption_text": f"A {truth.category}.",
            "_short_caption_clip_score": 0.3,
            "_alignment_R": encode_blob(truth.R_a),
            "_alignment_T": encode_blob(truth.T_a),
            "_alignment_scale": truth.s,
        },
    )


def make_fixture(
    root: str | Path,
    *,
    num_sequences: int = 4,
    faults: tuple[str, ...] = FAULTS,
    extra_names: tuple[str, ...] = (),
    num_val: int = 1,
    num_frames: int = 12,
    video_frames: int | None = None,
    image_size_hw: tuple[int, int] = (180, 240),
    fps: float = 10.0,
    set_list: str = "all-categories",
    supersample: int = 2,
    codec: str = "mp4v",
    mask_codec: str = "FFV1",
    gop: int = 45,
    render_scale: int = 1,
    seed: int = 0,
) -> dict[str, FixtureSequence]:
    """Write a fake uCO3D tree under ``root`` and return the truth of every sequence.

    Args:
        root: dataset root to create.
        num_sequences: clean training sequences (``seq_000``, ...).
        faults: one extra training sequence per listed fault (``fault_<kind>``).
        extra_names: extra clean training sequences with these (possibly hostile) names.
        num_val: clean sequences in the ``val`` subset.
        num_frames: annotated frames per sequence.
        video_frames: frames per video (default ``num_frames``); annotated frame ``f`` is video
            frame ``round(f * video_frames / num_frames)``, at ``video_frame / fps`` seconds.
        image_size_hw: (H, W) of the videos.
        fps: video frame rate.
        set_list: set-list name (``set_lists/set_lists_<set_list>.sqlite``).
        supersample: rays per pixel and axis (soft mask edges; 1 for big, fast trees).
        codec: RGB video codec, ``"mp4v"`` (OpenCV) or ``"h264"`` (needs ffmpeg).
        mask_codec: mask video codec, ``"FFV1"`` (lossless, OpenCV) or ``"h264"`` (lossy, as
            small as uCO3D's: its 0.16 TB of mask videos are ~1 MB per sequence).
        gop: keyframe interval of an ``h264`` video.
        render_scale: render at ``1 / render_scale`` of the size and upscale (big trees).
        seed: randomness of the geometry.

    Returns:
        Sequence name -> :class:`FixtureSequence`.
    """
    unknown = set(faults) - set(FAULTS)
    if unknown:
        raise ValueError(f"unknown faults {sorted(unknown)}; known: {FAULTS}")
    video_frames = num_frames if video_frames is None else video_frames
    if video_frames < num_frames:
        raise ValueError(f"video_frames {video_frames} < annotated frames {num_frames}")
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    H, W = image_size_hw
    plan: list[tuple[str, str, str | None]] = [
        (f"seq_{i:03d}", "train", None) for i in range(num_sequences)
    ]
    plan += [(f"fault_{k}", "train", k) for k in faults]
    plan += [(n, "train", None) for n in extra_names]
    plan += [(f"val_{i:03d}", "val", None) for i in range(num_val)]
    categories = [("kitchenware", "teapot"), ("toys", "ball"), ("furniture", "stool")]
    video_frame = np.round(np.arange(num_frames) * video_frames / num_frames).astype(np.int64)

    truths: dict[str, FixtureSequence] = {}
    db_path = root / "metadata.sqlite"
    db_path.unlink(missing_ok=True)
    db = sqlite3.connect(db_path)
    db.execute(FRAME_SCHEMA)
    db.execute(SEQUENCE_SCHEMA)
    for index in SCHEMA_INDEXES:
        db.execute(index)
    for i, (name, split, fault) in enumerate(plan):
        super_category, category = categories[i % len(categories)]
        radii = np.array([0.5, 0.32, 0.2]) * rng.uniform(0.8, 1.2)
        f_px = rng.uniform(0.85, 1.0) * W
        cx, cy = W / 2 + rng.uniform(-3, 3), H / 2 + rng.uniform(-3, 3)
        K = np.array([[f_px, 0, cx], [0, f_px, cy], [0, 0, 1]])
        distance = rng.uniform(2.0, 2.4)
        elevation = np.deg2rad(rng.uniform(15, 35))
        azimuth0 = rng.uniform(0, 2 * np.pi)
        Rs, ts = [], []
        for v in range(video_frames):
            az = azimuth0 + 2 * np.pi * v / video_frames
            eye = distance * np.array(
                [np.cos(elevation) * np.cos(az), np.cos(elevation) * np.sin(az), np.sin(elevation)]
            )
            target = rng.normal(scale=0.02, size=3)
            R, t = look_at(eye, target, np.array([0.0, 0.0, 1.0]))
            Rs.append(R)
            ts.append(t)
        truth = FixtureSequence(
            name=name,
            category=category,
            super_category=super_category,
            split=split,
            fault=fault,
            radii=radii,
            R_a=_random_rotation(rng),
            T_a=rng.normal(size=3),
            s=float(rng.uniform(0.5, 2.0)),
            K=K,
            D=DISTORTION * rng.uniform(0.8, 1.2),
            image_size_hw=(H, W),
            fps=fps,
            video_frame=video_frame,
            R_cam_aligned=np.stack(Rs),
            t_cam_aligned=np.stack(ts),
        )
        _make_sequence(root, db, truth, rng, supersample, codec, mask_codec, gop, render_scale)
        truths[name] = truth
    db.commit()
    db.close()

    set_dir = root / "set_lists"
    set_dir.mkdir(exist_ok=True)
    sl_path = set_dir / f"set_lists_{set_list}.sqlite"
    sl_path.unlink(missing_ok=True)
    sl = sqlite3.connect(sl_path)
    sl.execute(SET_LIST_SCHEMA)
    for t in truths.values():
        sl.executemany(
            f"INSERT INTO {SET_LISTS_TABLE} (frame_number, sequence_name, subset) VALUES (?, ?, ?)",
            [(f, t.name, t.split) for f in range(num_frames)],
        )
    sl.commit()
    sl.close()
    return truths


def main(argv: list[str] | None = None) -> None:
    """CLI: write a fake uCO3D tree (e.g. for measuring the converter's rate)."""
    p = OneLineArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, type=Path)
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--val", type=int, default=1, help="sequences in the val subset")
    p.add_argument("--frames", type=int, default=12, help="annotated frames per sequence")
    p.add_argument("--video-frames", type=int, default=None, help="frames per video")
    p.add_argument("--height", type=int, default=180)
    p.add_argument("--width", type=int, default=240)
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--supersample", type=int, default=2)
    p.add_argument("--codec", choices=("mp4v", "h264"), default="mp4v")
    p.add_argument("--mask-codec", choices=("FFV1", "h264"), default="FFV1")
    p.add_argument("--gop", type=int, default=45, help="keyframe interval (h264)")
    p.add_argument("--render-scale", type=int, default=1)
    p.add_argument("--no-faults", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    truths = make_fixture(
        a.root,
        num_sequences=a.sequences,
        num_val=a.val,
        faults=() if a.no_faults else FAULTS,
        num_frames=a.frames,
        video_frames=a.video_frames,
        codec=a.codec,
        mask_codec=a.mask_codec,
        gop=a.gop,
        render_scale=a.render_scale,
        image_size_hw=(a.height, a.width),
        fps=a.fps,
        supersample=a.supersample,
        seed=a.seed,
    )
    print(f"wrote {len(truths)} sequences under {a.root}")


if __name__ == "__main__":
    main()
