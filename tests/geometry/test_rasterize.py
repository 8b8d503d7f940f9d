"""Rasterizer against trimesh ray casting, plus the camera-inside/behind/crossing cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.ndimage import binary_dilation, binary_erosion
from scipy.spatial.transform import Rotation

from lightning_canon.geometry.mesh import cube_mesh, sphere_mesh
from lightning_canon.geometry.rasterize import Raster, rasterize

pytest.importorskip("rtree")

SIZE = 48
HALF = 0.5 / np.sqrt(3.0)  # half side of the canonical cube


def intrinsics(focal: float, size: int = SIZE) -> np.ndarray:
    return np.array([[focal, 0.0, size / 2], [0.0, focal * 1.05, size / 2 - 1.3], [0, 0, 1.0]])


def look_at(centre: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera (R, t) of a camera at ``centre`` whose +z axis points at ``target``."""
    forward = target - centre
    forward = forward / np.linalg.norm(forward)
    helper = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    right = np.cross(forward, helper)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])  # rows: camera axes in the world
    R = Rotation.from_euler("z", roll).as_matrix() @ R
    return R, -R @ centre


def reference(mesh, K, R, t, size=SIZE, eps=1e-6):
    """Nearest hit with depth > eps per pixel by trimesh's ray/triangle intersector."""
    vertices = mesh.vertices.double().numpy()
    tm = trimesh.Trimesh(vertices, mesh.faces.numpy(), process=False)
    v, u = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5, indexing="ij")
    pixels = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)  # (H*W, 3)
    dirs_cam = pixels @ np.linalg.inv(K).T  # d_z = 1, so the ray parameter is the depth
    dirs = dirs_cam @ R  # world directions R^T d
    origin = -R.T @ t
    intersector = trimesh.ray.ray_triangle.RayMeshIntersector(tm)
    tri, ray, loc = intersector.intersects_id(
        np.repeat(origin[None], len(dirs), 0), dirs, multiple_hits=True, return_locations=True
    )
    depth = ((loc.reshape(-1, 3) - origin) @ R.T)[:, 2]
    keep = depth > eps
    tri, ray, loc, depth = tri[keep], ray[keep], loc.reshape(-1, 3)[keep], depth[keep]
    best_depth = np.full(len(dirs), np.inf)
    np.minimum.at(best_depth, ray, depth)
    first = depth <= best_depth[ray] + 1e-12
    points = np.zeros((len(dirs), 3))
    points[ray[first]] = loc[first]
    mask = np.isfinite(best_depth)
    depth = np.where(mask, best_depth, 0.0).reshape(size, size)
    return mask.reshape(size, size), points.reshape(size, size, 3), depth


def render(mesh, K, R, t, dtype=torch.float64, size=SIZE, **kwargs) -> Raster:
    as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=dtype)
    return rasterize(
        mesh.vertices.to(dtype),
        mesh.faces,
        as_t(K)[None],
        as_t(R)[None],
        as_t(t)[None],
        size,
        **kwargs,
    )


def interior(mask: np.ndarray) -> np.ndarray:
    """Pixels more than one pixel away from a silhouette edge (3x3 neighbourhood uniform)."""
    full = np.ones((3, 3), dtype=bool)
    return binary_erosion(mask, full, border_value=1) | ~binary_dilation(mask, full)


def point_on_face(raster: Raster, mesh, tol=1e-6) -> np.ndarray:
    """Distance of each rendered point to the plane of its claimed triangle + outside test."""
    m = raster.mask[0].numpy()
    f = raster.face_index[0].numpy()[m]
    tri = mesh.vertices.double().numpy()[mesh.faces.numpy()[f]]  # (N, 3, 3)
    bary = trimesh.triangles.points_to_barycentric(tri, raster.points[0].double().numpy()[m])
    return bary


