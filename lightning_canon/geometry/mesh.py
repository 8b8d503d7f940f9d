"""Canonical meshes: the subdivided cube, a near-uniform sphere, user meshes, vertex lookup.

Every mesh this module returns is in the canonical (cube) frame, centred at its bounding-box
centre and scaled so that its bounding-box diagonal is 1: the cube has side 1/sqrt(3), matching
the sequence normalisation of docs/design.md section 3. Triangles are oriented outward,
``((v1 - v0) x (v2 - v0)) . centroid > 0`` for the convex built-in meshes.

Example:
    >>> mesh = cube_mesh(14)
    >>> tuple(mesh.vertices.shape), tuple(mesh.faces.shape)
    ((1016, 3), (2028, 3))
"""

from __future__ import annotations

import math
import os
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from lightning_canon import kernels

__all__ = [
    "Mesh",
    "build_canonical_mesh",
    "cube_mesh",
    "load_mesh",
    "nearest_vertex",
    "save_mesh",
    "sphere_mesh",
]

# Elements of the (chunk, M) cosine matrix that nearest_vertex materialises at once.
_NEAREST_CHUNK_ELEMENTS = 1 << 24


class Mesh(NamedTuple):
    """A triangle mesh.

    Attributes:
        vertices: (M, 3) float vertex positions in the mesh (canonical) frame.
        faces: (F, 3) int64 vertex indices per triangle, counter-clockwise seen from outside.
    """

    vertices: Tensor
    faces: Tensor


def _normalise_bbox(vertices: np.ndarray) -> np.ndarray:
    """Centre at the bounding-box centre and scale the bounding-box diagonal to 1.

    ``x' = (x - (lo + hi) / 2) / ||hi - lo||`` with lo, hi the per-axis minimum and maximum.
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    diagonal = float(np.linalg.norm(hi - lo))
    if not math.isfinite(diagonal) or diagonal <= 0.0:
        raise ValueError(f"mesh has a degenerate bounding box (diagonal {diagonal})")
    return (vertices - 0.5 * (lo + hi)) / diagonal


def _orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip triangles whose normal points towards the origin (convex, origin-centred meshes).

    A face (i, j, k) is kept if ``((v_j - v_i) x (v_k - v_i)) . (v_i + v_j + v_k) > 0`` and
    becomes (i, k, j) otherwise.
    """
    tri = vertices[faces]  # (F, 3 corners, 3 xyz)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("fi,fi->f", normal, tri.sum(axis=1)) < 0
    faces = faces.copy()
    faces[inward] = faces[inward][:, [0, 2, 1]]
    return faces


def _to_mesh(
    vertices: np.ndarray, faces: np.ndarray, dtype: torch.dtype, device: torch.device | str | None
) -> Mesh:
    return Mesh(
        vertices=torch.as_tensor(vertices, dtype=dtype, device=device),
        faces=torch.as_tensor(faces, dtype=torch.int64, device=device),
    )


