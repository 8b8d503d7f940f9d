"""OrientAnything V2's Objectron test set (crops + ``objectron_meta.csv``) and its angle code.

Format (``SpatialVision/Orient-Anything-V2``: ``utils/paths.py`` names
``objectron/objectron_meta.csv`` and ``objectron/objectron_data/test_crop/``; ``utils/data.py``
``Abs_Ori_Bench_VGGT`` opens ``<img_idx>.jpg``; ``eval_on_dataset.py`` reads the columns
``azi``, ``ele``, ``rot`` in degrees; the paper's research code,
``Fischer-Tom/Emergent-Canonical-Frame`` branch ``dev``, ``eval_datasets.AbsOriBench``, reads
``img_idx``, ``azi``, ``ele``, ``rot`` and ``category_name``). The release's other columns are
not known here; the fixture writes those five and one extra column the reader must ignore.

The functions below marked "vendored" are copied from ``SpatialVision/Orient-Anything-V2``
``utils/utils.py`` (licence: Creative Commons Attribution 4.0 International; changes: comments
and the unused ``homogeneous`` option removed, reformatted) so the tests can run the owner's
rotation code on the fixture:

- ``azi_ele_rot_to_Obj_Rmatrix_batch`` and ``axis_angle_rotation_batch``: the object rotation
  ``Rx(rot) Ry(ele) Rz(-azi)`` of the owner's renderer and pose code;
- ``R_TRANS_AXIS_LEFT``: the owner's axis change to the OpenCV camera
  (``relate_azi_ele_rot_to_OneposeRMatrix``);
- ``angles_to_matrix``: the owner's evaluation matrix (``rotation_err`` compares two of these).
"""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import torch

CROP_SIZES = {"bottle": (180, 260), "chair": (240, 240), "cup": (200, 150)}
ROWS = [  # img_idx, category_name, azi, ele, rot
    ("0", "bottle", 40.0, 15.0, 0.0),
    ("1", "bottle", 130.0, 15.0, 0.0),  # the same look: continuous symmetry, +90 deg azimuth
    ("2", "chair", 300.0, 25.0, 0.0),
    ("3", "chair", 10.0, -5.0, 12.0),
    ("4", "cups", 222.0, 33.0, -7.0),  # a plural category name
    ("5", "chair", 90.0, 10.0, 0.0),  # its crop is missing
]

# ---------------------------------------------------------------- vendored (CC BY 4.0, see above)
R_TRANS_AXIS_LEFT = torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])


def axis_angle_rotation_batch(axis: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    axis = torch.as_tensor(axis).float()
    theta = torch.as_tensor(theta).float()
    if axis.ndim == 1:
        axis = axis.unsqueeze(0)
    if theta.ndim == 0:
        theta = theta.unsqueeze(0)
    N = axis.shape[0]
    axis = axis / torch.norm(axis, dim=1, keepdim=True)
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    cos_t = torch.cos(theta)
    sin_t = torch.sin(theta)
    one_minus_cos = 1 - cos_t
    rot = torch.zeros((N, 3, 3), dtype=axis.dtype, device=axis.device)
    rot[:, 0, 0] = cos_t + x * x * one_minus_cos
    rot[:, 0, 1] = x * y * one_minus_cos - z * sin_t
    rot[:, 0, 2] = x * z * one_minus_cos + y * sin_t
    rot[:, 1, 0] = y * x * one_minus_cos + z * sin_t
    rot[:, 1, 1] = cos_t + y * y * one_minus_cos
    rot[:, 1, 2] = y * z * one_minus_cos - x * sin_t
    rot[:, 2, 0] = z * x * one_minus_cos - y * sin_t
    rot[:, 2, 1] = z * y * one_minus_cos + x * sin_t
    rot[:, 2, 2] = cos_t + z * z * one_minus_cos
    return rot


def azi_ele_rot_to_Obj_Rmatrix_batch(azi, ele, rot) -> torch.Tensor:  # noqa: N802
    azi = torch.as_tensor(azi).float() * torch.pi / 180.0
    ele = torch.as_tensor(ele).float() * torch.pi / 180.0
    rot = torch.as_tensor(rot).float() * torch.pi / 180.0
    if azi.ndim == 0:
        azi = azi.unsqueeze(0)
    if ele.ndim == 0:
        ele = ele.unsqueeze(0)
    if rot.ndim == 0:
        rot = rot.unsqueeze(0)
    N = azi.shape[0]
    device = azi.device
    dtype = azi.dtype
    z0_axis = torch.tensor([0.0, 0.0, 1.0], device=device, dtype=dtype).expand(N, -1)
    y0_axis = torch.tensor([0.0, 1.0, 0.0], device=device, dtype=dtype).expand(N, -1)
    x0_axis = torch.tensor([1.0, 0.0, 0.0], device=device, dtype=dtype).expand(N, -1)
    R_azi = axis_angle_rotation_batch(z0_axis, -1 * azi)
    R_ele = axis_angle_rotation_batch(y0_axis, ele)
    R_rot = axis_angle_rotation_batch(x0_axis, rot)
    return R_rot @ R_ele @ R_azi


def angles_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    azi = angles[:, 0]
    ele = angles[:, 1]
    rol = angles[:, 2]
    element1 = (
        torch.cos(rol) * torch.cos(azi) - torch.sin(rol) * torch.cos(ele) * torch.sin(azi)
    ).unsqueeze(1)
    element2 = (
        torch.sin(rol) * torch.cos(azi) + torch.cos(rol) * torch.cos(ele) * torch.sin(azi)
    ).unsqueeze(1)
    element3 = (torch.sin(ele) * torch.sin(azi)).unsqueeze(1)
    element4 = (
        -torch.cos(rol) * torch.sin(azi) - torch.sin(rol) * torch.cos(ele) * torch.cos(azi)
    ).unsqueeze(1)
    element5 = (
        -torch.sin(rol) * torch.sin(azi) + torch.cos(rol) * torch.cos(ele) * torch.cos(azi)
    ).unsqueeze(1)
    element6 = (torch.sin(ele) * torch.cos(azi)).unsqueeze(1)
    element7 = (torch.sin(rol) * torch.sin(ele)).unsqueeze(1)
    element8 = (-torch.cos(rol) * torch.sin(ele)).unsqueeze(1)
    element9 = (torch.cos(ele)).unsqueeze(1)
    return torch.cat(
        (element1, element2, element3, element4, element5, element6, element7, element8, element9),
        dim=1,
    )


# ---------------------------------------------------------------- end of vendored code


def write_oa2_objectron(root: Path, flat: bool = False) -> dict[str, tuple]:
    """``ROOT/objectron/objectron_meta.csv`` + ``objectron_data/test_crop/<img_idx>.jpg`` (or the
    flat ``ROOT/objectron_meta.csv`` + ``ROOT/test_crop``); returns img_idx -> the row's
    (category, azi, ele, rot) for the rows whose crop exists."""
    base = root if flat else root / "objectron"
    crops = base / "test_crop" if flat else base / "objectron_data" / "test_crop"
    crops.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    truths = {}
    with open(base / "objectron_meta.csv", "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(["img_idx", "category_name", "azi", "ele", "rot", "source_video"])
        for idx, cat, azi, ele, rot in ROWS:
            writer.writerow([idx, cat, azi, ele, rot, f"{cat}/batch-1/{idx}"])
            if idx == "5":
                continue
            w, h = CROP_SIZES[cat.rstrip("s")]
            img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
            cv2.imwrite(str(crops / f"{idx}.jpg"), img)
            truths[idx] = (cat, azi, ele, rot)
    return truths
