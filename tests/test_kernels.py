"""The compiled CPU kernels: how they are built, cached and switched off, and their labels.

The softmax kernels' numbers are checked against the plain formulas in
``tests/losses/test_step_equivalence.py`` (with and without the kernels).
"""

from __future__ import annotations

import os
import sys

import pytest
import torch

from lightning_canon import kernels
from lightning_canon.geometry.mesh import cube_mesh, nearest_vertex

needs_compiler = pytest.mark.skipif(kernels.load() is None, reason="no C compiler")


@pytest.fixture
def fresh_load(monkeypatch, tmp_path):
    """``kernels.load`` with an empty cache in ``tmp_path``, forgotten again afterwards."""
    monkeypatch.setenv("LIGHTNING_CANON_KERNEL_CACHE", str(tmp_path))
    kernels.load.cache_clear()
    yield tmp_path
    kernels.load.cache_clear()


@needs_compiler
def test_the_library_is_built_once_per_source_and_cpu_and_then_reused(fresh_load):
    assert kernels.load() is not None
    built = list(fresh_load.glob("step-*.so"))
    assert len(built) == 1 and not list(fresh_load.glob("*.tmp*"))
    stamp = built[0].stat().st_mtime_ns
    kernels.load.cache_clear()
    assert kernels.load() is not None
    assert built[0].stat().st_mtime_ns == stamp  # loaded from the cache, not rebuilt


def test_the_environment_switches_the_kernels_off(fresh_load, monkeypatch):
    monkeypatch.setenv("LIGHTNING_CANON_KERNELS", "0")
    assert kernels.load() is None
    assert not kernels.available(torch.zeros(2, 3, 4))
    assert not list(fresh_load.iterdir())


@pytest.mark.skipif(sys.platform == "win32" or not os.path.exists("/bin/false"), reason="POSIX")
def test_a_failing_compiler_warns_once_and_leaves_the_torch_path(fresh_load, monkeypatch):
    monkeypatch.setenv("CC", "/bin/false")
    with pytest.warns(UserWarning, match="did not build"):
        assert kernels.load() is None
    assert kernels.load() is None  # cached: no second warning, no second build
    assert not list(fresh_load.iterdir())  # no partial library left behind
    points = torch.randn(4, 5, 3)
    vertices = cube_mesh(3).vertices
    assert nearest_vertex(points, vertices).shape == (4, 5)


@needs_compiler
def test_only_cpu_float32_and_bfloat16_logits_take_the_kernels():
    assert kernels.available(torch.zeros(2, 3, 4))
    assert kernels.available(torch.zeros(2, 3, 4, dtype=torch.bfloat16))
    assert not kernels.available(torch.zeros(2, 3, 4, dtype=torch.float64))
    assert not kernels.available(torch.zeros(2, 3, 4, device="meta"))


@needs_compiler
def test_nearest_direction_equals_the_argmax_of_cosines(monkeypatch):
    torch.manual_seed(0)
    vertices = cube_mesh(6).vertices
    points = torch.randn(700, 3) * torch.rand(700, 1) * 3  # more than one block, any norm
    points[::7] = 0.0  # empty pixels
    points[3] = vertices[10] * 2.0  # exactly on a vertex direction
    fast = nearest_vertex(points, vertices)
    monkeypatch.setattr(kernels, "available", lambda tensor: False)
    slow = nearest_vertex(points, vertices)
    assert torch.equal(fast, slow)
    assert fast[3] == 10 and (fast[::7] == 0).all()
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        kernels.nearest_direction(points, vertices[:, :2])


@needs_compiler
def test_the_gradient_kernel_zeroes_pixels_without_weight_and_keeps_the_layout():
    torch.manual_seed(1)
    logits = (torch.rand(3, 7, 5, 4) * 2 - 1).to(torch.bfloat16)
    max_logit, _, log_norm2, _, _ = kernels.softmax_summary(logits, 14.0)
    coef = torch.rand(3, 5, 4)
    coef[1] = 0.0
    target = torch.randint(0, 7, (3, 5, 4))
    grad = kernels.softmax_ce_grad(logits, 14.0, max_logit, log_norm2, target, coef)
    assert grad.dtype == torch.bfloat16 and grad.shape == logits.shape
    assert torch.equal(grad[1], torch.zeros_like(grad[1]))
    # softmax - onehot sums to zero over the vertices
    assert grad.float().sum(1).abs().max() < 1e-2 * coef.max()


@needs_compiler
def test_the_wrappers_refuse_what_the_c_code_would_misread():
    logits = torch.rand(2, 5, 3, 4)
    max_logit, _, log_norm2, _, _ = kernels.softmax_summary(logits, 10.0)
    target = torch.zeros(2, 3, 4, dtype=torch.int64)
    with pytest.raises(ValueError, match="float32 or bfloat16 CPU logits"):
        kernels.softmax_summary(logits.double(), 10.0)
    with pytest.raises(ValueError, match=r"directions must be \(5, 3\)"):
        kernels.softmax_summary(logits, 10.0, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="coef must have shape"):
        kernels.softmax_ce_grad(logits, 10.0, max_logit, log_norm2, target, torch.zeros(2, 12))
    pairs, w = torch.zeros(2, 9, 6), torch.ones(2, 6)
    index = torch.full((2, 3, 4), 6)  # one past the last point
    with pytest.raises(ValueError, match=r"index must lie in \[0, 6\)"):
        kernels.ransac_wahba_groups(pairs, w, torch.ones(2, dtype=torch.bool), index, 0.9, 1, 1e-4)
    with pytest.raises(ValueError, match="sample size"):
        kernels.sample_by_weight(w, torch.rand(2, 3, 65, dtype=torch.float64))
