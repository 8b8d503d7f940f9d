"""The pose drawing: each axis from the projected origin to its projected end, nothing for a
pose behind the camera, and the same lines in the inference overlay."""

import numpy as np
from scipy.spatial.transform import Rotation

from lightning_canon.predict import render_overlay
from lightning_canon.viz import AXIS_COLOURS, draw_axes

K = np.array([[120.0, 0, 64], [0, 120.0, 48], [0, 0, 1]])


def test_draw_axes_projects_each_axis():
    # Identity pose 3 units ahead: the origin lands on the principal point (64, 48), the x
    # axis end on (64 + 120 * 0.6 / 3, 48) = (88, 48), the y axis end on (64, 72).
    canvas = np.zeros((96, 128, 3), np.uint8)
    assert draw_axes(canvas, K, np.eye(3), np.array([0.0, 0, 3]), 0.6, width=1)
    for pixel, colour in ((canvas[48, 76], AXIS_COLOURS[0]), (canvas[60, 64], AXIS_COLOURS[1])):
        # On the line the anti-aliased colour is the axis colour at >= 85 % intensity.
        scale = pixel.max() / max(colour)
        assert scale > 0.85
        np.testing.assert_allclose(pixel, scale * np.array(colour), atol=3)
    assert not canvas[:40].any() and not canvas[:, 96:].any()


def test_draw_axes_draws_nothing_behind_the_camera():
    behind = np.zeros((8, 8, 3), np.uint8)
    assert not draw_axes(behind, K, np.eye(3), np.array([0.0, 0, -1]), 0.5)
    assert not behind.any()


def test_the_inference_overlay_draws_its_axes_with_draw_axes():
    rng = np.random.default_rng(0)
    rgb = rng.random((96, 128, 3), dtype=np.float32)
    for _ in range(5):
        R = Rotation.random(random_state=rng).as_matrix()
        t = np.array([*rng.normal(0, 0.2, 2), rng.uniform(1.5, 4)])
        result = {"ok": True, "R": R, "t": t, "points3d": None, "crop": None}
        left = render_overlay(rgb, K, result, cube_scale=0.4)[:, :128]
        expected = (rgb * 255).astype(np.uint8)
        assert draw_axes(expected, K, R, t, min(1.5 * 0.4, 0.5 * t[2]))
        np.testing.assert_array_equal(left, expected)
