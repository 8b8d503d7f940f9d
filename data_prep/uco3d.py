"""Convert a uCO3D download into training shards of :mod:`lightning_canon.data.schema`.

Usage::

    python -m data_prep.uco3d --root UCO3D_ROOT --set-list all-categories --subset train \
        --out DIR_OR_URL [--views V] [--groups-per-sequence G] [--size S] [--margin M] \
        [--workers W] [--sequences-per-shard N] [--points P] [--no-alignment] [--limit N] \
        [--decode-threads T] [--part I/P | --ray [ADDRESS] [--parts P]] [--stage DIR]
    python -m data_prep.uco3d index --root UCO3D_ROOT [--set-list L] [--subset S] --out OUT
    python -m data_prep.uco3d merge --out OUT [--subset S] [--parts P]

One sequence becomes ``G`` shard samples of ``V`` views (stratified in time), each view
undistorted, cropped around the undistorted mask's box and resized in one resampling, with
OpenCV cameras in the normalised sequence frame ``x_seq = scale * R_seq_src @ (x_src -
center_src)`` (``R_seq_src`` the stored alignment, the identity with ``--no-alignment``, or the
robust PCA frame). Shard ``i`` (``N`` sequences of the sorted list) is one unit of work; parts
(``--part I/P``, :func:`convert_ray`) write their own records and :func:`merge` checks them all
and writes ``manifest.json``; a rerun redoes only what is missing, with the same bytes. A bad
sequence is skipped and reported by kind; a fault of the whole run raises
:class:`ConversionError` (one line, exit status 2). The whole story: docs/uco3d.md.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import multiprocessing
import os
import queue
import re
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import (
    FIRST_COMPLETED,
    Future,
    ProcessPoolExecutor,
    ThreadPoolExecutor,
    wait,
)
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from data_prep.storage import PARTIAL, Store, is_url
from data_prep.uco3d_format import (
    MetadataError,
    SequenceAnnotation,
    SequenceFault,
    SetListIndex,
    UCO3DMetadata,
    VideoReader,
    check_set_list,
    pytorch3d_ndc_to_opencv,
    read_ply_points,
    safe_join,
    seek_cost,
    set_list_path,
    undistort_pixels,
    undistortion_maps,
)
from lightning_canon.command_line import OneLineArgumentParser
from lightning_canon.data import schema
from lightning_canon.data.shards import MAX_IMAGE_SIDE, out_folder_problem, write_tar

__all__ = [
    "ConversionError",
    "ConvertConfig",
    "build_index",
    "convert",
    "convert_part",
    "convert_ray",
    "convert_sequence",
    "crop_view",
    "main",
    "merge",
    "normalisation",
    "part_range",
    "sample_key",
    "stratified_groups",
]

MANIFEST = "manifest.json"
CONFIG = "conversion-{subset}.json"
PARTS = "parts"
SET_LIST_INDEX = "set_list_index-{subset}.sqlite"
#: one per part: its shards' records; merge turns a complete set of them into ``manifest.json``
PART_MANIFEST = PARTS + "/manifest.{subset}.part-{part}-of-{parts}.json"
#: default local folder (under the system's temporary folder) for files bound for a URL
STAGE = "data_prep-uco3d"
MIN_MASK_PIXELS = 16
MIN_CLOUD_POINTS = 16
#: before the pool starts, sequences are tried from the front until one converts; when this
#: many fail in a row the fault is the dataset's (or the command's), not theirs, and the run stops
PROBE_SEQUENCES = 16
_PLAIN_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


class ConversionError(Exception):
    """A fault of the whole run, not of one sequence: a wrong ``--root``, set list or subset, a
    metadata schema other than uCO3D's, or a failure hitting every sequence. The command line
    prints its message on one line and exits with status 2."""


@dataclass(frozen=True)
class ConvertConfig:
    """Everything a conversion depends on.

    Attributes:
        root: uCO3D dataset root (holds ``metadata.sqlite``).
        out: output folder (shards, ``parts/``, ``manifest.json``).
        set_list: set-list name, ``set_lists/set_lists_<set_list>.sqlite``.
        subset: subset of the set list ("train", "val").
        views: V, views stored per shard sample (the training loader draws its K stratified
            views from them on every visit); a sequence with fewer usable frames stores them all.
        groups_per_sequence: G, shard samples per sequence (groups share no frame while a
            stratum has enough).
        min_views: a sequence with fewer usable annotated frames is skipped (``too_few_frames``).
        cheap_frames: within each temporal stratum take the annotated frames that are cheapest
            to decode (fewest frames between the keyframe a seek lands on and the frame, in both
            videos) instead of random ones.
        size: stored crop size S (square).
        margin: crop padding on each side, as a fraction of the longer mask-box side.
        sequences_per_shard: sequences per shard (the unit of work and of resumption).
        points: at most this many cloud points are stored per group.
        alignment: apply the stored uCO3D alignment (False: identity, the no-PCA ablation).
        limit: convert only the first ``limit`` sequences of the sorted list (None: all).
        mask_threshold: foreground probability above which a mask pixel is object (uCO3D's
            ``box_crop_mask_thr``).
        jpeg_quality: JPEG quality of the stored RGB.
        seed: seed of frame selection and point subsampling (combined with the sequence name).
        workers: processes (0: convert in this process; not part of the resumable identity).
        decode_threads: FFmpeg decoding threads per video capture (0: FFmpeg's default of one
            per core; not part of the identity).
    """

    root: Path
    out: Path | str
    set_list: str = "all-categories"
    subset: str = "train"
    views: int = 24
    groups_per_sequence: int = 1
    min_views: int = 4
    cheap_frames: bool = True
    size: int = 512
    margin: float = 0.5
    sequences_per_shard: int = 64
    points: int = 4096
    alignment: bool = True
    limit: int | None = None
    mask_threshold: float = 0.4
    jpeg_quality: int = 95
    seed: int = 0
    workers: int = 1
    decode_threads: int = 1
    part: tuple[int, int] | None = None
    stage: Path | None = None

    def identity(self) -> dict[str, Any]:
        """The fields that decide the shards' bytes (a resumed run must match them)."""
        skip = {"root", "out", "workers", "decode_threads", "part", "stage"}
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in skip}

    def validate(self) -> None:
        if not _PLAIN_NAME.match(self.subset):
            raise ValueError(f"--subset must match {_PLAIN_NAME.pattern}, got {self.subset!r}")
        set_list_path(self.root, self.set_list)  # validates the name
        if self.views < 1 or self.groups_per_sequence < 1 or self.size < 8:
            raise ValueError("need views >= 1, groups-per-sequence >= 1 and size >= 8")
        if not 1 <= self.min_views <= self.views:
            raise ValueError(f"need 1 <= min-views <= views, got {self.min_views}, {self.views}")
        if self.decode_threads < 0:
            raise ValueError(f"need decode-threads >= 0, got {self.decode_threads}")
        if self.margin < 0 or self.sequences_per_shard < 1 or self.points < 1:
            raise ValueError("need margin >= 0, sequences-per-shard >= 1 and points >= 1")
        if self.part is not None and not 0 <= self.part[0] < self.part[1]:
            raise ValueError(f"--part must be I/N with 0 <= I < N, got {self.part}")