def check_against_reference(mesh, K, R, t, dtype=torch.float64, point_tol=1e-4):
    raster = render(mesh, K, R, t, dtype)
    ref_mask, ref_points, ref_depth = reference(mesh, K, R, t)
    mask = raster.mask[0].numpy()
    away = interior(ref_mask)
    agreement = (mask == ref_mask)[away].mean()
    assert agreement >= 0.99, agreement
    both = mask & ref_mask & away
    assert both.sum() > 0
    err = np.abs(raster.points[0].double().numpy() - ref_points)[both].max()
    assert err < point_tol, err
    assert np.abs(raster.depth[0].double().numpy() - ref_depth)[both].max() < point_tol
    bary = point_on_face(raster, mesh)
    assert bary.min() > -1e-3 and bary.max() < 1 + 1e-3
    assert (raster.face_index[0][~raster.mask[0]] == -1).all()
    assert (raster.depth[0][~raster.mask[0]] == 0).all()
    assert (raster.points[0][~raster.mask[0]] == 0).all()
    return raster, ref_mask


@pytest.mark.parametrize("seed", range(4))
def test_matches_trimesh_from_outside(seed):
    rng = np.random.default_rng(seed)
    mesh = cube_mesh(6)
    direction = rng.normal(size=3)
    centre = direction / np.linalg.norm(direction) * rng.uniform(1.0, 2.5)
    R, t = look_at(centre, rng.uniform(-0.1, 0.1, 3), rng.uniform(-np.pi, np.pi))
    raster, ref_mask = check_against_reference(mesh, intrinsics(rng.uniform(40, 70)), R, t)
    assert 0.05 < ref_mask.mean() < 0.95


def test_matches_trimesh_sphere():
    mesh = sphere_mesh(300)
    R, t = look_at(np.array([0.3, -1.2, 0.5]), np.zeros(3), 0.4)
    check_against_reference(mesh, intrinsics(60.0), R, t)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_camera_inside_sees_inner_faces_everywhere(dtype):
    rng = np.random.default_rng(3)
    mesh = cube_mesh(5)
    tol = 1e-4 if dtype == torch.float64 else 2e-4
    for _ in range(3):
        centre = rng.uniform(-0.9 * HALF, 0.9 * HALF, 3)
        R = Rotation.random(random_state=rng).as_matrix()
        t = -R @ centre
        raster, ref_mask = check_against_reference(mesh, intrinsics(20.0), R, t, dtype, tol)
        assert raster.mask.all() and ref_mask.all()
        # Every point lies on the cube's surface.
        radius = raster.points.double().abs().amax(-1)
        assert (radius - HALF).abs().max() < tol


@pytest.mark.parametrize("offset", [0.0, 0.15, HALF])
def test_camera_plane_cutting_the_cube_from_inside(offset):
    """The camera plane z = 0 passes through the cube: triangles cross it."""
    mesh = cube_mesh(4)
    R = Rotation.from_euler("xyz", [0.3, -0.5, 0.2]).as_matrix()
    centre = np.array([offset, -0.05, 0.1])
    t = -R @ centre
    assert (mesh.vertices.double().numpy() @ R.T + t)[:, 2].min() < 0  # some geometry behind
    check_against_reference(mesh, intrinsics(18.0), R, t)


def test_camera_plane_cutting_the_cube_from_outside():
    """A camera outside the cube, beside it: part of the cube is behind, part in view."""
    mesh = cube_mesh(4)
    centre = np.array([0.45, 0.05, 0.1])
    R, t = look_at(centre, centre + np.array([-0.3, 0.0, -1.0]), 0.5)
    assert (mesh.vertices.double().numpy() @ R.T + t)[:, 2].min() < 0
    _, ref_mask = check_against_reference(mesh, intrinsics(18.0), R, t)
    assert 0.2 < ref_mask.mean() < 0.8


