"""The synthetic world (docs/design.md section 11), written as shards in the schema of
:mod:`lightning_canon.data.schema` (``python -m data_prep.synthetic`` is its command line).

Each sequence is one procedural instance (:mod:`lightning_canon.data.procedural`) filmed by an
orbit of
``F`` cameras around its up axis, rendered over a random textured background, and
"reconstructed" the way SfM would: the sequence lives in its own random source frame (rotation,
scale in [0.5, 3], translation), its cameras carry ~1-2 deg of rotation noise and a little
translation noise, and its sparse cloud (surface points seen by the cameras, Gaussian noise,
5-10 % outliers) is normalised and PCA-aligned from that noisy cloud (docs/design.md section 3). The
stored sequence frame therefore differs between sequences by axis permutations and flips, as
real SfM+PCA frames do. The truth (object-to-camera rotations, ``R_seq_obj``, the symmetry class)
goes to ``gt.json`` only.

The categories come from a world (:data:`lightning_canon.data.procedural.WORLDS`: ``demo``, the
default, or ``transfer``), or are named one by one. Splits: ``train``; ``val`` (held-out
*instances* of the training categories); ``heldout`` (every sequence of the held-out
*categories*). Shards are ``{split}-{index:06d}.tar``, categories mixed in sequence order; with
``shard_by_category`` the ``train`` and ``val`` splits are written one category per shard,
``{split}-{category}-{index:06d}.tar`` (so that a run can train on some of the categories by
choosing files, :func:`category_of_shard`), while ``heldout`` stays mixed. ``manifest.json`` is
written last; a folder without it is not a complete dataset.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lightning_canon.data import schema
from lightning_canon.data.procedural import (
    CATEGORIES,
    SYMMETRY,
    WORLDS,
    ProceduralMesh,
    World,
    make_instance,
)
from lightning_canon.data.shards import MAX_IMAGE_SIDE, ShardWriter, out_folder_problem

__all__ = [
    "CATEGORY_SPLITS",
    "SPLITS",
    "SequencePlan",
    "category_of_shard",
    "check_arguments",
    "generate_dataset",
    "generate_sequence",
    "plan_sequences",
    "resolve_categories",
]

SPLITS: tuple[str, ...] = ("train", "val", "heldout")
#: The splits written one category per shard under ``shard_by_category``.
CATEGORY_SPLITS: tuple[str, ...] = ("train", "val")
MANIFEST = "manifest.json"
_CATEGORY_SHARD = re.compile(r"^(?P<split>[a-z]+)-(?P<category>[a-z][a-z0-9_]*)-\d{6}\.tar$")


def category_of_shard(name: str) -> str | None:
    """The category of a shard written one category per shard, from its file name.

    ``"train-office_chair-000003.tar"`` -> ``"office_chair"``; a mixed shard
    (``"train-000003.tar"``) or any other name -> None.
    """
    match = _CATEGORY_SHARD.match(os.path.basename(name))
    return match.group("category") if match else None


@dataclass(frozen=True)
class SequencePlan:
    """What sequence ``index`` is: its category and split (decided before any rendering)."""

    index: int
    category: str
    split: str


def plan_sequences(
    sequences: int,
    categories: Sequence[str],
    heldout_categories: Sequence[str],
    val_fraction: float,
) -> list[SequencePlan]:
    """Assign categories round-robin and splits deterministically.

    Sequence ``i`` gets ``categories[i % len(categories)]``. Sequences of a held-out category go
    to ``heldout``. Within each other category, its ``k``-th sequence goes to ``val`` when
    ``floor((k + 1) * val_fraction + o_c) > floor(k * val_fraction + o_c)``, with an offset
    ``o_c`` staggered over the categories, so every category holds out about ``val_fraction`` of
    its sequences and small datasets spread their few ``val`` sequences over the categories. If
    that selects nothing while ``val_fraction > 0`` and two or more training sequences exist,
    the last training sequence goes to ``val``. Everything else is ``train``.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if not categories:
        raise ValueError("need at least one category")
    held = set(heldout_categories)
    cats = [categories[i % len(categories)] for i in range(sequences)]
    training = [c for c in dict.fromkeys(categories) if c not in held]
    offset = {c: 1.0 - (j + 0.5) / len(training) for j, c in enumerate(training)}
    seen: Counter[str] = Counter()
    splits = []
    for c in cats:
        if c in held:
            splits.append("heldout")
            continue
        k = seen[c]
        seen[c] += 1
        cross = math.floor((k + 1) * val_fraction + offset[c]) > math.floor(
            k * val_fraction + offset[c]
        )
        splits.append("val" if cross else "train")
    train_idx = [i for i, s in enumerate(splits) if s != "heldout"]
    if val_fraction > 0 and "val" not in splits and len(train_idx) >= 2:
        splits[train_idx[-1]] = "val"
    return [SequencePlan(i, c, s) for i, (c, s) in enumerate(zip(cats, splits, strict=True))]


