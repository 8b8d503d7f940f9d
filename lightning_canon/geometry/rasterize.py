"""A vectorised, z-buffered triangle rasterizer in plain PyTorch (CPU and CUDA).

Conventions (docs/design.md section 3): OpenCV camera, ``x_cam = R @ x + t`` with +x right, +y down,
+z forward; pixel intrinsics ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``; pixel (u, v) (column
u, row v) is sampled at the continuous image point ``p = (u + 0.5, v + 0.5, 1)``.

Method (2D homogeneous rasterization). With ``q = K x_cam`` the homogeneous pixel coordinates of
the vertices of a triangle, the edge functions ``e_i(p) = p . (q_j x q_k)`` for the cyclic
triples (i, j, k) are linear in p, and the ray through p meets the triangle's plane at camera
depth ``z(p) = det[q_0, q_1, q_2] / sum_i e_i(p)`` with barycentric coordinates
``b_i = e_i(p) / sum_j e_j(p)``, perspective-correct by construction. After flipping signs so
that ``D = det[q_0, q_1, q_2] > 0``, the ray hits the triangle at depth ``z >= eps`` exactly when
``e_i(p) >= 0`` for i = 0, 1, 2 and ``sum_i e_i(p) <= D / eps``: four linear inequalities, with
no special case for vertices behind the camera or triangles crossing the camera plane, and no
back-face culling (a camera inside a closed mesh sees its inner side). Each row of pixels
meets this convex region in one interval, so the rasterizer enumerates (triangle, row) pairs
from each triangle's row range, solves for the interval, enumerates the covered pixels, and
keeps the nearest triangle per pixel with one ``scatter_reduce(amin)`` over packed
(depth, triangle) keys. Triangles sharing an edge evaluate that edge's bound from exactly
negated coefficients, so no pixel centre falls between them.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["BoxRender", "Raster", "rasterize", "render_box"]

# Projected row ranges of triangles in front of the camera are widened by this many pixels so
# that rounding in the projection never drops a row; the exact per-row test decides coverage.
_ROW_TOLERANCE_PX = 1e-3
# Smallest |a| / (|b| + |c|) of a line a u + b v + c >= 0, so horizontal lines stay finite.
_HORIZONTAL_EDGE_RATIO = 1e-12
_EMPTY_KEY = torch.iinfo(torch.int64).max


class Raster(NamedTuple):
    """Per-pixel rasterization result; every field is batched over B cameras.

    Attributes:
        points: (B, H, W, 3) surface point in the mesh frame, ``x = sum_i b_i V_{f_i}``
            (zeros where empty).
        mask: (B, H, W) bool, True where a triangle is seen.
        face_index: (B, H, W) int64 index of the nearest triangle (-1 where empty).
        depth: (B, H, W) camera-frame z of the surface point (0 where empty).
    """

    points: Tensor
    mask: Tensor
    face_index: Tensor
    depth: Tensor


def _image_hw(image_size: int | tuple[int, int]) -> tuple[int, int]:
    if isinstance(image_size, int) and not isinstance(image_size, bool):
        height = width = image_size
    else:
        try:
            height, width = (int(v) for v in image_size)
        except (TypeError, ValueError):
            raise ValueError(f"image_size must be an int or (H, W), got {image_size!r}") from None
    if height < 1 or width < 1:
        raise ValueError(f"image_size must be positive, got {image_size!r}")
    return height, width


def _check_inputs(vertices: Tensor, faces: Tensor, K: Tensor, R: Tensor, t: Tensor) -> int:
    """Validate shapes, dtypes and devices; returns the batch size B."""
    for name, value in (("vertices", vertices), ("faces", faces), ("K", K), ("R", R), ("t", t)):
        if not isinstance(value, Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if K.ndim != 3 or K.shape[1:] != (3, 3):
        raise ValueError(f"K must have shape (B, 3, 3), got {tuple(K.shape)}")
    batch = K.shape[0]
    if R.shape != (batch, 3, 3):
        raise ValueError(f"R must have shape (B, 3, 3) = ({batch}, 3, 3), got {tuple(R.shape)}")
    if t.shape != (batch, 3):
        raise ValueError(f"t must have shape (B, 3) = ({batch}, 3), got {tuple(t.shape)}")
    if not (
        (vertices.ndim == 2 and vertices.shape[1] == 3)
        or (vertices.ndim == 3 and vertices.shape[0] == batch and vertices.shape[2] == 3)
    ):
        raise ValueError(
            f"vertices must have shape (M, 3) or (B, M, 3) with B = {batch}, "
            f"got {tuple(vertices.shape)}"
        )
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
    if faces.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"faces must be an int64 (F, 3) tensor, got dtype {faces.dtype}")
    if vertices.dtype not in (torch.float32, torch.float64):
        raise ValueError(f"vertices must be float32 or float64, got {vertices.dtype}")
    for name, value in (("K", K), ("R", R), ("t", t)):
        if value.dtype != vertices.dtype:
            raise ValueError(
                f"{name} must have the vertices' dtype {vertices.dtype}, got {value.dtype}"
            )
    for name, value in (("faces", faces), ("K", K), ("R", R), ("t", t)):
        if value.device != vertices.device:
            raise ValueError(f"{name} is on {value.device}, vertices on {vertices.device}")
    return batch


def _split_by_size(sizes: Tensor, limit: int) -> list[tuple[int, int, int]]:
    """Split ``range(len(sizes))`` into contiguous chunks whose sizes sum to at most ``limit``.

    Returns (start, end, total) per chunk. A single item larger than ``limit`` gets a chunk of
    its own. Costs one host sync (two when more than one chunk is needed).
    """
    if sizes.numel() == 0:
        return []
    cumulative = sizes.cumsum(0)
    total = int(cumulative[-1])
    if total <= limit:
        return [(0, sizes.numel(), total)] if total > 0 else []
    cumulative = cumulative.cpu()
    chunks, start, base = [], 0, 0
    while start < sizes.numel():
        end = int(torch.searchsorted(cumulative, base + limit, right=True))
        end = max(end, start + 1)
        chunk_total = int(cumulative[end - 1]) - base
        if chunk_total > 0:
            chunks.append((start, end, chunk_total))
        base += chunk_total
        start = end
    return chunks


def _expand(counts: Tensor, total: int) -> tuple[Tensor, Tensor]:
    """For counts c_g: item index g and local index 0..c_g-1 of each of the sum(c) outputs."""
    owner = torch.repeat_interleave(
        torch.arange(counts.numel(), device=counts.device), counts, output_size=total
    )  # (total,)
    first = counts.cumsum(0) - counts  # (G,) exclusive prefix sum
    local = torch.arange(total, device=counts.device) - first.index_select(0, owner)  # (total,)
    return owner, local


def _cross(a: tuple[Tensor, ...], b: tuple[Tensor, ...]) -> tuple[Tensor, Tensor, Tensor]:
    """Cross product of vectors stored as three component tensors (structure of arrays).

    Written out component-wise (no fused kernel) so that ``_cross(b, a)`` is the exact negation
    of ``_cross(a, b)`` in floating point, which keeps shared edges watertight.
    """
    return (
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    )


def _face_tables(
    q: Tensor, z: Tensor, faces: Tensor, height: int, eps: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Per (camera, triangle) coverage equations, for the N = B * F pairs b * F + f.

    Args:
        q: (B, M, 3) homogeneous pixel coordinates ``K x_cam`` of the vertices.
        z: (B, M) camera depth of the vertices.
        faces: (F, 3) int64.
        height: image height H.
        eps: minimum visible depth.

    Returns:
        first_row: (N,) int64 first candidate row.
        row_count: (N,) int64 number of candidate rows (0: nothing to draw).
        table: (19, N): lower-bound slopes (4) and offsets (4), upper-bound slopes (4) and
            offsets (4), so that row v covers the pixel centres
            ``max_k(lo_a v_c + lo_b) <= u_c <= min_k(hi_a v_c + hi_b)`` with
            ``v_c = v + 0.5``; then ``S / D`` (3), the inverse-depth plane ``1 / z = (S / D) . p``.
    """
    tri = q.index_select(1, faces.reshape(-1)).unflatten(1, (-1, 3))  # (B, F, 3 corners, 3 xyz)
    # contiguous: the merged (B, F) axis of the permuted view has stride 9, and every
    # elementwise op below on such strided rows runs several times slower
    tri = tri.permute(2, 3, 0, 1).reshape(3, 3, -1).contiguous()  # (3 corners, 3 xyz, N)
    corner = tuple(tuple(tri[k].unbind(0)) for k in range(3))
    edges = [_cross(corner[1], corner[2]), _cross(corner[2], corner[0])]
    edges.append(_cross(corner[0], corner[1]))
    det = corner[0][0] * edges[0][0] + corner[0][1] * edges[0][1] + corner[0][2] * edges[0][2]
    lines = torch.stack([torch.stack(e) for e in edges])  # (3 edges, 3 coefficients, N)
    lines = lines * det.sign()  # orient so that D = det[q0, q1, q2] > 0 inside
    det = det.abs()
    edge_sum = lines[0] + lines[1] + lines[2]  # (3, N) S with sum_i e_i(p) = S . p
    near = -edge_sum  # D / eps - S . p >= 0  <=>  z >= eps
    near[2] += det / eps
    lines = torch.cat([lines, near[None]])  # (4 lines, 3, N): a u_c + b v_c + c >= 0
    a, b, c = lines.unbind(1)  # (4, N) each

    tri_z = z.index_select(1, faces.reshape(-1)).unflatten(1, (-1, 3))  # (B, F, 3)
    tri_z = tri_z.permute(2, 0, 1).reshape(3, -1).contiguous()  # (3 corners, N)
    in_front = tri_z >= eps
    all_front = in_front.all(0)
    drawable = in_front.any(0) & (det > 0) & torch.isfinite(det)

    # Rows: the projected vertex range for triangles fully in front, every row otherwise.
    w = torch.where(all_front, tri[:, 2], torch.ones_like(tri[:, 2]))
    v_proj = tri[:, 1] / w  # (3, N)
    v_lo = torch.where(all_front, v_proj.amin(0) - _ROW_TOLERANCE_PX, -1.0)
    v_hi = torch.where(all_front, v_proj.amax(0) + _ROW_TOLERANCE_PX, float(height + 1))

    first_row = torch.ceil(v_lo.clamp(-1.0, height + 1.0) - 0.5).long().clamp(0, height)
    last_row = torch.floor(v_hi.clamp(-1.0, height + 1.0) - 0.5).long().clamp(-1, height - 1)
    row_count = torch.where(drawable, (last_row - first_row + 1).clamp_min(0), 0)

    # Column bounds: u_c >= -(b v_c + c) / a for a > 0, u_c <= -(b v_c + c) / a for a < 0.
    # A (nearly) horizontal line gets |a| >= 1e-12 (|b| + |c|), sign kept, so its bound lies far
    # outside the image except within ~1e-12 rows of the line: it passes or empties whole rows.
    # The two triangles of a shared edge hold negated (a, b, c) and get the same |a|, so no
    # pixel centre falls between them.
    a_min = (_HORIZONTAL_EDGE_RATIO * (b.abs() + c.abs())).clamp_min(torch.finfo(a.dtype).tiny)
    a = torch.copysign(torch.maximum(a.abs(), a_min), a)
    slope, offset = -b / a, -c / a
    lower = a > 0
    table = torch.cat(
        [
            torch.where(lower, slope, 0.0),
            torch.where(lower, offset, -torch.inf),
            torch.where(lower, 0.0, slope),
            torch.where(lower, torch.inf, offset),
            edge_sum / torch.where(det > 0, det, torch.ones_like(det)),
        ]
    )  # (19, N)
    return first_row, row_count, table


