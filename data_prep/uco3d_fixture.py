"""A tiny fake uCO3D tree in the real on-disk format, built from known geometry.

Usage (tests call :func:`make_fixture`; the CLI makes bigger trees for rate measurements)::

    python -m data_prep.uco3d_fixture --root /tmp/fake_uco3d --sequences 4 --frames 12 \
        --height 180 --width 240

Every sequence films an ellipsoid (radii known, axis-aligned in the dataset's *aligned* frame)
with an orbit of OpenCV cameras through a lens with non-trivial rational + thin-prism distortion.
What is stored is what uCO3D stores: the cloud and the cameras in an unaligned "SfM" frame
(``x_raw = R_a @ (x_aligned / s - T_a)``, so ``X_aligned = s * (X_raw @ R_a + T_a)`` in the
row-vector form of ``sequence_annots.alignment_*``), cameras as PyTorch3D NDC blobs, distortion as
12 OpenCV coefficients, RGB in ``rgb_video.mp4`` (MPEG-4 part 2; uCO3D's are H.264, which this
OpenCV build cannot encode), masks in ``mask_video.mkv`` (FFV1), the object cloud (with 2 %
outliers) in ``segmented_point_cloud.ply`` and the split in ``set_lists/set_lists_<name>.sqlite``.

Faults (``FAULTS``) make one sequence each: a deleted cloud, a video shorter than its
annotations (unreadable frames), an all-zero mask video whose metadata still claims a mask, a
deleted RGB video, and a video path that leaves the dataset root.
"""

from __future__ import annotations

import argparse
import sqlite3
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

__all__ = ["FAULTS", "FixtureSequence", "look_at", "make_fixture", "render_ellipsoid", "main"]

FAULTS = ("missing_point_cloud", "unreadable_frame", "empty_mask", "missing_video", "unsafe_path")
DISTORTION = np.array(
    [-0.18, 0.05, 0.002, -0.0015, -0.01, 0.03, -0.01, 0.002, 0.003, -0.001, -0.002, 0.001]
)  # (k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4): OpenCV's 12-vector order

_FRAME_SCHEMA = f"""CREATE TABLE {FRAME_TABLE} (
    sequence_name VARCHAR NOT NULL, frame_number INTEGER NOT NULL, frame_timestamp FLOAT,
    _image_path VARCHAR, _image_size BLOB, _depth_path VARCHAR, _depth_scale_adjustment FLOAT,
    _depth_mask_path VARCHAR, _mask_path VARCHAR, _mask_mass FLOAT,
    _mask_bounding_box_xywh BLOB, _viewpoint_R BLOB, _viewpoint_T BLOB,
    _viewpoint_focal_length BLOB, _viewpoint_principal_point BLOB,
    _viewpoint_colmap_distortion_coeffs BLOB, _viewpoint_intrinsics_format VARCHAR,
    PRIMARY KEY (sequence_name, frame_number))"""
_SEQUENCE_SCHEMA = f"""CREATE TABLE {SEQUENCE_TABLE} (
    sequence_name VARCHAR NOT NULL PRIMARY KEY, category VARCHAR, super_category VARCHAR,
    _video_path VARCHAR, _video_length FLOAT, _mask_video_path VARCHAR, _mask_video_length FLOAT,
    _depth_video_path VARCHAR, _depth_video_length FLOAT,
    _sparse_point_cloud_path VARCHAR, _sparse_point_cloud_n_points INTEGER,
    _point_cloud_path VARCHAR, _point_cloud_n_points INTEGER,
    _segmented_point_cloud_path VARCHAR, _segmented_point_cloud_n_points INTEGER,
    _gaussian_splats_dir VARCHAR, _gaussian_splats_n_gaussians INTEGER,
    _reconstruction_quality_viewpoint FLOAT, _reconstruction_quality_gaussian_splats FLOAT,
    _reconstruction_quality_gaussian_splats_psnr FLOAT,
    _reconstruction_quality_gaussian_splats_ssim FLOAT,
    _reconstruction_quality_gaussian_splats_lpips FLOAT,
    _reconstruction_quality_sfm_n_registered_cameras INTEGER,
    _reconstruction_quality_sfm_mean_track_length FLOAT,
    _reconstruction_quality_sfm_bundle_adjustment_final_cost FLOAT,
    sequence_caption VARCHAR, sequence_short_caption VARCHAR,
    sequence_caption_clip_score FLOAT, sequence_short_caption_clip_score FLOAT,
    alignment_rotation BLOB, alignment_translation BLOB, alignment_scale FLOAT)"""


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
        R_cam_aligned: (F, 3, 3) OpenCV rotations of the cameras in the aligned frame.
        t_cam_aligned: (F, 3) translations.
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
    R_cam_aligned: np.ndarray = field(repr=False)
    t_cam_aligned: np.ndarray = field(repr=False)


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