def test_geometry_millimetres_in_front_is_seen():
    mesh = cube_mesh(3)
    R = np.eye(3)
    t = np.array([0.0, 0.0, HALF + 1e-3])  # the -z face is 1 mm in front of the camera
    raster = render(mesh, intrinsics(30.0), R, t)
    assert raster.mask.all()
    assert (raster.depth - 1e-3).abs().max() < 1e-7  # float32-stored cube vertices


def test_empty_when_mesh_is_behind_camera():
    mesh = cube_mesh(4)
    t = np.array([0.0, 0.0, -2.0])
    raster = render(mesh, intrinsics(40.0), np.eye(3), t)
    assert not raster.mask.any()
    assert (raster.face_index == -1).all() and (raster.depth == 0).all()
    assert (raster.points == 0).all()


def test_float32_matches_float64():
    mesh = cube_mesh(14)
    R, t = look_at(np.array([1.2, 0.8, -0.9]), np.zeros(3), 0.3)
    K = intrinsics(55.0)
    r64 = render(mesh, K, R, t, torch.float64)
    r32 = render(mesh, K, R, t, torch.float32)
    assert r32.points.dtype == torch.float32 and r32.depth.dtype == torch.float32
    away = interior(r64.mask[0].numpy())
    assert (r32.mask[0].numpy() == r64.mask[0].numpy())[away].mean() >= 0.99
    both = r32.mask & r64.mask
    assert (r32.points.double() - r64.points)[both].abs().max() < 1e-4


def test_batched_vertices_and_chunking_agree():
    rng = np.random.default_rng(5)
    mesh = cube_mesh(8)
    cams = [look_at(rng.normal(size=3) * 1.5, np.zeros(3), rng.uniform(0, 6)) for _ in range(3)]
    K = torch.tensor(intrinsics(50.0))[None].repeat(3, 1, 1)
    R = torch.tensor(np.stack([c[0] for c in cams]))
    t = torch.tensor(np.stack([c[1] for c in cams]))
    V = mesh.vertices.double()
    shared = rasterize(V, mesh.faces, K, R, t, SIZE)
    batched = rasterize(V[None].repeat(3, 1, 1), mesh.faces, K, R, t, SIZE)
    chunked = rasterize(V, mesh.faces, K, R, t, SIZE, max_candidates=3000)
    assert all(torch.equal(a, b) for a, b in zip(shared, chunked, strict=True))
    assert torch.equal(shared.mask, batched.mask)
    assert torch.equal(shared.face_index, batched.face_index)
    torch.testing.assert_close(shared.points, batched.points, rtol=0, atol=1e-12)
    # Each view equals its own single-camera render.
    single = rasterize(V, mesh.faces, K[1:2], R[1:2], t[1:2], SIZE)
    assert torch.equal(single.face_index[0], shared.face_index[1])


