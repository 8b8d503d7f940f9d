"""The shared pose drawing gives the inference overlay's axes pixel for pixel."""

import numpy as np
from scipy.spatial.transform import Rotation

from lightning_canon.predict import _draw_axes as predict_draw_axes
from lightning_canon.viz import draw_axes


def test_draw_axes_matches_the_inference_overlay():
    rng = np.random.default_rng(0)
    K = np.array([[120.0, 0, 64], [0, 120.0, 48], [0, 0, 1]])
    for _ in range(10):
        R = Rotation.random(random_state=rng).as_matrix()
        t = np.array([*rng.normal(0, 0.2, 2), rng.uniform(1.5, 4)])
        a = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
        b = a.copy()
        assert draw_axes(a, K, R, t, 0.6) == predict_draw_axes(b, K, R, t, 0.6)
        np.testing.assert_array_equal(a, b)
    behind = np.zeros((8, 8, 3), np.uint8)
    assert not draw_axes(behind, K, np.eye(3), np.array([0.0, 0, -1]), 0.5)
    assert not behind.any()
