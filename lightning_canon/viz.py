"""Drawing a pose on an image: the object frame's axes projected through a camera."""

from __future__ import annotations

import numpy as np

__all__ = ["AXIS_COLOURS", "draw_axes"]

AXIS_COLOURS = ((255, 40, 40), (40, 220, 40), (40, 110, 255))  # RGB of x (red), y (green), z (blue)


def draw_axes(
    canvas: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    length: float,
    colours: tuple[tuple[int, int, int], ...] = AXIS_COLOURS,
    width: int | None = None,
) -> bool:
    """Draw the object frame's x, y, z axes into ``canvas`` (in place, anti-aliased lines).

    The origin and the axis end points ``length * e_i`` are projected with ``u ~ K @ (R @ x +
    t)``: ``x_cam = R @ x_obj + t`` (OpenCV camera), pixel centres at integer + 0.5.

    Args:
        canvas: uint8 (H, W, 3) RGB image, drawn into.
        K: (3, 3) intrinsics in pixels of ``canvas``.
        R: (3, 3) object-to-camera rotation.
        t: (3,) object-to-camera translation.
        length: axis length in object units.
        colours: RGB of the x, y and z axes.
        width: line width in pixels; default ``max(1, round(max(H, W) / 150))``.

    Returns:
        False, drawing nothing, when a point lies behind the camera or projects non-finite or
        absurdly far (more than 1e6 pixels); True otherwise.
    """
    import cv2

    pts = np.concatenate([np.zeros((1, 3)), np.eye(3) * length], 0)  # (4, 3) origin + axes
    cam = pts @ R.T + t
    if (cam[:, 2] <= 1e-6).any():
        return False
    uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
    if not np.isfinite(uv).all() or np.abs(uv).max() > 1e6:
        return False
    if width is None:
        width = max(1, round(max(canvas.shape[:2]) / 150))
    origin = tuple(int(round(v)) for v in uv[0])
    for i, colour in enumerate(colours):
        end = tuple(int(round(v)) for v in uv[i + 1])
        cv2.line(canvas, origin, end, colour, width, lineType=cv2.LINE_AA)
    return True
