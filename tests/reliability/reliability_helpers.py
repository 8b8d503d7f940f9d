"""Tiny models and data for the fault-injection tests (CPU, a few steps each)."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from lightning.pytorch import LightningModule
from torch import nn
from torch.utils.data import DataLoader, Dataset


class RandomRegression(Dataset):
    """``n`` fixed (x, y) pairs of a linear problem; deterministic in ``seed``."""

    def __init__(self, n: int = 64, dim: int = 4, seed: int = 0) -> None:
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, dim, generator=g)
        self.y = self.x @ torch.randn(dim, 1, generator=g)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        return self.x[i], self.y[i]


def regression_loader(n: int = 64, batch_size: int = 4) -> DataLoader:
    return DataLoader(RandomRegression(n), batch_size=batch_size, shuffle=False)


class FaultyRegressor(LightningModule):
    """A linear model trained with AdamW that injects faults at chosen optimiser steps.

    Args:
        nan_loss_steps: steps whose loss is multiplied by NaN.
        nan_grad_steps: steps whose first gradient entry is set to NaN after backward (after the
            DDP all-reduce: a rank-local fault).
        fault_ranks: ranks that inject (None: all).
    """

    def __init__(
        self,
        nan_loss_steps: Iterable[int] = (),
        nan_grad_steps: Iterable[int] = (),
        fault_ranks: Iterable[int] | None = None,
    ) -> None:
        super().__init__()
        self.layer = nn.Linear(4, 1)
        self.nan_loss_steps = set(nan_loss_steps)
        self.nan_grad_steps = set(nan_grad_steps)
        self.fault_ranks = None if fault_ranks is None else set(fault_ranks)
        self.params_after: dict[int, torch.Tensor] = {}

    def _faulty_rank(self) -> bool:
        return self.fault_ranks is None or self.global_rank in self.fault_ranks

    def training_step(self, batch, batch_idx):
        x, y = batch
        loss = nn.functional.mse_loss(self.layer(x), y)
        if self.global_step in self.nan_loss_steps and self._faulty_rank():
            loss = loss * float("nan")
        self.log("train/loss", loss, on_step=True)
        return loss

    def on_after_backward(self) -> None:
        if self.global_step in self.nan_grad_steps and self._faulty_rank():
            self.layer.weight.grad[0, 0] = float("nan")

    def on_train_batch_end(self, outputs, batch, batch_idx) -> None:
        self.params_after[self.global_step] = self.layer.weight.detach().clone()

    def configure_optimizers(self):
        return torch.optim.AdamW(self.parameters(), lr=0.05, weight_decay=0.05)