def cube_mesh(
    n_per_edge: int = 14,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Mesh:
    """The subdivided cube of the paper: an n x n vertex grid on each of its six faces.

    Each face is the grid ``{-0.5 + a / (n - 1)}_{a<n} x {-0.5 + b / (n - 1)}_{b<n}`` at the
    face's fixed coordinate +-0.5; vertices on shared edges and corners are merged, giving
    ``M = 6 n^2 - 12 n + 8`` vertices (the lattice points of ``{0..n-1}^3`` on the cube's
    surface) and ``F = 12 (n - 1)^2`` outward triangles. The cube is then scaled by 1/sqrt(3) so
    its bounding-box diagonal is 1. Vertex order is deterministic: the faces are visited in the
    order -x, +x, -y, +y, -z, +z, each as a row-major grid, and every vertex is numbered at its
    first visit.

    Args:
        n_per_edge: n, vertices per cube edge (>= 2). 14 gives the paper's 1016 vertices.
        dtype: floating dtype of the vertices.
        device: device of both tensors.

    Returns:
        Mesh with vertices (M, 3) in [-1/(2 sqrt 3), 1/(2 sqrt 3)]^3 and faces (F, 3) int64.

    Raises:
        ValueError: if ``n_per_edge < 2``.

    Example:
        >>> cube_mesh(2).vertices.shape[0], cube_mesh(2).faces.shape[0]
        (8, 12)
    """
    n = int(n_per_edge)
    if n != n_per_edge or n < 2:
        raise ValueError(f"n_per_edge must be an integer >= 2, got {n_per_edge!r}")
    grid_a, grid_b = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")  # (n, n) each
    lattice_blocks = []
    for axis in range(3):
        u_axis, v_axis = (axis + 1) % 3, (axis + 2) % 3
        for fixed in (0, n - 1):
            block = np.empty((n * n, 3), dtype=np.int64)
            block[:, axis] = fixed
            block[:, u_axis] = grid_a.reshape(-1)
            block[:, v_axis] = grid_b.reshape(-1)
            lattice_blocks.append(block)
    lattice = np.concatenate(lattice_blocks)  # (6 n^2, 3) integer grid coordinates

    # Merge shared edge/corner points, numbering vertices by their first occurrence.
    keys = (lattice[:, 0] * n + lattice[:, 1]) * n + lattice[:, 2]
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    entry_to_vertex = rank[inverse.reshape(-1)]  # (6 n^2,)
    vertices = (lattice[first[order]] / (n - 1) - 0.5) / math.sqrt(3.0)  # (M, 3)

    # Two triangles per grid cell: (a, b), (a+1, b), (a+1, b+1) and (a, b), (a+1, b+1), (a, b+1).
    a, b = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    c00 = (a * n + b).reshape(-1)
    c10, c11, c01 = c00 + n, c00 + n + 1, c00 + 1
    cell_tris = np.concatenate(
        [np.stack([c00, c10, c11], axis=1), np.stack([c00, c11, c01], axis=1)]
    )  # (2 (n-1)^2, 3) entry indices within one face grid
    entries = np.concatenate([cell_tris + k * n * n for k in range(6)])  # (F, 3)
    faces = _orient_outward(vertices, entry_to_vertex[entries])
    return _to_mesh(vertices, faces, dtype, device)


def sphere_mesh(
    num_vertices: int = 1016,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Mesh:
    """A near-uniform sphere: the convex hull of a Fibonacci lattice with exactly M points.

    Point i of M lies at height ``z_i = 1 - (2 i + 1) / M`` and azimuth ``i * pi (3 - sqrt 5)``
    on the unit sphere; the hull's triangles (2 M - 4 of them) are oriented outward and sorted
    for a deterministic order. The mesh is then centred and scaled like every canonical mesh
    (bounding-box diagonal 1), so its radius is close to 1 / (2 sqrt 3).

    Args:
        num_vertices: M (>= 4).
        dtype: floating dtype of the vertices.
        device: device of both tensors.

    Returns:
        Mesh with vertices (M, 3) and faces (2 M - 4, 3) int64.

    Raises:
        ValueError: if ``num_vertices < 4``.
    """
    from scipy.spatial import ConvexHull

    m = int(num_vertices)
    if m != num_vertices or m < 4:
        raise ValueError(f"num_vertices must be an integer >= 4, got {num_vertices!r}")
    i = np.arange(m, dtype=np.float64)
    z = 1.0 - (2.0 * i + 1.0) / m
    radius = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    azimuth = i * math.pi * (3.0 - math.sqrt(5.0))
    points = np.stack([radius * np.cos(azimuth), radius * np.sin(azimuth), z], axis=1)
    hull = ConvexHull(points)
    if len(hull.vertices) != m:
        raise ValueError(f"convex hull kept {len(hull.vertices)} of {m} sphere points")
    faces = _orient_outward(points, hull.simplices.astype(np.int64))
    # Rotate each triangle so its smallest index comes first (orientation kept), then sort rows.
    faces = np.take_along_axis(
        faces, (np.argmin(faces, axis=1)[:, None] + np.arange(3)[None]) % 3, axis=1
    )
    faces = faces[np.lexsort(faces.T[::-1])]
    return _to_mesh(_normalise_bbox(points), faces, dtype, device)


def load_mesh(
    path: str | os.PathLike,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Mesh:
    """Read a triangle mesh with trimesh and normalise it to the canonical scale.

    ``x' = (x - (lo + hi) / 2) / ||hi - lo||``: centred at the bounding-box centre, bounding-box
    diagonal 1. Any format trimesh reads (obj, ply, stl, off, glb, ...) works; scenes are
    concatenated into one mesh and duplicate vertices merged (trimesh's default processing).

    Args:
        path: mesh file.
        dtype: floating dtype of the vertices.
        device: device of both tensors.

    Returns:
        Mesh with vertices (M, 3) and faces (F, 3) int64.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the file holds no triangles or cannot be read as a mesh.
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, force="mesh")
    except Exception as error:  # trimesh raises many types for unreadable files
        raise ValueError(f"could not read a mesh from {path}: {error}") from error
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"{path} does not contain a triangle mesh (got {type(loaded).__name__})")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces, dtype=np.int64)
    return _to_mesh(_normalise_bbox(vertices), faces, dtype, device)


def save_mesh(mesh: Mesh, path: str | os.PathLike) -> None:
    """Write a mesh with trimesh; the format follows the file extension (obj, ply, stl, ...).

    Args:
        mesh: the mesh; vertex order and faces are written as they are (no processing).
        path: output file.
    """
    import trimesh

    vertices, faces = _check_mesh(mesh.vertices, mesh.faces)
    trimesh.Trimesh(
        vertices=vertices.detach().cpu().double().numpy(),
        faces=faces.detach().cpu().numpy(),
        process=False,
    ).export(os.fspath(path))


def _check_mesh(vertices: Tensor, faces: Tensor) -> tuple[Tensor, Tensor]:
    if vertices.ndim != 2 or vertices.shape[-1] != 3 or not vertices.is_floating_point():
        raise ValueError(f"vertices must be a float (M, 3) tensor, got {tuple(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[-1] != 3 or faces.is_floating_point():
        raise ValueError(f"faces must be an integer (F, 3) tensor, got {tuple(faces.shape)}")
    return vertices, faces


def nearest_vertex(points: Tensor, vertices: Tensor) -> Tensor:
    """Index of the vertex whose direction is closest to each point's direction.

    ``label = argmax_m  <x / ||x||, V_m / ||V_m||>`` (docs/design.md section 8: the target vertex
    of a pixel is the one with the highest cosine to the normalised rendered point). A zero point
    (an empty pixel) has cosine 0 with every vertex and gets index 0; mask it out downstream.

    Args:
        points: (..., 3) points in the mesh frame, e.g. ``Raster.points`` of shape (B, H, W, 3).
        vertices: (M, 3) mesh vertices.

    Returns:
        (...) int64 vertex indices, on the points' device.

    Raises:
        ValueError: on wrong shapes.

    Example:
        >>> v = cube_mesh(3).vertices
        >>> bool((nearest_vertex(2.0 * v, v) == torch.arange(len(v))).all())
        True
    """
    if points.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    if vertices.ndim != 2 or vertices.shape[-1] != 3:
        raise ValueError(f"vertices must have shape (M, 3), got {tuple(vertices.shape)}")
    dtype = torch.promote_types(points.dtype, vertices.dtype)
    directions = torch.nn.functional.normalize(vertices.to(points.device, dtype), dim=-1)
    if dtype == torch.float32 and kernels.available(points):
        return kernels.nearest_direction(points, directions)  # one compiled pass on the CPU
    flat = points.reshape(-1, 3).to(dtype)  # (N, 3)
    out = torch.zeros(flat.shape[0], dtype=torch.int64, device=flat.device)
    # Only non-zero points are scored: rendered labels are zero off the object (often half
    # the pixels), and the (N, M) cosine table plus its argmax is the whole cost.
    used = (flat != 0).any(dim=-1).nonzero()[:, 0]  # (N',)
    flat = torch.nn.functional.normalize(flat.index_select(0, used), dim=-1)  # (N', 3)
    chunk = max(1, _NEAREST_CHUNK_ELEMENTS // max(1, directions.shape[0]))
    for part, index in zip(flat.split(chunk), used.split(chunk), strict=True):
        out[index] = (part @ directions.T).argmax(dim=-1)  # (chunk, M) -> (chunk,)
    return out.reshape(points.shape[:-1])


def build_canonical_mesh(
    kind: str = "cube",
    n_per_edge: int = 14,
    num_vertices: int | None = None,
    path: str | os.PathLike | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Mesh:
    """The canonical mesh a config asks for.

    Args:
        kind: ``"cube"`` (:func:`cube_mesh` with ``n_per_edge``), ``"sphere"``
            (:func:`sphere_mesh` with ``num_vertices``, default ``6 n^2 - 12 n + 8`` so it
            matches the cube's vertex count) or ``"file"`` (:func:`load_mesh` of ``path``).
        n_per_edge: cube subdivision, also the sphere's default vertex count.
        num_vertices: sphere vertex count.
        path: mesh file for ``kind="file"``.
        dtype: floating dtype of the vertices.
        device: device of both tensors.

    Returns:
        The Mesh, normalised to bounding-box diagonal 1.

    Raises:
        ValueError: for an unknown kind or a missing ``path`` with ``kind="file"``.
    """
    if kind == "cube":
        return cube_mesh(n_per_edge, dtype=dtype, device=device)
    if kind == "sphere":
        if num_vertices is None:
            num_vertices = 6 * n_per_edge**2 - 12 * n_per_edge + 8
        return sphere_mesh(num_vertices, dtype=dtype, device=device)
    if kind == "file":
        if path is None:
            raise ValueError('kind="file" needs a mesh path')
        return load_mesh(path, dtype=dtype, device=device)
    raise ValueError(f'kind must be "cube", "sphere" or "file", got {kind!r}')
