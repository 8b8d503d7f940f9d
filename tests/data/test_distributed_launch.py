"""The training split as users launch it: ``torchrun`` with 2 processes, DDP, 2 loader workers each.

Each rank is a separate process started by ``torch.distributed.run`` (gloo on the CPU); the
Lightning trainer hands its rank to ``SequenceGroupDataModule``, whose loader forks 2 workers.
With ``train_sampling: passes`` every group of the dataset is read exactly once per epoch over
the 4 readers, epoch after epoch.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from tests.data.test_pipeline import write_shards

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import lightning as L
    import torch
    from lightning_canon.data import schema
    from lightning_canon.data.datamodule import SequenceGroupDataModule

    shards, out, epochs = sys.argv[1], sys.argv[2], int(sys.argv[3])


    class Recorder(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1))
            self.seen = []

        def training_step(self, batch, batch_idx):
            self.seen.extend(batch[schema.BATCH_SEQUENCE])
            return self.w.sum() * 0.0

        def on_train_epoch_end(self):
            path = f"{out}/rank{self.global_rank}_epoch{self.current_epoch}.json"
            with open(path, "w") as f:
                json.dump(self.seen, f)
            self.seen = []

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.0)


    dm = SequenceGroupDataModule(
        train_shards=shards,
        views_per_group=2,
        groups_per_batch=1,
        crop_size=32,
        num_points=20,
        num_workers=2,
        epoch_groups=16,
        train_sampling="passes",
    )
    trainer = L.Trainer(
        accelerator="cpu",
        devices=2,
        strategy="ddp",
        max_epochs=epochs,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        default_root_dir=out,
    )
    trainer.fit(Recorder(), datamodule=dm)
    """
)


def test_torchrun_2_processes_x_2_workers_read_every_group_once_per_epoch(tmp_path):
    write_shards(tmp_path / "data", shards=8, groups_per_shard=2, V=4, size=64, P=60)
    every = sorted(f"train{s}x{i}" for s in range(8) for i in range(2))
    script = tmp_path / "launch.py"
    script.write_text(SCRIPT)
    out = tmp_path / "out"
    out.mkdir()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    run = subprocess.run(
        [*cmd, str(script), str(tmp_path / "data" / "train-*.tar"), str(out), "2"],
        env=env,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    epochs = []
    for epoch in range(2):
        per_rank = [json.loads((out / f"rank{r}_epoch{epoch}.json").read_text()) for r in (0, 1)]
        assert len(per_rank[0]) == len(per_rank[1]) == 8  # 16 groups over 2 ranks
        assert not set(per_rank[0]) & set(per_rank[1])  # no group on both ranks
        assert sorted(per_rank[0] + per_rank[1]) == every  # every group once
        epochs.append(per_rank)
    assert epochs[0] != epochs[1]  # the next pass reshuffles the shards between readers