def _write_video(path: Path, frames: list[np.ndarray], fourcc: str, fps: float) -> None:
    import cv2

    H, W = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (W, H))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write {fourcc} video {path}")
    for f in frames:
        writer.write(np.ascontiguousarray(f[..., ::-1]))
    writer.release()


def _make_sequence(
    root: Path,
    db: sqlite3.Connection,
    truth: FixtureSequence,
    num_frames: int,
    fps: float,
    rng: np.random.Generator,
    supersample: int,
) -> None:
    H, W = truth.image_size_hw
    rel_dir = f"{truth.super_category}/{truth.category}/{truth.name}"
    seq_dir = root / rel_dir
    seq_dir.mkdir(parents=True, exist_ok=True)
    ss = supersample  # ss x ss samples per pixel: soft masks (probability x 255) like uCO3D's
    rays = _pixel_rays(truth.K, truth.D, (H, W), ss).reshape(-1, 3)
    ray_dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    yy, xx = np.mgrid[0:H, 0:W]
    background = (90 + 40 * np.sin(xx / 5.0)[..., None] * np.array([1.0, 0.6, 0.3])).astype(
        np.uint8
    )
    background = np.broadcast_to(background + (yy[..., None] % 16 < 2) * 30, (H, W, 3))
    rgb_frames, mask_frames = [], []
    for f in range(num_frames):
        R, t = truth.R_cam_aligned[f], truth.t_cam_aligned[f]
        hit_ss, normal = _render_culled(rays, ray_dirs, R, t, truth.radii)
        prob = hit_ss.reshape(H, ss, W, ss).mean(axis=(1, 3))  # (H, W) coverage
        shade = np.clip(128 + 110 * normal, 0, 255).reshape(H, ss, W, ss, 3).mean(axis=(1, 3))
        rgb = (prob[..., None] * shade + (1 - prob[..., None]) * background).astype(np.uint8)
        mask = np.repeat(np.round(prob * 255).astype(np.uint8)[..., None], 3, axis=2)
        hit = prob > 0.5
        rgb_frames.append(rgb)
        mask_frames.append(mask)
        R_raw = R @ truth.R_a.T  # column-vector rotation of x_aligned = s (R_a.T x_raw + T_a)
        t_raw = R @ truth.T_a + t / truth.s
        R_p3d, T_p3d, focal, pp = opencv_to_pytorch3d_ndc(R_raw, t_raw, truth.K, (H, W))
        ys, xs = np.nonzero(hit)
        bbox = [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
        db.execute(
            f"INSERT INTO {FRAME_TABLE} (sequence_name, frame_number, frame_timestamp, "
            "_image_path, _image_size, _mask_path, _mask_mass, _mask_bounding_box_xywh, "
            "_viewpoint_R, _viewpoint_T, _viewpoint_focal_length, _viewpoint_principal_point, "
            "_viewpoint_colmap_distortion_coeffs, _viewpoint_intrinsics_format) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                truth.name,
                f,
                f / fps,
                f"{rel_dir}/images/frame{f:06d}.jpg",
                encode_blob([H, W], "i"),
                f"{rel_dir}/masks/frame{f:06d}.png",
                float(hit.sum()),
                encode_blob(bbox),
                encode_blob(R_p3d),
                encode_blob(T_p3d),
                encode_blob(focal),
                encode_blob(pp),
                encode_blob(truth.D),
                "ndc_isotropic",
            ),
        )
    if truth.fault == "unreadable_frame":
        rgb_frames = rgb_frames[: num_frames // 2]
    if truth.fault == "empty_mask":
        mask_frames = [np.zeros_like(m) for m in mask_frames]
    if truth.fault != "missing_video":
        _write_video(seq_dir / "rgb_video.mp4", rgb_frames, "mp4v", fps)
    _write_video(seq_dir / "mask_video.mkv", mask_frames, "FFV1", fps)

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
    db.execute(
        f"INSERT INTO {SEQUENCE_TABLE} (sequence_name, category, super_category, _video_path, "
        "_video_length, _mask_video_path, _mask_video_length, _segmented_point_cloud_path, "
        "_segmented_point_cloud_n_points, _point_cloud_path, _sparse_point_cloud_path, "
        "_reconstruction_quality_viewpoint, sequence_caption, sequence_short_caption, "
        "alignment_rotation, alignment_translation, alignment_scale) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (
            truth.name,
            truth.category,
            truth.super_category,
            video_path,
            num_frames / fps,
            f"{rel_dir}/mask_video.mkv",
            num_frames / fps,
            f"{rel_dir}/segmented_point_cloud.ply",
            len(x_raw),
            f"{rel_dir}/point_cloud.ply",
            f"{rel_dir}/sparse_point_cloud.ply",
            1.0,
            f"A {truth.category} on a table.",
            f"A {truth.category}.",
            encode_blob(truth.R_a),
            encode_blob(truth.T_a),
            truth.s,
        ),
    )


