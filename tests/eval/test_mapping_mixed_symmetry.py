"""The convention mapping uses each sample's own symmetry class, in evaluate and in training.

REAL275 labels a mug symmetric about up (class 0) only where its handle is hidden, Omni6DPose
labels each object: one category can mix classes. Before the per-sample fit, both evaluate
and ``PnPValidation`` built ``{category: class}`` from the last sample of the category, so
the whole category was fitted as class 0 (yaw of B lost) or as class 1 (the arbitrary yaw of
the symmetric samples averaged into B). The two ``test_evaluate_fit_recovers_B_from_mixed_classes``
cases below fail on that code (verified: errors of tens of degrees).
"""

from __future__ import annotations

import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from lightning_canon.eval import evaluation as evaluate
from lightning_canon.eval.mapping import convention_mapping, fit_category_mappings
from lightning_canon.eval.protocol import PosePredictions, fit_mappings
from lightning_canon.geometry.rotations import (
    geodesic_deg,
    random_rotation,
    rotation_y,
)
from lightning_canon.training.callbacks import PnPValidation

E_Y = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)


def _planted_B(seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    B = random_rotation(1, generator=g, dtype=torch.float64)[0]
    # A yaw far from zero, so that an up-axis-only fit cannot be right by accident.
    return B @ rotation_y(torch.tensor(1.2, dtype=torch.float64))


def _mixed_category(
    B: torch.Tensor,
    n: int = 240,
    frac_sym: float = 0.5,
    yaw_deg: tuple[float, float] = (0.0, 360.0),
    noise_deg: float = 3.0,
    outlier_frac: float = 0.15,
    last: int = 0,
    seed: int = 0,
):
    """Samples with ``R_gt ~ R_pred @ B``; class-0 ones with an arbitrary yaw in their GT.

    For a class-0 sample (continuous symmetry about up) the dataset's yaw is meaningless:
    ``R_pred = R_gt @ R_y(theta_i) @ noise @ B^T``, theta_i uniform in ``yaw_deg``. Class-1
    samples have ``theta_i = 0``. Outliers are uniform random predictions. The classes are
    interleaved at random; the last sample is moved to class ``last``.
    """
    g = torch.Generator().manual_seed(seed)
    R_gt = random_rotation(n, generator=g, dtype=torch.float64)
    sym = (torch.rand(n, generator=g) >= frac_sym).long()  # 1 with prob 1 - frac_sym, else 0
    sym[-1] = last
    lo, hi = (math.radians(v) for v in yaw_deg)
    theta = lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)
    theta = torch.where(sym == 0, theta, torch.zeros_like(theta))
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=1)
    angle = torch.randn(n, 1, generator=g, dtype=torch.float64) * math.radians(noise_deg)
    R_pred = R_gt @ rotation_y(theta) @ axis_angle_to_rotation_matrix(axis * angle) @ B.T
    n_out = int(outlier_frac * n)
    out = torch.randperm(n - 1, generator=g)[:n_out]
    R_pred[out] = random_rotation(n_out, generator=g, dtype=torch.float64)
    return R_pred, R_gt, sym


def _mapping_set(parts: dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]) -> dict:
    """``collect_predictions``-like dict (what evaluate fits its mappings on)."""
    cats = [name for name, (Rp, _, _) in parts.items() for _ in range(Rp.shape[0])]
    R_pred = torch.cat([p[0] for p in parts.values()])
    return {
        "R_pred": R_pred,
        "R_gt": torch.cat([p[1] for p in parts.values()]),
        "symmetry": torch.cat([p[2] for p in parts.values()]),
        "ok": torch.ones(R_pred.shape[0], dtype=torch.bool),
        "category": cats,
    }


@pytest.mark.parametrize(
    ("last", "yaw_deg"),
    [
        (0, (0.0, 360.0)),  # old: the whole mug category fitted on up axes only
        (1, (15.0, 45.0)),  # old: the symmetric mugs' arbitrary yaw averaged into B
    ],
)
def test_evaluate_fit_recovers_B_from_mixed_classes(last: int, yaw_deg) -> None:
    B = _planted_B(3)
    mp = _mapping_set({"mug": _mixed_category(B, last=last, yaw_deg=yaw_deg, seed=4 + last)})
    assert set(mp["symmetry"].tolist()) == {0, 1} and int(mp["symmetry"][-1]) == last
    mappings = fit_mappings(PosePredictions.of(mp), 30.0)
    info = evaluate._mapping_info(mp, mappings, 30.0)
    assert float(geodesic_deg(mappings.per_category["mug"], B)) < 1.0
    counts = info["categories"]["mug"]["symmetry_counts"]
    assert sum(counts.values()) == 240 and set(counts) == {"0", "1"}