def _draw_rows(
    keys: Tensor,
    first_row: Tensor,
    row_count: Tensor,
    table: Tensor,
    face_offset: int,
    total_rows: int,
    num_faces: int,
    image_hw: tuple[int, int],
    max_candidates: int,
) -> None:
    """Z-buffer a contiguous chunk of (camera, triangle) pairs into ``keys`` in place.

    Args:
        keys: (B*H*W,) int64 z-buffer of packed keys ``bits(float32 z) << 32 | triangle``.
        first_row, row_count, table: the chunk's slices of :func:`_face_tables`' outputs.
        face_offset: global index ``b * F + f`` of the chunk's first pair.
        total_rows: ``row_count.sum()``.
        num_faces: F.
        image_hw: (H, W).
        max_candidates: most (pixel, triangle) candidates evaluated at once.
    """
    height, width = image_hw
    owner, local = _expand(row_count, total_rows)  # (Rw,) pair of each row, row offset
    row = first_row.index_select(0, owner) + local  # (Rw,)
    rt = table.index_select(1, owner)  # (19, Rw)
    v_c = row.to(table.dtype) + 0.5  # (Rw,)
    lo = rt[0:4] * v_c + rt[4:8]  # (4, Rw)
    hi = rt[8:12] * v_c + rt[12:16]  # (4, Rw)
    lo = torch.maximum(torch.maximum(lo[0], lo[1]), torch.maximum(lo[2], lo[3]))  # (Rw,)
    hi = torch.minimum(torch.minimum(hi[0], hi[1]), torch.minimum(hi[2], hi[3]))  # (Rw,)
    first_col = torch.ceil(lo.clamp(-1.0, width + 1.0) - 0.5).long().clamp(0, width)
    last_col = torch.floor(hi.clamp(-1.0, width + 1.0) - 0.5).long().clamp(-1, width - 1)
    col_count = (last_col - first_col + 1).clamp_min(0)  # (Rw,)

    # Inverse depth along the row: 1/z = w_u u_c + w_0 with w_0 = w_v v_c + w_1.
    w_u = rt[16]
    w_0 = rt[17] * v_c + rt[18]
    pair = owner + face_offset  # (Rw,) b * F + f
    camera = torch.div(pair, num_faces, rounding_mode="floor")
    face = pair - camera * num_faces
    pixel_base = (camera * height + row) * width + first_col  # (Rw,) flat index of first pixel

    for start, end, total in _split_by_size(col_count, max_candidates):
        cand_row, col = _expand(col_count[start:end], total)  # (C,) row of each candidate
        cand_row = cand_row + start
        u_c = (first_col.index_select(0, cand_row) + col).to(table.dtype) + 0.5  # (C,)
        inv_depth = w_u.index_select(0, cand_row) * u_c + w_0.index_select(0, cand_row)
        depth = torch.where(inv_depth > 0, 1.0 / inv_depth, float("inf")).float()
        # Positive float32 bit patterns order like the values, so amin picks the nearest
        # triangle, and the lowest triangle index among equal depths.
        key = (depth.view(torch.int32).long() << 32) | face.index_select(0, cand_row)
        keys.scatter_reduce_(0, pixel_base.index_select(0, cand_row) + col, key, reduce="amin")


