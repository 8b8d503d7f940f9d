"""CpuThreads (a core per loader worker in CPU runs) and the emulated-bf16 warning."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from lightning.pytorch.accelerators import CPUAccelerator

from lightning_canon.training import callbacks
from lightning_canon.training.callbacks import CpuThreads, emulated_bf16_warning


def _trainer(workers=1, world_size=1, num_nodes=1, accelerator=None, precision="32-true"):
    return SimpleNamespace(
        accelerator=CPUAccelerator() if accelerator is None else accelerator,
        world_size=world_size,
        num_nodes=num_nodes,
        datamodule=SimpleNamespace(num_workers=workers),
        precision=precision,
    )


@pytest.fixture
def machine(monkeypatch):
    """A machine of ``cores`` CPUs on which PyTorch started ``torch_threads`` threads."""
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)

    def set_machine(cores, torch_threads):
        monkeypatch.setattr(callbacks.os, "sched_getaffinity", lambda pid: set(range(cores)))
        monkeypatch.setattr(callbacks.torch, "get_num_threads", lambda: torch_threads)

    return set_machine


@pytest.mark.parametrize(
    ("cores", "torch_threads", "workers", "processes", "expected"),
    [
        (2, 2, 1, 1, 1),  # the development machine: one core trains, one loads
        (8, 8, 2, 1, 6),
        (16, 8, 2, 1, 8),  # never more than PyTorch started
        (2, 2, 3, 1, 1),  # more workers than cores: still one thread
        (8, 8, 1, 2, 3),  # two processes of a CPU DDP run share the machine
        (8, 8, 0, 1, 8),  # no workers: the main process loads
    ],
)
def test_auto_leaves_a_core_per_worker(machine, cores, torch_threads, workers, processes, expected):
    machine(cores, torch_threads)
    trainer = _trainer(workers=workers, world_size=processes)
    assert CpuThreads().count(trainer) == expected


def test_an_explicit_choice_is_kept(machine, monkeypatch):
    machine(8, 8)
    assert CpuThreads(3).count(_trainer()) == 3
    monkeypatch.setenv("OMP_NUM_THREADS", "5")
    assert CpuThreads().count(_trainer()) is None  # the environment's choice stands
    assert CpuThreads().count(_trainer(accelerator=object())) is None  # not a CPU run


@pytest.mark.parametrize("bad", [0, -1, "two", 1.5])
def test_bad_thread_counts_are_refused(bad):
    with pytest.raises(ValueError, match="threads must be"):
        CpuThreads(bad)


def test_setup_sets_the_threads_and_teardown_restores_them(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    target = 1 if before > 1 else 2
    callback = CpuThreads(target)
    callback.setup(_trainer(), None, "fit")
    assert torch.get_num_threads() == target
    callback.teardown(_trainer(), None, "fit")
    assert torch.get_num_threads() == before


def test_a_real_cpu_fit_runs_with_the_callback_and_restores_the_threads(tmp_path, monkeypatch):
    import lightning as L
    from lightning.pytorch.demos.boring_classes import BoringModel

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    seen = []

    class Probe(L.Callback):
        def on_train_batch_start(self, *args):
            seen.append(torch.get_num_threads())

    model = BoringModel()
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[CpuThreads(1), Probe()],
        default_root_dir=tmp_path,
    )
    trainer.fit(model)
    assert seen == [1, 1]
    assert torch.get_num_threads() == before


def test_bf16_on_a_cpu_without_bf16_instructions_warns(monkeypatch):
    monkeypatch.setattr(callbacks, "cpu_has_bf16", lambda: False)
    message = emulated_bf16_warning(_trainer(precision="bf16-mixed"))
    assert message is not None and "--trainer.precision 32-true" in message
    assert emulated_bf16_warning(_trainer(precision="32-true")) is None
    assert emulated_bf16_warning(_trainer(precision="bf16-mixed", accelerator=object())) is None
    monkeypatch.setattr(callbacks, "cpu_has_bf16", lambda: True)
    assert emulated_bf16_warning(_trainer(precision="bf16-mixed")) is None
    monkeypatch.setattr(callbacks, "cpu_has_bf16", lambda: None)  # not x86: cannot tell
    assert emulated_bf16_warning(_trainer(precision="bf16-mixed")) is None


def test_cpu_has_bf16_answers_on_x86(monkeypatch):
    monkeypatch.setattr(callbacks.platform, "machine", lambda: "aarch64")
    assert callbacks.cpu_has_bf16() is None
    monkeypatch.setattr(callbacks.platform, "machine", lambda: "x86_64")
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    assert callbacks.cpu_has_bf16() is False
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: True, raising=False)
    assert callbacks.cpu_has_bf16() is True


def test_the_cli_warns_before_a_run_at_emulated_bf16(monkeypatch):
    from lightning_canon.training import cli

    monkeypatch.setattr(callbacks, "cpu_has_bf16", lambda: False)
    monkeypatch.setattr(cli, "claim_run_folder", lambda trainer: None)
    runner = cli.CanonCLI.__new__(cli.CanonCLI)  # only its hook: no parsing, no run
    runner.subcommand = "fit"
    runner.trainer = _trainer(precision="bf16-mixed")
    with pytest.warns(Warning, match="without bf16 instructions"):
        runner.after_instantiate_classes()