# ----------------------------------------------------------------------------- cameras


def _look_at(center: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """OpenCV rotation R_cam_obj of a camera at ``center`` looking at ``target``, +y_obj up.

    Rows are the camera axes in object coordinates: z forward, x = z cross up (image right),
    y = z cross x (image down), then rolled by ``roll`` about z.
    """
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    c, s = math.cos(roll), math.sin(roll)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R


# The world is drawn in numpy float64 and stored bit for bit: the same maths through torch or
# kornia (lightning_canon.geometry.rotations, kornia.geometry.conversions) rounds differently in
# the last bit and would change the shards a seed gives.
def _rodrigues(w: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(w)
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _orbit(
    rng: np.random.Generator, frames: int, size: int, vertices: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-sequence intrinsics and per-frame true cameras ``x_cam = R_cam_obj @ x_obj + t``.

    The orbit circles the up axis (start azimuth random, sweep 180-360 deg either way) with a
    smoothly varying elevation in [5, 50] deg and slightly breathing distance; the base distance
    is set so the projected object spans a random 45-80 % of the frame on average.

    Returns:
        K (3, 3), R_cam_obj (F, 3, 3), t_cam_obj (F, 3), camera centres (F, 3) in the object frame.
    """
    fov = math.radians(rng.uniform(35.0, 60.0))
    focal = 0.5 * size / math.tan(0.5 * fov)
    cx, cy = size / 2 + rng.uniform(-0.02, 0.02, size=2) * size
    K = np.array([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]])

    s = np.arange(frames) / frames
    sweep = math.radians(rng.uniform(180.0, 360.0)) * rng.choice([-1.0, 1.0])
    azim = rng.uniform(0, 2 * math.pi) + sweep * s
    elev_mid, elev_amp = rng.uniform(12.0, 40.0), rng.uniform(3.0, 12.0)
    wave = np.sin(rng.uniform(0, 2 * math.pi) + 2 * math.pi * rng.uniform(0.5, 1.5) * s)
    elev = np.radians(np.clip(elev_mid + elev_amp * wave, 5.0, 50.0))
    breathe = 1 + rng.uniform(0.02, 0.06) * np.sin(rng.uniform(0, 2 * math.pi) + 2 * math.pi * s)
    directions = np.stack(
        [np.sin(azim) * np.cos(elev), np.sin(elev), np.cos(azim) * np.cos(elev)], axis=1
    )  # (F, 3) unit vectors from the object to the camera
    targets = rng.normal(0.0, 0.02, size=(frames, 3))
    rolls = np.radians(rng.normal(0.0, 1.5, size=frames))
    R = np.stack([_look_at(d, tg, r) for d, tg, r in zip(directions, targets, rolls, strict=True)])

    # Apparent extent scales like 1 / distance: measure it at distance 1 from a far camera.
    radius = float(np.linalg.norm(vertices, axis=1).max())
    far = 10.0 * radius
    x_cam = vertices[None] @ R.transpose(0, 2, 1) + far * np.array([0.0, 0.0, 1.0])  # (F, N, 3)
    uv = x_cam[..., :2] / x_cam[..., 2:]
    extent = (uv.max(1) - uv.min(1)).max(1).mean() * far  # at unit distance, in focal units
    fill = rng.uniform(0.45, 0.8)
    dist = max(extent * focal / (fill * size), 1.5 * radius)
    centres = (dist * breathe)[:, None] * directions
    t = -np.einsum("fij,fj->fi", R, centres)
    return K, R, t, centres


# ----------------------------------------------------------------------------- appearance


def _background(rng: np.random.Generator, size: int) -> np.ndarray:
    """A random textured (never plain) float RGB canvas of (size, size, 3) in [0, 1]."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64) / size
    base = rng.uniform(0.1, 0.9, size=3)
    img = np.broadcast_to(base, (size, size, 3)).copy()
    kinds = rng.choice(
        ["noise", "stripes", "blobs", "checker"], size=int(rng.integers(1, 3)), replace=False
    )
    for kind in kinds:
        color = rng.uniform(0.0, 1.0, size=3)
        if kind == "noise":
            cells = int(rng.integers(4, 16))
            coarse = rng.random((cells + 1, cells + 1))
            iy = (yy * cells).astype(int)
            ix = (xx * cells).astype(int)
            fy, fx = yy * cells - iy, xx * cells - ix
            w = (
                coarse[iy, ix] * (1 - fy) * (1 - fx)
                + coarse[iy + 1, ix] * fy * (1 - fx)
                + coarse[iy, ix + 1] * (1 - fy) * fx
                + coarse[iy + 1, ix + 1] * fy * fx
            )
            w = w + 0.25 * rng.random((size, size))
            alpha = rng.uniform(0.4, 0.9) * np.clip(w, 0, 1)
        elif kind == "stripes":
            theta = rng.uniform(0, math.pi)
            freq = rng.uniform(3.0, 14.0)
            u = xx * math.cos(theta) + yy * math.sin(theta)
            alpha = rng.uniform(0.4, 0.9) * (0.5 + 0.5 * np.sin(2 * math.pi * freq * u))
        elif kind == "blobs":
            alpha = np.zeros((size, size))
            for _ in range(int(rng.integers(4, 12))):
                c = rng.random(2)
                r = rng.uniform(0.03, 0.15)
                alpha = np.maximum(
                    alpha, ((xx - c[0]) ** 2 + (yy - c[1]) ** 2 < r * r).astype(float)
                )
                color = rng.uniform(0, 1, size=3) if rng.random() < 0.5 else color
            alpha *= rng.uniform(0.5, 1.0)
        else:
            cells = int(rng.integers(3, 10))
            alpha = rng.uniform(0.3, 0.7) * (
                ((xx * cells).astype(int) + (yy * cells).astype(int)) % 2
            )
        img = img * (1 - alpha[..., None]) + color * alpha[..., None]
    return img


def _imperfect_mask(rng: np.random.Generator, silhouette: np.ndarray) -> np.ndarray:
    """Silhouette (H, W) bool -> uint8 0/255 with random erosion/dilation and blobs."""
    import cv2

    mask = silhouette.astype(np.uint8) * 255
    op = rng.random()
    kernel = np.ones((3, 3), np.uint8)
    if op < 0.3:
        mask = cv2.erode(mask, kernel, iterations=1)
    elif op < 0.6:
        mask = cv2.dilate(mask, kernel, iterations=int(rng.integers(1, 3)))
    size = mask.shape[0]
    edge = np.argwhere(cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, kernel) > 0)
    for _ in range(int(rng.integers(0, 4))):
        if len(edge) == 0:
            break
        y, x = edge[rng.integers(len(edge))]
        radius = int(rng.integers(1, max(2, size // 24)))
        cv2.circle(mask, (int(x), int(y)), radius, 255 if rng.random() < 0.5 else 0, -1)
    return mask


def _shade(
    mesh: ProceduralMesh,
    raster_face: np.ndarray,
    raster_points: np.ndarray,
    centres: np.ndarray,
    light: np.ndarray,
    ambient: float,
    diffuse: float,
    tint: np.ndarray,
) -> np.ndarray:
    """Lambertian colour per covered pixel: (F, H, W) face index -> (F, H, W, 3) RGB in [0, 1].

    Face normals are turned towards the camera (the rasterizer does not cull back faces); a key
    light fixed in the object frame plus a weak headlight.
    """
    tri = mesh.vertices[mesh.faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True).clip(1e-12)
    covered = raster_face >= 0
    fi = np.where(covered, raster_face, 0)
    n = normals[fi]  # (F, H, W, 3)
    view = centres[:, None, None, :] - raster_points  # (F, H, W, 3)
    view /= np.linalg.norm(view, axis=-1, keepdims=True).clip(1e-12)
    n = np.where((n * view).sum(-1, keepdims=True) < 0, -n, n)
    key = np.clip((n * light).sum(-1), 0.0, None)
    head = np.clip((n * view).sum(-1), 0.0, None)
    intensity = ambient + diffuse * key + 0.2 * head
    return np.clip(mesh.face_colors[fi] * intensity[..., None] * tint, 0.0, 1.0)


# ----------------------------------------------------------------------------- one sequence


def generate_sequence(
    plan: SequencePlan, frames: int, image_size: int, seed: int
) -> schema.SequenceGroup:
    """Render and "reconstruct" one sequence; deterministic in ``(seed, plan.index)``.

    Frames: object ``obj`` (canonical, see :mod:`lightning_canon.data.procedural`), the
    reconstruction's source frame ``x_src = s_src * R_src_obj @ x_obj + t_src`` and the stored
    sequence frame ``x_seq = scale * R_seq_src @ (x_src - center_src)`` from :func:`pca_frame` of
    the noisy source cloud. Stored cameras ``x_cam = R_cam_seq @ x_seq + t_cam_seq`` are the true
    ones up to the simulated SfM noise; the truth ``R_cam_obj`` and ``R_seq_obj = R_seq_src @
    R_src_obj`` (so ``R_cam_seq @ R_seq_obj ~= R_cam_obj``) go to the ground truth only.

    Args:
        plan: index, category and split of the sequence.
        frames: F, views rendered along the orbit (all stored, ``frame_index = 0..F-1``).
        image_size: S, side of the square frames.
        seed: dataset seed.

    Returns:
        The sequence group (with ground truth) ready for :func:`schema.encode_sample`.
    """
    from lightning_canon.geometry.pca import pca_frame
    from lightning_canon.geometry.rasterize import rasterize

    rng = np.random.default_rng(np.random.SeedSequence([seed, plan.index]))
    S = image_size
    mesh = make_instance(plan.category, rng)
    K, R_cam_obj, t_cam_obj, centres = _orbit(rng, frames, S, mesh.vertices)

    raster = rasterize(
        torch.from_numpy(mesh.vertices).float(),
        torch.from_numpy(mesh.faces),
        torch.from_numpy(np.broadcast_to(K, (frames, 3, 3)).copy()).float(),
        torch.from_numpy(R_cam_obj).float(),
        torch.from_numpy(t_cam_obj).float(),
        (S, S),
    )
    face = raster.face_index.numpy()
    points = raster.points.numpy().astype(np.float64)
    silhouette = face >= 0

    # Appearance: lighting per sequence, a background canvas per sequence panned per frame.
    light = rng.normal(size=3) + np.array([0.0, 1.5, 0.0])
    light /= np.linalg.norm(light)
    tint = 1 + rng.uniform(-0.08, 0.08, size=3)
    colour = _shade(
        mesh, face, points, centres, light, rng.uniform(0.25, 0.45), rng.uniform(0.5, 0.8), tint
    )
    canvas = _background(rng, 2 * S)
    pan = rng.uniform(0.0, S, size=2)
    drift = rng.uniform(-0.5, 0.5, size=2) * S / max(frames, 1)
    rgb = np.empty((frames, S, S, 3), np.uint8)
    mask = np.empty((frames, S, S), np.uint8)
    for f in range(frames):
        oy, ox = np.clip(pan + drift * f, 0, S).astype(int)
        img = np.where(silhouette[f, ..., None], colour[f], canvas[oy : oy + S, ox : ox + S])
        rgb[f] = np.round(img * 255).astype(np.uint8)
        mask[f] = _imperfect_mask(rng, silhouette[f])

    # Sparse cloud: surface points the cameras saw, noise, outliers (object frame).
    seen = points[silhouette]
    if len(seen) == 0:
        raise RuntimeError(f"sequence {plan.index} ({plan.category}) rendered empty")
    P = int(rng.integers(500, 2001))
    cloud = seen[rng.choice(len(seen), size=P, replace=len(seen) < P)]
    cloud = cloud + rng.normal(0.0, rng.uniform(0.003, 0.008), size=cloud.shape)
    n_out = int(round(P * rng.uniform(0.05, 0.1)))
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    cloud[rng.choice(P, size=n_out, replace=False)] = rng.uniform(
        1.6 * lo, 1.6 * hi, size=(n_out, 3)
    )

    # The reconstruction's own source frame: x_src = s * R_src_obj @ x_obj + t_src.
    R_src_obj = _random_rotation(rng)
    s_src = rng.uniform(0.5, 3.0)
    t_src = rng.normal(0.0, 2.0, size=3)
    cloud_src = s_src * cloud @ R_src_obj.T + t_src
    # True cameras in the source frame (camera coordinates scaled by s_src), then SfM noise.
    R_cam_src = R_cam_obj @ R_src_obj.T
    t_cam_src = s_src * t_cam_obj - R_cam_src @ t_src
    # Bundle adjustment keeps the scene reprojecting well, so its rotation errors come with
    # compensating translations: perturb each camera by a rotation about the object centre
    # (t_src in the source frame), plus a small translation error.
    sigma_rot = math.radians(rng.uniform(0.4, 0.9))
    noise = np.stack([_rodrigues(rng.normal(0.0, sigma_rot, 3)) for _ in range(frames)])
    centre_cam = R_cam_src @ t_src + t_cam_src  # (F, 3) the object centre in camera coordinates
    R_cam_src = noise @ R_cam_src
    t_cam_src = centre_cam - R_cam_src @ t_src
    depth = np.linalg.norm(centre_cam, axis=1, keepdims=True)
    t_cam_src = t_cam_src + rng.normal(0.0, 0.004, size=(frames, 3)) * depth

    # Normalise + PCA-align from the noisy cloud: x_seq = scale * R_seq_src @ (x_src - c).
    frame = pca_frame(torch.from_numpy(cloud_src))
    if not bool(frame.ok):
        raise RuntimeError(f"degenerate point cloud for sequence {plan.index} ({plan.category})")
    R_seq_src = np.asarray(frame.R, np.float64)
    c_src = np.asarray(frame.center, np.float64).reshape(3)
    scale = float(frame.scale)
    cloud_seq = scale * (cloud_src - c_src) @ R_seq_src.T
    # x_cam = R_cam_src (R_seq_src^T x_seq / scale + c) + t, times scale (projection-invariant).
    R_cam_seq = R_cam_src @ R_seq_src.T
    t_cam_seq = scale * (R_cam_src @ c_src + t_cam_src)
    R_seq_obj = R_seq_src @ R_src_obj

    sequence_id = f"synth_{plan.category}_{plan.index:06d}"
    meta = schema.SequenceMeta(
        sequence_id=sequence_id,
        category=plan.category,
        num_views=frames,
        image_size=(S, S),
        frame_index=list(range(frames)),
        num_frames=frames,
        R_seq_src=R_seq_src.tolist(),
        center_src=c_src.tolist(),
        scale=scale,
        source="synthetic",
        split=plan.split,
    )
    gt = schema.GroundTruth(
        R_cam_obj=R_cam_obj.tolist(), R_seq_obj=R_seq_obj.tolist(), symmetry=SYMMETRY[plan.category]
    )
    return schema.SequenceGroup(
        key=f"{sequence_id}_0",
        meta=meta,
        rgb=rgb,
        mask=mask,
        valid=np.full((frames, S, S), 255, np.uint8),
        K=np.broadcast_to(K, (frames, 3, 3)).astype(np.float32),
        R_cam_seq=R_cam_seq.astype(np.float32),
        t_cam_seq=t_cam_seq.astype(np.float32),
        points=cloud_seq.astype(np.float32),
        ground_truth=gt,
    )


def _encode(job: tuple[SequencePlan, int, int, int]) -> tuple[SequencePlan, dict[str, Any]]:
    plan, frames, image_size, seed = job
    return plan, schema.encode_sample(generate_sequence(plan, frames, image_size, seed))


def _init_worker() -> None:
    # Two processes on two cores: intra-op threads would only contend.
    torch.set_num_threads(1)


def _world(name: str) -> World:
    if name not in WORLDS:
        raise ValueError(f"unknown world {name!r}; known: {', '.join(WORLDS)}")
    return WORLDS[name]


def resolve_categories(
    world: str = "demo",
    categories: Sequence[str] | None = None,
    heldout_categories: Sequence[str] | None = None,
) -> tuple[list[str], list[str]]:
    """The generated categories (in round-robin order) and the held-out ones among them.

    ``categories`` and ``heldout_categories`` default to the world's; held-out names not among
    the generated categories are ignored (so ``categories=["mug"]`` has no held-out split).

    Raises:
        ValueError: an unknown world or category, or no category.
    """
    chosen = _world(world)
    names = list(chosen.categories if categories is None else categories)
    held = list(chosen.heldout if heldout_categories is None else heldout_categories)
    unknown = [c for c in [*names, *held] if c not in SYMMETRY]
    if unknown:
        raise ValueError(f"unknown categories {unknown}; known: {', '.join(CATEGORIES)}")
    if not names:
        raise ValueError("need at least one category")
    return names, [c for c in dict.fromkeys(held) if c in names]


def check_arguments(
    out_dir: str | os.PathLike,
    sequences: int,
    frames_per_sequence: int,
    image_size: int,
    categories: Sequence[str] | None = None,
    heldout_categories: Sequence[str] | None = None,
    val_fraction: float = 0.1,
    workers: int = 1,
    shard_size: int = 64,
    world: str = "demo",
    shard_by_category: bool = False,
) -> None:
    """Raise ``ValueError`` naming the first bad argument of :func:`generate_dataset`.

    Nothing is written: a run with a bad argument leaves an existing dataset as it was.
    """
    resolve_categories(world, categories, heldout_categories)
    for flag, value, least in (
        ("--sequences", sequences, 1),
        ("--frames-per-sequence", frames_per_sequence, 1),
        ("--image-size", image_size, 8),
        ("--workers", workers, 1),
        ("--shard-size", shard_size, 1),
    ):
        if value < least:
            raise ValueError(f"{flag} must be >= {least}, got {value}")
    if image_size > MAX_IMAGE_SIDE:
        raise ValueError(f"--image-size must be <= {MAX_IMAGE_SIDE}, got {image_size}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"--val-fraction must be in [0, 1), got {val_fraction}")
    problem = out_folder_problem(out_dir)
    if problem is not None:
        raise ValueError(problem)


# ----------------------------------------------------------------------------- dataset


def generate_dataset(
    out_dir: str | os.PathLike,
    sequences: int,
    frames_per_sequence: int,
    image_size: int,
    seed: int,
    categories: Sequence[str] | None = None,
    heldout_categories: Sequence[str] | None = None,
    val_fraction: float = 0.1,
    workers: int = 1,
    shard_size: int = 64,
    world: str = "demo",
    shard_by_category: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Write the shards of the train/val/heldout splits and ``manifest.json`` into ``out_dir``.

    The output depends only on the arguments other than ``workers``/``progress``: every sequence
    draws from its own generator seeded by ``(seed, index)`` and shards are written in index
    order, so shards are byte-identical for any number of workers.

    Args:
        out_dir: output folder (created). Its old shards and manifest are replaced; every
            argument is checked (:func:`check_arguments`) before anything in it is touched.
        sequences: number of sequences N (one sample of V = ``frames_per_sequence`` views each).
        frames_per_sequence: F, the views per sequence.
        image_size: S, the side of the square frames.
        seed: dataset seed.
        categories: categories to generate, round-robin over sequences (default: the world's).
        heldout_categories: categories whose sequences form the ``heldout`` split (default: the
            world's); names not in ``categories`` are ignored.
        val_fraction: fraction of the training categories' sequences held out as ``val``.
        workers: processes rendering in parallel (1: in this process).
        shard_size: samples per shard.
        world: ``demo`` (the ten categories of the CPU demo, truck and sofa held out) or
            ``transfer`` (22 training and 5 held-out categories),
            :data:`lightning_canon.data.procedural.WORLDS`.
        shard_by_category: write ``train`` and ``val`` one category per shard,
            ``{split}-{category}-{index:06d}.tar`` (module docstring); ``heldout`` stays mixed.
        progress: show a tqdm bar.

    Returns:
        The manifest (also written to ``out_dir/manifest.json``); with ``shard_by_category``
        each of its ``train`` and ``val`` splits also lists ``category_shards`` (category ->
        shard names).
    """
    from tqdm.auto import tqdm

    check_arguments(
        out_dir,
        sequences,
        frames_per_sequence,
        image_size,
        categories,
        heldout_categories,
        val_fraction,
        workers,
        shard_size,
        world,
        shard_by_category,
    )
    categories, heldout = resolve_categories(world, categories, heldout_categories)
    if heldout_categories is None:
        heldout_categories = list(_world(world).heldout)
    plans = plan_sequences(sequences, categories, heldout, val_fraction)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)  # incomplete until the new manifest lands
    if shard_by_category:
        writers = {
            (split, c): ShardWriter(out, f"{split}-{c}", shard_size)
            for split in CATEGORY_SPLITS
            for c in dict.fromkeys(categories)
            if c not in heldout
        }
        writers["heldout", None] = ShardWriter(out, "heldout", shard_size)
    else:
        writers = {(split, None): ShardWriter(out, split, shard_size) for split in SPLITS}
    # Shards of the other layout, from an earlier run in this folder, would be read by a glob.
    _remove_other_layout(out, {w.prefix for w in writers.values()})

    def writer_of(plan: SequencePlan) -> ShardWriter:
        sharded = shard_by_category and plan.split in CATEGORY_SPLITS
        return writers[plan.split, plan.category if sharded else None]

    counts = {split: Counter() for split in SPLITS}
    jobs = [(p, frames_per_sequence, image_size, seed) for p in plans]
    bar = tqdm(total=len(jobs), desc="synthetic sequences", disable=not progress, unit="seq")
    pool = None
    threads = torch.get_num_threads()
    try:
        if workers <= 1:
            # Small tensors: intra-op threads buy nothing and crawl when the cores are busy.
            torch.set_num_threads(1)
            results = map(_encode, jobs)
        else:
            # fork (as torch's DataLoader does on Linux) skips re-importing torch per worker.
            methods = multiprocessing.get_all_start_methods()
            context = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            pool = context.Pool(workers, initializer=_init_worker)
            results = pool.imap(_encode, jobs, chunksize=max(1, min(8, len(jobs) // (4 * workers))))
        for plan, sample in results:
            writer_of(plan).write(sample)
            counts[plan.split][plan.category] += 1
            bar.update()
        if pool is not None:
            pool.close()
            pool.join()
    except BaseException:
        for w in writers.values():
            w.abort()
        if pool is not None:
            pool.terminate()
        raise
    finally:
        bar.close()
        torch.set_num_threads(threads)
    written = {key: w.close() for key, w in writers.items()}  # each drops its stale shards
    shards = {
        split: sorted(n for (s, _), names in written.items() if s == split for n in names)
        for split in SPLITS
    }

    manifest = {
        "schema_version": schema.SCHEMA_VERSION,
        "generator": "data_prep.synthetic",
        "seed": seed,
        "arguments": {
            "sequences": sequences,
            "frames_per_sequence": frames_per_sequence,
            "image_size": image_size,
            "seed": seed,
            "categories": categories,
            "heldout_categories": list(heldout_categories),
            "val_fraction": val_fraction,
            "workers": workers,
            "shard_size": shard_size,
            "world": world,
            "shard_by_category": shard_by_category,
        },
        "world": world,
        "categories": categories,
        "heldout_categories": heldout,
        "symmetry": {c: SYMMETRY[c] for c in categories},
        "object_frame": "+y up, +z front, +x the object's left; bounding box centred, diagonal 1",
        "splits": {
            split: {
                "shards": shards[split],
                "sequences": sum(counts[split].values()),
                "categories": dict(sorted(counts[split].items())),
                **(
                    {
                        "category_shards": {
                            c: names
                            for (s, c), names in written.items()
                            if s == split and c is not None and names
                        }
                    }
                    if shard_by_category and split in CATEGORY_SPLITS
                    else {}
                ),
            }
            for split in SPLITS
        },
        "sequences": [asdict(p) for p in plans],
    }
    tmp = out / (MANIFEST + ".partial")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, out / MANIFEST)
    return manifest


def _remove_other_layout(out: Path, prefixes: set[str]) -> None:
    """Delete this generator's shards in ``out`` whose name prefix none of ``prefixes`` is: a
    folder switched between the mixed and the per-category layout keeps no stale shards."""
    pattern = re.compile(
        r"^(?P<prefix>(?:" + "|".join(SPLITS) + r")(?:-[a-z][a-z0-9_]*)?)"
        r"-\d{6}\.tar(?:\.partial)?$"
    )
    for path in out.iterdir():
        match = pattern.match(path.name)
        if match and match.group("prefix") not in prefixes and path.is_file():
            path.unlink()
