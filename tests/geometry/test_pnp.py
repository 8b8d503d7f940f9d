"""PnP: known poses in float64, projected, recovered; failure modes return ok=False."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lightning_canon.geometry.pnp import (
    PnPResult,
    feature_grid_intrinsics,
    grid_pixel_centers,
    solve_pnp,
    solve_pnp_batch,
)
from lightning_canon.geometry.rotations import geodesic_deg, random_rotation

K_IMG = torch.tensor(
    [[70.0, 0.0, 31.0], [0.0, 75.0, 33.0], [0.0, 0.0, 1.0]], dtype=torch.float64
)  # a 64 x 64 grid


def _project(K: torch.Tensor, R: torch.Tensor, t: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    x_cam = X @ R.T + t  # (N, 3)
    uvw = x_cam @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def _scene(seed: int, n: int = 200):
    g = torch.Generator().manual_seed(seed)
    R = random_rotation(1, generator=g, dtype=torch.float64)[0]
    t = torch.cat(
        [
            (torch.rand(2, generator=g, dtype=torch.float64) - 0.5) * 0.4,
            2.5 + torch.rand(1, generator=g, dtype=torch.float64),
        ]
    )
    X = torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5  # unit box around the origin
    return g, R, t, X


@pytest.mark.parametrize("backend", ["poselib", "opencv"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_pose_with_noise_and_outliers(backend: str, seed: int) -> None:
    g, R, t, X = _scene(seed)
    uv = _project(K_IMG, R, t, X)
    uv = uv + 0.5 * torch.randn(uv.shape, generator=g, dtype=torch.float64)
    n_out = int(0.3 * len(uv))
    uv[:n_out] = torch.rand(n_out, 2, generator=g, dtype=torch.float64) * 64.0

    res = solve_pnp(uv, X, K_IMG, backend=backend)

    assert isinstance(res, PnPResult) and res.ok
    assert res.R.dtype == torch.float64 and res.R.shape == (3, 3) and res.t.shape == (3,)
    assert float(geodesic_deg(res.R, R)) < 1.0
    assert float((res.t - t).norm()) < 0.05 * float(t.norm())
    # Outliers drawn uniformly can land near their true projection; clean points must be in.
    assert bool(res.inliers[n_out:].float().mean() > 0.95)
    assert res.inliers[:n_out].float().mean() < 0.3
    assert 0.6 < res.inlier_ratio < 0.85


def test_pixel_centre_convention_exact() -> None:
    """Exact continuous projections -> exact pose (a half-pixel shift would cost degrees)."""
    _, R, t, X = _scene(3, n=100)
    uv = _project(K_IMG, R, t, X)
    res = solve_pnp(uv, X, K_IMG)
    assert res.ok
    assert float(geodesic_deg(res.R, R)) < 1e-6
    assert float((res.t - t).norm()) < 1e-8
    assert res.reproj_error < 1e-6

    shifted = solve_pnp(uv - 0.5, X, K_IMG)  # integer-index coordinates with a +0.5 K
    assert float(geodesic_deg(shifted.R, R)) > 1e-3


def test_feature_grid_points_and_intrinsics_round_trip() -> None:
    """Feature pixel centres with f/s, c/s recover the pose that generated the image grid."""
    K_img = torch.tensor([[280.0, 0.0, 128.0], [0.0, 280.0, 128.0], [0.0, 0.0, 1.0]]).double()
    K_feat = feature_grid_intrinsics(K_img, (256, 256), (64, 64))
    assert torch.allclose(K_feat, torch.tensor([[70.0, 0, 32], [0, 70, 32], [0, 0, 1]]).double())
    centres = grid_pixel_centers(64, 64).reshape(-1, 2)  # (4096, 2)
    _, R, t, _ = _scene(4)
    # Back-project each feature centre to depth 3 in the camera, then into the object frame.
    ray = torch.cat([centres, torch.ones(len(centres), 1, dtype=torch.float64)], dim=1)
    x_cam = (ray @ torch.linalg.inv(K_feat).T) * 3.0
    X = (x_cam - t) @ R  # R^T (x_cam - t), row-wise
    # The same points seen in the full image sit at (j + 0.5) * 4.
    uv_img = _project(K_img, R, t, X)
    assert torch.allclose(uv_img, centres * 4.0, atol=1e-9)
    sub = slice(0, None, 37)
    res = solve_pnp(centres[sub], X[sub], K_feat)
    assert res.ok and float(geodesic_deg(res.R, R)) < 1e-6


def test_feature_grid_intrinsics_numpy_and_batched() -> None:
    K = np.array([[100.0, 0.0, 60.0], [0.0, 90.0, 40.0], [0.0, 0.0, 1.0]])
    out = feature_grid_intrinsics(K, (80, 120), (20, 30))
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, [[25.0, 0, 15], [0, 22.5, 10], [0, 0, 1]])
    batched = feature_grid_intrinsics(torch.from_numpy(np.stack([K, K])), (80, 120), (20, 30))
    assert batched.shape == (2, 3, 3)
    with pytest.raises(ValueError, match="K"):
        feature_grid_intrinsics(torch.eye(4), (8, 8), (4, 4))


def test_grid_pixel_centers() -> None:
    c = grid_pixel_centers(3, 5)
    assert c.shape == (3, 5, 2)
    assert c[0, 0].tolist() == [0.5, 0.5] and c[2, 4].tolist() == [4.5, 2.5]


@pytest.mark.parametrize(
    "case", ["too_few", "one_point", "collinear", "nan2d", "inf3d", "empty", "three_distinct"]
)
def test_degenerate_inputs_fail_cleanly(case: str) -> None:
    _, R, t, X = _scene(5, n=50)
    uv = _project(K_IMG, R, t, X)
    if case == "too_few":
        uv, X = uv[:5], X[:5]
    elif case == "one_point":  # every pixel predicts the same vertex
        X = X[:1].expand(50, 3).clone()
    elif case == "collinear":
        X = torch.linspace(0, 1, 50, dtype=torch.float64)[:, None] * torch.tensor([1.0, 2, 3])
        X = X.double()
        uv = _project(K_IMG, R, t, X)
    elif case == "nan2d":
        uv[7, 1] = float("nan")
    elif case == "inf3d":
        X[3, 0] = float("inf")
    elif case == "empty":
        uv, X = uv[:0], X[:0]
    elif case == "three_distinct":
        X = X[torch.arange(50) % 3]
        uv = _project(K_IMG, R, t, X)
    res = solve_pnp(uv, X, K_IMG)
    assert not res.ok
    assert torch.equal(res.R, torch.eye(3, dtype=torch.float64))
    assert torch.equal(res.t, torch.zeros(3, dtype=torch.float64))
    assert res.inliers.shape == (len(uv),) and not bool(res.inliers.any())


def test_pure_noise_fails_or_has_few_inliers() -> None:
    g = torch.Generator().manual_seed(6)
    uv = torch.rand(100, 2, generator=g, dtype=torch.float64) * 64
    X = torch.rand(100, 3, generator=g, dtype=torch.float64) - 0.5
    res = solve_pnp(uv, X, K_IMG)
    assert (not res.ok) or res.inlier_ratio < 0.5


def test_accepts_numpy_and_float32() -> None:
    _, R, t, X = _scene(7, n=60)
    uv = _project(K_IMG, R, t, X)
    res = solve_pnp(uv.float().numpy(), X.float().numpy(), K_IMG.numpy())
    assert res.ok and float(geodesic_deg(res.R, R)) < 0.1


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match="points2d"):
        solve_pnp(torch.zeros(10, 3), torch.zeros(10, 3), K_IMG)
    with pytest.raises(ValueError, match="points3d"):
        solve_pnp(torch.zeros(10, 2), torch.zeros(10, 2), K_IMG)
    with pytest.raises(ValueError, match="same N"):
        solve_pnp(torch.zeros(10, 2), torch.zeros(9, 3), K_IMG)
    with pytest.raises(ValueError, match="K"):
        solve_pnp(torch.zeros(10, 2), torch.zeros(10, 3), torch.eye(4))


def test_batch_padded_and_list() -> None:
    scenes = [_scene(10 + b, n=40) for b in range(3)]
    p2d = torch.stack([_project(K_IMG, R, t, X) for _, R, t, X in scenes])  # (3, 40, 2)
    p3d = torch.stack([X for _, _, _, X in scenes])  # (3, 40, 3)
    valid = torch.ones(3, 40, dtype=torch.bool)
    valid[1, 30:] = False
    p2d[1, 30:] = float("nan")  # padding garbage must be ignored
    valid[2, 3:] = False  # too few valid points

    out = solve_pnp_batch(p2d, p3d, K_IMG, valid=valid)
    assert out.R.shape == (3, 3, 3) and out.t.shape == (3, 3) and out.ok.tolist() == [1, 1, 0]
    assert out.inliers.shape == (3, 40) and not bool(out.inliers[1, 30:].any())
    for b in range(2):
        assert float(geodesic_deg(out.R[b], scenes[b][1])) < 1e-6
    assert torch.equal(out.R[2], torch.eye(3, dtype=torch.float64))
    assert out.num_inliers[1] == 30

    listed = solve_pnp_batch(
        [p2d[0], p2d[1, :30]], [p3d[0], p3d[1, :30]], torch.stack([K_IMG, K_IMG])
    )
    assert listed.ok.tolist() == [1, 1] and listed.inliers.shape == (2, 40)
    assert torch.allclose(listed.R, out.R[:2])


def test_falls_back_to_opencv_without_poselib(monkeypatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "poselib", None)  # makes `import poselib` raise
    _, R, t, X = _scene(8, n=60)
    res = solve_pnp(_project(K_IMG, R, t, X), X, K_IMG)
    assert res.ok and float(geodesic_deg(res.R, R)) < 1e-4
    with pytest.raises(ValueError, match="backend"):
        solve_pnp(torch.zeros(10, 2), torch.zeros(10, 3), K_IMG, backend="epnp")
