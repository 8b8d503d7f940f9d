"""Pose of an object in one's own images: ``python -m lightning_canon.predict --help``.

Usage::

    python -m lightning_canon.predict --ckpt runs/demo/version_0/checkpoints/last.ckpt \
        photo.jpg [--mask photo_mask.png | --bbox x1,y1,x2,y2] [--K fx,fy,cx,cy] --out preds/

Each image is cropped around the object (the mask's box or ``--bbox`` padded by the training
crop padding, else the alpha channel's box, else the whole image), resized to the network's
crop size with the intrinsics updated by the same pixel affine, ``K_crop = A @ K``
(:func:`~lightning_canon.geometry.cameras.crop_resize_camera`), and run through
:meth:`~lightning_canon.training.module.CanonModule.predict_pose`. The pose maps the canonical
cube frame to the camera of the ORIGINAL image, ``x_cam = R @ x_cube + t``: the crop changes K,
not the camera frame. ``t`` is in cube units (cube diagonal 1), i.e. up to the object's scale.
Default intrinsics: ``fx = fy = max(H, W)``, principal point ``(W / 2, H / 2)`` (continuous
pixels, centres at integer + 0.5).

Inputs, outputs (``<stem>.pose.json``, ``<stem>.overlay.png``), output names, exit codes (0 all
posed, 3 some image without a pose, 2 bad input, 1 internal error) and the crop settings read
from the checkpoint: docs/inference.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from lightning_canon.checkpoint import LoadedCheckpoint, check_crop_size, load_checkpoint
from lightning_canon.command_line import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    InputError,
    OneLineArgumentParser,
    add_checkpoint_arguments,
    check_device,
    check_output_folder,
    one_line,
    run_command,
)
from lightning_canon.viz import draw_axes

__all__ = [
    "DEFAULT_MAX_PIXELS",
    "EXIT_NO_POSE",
    "IMAGE_EXTENSIONS",
    "Crop",
    "LoadedImage",
    "crop_for_network",
    "default_intrinsics",
    "load_image",
    "load_mask",
    "main",
    "parse_bbox",
    "parse_intrinsics",
    "predict_image",
    "render_overlay",
    "run_cli",
    "vertex_colors",
]

EXIT_NO_POSE = 3

DEFAULT_MAX_PIXELS = 64_000_000
MIN_IMAGE_SIDE = 8
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".gif", ".ppm")
GREY = 0.5  # crop border fill, as the training crops (128 / 255)
OVERLAY_MAX_SIDE = 1024


# ------------------------------------------------------------------------------------ images
def _normalise_array(arr: np.ndarray, source: str) -> np.ndarray:
    """Integer or float image array -> float32 in [0, 1], same shape."""
    if arr.dtype == np.bool_:
        return arr.astype(np.float32)
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    if arr.dtype in (np.uint16, np.dtype(">u2"), np.dtype("<u2")):
        return arr.astype(np.float32) / 65535.0
    if np.issubdtype(arr.dtype, np.integer):
        # PIL's mode "I" (32-bit) holds 16-bit PNGs: treat values above 255 as 16-bit.
        top = 65535.0 if arr.max(initial=0) > 255 else 255.0
        return np.clip(arr.astype(np.float32) / top, 0.0, 1.0)
    if np.issubdtype(arr.dtype, np.floating):
        arr = np.nan_to_num(arr.astype(np.float32))
        top = 1.0 if arr.max(initial=0.0) <= 1.0 else 255.0
        return np.clip(arr / top, 0.0, 1.0)
    raise InputError(f"{source}: unsupported pixel type {arr.dtype}")


def _open_image(path: Path, max_pixels: int, what: str):
    from PIL import Image, ImageOps, UnidentifiedImageError

    if not path.exists():
        raise InputError(f"{what} not found: {path}")
    if not path.is_file():
        raise InputError(f"{what} is not a file: {path}")
    if path.stat().st_size == 0:
        raise InputError(f"{what} is an empty file: {path}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(path)  # reads the header only
            W, H = img.size
            if W == 0 or H == 0:
                raise InputError(f"{what} has zero size ({W}x{H}): {path}")
            if min(W, H) < MIN_IMAGE_SIDE:
                raise InputError(
                    f"{what} is too small ({W}x{H}; at least {MIN_IMAGE_SIDE} px a side): {path}"
                )
            if W * H > max_pixels:
                raise InputError(
                    f"{what} is too large ({W}x{H} = {W * H} pixels > --max-pixels {max_pixels}): "
                    f"{path}"
                )
            img.load()
            img = ImageOps.exif_transpose(img)
    except InputError:
        raise
    except UnidentifiedImageError:
        raise InputError(f"{what} {path} is not a readable image") from None
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exn:
        raise InputError(f"{what} is too large to decode safely: {path} ({exn})") from None
    except (OSError, SyntaxError, ValueError) as exn:
        raise InputError(f"{what} could not be decoded: {path} ({one_line(exn)})") from None
    return img


class LoadedImage(NamedTuple):
    """An image as float32 arrays in [0, 1]: ``rgb`` (H, W, 3), ``alpha`` (H, W) or None."""

    rgb: np.ndarray
    alpha: np.ndarray | None


def load_image(path: str | Path, max_pixels: int = DEFAULT_MAX_PIXELS) -> LoadedImage:
    """Read an image file as RGB float32 in [0, 1] (grayscale replicated, alpha kept apart).

    Handles 8- and 16-bit grayscale, RGB, RGBA, LA, palette and CMYK images; applies the EXIF
    orientation. The size is checked from the header before any pixel is decoded: at least
    ``MIN_IMAGE_SIDE`` (8) pixels a side, at most ``max_pixels`` pixels.

    Raises:
        InputError: missing, empty, non-image, zero-size, too small, too large or undecodable
            file.
    """
    path = Path(path)
    img = _open_image(path, max_pixels, "image")
    alpha = None
    mode = img.mode
    if mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in img.info):
        img = img.convert("RGBA")
        arr = np.asarray(img)
        alpha = arr[..., 3].astype(np.float32) / 255.0
        rgb = arr[..., :3].astype(np.float32) / 255.0
    elif mode in ("I;16", "I;16B", "I;16L", "I", "F", "L", "1"):
        gray = _normalise_array(np.asarray(img), str(path))
        rgb = np.repeat(gray[..., None], 3, axis=-1)
    else:
        rgb = _normalise_array(np.asarray(img.convert("RGB")), str(path))
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise InputError(f"image has an unsupported layout {rgb.shape}: {path}")
    if alpha is not None and (alpha.min() > 0.5 or alpha.max() < 0.5):
        alpha = None  # fully opaque (or fully transparent): no object outline in it
    return LoadedImage(rgb, alpha)


def load_mask(path: str | Path, size: tuple[int, int], max_pixels: int = DEFAULT_MAX_PIXELS):
    """Read an object mask (any image; foreground = brighter than half range) of size (H, W).

    Raises:
        InputError: unreadable mask, or its size differs from the image's.
    """
    path = Path(path)
    img = _open_image(path, max_pixels, "mask")
    if img.mode in ("RGBA", "LA"):
        arr = np.asarray(img.convert("RGBA"))
        # transparent pixels are background whatever their colour
        values = np.where(arr[..., 3] > 0, arr[..., :3].max(axis=-1) / 255.0, 0.0)
    elif img.mode in ("I;16", "I;16B", "I;16L", "I", "F", "L", "1"):
        values = _normalise_array(np.asarray(img), str(path))
    else:
        values = _normalise_array(np.asarray(img.convert("RGB")), str(path)).max(axis=-1)
    H, W = size
    if values.shape != (H, W):
        raise InputError(
            f"mask {path} is {values.shape[1]}x{values.shape[0]} but the image is {W}x{H}"
        )
    return values > 0.5


def parse_bbox(text: str) -> np.ndarray:
    """``"x1,y1,x2,y2"`` (pixels, continuous coordinates) -> (4,) float64.

    Raises:
        InputError: not four finite numbers with x2 > x1 and y2 > y1.
    """
    try:
        box = np.array([float(v) for v in text.split(",")], dtype=np.float64)
    except ValueError:
        raise InputError(f"--bbox must be x1,y1,x2,y2 (four numbers), got {text!r}") from None
    if box.shape != (4,) or not np.isfinite(box).all():
        raise InputError(f"--bbox must be x1,y1,x2,y2 (four finite numbers), got {text!r}")
    if box[2] <= box[0] or box[3] <= box[1]:
        raise InputError(f"--bbox needs x2 > x1 and y2 > y1, got {text!r}")
    return box


def parse_intrinsics(text: str) -> np.ndarray:
    """``"fx,fy,cx,cy"`` (pixels of the original image) -> (3, 3) float64 K.

    Raises:
        InputError: not four finite numbers with fx, fy > 0.
    """
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--K must be fx,fy,cx,cy (four numbers), got {text!r}") from None
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise InputError(f"--K must be fx,fy,cx,cy (four finite numbers), got {text!r}")
    fx, fy, cx, cy = values
    if fx <= 0 or fy <= 0:
        raise InputError(f"--K needs fx > 0 and fy > 0, got {text!r}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def default_intrinsics(height: int, width: int) -> np.ndarray:
    """The documented default K: ``fx = fy = max(H, W)``, principal point ``(W / 2, H / 2)``.

    >>> default_intrinsics(480, 640).tolist()
    [[640.0, 0.0, 320.0], [0.0, 640.0, 240.0], [0.0, 0.0, 1.0]]
    """
    f = float(max(height, width))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _clip_box(box: np.ndarray, height: int, width: int) -> np.ndarray:
    """Intersect ``box`` with the image; InputError when they do not overlap."""
    clipped = np.array(
        [max(box[0], 0.0), max(box[1], 0.0), min(box[2], width), min(box[3], height)]
    )
    if clipped[2] <= clipped[0] or clipped[3] <= clipped[1]:
        raise InputError(f"--bbox {box.tolist()} lies outside the {width}x{height} image")
    return clipped


class Crop(NamedTuple):
    """A network input cut from an image.

    Attributes:
        image: (S, S, 3) float32 in [0, 1], border filled with grey.
        valid: (S, S) bool, pixels holding image content (and inside the user mask if any).
        K: (3, 3) float64 intrinsics of the crop, ``K_crop = [A; 0 0 1] @ K``.
        A: (2, 3) float64 pixel affine original -> crop (continuous coordinates).
        box: (4,) the cropped box in original pixels (after padding).
    """

    image: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    A: np.ndarray
    box: np.ndarray


def crop_for_network(
    rgb: np.ndarray,
    K: np.ndarray,
    box: np.ndarray,
    size: int,
    padding: float = 0.0,
    mask: np.ndarray | None = None,
) -> Crop:
    """Aspect-preserving crop-and-resize of ``box`` to ``size x size``, camera updated alike.

    The box is grown by ``padding`` times its larger side, then mapped by
    ``u_crop = s (u - b) + (S/2, S/2)`` (:func:`~lightning_canon.geometry.cameras
    .crop_resize_camera`); strong downscales first shrink the image by an integer factor with
    area averaging (anti-aliasing), which changes the warp but not the affine.

    Args:
        rgb: (H, W, 3) float32 image in [0, 1].
        K: (3, 3) intrinsics of ``rgb``.
        box: (4,) ``(x0, y0, x1, y1)`` continuous pixel coordinates.
        size: S.
        padding: box padding fraction.
        mask: optional (H, W) bool object mask; pixels outside it are marked invalid.

    Returns:
        :class:`Crop`.
    """
    import cv2
    import torch

    from lightning_canon.data.crops import pad_box
    from lightning_canon.geometry.cameras import affine_to_cv2, crop_resize_camera

    H, W = rgb.shape[:2]
    padded = pad_box(box, padding) if padding > 0 else np.asarray(box, np.float64)
    update = crop_resize_camera(
        torch.from_numpy(np.asarray(K, np.float64)), torch.from_numpy(padded), int(size)
    )
    A = update.A.numpy()
    scale = float(A[0, 0])
    shrink = int(math.floor(1.0 / scale)) if scale < 0.5 else 1
    src, src_valid, src_mask = rgb, np.full((H, W), 255, np.uint8), mask
    A_src = A
    if shrink > 1:
        # Exact integer shrink: continuous coordinate u maps to u / shrink.
        h2, w2 = max(1, H // shrink), max(1, W // shrink)
        src = cv2.resize(rgb[: h2 * shrink, : w2 * shrink], (w2, h2), interpolation=cv2.INTER_AREA)
        src_valid = np.full((h2, w2), 255, np.uint8)
        if mask is not None:
            cut = mask[: h2 * shrink, : w2 * shrink].astype(np.float32)
            src_mask = cv2.resize(cut, (w2, h2), interpolation=cv2.INTER_AREA) > 0.5
        A_src = A.copy()
        A_src[:, :2] *= shrink
    M = affine_to_cv2(torch.from_numpy(A_src)).numpy()
    S = int(size)
    image = cv2.warpAffine(
        np.ascontiguousarray(src, np.float32),
        M,
        (S, S),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(GREY, GREY, GREY),
    )
    valid = cv2.warpAffine(src_valid, M, (S, S), flags=cv2.INTER_LINEAR, borderValue=0) > 127
    if src_mask is not None:
        inside = cv2.warpAffine(
            src_mask.astype(np.uint8) * 255, M, (S, S), flags=cv2.INTER_LINEAR, borderValue=0
        )
        valid &= inside > 127
    return Crop(np.clip(image, 0.0, 1.0), valid, update.K.numpy(), A, padded)


# --------------------------------------------------------------------------------- inference
def vertex_colors(points: np.ndarray, scale: float) -> np.ndarray:
    """(..., 3) cube-frame points -> (..., 3) RGB in [0, 1]: x -> red, y -> green, z -> blue."""
    return np.clip(points / (2.0 * scale) + 0.5, 0.0, 1.0)


def predict_image(
    checkpoint: LoadedCheckpoint,
    rgb: np.ndarray,
    K: np.ndarray,
    box: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    readout: str | None = None,
) -> dict[str, Any]:
    """Pose of the object in one image, in that image's camera: ``x_cam = R @ x_cube + t``.

    Args:
        checkpoint: the loaded model.
        rgb: (H, W, 3) float32 in [0, 1].
        K: (3, 3) intrinsics of ``rgb``.
        box: (4,) object box, or None: the mask's box, else the whole image (no padding).
        mask: (H, W) bool object mask, or None. An empty mask gives "no pose".
        readout: ``"argmax"`` or ``"expected"``; the checkpoint's when None.

    Returns:
        dict with ``ok``, ``status`` (``"ok"`` / ``"no_pose"``), ``reason``, ``R`` (3, 3),
        ``t`` (3,), ``num_points``, ``num_inliers``, ``inlier_ratio``, ``entropy`` (floats),
        ``box`` (the crop box), ``crop`` (:class:`Crop`), ``points3d`` (h, w, 3) and ``used``
        (h, w) bool, the pixels PnP used.
    """
    import torch

    from lightning_canon.data.crops import mask_box

    module = checkpoint.module
    H, W = rgb.shape[:2]
    padding = checkpoint.crop_padding
    if box is None and mask is not None:
        if not mask.any():
            return _no_pose("the mask is empty: no object to crop")
        box = mask_box(mask.astype(np.uint8), threshold=0)
    if box is None:
        box, padding = np.array([0.0, 0.0, float(W), float(H)]), 0.0
    crop = crop_for_network(rgb, K, box, checkpoint.crop_size, padding, mask)
    if not crop.valid.any():
        return _no_pose("no valid object pixels inside the crop")
    device = module.device
    image = torch.from_numpy(crop.image).permute(2, 0, 1)[None].float().to(device)
    K_crop = torch.from_numpy(crop.K)[None].float().to(device)
    valid = torch.from_numpy(crop.valid)[None].to(device)
    with torch.no_grad():
        pose = module.predict_pose(image, K_crop, valid, readout=readout)
    ok = bool(pose["ok"][0])
    num_points = int(pose["num_points"][0])
    result = {
        "ok": ok,
        "status": "ok" if ok else "no_pose",
        "reason": None,
        "R": pose["R"][0].double().cpu().numpy(),
        "t": pose["t"][0].double().cpu().numpy(),
        "num_points": num_points,
        "num_inliers": int(pose["num_inliers"][0]),
        "inlier_ratio": float(pose["inlier_ratio"][0]),
        "entropy": float(pose["entropy"][0]),
        "box": crop.box,
        "crop": crop,
        "points3d": pose["points3d"][0].float().cpu().numpy(),
        "used": pose["mask"][0].cpu().numpy().astype(bool),
    }
    if not ok:
        min_points = int(module.hparams.get("pnp_min_points", 10))
        result["reason"] = (
            f"only {num_points} object pixels found (need {min_points}): no object detected"
            if num_points < min_points
            else f"PnP found no consistent pose from {num_points} correspondences"
        )
    return result


def _no_pose(reason: str) -> dict[str, Any]:
    empty = dict.fromkeys(("R", "t", "box", "crop", "points3d", "used"))
    counts = {"num_points": 0, "num_inliers": 0, "inlier_ratio": 0.0, "entropy": float("nan")}
    return {"ok": False, "status": "no_pose", "reason": reason, **empty, **counts}


# ------------------------------------------------------------------------------------ output
def _label(canvas: np.ndarray, text: str) -> None:
    import cv2

    scale = max(0.25, min(canvas.shape[:2]) / 400)
    thick = max(1, round(scale * 1.5))
    org = (4, int(20 * scale) + 2)
    cv2.putText(canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2)
    cv2.putText(canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick)


def render_overlay(
    rgb: np.ndarray, K: np.ndarray, result: dict[str, Any], cube_scale: float
) -> np.ndarray:
    """Side-by-side panel: image with predicted axes | correspondence colours on the object.

    Both panels are drawn in the original image's geometry (downscaled to at most
    1024 px on the longer side, with K scaled alike); the colour map is warped back from the
    crop through the inverse of the crop affine.

    Args:
        rgb: (H, W, 3) float32 original image.
        K: (3, 3) its intrinsics.
        result: :func:`predict_image` output.
        cube_scale: half extent of the canonical mesh (``vertices.abs().max()``).

    Returns:
        (H', 2 W', 3) uint8.
    """
    import cv2
    import torch

    from lightning_canon.geometry.cameras import affine_to_cv2, invert_affine

    H, W = rgb.shape[:2]
    d = min(1.0, OVERLAY_MAX_SIDE / max(H, W))
    Hd, Wd = max(1, round(H * d)), max(1, round(W * d))
    sx, sy = Wd / W, Hd / H
    base = (np.clip(rgb, 0, 1) * 255).astype(np.uint8)
    if (Hd, Wd) != (H, W):
        base = cv2.resize(base, (Wd, Hd), interpolation=cv2.INTER_AREA)
    K_disp = np.diag([sx, sy, 1.0]) @ K
    left = base.copy()
    right = (base.astype(np.float32) * 0.35).astype(np.uint8)
    if result.get("ok") and result.get("R") is not None:
        # Axes 1.5 half-sides long, shortened for poses close to the camera (t up to scale).
        length = min(1.5 * cube_scale, 0.5 * float(result["t"][2]))
        if length <= 0 or not draw_axes(left, K_disp, result["R"], result["t"], length):
            _label(left, "pose behind the camera")
    else:
        _label(left, "no pose")
    crop = result.get("crop")
    if result.get("points3d") is not None and crop is not None:
        S = crop.image.shape[0]
        colours = vertex_colors(result["points3d"], cube_scale)  # (h, w, 3)
        used = result["used"].astype(np.uint8)
        colours_big = cv2.resize(
            colours.astype(np.float32), (S, S), interpolation=cv2.INTER_NEAREST
        )
        used_big = cv2.resize(used, (S, S), interpolation=cv2.INTER_NEAREST)
        # crop -> original is the inverse crop affine; original -> display a pure scale.
        A_crop_disp = np.diag([sx, sy]) @ invert_affine(torch.from_numpy(crop.A)).numpy()
        M = affine_to_cv2(torch.from_numpy(A_crop_disp)).numpy()
        warped = cv2.warpAffine(
            colours_big, M, (Wd, Hd), flags=cv2.INTER_NEAREST, borderValue=(0, 0, 0)
        )
        on = cv2.warpAffine(used_big, M, (Wd, Hd), flags=cv2.INTER_NEAREST, borderValue=0) > 0
        right[on] = (warped[on] * 255).astype(np.uint8)
    return np.concatenate([left, right], axis=1)


def _json_result(
    image: Path,
    result: dict[str, Any],
    K: np.ndarray,
    K_source: str,
    ckpt: LoadedCheckpoint,
    readout: str,
) -> dict[str, Any]:
    R, t = result["R"], result["t"]
    ok = bool(result["ok"])
    norm = float(np.linalg.norm(t)) if t is not None else 0.0
    return {
        "image": str(image),
        "status": result["status"],
        "ok": ok,
        "reason": result["reason"],
        "frame": "x_cam = R @ x_cube + t (OpenCV camera of the original image; cube diagonal 1)",
        "R": R.tolist() if ok else None,
        "t_up_to_scale": t.tolist() if ok else None,
        "t_direction": (t / norm).tolist() if ok and norm > 0 else None,
        "confidence": {
            "inlier_ratio": float(result["inlier_ratio"]),
            "entropy": None if not math.isfinite(result["entropy"]) else float(result["entropy"]),
        },
        "num_inliers": int(result["num_inliers"]),
        "num_points": int(result["num_points"]),
        "K": K.tolist(),
        "K_source": K_source,
        "crop_box": None if result["box"] is None else [float(v) for v in result["box"]],
        "crop_size": ckpt.crop_size,
        "readout": readout,
        "checkpoint": str(ckpt.path),
    }


# --------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="python -m lightning_canon.predict",
        dash_example="--bbox=-5,0,40,60",
        description=(
            "6D pose (translation up to scale) of the object in each image, in the canonical "
            "frame shared by all categories: x_cam = R @ x_cube + t."
        ),
        epilog=(
            "Default K when --K is not given: fx = fy = max(H, W), principal point (W/2, H/2) "
            "(pixel centres at integer + 0.5). Crop: the --mask box or --bbox padded by the "
            "training crop padding; without either, the alpha channel's box for an RGBA image "
            "with transparency, else the whole image. Exit codes: 0 every image has a pose, 3 "
            "some image has no pose, 2 bad input, 1 internal error. Checkpoints load with "
            "torch.load(weights_only=True); files needing full unpickling are refused unless "
            "--trust-checkpoint (only for files you trust: unpickling can run code)."
        ),
    )
    parser.add_argument("inputs", nargs="+", metavar="IMAGE_OR_DIR", help="image files or folders")
    parser.add_argument("--ckpt", required=True, help="CanonModule checkpoint (.ckpt)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--mask",
        help="object mask image of the same size (for a folder: a folder of masks "
        "named like the images)",
    )
    where.add_argument("--bbox", help="object box x1,y1,x2,y2 in pixels of the image")
    parser.add_argument(
        "--K",
        dest="intrinsics",
        help="intrinsics fx,fy,cx,cy in pixels of the original image "
        "(default: fx = fy = max(H, W), principal point at the image centre)",
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument(
        "--readout",
        choices=("argmax", "expected"),
        default=None,
        help="3D point per pixel (default: the checkpoint's)",
    )
    parser.add_argument(
        "--crop-size",
        type=int,
        default=None,
        help="network crop side (default: the training run's, stored in the checkpoint)",
    )
    parser.add_argument(
        "--max-pixels",
        type=int,
        default=DEFAULT_MAX_PIXELS,
        help=f"refuse larger images (default {DEFAULT_MAX_PIXELS})",
    )
    add_checkpoint_arguments(parser)
    return parser


def _collect_inputs(inputs: Sequence[str], mask: str | None) -> list[tuple[Path, Path | None]]:
    pairs: list[tuple[Path, Path | None]] = []
    mask_path = Path(mask) if mask else None
    if mask_path is not None and not mask_path.exists():
        raise InputError(f"mask not found: {mask_path}")
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            files = sorted(
                p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
            )
            if not files:
                raise InputError(f"folder {path} holds no images ({', '.join(IMAGE_EXTENSIONS)})")
            if mask_path is not None and not mask_path.is_dir():
                raise InputError("with a folder of images, --mask must be a folder of masks")
            for f in files:
                m = None
                if mask_path is not None:
                    candidates = sorted(
                        p
                        for p in mask_path.iterdir()
                        if p.stem == f.stem and p.suffix.lower() in IMAGE_EXTENSIONS
                    )
                    if not candidates:
                        raise InputError(f"no mask named {f.stem}.* in {mask_path} for {f}")
                    m = candidates[0]
                pairs.append((f, m))
        else:
            if not path.exists():
                raise InputError(f"image not found: {path}")
            if mask_path is not None and mask_path.is_dir():
                raise InputError(f"--mask {mask_path} is a folder but {path} is one image")
            pairs.append((path, mask_path))
    return pairs


def _output_stems(paths: Sequence[Path]) -> list[str]:
    """Output name stems, distinct (also case-insensitively) for distinct images.

    Each image gets its file stem. A group of images sharing a stem is named by its extension
    and by as many parent folders as tell the group apart (``a_png``/``a_jpg``, then
    ``d_a``, ``x_d_a``, ...); a name still shared with another image after that gets its
    position in ``paths`` appended. The same command line always gives the same names.

    Raises:
        InputError: the same image is given twice.
    """
    resolved = [p.resolve() for p in paths]
    seen: dict[Path, Path] = {}
    for given, real in zip(paths, resolved, strict=True):
        if real in seen:
            raise InputError(f"image given twice: {seen[real]} and {given}")
        seen[real] = given

    def name(path: Path, depth: int, extension: bool) -> str:
        folders = [part for part in path.parent.parts if part != path.anchor]
        stem = f"{path.stem}_{path.suffix.lstrip('.')}" if extension else path.stem
        return "_".join([*folders[len(folders) - depth :], stem])

    def distinct(names: Sequence[str]) -> bool:
        return len({n.casefold() for n in names}) == len(names)

    stems = [p.stem for p in resolved]
    groups: dict[str, list[int]] = {}
    for i, stem in enumerate(stems):
        groups.setdefault(stem.casefold(), []).append(i)
    for group in groups.values():
        if len(group) < 2:
            continue
        deepest = max(len(resolved[i].parent.parts) for i in group)
        for depth in range(deepest + 1):
            names = [name(resolved[i], depth, ext) for i in group for ext in (False, True)]
            by_folder, with_ext = names[0::2], names[1::2]
            if depth > 0 and distinct(by_folder):
                names = by_folder
                break
            if distinct(with_ext):
                names = with_ext
                break
        for i, n in zip(group, names, strict=True):
            stems[i] = n
    while not distinct(stems):  # names of different groups that happen to meet
        counts: dict[str, int] = {}
        for s in stems:
            counts[s.casefold()] = counts.get(s.casefold(), 0) + 1
        stems = [s if counts[s.casefold()] == 1 else f"{s}_{i}" for i, s in enumerate(stems)]
    return stems


def run_cli(args: argparse.Namespace) -> int:
    """Run the parsed command line; returns the exit code (raises InputError on bad input)."""
    from PIL import Image

    out = check_output_folder(args.out)
    if args.max_pixels < 1:
        raise InputError(f"--max-pixels must be >= 1, got {args.max_pixels}")
    check_crop_size(args.crop_size)
    check_device(args.device)
    box = parse_bbox(args.bbox) if args.bbox else None
    K_given = parse_intrinsics(args.intrinsics) if args.intrinsics else None
    pairs = _collect_inputs(args.inputs, args.mask)
    stems = _output_stems([p for p, _ in pairs])

    def prepare(image_path: Path, mask_path: Path | None):
        loaded = load_image(image_path, args.max_pixels)
        H, W = loaded.rgb.shape[:2]
        mask = load_mask(mask_path, (H, W), args.max_pixels) if mask_path else None
        if mask is None and box is None and loaded.alpha is not None:
            mask = loaded.alpha > 0.5  # the alpha channel outlines the object
        image_box = _clip_box(box, H, W) if box is not None else None
        return loaded, mask, image_box

    # One image: check it before the (slow) model load, so bad input fails fast.
    first = prepare(*pairs[0]) if len(pairs) == 1 else None
    ckpt = load_checkpoint(
        args.ckpt, trust=args.trust_checkpoint, device=args.device, crop_size=args.crop_size
    )
    if ckpt.trusted:
        print(
            f"warning: {ckpt.path} was loaded with full unpickling (--trust-checkpoint)",
            file=sys.stderr,
        )
    if ckpt.crop_warning:
        print(f"warning: {ckpt.crop_warning}", file=sys.stderr)
    readout = args.readout or ckpt.module.readout
    cube_scale = float(ckpt.module.vertices.abs().max())
    out.mkdir(parents=True, exist_ok=True)

    no_pose = bad = 0
    for (image_path, mask_path), stem in zip(pairs, stems, strict=True):
        try:
            loaded, mask, image_box = first if first is not None else prepare(image_path, mask_path)
        except InputError as exn:  # folder mode: report, skip, exit 2 at the end
            print(f"error: {one_line(exn)}", file=sys.stderr)
            bad += 1
            continue
        H, W = loaded.rgb.shape[:2]
        K = K_given if K_given is not None else default_intrinsics(H, W)
        result = predict_image(ckpt, loaded.rgb, K, image_box, mask, readout)
        record = _json_result(
            image_path, result, K, "given" if K_given is not None else "default", ckpt, readout
        )
        (out / f"{stem}.pose.json").write_text(json.dumps(record, indent=2) + "\n")
        overlay = render_overlay(loaded.rgb, K, result, cube_scale)
        Image.fromarray(overlay).save(out / f"{stem}.overlay.png")
        if result["ok"]:
            print(
                f"{image_path}: pose ok, inliers {result['num_inliers']}/{result['num_points']} "
                f"(ratio {result['inlier_ratio']:.2f}, entropy {result['entropy']:.2f})"
            )
        else:
            no_pose += 1
            print(f"{image_path}: no pose ({result['reason']})")
    if bad:
        return EXIT_BAD_INPUT
    return EXIT_NO_POSE if no_pose else EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (docs/inference.md)."""
    return run_command(_parser(), argv, run_cli)


if __name__ == "__main__":
    sys.exit(main())
