"""``CanonModule(compile_network=...)``: only the network is compiled, and it computes the same.

The default run uses dynamo with the ``eager`` backend (graph capture without code
generation: seconds); the inductor test (C++ code generation, minutes on two shared cores) is
marked slow.
"""

from __future__ import annotations

import pytest
import torch
from training_helpers import fake_batch, tiny_net

from lightning_canon.data import schema
from lightning_canon.training import CanonModule


def _pair(compile_network) -> tuple[CanonModule, CanonModule]:
    torch.manual_seed(0)
    eager = CanonModule(tiny_net(56), n_per_edge=4)
    compiled = CanonModule(tiny_net(56), n_per_edge=4, compile_network=compile_network)
    compiled.load_state_dict(eager.state_dict())
    return eager.train(), compiled.train()


def _check_same_step(eager: CanonModule, compiled: CanonModule, atol: float) -> None:
    batch = fake_batch(B=2, V=2, size=32)
    images = batch[schema.BATCH_IMAGE].flatten(0, 1)
    a, b = eager(images), compiled(images)
    for key in ("cos_logits", "mask_logits"):
        torch.testing.assert_close(b[key], a[key], atol=atol, rtol=1e-4)
    # A whole training step: the compiled network inside the eager alignment, renders, losses.
    for module in (eager, compiled):
        module.net.zero_grad(set_to_none=True)
    la, lb = eager.compute_losses(batch), compiled.compute_losses(batch)
    la["loss"].backward()
    lb["loss"].backward()
    torch.testing.assert_close(lb["loss"], la["loss"], atol=atol, rtol=1e-4)
    grads_a = {n: p.grad for n, p in eager.net.named_parameters() if p.grad is not None}
    grads_b = {n: p.grad for n, p in compiled.net.named_parameters() if p.grad is not None}
    assert grads_a.keys() == grads_b.keys() and grads_a
    for name, grad in grads_a.items():
        torch.testing.assert_close(grads_b[name], grad, atol=10 * atol, rtol=1e-3, msg=name)


def test_compile_network_keeps_names_and_compiles_only_the_network():
    torch._dynamo.reset()
    eager, compiled = _pair({"backend": "eager"})
    assert compiled.state_dict().keys() == eager.state_dict().keys()  # no "_orig_mod." prefix
    assert compiled.net._compiled_call_impl is not None
    assert eager.net._compiled_call_impl is None
    compiled_children = [
        name for name, m in compiled.named_modules() if m._compiled_call_impl is not None
    ]
    assert compiled_children == ["net"]  # the aligner and everything else stay eager
    assert compiled.hparams.compile_network == {"backend": "eager"}
    _check_same_step(eager, compiled, atol=1e-6)


def test_compile_network_off_by_default():
    module = CanonModule(tiny_net(56), n_per_edge=4)
    assert module.hparams.compile_network is False
    assert all(m._compiled_call_impl is None for m in module.modules())


@pytest.mark.slow
def test_inductor_compiled_network_matches_eager():
    torch._dynamo.reset()
    eager, compiled = _pair(True)
    _check_same_step(eager, compiled, atol=1e-4)
