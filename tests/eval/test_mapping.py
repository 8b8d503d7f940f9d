"""Convention mapping recovers a planted B from noisy predictions with wild outliers."""

from __future__ import annotations

import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from lightning_canon.eval.mapping import (
    apply_category_mappings,
    apply_mapping,
    convention_mapping,
    cube_rotations,
    fit_category_mappings,
    oracle_cube_mapping,
)
from lightning_canon.eval.metrics import symmetric_rotation_error_deg
from lightning_canon.geometry.rotations import (
    geodesic_deg,
    random_rotation,
    rotation_y,
)


def _noisy_predictions(
    B: torch.Tensor,
    n: int = 300,
    noise_deg: float = 5.0,
    outlier_frac: float = 0.2,
    symmetry: int = 1,
    seed: int = 0,
):
    """R_pred = R_gt @ S_k @ noise @ B^T, so R_gt ~ R_pred @ B up to the symmetry."""
    g = torch.Generator().manual_seed(seed)
    R_gt = random_rotation(n, generator=g, dtype=torch.float64)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=1)
    angle = torch.randn(n, 1, generator=g, dtype=torch.float64) * math.radians(noise_deg)
    noise = axis_angle_to_rotation_matrix(axis * angle)  # (n, 3, 3)
    if symmetry in (2, 4):
        k = torch.randint(0, symmetry, (n,), generator=g).double()
        S = rotation_y(k * 2 * math.pi / symmetry)
    elif symmetry == 0:
        S = rotation_y(torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi)
    else:
        S = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
    R_pred = R_gt @ S @ noise @ B.T
    n_out = int(outlier_frac * n)
    R_pred[:n_out] = random_rotation(n_out, generator=g, dtype=torch.float64)
    return R_pred, R_gt


def _planted_B(seed: int = 5) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return random_rotation(1, generator=g, dtype=torch.float64)[0]


def test_recovers_planted_mapping_asymmetric() -> None:
    B = _planted_B()
    R_pred, R_gt = _noisy_predictions(B)
    B_hat = convention_mapping(R_pred, R_gt)
    assert float(geodesic_deg(B_hat, B)) < 1.0
    # Non-robust chordal mean is still close with uniform outliers, but less accurate.
    B_plain = convention_mapping(R_pred, R_gt, robust=False)
    assert float(geodesic_deg(B_plain, B)) < 3.0
    err = symmetric_rotation_error_deg(R_gt, apply_mapping(R_pred, B_hat), 1)
    assert float(err[60:].median()) < 6.0


def test_exact_mapping_without_noise() -> None:
    B = _planted_B(1)
    R_pred, R_gt = _noisy_predictions(B, n=20, noise_deg=0.0, outlier_frac=0.0)
    for robust in (True, False):
        assert float(geodesic_deg(convention_mapping(R_pred, R_gt, robust=robust), B)) < 1e-6


@pytest.mark.parametrize("symmetry", [2, 4])
def test_recovers_planted_mapping_discrete_symmetry(symmetry: int) -> None:
    B = _planted_B(2)
    R_pred, R_gt = _noisy_predictions(B, symmetry=symmetry, seed=3)
    B_hat = convention_mapping(R_pred, R_gt, symmetry=symmetry)
    # B is defined up to B @ R_y(2 pi k / s).
    steps = torch.arange(symmetry, dtype=torch.float64) * 2 * math.pi / symmetry
    best = geodesic_deg(B_hat, B @ rotation_y(steps)).min()
    assert float(best) < 1.0
    err = symmetric_rotation_error_deg(R_gt, apply_mapping(R_pred, B_hat), symmetry)
    assert float(err[60:].median()) < 6.0


def test_recovers_up_axis_continuous_symmetry() -> None:
    B = _planted_B(4)
    R_pred, R_gt = _noisy_predictions(B, symmetry=0, seed=4)
    B_hat = convention_mapping(R_pred, R_gt, symmetry=0)
    up = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    angle = torch.rad2deg(torch.arccos((B_hat @ up).dot(B @ up).clamp(-1, 1)))
    assert float(angle) < 1.5
    assert float(geodesic_deg(B_hat, torch.eye(3, dtype=torch.float64))) <= 180.0
    err = symmetric_rotation_error_deg(R_gt, apply_mapping(R_pred, B_hat), 0)
    assert float(err[60:].median()) < 6.0


def test_cube_rotations_are_the_proper_group() -> None:
    C = cube_rotations()
    assert C.shape == (24, 3, 3)
    eye = torch.eye(3, dtype=torch.float64)
    assert torch.allclose(C @ C.transpose(-1, -2), eye.expand(24, 3, 3))
    assert torch.allclose(torch.det(C), torch.ones(24, dtype=torch.float64))
    assert torch.equal(C[0], eye)
    distinct = {tuple(m.flatten().tolist()) for m in C}
    assert len(distinct) == 24
    # Closed under composition.
    products = {tuple(m.flatten().tolist()) for m in (C[:, None] @ C[None]).reshape(-1, 3, 3)}
    assert products == distinct


@pytest.mark.parametrize(("symmetry", "index"), [(1, 7), (1, 19), (4, 13)])
def test_oracle_picks_planted_cube_rotation(symmetry: int, index: int) -> None:
    C = cube_rotations()
    R_pred, R_gt = _noisy_predictions(C[index], symmetry=symmetry, seed=index)
    oracle = oracle_cube_mapping(R_pred, R_gt, symmetry)
    if symmetry == 1:
        assert oracle.index == index
    else:  # equivalent up to the symmetry: C[index] @ R_y(k pi / 2)
        steps = torch.arange(4, dtype=torch.float64) * math.pi / 2
        assert float(geodesic_deg(oracle.B, C[index] @ rotation_y(steps)).min()) < 1e-6
    assert oracle.median_deg < 8.0 and oracle.acc30 > 0.75
    by_acc = oracle_cube_mapping(R_pred, R_gt, symmetry, criterion="acc30")
    assert torch.allclose(by_acc.B, oracle.B)


def test_per_category_fit_and_apply() -> None:
    B_car, B_bottle = _planted_B(7), _planted_B(8)
    Rp_car, Rg_car = _noisy_predictions(B_car, n=120, seed=9)
    Rp_bot, Rg_bot = _noisy_predictions(B_bottle, n=120, symmetry=0, seed=10)
    R_pred = torch.cat([Rp_car, Rp_bot])
    R_gt = torch.cat([Rg_car, Rg_bot])
    cats = ["car"] * 120 + ["bottle"] * 120
    symmetry = {"car": 1, "bottle": 0}
    maps = fit_category_mappings(R_pred, R_gt, cats, symmetry)
    assert set(maps) == {"car", "bottle"}
    assert float(geodesic_deg(maps["car"], B_car)) < 1.5
    mapped = apply_category_mappings(R_pred, cats, maps)
    sym = torch.tensor([symmetry[c] for c in cats])
    err = symmetric_rotation_error_deg(R_gt, mapped, sym)
    assert float(err[24:120].median()) < 6.0 and float(err[144:].median()) < 6.0
    with pytest.raises(KeyError, match="sofa"):
        apply_category_mappings(R_pred[:1], ["sofa"], maps)


def test_bad_input() -> None:
    eye = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    with pytest.raises(ValueError, match="R_gt"):
        convention_mapping(eye, eye[:3])
    with pytest.raises(ValueError, match="symmetry"):
        convention_mapping(eye, eye, symmetry=3)
    with pytest.raises(ValueError, match="R_pred"):
        convention_mapping(torch.eye(3), torch.eye(3))
