"""Rotation helpers: construction, conversion and distances on SO(3).

Conventions: rotations are (..., 3, 3) matrices acting on column vectors, ``y = R @ x``.
Angles are in radians unless a name says ``_deg``. Randomness goes through an explicit
``generator`` argument; nothing here keeps state. Quaternion (``(w, x, y, z)``, Hamilton) and
axis-angle conversions are kornia's (``kornia.geometry.conversions``), which share these
conventions.
"""

from __future__ import annotations

import math

import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix
from torch import Tensor

__all__ = [
    "geodesic_deg",
    "matrix_to_rotation_6d",
    "project_to_so3",
    "random_rotation",
    "rotation_6d_to_matrix",
    "rotation_x",
    "rotation_y",
    "rotation_z",
]


def _check_matrix(R: Tensor, name: str = "R") -> None:
    if not isinstance(R, Tensor) or R.ndim < 2 or R.shape[-2:] != (3, 3):
        shape = tuple(R.shape) if isinstance(R, Tensor) else type(R).__name__
        raise ValueError(f"{name} must be a tensor of shape (..., 3, 3), got {shape}")


def _axis_rotation(angle: Tensor | float, axis: int) -> Tensor:
    angle = torch.as_tensor(angle)
    if not angle.is_floating_point():
        angle = angle.to(torch.get_default_dtype())
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == 1:
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def rotation_x(angle: Tensor | float) -> Tensor:
    """Rotation about +x by ``angle`` (radians), right-handed. Shape (..., 3, 3).

    >>> rotation_x(0.0).diagonal().tolist()
    [1.0, 1.0, 1.0]
    """
    return _axis_rotation(angle, 0)


def rotation_y(angle: Tensor | float) -> Tensor:
    """Rotation about +y by ``angle`` (radians): maps +z towards +x. Shape (..., 3, 3)."""
    return _axis_rotation(angle, 1)


def rotation_z(angle: Tensor | float) -> Tensor:
    """Rotation about +z by ``angle`` (radians): maps +x towards +y. Shape (..., 3, 3).

    In an OpenCV camera (+z forward, +y down) a positive angle turns the image clockwise.
    """
    return _axis_rotation(angle, 2)


def random_rotation(
    n: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Rotations drawn uniformly (Haar measure) from SO(3) via random unit quaternions.

    Args:
        n: number of rotations.
        generator: source of randomness; must live on ``device``.
        dtype, device: of the output.

    Returns:
        (n, 3, 3) rotation matrices.
    """
    q = torch.randn(n, 4, generator=generator, dtype=dtype, device=device)
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(dtype).tiny)
    return quaternion_to_rotation_matrix(q)


def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """Continuous 6D representation (first two columns, ..., 6) to a rotation (..., 3, 3).

    Gram-Schmidt on the two 3-vectors; they become the first two columns of R.
    """
    if d6.shape[-1] != 6:
        raise ValueError(f"d6 must have shape (..., 6), got {tuple(d6.shape)}")
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rotation_6d(R: Tensor) -> Tensor:
    """First two columns of R, concatenated: (..., 3, 3) -> (..., 6)."""
    _check_matrix(R)
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def project_to_so3(M: Tensor) -> Tensor:
    """Nearest rotation in the Frobenius sense: U diag(1, 1, det(U V^T)) V^T for M = U S V^T."""
    _check_matrix(M, "M")
    U, _, Vh = torch.linalg.svd(M)
    d = torch.det(U @ Vh)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], dim=-1))
    return U @ D @ Vh


def geodesic_deg(R1: Tensor, R2: Tensor) -> Tensor:
    """Geodesic angle between rotations, in degrees: arccos((trace(R1^T R2) - 1) / 2).

    Computed through atan2 of the rotation vector norm for accuracy near 0 and 180 deg.

    >>> round(float(geodesic_deg(rotation_z(0.5), rotation_z(0.2))), 4)
    17.1887
    """
    _check_matrix(R1, "R1")
    _check_matrix(R2, "R2")
    R = R1.transpose(-1, -2) @ R2
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        dim=-1,
    )
    sin = skew.norm(dim=-1) / 2
    return torch.atan2(sin, cos) * (180.0 / math.pi)
