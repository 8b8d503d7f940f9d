"""The fast forms of the training step's losses equal the plain formulas they replace.

References written out here: the autograd cross-entropy ``-log_softmax(cos / tau)`` gathered
at the target and averaged by ``masked_image_mean``; ``argmax(dim=1) == target`` for the label
accuracy; ``max_pool2d`` dilation for the mask band.
"""

import torch
import torch.nn.functional as F

from lightning_canon.losses import correspondence_loss, masked_image_mean, tempered_softmax
from lightning_canon.losses.correspondence import _argmax_is_target
from lightning_canon.losses.mask import _dilate, _erode, boundary_band


def _reference_ce(logits, target, mask, tau):
    log_p = torch.log_softmax(logits.float() / tau, dim=1)
    safe = torch.where(mask, target, torch.zeros_like(target))
    ce = -log_p.gather(1, safe[:, None])[:, 0]
    return masked_image_mean(ce, mask)[0]


def test_analytic_ce_gradient_equals_autograd_of_the_plain_formula():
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
    log_p = torch.log_softmax(base / tau, dim=1)
    for kwargs in ({}, {"log_probs": log_p}, {"log_probs": log_p, "probs": log_p.exp()}):
        b.grad = None
        out = correspondence_loss(b, target, mask, tau, **kwargs)
        torch.testing.assert_close(out["corr_ce"], ref, rtol=1e-6, atol=1e-6)
        out["loss"].backward()
        torch.testing.assert_close(b.grad, a.grad, rtol=1e-5, atol=1e-7)


def test_analytic_ce_keeps_the_input_dtype_and_the_empty_case():
    logits = (torch.rand(2, 4, 3, 3) * 2 - 1).to(torch.bfloat16).requires_grad_()
    target = torch.zeros(2, 3, 3, dtype=torch.long)
    out = correspondence_loss(logits, target, torch.zeros(2, 3, 3, dtype=torch.bool), 0.2)
    assert float(out["corr_ce"].detach()) == 0.0
    out["loss"].backward()
    assert logits.grad.dtype == torch.bfloat16 and float(logits.grad.abs().sum()) == 0.0


def test_label_accuracy_equals_argmax_with_ties_and_non_finite_logits():
    torch.manual_seed(1)
    B, M, h, w = 4, 9, 5, 6
    logits = torch.randint(-3, 3, (B, M, h, w)).float()  # many exact ties
    logits[0, :, 0, 0] = float("nan")
    logits[1, 3, 1, 1] = float("inf")
    logits[1, 5, 1, 1] = float("inf")
    logits[2, :, 2, 2] = -float("inf")
    target = torch.randint(0, M, (B, h, w))
    target[:, 3] = logits.argmax(dim=1)[:, 3]  # a row of hits
    assert torch.equal(_argmax_is_target(logits, target), logits.argmax(dim=1) == target)
    random = torch.randn(B, M, h, w)
    target = torch.where(torch.rand(B, h, w) < 0.5, random.argmax(dim=1), target)
    assert torch.equal(_argmax_is_target(random, target), random.argmax(dim=1) == target)
    mask = torch.rand(B, h, w) < 0.7
    acc = correspondence_loss(random, target, mask, 0.3)["label_acc"]
    ref = masked_image_mean((random.argmax(dim=1) == target).float(), mask)[0]
    torch.testing.assert_close(acc, ref)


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


def test_tempered_softmax_equals_log_softmax_and_softmax():
    torch.manual_seed(3)
    cos = (torch.rand(3, 11, 4, 5) * 2 - 1).requires_grad_()
    for tau in (0.01, 0.2, torch.tensor(0.07)):
        log_p, p = tempered_softmax(cos, tau)
        assert not log_p.requires_grad and not p.requires_grad
        torch.testing.assert_close(log_p, torch.log_softmax(cos.detach() / tau, dim=1))
        torch.testing.assert_close(p, torch.softmax(cos.detach() / tau, dim=1))
    log_p, p = tempered_softmax(cos.detach().to(torch.bfloat16), 0.2)
    assert log_p.dtype == p.dtype == torch.float32