# ------------------------------------------------------------------------------- sequence


def sample_key(sequence_name: str, group: int) -> str:
    """``<sequence_id>_<group>`` made safe: only ``[A-Za-z0-9_-]``; altered names get a hash.

    >>> sample_key("1-234-567", 0)
    '1-234-567_00'
    >>> sample_key("../../evil", 1)
    '______evil-1361ca8c_01'
    """
    safe = re.sub(r"[^A-Za-z0-9_-]", "_", sequence_name)
    if safe != sequence_name or not safe:
        safe = f"{safe}-{hashlib.sha1(sequence_name.encode()).hexdigest()[:8]}"
    return f"{safe}_{group:02d}"


def _rng_for(sequence_name: str, seed: int) -> np.random.Generator:
    digest = hashlib.sha256(f"{seed}:{sequence_name}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def stratified_groups(
    num_frames: int,
    views: int,
    groups: int,
    rng: np.random.Generator,
    cost: np.ndarray | None = None,
) -> np.ndarray:
    """Stratified temporal sampling: (G, V) indices into time-sorted frames.

    The frames are cut into ``views`` contiguous strata of (nearly) equal length. Within each
    stratum the frames are ranked, by ``cost`` when given (ties in random order), else in
    random order, and group ``g`` takes rank ``g mod len``; so each group has one frame per
    stratum, and groups repeat a frame only when a stratum is shorter than ``groups``.

    Args:
        num_frames: number of time-sorted frames, >= ``views``.
        views: V.
        groups: G.
        rng: generator (seeded by sequence name for determinism).
        cost: (num_frames,) price of each frame (e.g. decodes to reach it), or None.

    Returns:
        int64 (G, V) array, increasing along V.
    """
    if num_frames < views:
        raise ValueError(f"need at least {views} frames, got {num_frames}")
    bounds = np.linspace(0, num_frames, views + 1).astype(np.int64)
    out = np.empty((groups, views), np.int64)
    for k in range(views):
        lo, hi = int(bounds[k]), int(bounds[k + 1])
        perm = lo + rng.permutation(hi - lo)
        if cost is not None:
            perm = perm[np.argsort(np.asarray(cost)[perm], kind="stable")]
        out[:, k] = perm[np.arange(groups) % len(perm)]
    return out


def normalisation(points_src: np.ndarray, R_seq_src: np.ndarray | None) -> Any:
    """The sequence normalisation ``x_seq = scale * R @ (x_src - center)``.

    See docs/design.md section 3.

    Args:
        points_src: (N, 3) segmented cloud in the source (SfM) frame.
        R_seq_src: (3, 3) rotation to use (stored alignment or identity), or None for the
            robust PCA frame (:func:`lightning_canon.geometry.pca.pca_frame`).

    Returns:
        :class:`lightning_canon.geometry.pca.PCAFrame` (float64 tensors): with a given
        rotation, ``center = R.T @ (lo + hi) / 2`` and ``scale = 1 / ||hi - lo||`` for the
        per-axis 10th/90th quantiles ``lo, hi`` of ``R @ x`` (Hazen interpolation, as
        ``pca_frame``).
    """
    import torch

    from lightning_canon.geometry.pca import PCAFrame, pca_frame

    if R_seq_src is None:
        return pca_frame(torch.from_numpy(points_src).double())
    z = points_src @ R_seq_src.T  # (N, 3) rows are R @ x
    lo = np.quantile(z, 0.1, axis=0, method="hazen")
    hi = np.quantile(z, 0.9, axis=0, method="hazen")
    diag = float(np.linalg.norm(hi - lo))
    if not np.isfinite(diag) or diag <= 0:
        raise SequenceFault("bad_point_cloud", "the robust box of the cloud is degenerate")
    return PCAFrame(
        R=torch.from_numpy(np.asarray(R_seq_src, np.float64)),
        center=torch.from_numpy(R_seq_src.T @ ((lo + hi) / 2)),
        scale=torch.tensor(1.0 / diag, dtype=torch.float64),
        ok=torch.tensor(True),
    )


