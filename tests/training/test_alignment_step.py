"""The step the aligner runs at: the trainer's while fitting, the checkpoint's otherwise."""

from __future__ import annotations

import torch
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import Callback
from training_helpers import fake_batch, tiny_net

from lightning_canon.data import schema
from lightning_canon.training import CanonModule


def _loader(n: int, seed: int) -> torch.utils.data.DataLoader:
    batches = []
    for i in range(n):
        b = fake_batch(B=2, V=2, size=32, seed=seed + i)
        b[schema.BATCH_R_GT] = b[schema.BATCH_R].clone()  # groups with truth: the frame path
        b[schema.BATCH_SYMMETRY] = torch.ones(2, dtype=torch.long)
        batches.append(b)
    return torch.utils.data.DataLoader(batches, batch_size=None, shuffle=False)


class _AlignmentSteps(Callback):
    def __init__(self) -> None:
        self.steps: list[int] = []

    def on_validation_batch_start(self, trainer, pl_module, batch, batch_idx, dataloader_idx=0):
        self.steps.append(pl_module.alignment_step)


def test_validate_with_ckpt_path_aligns_at_the_checkpoint_step(tmp_path):
    torch.manual_seed(0)
    model = CanonModule(tiny_net(56), n_per_edge=4)
    trainer = Trainer(accelerator="cpu", max_steps=2, logger=False, enable_progress_bar=False,
                      enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=1,
                      default_root_dir=tmp_path, enable_checkpointing=False)  # fmt: skip
    seen = _AlignmentSteps()
    trainer.callbacks.append(seen)
    trainer.fit(model, _loader(2, 0), _loader(1, 10))
    assert seen.steps == [2]  # while fitting: the trainer's step
    path = tmp_path / "step.ckpt"
    trainer.save_checkpoint(path)
    saved = torch.load(path, map_location="cpu", weights_only=False)
    saved["global_step"] = 1234
    torch.save(saved, path)
    fresh = CanonModule(tiny_net(56), n_per_edge=4)
    seen.steps.clear()
    Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, callbacks=[seen],
            enable_model_summary=False, limit_val_batches=1, default_root_dir=tmp_path,
            ).validate(fresh, _loader(1, 10), ckpt_path=path,
                       weights_only=False)  # fmt: skip
    assert seen.steps == [1234]  # the checkpoint's step, not the validating trainer's 0
