"""``correspondence_statistics`` (from the softmax summary: compiled on the CPU) equals the plain
per-pixel formulas ``normalize(sum_m p_m normalize(V_m))`` and ``H(p) / log M``."""

import math

import torch
import torch.nn.functional as F

from lightning_canon.geometry.mesh import cube_mesh
from lightning_canon.losses import softmax_summary
from lightning_canon.training.alignment import correspondence_statistics


def test_statistics_equal_the_pixel_major_formulas():
    torch.manual_seed(0)
    V = cube_mesh(3).vertices
    M = V.shape[0]
    cos = torch.rand(2, 3, M, 4, 5) * 2 - 1
    tau = 0.1
    p = torch.softmax(cos / tau, dim=-3)
    ref_match = F.normalize(torch.einsum("...mhw,mc->...hwc", p, F.normalize(V, dim=-1)), dim=-1)
    ref_entropy = -(p * torch.log(p)).sum(dim=-3) / math.log(M)
    shared = softmax_summary(cos.flatten(0, 1), tau, V)
    for kwargs in ({}, {"summary": shared}):
        v_match, entropy = correspondence_statistics(cos, tau, V, **kwargs)
        assert v_match.shape == (2, 3, 4, 5, 3) and entropy.shape == (2, 3, 4, 5)
        torch.testing.assert_close(v_match, ref_match, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(entropy, ref_entropy, rtol=1e-5, atol=1e-6)
