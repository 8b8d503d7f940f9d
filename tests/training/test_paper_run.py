"""configs/paper.yaml end to end on fixture data, through the documented commands.

The sequence of docs/uco3d.md ("From a download to the paper's run"), shrunk: a fake uCO3D tree
(``python -m data_prep.uco3d_fixture``) converted by ``python -m data_prep.uco3d`` (train and val
subsets), a Pascal3D+ fixture in its real on-disk format (``tests/eval/fixtures_benchmarks.py``)
converted by ``python -m data_prep.benchmarks`` (train split for the convention mapping, val split
for the pose metrics), then ``python train.py fit --config configs/paper.yaml`` with only the
hardware, the network size and the schedule overridden: the data sets, validation callbacks and
checkpoint monitor are the paper config's own. Two steps, one validation, CPU, fp32.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from training_helpers import tiny_model_override

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tests" / "eval"))  # importlib mode: reach the benchmark fixtures
from fixtures_benchmarks import write_pascal3d  # noqa: E402


def _run(*args: str, env: dict | None = None, timeout: int = 600) -> subprocess.CompletedProcess:
    proc = subprocess.run(
        [sys.executable, *args],
        cwd=REPO,
        env={**os.environ, **(env or {}), "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, " ".join(args) + "\n" + proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def _overrides(root: Path) -> dict:
    backbone = {
        "class_path": "lightning_canon.models.TinyViTBackbone",
        "init_args": {
            "image_size": 64,
            "patch_size": 8,
            "embed_dim": 16,
            "depth": 2,
            "num_heads": 2,
            "layers": [0, 1, 1, 1],
            "lora_rank": 0,  # the paper's LoRA arguments carry over by name otherwise
            "lora_targets": ["qkv"],
        },
    }
    return {
        "trainer": {
            "accelerator": "cpu",
            "strategy": "auto",
            "devices": 1,
            "precision": "32-true",
            "max_steps": 2,
            "max_epochs": -1,
            "log_every_n_steps": 1,
            "enable_progress_bar": False,
            "enable_model_summary": False,
            "logger": [
                {
                    "class_path": "lightning.pytorch.loggers.CSVLogger",
                    "init_args": {"save_dir": str(root / "runs"), "name": "paper"},
                }
            ],
        },
        "model": tiny_model_override(backbone=backbone, pyramid="vit", mesh_depth=1),
        "data": {
            "init_args": {
                "groups_per_batch": 2,
                "crop_size": 64,
                "num_points": 128,
                "num_workers": 0,
                "shuffle_buffer": 4,
                "epoch_groups": 4,  # two steps per epoch: validation after step 2
            }
        },
    }


@pytest.mark.slow
def test_paper_config_trains_on_uco3d_and_validates_on_pascal3d(tmp_path):
    # uCO3D: fake download -> train-*.tar and val-*.tar (no gt.json: uCO3D has no pose labels).
    uco3d_root, uco3d = tmp_path / "uco3d_download", tmp_path / "uco3d_shards"
    _run(
        "-m",
        "data_prep.uco3d_fixture",
        "--root",
        str(uco3d_root),
        "--sequences",
        "3",
        "--frames",
        "8",
        "--height",
        "90",
        "--width",
        "120",
        "--supersample",
        "1",
        "--no-faults",
    )
    for subset in ("train", "val"):
        _run(
            "-m",
            "data_prep.uco3d",
            "--root",
            str(uco3d_root),
            "--subset",
            subset,
            "--out",
            str(uco3d),
            "--size",
            "96",
            "--groups-per-sequence",
            "2",
            "--points",
            "256",
            "--workers",
            "0",
        )
    assert sorted(p.name.split("-")[0] for p in uco3d.glob("*.tar")) == ["train", "val"]

    # Pascal3D+: the fixture's val image set also listed as the train split.
    pascal_root, pascal = tmp_path / "PASCAL3D+_release1.1", tmp_path / "pascal3d_shards"
    write_pascal3d(pascal_root)
    sets = pascal_root / "Image_sets"
    (sets / "car_imagenet_train.txt").write_text((sets / "car_imagenet_val.txt").read_text())
    for split in ("train", "val"):
        _run(
            "-m",
            "data_prep.benchmarks",
            "pascal3d",
            "--root",
            str(pascal_root),
            "--split",
            split,
            "--out",
            str(pascal / split),
            "--size",
            "96",
        )
        assert list((pascal / split).glob(f"{split}-*.tar"))

    override = tmp_path / "tiny_cpu.yaml"
    override.write_text(yaml.safe_dump(_overrides(tmp_path)))
    env = {
        "UCO3D_SHARDS": str(uco3d),
        "PASCAL3D_SHARDS": str(pascal),
        "DINOV3_WEIGHTS": str(tmp_path / "unused"),  # the paper backbone is overridden
        "WANDB_MODE": "disabled",
        "PYTHONWARNINGS": "ignore",
    }
    _run("train.py", "fit", "--config", "configs/paper.yaml", "--config", str(override), env=env)

    run_dir = tmp_path / "runs" / "paper" / "version_0"
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    logged = {k: v for row in rows for k, v in row.items() if v}
    # Pose metrics from the labelled Pascal3D+ shards, mapping fitted on its train split.
    assert {"val/acc30", "val/mapping_acc30", "val/pnp_ok", "val/acc30/car"} <= set(logged)
    # The label-free measure from the uCO3D val sequences (fixture category names).
    assert "val/view_agree30" in logged
    assert any(k.startswith("val/view_agree30/") for k in logged)
    assert 0.0 <= float(logged["val/view_agree30"]) <= 1.0
    # Frame agreement needs labelled multi-view groups: none here, so it is not logged.
    assert "val/frame_agree30" not in logged
    # No skip flood: no sample of any loader was skipped.
    assert float(logged["data/skipped"]) == 0.0
    # The checkpoint monitor (val/acc30) exists: the best checkpoint is written.
    saved = yaml.safe_load((run_dir / "config.yaml").read_text())
    monitors = [
        c["init_args"].get("monitor")
        for c in saved["trainer"]["callbacks"]
        if c["class_path"].endswith("ModelCheckpoint")
    ]
    assert "val/acc30" in monitors
    best = list((run_dir / "checkpoints").glob("best-step*-acc30*.ckpt"))
    assert len(best) == 1, sorted(p.name for p in (run_dir / "checkpoints").iterdir())
