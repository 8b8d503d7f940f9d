"""Multi-node launch: what Lightning reads from srun and torchrun, and the Slurm script.

The environments are the variables srun and torchrun set for one task (global rank 5 of 2 nodes x
4 GPUs, on the second node); the Trainer is built on CPU with the devices and num_nodes that
configs/trainer/multinode.yaml resolves to. Nothing is launched.
"""

from __future__ import annotations

import contextlib
import io
import re
import shlex
import subprocess
import sys
from pathlib import Path

import lightning as L
import pytest
import yaml
from lightning.fabric.plugins.environments import SLURMEnvironment, TorchElasticEnvironment
from lightning.fabric.utilities.rank_zero import rank_zero_only as fabric_rank_zero_only
from lightning.pytorch.utilities.rank_zero import rank_zero_only as pl_rank_zero_only

from lightning_canon.training.cli import main

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "slurm_train.sh"

SLURM_TASK = {  # srun, task 5 of --nodes=2 --ntasks-per-node=4
    "SLURM_NTASKS": "8",
    "SLURM_NTASKS_PER_NODE": "4",
    "SLURM_NNODES": "2",
    "SLURM_JOB_NUM_NODES": "2",
    "SLURM_JOB_NAME": "canon-paper",
    "SLURM_JOB_ID": "4242",
    "SLURM_NODELIST": "gpu[017-018]",
    "SLURM_PROCID": "5",
    "SLURM_LOCALID": "1",
    "SLURM_NODEID": "1",
}
TORCHRUN_TASK = {  # torchrun --nnodes 2 --nproc-per-node 4, worker 1 of the second node
    "TORCHELASTIC_RUN_ID": "canon-paper",
    "RANK": "5",
    "LOCAL_RANK": "1",
    "GROUP_RANK": "1",
    "LOCAL_WORLD_SIZE": "4",
    "WORLD_SIZE": "8",
    "MASTER_ADDR": "gpu017",
    "MASTER_PORT": "29500",
}


@pytest.fixture
def clean_env(monkeypatch):
    for name in [*SLURM_TASK, *TORCHRUN_TASK, "NUM_NODES"]:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("DINOV3_WEIGHTS", "/path/to/dinov3-vitl16")
    monkeypatch.setattr(sys, "argv", ["train.py"])
    # a trainer built for rank 5 sets the process-wide rank of rank_zero_only: restore it after
    for rank_zero in {fabric_rank_zero_only, pl_rank_zero_only}:
        monkeypatch.setattr(rank_zero, "rank", getattr(rank_zero, "rank", 0), raising=False)
    return monkeypatch


def multinode_trainer_config() -> dict:
    """``trainer`` of paper.yaml + trainer/multinode.yaml, resolved by the project's CLI."""
    args = ["fit", "--config", str(ROOT / "configs/paper.yaml")]
    args += ["--config", str(ROOT / "configs/trainer/multinode.yaml"), "--print_config"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code in (0, None), out.getvalue()
    return yaml.safe_load(out.getvalue())["trainer"]


def cpu_trainer(cfg: dict) -> L.Trainer:
    return L.Trainer(
        accelerator="cpu",  # the config's gpu, on this machine
        strategy=cfg["strategy"],
        devices=cfg["devices"],
        num_nodes=cfg["num_nodes"],
        logger=False,
        enable_checkpointing=False,
    )


def test_num_nodes_comes_from_the_environment(clean_env):
    assert multinode_trainer_config()["num_nodes"] == 2
    clean_env.setenv("NUM_NODES", "6")
    cfg = multinode_trainer_config()
    assert cfg["num_nodes"] == 6 and cfg["devices"] == 4 and cfg["strategy"] == "ddp"


def test_lightning_reads_the_slurm_task(clean_env):
    for name, value in SLURM_TASK.items():
        clean_env.setenv(name, value)
    clean_env.setenv("NUM_NODES", SLURM_TASK["SLURM_JOB_NUM_NODES"])  # as the script exports
    trainer = cpu_trainer(multinode_trainer_config())
    env = trainer.strategy.cluster_environment
    assert isinstance(env, SLURMEnvironment)
    assert (trainer.global_rank, trainer.local_rank, trainer.node_rank) == (5, 1, 1)
    assert trainer.world_size == 8 and trainer.num_nodes == 2
    assert env.main_address == "gpu017"  # the first node of the allocation
    env.validate_settings(num_devices=4, num_nodes=2)
    # a node count other than the allocation's is refused before training
    with pytest.raises(ValueError, match="num_nodes=3"):
        env.validate_settings(num_devices=4, num_nodes=3)


def test_lightning_reads_the_torchrun_task(clean_env):
    for name, value in TORCHRUN_TASK.items():
        clean_env.setenv(name, value)
    clean_env.setenv("NUM_NODES", "2")
    trainer = cpu_trainer(multinode_trainer_config())
    env = trainer.strategy.cluster_environment
    assert isinstance(env, TorchElasticEnvironment)
    assert (trainer.global_rank, trainer.local_rank, trainer.node_rank) == (5, 1, 1)
    assert trainer.world_size == 8
    assert (env.main_address, env.main_port) == ("gpu017", 29500)
    env.validate_settings(num_devices=4, num_nodes=2)
    with pytest.raises(ValueError, match="does not match the world size"):
        env.validate_settings(num_devices=4, num_nodes=3)


def test_torchrun_inside_a_slurm_allocation_is_torchelastic(clean_env):
    for name, value in {**SLURM_TASK, **TORCHRUN_TASK}.items():
        clean_env.setenv(name, value)
    clean_env.setenv("NUM_NODES", "2")
    trainer = cpu_trainer(multinode_trainer_config())
    assert isinstance(trainer.strategy.cluster_environment, TorchElasticEnvironment)


def sbatch_options(text: str) -> dict[str, str]:
    return dict(re.findall(r"^#SBATCH --([\w-]+)=(\S+)", text, flags=re.M))


def test_slurm_script_matches_the_multinode_config(clean_env):
    text = SCRIPT.read_text()
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)
    opts = sbatch_options(text)
    cfg = multinode_trainer_config()
    assert int(opts["ntasks-per-node"]) == int(opts["gpus-per-node"]) == cfg["devices"]
    assert "nodes" in opts
    (srun,) = [line for line in text.splitlines() if line.startswith("srun ")]
    words = shlex.split(srun)
    assert words[:4] == ["srun", "python", "train.py", "fit"]
    configs = [words[i + 1] for i, w in enumerate(words) if w == "--config"]
    assert configs == ["configs/paper.yaml", "configs/trainer/multinode.yaml"]
    assert all((ROOT / c).is_file() for c in configs)
    assert re.search(r"^export NUM_NODES=.*SLURM_JOB_NUM_NODES", text, flags=re.M)


def test_slurm_script_refuses_to_run_without_its_inputs(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    proc = subprocess.run(
        ["bash", str(SCRIPT)], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert proc.returncode != 0 and "DINOV3_WEIGHTS" in proc.stderr
    env |= {"DINOV3_WEIGHTS": "w", "UCO3D_SHARDS": "u", "PASCAL3D_SHARDS": "p"}
    proc = subprocess.run(
        ["bash", str(SCRIPT)], env=env, capture_output=True, text=True, cwd=tmp_path
    )
    assert proc.returncode != 0 and "run under sbatch" in proc.stderr
