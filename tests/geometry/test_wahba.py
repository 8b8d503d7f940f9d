"""Tests for weighted Wahba and batched RANSAC Wahba (known answers in float64)."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from benchmarks.bench_wahba import ransac_wahba_loop
from lightning_canon import kernels
from lightning_canon.geometry.rotations import geodesic_deg, random_rotation
from lightning_canon.geometry.wahba import (
    _prepare_directions,
    _rotation_closed_form,
    _rotation_from_cross_covariance,
    _sample_by_weight,
    _uniform_draws,
    kabsch,
    ransac_wahba,
    weighted_wahba,
)


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm(dim=-1, keepdim=True)


def _problem(
    groups: int,
    points: int,
    outlier_ratio: float = 0.0,
    noise_deg: float = 0.0,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
):
    """Unit src, dst = R src (+ noise), a fraction replaced by random unit vectors."""
    g = torch.Generator().manual_seed(seed)
    R = random_rotation(groups, generator=g, dtype=dtype)
    src = _unit(torch.randn(groups, points, 3, generator=g, dtype=dtype))
    dst = src @ R.transpose(1, 2)
    noise = torch.randn(groups, points, 3, generator=g, dtype=dtype)
    dst = _unit(dst + noise * math.radians(noise_deg) / math.sqrt(2.0))
    outlier = torch.rand(groups, points, generator=g, dtype=dtype) < outlier_ratio
    rnd = _unit(torch.randn(groups, points, 3, generator=g, dtype=dtype))
    dst = torch.where(outlier[..., None], rnd, dst)
    weights = 0.1 + torch.rand(groups, points, generator=g, dtype=dtype)
    return src, dst, weights, R


# ------------------------------------------------------------------------------ weighted_wahba


def test_weighted_wahba_matches_scipy_align_vectors():
    src, dst, w, _ = _problem(5, 30, outlier_ratio=0.3, noise_deg=10.0, seed=1)
    res = weighted_wahba(src, dst, w)
    assert res.ok.all()
    for g in range(5):
        # scipy: align_vectors(a, b, weights) minimises sum w |a_i - C b_i|^2, so a=dst, b=src.
        C, _ = Rotation.align_vectors(dst[g].numpy(), src[g].numpy(), weights=w[g].numpy())
        expected = torch.from_numpy(C.as_matrix())
        torch.testing.assert_close(res.R[g], expected, atol=1e-10, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_weighted_wahba_exact_recovery(dtype):
    src, dst, w, R = _problem(8, 50, seed=2, dtype=dtype)
    scale = 3.0  # points need not be unit: a common scale does not change R
    res = weighted_wahba(scale * src, scale * dst, w)
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    assert res.ok.all()
    assert res.R.dtype == dtype
    torch.testing.assert_close(res.R, R, atol=tol, rtol=0)
    torch.testing.assert_close(
        torch.linalg.det(res.R), torch.ones(8, dtype=dtype), atol=tol, rtol=0
    )


def test_weighted_wahba_reflection_is_fixed_to_a_rotation():
    # dst is a mirror image of src: the unconstrained orthogonal fit is a reflection.
    src, _, w, _ = _problem(4, 40, seed=3)
    dst = src * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)
    res = weighted_wahba(src, dst, w)
    torch.testing.assert_close(
        torch.linalg.det(res.R), torch.ones(4, dtype=torch.float64), atol=1e-10, rtol=0
    )
    for g in range(4):
        C, _ = Rotation.align_vectors(dst[g].numpy(), src[g].numpy(), weights=w[g].numpy())
        torch.testing.assert_close(res.R[g], torch.from_numpy(C.as_matrix()), atol=1e-8, rtol=0)


def test_weighted_wahba_two_directions_suffice():
    R = random_rotation(1, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    src = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], dtype=torch.float64)
    res = weighted_wahba(src, src @ R.transpose(1, 2), torch.ones(1, 2, dtype=torch.float64))
    assert res.ok.all()
    torch.testing.assert_close(res.R, R, atol=1e-12, rtol=0)


def test_weighted_wahba_degenerate_inputs_give_identity_and_not_ok():
    d = torch.float64
    G, N = 6, 10
    src, dst, w, _ = _problem(G, N, seed=5)
    w = w.clone()
    src, dst = src.clone(), dst.clone()
    w[0] = 0.0  # all-zero weights
    src[1, 3, 0] = math.nan  # non-finite used point
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=d)
    src[2] = axis * torch.linspace(-1.0, 2.0, N, dtype=d)[:, None]  # collinear
    src[3] = axis  # all identical
    dst[3] = torch.tensor([1.0, 0.0, 0.0], dtype=d)
    w[4, 2] = -1.0  # negative weight
    dst[5, 1] = math.inf
    eye = torch.eye(3, dtype=d).expand(G, 3, 3)
    res = weighted_wahba(src, dst, w)
    assert not res.ok.any()
    assert torch.isfinite(res.R).all()
    torch.testing.assert_close(res.R, eye)


def test_weighted_wahba_overflow_gives_identity_not_an_error():
    src = torch.full((1, 5, 3), 1e30)
    res = weighted_wahba(src, src, torch.ones(1, 5))  # B overflows float32 to inf
    assert not res.ok.any()
    torch.testing.assert_close(res.R[0], torch.eye(3))


def test_weighted_wahba_zero_weight_points_are_ignored_even_if_nan():
    src, dst, w, R = _problem(3, 20, seed=6)
    pad = torch.full((3, 7, 3), math.nan, dtype=torch.float64)
    res = weighted_wahba(
        torch.cat([src, pad], 1),
        torch.cat([dst, pad], 1),
        torch.cat([w, torch.zeros(3, 7, dtype=torch.float64)], 1),
    )
    assert res.ok.all()
    torch.testing.assert_close(res.R, R, atol=1e-10, rtol=0)


def test_weighted_wahba_shape_errors():
    x = torch.zeros(2, 5, 3)
    with pytest.raises(ValueError, match="src"):
        weighted_wahba(torch.zeros(5, 3), x, torch.ones(2, 5))
    with pytest.raises(ValueError, match="dst"):
        weighted_wahba(x, torch.zeros(2, 4, 3), torch.ones(2, 5))
    with pytest.raises(ValueError, match="weights"):
        weighted_wahba(x, x, torch.ones(2, 4))


# -------------------------------------------------------------------------------- ransac_wahba


# ------------------------------------------------------------------- closed form (hypotheses)


def _cross_covariances(count: int, points: int, outlier_ratio: float, seed: int):
    """RANSAC-hypothesis-like B = sum_i dst_i src_i^T of a few unit pairs."""
    src, dst, _, _ = _problem(count, points, outlier_ratio=outlier_ratio, noise_deg=5.0, seed=seed)
    return dst.transpose(1, 2) @ src  # (count, 3, 3)


@pytest.mark.parametrize(("points", "outlier_ratio"), [(4, 0.0), (4, 0.5), (4, 1.0), (50, 0.3)])
def test_closed_form_matches_scipy_on_hypothesis_sized_problems(points, outlier_ratio):
    src, dst, _, _ = _problem(40, points, outlier_ratio=outlier_ratio, noise_deg=5.0, seed=7)
    B = dst.transpose(1, 2) @ src
    res = _rotation_closed_form(B, torch.ones(40, dtype=torch.bool))
    assert res.ok.all()
    for g in range(40):
        C, _ = Rotation.align_vectors(dst[g].numpy(), src[g].numpy())
        torch.testing.assert_close(res.R[g], torch.from_numpy(C.as_matrix()), atol=1e-9, rtol=0)


def test_closed_form_agrees_with_the_svd_solution_over_scales_and_signs():
    g = torch.Generator().manual_seed(3)
    # General matrices (half with det < 0) over 40 orders of magnitude, in float32 as in RANSAC.
    B = torch.randn(4000, 3, 3, generator=g) * torch.logspace(-20, 20, 4000)[:, None, None]
    B = torch.cat([B, _cross_covariances(500, 4, 0.5, seed=4).float()])
    valid = torch.ones(B.shape[0], dtype=torch.bool)
    svd, closed = _rotation_from_cross_covariance(B, valid), _rotation_closed_form(B, valid)
    assert torch.equal(svd.ok, closed.ok) and closed.ok.float().mean() > 0.99
    torch.testing.assert_close(closed.R, svd.R, atol=2e-5, rtol=0)
    R = closed.R[closed.ok].double()
    torch.testing.assert_close(R.transpose(1, 2) @ R, torch.eye(3, dtype=R.dtype).expand_as(R))
    assert (torch.linalg.det(R) > 0).all()


def test_closed_form_rejects_what_the_svd_rejects():
    d = torch.float64
    e = torch.eye(3, dtype=d)
    B = torch.stack([
        4.0 * torch.outer(e[0], e[1]),  # rank 1 (collinear points)
        torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=d)),  # s2 + d s3 = 0: not unique
        torch.zeros(3, 3, dtype=d),
        torch.full((3, 3), math.nan, dtype=d),
        torch.full((3, 3), math.inf, dtype=d),
        torch.diag(torch.tensor([1.0, 1.0, 0.0], dtype=d)),  # rank 2: unique
        torch.diag(torch.tensor([2.0, 1.0, -0.5], dtype=d)),  # det < 0: unique
        e,
    ])  # fmt: skip
    valid = torch.ones(B.shape[0], dtype=torch.bool)
    valid_too = valid.clone()
    valid_too[-1] = False  # an invalid group stays invalid
    svd, closed = _rotation_from_cross_covariance(B, valid_too), _rotation_closed_form(B, valid_too)
    assert closed.ok.tolist() == [False, False, False, False, False, True, True, False]
    assert torch.equal(closed.ok, svd.ok)
    torch.testing.assert_close(closed.R, svd.R, atol=1e-12, rtol=0)


def test_sampling_is_by_weight_without_replacement():
    w = torch.tensor([[1.0, 0.0, 2.0, 3.0, 0.0]], dtype=torch.float64)
    idx = _sample_by_weight(w, 40000, 2, torch.Generator().manual_seed(0))[0]  # (I, 2)
    assert (idx[:, 0] != idx[:, 1]).all()
    assert not ((idx == 1) | (idx == 4)).any()
    W = w.sum()
    for i, j in ((0, 2), (0, 3), (2, 3)):
        wi, wj = w[0, i], w[0, j]
        exact = wi / W * wj / (W - wi) + wj / W * wi / (W - wj)
        freq = ((idx == i).any(-1) & (idx == j).any(-1)).double().mean()
        assert abs(freq - exact) < 0.01, (i, j, freq, exact)


def test_ransac_recovers_planted_rotation_with_half_outliers():
    src, dst, w, R = _problem(16, 4000, outlier_ratio=0.5, noise_deg=1.0, seed=7)
    res = ransac_wahba(src, dst, w, generator=torch.Generator().manual_seed(0))
    err = geodesic_deg(res.R, R)
    assert res.ok.all()
    # docs/design.md section 7: with local refinement <= 0.3 deg (measured here: max 0.22, median
    # 0.15; the remaining error is the pull of the ~5% of random outliers inside the 25 deg cone).
    assert err.max() < 0.3, err
    assert ((res.inlier_ratio > 0.45) & (res.inlier_ratio < 0.6)).all()
    assert torch.isfinite(res.mean_cosine).all()


def test_ransac_refinement_improves_on_single_refit_and_converges():
    src, dst, w, R = _problem(16, 4000, outlier_ratio=0.5, noise_deg=1.0, seed=8)
    err, converged = {}, {}
    for steps in (0, 10):
        gen = torch.Generator().manual_seed(1)
        res = ransac_wahba(src, dst, w, refine_steps=steps, generator=gen)
        err[steps], converged[steps] = geodesic_deg(res.R, R), res.converged
    # single refit median 0.75 deg (docs/design.md section 7: 0.4-1.3), refined max 0.19 deg
    assert err[0].median() > 0.4
    assert err[10].max() < 0.3
    assert converged[10].all()


def test_ransac_batched_matches_loop_reference():
    src, dst, w, _ = _problem(3, 300, outlier_ratio=0.4, noise_deg=2.0, seed=9)
    w[1, 150:] = 0.0  # padding in one group
    kwargs = dict(iterations=15, refine_steps=2)
    a = ransac_wahba(src, dst, w, generator=torch.Generator().manual_seed(5), **kwargs)
    b = ransac_wahba_loop(src, dst, w, generator=torch.Generator().manual_seed(5), **kwargs)
    torch.testing.assert_close(a.R, b.R, atol=1e-10, rtol=0)
    assert torch.equal(a.inliers, b.inliers)
    assert torch.equal(a.ok, b.ok)
    assert torch.equal(a.converged, b.converged)
    torch.testing.assert_close(a.inlier_ratio, b.inlier_ratio)
    torch.testing.assert_close(a.mean_cosine, b.mean_cosine)


def test_ransac_padded_points_are_ignored():
    src, dst, w, R = _problem(4, 400, outlier_ratio=0.3, noise_deg=1.0, seed=10)
    pad = torch.full((4, 100, 3), math.nan, dtype=torch.float64)
    padded = ransac_wahba(
        torch.cat([src, pad], 1),
        torch.cat([dst, pad], 1),
        torch.cat([w, torch.zeros(4, 100, dtype=torch.float64)], 1),
        generator=torch.Generator().manual_seed(2),
    )
    plain = ransac_wahba(src, dst, w, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(padded.R, plain.R, atol=1e-12, rtol=0)
    torch.testing.assert_close(padded.inlier_ratio, plain.inlier_ratio)
    assert not padded.inliers[:, 400:].any()


def test_ransac_degenerate_groups_fall_back_without_nan():
    src, dst, w, R = _problem(4, 50, outlier_ratio=0.2, seed=11)
    w = w.clone()
    w[0] = 0.0  # nothing at all
    w[1, 3:] = 0.0  # three points only: global solution, but not ok
    src = src.clone()
    src[2, 0, 1] = math.nan  # invalid input
    res = ransac_wahba(src, dst, w, generator=torch.Generator().manual_seed(3))
    assert res.ok.tolist() == [False, False, False, True]
    assert torch.isfinite(res.R).all() and torch.isfinite(res.inlier_ratio).all()
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(res.R[0], eye)
    torch.testing.assert_close(res.R[2], eye)
    torch.testing.assert_close(res.R[1], weighted_wahba(src[1:2], dst[1:2], w[1:2]).R[0])
    assert geodesic_deg(res.R[3:], R[3:]).max() < 1e-6


def test_ransac_float32_and_reproducible():
    src, dst, w, R = _problem(
        4, 500, outlier_ratio=0.5, noise_deg=1.0, seed=12, dtype=torch.float32
    )
    a = ransac_wahba(src, dst, w, generator=torch.Generator().manual_seed(4))
    b = ransac_wahba(src, dst, w, generator=torch.Generator().manual_seed(4))
    assert a.R.dtype == torch.float32
    assert torch.equal(a.R, b.R)
    assert geodesic_deg(a.R.double(), R.double()).max() < 1.0


def test_ransac_argument_errors():
    src, dst, w, _ = _problem(1, 10)
    with pytest.raises(ValueError, match="sample_size"):
        ransac_wahba(src, dst, w, sample_size=1)
    with pytest.raises(ValueError, match="inlier_deg"):
        ransac_wahba(src, dst, w, inlier_deg=0.0)
    with pytest.raises(ValueError, match="weights"):
        ransac_wahba(src, dst, w[:, :5])


def test_kabsch_recovers_a_rigid_motion_and_ignores_zero_weights():
    g = torch.Generator().manual_seed(11)
    R = random_rotation(4, generator=g, dtype=torch.float64)
    t = torch.randn(4, 3, generator=g, dtype=torch.float64)
    src = torch.randn(4, 20, 3, generator=g, dtype=torch.float64)
    dst = src @ R.transpose(1, 2) + t[:, None]
    w = torch.ones(4, 20, dtype=torch.float64)
    w[:, 15:] = 0.0
    dst[:, 15:] = float("nan")  # padding may hold anything where the weight is 0
    fit = kabsch(src, dst, w)
    assert fit.ok.all()
    torch.testing.assert_close(fit.R, R, atol=1e-12, rtol=0)
    torch.testing.assert_close(fit.t, t, atol=1e-12, rtol=0)
    line = torch.linspace(0, 1, 5, dtype=torch.float64)[None, :, None] * torch.ones(1, 1, 3)
    assert not kabsch(line, line.double() + 1).ok.any()  # collinear: rotation not unique


@pytest.mark.skipif(kernels.load() is None, reason="no C compiler: the kernels are not built")
def test_ransac_compiled_on_the_cpu_equals_the_batched_torch_operations(monkeypatch):
    src, dst, w, R = _problem(
        6, 700, outlier_ratio=0.5, noise_deg=2.0, seed=13, dtype=torch.float32
    )
    w = w.clone()
    w[0] = 0.0  # nothing at all
    w[1, 3:] = 0.0  # three points: fewer than 4 per sample (not ok), more than 2 (ok)
    w[2, 350:] = 0.0  # padding
    src = src.clone()
    src[3, 0, 1] = math.nan  # invalid input
    for kwargs in ({}, {"iterations": 7, "sample_size": 2, "refine_steps": 0}):
        fast = ransac_wahba(src, dst, w, generator=torch.Generator().manual_seed(6), **kwargs)
        with monkeypatch.context() as patch:
            patch.setattr(kernels, "available", lambda tensor: False)
            slow = ransac_wahba(src, dst, w, generator=torch.Generator().manual_seed(6), **kwargs)
        torch.testing.assert_close(fast.R, slow.R, atol=2e-5, rtol=0)
        for name in ("ok", "converged", "inliers"):
            assert torch.equal(getattr(fast, name), getattr(slow, name)), name
        torch.testing.assert_close(fast.inlier_ratio, slow.inlier_ratio, atol=1e-5, rtol=0)
        torch.testing.assert_close(fast.mean_cosine, slow.mean_cosine, atol=1e-5, rtol=0)
    assert fast.ok.tolist() == [False, True, True, False, True, True]  # 3 points, 2 per sample
    assert geodesic_deg(fast.R[4:].double(), R[4:].double()).max() < 1.0


@pytest.mark.skipif(kernels.load() is None, reason="no C compiler: the kernels are not built")
def test_compiled_direction_pairs_and_draws_equal_the_torch_ones():
    src, dst, w, _ = _problem(5, 300, outlier_ratio=0.3, seed=14, dtype=torch.float32)
    src, dst, w = src.clone() * 3.0, dst.clone(), w.clone()
    src[0, 5] = 0.0  # a zero direction: dropped
    w[0, 6] = 0.0
    src[1, 7, 2] = math.inf  # invalid group
    w[2, 9] = -1.0  # invalid group
    dst[3, 11, 0] = math.nan  # an unused point may hold anything
    w[3, 11] = 0.0
    pairs, kept, valid = kernels.direction_pairs(src, dst, w)
    ref_pairs, ref_kept, ref_valid = _prepare_directions(src, dst, w)
    assert torch.equal(valid, ref_valid) and valid.tolist() == [True, False, False, True, True]
    assert torch.equal(kept, ref_kept)
    torch.testing.assert_close(pairs, ref_pairs, atol=1e-6, rtol=0)
    generator = torch.Generator().manual_seed(7)
    u = _uniform_draws(kept, 50, 4, generator)
    ref = _sample_by_weight(kept, 50, 4, torch.Generator().manual_seed(7))
    assert torch.equal(kernels.sample_by_weight(kept, u), ref)
