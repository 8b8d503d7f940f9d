import math

import pytest
import torch
from kornia.geometry.conversions import (
    axis_angle_to_rotation_matrix,
    quaternion_to_rotation_matrix,
    rotation_matrix_to_axis_angle,
)
from scipy.spatial.transform import Rotation

from lightning_canon.geometry import rotations as rot


def test_random_rotation_is_orthonormal_and_seeded():
    g = torch.Generator().manual_seed(0)
    R = rot.random_rotation(64, generator=g, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64).expand(64, 3, 3)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=1e-12)
    assert torch.allclose(torch.det(R), torch.ones(64, dtype=torch.float64))
    R2 = rot.random_rotation(64, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.equal(R, R2)


def test_axis_rotations_match_scipy():
    a = torch.tensor([0.3, -1.2, 2.9], dtype=torch.float64)
    for fn, axis in [(rot.rotation_x, "x"), (rot.rotation_y, "y"), (rot.rotation_z, "z")]:
        ref = torch.from_numpy(Rotation.from_euler(axis, a.numpy()[:, None]).as_matrix())
        assert torch.allclose(fn(a), ref, atol=1e-12)


def test_axis_angle_round_trip_and_scipy():
    """kornia's conversions, which the project uses, follow its conventions (column vectors)."""
    g = torch.Generator().manual_seed(1)
    v = torch.randn(100, 3, generator=g, dtype=torch.float64)
    v = (
        v
        / v.norm(dim=-1, keepdim=True)
        * torch.rand(100, 1, generator=g, dtype=torch.float64)
        * 3.1
    )
    R = axis_angle_to_rotation_matrix(v)
    ref = torch.from_numpy(Rotation.from_rotvec(v.numpy()).as_matrix())
    assert torch.allclose(R, ref, atol=1e-12)
    assert torch.allclose(rotation_matrix_to_axis_angle(R), v, atol=1e-9)
    assert torch.allclose(axis_angle_to_rotation_matrix(torch.zeros(3)), torch.eye(3))


def test_quaternion_order_is_wxyz():
    r = Rotation.from_euler("xyz", [30, -50, 80], degrees=True)
    x, y, z, w = r.as_quat()
    R = quaternion_to_rotation_matrix(torch.tensor([w, x, y, z], dtype=torch.float64))
    assert torch.allclose(R, torch.from_numpy(r.as_matrix()), atol=1e-12)


def test_6d_round_trip():
    R = rot.random_rotation(16, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    assert torch.allclose(rot.rotation_6d_to_matrix(rot.matrix_to_rotation_6d(R)), R, atol=1e-12)


def test_geodesic_and_projection():
    a = torch.linspace(0, math.pi, 7, dtype=torch.float64)
    deg = rot.geodesic_deg(torch.eye(3, dtype=torch.float64), rot.rotation_y(a))
    assert torch.allclose(deg, torch.rad2deg(a), atol=1e-9)
    R = rot.random_rotation(8, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    noisy = R + 1e-3 * torch.randn(
        8, 3, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64
    )
    P = rot.project_to_so3(noisy)
    assert torch.allclose(torch.det(P), torch.ones(8, dtype=torch.float64))
    assert rot.geodesic_deg(P, R).max() < 0.2


def test_bad_shape_raises():
    with pytest.raises(ValueError, match="R1"):
        rot.geodesic_deg(torch.eye(2), torch.eye(3))
