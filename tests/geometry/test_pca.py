"""Tests for the robust PCA frame and the similarity it defines (float64 known answers)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lightning_canon.geometry.pca import (
    PCAFrame,
    _weighted_quantile,
    apply_similarity,
    normalize_camera,
    pca_frame,
)
from lightning_canon.geometry.rotations import geodesic_deg, random_rotation

D = torch.float64


def _skewed_cloud(n: int, seed: int, sigmas=(3.0, 1.5, 0.5)):
    """Cloud with positive skew along its planted axes 0 and 1, rotated and shifted.

    Returns points (n, 3), R_true (rows = planted axes in the input frame), offset (3,).
    """
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 2, 2, generator=g, dtype=D).clamp_min(1e-300)
    skew = -u.log().sum(-1) - 2.0  # Gamma(2, 1) as a sum of two Exp(1), minus its mean
    y = torch.cat([skew, torch.randn(n, 1, generator=g, dtype=D)], -1)
    y = y * torch.tensor(sigmas, dtype=D)
    R_true = random_rotation(1, generator=g, dtype=D)[0]
    offset = torch.tensor([1.0, -2.0, 0.5], dtype=D)
    return y @ R_true + offset, R_true, offset  # x = R^T y + offset


def _box_diagonal(x: torch.Tensor, q=(0.1, 0.9)) -> float:
    lo = np.quantile(x.numpy(), q[0], axis=0, method="hazen")
    hi = np.quantile(x.numpy(), q[1], axis=0, method="hazen")
    return float(np.linalg.norm(hi - lo))


def test_weighted_quantile_matches_numpy_hazen():
    g = torch.Generator().manual_seed(0)
    v = torch.randn(3, 101, generator=g, dtype=D)
    w = torch.ones(3, 101, dtype=D)
    w[1, 50:] = 0.0  # padding
    for q in (0.0, 0.1, 0.5, 0.9, 1.0):
        got = _weighted_quantile(v, w, q)
        want = [
            np.quantile(v[0].numpy(), q, method="hazen"),
            np.quantile(v[1, :50].numpy(), q, method="hazen"),
            np.quantile(v[2].numpy(), q, method="hazen"),
        ]
        np.testing.assert_allclose(got.numpy(), want, atol=1e-12)


def test_pca_frame_recovers_planted_axes_with_sign_rule():
    x, R_true, _ = _skewed_cloud(20000, seed=1)
    f = pca_frame(x)
    assert bool(f.ok)
    torch.testing.assert_close(torch.linalg.det(f.R), torch.tensor(1.0, dtype=D))
    # skew of axes 0 and 1 is positive by construction, so the signs are determined
    assert geodesic_deg(f.R, R_true) < 2.0


def test_pca_frame_det_plus_one_and_unit_box_diagonal():
    for seed in range(6):
        x, _, _ = _skewed_cloud(3000, seed=seed)
        x = x * torch.tensor([1.0, 1.0, -1.0], dtype=D)  # mirror: eigh alone may go left-handed
        f = pca_frame(x)
        torch.testing.assert_close(torch.linalg.det(f.R), torch.tensor(1.0, dtype=D))
        torch.testing.assert_close(f.R @ f.R.T, torch.eye(3, dtype=D))
        x_norm = apply_similarity(x, f)
        assert abs(_box_diagonal(x_norm) - 1.0) < 1e-12
        lo = np.quantile(x_norm.numpy(), 0.1, axis=0, method="hazen")
        hi = np.quantile(x_norm.numpy(), 0.9, axis=0, method="hazen")
        np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)


def test_apply_similarity_equation():
    x, _, _ = _skewed_cloud(500, seed=2)
    f = pca_frame(x)
    expected = f.scale * (x - f.center) @ f.R.T
    torch.testing.assert_close(apply_similarity(x, f), expected)


def test_pca_frame_is_robust_to_far_outliers():
    x, _, _ = _skewed_cloud(4000, seed=3)
    g = torch.Generator().manual_seed(3)
    n_out = 200  # 5%
    far = torch.randn(n_out, 3, generator=g, dtype=D)
    far = 100.0 * far / far.norm(dim=-1, keepdim=True)
    clean, dirty = pca_frame(x), pca_frame(torch.cat([x, far]))
    assert geodesic_deg(clean.R, dirty.R) < 3.0
    assert (clean.center - dirty.center).norm() < 0.05 / clean.scale
    assert abs(float(dirty.scale / clean.scale) - 1.0) < 0.1


def test_pca_frame_batched_with_padding_matches_unbatched():
    clouds = [_skewed_cloud(n, seed=10 + i)[0] for i, n in enumerate((600, 400, 500))]
    N = 600
    pts = torch.zeros(3, N, 3, dtype=D)
    mask = torch.zeros(3, N, dtype=D)
    for i, c in enumerate(clouds):
        pts[i, : len(c)] = c
        pts[i, len(c) :] = 1e6  # garbage in the padding
        mask[i, : len(c)] = 1.0
    fb = pca_frame(pts, weights=mask)
    assert fb.ok.all()
    for i, c in enumerate(clouds):
        fi = pca_frame(c)
        torch.testing.assert_close(fb.R[i], fi.R)
        torch.testing.assert_close(fb.center[i], fi.center)
        torch.testing.assert_close(fb.scale[i], fi.scale)
    x_norm = apply_similarity(pts, fb)  # (B,) frame on (B, N, 3) points
    torch.testing.assert_close(x_norm[1, :400], apply_similarity(clouds[1], pca_frame(clouds[1])))


def test_pca_frame_degenerate_inputs():
    with pytest.raises(ValueError, match="at least 4"):
        pca_frame(torch.randn(3, 3, dtype=D))
    with pytest.raises(ValueError, match="degenerate"):
        pca_frame(torch.ones(10, 3, dtype=D))
    with pytest.raises(ValueError, match="points"):
        pca_frame(torch.randn(10, 2, dtype=D))
    with pytest.raises(ValueError, match="weights"):
        pca_frame(torch.randn(10, 3, dtype=D), weights=torch.ones(9, dtype=D))
    with pytest.raises(ValueError, match="quantiles"):
        pca_frame(torch.randn(10, 3, dtype=D), quantiles=(0.9, 0.1))
    good, _, _ = _skewed_cloud(50, seed=4)
    pts = torch.stack([good, torch.ones(50, 3, dtype=D), torch.randn(50, 3, dtype=D)])
    w = torch.ones(3, 50, dtype=D)
    w[2, 3:] = 0.0  # three valid points
    f = pca_frame(pts, weights=w)
    assert f.ok.tolist() == [True, False, False]
    for t in f:
        assert torch.isfinite(t.to(D)).all()
    torch.testing.assert_close(f.R[1:], torch.eye(3, dtype=D).expand(2, 3, 3))
    torch.testing.assert_close(f.scale[1:], torch.ones(2, dtype=D))
    torch.testing.assert_close(f.center[1], torch.ones(3, dtype=D))


def _project(K, R, t, x):
    x_cam = x @ R.transpose(-1, -2) + t[..., None, :]
    uv = x_cam @ K.transpose(-1, -2)
    return uv[..., :2] / uv[..., 2:]


def test_normalize_camera_projects_identically():
    B, V, N = 2, 3, 100
    g = torch.Generator().manual_seed(5)
    clouds = torch.stack([_skewed_cloud(N, seed=20 + b)[0] for b in range(B)])  # (B, N, 3)
    frame = pca_frame(clouds)
    R_cam = random_rotation(B * V, generator=g, dtype=D).view(B, V, 3, 3)
    centroid = clouds.mean(1)  # (B, 3): put the cloud 30 units in front of every camera
    t_cam = torch.tensor([0.0, 0.0, 30.0], dtype=D) - (R_cam @ centroid[:, None, :, None])[..., 0]
    K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]], dtype=D)
    R_n, t_n = normalize_camera(R_cam, t_cam, frame)
    x_norm = apply_similarity(clouds, frame)  # (B, N, 3)
    uv_old = _project(K, R_cam, t_cam, clouds[:, None])  # (B, V, N, 2)
    uv_new = _project(K, R_n, t_n, x_norm[:, None])
    torch.testing.assert_close(uv_new, uv_old, atol=1e-9, rtol=0)
    # the new camera coordinates are the old ones times scale
    x_cam_old = clouds[:, None] @ R_cam.transpose(-1, -2) + t_cam[..., None, :]
    x_cam_new = x_norm[:, None] @ R_n.transpose(-1, -2) + t_n[..., None, :]
    torch.testing.assert_close(x_cam_new, frame.scale[:, None, None, None] * x_cam_old)
    torch.testing.assert_close(torch.linalg.det(R_n), torch.ones(B, V, dtype=D))


def test_normalize_camera_shape_errors():
    f = PCAFrame(torch.eye(3), torch.zeros(3), torch.tensor(1.0), torch.tensor(True))
    with pytest.raises(ValueError, match="R_cam_src"):
        normalize_camera(torch.eye(2), torch.zeros(2), f)
    with pytest.raises(ValueError, match="t_cam_src"):
        normalize_camera(torch.eye(3), torch.zeros(4), f)
