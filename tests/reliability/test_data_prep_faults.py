"""Interrupted data prep gives the same shards on a rerun; data prep never writes outside --out."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest

from data_prep import benchmarks
from data_prep.synthetic import main as synthetic_main
from lightning_canon.data import synthetic
from lightning_canon.data.datamodule import SequenceGroupDataModule
from lightning_canon.data.shards import ShardWriter

REPO = Path(__file__).resolve().parents[2]
ARGS = dict(sequences=14, frames_per_sequence=2, image_size=32, seed=5, shard_size=2)


def _cli(out: Path) -> list[str]:
    cmd = [sys.executable, "-m", "data_prep.synthetic", "--out", str(out), "--no-progress"]
    for name, value in ARGS.items():
        cmd += [f"--{name.replace('_', '-')}", str(value)]
    return cmd


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _env() -> dict:
    return dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic_reference")
    synthetic.generate_dataset(out, progress=False, **ARGS)
    return out


def test_killed_generation_rerun_gives_identical_shards(tmp_path, reference):
    out = tmp_path / "killed"
    proc = subprocess.Popen(_cli(out), cwd=REPO, env=_env(), stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if out.is_dir() and list(out.glob("*.tar")):  # at least one finished shard
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
    proc.stderr.close()
    assert not (out / synthetic.MANIFEST).exists()  # visibly incomplete
    rerun = subprocess.run(_cli(out), cwd=REPO, env=_env(), capture_output=True, timeout=120)
    assert rerun.returncode == 0, rerun.stderr.decode()[-2000:]
    assert _digests(out) == _digests(reference)  # shards and manifest, byte for byte


def test_datamodule_regenerates_an_interrupted_dataset(tmp_path, reference, monkeypatch):
    out = tmp_path / "synth"
    out.mkdir()
    for name in ("train-000000.tar", "train-000001.tar"):  # what a killed run leaves
        (out / name).write_bytes((reference / name).read_bytes())
    (out / "val-000000.tar.partial").write_bytes(b"half a shard")
    dm = SequenceGroupDataModule(
        train_shards=str(out / "train-*.tar"),
        synthetic={"out_dir": str(out), "progress": False, **ARGS},
    )
    dm.prepare_data()
    assert _digests(out) == _digests(reference)
    calls = []
    monkeypatch.setattr(synthetic, "generate_dataset", lambda **kw: calls.append(kw))
    dm.prepare_data()  # complete now: left alone
    assert calls == []


@pytest.mark.parametrize("prefix", ["../escape", "a/b", "/abs", "", ".hidden", "x.tar"])
def test_shard_names_cannot_leave_the_output_folder(tmp_path, prefix):
    with pytest.raises(ValueError, match="shard prefix"):
        ShardWriter(tmp_path / "out", prefix)
    assert not (tmp_path / "escape-000000.tar").exists()


def test_benchmark_converter_refuses_a_hostile_split(tmp_path, monkeypatch):
    adapter = types.SimpleNamespace(entries=lambda root, split: [], split_file="")
    monkeypatch.setattr(benchmarks, "get_adapter", lambda name, **kw: adapter)
    out = tmp_path / "deep" / "out"
    with pytest.raises(ValueError, match="shard prefix"):
        benchmarks.convert("pascal3d", tmp_path, out, split="../../escape", show_progress=False)
    assert not any(p.name.startswith("escape") for p in tmp_path.rglob("*"))


def test_synthetic_generator_takes_no_names_from_outside_its_tables(tmp_path):
    with pytest.raises(ValueError, match="unknown categories"):
        synthetic.generate_dataset(
            tmp_path, sequences=1, frames_per_sequence=1, image_size=8, seed=0,
            categories=["../../evil"], progress=False,
        )  # fmt: skip
    with pytest.raises(SystemExit):
        synthetic_main(["--out", str(tmp_path), "--categories", "../evil"])
    assert not any(tmp_path.parent.glob("evil*"))
