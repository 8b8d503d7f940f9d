"""Atomic checkpoints, safe resume loading, and a fit killed with SIGKILL that resumes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from reliability_helpers import FaultyRegressor, regression_loader
from training_helpers import tiny_model_override

from lightning_canon.training.reliability import AtomicCheckpointIO, UntrustedCheckpointError

REPO = Path(__file__).resolve().parents[2]


def test_crash_during_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    io = AtomicCheckpointIO()
    target = tmp_path / "ckpts" / "last.ckpt"
    io.save_checkpoint({"global_step": 1, "w": torch.arange(1000.0)}, target)
    good = target.read_bytes()
    real_save = torch.save

    def dies_halfway(obj, f, *args, **kwargs):
        real_save(obj, f, *args, **kwargs)
        f.truncate(f.tell() // 2)
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(torch, "save", dies_halfway)
    with pytest.raises(OSError, match="simulated"):
        io.save_checkpoint({"global_step": 2, "w": torch.zeros(1000)}, target)
    monkeypatch.undo()
    assert target.read_bytes() == good
    assert io.load_checkpoint(target)["global_step"] == 1
    assert sorted(p.name for p in target.parent.iterdir()) == ["last.ckpt"]  # no partial left


def test_a_killed_save_leaves_only_a_hidden_partial_that_last_ignores(tmp_path):
    folder = tmp_path / "ckpts"
    io = AtomicCheckpointIO()
    io.save_checkpoint({"global_step": 3}, folder / "last.ckpt")
    (folder / ".last.ckpt.partial").write_bytes(b"\x80 half a checkpoint")  # SIGKILL mid-save
    callback = ModelCheckpoint(dirpath=folder, filename="last")
    trainer = Trainer(logger=False, callbacks=[callback], enable_progress_bar=False)
    assert callback._find_last_checkpoints(trainer) == {str(folder / "last.ckpt")}
    io.save_checkpoint({"global_step": 4}, folder / "last.ckpt")  # overwrites the stale partial
    assert sorted(p.name for p in folder.iterdir()) == ["last.ckpt"]


def test_resume_loads_weights_only_and_refuses_pickles(tmp_path):
    path = tmp_path / "pickled.ckpt"
    torch.save({"state_dict": {}, "evil": FaultyRegressor()}, path)  # needs unpickling
    with pytest.raises(UntrustedCheckpointError, match="trust_checkpoint"):
        AtomicCheckpointIO().load_checkpoint(path)
    loaded = AtomicCheckpointIO(trust_checkpoint=True).load_checkpoint(path)
    assert isinstance(loaded["evil"], FaultyRegressor)


def test_trainer_saves_and_resumes_through_the_plugin(tmp_path):
    def fit(max_steps, ckpt_path=None):
        trainer = Trainer(
            accelerator="cpu",
            max_steps=max_steps,
            plugins=[AtomicCheckpointIO()],
            callbacks=[ModelCheckpoint(dirpath=tmp_path, filename="last", every_n_train_steps=1)],
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
        )
        trainer.fit(FaultyRegressor(), regression_loader(), ckpt_path=ckpt_path)
        return trainer

    fit(3)
    assert torch.load(tmp_path / "last.ckpt", weights_only=True)["global_step"] == 3
    trainer = fit(5, ckpt_path=str(tmp_path / "last.ckpt"))
    assert trainer.global_step == 5


# ----------------------------------------------------------------- train.py killed with SIGKILL


def _tiny_run_config(root: Path, data: Path, max_steps: int) -> dict:
    ckpt_dir = root / "ckpts"
    return {
        "seed_everything": 0,
        "trainer": {
            "accelerator": "cpu",
            "devices": 1,
            "max_steps": max_steps,
            "max_epochs": -1,
            "limit_val_batches": 0,
            "num_sanity_val_steps": 0,
            "log_every_n_steps": 1,
            "enable_progress_bar": False,
            "enable_model_summary": False,
            "plugins": [{"class_path": "lightning_canon.training.reliability.AtomicCheckpointIO"}],
            "logger": [
                {
                    "class_path": "lightning.pytorch.loggers.CSVLogger",
                    "init_args": {"save_dir": str(root / "runs"), "name": "kill"},
                }
            ],
            "callbacks": [
                {"class_path": "lightning_canon.training.TemperatureSchedule"},
                {"class_path": "lightning_canon.training.AugmentationSchedule"},
                {"class_path": "lightning_canon.training.reliability.NonFiniteGuard"},
                {"class_path": "lightning_canon.training.reliability.DataHealthMonitor"},
                {
                    "class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                    "init_args": {
                        "dirpath": str(ckpt_dir),
                        "filename": "last",
                        "every_n_train_steps": 1,
                        "enable_version_counter": False,
                    },
                },
            ],
        },
        "model": tiny_model_override(),
        "data": {
            "init_args": {
                "train_shards": f"{data}/train-*.tar",
                "val_shards": None,
                "mapping_shards": None,
                "heldout_shards": None,
                "groups_per_batch": 2,
                "views_per_group": 2,
                "crop_size": 32,
                "num_workers": 0,
                "epoch_groups": 1000,  # one long epoch: the kill lands mid-epoch
                "synthetic": None,
            }
        },
    }


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from lightning_canon.data.synthetic import generate_dataset

    out = tmp_path_factory.mktemp("kill_data")
    generate_dataset(out, sequences=6, frames_per_sequence=3, image_size=32, seed=0, progress=False)
    return out


def _cmd(config: Path, *extra: str) -> list[str]:
    demo = REPO / "configs" / "demo.yaml"
    return [sys.executable, str(REPO / "train.py"), "fit", "--config", str(demo)] + [
        "--config",
        str(config),
        *extra,
    ]


def _env() -> dict:
    return dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1", WANDB_MODE="disabled")


def _step(path: Path) -> int:
    try:
        return int(torch.load(path, map_location="cpu", weights_only=True)["global_step"])
    except (FileNotFoundError, EOFError, RuntimeError):
        return -1


def test_sigkill_mid_epoch_then_resume_ends_at_the_same_step(tmp_path, tiny_data):
    max_steps = 14
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(_tiny_run_config(tmp_path, tiny_data, max_steps)))
    last = tmp_path / "ckpts" / "last.ckpt"
    proc = subprocess.Popen(
        _cmd(config), cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 180
    killed_after = -1
    while time.monotonic() < deadline and proc.poll() is None:
        killed_after = _step(last)
        if killed_after >= 3:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.05)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-3000:]
    proc.stderr.close()
    assert 3 <= _step(last) < max_steps  # an intact checkpoint, mid-run (every save is atomic)

    resumed = subprocess.run(
        _cmd(config, "--ckpt_path", "last"),
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    ckpt = torch.load(last, map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == max_steps
    state = ckpt["optimizer_states"][0]["state"]
    assert all(int(s["step"]) == max_steps for s in state.values())
    assert not list(last.parent.glob(".*.partial"))
