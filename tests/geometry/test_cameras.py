import doctest
import math

import cv2
import numpy as np
import pytest
import torch

from lightning_canon.geometry import cameras


def make_scene(batch=(5,), n=40, dtype=torch.float64, square=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    # Cameras looking roughly at the origin from distance ~3.
    R = torch.linalg.qr(torch.randn(*batch, 3, 3, generator=g, dtype=dtype))[0]
    R = R * torch.sign(torch.linalg.det(R))[..., None, None]
    t = torch.tensor([0.0, 0.0, 3.0], dtype=dtype).expand(*batch, 3).clone()
    t = t + 0.1 * torch.randn(*batch, 3, generator=g, dtype=dtype)
    fx = 80 + 20 * torch.rand(batch, generator=g, dtype=dtype)
    fy = fx if square else fx * 1.3
    K = torch.zeros(*batch, 3, 3, dtype=dtype)
    K[..., 0, 0], K[..., 1, 1] = fx, fy
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = 48.3, 45.1, 1.0
    pts = torch.rand(*batch, n, 3, generator=g, dtype=dtype) - 0.5
    return K, R, t, pts


def assert_consistent(K, R, t, pts, upd_K, upd_R, upd_t, A, atol=1e-8):
    uv_old, z_old = cameras.project(pts, K, R, t)
    uv_new, z_new = cameras.project(pts, upd_K, upd_R, upd_t)
    torch.testing.assert_close(uv_new, cameras.apply_affine(A, uv_old), atol=atol, rtol=0)
    torch.testing.assert_close(z_new, z_old)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_project_matches_manual(dtype):
    K, R, t, pts = make_scene(dtype=dtype)
    uv, z = cameras.project(pts, K, R, t)
    x = torch.einsum("bij,bnj->bni", R, pts) + t[:, None]
    h = torch.einsum("bij,bnj->bni", K, x)
    torch.testing.assert_close(uv, h[..., :2] / h[..., 2:])
    torch.testing.assert_close(z, x[..., 2])
    assert uv.dtype == dtype


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_intrinsics_updates_are_pixel_affines(dtype):
    K, R, t, pts = make_scene(dtype=dtype)
    atol = 1e-8 if dtype == torch.float64 else 1e-3
    box = torch.tensor([10.5, -3.0, 70.0, 60.25], dtype=dtype).expand(5, 4)
    for upd in [
        cameras.crop_camera(K, box),
        cameras.resize_camera(K, (0.5, 0.75)),
        cameras.pad_camera(K, 7.0, -2.0),
        cameras.crop_resize_camera(K, box, 64),
        cameras.crop_resize_camera(K, box, (32, 48)),
    ]:
        assert upd.A.shape == (5, 2, 3) and upd.K.shape == (5, 3, 3)
        assert_consistent(K, R, t, pts, upd.K, R, t, upd.A, atol=atol)


def test_crop_resize_centres_box_and_preserves_aspect():
    K = torch.eye(3, dtype=torch.float64)
    box = torch.tensor([10.0, 20.0, 30.0, 60.0], dtype=torch.float64)  # 20 x 40
    A = cameras.crop_resize_camera(K, box, 64).A
    corners = torch.tensor([[10.0, 20.0], [30.0, 60.0], [20.0, 40.0]], dtype=torch.float64)
    out = cameras.apply_affine(A, corners)
    torch.testing.assert_close(
        out, torch.tensor([[16.0, 0.0], [48.0, 64.0], [32.0, 32.0]], dtype=torch.float64)
    )


@pytest.mark.parametrize("square", [True, False])
def test_inplane_rotation_is_camera_roll(square):
    K, R, t, pts = make_scene(square=square)
    angle = torch.linspace(-0.5, 0.5, 5, dtype=torch.float64)
    upd = cameras.rotate_camera_inplane(K, R, t, angle, (32.0, 30.0))
    assert_consistent(K, R, t, pts, upd.K, upd.R, upd.t, upd.A)
    # R stays a rotation; roll is about the optical axis: the camera centre does not move.
    eye = torch.eye(3, dtype=torch.float64).expand(5, 3, 3)
    torch.testing.assert_close(upd.R @ upd.R.transpose(-1, -2), eye)
    centre_old = -(R.transpose(-1, -2) @ t[..., None])[..., 0]
    centre_new = -(upd.R.transpose(-1, -2) @ upd.t[..., None])[..., 0]
    torch.testing.assert_close(centre_new, centre_old)
    if square:
        torch.testing.assert_close(upd.K[..., :2, :2], K[..., :2, :2])  # focal kept, no skew
        c_new = cameras.apply_affine(upd.A, K[..., None, :2, 2])[..., 0, :]
        torch.testing.assert_close(upd.K[..., :2, 2], c_new)  # principal point rotated


def test_rotation_direction_and_composition():
    K = torch.eye(3, dtype=torch.float64)
    upd = cameras.rotate_camera_inplane(
        K,
        torch.eye(3, dtype=torch.float64),
        torch.zeros(3, dtype=torch.float64),
        math.pi / 2,
        (0.0, 0.0),
    )
    out = cameras.apply_affine(upd.A, torch.tensor([[1.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(
        out, torch.tensor([[0.0, 1.0]], dtype=torch.float64), atol=1e-12, rtol=0
    )
    A1 = cameras.crop_camera(K, torch.tensor([1.0, 2.0, 5.0, 6.0], dtype=torch.float64)).A
    A = cameras.compose_affines(upd.A, A1)
    u = torch.tensor([[3.0, 4.0]], dtype=torch.float64)
    torch.testing.assert_close(
        cameras.apply_affine(A, u), cameras.apply_affine(upd.A, cameras.apply_affine(A1, u))
    )
    torch.testing.assert_close(
        cameras.apply_affine(cameras.invert_affine(A), cameras.apply_affine(A, u)), u
    )


def test_cv2_warp_matches_affine():
    """A bright pixel warped by cv2 with affine_to_cv2(A) lands where A sends its centre."""
    img = np.zeros((40, 50), np.float32)
    img[12, 17] = 1.0  # row 12, column 17: centre (17.5, 12.5)
    K = torch.eye(3, dtype=torch.float64)
    A1 = cameras.crop_resize_camera(
        K, torch.tensor([5.0, 4.0, 35.0, 30.0], dtype=torch.float64), 60
    ).A
    A2 = cameras.rotate_camera_inplane(
        K, torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64), 0.4, (30.0, 30.0)
    ).A
    A = cameras.compose_affines(A2, A1)
    M = cameras.affine_to_cv2(A).numpy()
    out = cv2.warpAffine(img, M, (60, 60), flags=cv2.INTER_LINEAR)
    ys, xs = np.mgrid[:60, :60]
    centroid = np.array([(out * (xs + 0.5)).sum(), (out * (ys + 0.5)).sum()]) / out.sum()
    expected = cameras.apply_affine(A, torch.tensor([[17.5, 12.5]], dtype=torch.float64))[0].numpy()
    np.testing.assert_allclose(centroid, expected, atol=0.05)


def test_bad_shapes_raise_named_errors():
    K = torch.eye(3)
    with pytest.raises(ValueError, match=r"K must have shape \(\.\.\., 3, 3\)"):
        cameras.crop_camera(torch.eye(2), torch.zeros(4))
    with pytest.raises(ValueError, match="box"):
        cameras.crop_camera(K, torch.zeros(3))
    with pytest.raises(ValueError, match="points"):
        cameras.project(torch.zeros(4, 2), K, K, torch.zeros(3))
    with pytest.raises(ValueError, match="x1 > x0"):
        cameras.crop_resize_camera(K, torch.tensor([5.0, 5.0, 5.0, 9.0]), 8)
    with pytest.raises(ValueError, match="center"):
        cameras.rotate_camera_inplane(K, K, torch.zeros(3), 0.1, (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="scale_xy"):
        cameras.resize_camera(K, (1.0, 2.0, 3.0))


def test_doctests():
    assert doctest.testmod(cameras).failed == 0
