"""Canonical meshes: counts, normalisation, orientation, watertightness, I/O, vertex lookup."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from lightning_canon.geometry.mesh import (
    Mesh,
    build_canonical_mesh,
    cube_mesh,
    load_mesh,
    nearest_vertex,
    save_mesh,
    sphere_mesh,
)


def as_trimesh(mesh: Mesh) -> trimesh.Trimesh:
    return trimesh.Trimesh(mesh.vertices.double().numpy(), mesh.faces.numpy(), process=False)


def bbox_diagonal(vertices: torch.Tensor) -> float:
    return float((vertices.amax(0) - vertices.amin(0)).norm())


def outward(mesh: Mesh) -> torch.Tensor:
    tri = mesh.vertices.double()[mesh.faces]  # (F, 3, 3)
    normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return (normal * tri.mean(1)).sum(-1)


@pytest.mark.parametrize("n", [2, 3, 5, 14])
def test_cube_counts_scale_orientation(n):
    mesh = cube_mesh(n, dtype=torch.float64)
    assert mesh.vertices.shape == (6 * n * n - 12 * n + 8, 3)
    assert mesh.faces.shape == (12 * (n - 1) ** 2, 3)
    assert mesh.vertices.dtype == torch.float64 and mesh.faces.dtype == torch.int64
    assert math.isclose(bbox_diagonal(mesh.vertices), 1.0, rel_tol=1e-12)
    half = 0.5 / math.sqrt(3.0)
    # Every vertex is on the surface, the grid is uniform, and the cube is centred.
    assert torch.allclose(mesh.vertices.abs().amax(-1), torch.tensor(half, dtype=torch.float64))
    assert torch.allclose(mesh.vertices.mean(0), torch.zeros(3, dtype=torch.float64), atol=1e-15)
    assert len(torch.unique(mesh.vertices[:, 0])) == n
    assert (outward(mesh) > 0).all()
    tm = as_trimesh(mesh)
    assert tm.is_watertight and tm.is_winding_consistent
    assert math.isclose(tm.volume, (2 * half) ** 3, rel_tol=1e-9)
    assert len(np.unique(mesh.vertices.numpy().round(12), axis=0)) == len(mesh.vertices)


def test_cube_paper_size_and_determinism():
    mesh = cube_mesh()
    assert mesh.vertices.shape == (1016, 3) and mesh.faces.shape == (2028, 3)
    assert mesh.vertices.dtype == torch.float32
    again = cube_mesh(14)
    assert torch.equal(mesh.vertices, again.vertices) and torch.equal(mesh.faces, again.faces)
    # Equal-area triangles: the grid spacing is (1 / sqrt 3) / 13.
    areas = as_trimesh(mesh).area_faces
    assert np.allclose(areas, 0.5 * (1 / math.sqrt(3) / 13) ** 2, rtol=1e-5)


def test_cube_n2_corners():
    mesh = cube_mesh(2, dtype=torch.float64)
    expected = {tuple(c) for c in np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T}
    got = {tuple(c) for c in np.sign(mesh.vertices.numpy()).astype(int)}
    assert got == expected


@pytest.mark.parametrize("n", [1, 0, 2.5])
def test_cube_bad_n(n):
    with pytest.raises(ValueError, match="n_per_edge"):
        cube_mesh(n)


@pytest.mark.parametrize("m", [4, 100, 1016])
def test_sphere(m):
    mesh = sphere_mesh(m, dtype=torch.float64)
    assert mesh.vertices.shape == (m, 3) and mesh.faces.shape == (2 * m - 4, 3)
    assert math.isclose(bbox_diagonal(mesh.vertices), 1.0, rel_tol=1e-12)
    centre = 0.5 * (mesh.vertices.amax(0) + mesh.vertices.amin(0))
    assert centre.abs().max() < 1e-12
    assert (outward(mesh) > 0).all()
    tm = as_trimesh(mesh)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    if m >= 100:  # near-uniform: radii agree to a few percent, areas within a small factor
        radius = mesh.vertices.norm(dim=-1)
        assert (radius.max() - radius.min()) / radius.mean() < 0.05
        areas = tm.area_faces
        assert areas.max() / areas.min() < 4
    assert torch.equal(sphere_mesh(m).faces, mesh.faces)


def test_sphere_bad_count():
    with pytest.raises(ValueError, match="num_vertices"):
        sphere_mesh(3)


def test_nearest_vertex_identity_and_shapes():
    mesh = cube_mesh(14)
    labels = nearest_vertex(mesh.vertices, mesh.vertices)
    assert torch.equal(labels, torch.arange(len(mesh.vertices)))
    # Scale does not matter (cosine), and any leading shape works, e.g. (B, H, W, 3).
    grid = (3.0 * mesh.vertices[:1000]).reshape(2, 10, 50, 3)
    out = nearest_vertex(grid, mesh.vertices)
    assert out.shape == (2, 10, 50) and out.dtype == torch.int64
    assert torch.equal(out.reshape(-1), torch.arange(1000))


def test_nearest_vertex_matches_brute_force_and_chunks(monkeypatch):
    import lightning_canon.geometry.mesh as mesh_module

    generator = torch.Generator().manual_seed(0)
    vertices = sphere_mesh(200, dtype=torch.float64).vertices
    points = torch.randn(7, 13, 3, generator=generator, dtype=torch.float64)
    expected = (
        torch.nn.functional.normalize(points, dim=-1)
        @ torch.nn.functional.normalize(vertices, dim=-1).T
    ).argmax(-1)
    assert torch.equal(nearest_vertex(points, vertices), expected)
    monkeypatch.setattr(mesh_module, "_NEAREST_CHUNK_ELEMENTS", 5000)  # chunks of 25 points
    assert torch.equal(nearest_vertex(points, vertices), expected)
    assert nearest_vertex(points[:0], vertices).shape == (0, 13)


def test_nearest_vertex_bad_shapes():
    with pytest.raises(ValueError, match="points"):
        nearest_vertex(torch.zeros(4, 2), torch.zeros(5, 3))
    with pytest.raises(ValueError, match="vertices"):
        nearest_vertex(torch.zeros(4, 3), torch.zeros(2, 5, 3))


@pytest.mark.parametrize("suffix", ["obj", "ply", "stl"])
def test_save_load_round_trip(tmp_path, suffix):
    mesh = cube_mesh(4, dtype=torch.float64)
    path = tmp_path / f"cube.{suffix}"
    save_mesh(mesh, path)
    loaded = load_mesh(path, dtype=torch.float64)
    assert loaded.vertices.shape == mesh.vertices.shape
    assert loaded.faces.shape == mesh.faces.shape
    assert math.isclose(bbox_diagonal(loaded.vertices), 1.0, rel_tol=1e-9)
    assert as_trimesh(loaded).is_watertight
    # Same vertex set (the order may change through processing).
    a = np.unique(mesh.vertices.numpy().round(6), axis=0)
    b = np.unique(loaded.vertices.numpy().round(6), axis=0)
    assert np.array_equal(a, b)


def test_load_normalises_any_mesh(tmp_path):
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    box.apply_translation([3.0, -1.0, 7.0])
    path = tmp_path / "box.ply"
    box.export(path)
    mesh = load_mesh(str(path), dtype=torch.float64)
    lo, hi = mesh.vertices.amin(0), mesh.vertices.amax(0)
    assert torch.allclose(lo + hi, torch.zeros(3, dtype=torch.float64), atol=1e-12)
    assert math.isclose(float((hi - lo).norm()), 1.0, rel_tol=1e-12)
    expected = torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64) / math.sqrt(5.25)
    assert torch.allclose(hi - lo, expected)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_mesh(tmp_path / "missing.obj")
    bad = tmp_path / "notes.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(ValueError):
        load_mesh(bad)


def test_build_canonical_mesh(tmp_path):
    cube = build_canonical_mesh("cube", n_per_edge=5)
    assert torch.equal(cube.vertices, cube_mesh(5).vertices)
    sphere = build_canonical_mesh("sphere", n_per_edge=5)
    assert sphere.vertices.shape[0] == cube.vertices.shape[0]
    assert build_canonical_mesh("sphere", num_vertices=50).vertices.shape == (50, 3)
    path = tmp_path / "c.ply"
    save_mesh(cube, path)
    assert build_canonical_mesh("file", path=path).faces.shape == cube.faces.shape
    with pytest.raises(ValueError, match="path"):
        build_canonical_mesh("file")
    with pytest.raises(ValueError, match="kind"):
        build_canonical_mesh("torus")