def _interpolate(
    keys: Tensor, q: Tensor, vertices: Tensor, faces: Tensor, image_hw: tuple[int, int]
) -> Raster:
    """Decode the z-buffer and interpolate the winning triangle at every covered pixel.

    ``b_i = e_i(p) / sum_j e_j(p)``, ``points = sum_i b_i V_i``, ``depth = det[q] / sum_j e_j(p)``,
    evaluated with differentiable ops on ``q`` and ``vertices``.

    Args:
        keys: (B*H*W,) int64 z-buffer from :func:`_draw_rows`.
        q: (B, M, 3) homogeneous pixel coordinates ``K x_cam`` of the vertices.
        vertices: (M, 3) or (B, M, 3) mesh-frame vertices.
        faces: (F, 3) int64.
        image_hw: (H, W).
    """
    batch, num_vertices = q.shape[:2]
    height, width = image_hw
    mask = keys != _EMPTY_KEY  # (B*H*W,)
    pixel = mask.nonzero()[:, 0]  # (P,) covered pixels, flat over (B, H, W)
    face = keys.index_select(0, pixel) & 0xFFFFFFFF  # (P,)
    camera = torch.div(pixel, height * width, rounding_mode="floor")  # (P,)
    in_image = pixel - camera * (height * width)  # (P,) v * W + u
    row = torch.div(in_image, width, rounding_mode="floor")
    u_c = (in_image - row * width).to(q.dtype) + 0.5  # (P,) pixel centre
    v_c = row.to(q.dtype) + 0.5
    corners = faces.index_select(0, face)  # (P, 3)
    flat_q = q.reshape(-1, 3)  # (B*M, 3)
    flat_x = vertices.reshape(-1, 3)  # (M, 3) or (B*M, 3)
    x_offset = camera * num_vertices if vertices.ndim == 3 else 0
    tri_q, tri_x = [], []
    for k in range(3):
        index = camera * num_vertices + corners[:, k]
        tri_q.append(tuple(flat_q.index_select(0, index).unbind(-1)))  # 3 x (P,)
        tri_x.append(flat_x.index_select(0, corners[:, k] + x_offset))  # (P, 3)
    edges = [_cross(tri_q[j], tri_q[k]) for j, k in ((1, 2), (2, 0), (0, 1))]
    e = [ex * u_c + ey * v_c + ew for ex, ey, ew in edges]  # 3 x (P,) e_i(p)
    det = tri_q[0][0] * edges[0][0] + tri_q[0][1] * edges[0][1] + tri_q[0][2] * edges[0][2]
    e_sum = e[0] + e[1] + e[2]  # (P,)
    e_sum = torch.where(e_sum != 0, e_sum, torch.ones_like(e_sum))
    points = sum((e_i / e_sum)[:, None] * x_i for e_i, x_i in zip(e, tri_x, strict=True))
    depth = det / e_sum  # (P,)

    num_pixels = batch * height * width
    points_out = q.new_zeros(num_pixels, 3).index_put((pixel,), points)
    depth_out = q.new_zeros(num_pixels).index_put((pixel,), depth)
    face_out = torch.full_like(keys, -1).index_put((pixel,), face)
    return Raster(
        points_out.reshape(batch, height, width, 3),
        mask.reshape(batch, height, width),
        face_out.reshape(batch, height, width),
        depth_out.reshape(batch, height, width),
    )


