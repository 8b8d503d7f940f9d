"""Losses on hand-made cases."""

from __future__ import annotations

import math

import pytest
import torch

from lightning_canon.losses import (
    boundary_band,
    correspondence_loss,
    mask_loss,
    mask_weights,
    softmax_summary,
)


def _one_hot_logits(target: torch.Tensor, M: int, high: float = 1.0, low: float = -1.0):
    logits = torch.full((target.shape[0], M, *target.shape[1:]), low)
    logits.scatter_(1, target[:, None], high)
    return logits


def test_perfect_logits_give_near_zero_ce():
    torch.manual_seed(0)
    M, B, h, w = 50, 2, 6, 5
    target = torch.randint(0, M, (B, h, w))
    mask = torch.rand(B, h, w) > 0.3
    out = correspondence_loss(_one_hot_logits(target, M), target, mask, tau=0.02)
    assert out["corr_ce"] < 1e-6
    assert out["label_acc"] == 1.0
    assert torch.equal(out["loss"], out["corr_ce"])


def test_uniform_logits_give_log_m_and_mask_is_respected():
    M, B, h, w = 40, 3, 4, 4
    target = torch.randint(0, M, (B, h, w))
    mask = torch.zeros(B, h, w, dtype=torch.bool)
    mask[0, :2] = True
    mask[2, 0, 0] = True  # image 1 has no supervised pixel: left out of the mean
    # Wrong everywhere outside the mask: must not matter.
    logits = torch.zeros(B, M, h, w)
    logits[:, 0][~mask] = 100.0
    out = correspondence_loss(logits, target, mask, tau=0.1)
    assert math.isclose(float(out["corr_ce"]), math.log(M), rel_tol=1e-5)


def test_ce_is_averaged_per_image_then_over_images():
    M = 4
    target = torch.zeros(2, 1, 4, dtype=torch.long)
    logits = torch.zeros(2, M, 1, 4)
    logits[0, 0] = 10.0  # image 0 perfect (CE ~ 0) on its 1 pixel
    mask = torch.tensor([[[True, False, False, False]], [[True, True, True, True]]])
    out = correspondence_loss(logits, target, mask, tau=1.0)
    ce0 = -torch.log_softmax(torch.tensor([10.0, 0, 0, 0]), 0)[0]
    expected = (ce0 + math.log(M)) / 2  # not weighted by pixel count
    assert math.isclose(float(out["corr_ce"]), float(expected), rel_tol=1e-5)


def test_ce_gradient_reaches_logits():
    target = torch.randint(0, 5, (1, 3, 3))
    logits = torch.randn(1, 5, 3, 3, requires_grad=True)
    correspondence_loss(logits, target, torch.ones(1, 3, 3, dtype=torch.bool), 0.2)[
        "loss"
    ].backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0


def test_boundary_band_width_and_border():
    m = torch.zeros(1, 20, 20, dtype=torch.bool)
    m[:, 6:14, 6:14] = True
    band = boundary_band(m, width=2, border=2)
    # Inside the square, within 2 px of its edge; outside, within 2 px.
    assert band[0, 6, 10] and band[0, 7, 10] and not band[0, 8, 10]
    assert band[0, 5, 10] and band[0, 4, 10] and not band[0, 3, 10]
    assert not band[0, 10, 10]
    # A silhouette touching the image edge has no band in the outer 2 px.
    full = torch.zeros(1, 20, 20, dtype=torch.bool)
    full[:, :, :10] = True
    band = boundary_band(full, width=2, border=2)
    assert not band[0, :2].any() and not band[0, -2:].any() and not band[0, :, :2].any()
    assert band[0, 10, 9] and band[0, 10, 10] and not band[0, 10, 5]


def test_mask_weights_band_one_elsewhere_point_one_invalid_zero():
    m = torch.zeros(1, 20, 20, dtype=torch.bool)
    m[:, 6:14, 6:14] = True
    valid = torch.ones(1, 20, 20, dtype=torch.bool)
    valid[:, :, 17:] = False
    w = mask_weights(m, valid)
    assert w[0, 6, 10] == 1.0 and w[0, 10, 10] == 0.1 and w[0, 0, 0] == 0.1
    assert (w[0, :, 17:] == 0).all()


def test_mask_loss_perfect_prediction_and_invalid_pixels_ignored():
    m = torch.zeros(2, 16, 16, dtype=torch.bool)
    m[:, 4:12, 4:12] = True
    logits = torch.where(m, 20.0, -20.0)
    valid = torch.ones_like(m)
    out = mask_loss(logits, m, valid)
    assert out["mask_bce"] < 1e-6 and out["mask_dice"] < 1e-3
    # Garbage on invalid pixels changes nothing.
    valid2 = valid.clone()
    valid2[:, :, 13:] = False
    bad = logits.clone()
    bad[:, :, 13:] = 20.0
    a = mask_loss(logits, m, valid2)["loss"]
    b = mask_loss(bad, m, valid2)["loss"]
    assert torch.allclose(a, b)
    # A wrong prediction costs more on the band than off it.
    off_band = logits.clone()
    off_band[:, 8, 8] = -20.0  # interior pixel, weight 0.1
    on_band = logits.clone()
    on_band[:, 4, 8] = -20.0  # boundary pixel, weight 1
    assert mask_loss(on_band, m, valid)["mask_bce"] > mask_loss(off_band, m, valid)["mask_bce"]


def test_ce_matches_torch_cross_entropy_and_accepts_a_shared_summary():
    torch.manual_seed(1)
    M, B, h, w = 12, 3, 4, 5
    target = torch.randint(0, M, (B, h, w))
    mask = torch.ones(B, h, w, dtype=torch.bool)
    logits = (torch.rand(B, M, h, w) * 2 - 1).requires_grad_()
    tau = 0.2
    reference = torch.nn.functional.cross_entropy(logits / tau, target)  # all pixels, equal count
    out = correspondence_loss(logits, target, mask, tau)
    assert torch.allclose(out["corr_ce"], reference, atol=1e-6)
    shared = softmax_summary(logits, tau)
    again = correspondence_loss(logits, target, mask, tau, summary=shared)
    assert torch.allclose(again["corr_ce"], reference, atol=1e-6)
    again["loss"].backward()
    assert logits.grad is not None and logits.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="summary is of shape"):
        correspondence_loss(logits, target, mask, tau, summary=softmax_summary(logits[:2], tau))