def test_mixed_fit_is_exact_without_noise_and_matches_its_cost() -> None:
    B = _planted_B(5)
    Rp, Rg, sym = _mixed_category(B, n=40, noise_deg=0.0, outlier_frac=0.0, seed=6)
    for robust in (True, False):
        assert float(geodesic_deg(convention_mapping(Rp, Rg, sym, robust=robust), B)) < 1e-6
    # With noise and no outliers, the non-robust fit is the minimiser of the per-sample
    # chordal cost: no small rotation of it does better.
    Rp, Rg, sym = _mixed_category(B, n=60, noise_deg=8.0, outlier_frac=0.0, seed=7)
    B_hat = convention_mapping(Rp, Rg, sym, robust=False)

    def cost(Bc: torch.Tensor) -> float:
        full = (Rp @ Bc - Rg).square().sum(dim=(1, 2))
        up = (Rp @ Bc @ E_Y - Rg @ E_Y).square().sum(dim=1)
        return float(torch.where(sym == 0, up, full).sum())

    g = torch.Generator().manual_seed(8)
    axes = torch.nn.functional.normalize(torch.randn(20, 3, generator=g, dtype=torch.float64))
    for axis in axes:
        assert cost(B_hat) <= cost(B_hat @ axis_angle_to_rotation_matrix(axis * 0.01)) + 1e-12


def test_mixed_discrete_classes_fix_the_symmetric_copy() -> None:
    # Mostly class 2 with every prediction on the other copy, a few class-1 samples: alone the
    # class-2 samples allow B or B @ R_y(pi); the class-1 samples decide, for B.
    B = _planted_B(9)
    g = torch.Generator().manual_seed(10)
    n = 120
    R_gt = random_rotation(n, generator=g, dtype=torch.float64)
    sym = torch.where(torch.arange(n) % 10 == 0, 1, 2)
    flip = (sym == 2).double() * math.pi
    R_pred = R_gt @ rotation_y(flip) @ B.T
    for robust in (True, False):
        assert float(geodesic_deg(convention_mapping(R_pred, R_gt, sym, robust=robust), B)) < 1e-6


def test_uniform_class_tensor_is_the_single_class_fit_bit_for_bit() -> None:
    # A category whose samples share one class (every synthetic-world category) is fitted
    # exactly as before, so reports on such data do not change.
    B = _planted_B(11)
    for s in (0, 1, 2, 4):
        Rp, Rg, _ = _mixed_category(B, n=80, frac_sym=0.0, seed=12 + s)
        cls = torch.full((80,), s, dtype=torch.long)
        assert torch.equal(convention_mapping(Rp, Rg, cls), convention_mapping(Rp, Rg, s))
    cats = ["a"] * 40 + ["b"] * 40
    table = {"a": 1, "b": 0}
    per_sample = torch.tensor([table[c] for c in cats])
    by_table = fit_category_mappings(Rp, Rg, cats, table)
    by_sample = fit_category_mappings(Rp, Rg, cats, per_sample)
    assert by_table.keys() == by_sample.keys()
    assert all(torch.equal(by_table[c], by_sample[c]) for c in by_table)


def test_fit_category_mappings_ok_mask_and_bad_input() -> None:
    B = _planted_B(13)
    Rp, Rg, sym = _mixed_category(B, n=60, seed=14)
    cats = ["mug"] * 50 + ["cup"] * 10
    ok = torch.ones(60, dtype=torch.bool)
    ok[50:] = False
    maps = fit_category_mappings(Rp, Rg, cats, sym, ok=ok)
    assert set(maps) == {"mug"}
    assert torch.equal(maps["mug"], convention_mapping(Rp[:50], Rg[:50], sym[:50]))
    with pytest.raises(ValueError, match="symmetry"):
        fit_category_mappings(Rp, Rg, cats, sym[:5])
    with pytest.raises(ValueError, match="ok"):
        fit_category_mappings(Rp, Rg, cats, sym, ok=ok[:5])
    with pytest.raises(ValueError, match="symmetry"):
        convention_mapping(Rp, Rg, torch.full((60,), 3))
    with pytest.raises(ValueError, match="symmetry"):
        convention_mapping(Rp, Rg, sym.double())


def test_evaluate_and_pnp_validation_fit_the_same_mappings() -> None:
    B_mug, B_car = _planted_B(15), _planted_B(16)
    parts = {
        "mug": _mixed_category(B_mug, n=120, last=0, seed=17),
        "car": _mixed_category(B_car, n=80, frac_sym=0.0, seed=18),
    }
    mp = _mapping_set(parts)
    mp["ok"][::7] = False  # failed PnP, left out of both fits
    mappings = fit_mappings(PosePredictions.of(mp), 30.0).per_category

    cb = PnPValidation(inlier_deg=30.0)
    for idx in (0, 1):  # 0 = mapping loader, 1 = evaluation loader (same poses)
        for start in range(0, 200, 50):  # in batches, as validation_step returns them
            sl = slice(start, start + 50)
            cb._collect(
                {
                    "R_pred": mp["R_pred"][sl],
                    "R_gt": mp["R_gt"][sl],
                    "ok": mp["ok"][sl],
                    "symmetry": mp["symmetry"][sl],
                    "category": mp["category"][sl],
                },
                idx,
            )
    metrics = cb.compute()
    assert cb.last_mappings.keys() == mappings.keys() == {"mug", "car"}
    for name in mappings:
        assert torch.allclose(cb.last_mappings[name], mappings[name], atol=1e-12)
    assert float(geodesic_deg(mappings["mug"], B_mug)) < 1.0
    assert float(geodesic_deg(mappings["car"], B_car)) < 1.0
    assert metrics["val/mapping_acc30"] == pytest.approx((6 / 7) * 0.85, abs=0.05)
