"""The ray-box render against the triangle rasterizer on the cube mesh it stands in for."""

from __future__ import annotations

import pytest
import torch

from lightning_canon.geometry.mesh import cube_mesh
from lightning_canon.geometry.rasterize import rasterize, render_box
from lightning_canon.geometry.rotations import random_rotation
from lightning_canon.geometry.vectors import normalize

HALF = 0.5 / 3**0.5


def cameras(n: int, seed: int = 0, dtype=torch.float64):
    """Random orientations, cameras 0.05-3 cube units from the centre (some inside the cube),
    intrinsics with skew and off-centre principal points; rotations rounded through float32,
    so not exactly orthonormal."""
    g = torch.Generator().manual_seed(seed)
    R = random_rotation(n, g).float().to(dtype)
    dist = torch.rand(n, generator=g) * 3.0 + 0.05
    t = torch.stack(
        [0.1 * torch.randn(n, generator=g), 0.1 * torch.randn(n, generator=g), dist], -1
    )
    f = 10 + 20 * torch.rand(n, generator=g)
    K = torch.zeros(n, 3, 3)
    K[:, 0, 0], K[:, 1, 1], K[:, 2, 2] = f, 1.1 * f, 1.0
    K[:, 0, 1] = 0.3 * torch.randn(n, generator=g)
    K[:, 0, 2], K[:, 1, 2] = 8 + torch.randn(n, generator=g), 7.5
    return K.to(dtype), R, t.to(dtype), dist


def test_same_surface_as_the_rasterized_cube():
    K, R, t, dist = cameras(128)
    assert bool((dist < HALF).any()) and bool((dist > 1.0).any())  # inside and outside
    mesh = cube_mesh(6, dtype=torch.float64)
    raster = rasterize(mesh.vertices, mesh.faces, K, R, t, (16, 15))
    box = render_box(float(mesh.vertices.abs().max()), K, R, t, (16, 15))
    assert box.points.shape == (128, 16, 15, 3)
    assert torch.equal(box.mask, raster.mask)
    assert box.mask.any() and not box.mask.all()
    torch.testing.assert_close(box.points, raster.points, rtol=0, atol=1e-11)
    torch.testing.assert_close(box.depth, raster.depth, rtol=1e-10, atol=0)
    assert not box.points[~box.mask].any() and not box.depth[~box.mask].any()


def test_float32_at_least_as_close_to_the_surface_as_the_rasterizer():
    K, R, t, _ = cameras(64, seed=1)
    truth = render_box(HALF, K, R, t, 16)
    mesh = cube_mesh(6)
    raster = rasterize(mesh.vertices, mesh.faces, K.float(), R.float(), t.float(), 16)
    box = render_box(float(mesh.vertices.abs().max()), K.float(), R.float(), t.float(), 16)
    assert torch.equal(box.mask, truth.mask) and torch.equal(raster.mask, truth.mask)
    box_err = (box.points.double() - truth.points).abs().amax()
    raster_err = (raster.points.double() - truth.points).abs().amax()
    assert box_err < 1e-4 and box_err <= raster_err


def test_axis_parallel_rays_and_cameras_on_a_face_plane():
    # The principal ray along -z from a camera above the +z face, and a camera whose centre
    # lies on the plane x = +a: rays with a zero x component start on a slab boundary.
    K = torch.tensor([[[4.0, 0.0, 2.0], [0.0, 4.0, 2.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64)[None]
    for centre in ([0.0, 0.0, -2.0], [HALF, 0.0, -2.0]):
        t = -torch.tensor([centre], dtype=torch.float64)
        mesh = cube_mesh(4, dtype=torch.float64)
        raster = rasterize(mesh.vertices, mesh.faces, K, R, t, 4)
        box = render_box(HALF, K, R, t, 4)
        assert torch.isfinite(box.points).all()
        assert torch.equal(box.mask[0, 2], raster.mask[0, 2])
        torch.testing.assert_close(box.points[raster.mask], raster.points[raster.mask])


def test_nothing_behind_the_camera_and_bad_arguments():
    K, R, t, _ = cameras(4)
    t = t.clone()
    t[:, 2] = -3.0  # the cube 3 units behind every camera
    assert not render_box(HALF, K, R, t, 8).mask.any()
    with pytest.raises(ValueError, match="half_extent"):
        render_box(0.0, K, R, t, 8)
    with pytest.raises(ValueError, match="must be"):
        render_box(HALF, K, R, t[:2], 8)


@pytest.mark.parametrize("shape, dim", [((4, 3, 10), -2), ((2, 16, 5, 5), 1), ((7, 3), -1)])
def test_normalize_matches_torch(shape, dim):
    x = torch.randn(*shape, dtype=torch.float64, requires_grad=True)
    x.data[0] = 0.0  # zero stays zero
    ours = normalize(x, dim=dim)
    theirs = torch.nn.functional.normalize(x, dim=dim)
    torch.testing.assert_close(ours, theirs)
    grad = torch.randn(shape, dtype=torch.float64)
    (g1,) = torch.autograd.grad(ours, x, grad)
    (g2,) = torch.autograd.grad(theirs, x, grad)
    torch.testing.assert_close(g1[1:], g2[1:])
