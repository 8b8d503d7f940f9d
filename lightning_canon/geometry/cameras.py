"""Pinhole cameras: projection and image-consistent intrinsics/extrinsics updates.

Conventions (docs/design.md section 3): OpenCV cameras (+x right, +y down, +z forward), column
vectors, ``x_cam = R_cam_world @ x_world + t_cam_world`` and ``u ~ K @ x_cam``. Pixel coordinates
are *continuous*: pixel edges lie on integers, so the centre of pixel ``(i, j)`` (column, row) is
``(i + 0.5, j + 0.5)`` and an image of width ``W`` spans ``[0, W]``.

Every image-space update returns, next to the new camera, the 2x3 *pixel affine* ``A`` that maps
old continuous pixel coordinates to new ones, ``u_new = A[..., :2] @ u_old + A[..., 2]``. An image
warped with ``A`` (see :func:`affine_to_cv2`) and the returned camera therefore agree by
construction: projecting a 3D point with the new camera gives ``A`` applied to its old pixel.

All functions are pure and batched over leading dimensions; they work in float32 and float64.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = [
    "CameraUpdate",
    "IntrinsicsUpdate",
    "affine_to_cv2",
    "apply_affine",
    "compose_affines",
    "crop_camera",
    "crop_resize_camera",
    "invert_affine",
    "pad_camera",
    "project",
    "resize_camera",
    "rotate_camera_inplane",
]


class IntrinsicsUpdate(NamedTuple):
    """New intrinsics ``K`` (..., 3, 3) and the pixel affine ``A`` (..., 2, 3) old -> new."""

    K: Tensor
    A: Tensor


class CameraUpdate(NamedTuple):
    """New camera ``K`` (..., 3, 3), ``R`` (..., 3, 3), ``t`` (..., 3) and pixel affine ``A``."""

    K: Tensor
    R: Tensor
    t: Tensor
    A: Tensor


def _check(x: object, name: str, tail: tuple[int, ...]) -> Tensor:
    if not isinstance(x, Tensor):
        raise ValueError(
            f"{name} must be a torch.Tensor of shape (..., {tail}), got {type(x).__name__}"
        )
    if x.ndim < len(tail) or tuple(x.shape[x.ndim - len(tail) :]) != tail:
        raise ValueError(
            f"{name} must have shape (..., {', '.join(map(str, tail))}), got {tuple(x.shape)}"
        )
    if not x.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {x.dtype}")
    return x


def _homogeneous(A: Tensor) -> Tensor:
    """(..., 2, 3) affine -> (..., 3, 3) with last row (0, 0, 1)."""
    last = torch.zeros(*A.shape[:-2], 1, 3, dtype=A.dtype, device=A.device)
    last[..., 0, 2] = 1.0
    return torch.cat([A, last], dim=-2)


def _affine(a: Tensor, b: Tensor, c: Tensor, d: Tensor, tx: Tensor, ty: Tensor) -> Tensor:
    """Stack ``[[a, b, tx], [c, d, ty]]`` elementwise into (..., 2, 3)."""
    return torch.stack([torch.stack([a, b, tx], -1), torch.stack([c, d, ty], -1)], -2)


def apply_affine(A: Tensor, uv: Tensor) -> Tensor:
    """Apply pixel affines: ``uv_new = A[..., :2] @ uv + A[..., 2]``.

    Args:
        A: (..., 2, 3) affine.
        uv: (..., N, 2) continuous pixel coordinates.

    Returns:
        (..., N, 2) transformed coordinates.
    """
    _check(A, "A", (2, 3))
    _check(uv, "uv", (2,))
    return uv @ A[..., :2].transpose(-1, -2) + A[..., None, :, 2]


def compose_affines(A_second: Tensor, A_first: Tensor) -> Tensor:
    """Affine of applying ``A_first`` then ``A_second``: ``u -> A_second(A_first(u))``.

    Returns:
        (..., 2, 3) affine ``A_second @ A_first`` in homogeneous form.
    """
    _check(A_second, "A_second", (2, 3))
    _check(A_first, "A_first", (2, 3))
    return (_homogeneous(A_second) @ _homogeneous(A_first))[..., :2, :]


def invert_affine(A: Tensor) -> Tensor:
    """Inverse pixel affine, ``u_old = A^-1(u_new)``. Shape (..., 2, 3)."""
    _check(A, "A", (2, 3))
    return torch.linalg.inv(_homogeneous(A))[..., :2, :]


def affine_to_cv2(A: Tensor) -> Tensor:
    """Continuous-coordinate affine -> the matrix ``cv2.warpAffine`` expects.

    OpenCV maps *integer* pixel indices (pixel centres at integers), ``i = u - 0.5``. With
    ``u_new = L @ u_old + b`` this gives ``i_new = L @ i_old + (b + L @ h - h)``,
    ``h = (0.5, 0.5)``.

    Args:
        A: (..., 2, 3) affine in continuous coordinates (old -> new, i.e. source -> destination).

    Returns:
        (..., 2, 3) matrix ``M`` to pass to ``cv2.warpAffine(src, M, (W, H))`` (no inverse flag).
    """
    _check(A, "A", (2, 3))
    L = A[..., :2]
    half = torch.full(A.shape[:-2] + (2, 1), 0.5, dtype=A.dtype, device=A.device)
    b = A[..., 2:] + L @ half - half
    return torch.cat([L, b], dim=-1)


def project(
    points: Tensor, K: Tensor, R: Tensor, t: Tensor, eps: float = 1e-9
) -> tuple[Tensor, Tensor]:
    """Project world points to pixels: ``x_cam = R @ x + t``, ``uv = (K x_cam)[:2] / (K x_cam)[2]``.

    Args:
        points: (..., N, 3) points in the world (e.g. sequence) frame.
        K: (..., 3, 3) intrinsics in continuous pixel coordinates (last row (0, 0, 1)).
        R: (..., 3, 3) world-to-camera rotation.
        t: (..., 3) world-to-camera translation.
        eps: depths with ``|z| < eps`` are divided by ``eps`` (sign kept) instead of zero.

    Returns:
        ``(uv, z)``: (..., N, 2) pixel coordinates and (..., N) camera depth ``x_cam[2]``;
        ``uv`` is meaningless where ``z <= 0`` (behind the camera).

    >>> K = torch.tensor([[10.0, 0, 5], [0, 10, 5], [0, 0, 1]])
    >>> uv, z = project(torch.tensor([[0.0, 0, 2]]), K, torch.eye(3), torch.zeros(3))
    >>> uv.tolist(), z.tolist()
    ([[5.0, 5.0]], [2.0])
    """
    _check(points, "points", (3,))
    _check(K, "K", (3, 3))
    _check(R, "R", (3, 3))
    _check(t, "t", (3,))
    x_cam = points @ R.transpose(-1, -2) + t[..., None, :]  # (..., N, 3)
    h = x_cam @ K.transpose(-1, -2)  # (..., N, 3)
    w = h[..., 2]
    w = torch.where(w.abs() < eps, torch.where(w < 0, -eps, eps), w)
    return h[..., :2] / w[..., None], x_cam[..., 2]


def _update_intrinsics(K: Tensor, A: Tensor) -> IntrinsicsUpdate:
    """``K_new = [A; 0 0 1] @ K``: a pixel affine applied after the projection."""
    return IntrinsicsUpdate(_homogeneous(A) @ K, A)


def _scalar_like(x: Tensor | float, ref: Tensor) -> Tensor:
    x = torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
    return x.expand(ref.shape[:-2]) if x.ndim == 0 else x


def crop_camera(K: Tensor, box: Tensor) -> IntrinsicsUpdate:
    """Crop the image to ``box``: ``u_new = u_old - (x0, y0)``, so ``c_new = c - (x0, y0)``.

    Args:
        K: (..., 3, 3) intrinsics.
        box: (..., 4) ``(x0, y0, x1, y1)`` in continuous pixel coordinates; the crop has size
            ``(x1 - x0, y1 - y0)`` and may extend past the image (padding).

    Returns:
        :class:`IntrinsicsUpdate` with ``A = [[1, 0, -x0], [0, 1, -y0]]``.
    """
    _check(K, "K", (3, 3))
    _check(box, "box", (4,))
    one, zero = torch.ones_like(box[..., 0]), torch.zeros_like(box[..., 0])
    A = _affine(one, zero, zero, one, -box[..., 0], -box[..., 1])
    return _update_intrinsics(K, A.expand(K.shape[:-2] + (2, 3)))


def resize_camera(K: Tensor, scale_xy: Tensor | tuple[float, float]) -> IntrinsicsUpdate:
    """Resize the image by ``(sx, sy)``: ``u_new = (sx u, sy v)``, so ``f_x *= sx``, ``c_x *= sx``.

    Continuous coordinates make resizing a pure scale: the image edge 0 stays at 0 and the pixel
    centre ``i + 0.5`` maps to ``(i + 0.5) * s``.

    Args:
        K: (..., 3, 3) intrinsics.
        scale_xy: (..., 2) or a pair ``(sx, sy)`` = new size / old size per axis.
    """
    _check(K, "K", (3, 3))
    scale = torch.as_tensor(scale_xy, dtype=K.dtype, device=K.device)
    if scale.shape[-1:] != (2,):
        raise ValueError(f"scale_xy must have shape (..., 2), got {tuple(scale.shape)}")
    scale = scale.expand(K.shape[:-2] + (2,))
    zero = torch.zeros_like(scale[..., 0])
    A = _affine(scale[..., 0], zero, zero, scale[..., 1], zero, zero)
    return _update_intrinsics(K, A)


def pad_camera(K: Tensor, left: Tensor | float, top: Tensor | float) -> IntrinsicsUpdate:
    """Pad the image by ``left`` columns and ``top`` rows: ``u_new = u_old + (left, top)``.

    Args:
        K: (..., 3, 3) intrinsics.
        left: (...) or scalar, columns added on the left (negative crops).
        top: (...) or scalar, rows added on top.
    """
    _check(K, "K", (3, 3))
    left_t, top_t = _scalar_like(left, K), _scalar_like(top, K)
    one, zero = torch.ones_like(left_t), torch.zeros_like(left_t)
    A = _affine(one, zero, zero, one, left_t, top_t)
    return _update_intrinsics(K, A)


def crop_resize_camera(K: Tensor, box: Tensor, out_size: int | tuple[int, int]) -> IntrinsicsUpdate:
    """Aspect-preserving crop-and-resize of ``box`` into an ``out_size`` image, centred.

    ``s = min(W_out / w, H_out / h)`` (for a square output: ``out / max(w, h)``) and the box centre
    ``b`` goes to the output centre: ``u_new = s * (u_old - b) + (W_out / 2, H_out / 2)``. The
    output margins outside the scaled box are border fill.

    Args:
        K: (..., 3, 3) intrinsics.
        box: (..., 4) ``(x0, y0, x1, y1)`` in continuous pixel coordinates, positive size.
        out_size: ``S`` (square) or ``(H_out, W_out)``.
    """
    _check(K, "K", (3, 3))
    _check(box, "box", (4,))
    H_out, W_out = (out_size, out_size) if isinstance(out_size, int) else out_size
    w = box[..., 2] - box[..., 0]
    h = box[..., 3] - box[..., 1]
    if bool((w <= 0).any() | (h <= 0).any()):
        raise ValueError(f"box must have x1 > x0 and y1 > y0, got {box.tolist()}")
    s = torch.minimum(W_out / w, H_out / h)
    zero = torch.zeros_like(s)
    tx = W_out / 2 - s * (box[..., 0] + box[..., 2]) / 2
    ty = H_out / 2 - s * (box[..., 1] + box[..., 3]) / 2
    A = _affine(s, zero, zero, s, tx, ty)
    return _update_intrinsics(K, A.expand(K.shape[:-2] + (2, 3)))


def rotate_camera_inplane(
    K: Tensor, R: Tensor, t: Tensor, angle: Tensor | float, center: Tensor | tuple[float, float]
) -> CameraUpdate:
    """Rotate the image by ``angle`` about pixel ``center`` as a camera roll about its optical axis.

    The image warp is ``u_new = Rot(angle) @ (u_old - center) + center`` with
    ``Rot(a) = [[cos a, -sin a], [sin a, cos a]]`` in pixel coordinates (y down, so a positive
    angle turns the picture clockwise on screen). The camera turns with it:
    ``R_new = Rz(angle) @ R``, ``t_new = Rz(angle) @ t`` (``Rz`` the same 2D rotation on x, y),
    and ``K_new = Ah @ K @ Rz^T`` with ``Ah = [A; 0 0 1]`` so that
    ``K_new @ Rz @ x_cam = Ah @ K @ x_cam`` for every point: exact by construction.

    For square pixels (``fx == fy``, zero skew) ``K_new`` keeps the focal length and the principal
    point is rotated with the image, ``c_new = A(c)``. For ``fx != fy`` the exact ``K_new`` acquires
    off-diagonal terms (``K_new[0, 1]``, ``K_new[1, 0]`` non-zero): it still projects exactly, but
    is no longer upper triangular; consumers that need a standard ``K`` require square pixels.

    Args:
        K: (..., 3, 3) intrinsics.
        R: (..., 3, 3) world-to-camera rotation.
        t: (..., 3) world-to-camera translation.
        angle: (...) or scalar, radians.
        center: (..., 2) or a pair, rotation centre in continuous pixel coordinates.

    Returns:
        :class:`CameraUpdate` ``(K_new, R_new, t_new, A)``.
    """
    _check(K, "K", (3, 3))
    _check(R, "R", (3, 3))
    _check(t, "t", (3,))
    batch = torch.broadcast_shapes(K.shape[:-2], R.shape[:-2], t.shape[:-1])
    a = torch.as_tensor(angle, dtype=K.dtype, device=K.device).expand(batch)
    c_xy = torch.as_tensor(center, dtype=K.dtype, device=K.device)
    if c_xy.shape[-1:] != (2,):
        raise ValueError(f"center must have shape (..., 2), got {tuple(c_xy.shape)}")
    c_xy = c_xy.expand(batch + (2,))
    cos, sin = torch.cos(a), torch.sin(a)
    cx, cy = c_xy[..., 0], c_xy[..., 1]
    # u_new = Rot (u - c) + c
    A = _affine(cos, -sin, sin, cos, cx - cos * cx + sin * cy, cy - sin * cx - cos * cy)
    zero, one = torch.zeros_like(a), torch.ones_like(a)
    Rz = torch.stack(
        [
            torch.stack([cos, -sin, zero], -1),
            torch.stack([sin, cos, zero], -1),
            torch.stack([zero, zero, one], -1),
        ],
        -2,
    )  # (..., 3, 3)
    K_new = _homogeneous(A) @ K @ Rz.transpose(-1, -2)
    R_new = Rz @ R
    t_new = (Rz @ t.expand(batch + (3,))[..., None])[..., 0]
    return CameraUpdate(K_new, R_new, t_new, A)