def crop_view(
    rgb: np.ndarray,
    mask_prob: np.ndarray,
    K: np.ndarray,
    D: np.ndarray,
    size: int,
    margin: float,
    mask_threshold: float = 0.4,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Undistort, crop around the mask and resize one frame in a single resampling.

    The crop is the square of side ``(1 + 2 margin) * max(w, h)`` centred on the box ``(w, h)``
    of the mask in the *undistorted* image (the mask's outline undistorted point by point). A
    crop wider than ``S`` source pixels is resampled at ``2 S`` (bilinear, through
    :func:`undistortion_maps`; the source is first area-downscaled when the crop covers more
    than ``4 S`` source pixels) and area-averaged to ``S``; a smaller one is resampled straight
    at ``S``. Intrinsics follow exactly: ``K_S = A @ K`` with the crop-resize pixel affine ``A``.

    Args:
        rgb: uint8 (H, W, 3) original (distorted) frame.
        mask_prob: uint8 (H, W) foreground probability x 255.
        K: (3, 3) pixel intrinsics of the original frame (continuous pixels).
        D: (12,) OpenCV-order distortion.
        size: S.
        margin: padding per side as a fraction of the longer box side.
        mask_threshold: probability threshold of the object mask.

    Returns:
        ``(rgb uint8 (S, S, 3), mask uint8 (S, S) 0/255, valid uint8 (S, S) 0/255,
        K float64 (3, 3))``.

    Raises:
        SequenceFault: ``empty_mask`` if fewer than ``MIN_MASK_PIXELS`` object pixels.
    """
    import cv2
    import torch

    from lightning_canon.data.crops import square_box
    from lightning_canon.geometry.cameras import crop_resize_camera, resize_camera

    H, W = mask_prob.shape
    fg = (mask_prob > mask_threshold * 255).astype(np.uint8)
    if int(fg.sum()) < MIN_MASK_PIXELS:
        raise SequenceFault("empty_mask", f"{int(fg.sum())} object pixels")
    contours, _ = cv2.findContours(fg, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    centres = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float64) + 0.5
    corners = np.array([[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5], [0.5, 0.5]])
    outline = (centres[:, None, :] + corners).reshape(-1, 2)  # pixel corners of the boundary
    und = undistort_pixels(outline, K, D)
    (x0, y0), (x1, y1) = und.min(0), und.max(0)
    square = square_box(np.array([x0, y0, x1, y1]), margin)
    side = square[2] - square[0]
    box = torch.from_numpy(square)
    K_t = torch.from_numpy(np.asarray(K, np.float64))

    # Downsampling crops are resampled at 2 S and area-averaged to S (no aliasing); crops with
    # fewer source pixels than S are upsampled straight to S.
    inter = 2 * size if side > size else size
    src_rgb, src_mask, K_src = rgb, mask_prob, K_t
    if side > 2 * inter:  # shrink the source first so the bilinear remap does not alias
        f = inter / side
        w_s, h_s = max(1, round(W * f)), max(1, round(H * f))
        src_rgb = cv2.resize(rgb, (w_s, h_s), interpolation=cv2.INTER_AREA)
        src_mask = cv2.resize(mask_prob, (w_s, h_s), interpolation=cv2.INTER_AREA)
        K_src = resize_camera(K_t, (w_s / W, h_s / H)).K
    K_inter = crop_resize_camera(K_t, box, inter).K
    map_x, map_y = undistortion_maps(K_src.numpy(), D, K_inter.numpy(), (inter, inter))
    remap = dict(interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    rgb_i = cv2.remap(src_rgb, map_x, map_y, **remap)
    mask_i = cv2.remap(src_mask, map_x, map_y, **remap)
    h_src, w_src = src_mask.shape
    inside = (map_x >= -0.5) & (map_x <= w_src - 0.5) & (map_y >= -0.5) & (map_y <= h_src - 0.5)
    valid_i = inside.astype(np.uint8) * 255

    if inter != size:
        shrink = dict(dsize=(size, size), interpolation=cv2.INTER_AREA)
        rgb_i, valid_i, mask_i = (cv2.resize(a, **shrink) for a in (rgb_i, valid_i, mask_i))
        K_inter = resize_camera(K_inter, (size / inter, size / inter)).K
    valid_s = np.where(valid_i >= 128, 255, 0).astype(np.uint8)
    mask_s = np.where(mask_i > mask_threshold * 255, 255, 0).astype(np.uint8) & valid_s
    return rgb_i, mask_s, valid_s, K_inter.numpy()


def _alignment_rotation(
    seq: SequenceAnnotation, use_alignment: bool
) -> tuple[np.ndarray | None, str]:
    """Column-vector ``R_seq_src`` from the stored row-vector ``R_a`` (or None: PCA)."""
    if not use_alignment:
        return np.eye(3), "none"
    if seq.alignment_R is None:
        return None, "pca"
    R = seq.alignment_R.T  # x_aligned = s * (R_a.T @ x + T_a)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise SequenceFault("bad_annotation", "_alignment_R is not a rotation")
    u, _, vt = np.linalg.svd(R)  # re-orthonormalise float32 storage noise
    return u @ vt, "stored"


def convert_sequence(
    name: str, meta_db: UCO3DMetadata, set_index: SetListIndex, cfg: ConvertConfig
) -> tuple[list[schema.SequenceGroup], dict[str, Any]]:
    """Convert one sequence into ``G`` validated :class:`schema.SequenceGroup` samples.

    Args:
        name: sequence name (from the set list).
        meta_db: opened ``metadata.sqlite``.
        set_index: the subset's frames.
        cfg: conversion settings.

    Returns:
        ``(groups, info)``: the groups and a manifest record (category, frames, alignment mode).

    Raises:
        SequenceFault: the sequence cannot be converted (the caller skips it).
    """
    import torch

    from lightning_canon.geometry.pca import apply_similarity, normalize_camera

    seq = meta_db.sequence(name)
    wanted = set_index.frame_numbers(name)
    frames = [
        f
        for f in meta_db.frames(name)
        if f.frame_number in wanted and (f.mask_mass is None or f.mask_mass > 0)
    ]
    if len(frames) < cfg.min_views:
        raise SequenceFault(
            "too_few_frames", f"{len(frames)} usable frames < {cfg.min_views} (--min-views)"
        )
    points = read_ply_points(safe_join(cfg.root, seq.segmented_point_cloud_path, "point_cloud"))
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < MIN_CLOUD_POINTS:
        raise SequenceFault("bad_point_cloud", f"only {len(points)} finite points")
    video_path = safe_join(cfg.root, seq.video_path, "video")
    mask_path = safe_join(cfg.root, seq.mask_video_path, "mask_video")

    R_seq_src, mode = _alignment_rotation(seq, cfg.alignment)
    frame = normalisation(points, R_seq_src)
    rng = _rng_for(name, cfg.seed)
    num_views = min(cfg.views, len(frames))
    views: dict[int, tuple[np.ndarray, ...]] = {}
    threads = cfg.decode_threads
    with (
        VideoReader(video_path, "video", threads) as rgb_video,
        VideoReader(mask_path, "mask_video", threads) as mask_video,
    ):
        cost = None
        if cfg.cheap_frames:  # within a stratum, prefer the frames a seek reaches soonest
            index = np.array([rgb_video.frame_index(f.timestamp) for f in frames])
            cost = seek_cost(index, rgb_video.keyframes) + seek_cost(index, mask_video.keyframes)
        selection = stratified_groups(
            len(frames), num_views, cfg.groups_per_sequence, rng, cost=cost
        )
        needed = sorted(set(selection.ravel().tolist()))  # time order: one pass per video
        stamps = [frames[i].timestamp for i in needed]
        pairs = zip(
            rgb_video.iter_frames(stamps), mask_video.iter_frames(stamps, channel=0), strict=True
        )
        for i, (rgb, mask) in zip(needed, pairs, strict=True):
            fr = frames[i]
            if rgb.shape[:2] != tuple(fr.image_size_hw):
                raise SequenceFault(
                    "bad_annotation", f"frame is {rgb.shape[:2]}, metadata says {fr.image_size_hw}"
                )
            if mask.shape != rgb.shape[:2]:
                import cv2

                mask = cv2.resize(mask, rgb.shape[1::-1], interpolation=cv2.INTER_LINEAR)
            R_cv, t_cv, K = pytorch3d_ndc_to_opencv(
                fr.R, fr.T, fr.focal_length, fr.principal_point, fr.image_size_hw
            )
            try:
                crop = crop_view(
                    rgb, mask, K, fr.distortion, cfg.size, cfg.margin, cfg.mask_threshold
                )
            except SequenceFault as e:
                raise SequenceFault(e.kind, f"frame {fr.frame_number}: {e.message}") from e
            views[i] = (*crop, R_cv, t_cv)

    R_cam_src = torch.from_numpy(np.stack([views[i][4] for i in sorted(views)]))
    t_cam_src = torch.from_numpy(np.stack([views[i][5] for i in sorted(views)]))
    R_cam_seq, t_cam_seq = normalize_camera(R_cam_src, t_cam_src, frame)
    extr = {i: (R_cam_seq[j].numpy(), t_cam_seq[j].numpy()) for j, i in enumerate(sorted(views))}

    keep = np.sort(rng.choice(len(points), size=min(cfg.points, len(points)), replace=False))
    points_seq = apply_similarity(torch.from_numpy(points[keep]), frame).numpy()
    num_frames = max(f.frame_number for f in frames) + 1
    groups = []
    for g, row in enumerate(selection):
        idx = row.tolist()
        group = schema.SequenceGroup(
            key=sample_key(name, g),
            meta=schema.SequenceMeta(
                sequence_id=name,
                category=seq.category or "",
                num_views=num_views,
                image_size=(cfg.size, cfg.size),
                frame_index=[frames[i].frame_number for i in idx],
                num_frames=num_frames,
                R_seq_src=frame.R.tolist(),
                center_src=frame.center.tolist(),
                scale=float(frame.scale),
                source="uco3d",
                split=cfg.subset,
            ),
            rgb=np.stack([views[i][0] for i in idx]),
            mask=np.stack([views[i][1] for i in idx]),
            valid=np.stack([views[i][2] for i in idx]),
            K=np.stack([views[i][3] for i in idx]).astype(np.float32),
            R_cam_seq=np.stack([extr[i][0] for i in idx]).astype(np.float32),
            t_cam_seq=np.stack([extr[i][1] for i in idx]).astype(np.float32),
            points=points_seq.astype(np.float32),
        )
        group.validate()
        groups.append(group)
    info = {
        "sequence_name": name,
        "category": seq.category,
        "super_category": seq.super_category,
        "alignment": mode,
        "groups": [g.key for g in groups],
        "frames": [[frames[i].frame_number for i in r] for r in selection],
    }
    return groups, info


# --------------------------------------------------------------------------------- shards


def _write_tar(store: Store, name: str, samples: Sequence[dict[str, Any]]) -> tuple[int, str]:
    """Write encoded samples as ``name`` (staged, then renamed or uploaded); return (bytes,
    sha256). The bytes are those of :func:`lightning_canon.data.shards.write_tar`."""
    staged = store.staging_path(name)
    write_tar(staged, samples)
    digest = hashlib.sha256()
    with open(staged, "rb") as f:
        while chunk := f.read(1 << 22):
            digest.update(chunk)
    size = staged.stat().st_size
    store.commit(staged, name)
    return size, digest.hexdigest()


def _write_json(store: Store, name: str, obj: Any, shared: bool = True) -> None:
    store.write_bytes(name, json.dumps(obj, indent=1, sort_keys=True).encode(), shared=shared)


def _read_json(store: Store, name: str) -> Any | None:
    """The JSON in ``name``, or None if it is missing or unreadable."""
    try:
        return json.loads(store.read_text(name))
    except (OSError, ValueError):
        return None


def _store(cfg: ConvertConfig) -> Store:
    return Store(cfg.out, stage=cfg.stage)


def _shard_name(cfg: ConvertConfig, index: int) -> str:
    return f"{cfg.subset}-{index:06d}.tar"


def _part_record(cfg: ConvertConfig, index: int) -> str:
    return f"{PARTS}/{cfg.subset}-{index:06d}.json"


def _index_path(cfg: ConvertConfig) -> Path:
    """The set-list index: in ``--out`` when it is a folder, else in the local stage folder
    (named by the set list's path, size and time, so a changed set list is indexed anew)."""
    name = SET_LIST_INDEX.format(subset=cfg.subset)
    if not is_url(cfg.out):
        return Store(cfg.out).local / name
    source = set_list_path(cfg.root, cfg.set_list).resolve()
    stat = source.stat()
    tag = hashlib.sha1(f"{source}:{stat.st_size}:{stat.st_mtime_ns}".encode()).hexdigest()[:12]
    stage = Path(cfg.stage) if cfg.stage is not None else Path(tempfile.gettempdir()) / STAGE
    stage.mkdir(parents=True, exist_ok=True)
    return stage / f"{Path(name).stem}-{tag}.sqlite"


def part_range(num_shards: int, part: int, parts: int) -> range:
    """The shards of part ``part`` of ``parts``: a contiguous range, the ranges of all parts
    covering ``range(num_shards)`` once (a part may be empty when there are more parts than
    shards)."""
    return range(part * num_shards // parts, (part + 1) * num_shards // parts)


def part_manifest_name(subset: str, part: int, parts: int) -> str:
    return PART_MANIFEST.format(subset=subset, part=part, parts=parts)


_WORKER: dict[str, Any] = {}


def _open_inputs(cfg: ConvertConfig) -> tuple[UCO3DMetadata, SetListIndex]:
    key = (str(cfg.root), str(cfg.out), cfg.set_list, cfg.subset)
    if _WORKER.get("key") != key:
        if "meta" in _WORKER:
            _WORKER["meta"].close()
            _WORKER["index"].close()
        meta = UCO3DMetadata(Path(cfg.root) / "metadata.sqlite")
        index = SetListIndex(set_list_path(cfg.root, cfg.set_list), cfg.subset, _index_path(cfg))
        _WORKER.update(key=key, meta=meta, index=index)
    return _WORKER["meta"], _WORKER["index"]


def _init_worker(progress: Any) -> None:
    import cv2

    cv2.setNumThreads(1)  # one core per worker process; the pool provides the parallelism
    _WORKER["progress"] = progress


def _convert_shard(
    cfg: ConvertConfig, index: int, names: list[str], tick: Callable[[bool], None] | None = None
) -> dict[str, Any]:
    """Convert the sequences of shard ``index``, write its tar and its record; return the record."""
    meta_db, set_index = _open_inputs(cfg)
    store = _store(cfg)
    progress = _WORKER.get("progress")
    samples, converted, skipped = [], [], []
    start = time.perf_counter()
    for name in names:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            groups, info = convert_sequence(name, meta_db, set_index, cfg)
            samples += [schema.encode_sample(g, cfg.jpeg_quality) for g in groups]
            seconds = time.perf_counter() - t0
            cpu = time.process_time() - c0
            converted.append({**info, "seconds": round(seconds, 4), "cpu_seconds": round(cpu, 4)})
            ok = True
        except SequenceFault as e:
            skipped.append({"sequence_name": name, "fault": e.kind, "reason": e.message})
            ok = False
        except MetadataError:
            raise  # the metadata as a whole is broken: no sequence would convert
        except Exception as e:  # a broken file must not end a 170k-sequence run
            skipped.append({"sequence_name": name, "fault": "error", "reason": repr(e)})
            ok = False
        if tick is not None:
            tick(ok)
        elif progress is not None:
            progress.put(ok)
    record: dict[str, Any] = {
        "index": index,
        "file": None,
        "bytes": 0,
        "sha256": None,
        "num_samples": len(samples),
        "sequences": names,
        "converted": converted,
        "skipped": skipped,
    }
    if samples:
        name = _shard_name(cfg, index)
        record["bytes"], record["sha256"] = _write_tar(store, name, samples)
        record["file"] = name
    record["seconds"] = round(time.perf_counter() - start, 4)
    record = json.loads(json.dumps(record, default=str))
    _write_json(store, _part_record(cfg, index), record, shared=False)
    return record


def _shard_done(cfg: ConvertConfig, store: Store, index: int) -> dict[str, Any] | None:
    """The shard's record if the shard is complete (record and tar of the recorded size)."""
    record = _read_json(store, _part_record(cfg, index))
    if not isinstance(record, dict):
        return None
    if record.get("file") and store.size(record["file"]) != record.get("bytes"):
        return None
    return record


def _prepare_out(cfg: ConvertConfig, store: Store) -> None:
    """Create the output, check (or record) the settings, withdraw the subset from
    ``manifest.json`` (it is incomplete until merged). Touches no other part's files."""
    store.makedirs()
    store.makedirs(PARTS)
    identity = json.loads(json.dumps(cfg.identity()))
    cfg_name = CONFIG.format(subset=cfg.subset)
    previous = _read_json(store, cfg_name)
    if previous is not None:
        if previous != identity:
            diff = {k: (previous.get(k), v) for k, v in identity.items() if previous.get(k) != v}
            raise ConversionError(
                f"{cfg.out} holds a conversion with other settings {diff} (old, new); "
                "use another --out or delete it"
            )
    else:
        _write_json(store, cfg_name, identity)
    manifest = _read_manifest(store)
    if cfg.subset in manifest["splits"]:  # until merged again, the split is not complete
        del manifest["splits"][cfg.subset]
        _write_json(store, MANIFEST, manifest)


def _drop_own_leftovers(cfg: ConvertConfig, store: Store, shards: range) -> None:
    """Delete the unfinished files of this part's shards (an interrupted writer's); their shard
    is redone. Other parts' files are left alone."""
    if store.local is None:
        return  # uploads are whole objects: nothing unfinished stays at a URL
    for i in shards:
        store.remove(_shard_name(cfg, i) + PARTIAL)
        store.remove(_part_record(cfg, i) + PARTIAL)


def _read_manifest(store: Store) -> dict[str, Any]:
    manifest = _read_json(store, MANIFEST)
    if isinstance(manifest, dict) and manifest.get("converter") == "data_prep.uco3d":
        return manifest
    return {"converter": "data_prep.uco3d", "schema_version": schema.SCHEMA_VERSION, "splits": {}}


def _check_inputs(cfg: ConvertConfig) -> None:
    """Refuse a wrong root, set list, subset or metadata schema before anything is written."""
    metadata = Path(cfg.root) / "metadata.sqlite"
    if not metadata.is_file():
        raise ConversionError(f"--root {cfg.root} is not a uCO3D dataset root: no metadata.sqlite")
    set_list = set_list_path(cfg.root, cfg.set_list)
    if not set_list.is_file():
        have = sorted(p.name for p in set_list.parent.glob("set_lists_*.sqlite"))
        raise ConversionError(
            f"--set-list {cfg.set_list}: no {set_list} (found: {', '.join(have) or 'none'})"
        )
    try:
        UCO3DMetadata(metadata).close()  # checks the tables and columns read
        check_set_list(set_list, cfg.subset)
    except MetadataError as e:
        raise ConversionError(str(e)) from e


def _check_first_sequences(cfg: ConvertConfig, names: Sequence[str]) -> None:
    """Convert sequences from the front until one succeeds; stop the run if none of the first
    :data:`PROBE_SEQUENCES` does (missing videos everywhere, a broken file, a wrong format)."""
    meta_db, set_index = _open_inputs(cfg)
    faults: list[tuple[str, str, str]] = []
    for name in names[:PROBE_SEQUENCES]:
        try:
            convert_sequence(name, meta_db, set_index, cfg)
            return
        except SequenceFault as e:
            faults.append((name, e.kind, e.message))
        except MetadataError as e:
            raise ConversionError(str(e)) from e
        except Exception as e:
            faults.append((name, "error", repr(e)))
    if faults:
        kinds = dict(Counter(kind for _, kind, _ in faults))
        name, kind, message = faults[0]
        raise ConversionError(
            f"the first {len(faults)} sequences all failed {kinds}, e.g. {name!r}: {kind}: "
            f"{message}"
        )


def _start(cfg: ConvertConfig) -> tuple[Store, list[str], list[tuple[int, list[str]]]]:
    """Validate, check the inputs, prepare the output and plan the shards (all of them)."""
    try:
        cfg.validate()
        store = _store(cfg)
    except (ValueError, ImportError) as e:
        raise ConversionError(str(e)) from e
    _check_inputs(cfg)
    _prepare_out(cfg, store)
    try:
        _, set_index = _open_inputs(cfg)
    except MetadataError as e:
        raise ConversionError(str(e)) from e
    names = set_index.sequence_names()
    if cfg.limit is not None:
        names = names[: cfg.limit]
    n = cfg.sequences_per_shard
    tasks = [(i, names[i * n : (i + 1) * n]) for i in range((len(names) + n - 1) // n)]
    return store, names, tasks


def build_index(cfg: ConvertConfig) -> Path:
    """Build the set-list index of ``cfg`` (the ``index`` step, before parts start); return its
    path. Parts find it built; without this step the first parts to start build it at once."""
    try:
        cfg.validate()
    except ValueError as e:
        raise ConversionError(str(e)) from e
    _check_inputs(cfg)
    if not is_url(cfg.out):
        Store(cfg.out).makedirs()
    try:
        _, set_index = _open_inputs(cfg)
    except MetadataError as e:
        raise ConversionError(str(e)) from e
    return set_index.index_path


def convert_part(
    cfg: ConvertConfig, show_progress: bool = True, check_first: bool = True
) -> dict[str, Any]:
    """Convert (or resume) the shards of part ``cfg.part`` (all shards when None) and write its
    part manifest ``parts/manifest.<subset>.part-I-of-N.json``; return that manifest.

    Args:
        cfg: settings.
        show_progress: draw a tqdm bar (sequences/s and ETA) on stderr.
        check_first: before converting, try sequences until one converts (a fault of the
            whole run stops here); a driver that checked already passes False.
    """
    from tqdm import tqdm

    store, names, tasks = _start(cfg)
    part, parts = cfg.part or (0, 1)
    num_shards = len(tasks)
    own = part_range(num_shards, part, parts)
    _drop_own_leftovers(cfg, store, own)
    tasks = [tasks[i] for i in own]
    records = {i: r for i, _ in tasks if (r := _shard_done(cfg, store, i)) is not None}
    pending = [(i, chunk) for i, chunk in tasks if i not in records]
    if check_first and pending and not any(r["converted"] for r in records.values()):
        _check_first_sequences(cfg, [name for _, chunk in pending for name in chunk])
    bar = tqdm(
        total=sum(len(c) for _, c in pending),
        unit="seq",
        desc=f"uco3d {cfg.subset}" + (f" part {part}/{parts}" if cfg.part else ""),
        disable=not show_progress,
        smoothing=0.05,
    )
    skipped_count = 0

    def tick(ok: bool) -> None:
        nonlocal skipped_count
        skipped_count += not ok
        bar.set_postfix(skipped=skipped_count, refresh=False)
        bar.update(1)

    start = time.perf_counter()
    if cfg.workers <= 0:
        for i, chunk in pending:
            records[i] = _convert_shard(cfg, i, chunk, tick)
    elif pending:
        ctx = multiprocessing.get_context("spawn")
        progress = ctx.Queue()

        def drain(timeout: float) -> None:  # the workers' ticks queued so far
            with contextlib.suppress(queue.Empty):
                while True:
                    tick(progress.get(timeout=timeout))

        with ProcessPoolExecutor(
            max_workers=cfg.workers, mp_context=ctx, initializer=_init_worker, initargs=(progress,)
        ) as pool:
            futures: dict[Future, int] = {
                pool.submit(_convert_shard, cfg, i, chunk): i for i, chunk in pending
            }
            remaining = set(futures)
            try:
                while remaining:
                    drain(0.2)
                    done, remaining = wait(remaining, timeout=0, return_when=FIRST_COMPLETED)
                    for fut in done:
                        records[futures[fut]] = fut.result()
            except BaseException:  # Ctrl-C or a dead worker: drop the queued shards, keep done ones
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            drain(0.05)
    bar.close()
    summary = {
        "converter": "data_prep.uco3d",
        "subset": cfg.subset,
        "part": part,
        "parts": parts,
        "num_shards": num_shards,
        "num_sequences": len(names),
        "config": json.loads(json.dumps(cfg.identity())),
        "shards": list(own),
        "records": [records[i] for i, _ in tasks],
        "timing": {
            "this_run_seconds": round(time.perf_counter() - start, 3),
            "this_run_sequences": sum(len(c) for _, c in pending),
            "workers": cfg.workers,
        },
    }
    _write_json(store, part_manifest_name(cfg.subset, part, parts), summary, shared=False)
    return summary


def _complete_parts(store: Store, subset: str, parts: int | None) -> list[dict[str, Any]]:
    """The part manifests of one complete set of parts (all ``I`` of one ``N``)."""
    pattern = re.compile(rf"{PARTS}/manifest\.{re.escape(subset)}\.part-(\d+)-of-(\d+)\.json")
    found: dict[int, dict[int, str]] = {}
    for name in store.list(PARTS, f"manifest.{subset}.part-*-of-*.json"):
        m = pattern.fullmatch(name)
        if m and int(m.group(1)) < int(m.group(2)):
            found.setdefault(int(m.group(2)), {})[int(m.group(1))] = name
    if parts is not None:
        found = {parts: found.get(parts, {})}
    complete = sorted(n for n, have in found.items() if len(have) == n)
    if not complete:
        if not any(found.values()):
            raise ConversionError(
                f"{store.location} holds no part manifest of subset {subset!r} "
                f"({PARTS}/manifest.{subset}.part-I-of-N.json): convert its parts first"
            )
        n, have = max(found.items(), key=lambda kv: len(kv[1]) / kv[0])
        missing = [i for i in range(n) if i not in have]
        shown = ", ".join(f"{i}/{n}" for i in missing[:10]) + (" ..." if len(missing) > 10 else "")
        raise ConversionError(
            f"{len(missing)} of {n} parts of subset {subset!r} have not finished: run "
            f"--part {shown} (again), then merge"
        )
    n = complete[0]
    manifests = []
    for i in range(n):
        manifest = _read_json(store, found[n][i])
        ok = isinstance(manifest, dict) and (manifest.get("part"), manifest.get("parts")) == (i, n)
        if not ok:
            raise ConversionError(
                f"{store.url(found[n][i])} is unreadable: run --part {i}/{n} again"
            )
        manifests.append(manifest)
    return manifests


def merge(
    out: str | os.PathLike, subset: str = "train", parts: int | None = None, hash_workers: int = 8
) -> dict[str, Any]:
    """Check the finished parts of ``subset`` in ``out`` and write its entry of ``manifest.json``.

    Every shard is checked once: present, of the recorded size and sha256, listed by exactly one
    part, the parts covering every shard; no unfinished or unlisted shard of the subset is left.

    Args:
        out: the output folder or URL of the parts.
        subset: the subset to merge.
        parts: N of the parts to merge (default: the one set of parts that is complete).
        hash_workers: threads reading shards to hash them.

    Returns:
        The subset's entry of ``manifest.json`` (same layout as a single-process run's).
    """
    if not _PLAIN_NAME.match(subset):
        raise ConversionError(f"--subset must match {_PLAIN_NAME.pattern}, got {subset!r}")
    store = Store(out)
    identity = _read_json(store, CONFIG.format(subset=subset))
    if identity is None:
        raise ConversionError(
            f"{out} holds no conversion of subset {subset!r} (no {CONFIG.format(subset=subset)})"
        )
    manifests = _complete_parts(store, subset, parts)
    n = len(manifests)
    num_shards = {m.get("num_shards") for m in manifests}
    if len(num_shards) != 1 or any(m.get("config") != identity for m in manifests):
        raise ConversionError(
            f"the {n} parts of subset {subset!r} in {out} disagree on the shards or the settings "
            f"of {CONFIG.format(subset=subset)}: rerun the parts with the same command"
        )
    total = num_shards.pop()
    seen: Counter = Counter()
    records: dict[int, dict[str, Any]] = {}
    for m in manifests:
        own = list(part_range(total, m["part"], n))
        listed = [int(r["index"]) for r in m["records"]]
        if m["shards"] != own or listed != own:
            raise ConversionError(
                f"part {m['part']}/{n} lists shards {listed[:3]}... but owns {own[:3]}...: "
                f"run --part {m['part']}/{n} again"
            )
        seen.update(listed)
        records.update({int(r["index"]): r for r in m["records"]})
    twice = sorted(i for i, c in seen.items() if c > 1)
    lacking = sorted(set(range(total)) - set(seen))
    if twice or lacking:
        raise ConversionError(
            f"shards listed twice {twice[:5]} or by no part {lacking[:5]} in {out}: merge the "
            "parts of one --part I/N set"
        )
    ordered = [records[i] for i in range(total)]
    files = {r["file"] for r in ordered if r["file"]}
    on_disk = store.list("", f"{subset}-*")
    unfinished = [f for f in on_disk if f.endswith(PARTIAL)]
    unfinished += [f for f in store.list(PARTS, f"{subset}-*{PARTIAL}")]
    if unfinished:
        raise ConversionError(
            f"{store.url(unfinished[0])} is unfinished: a part is still running or was killed; "
            "rerun it (it finds its finished shards), then merge"
        )
    stray = [f for f in on_disk if re.fullmatch(rf"{re.escape(subset)}-\d{{6}}\.tar", f)]
    stray = sorted(set(stray) - files)
    if stray:
        raise ConversionError(
            f"{store.url(stray[0])} is listed by no part: the folder mixes conversions; delete it"
        )

    def check(record: dict[str, Any]) -> str | None:
        name = record["file"]
        size = store.size(name)
        if size is None:
            return f"{store.url(name)} is missing"
        if size != record["bytes"]:
            return f"{store.url(name)} is {size} bytes, its part records {record['bytes']}"
        if store.sha256(name) != record["sha256"]:
            return f"{store.url(name)} does not have the sha256 its part records"
        return None

    with ThreadPoolExecutor(max(1, hash_workers)) as pool:
        problems = [p for p in pool.map(check, [r for r in ordered if r["file"]]) if p]
    if problems:
        shard_part = {
            r["file"]: (m["part"], n) for m in manifests for r in m["records"] if r["file"]
        }
        bad = re.search(rf"{re.escape(subset)}-\d{{6}}\.tar", problems[0]).group(0)
        i, _ = shard_part[bad]
        raise ConversionError(
            f"{problems[0]} ({len(problems)} bad shard(s)): run --part {i}/{n} again, then merge"
        )
    converted = [c for r in ordered for c in r["converted"]]
    skipped = [s for r in ordered for s in r["skipped"]]
    if not converted:
        kinds = dict(Counter(s["fault"] for s in skipped))
        raise ConversionError(
            f"no sequence of {manifests[0]['num_sequences']} converted (skipped by fault: {kinds})"
        )
    timings = [m["timing"] for m in manifests]
    split = {
        "config": identity,
        "shards": [r["file"] for r in ordered if r["file"]],
        "sequences": len(converted),
        "categories": dict(sorted(Counter(str(c["category"]) for c in converted).items())),
        "num_sequences": manifests[0]["num_sequences"],
        "num_converted": len(converted),
        "num_skipped": len(skipped),
        "num_samples": sum(r["num_samples"] for r in ordered),
        "skipped_by_fault": dict(sorted(Counter(s["fault"] for s in skipped).items())),
        "shard_files": [
            {k: r[k] for k in ("file", "bytes", "sha256", "num_samples", "sequences")}
            for r in ordered
            if r["file"]
        ],
        "converted": [
            {k: v for k, v in c.items() if k not in ("seconds", "cpu_seconds")} for c in converted
        ],
        "skipped": skipped,
        "timing": {
            "parts": n,
            "this_run_seconds": max(t["this_run_seconds"] for t in timings),
            "this_run_sequences": sum(t["this_run_sequences"] for t in timings),
            "workers": sum(max(1, int(t["workers"])) for t in timings),
            "median_seconds_per_converted_sequence": round(
                float(np.median([c["seconds"] for c in converted])), 4
            ),
            "median_cpu_seconds_per_converted_sequence": round(
                float(np.median([c["cpu_seconds"] for c in converted])), 4
            ),
            "cpu_seconds_converted": round(sum(c["cpu_seconds"] for c in converted), 3),
        },
    }
    split = json.loads(json.dumps(split, default=str))
    manifest = _read_manifest(store)
    manifest["splits"][subset] = split
    _write_json(store, MANIFEST, manifest)
    return split


def convert(cfg: ConvertConfig, show_progress: bool = True) -> dict[str, Any]:
    """Run (or resume) the conversion of one subset into ``cfg.out`` in one process (pool).

    ``manifest.json`` holds one entry per converted subset under ``"splits"``; the entry of
    ``cfg.subset`` is removed when the run starts and written when it ends. With ``cfg.part``
    set only that part is converted and the entry is left to :func:`merge`.

    Args:
        cfg: settings.
        show_progress: draw a tqdm bar (sequences/s and ETA) on stderr.

    Returns:
        The subset's entry of ``manifest.json``, or with ``cfg.part`` the part manifest.
    """
    summary = convert_part(cfg, show_progress)
    if cfg.part is not None:
        return summary
    if not any(r["converted"] for r in summary["records"]):
        kinds = dict(Counter(s["fault"] for r in summary["records"] for s in r["skipped"]))
        raise ConversionError(
            f"no sequence of {summary['num_sequences']} converted (skipped by fault: {kinds})"
        )
    return merge(cfg.out, cfg.subset, parts=1)


def _ray_part(cfg: ConvertConfig) -> dict[str, Any]:
    summary = convert_part(cfg, show_progress=False, check_first=False)
    return {"part": summary["part"], "timing": summary["timing"]}


def convert_ray(
    cfg: ConvertConfig, address: str | None = None, parts: int | None = None
) -> dict[str, Any]:
    """Convert on a Ray cluster: one Ray task (one CPU) per part, then :func:`merge`.

    The driver checks the inputs, builds the set-list index and tries the first sequences;
    the tasks need the same ``--root`` path and ``--out`` (a shared folder or a URL).

    Args:
        cfg: settings (``part`` must be None; ``workers`` is ignored: one process per task).
        address: the cluster to join (None: ``RAY_ADDRESS`` or a new local instance). An
            initialised Ray (``ray.init`` already called) is used as it is.
        parts: number of parts (default: one per shard).
    """
    try:
        import ray
    except ImportError:
        raise ConversionError(
            "--ray needs ray: pip install -e '.[cluster]' (or pip install ray)"
        ) from None
    if cfg.part is not None:
        raise ConversionError("--ray converts every part: drop --part")
    if parts is not None and parts < 1:
        raise ConversionError(f"need --parts >= 1, got {parts}")
    _, names, tasks = _start(cfg)
    if not tasks:
        raise ConversionError(f"subset {cfg.subset!r} holds no sequence")
    _check_first_sequences(cfg, names)
    n = min(parts or len(tasks), len(tasks))
    if not ray.is_initialized():
        ray.init(address=address, log_to_driver=False)
    remote = ray.remote(num_cpus=1, max_retries=2)(_ray_part)
    refs = [remote.remote(replace(cfg, part=(i, n), workers=0)) for i in range(n)]
    ray.get(refs)
    return merge(cfg.out, cfg.subset, parts=n)


def _parse_part(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    m = re.fullmatch(r"(\d+)/(\d+)", text.strip())
    if not m or not int(m.group(1)) < int(m.group(2)):
        raise ConversionError(f"--part must be I/N with 0 <= I < N, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _location(text: str) -> str | Path:
    return text if is_url(text) else Path(text.removeprefix("file://"))


def _parse(argv: Sequence[str] | None) -> tuple[ConvertConfig, argparse.Namespace]:
    p = OneLineArgumentParser(
        prog="python -m data_prep.uco3d",
        description="uCO3D -> lightning_canon training shards. Steps other than converting: "
        "'python -m data_prep.uco3d index ...' (build the set-list index before parts start) "
        "and 'python -m data_prep.uco3d merge --out OUT' (check the parts, write manifest.json).",
    )
    p.add_argument("--root", type=Path, required=True, help="uCO3D dataset root")
    p.add_argument("--set-list", default="all-categories", help="set_lists_<name>.sqlite")
    p.add_argument("--subset", default="train", help="subset of the set list (train, val)")
    p.add_argument(
        "--out", type=_location, required=True, help="output folder or URL (s3://, memory://)"
    )
    p.add_argument("--views", type=int, default=24, help="V views stored per sample")
    p.add_argument("--groups-per-sequence", type=int, default=1, help="G samples per sequence")
    p.add_argument("--min-views", type=int, default=4, help="skip sequences with fewer frames")
    p.add_argument(
        "--random-frames",
        action="store_true",
        help="random frames per stratum, not the cheapest to decode",
    )
    p.add_argument("--size", type=int, default=512, help="stored crop size S (square)")
    p.add_argument("--margin", type=float, default=0.5, help="crop padding per side / box side")
    p.add_argument("--sequences-per-shard", type=int, default=64)
    p.add_argument("--points", type=int, default=4096, help="max cloud points stored per group")
    p.add_argument("--workers", type=int, default=1, help="processes (0: in this process)")
    p.add_argument("--decode-threads", type=int, default=1, help="FFmpeg threads per video")
    p.add_argument("--no-alignment", action="store_true", help="identity R_seq_src (no-PCA)")
    p.add_argument("--limit", type=int, default=None, help="first N sequences (sorted)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--part", default=None, help="I/N: convert only part I of N (then run merge once)"
    )
    p.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run the parts as Ray tasks, then merge (no ADDRESS: RAY_ADDRESS or a local Ray)",
    )
    p.add_argument("--parts", type=int, default=None, help="with --ray: parts (default: shards)")
    p.add_argument(
        "--stage", type=Path, default=None, help="local folder for shards bound for a URL"
    )
    a = p.parse_args(argv)
    for flag, value, least in (
        ("--views", a.views, 1),
        ("--groups-per-sequence", a.groups_per_sequence, 1),
        ("--min-views", a.min_views, 1),
        ("--size", a.size, 8),
        ("--sequences-per-shard", a.sequences_per_shard, 1),
        ("--points", a.points, 1),
        ("--workers", a.workers, 0),
        ("--decode-threads", a.decode_threads, 1),
        ("--limit", 1 if a.limit is None else a.limit, 1),
    ):
        if value < least:
            p.error(f"{flag} must be >= {least}, got {value}")
    if a.size > MAX_IMAGE_SIDE:
        p.error(f"--size must be <= {MAX_IMAGE_SIDE}, got {a.size}")
    if not (a.margin >= 0.0 and math.isfinite(a.margin)):  # NaN fails too
        p.error(f"--margin must be a finite number >= 0, got {a.margin}")
    if not is_url(a.out) and out_folder_problem(a.out) is not None:
        p.error(out_folder_problem(a.out))
    if a.parts is not None and a.parts < 1:
        p.error(f"--parts must be >= 1, got {a.parts}")
    given = {f.name for f in fields(ConvertConfig)} & vars(a).keys() - {"part"}
    cfg = ConvertConfig(
        **{name: getattr(a, name) for name in given},
        cheap_frames=not a.random_frames,
        alignment=not a.no_alignment,
    )
    return cfg, a


def _fail(e: Exception) -> None:
    print(f"python -m data_prep.uco3d: error: {e}", file=sys.stderr)
    raise SystemExit(2) from None


def _report(manifest: dict[str, Any], out: Any) -> None:
    t = manifest["timing"]
    rate = t["this_run_sequences"] / t["this_run_seconds"] if t["this_run_seconds"] > 0 else 0.0
    print(
        f"{manifest['num_converted']} converted, {manifest['num_skipped']} skipped "
        f"{manifest['skipped_by_fault']}, {len(manifest['shards'])} shards in {out}; "
        f"this run: {t['this_run_sequences']} sequences in {t['this_run_seconds']:.1f} s "
        f"({rate:.3f} seq/s with {t['workers']} worker(s) in {t['parts']} part(s))",
        file=sys.stderr,
    )


def _main_merge(argv: Sequence[str]) -> None:
    p = OneLineArgumentParser(
        prog="python -m data_prep.uco3d merge",
        description="Check every shard of the finished parts once and write manifest.json.",
    )
    p.add_argument("--out", type=_location, required=True, help="output folder or URL")
    p.add_argument("--subset", default="train")
    p.add_argument("--parts", type=int, default=None, help="N of the parts (default: the one set)")
    a = p.parse_args(argv)
    try:
        manifest = merge(a.out, a.subset, parts=a.parts)
    except (ConversionError, ImportError, OSError) as e:
        _fail(e)
    _report(manifest, a.out)


def _main_index(argv: Sequence[str]) -> None:
    p = OneLineArgumentParser(
        prog="python -m data_prep.uco3d index",
        description="Build the set-list index that every part of a conversion reads.",
    )
    p.add_argument("--root", type=Path, required=True)
    p.add_argument("--set-list", default="all-categories")
    p.add_argument("--subset", default="train")
    p.add_argument("--out", type=_location, required=True, help="output folder or URL")
    p.add_argument("--stage", type=Path, default=None)
    a = p.parse_args(argv)
    cfg = ConvertConfig(a.root, a.out, set_list=a.set_list, subset=a.subset, stage=a.stage)
    try:
        path = build_index(cfg)
    except (ConversionError, MetadataError) as e:
        _fail(e)
    print(path)


def main(argv: Sequence[str] | None = None) -> None:
    """CLI entry point (see the module docstring)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["merge"]:
        return _main_merge(argv[1:])
    if argv[:1] == ["index"]:
        return _main_index(argv[1:])
    cfg, a = _parse(argv)
    try:
        if a.ray is not None:
            if a.part is not None:
                raise ConversionError("--ray converts every part: drop --part")
            manifest = convert_ray(cfg, address=a.ray or None, parts=a.parts)
        else:
            if a.parts is not None:
                raise ConversionError("--parts goes with --ray; for one part use --part I/N")
            cfg = replace(cfg, part=_parse_part(a.part))
            manifest = convert(cfg, show_progress=True)
    except (ConversionError, MetadataError) as e:
        _fail(e)
    if cfg.part is not None:
        t = manifest["timing"]
        print(
            f"part {cfg.part[0]}/{cfg.part[1]}: shards {manifest['shards'][:1]}..."
            f"{manifest['shards'][-1:]} done ({t['this_run_sequences']} sequences converted "
            f"in {t['this_run_seconds']:.1f} s); merge once every part is done: "
            f"python -m data_prep.uco3d merge --out {cfg.out} --subset {cfg.subset}",
            file=sys.stderr,
        )
        return
    _report(manifest, cfg.out)


if __name__ == "__main__":
    main()