def rasterize(
    vertices: Tensor,
    faces: Tensor,
    K: Tensor,
    R: Tensor,
    t: Tensor,
    image_size: int | tuple[int, int],
    *,
    eps: float = 1e-6,
    max_candidates: int = 1 << 21,
) -> Raster:
    """Render the nearest surface point, triangle and depth per pixel under B cameras.

    A vertex maps to the camera as ``x_cam = R @ x + t`` and to the image as
    ``(u, v) = (K x_cam)_{xy} / z``; pixel (u, v) samples the ray through ``(u + 0.5, v + 0.5)``.
    The ray's nearest hit at depth ``z >= eps`` wins (no back-face culling, exact handling of
    triangles behind or crossing the camera plane), and its surface point is interpolated
    with the perspective-correct barycentrics ``b_i = e_i(p) / sum_j e_j(p)`` of the module
    docstring: ``points = sum_i b_i V_{f_i}`` in the mesh frame. Ties in depth (shared edges)
    go to the lower triangle index.

    The search for the nearest triangle runs without gradient; ``points`` and ``depth`` are
    then recomputed from the inputs, so they carry gradients to ``vertices``, ``K``, ``R``
    and ``t`` for a fixed visibility.

    Args:
        vertices: (M, 3) or (B, M, 3) float32/float64 vertices in the mesh frame.
        faces: (F, 3) int64 (or int32) vertex indices.
        K: (B, 3, 3) pixel intrinsics, last row (0, 0, 1).
        R: (B, 3, 3) rotations mesh -> camera.
        t: (B, 3) translations mesh -> camera.
        image_size: H = W, or (H, W).
        eps: smallest visible depth, in mesh units (the cube's diagonal is 1).
        max_candidates: most (pixel, triangle) pairs held in memory at once; larger inputs
            are processed in chunks (of cameras, triangle rows and pixels), with the same
            result.

    Returns:
        Raster with points (B, H, W, 3), mask (B, H, W), face_index (B, H, W), depth (B, H, W).

    Raises:
        ValueError: on wrong shapes, dtypes, devices or image sizes.

    Example:
        >>> from lightning_canon.geometry.mesh import cube_mesh
        >>> mesh = cube_mesh(2)
        >>> K = torch.tensor([[[8.0, 0.0, 4.0], [0.0, 8.0, 4.0], [0.0, 0.0, 1.0]]])
        >>> raster = rasterize(mesh.vertices, mesh.faces, K, torch.eye(3)[None],
        ...                    torch.tensor([[0.0, 0.0, 2.0]]), 8)
        >>> raster.mask.shape, bool(raster.mask[0, 4, 4]), round(float(raster.depth[0, 4, 4]), 4)
        (torch.Size([1, 8, 8]), True, 1.7113)
    """
    batch = _check_inputs(vertices, faces, K, R, t)
    height, width = _image_hw(image_size)
    if not eps > 0:
        raise ValueError(f"eps must be positive, got {eps}")
    faces = faces.long()
    num_faces = faces.shape[0]
    device = vertices.device

    if vertices.ndim == 2:
        x_cam = torch.einsum("bij,mj->bmi", R, vertices) + t[:, None]  # (B, M, 3)
    else:
        x_cam = torch.einsum("bij,bmj->bmi", R, vertices) + t[:, None]  # (B, M, 3)
    q = torch.einsum("bij,bmj->bmi", K, x_cam)  # (B, M, 3) homogeneous pixel coordinates

    keys = torch.full((batch * height * width,), _EMPTY_KEY, dtype=torch.int64, device=device)
    # Cameras are processed in groups so that the per-triangle tables stay bounded too.
    cameras_per_group = max(1, max_candidates // (8 * max(num_faces, 1)))
    with torch.no_grad():
        for first_camera in range(0, batch if num_faces > 0 else 0, cameras_per_group):
            group = slice(first_camera, min(batch, first_camera + cameras_per_group))
            group_keys = keys[group.start * height * width : group.stop * height * width]
            first_row, row_count, table = _face_tables(
                q[group].detach(), x_cam[group, :, 2].detach(), faces, height, eps
            )
            for start, end, total in _split_by_size(row_count, max(height, max_candidates // 8)):
                _draw_rows(
                    group_keys,
                    first_row[start:end],
                    row_count[start:end],
                    table[:, start:end],
                    start,
                    total,
                    num_faces,
                    (height, width),
                    max(width, max_candidates),
                )
    return _interpolate(keys, q, vertices, faces, (height, width))


class BoxRender(NamedTuple):
    """Per-pixel render of an axis-aligned box; every field is batched over B cameras.

    Attributes:
        points: (B, H, W, 3) surface point in the box frame (zeros where empty).
        mask: (B, H, W) bool, True where the box is seen.
        depth: (B, H, W) camera-frame z of the surface point (0 where empty).
    """

    points: Tensor
    mask: Tensor
    depth: Tensor


def render_box(
    half_extent: float,
    K: Tensor,
    R: Tensor,
    t: Tensor,
    image_size: int | tuple[int, int],
    *,
    eps: float = 1e-6,
) -> BoxRender:
    """Render the box ``[-a, a]^3`` by casting one ray per pixel (the slab method).

    The same surface as :func:`rasterize` gives for a triangulated box (e.g. ``cube_mesh``,
    whose triangles tile the box's faces): the nearest point at camera depth ``z >= eps``
    on the ray through the pixel centre ``p = (u + 0.5, v + 0.5, 1)``, without back-face
    culling (a camera inside the box sees its inner side). With ``d = (K R)^{-1} p`` (whose
    camera z is 1, so the ray parameter is the depth) and the camera centre ``o = -R^{-1} t``,
    the ray ``o + z d`` is inside the box for ``z`` in ``[z_in, z_out]``,
    ``z_in = max_i min(s_i^-, s_i^+)`` and ``z_out = min_i max(s_i^-, s_i^+)`` with
    ``s_i^{+-} = (+-a - o_i) / d_i``; it hits at ``z_in`` if ``z_in >= eps``, else at ``z_out``
    if ``z_out >= eps``. A few elementwise operations per pixel in place of the per-triangle
    work of :func:`rasterize`: the training step renders the cube with it. No gradient.

    Args:
        half_extent: ``a > 0``, half the box's side.
        K: (B, 3, 3) pixel intrinsics, last row (0, 0, 1).
        R: (B, 3, 3) rotations box -> camera.
        t: (B, 3) translations box -> camera.
        image_size: H = W, or (H, W).
        eps: smallest visible depth.

    Returns:
        BoxRender with points (B, H, W, 3), mask (B, H, W), depth (B, H, W), in K's dtype.

    Example:
        >>> K = torch.tensor([[[8.0, 0.0, 4.0], [0.0, 8.0, 4.0], [0.0, 0.0, 1.0]]])
        >>> t = torch.tensor([[0.0, 0.0, 2.0]])
        >>> box = render_box(0.5 / 3**0.5, K, torch.eye(3)[None], t, 8)
        >>> bool(box.mask[0, 4, 4]), round(float(box.depth[0, 4, 4]), 4)
        (True, 1.7113)
    """
    if K.ndim != 3 or K.shape[1:] != (3, 3) or R.shape != K.shape or t.shape != K.shape[:2]:
        raise ValueError(
            f"K and R must be (B, 3, 3) and t (B, 3), got {tuple(K.shape)}, {tuple(R.shape)}, "
            f"{tuple(t.shape)}"
        )
    if not half_extent > 0 or not eps > 0:
        raise ValueError(f"half_extent and eps must be positive, got {half_extent}, {eps}")
    height, width = _image_hw(image_size)
    batch = K.shape[0]
    with torch.no_grad():
        u = torch.arange(width, dtype=K.dtype, device=K.device) + 0.5
        v = torch.arange(height, dtype=K.dtype, device=K.device) + 0.5
        pixels = torch.stack(
            [
                u.expand(height, width),
                v[:, None].expand(height, width),
                torch.ones_like(u).expand(height, width),
            ]
        ).reshape(3, height * width)  # (3, HW) homogeneous pixel centres
        # Directions in the box frame, one column per pixel: R^T K^{-1} p.
        rays = torch.linalg.solve(K @ R, pixels.expand(batch, 3, -1))  # (B, 3, HW)
        origin = -torch.linalg.solve(R, t[..., None])  # (B, 3, 1); R need not be orthonormal
        inverse = 1.0 / rays  # +-inf on an axis-parallel ray
        lower = (-half_extent - origin) * inverse
        upper = (half_extent - origin) * inverse
        # 0 * inf is NaN on an axis-parallel ray starting on a face plane: such a slab holds
        # the whole ray (the face itself counts as inside, as for the rasterizer's edges).
        near = torch.minimum(lower, upper).nan_to_num(nan=-torch.inf).amax(1)  # (B, HW)
        far = torch.maximum(lower, upper).nan_to_num(nan=torch.inf).amin(1)
        depth = torch.where(near >= eps, near, far)
        mask = (far >= near) & (depth >= eps) & torch.isfinite(depth)
        depth = torch.where(mask, depth, 0.0)
        points = torch.where(mask[:, None], origin + depth[:, None] * rays, 0.0)  # (B, 3, HW)
    return BoxRender(
        points.transpose(1, 2).reshape(batch, height, width, 3),
        mask.reshape(batch, height, width),
        depth.reshape(batch, height, width),
    )