def make_fixture(
    root: str | Path,
    *,
    num_sequences: int = 4,
    faults: tuple[str, ...] = FAULTS,
    extra_names: tuple[str, ...] = (),
    num_val: int = 1,
    num_frames: int = 12,
    image_size_hw: tuple[int, int] = (180, 240),
    fps: float = 10.0,
    set_list: str = "all-categories",
    supersample: int = 2,
    seed: int = 0,
) -> dict[str, FixtureSequence]:
    """Write a fake uCO3D tree under ``root`` and return the truth of every sequence.

    Args:
        root: dataset root to create.
        num_sequences: clean training sequences (``seq_000``, ...).
        faults: one extra training sequence per listed fault (``fault_<kind>``).
        extra_names: extra clean training sequences with these (possibly hostile) names.
        num_val: clean sequences in the ``val`` subset.
        num_frames: annotated frames per sequence (one per video frame).
        image_size_hw: (H, W) of the videos.
        fps: video frame rate; frame ``i`` has timestamp ``i / fps``.
        set_list: set-list name (``set_lists/set_lists_<set_list>.sqlite``).
        supersample: rays per pixel and axis (soft mask edges; 1 for big, fast trees).
        seed: randomness of the geometry.

    Returns:
        Sequence name -> :class:`FixtureSequence`.
    """
    unknown = set(faults) - set(FAULTS)
    if unknown:
        raise ValueError(f"unknown faults {sorted(unknown)}; known: {FAULTS}")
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

    truths: dict[str, FixtureSequence] = {}
    db_path = root / "metadata.sqlite"
    db_path.unlink(missing_ok=True)
    db = sqlite3.connect(db_path)
    db.execute(_FRAME_SCHEMA)
    db.execute(_SEQUENCE_SCHEMA)
    db.execute(f"CREATE INDEX ix_{FRAME_TABLE}_frame_timestamp ON {FRAME_TABLE} (frame_timestamp)")
    for i, (name, split, fault) in enumerate(plan):
        super_category, category = categories[i % len(categories)]
        radii = np.array([0.5, 0.32, 0.2]) * rng.uniform(0.8, 1.2)
        f_px = rng.uniform(0.85, 1.0) * W
        K = np.array(
            [
                [f_px, 0, W / 2 + rng.uniform(-3, 3)],
                [0, f_px, H / 2 + rng.uniform(-3, 3)],
                [0, 0, 1],
            ]
        )
        distance = rng.uniform(2.0, 2.4)
        elevation = np.deg2rad(rng.uniform(15, 35))
        azimuth0 = rng.uniform(0, 2 * np.pi)
        Rs, ts = [], []
        for f in range(num_frames):
            az = azimuth0 + 2 * np.pi * f / num_frames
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
            R_cam_aligned=np.stack(Rs),
            t_cam_aligned=np.stack(ts),
        )
        _make_sequence(root, db, truth, num_frames, fps, rng, supersample)
        truths[name] = truth
    db.commit()
    db.close()

    set_dir = root / "set_lists"
    set_dir.mkdir(exist_ok=True)
    sl_path = set_dir / f"set_lists_{set_list}.sqlite"
    sl_path.unlink(missing_ok=True)
    sl = sqlite3.connect(sl_path)
    sl.execute(
        f"CREATE TABLE {SET_LISTS_TABLE} (sequence_name TEXT, frame_number INTEGER, subset TEXT)"
    )
    sl.execute(
        "CREATE TABLE sequence_lengths (sequence_name TEXT, subset TEXT, num_frames INTEGER, "
        "category TEXT, super_category TEXT)"
    )
    for t in truths.values():
        sl.executemany(
            f"INSERT INTO {SET_LISTS_TABLE} VALUES (?, ?, ?)",
            [(t.name, f, t.split) for f in range(num_frames)],
        )
        sl.execute(
            "INSERT INTO sequence_lengths VALUES (?, ?, ?, ?, ?)",
            (t.name, t.split, num_frames, t.category, t.super_category),
        )
    sl.commit()
    sl.close()
    return truths


def main(argv: list[str] | None = None) -> None:
    """CLI: write a fake uCO3D tree (e.g. for measuring the converter's rate)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", required=True, type=Path)
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--height", type=int, default=180)
    p.add_argument("--width", type=int, default=240)
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--supersample", type=int, default=2)
    p.add_argument("--no-faults", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    truths = make_fixture(
        a.root,
        num_sequences=a.sequences,
        faults=() if a.no_faults else FAULTS,
        num_frames=a.frames,
        image_size_hw=(a.height, a.width),
        fps=a.fps,
        supersample=a.supersample,
        seed=a.seed,
    )
    print(f"wrote {len(truths)} sequences under {a.root}")


if __name__ == "__main__":
    main()
