"""Run by test_nonfinite: 2-process gloo DDP, a NaN gradient on rank 1 only at steps 1 and 3.

Usage: ``python ddp_nonfinite_run.py OUT_DIR`` (Lightning re-launches this script for rank 1).
Each rank saves ``OUT_DIR/rank<r>.pt`` with its skip count, step, AdamW step and weights.
"""

import sys
from pathlib import Path

import torch
from lightning.pytorch import Trainer
from reliability_helpers import FaultyRegressor, regression_loader

from lightning_canon.training.reliability import NonFiniteGuard


def main() -> None:
    out = Path(sys.argv[1])
    model = FaultyRegressor(nan_grad_steps={1, 3}, fault_ranks={1})
    guard = NonFiniteGuard(max_consecutive=3)
    trainer = Trainer(
        accelerator="cpu",
        devices=2,
        strategy="ddp",
        max_steps=6,
        callbacks=[guard],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        gradient_clip_val=1.0,
    )
    trainer.fit(model, regression_loader())
    optimizer = trainer.optimizers[0]
    torch.save(
        {
            "skipped": guard.skipped,
            "global_step": trainer.global_step,
            "adam_steps": int(optimizer.state[model.layer.weight]["step"]),
            "weight": model.layer.weight.detach().clone(),
        },
        out / f"rank{trainer.global_rank}.pt",
    )


if __name__ == "__main__":
    main()
