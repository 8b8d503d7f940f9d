"""The fast forms of the training step's losses equal the plain formulas they replace.

References written out here: the autograd cross-entropy ``-log_softmax(cos / tau)`` gathered
at the target and averaged by ``masked_image_mean``; ``argmax(dim=1) == target`` for the label
accuracy; ``log_softmax``, its entropy and the expected vertex direction for the softmax
summary; ``max_pool2d`` dilation for the mask band. The softmax tests run twice: with the
compiled CPU kernels and with the torch operations that replace them elsewhere.
"""

import math

import pytest
import torch
import torch.nn.functional as F

from lightning_canon import kernels
from lightning_canon.losses import correspondence_loss, masked_image_mean, softmax_summary
from lightning_canon.losses.mask import _dilate, _erode, boundary_band


@pytest.fixture(params=["kernels", "torch"])
def backend(request, monkeypatch):
    """Run with the compiled kernels (skipped without a C compiler), then without them."""
    if request.param == "kernels":
        if kernels.load() is None:
            pytest.skip("no C compiler: the kernels are not built")
    else:
        monkeypatch.setattr(kernels, "available", lambda logits: False)
    return request.param


def _reference_ce(logits, target, mask, tau):
    log_p = torch.log_softmax(logits.float() / tau, dim=1)
    safe = torch.where(mask, target, torch.zeros_like(target))
    ce = -log_p.gather(1, safe[:, None])[:, 0]
    return masked_image_mean(ce, mask)[0]


def test_analytic_ce_gradient_equals_autograd_of_the_plain_formula(backend):
    torch.manual_seed(0)
    B, M, h, w = 5, 17, 6, 7
    tau = torch.tensor(0.07)
    target = torch.randint(0, M, (B, h, w))
    mask = torch.rand(B, h, w) < 0.4
    mask[2] = False  # an image without supervised pixels
    base = torch.rand(B, M, h, w) * 2 - 1
    a = base.clone().requires_grad_()
    b = base.clone().requires_grad_()
    ref = _reference_ce(a, target, mask, tau)
    ref.backward()
    for kwargs in ({}, {"summary": softmax_summary(base, tau)}):
        b.grad = None
        out = correspondence_loss(b, target, mask, tau, **kwargs)
        torch.testing.assert_close(out["corr_ce"], ref, rtol=1e-6, atol=1e-6)
        out["loss"].backward()
        torch.testing.assert_close(b.grad, a.grad, rtol=1e-5, atol=1e-7)


def test_analytic_ce_keeps_the_input_dtype_and_the_empty_case(backend):
    logits = (torch.rand(2, 4, 3, 3) * 2 - 1).to(torch.bfloat16).requires_grad_()
    target = torch.zeros(2, 3, 3, dtype=torch.long)
    out = correspondence_loss(logits, target, torch.zeros(2, 3, 3, dtype=torch.bool), 0.2)
    assert float(out["corr_ce"].detach()) == 0.0
    out["loss"].backward()
    assert logits.grad.dtype == torch.bfloat16 and float(logits.grad.abs().sum()) == 0.0


def test_label_accuracy_equals_argmax_with_ties_and_infinite_logits(backend):
    torch.manual_seed(1)
    B, M, h, w = 4, 9, 5, 6
    logits = torch.randint(-3, 3, (B, M, h, w)).float()  # many exact ties
    logits[1, 3, 1, 1] = float("inf")
    logits[1, 5, 1, 1] = float("inf")
    logits[2, :, 2, 2] = -float("inf")
    target = torch.randint(0, M, (B, h, w))
    target[:, 3] = logits.argmax(dim=1)[:, 3]  # a row of hits
    assert torch.equal(softmax_summary(logits, 0.3).argmax, logits.argmax(dim=1))
    random = torch.randn(B, M, h, w)
    target = torch.where(torch.rand(B, h, w) < 0.5, random.argmax(dim=1), target)
    mask = torch.rand(B, h, w) < 0.7
    acc = correspondence_loss(random, target, mask, 0.3)["label_acc"]
    ref = masked_image_mean((random.argmax(dim=1) == target).float(), mask)[0]
    torch.testing.assert_close(acc, ref)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_softmax_summary_equals_log_softmax_entropy_and_expected_direction(backend, dtype):
    torch.manual_seed(3)
    M, h, w = 23, 17, 19  # 323 pixels: more than one block of the kernels, and a partial one
    cos = (torch.rand(3, M, h, w) * 2 - 1).to(dtype).requires_grad_()
    vertices = torch.randn(M, 3)
    for tau in (0.01, 0.2, torch.tensor(0.07)):
        s = softmax_summary(cos, tau, vertices)
        x = cos.detach().float()
        log_p = torch.log_softmax(x / tau, dim=1)
        p = log_p.exp()
        assert not s.entropy.requires_grad and s.entropy.dtype == torch.float32
        torch.testing.assert_close(s.max_logit, x.amax(dim=1))
        picked = (x - s.max_logit[:, None]) / tau - s.log_norm2[:, None] * math.log(2.0)
        torch.testing.assert_close(picked, log_p, rtol=1e-5, atol=2e-5)
        entropy = -(p * log_p).sum(dim=1) / math.log(M)
        torch.testing.assert_close(s.entropy, entropy, rtol=1e-4, atol=2e-6)
        d = torch.einsum("bmhw,mc->bhwc", p, F.normalize(vertices, dim=-1))
        direction = F.normalize(d, dim=-1)
        torch.testing.assert_close(s.direction, direction, rtol=1e-4, atol=2e-5)
        assert torch.equal(s.argmax, x.argmax(dim=1))
    assert softmax_summary(cos, 0.2).direction is None
    with pytest.raises(ValueError, match="23 vertices"):
        softmax_summary(cos, 0.2, vertices[:-1])


def test_morphology_equals_max_pool():
    torch.manual_seed(2)
    for radius in (1, 2, 3, 9):
        mask = torch.rand(3, 11, 8) < 0.35
        if radius <= 3:  # max_pool2d needs the padded image to hold one window
            dil = F.max_pool2d(mask.float()[:, None], 2 * radius + 1, stride=1, padding=radius)
            assert torch.equal(_dilate(mask, radius), dil[:, 0] > 0.5)
            ero = ~(F.max_pool2d((~mask).float()[:, None], 2 * radius + 1, 1, radius)[:, 0] > 0.5)
            assert torch.equal(_erode(mask, radius), ero)
        else:  # a square wider than the image: any foreground pixel fills everything
            assert torch.equal(
                _dilate(mask, radius), mask.flatten(1).any(1)[:, None, None].expand_as(mask)
            )
    band = boundary_band(torch.rand(2, 16, 16) < 0.5, width=2, border=2)
    assert band.dtype == torch.bool and not band[:, :2].any()
