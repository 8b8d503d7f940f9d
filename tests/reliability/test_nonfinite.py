"""NonFiniteGuard: bad steps are skipped (parameters and optimiser state untouched) and counted,
on every DDP rank alike; too many in a row stop the run naming the step."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lightning.pytorch import Callback, Trainer
from reliability_helpers import FaultyRegressor, regression_loader
from torch.utils.data import DataLoader

from lightning_canon.training.reliability import NonFiniteError, NonFiniteGuard

HERE = Path(__file__).resolve().parent


def _trainer(guard: NonFiniteGuard, max_steps: int, **kw) -> Trainer:
    return Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=max_steps,
        callbacks=[guard],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        gradient_clip_val=1.0,
        **kw,
    )


def _adam_steps(model: FaultyRegressor) -> int:
    optimizer = model.trainer.optimizers[0]
    return int(optimizer.state[model.layer.weight]["step"])


@pytest.mark.parametrize("fault", ["loss", "grad"])
def test_bad_steps_are_skipped_and_counted(fault):
    bad = {2, 5}
    model = FaultyRegressor(**{f"nan_{fault}_steps": bad})
    guard = NonFiniteGuard(max_consecutive=3)
    trainer = _trainer(guard, max_steps=8)
    trainer.fit(model, regression_loader())
    assert trainer.global_step == 8  # a skipped step still counts as a step
    assert guard.skipped == 2 and guard.consecutive == 0
    assert _adam_steps(model) == 8 - len(bad)  # AdamW state untouched on skipped steps
    for step in bad:  # weights after step s+1 == weights after step s
        torch.testing.assert_close(model.params_after[step + 1], model.params_after[step])
    assert all(torch.isfinite(w).all() for w in model.params_after.values())
    assert trainer.callback_metrics["train/nonfinite_skipped"].item() == 2.0


def test_too_many_in_a_row_stop_the_run_naming_the_step():
    model = FaultyRegressor(nan_loss_steps=range(3, 100))
    guard = NonFiniteGuard(max_consecutive=4)
    with pytest.raises(NonFiniteError, match=r"4 optimiser steps in a row \(up to step 6\)"):
        _trainer(guard, max_steps=20).fit(model, regression_loader())


def test_gradient_accumulation_and_state_round_trip():
    model = FaultyRegressor(nan_loss_steps={1})  # one bad micro-batch poisons its whole step
    guard = NonFiniteGuard()
    trainer = _trainer(guard, max_steps=4, accumulate_grad_batches=2)
    trainer.fit(model, regression_loader())
    assert guard.skipped == 1 and _adam_steps(model) == 3
    other = NonFiniteGuard()
    other.load_state_dict(guard.state_dict())
    assert other.skipped == 1


def test_canon_module_with_a_nan_image_and_clipping():
    """The real LightningModule: a NaN pixel makes the loss NaN; the step is skipped."""
    from training_helpers import fake_batch, tiny_net

    from lightning_canon.data import schema
    from lightning_canon.training import CanonModule

    torch.manual_seed(0)
    module = CanonModule(tiny_net(56), n_per_edge=4)
    batches = [fake_batch(B=1, V=2, size=32, seed=i) for i in range(3)]
    batches[1][schema.BATCH_IMAGE][0, 0, :, 5, 5] = float("nan")
    guard = NonFiniteGuard()
    trainer = _trainer(guard, max_steps=3)
    before = {}

    class Record(Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            before[trainer.global_step] = [p.detach().clone() for p in pl_module.parameters()]

    trainer.callbacks.append(Record())
    trainer.fit(module, DataLoader(batches, batch_size=None))
    assert guard.skipped == 1
    for a, b in zip(before[1], before[2], strict=True):
        torch.testing.assert_close(a, b)
    assert all(torch.isfinite(p).all() for p in module.parameters())


def test_ddp_two_ranks_agree_when_only_one_sees_the_fault(tmp_path):
    """gloo DDP on two CPU processes: a NaN gradient on rank 1 only, after the all-reduce."""
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, str(HERE / "ddp_nonfinite_run.py"), str(tmp_path)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    for res in results:
        assert res["skipped"] == 2 and res["global_step"] == 6 and res["adam_steps"] == 4
    torch.testing.assert_close(results[0]["weight"], results[1]["weight"])  # still in sync