def test_rectangular_image_and_no_cracks():
    mesh = cube_mesh(14)
    R, t = look_at(np.array([0.0, 0.0, -1.5]), np.zeros(3), 0.0)
    K = torch.tensor([[[80.0, 0.0, 40.0], [0.0, 80.0, 20.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    raster = rasterize(
        mesh.vertices.double(),
        mesh.faces,
        K,
        torch.tensor(R)[None],
        torch.tensor(t)[None],
        (40, 80),
    )
    assert raster.mask.shape == (1, 40, 80)
    # Looking straight at a face, its projection is a solid square: no holes along edges.
    m = raster.mask[0].numpy()
    rows, cols = np.nonzero(m)
    assert m[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1].all()


def test_gradients_flow_to_vertices():
    mesh = cube_mesh(3)
    V = mesh.vertices.double().requires_grad_(True)
    R, t = look_at(np.array([1.0, 1.2, 1.4]), np.zeros(3), 0.0)
    raster = rasterize(
        V,
        mesh.faces,
        torch.tensor(intrinsics(40.0))[None],
        torch.tensor(R)[None],
        torch.tensor(t)[None],
        SIZE,
    )
    raster.points.sum().backward()
    assert V.grad is not None and V.grad.abs().sum() > 0


@pytest.mark.parametrize(
    "change, name",
    [
        (dict(K=torch.eye(3)), "K"),
        (dict(R=torch.eye(3)[None].repeat(2, 1, 1)), "R"),
        (dict(t=torch.zeros(1, 4)), "t"),
        (dict(vertices=torch.zeros(5, 2)), "vertices"),
        (dict(vertices=torch.zeros(2, 5, 3)), "vertices"),
        (dict(faces=torch.zeros(4, 3)), "faces"),
        (dict(faces=torch.zeros(4, 2, dtype=torch.int64)), "faces"),
        (dict(R=torch.eye(3, dtype=torch.float64)[None]), "R"),
        (dict(image_size=(0, 4)), "image_size"),
        (dict(image_size="big"), "image_size"),
    ],
)
def test_bad_inputs_raise(change, name):
    args = dict(
        vertices=torch.zeros(5, 3),
        faces=torch.zeros(4, 3, dtype=torch.int64),
        K=torch.eye(3)[None],
        R=torch.eye(3)[None],
        t=torch.zeros(1, 3),
        image_size=8,
    )
    args.update(change)
    with pytest.raises(ValueError, match=name):
        rasterize(**args)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_matches_cpu(dtype):
    rng = np.random.default_rng(2)
    mesh = cube_mesh(14)
    cams = [look_at(rng.normal(size=3) * 1.3, np.zeros(3), rng.uniform(0, 6)) for _ in range(4)]
    cams.append((np.eye(3), np.array([0.05, 0.0, 0.1])))  # inside the cube
    K = torch.tensor(intrinsics(50.0), dtype=dtype)[None].repeat(len(cams), 1, 1)
    R = torch.tensor(np.stack([c[0] for c in cams]), dtype=dtype)
    t = torch.tensor(np.stack([c[1] for c in cams]), dtype=dtype)
    V = mesh.vertices.to(dtype)
    cpu = rasterize(V, mesh.faces, K, R, t, SIZE)
    cuda = rasterize(V.cuda(), mesh.faces.cuda(), K.cuda(), R.cuda(), t.cuda(), SIZE)
    assert cuda.points.is_cuda and cuda.mask.is_cuda
    assert (cuda.mask.cpu() == cpu.mask).float().mean() > 0.999
    both = cuda.mask.cpu() & cpu.mask
    assert (cuda.points.cpu() - cpu.points)[both].abs().max() < 1e-4
    assert (cuda.face_index.cpu() == cpu.face_index).float().mean() > 0.99


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_watertight_when_edges_pass_through_pixel_centres(dtype):
    """A grid whose vertices and edges (also the diagonals) hit pixel centres exactly."""
    n = 6
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    uv = np.stack([2 * j + 0.5, 2 * i + 0.5], -1).reshape(-1, 2)  # pixel coordinates
    depth = np.random.default_rng(0).uniform(1.0, 3.0, len(uv))  # non-planar surface
    vertices = np.concatenate([uv, np.ones((len(uv), 1))], 1) * depth[:, None]  # K = I
    c = (i[:-1, :-1] * (n + 1) + j[:-1, :-1]).reshape(-1)
    faces = np.concatenate(
        [np.stack([c, c + 1, c + n + 2], 1), np.stack([c, c + n + 2, c + n + 1], 1)]
    )
    raster = rasterize(
        torch.tensor(vertices, dtype=dtype),
        torch.tensor(faces),
        torch.eye(3, dtype=dtype)[None],
        torch.eye(3, dtype=dtype)[None],
        torch.zeros(1, 3, dtype=dtype),
        2 * n + 2,
    )
    inner = raster.mask[0, 1 : 2 * n, 1 : 2 * n]
    assert inner.all()
    assert not raster.mask[0, 2 * n + 1 :].any() and not raster.mask[0, :, 2 * n + 1 :].any()
