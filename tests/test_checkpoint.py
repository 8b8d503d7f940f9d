"""``lightning_canon.checkpoint``: a training run's checkpoint carries the crop settings.

A real ``train.py fit`` (tiny network, tiny synthetic world, 32 px crops that no fallback rule
would guess) writes a checkpoint that holds the datamodule's hyperparameters; ``predict`` takes
its crop size from there, with or without the run's ``config.yaml`` beside it. A checkpoint
without them follows the documented fallback (a ViT backbone's ``image_size``, else 64) and
says so, naming ``--crop-size``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "training"))
import inference_helpers  # noqa: E402
from training_helpers import tiny_model_override  # noqa: E402

from lightning_canon import predict  # noqa: E402
from lightning_canon.checkpoint import (  # noqa: E402
    DEFAULT_CROP_PADDING,
    DEFAULT_CROP_SIZE,
    CheckpointError,
    crop_settings,
    load_checkpoint,
)

REPO = Path(__file__).resolve().parents[1]
CROP = 32  # not the default 64, and the tiny network has no ViT image_size to guess from


def _fit_overrides(root: Path) -> dict:
    data = root / "data"
    return {
        "trainer": {
            "max_steps": 2,
            "enable_progress_bar": False,
            "enable_model_summary": False,
            # Validation after every (2-step) epoch: the demo's 1000-step interval is past
            # these shrunk runs.
            "check_val_every_n_epoch": 1,
            "val_check_interval": None,
            "logger": [
                {
                    "class_path": "lightning.pytorch.loggers.CSVLogger",
                    "init_args": {"save_dir": str(root / "runs"), "name": "tiny"},
                }
            ],
        },
        "model": tiny_model_override(mesh_depth=1),
        "data": {
            "init_args": {
                "train_shards": f"{data}/train-*.tar",
                "val_shards": f"{data}/val-*.tar",
                "mapping_shards": f"{data}/train-*.tar",
                "heldout_shards": f"{data}/heldout-*.tar",
                "groups_per_batch": 2,
                "views_per_group": 2,
                "crop_size": CROP,
                "crop_padding": 0.15,
                "num_workers": 0,
                "epoch_groups": 4,
                "max_eval_groups": 2,
                "synthetic": {
                    "out_dir": str(data),
                    "sequences": 8,
                    "frames_per_sequence": 2,
                    "image_size": 48,
                    "seed": 0,
                    "val_fraction": 0.25,
                    "workers": 1,
                    "progress": False,
                },
            }
        },
    }


@pytest.fixture(scope="module")
def fitted(tmp_path_factory) -> Path:
    """The run folder of a 2-step ``train.py fit --config configs/demo.yaml --config tiny``."""
    root = tmp_path_factory.mktemp("fit")
    tiny = root / "tiny.yaml"
    tiny.write_text(yaml.safe_dump(_fit_overrides(root)))
    demo = REPO / "configs" / "demo.yaml"
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1", WANDB_MODE="disabled")
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "train.py"),
            "fit",
            "--config",
            str(demo),
            "--config",
            str(tiny),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    run = root / "runs" / "tiny" / "version_0"
    assert (run / "checkpoints" / "last.ckpt").is_file() and (run / "config.yaml").is_file()
    return run


def _predict(ckpt: Path, image: Path, out: Path, capsys, *extra: str) -> tuple[dict, str]:
    argv = ["--ckpt", str(ckpt), str(image), "--out", str(out), *extra]
    code = predict.main(argv)
    err = capsys.readouterr().err
    assert code in (predict.EXIT_OK, predict.EXIT_NO_POSE), err
    record = json.loads((out / f"{image.stem}.pose.json").read_text())
    return record, err


@pytest.fixture(scope="module")
def image(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("image") / "photo.png"
    rng = np.random.default_rng(0)
    Image.fromarray((rng.random((48, 60, 3)) * 255).astype(np.uint8)).save(path)
    return path


def test_a_fitted_checkpoint_carries_the_datamodule_settings_as_plain_data(fitted):
    ckpt = torch.load(fitted / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    data = ckpt["datamodule_hyper_parameters"]
    assert data["crop_size"] == CROP and data["crop_padding"] == 0.15
    assert data["_class_path"] == "lightning_canon.data.datamodule.SequenceGroupDataModule"
    loaded = load_checkpoint(fitted / "checkpoints" / "last.ckpt")
    assert (loaded.crop_size, loaded.crop_padding, loaded.crop_source) == (CROP, 0.15, "datamodule")
    assert loaded.crop_warning is None and not loaded.trusted


def test_predict_takes_the_crop_size_from_the_checkpoint_not_from_config_yaml(
    fitted, image, tmp_path, capsys
):
    ckpt = fitted / "checkpoints" / "last.ckpt"
    with_config, err = _predict(ckpt, image, tmp_path / "with", capsys)
    assert with_config["crop_size"] == CROP and "warning" not in err
    # A config.yaml that disagrees is not read; nor is its absence noticed.
    (fitted / "config.yaml").write_text(yaml.safe_dump({"data": {"init_args": {"crop_size": 48}}}))
    disagreeing, _ = _predict(ckpt, image, tmp_path / "disagreeing", capsys)
    (fitted / "config.yaml").unlink()
    without_config, err = _predict(ckpt, image, tmp_path / "without", capsys)
    assert "warning" not in err
    assert with_config == disagreeing == without_config


def test_a_checkpoint_without_datamodule_settings_follows_the_fallback_and_warns(
    tmp_path, image, capsys
):
    old = inference_helpers.make_checkpoint(tmp_path / "old", mask_bias=20.0, datamodule=False)
    assert "datamodule_hyper_parameters" not in torch.load(old, weights_only=True)
    loaded = load_checkpoint(old)
    assert (loaded.crop_size, loaded.crop_source) == (DEFAULT_CROP_SIZE, "default")
    assert loaded.crop_padding == DEFAULT_CROP_PADDING
    assert "--crop-size" in loaded.crop_warning
    record, err = _predict(old, image, tmp_path / "guessed", capsys)
    assert record["crop_size"] == DEFAULT_CROP_SIZE
    assert "warning:" in err and "does not record the crop size" in err and "--crop-size" in err
    record, err = _predict(old, image, tmp_path / "given", capsys, "--crop-size", str(CROP))
    assert record["crop_size"] == CROP and "warning" not in err


def _vit_hparams(image_size: int) -> dict:
    backbone = {"class_path": "lightning_canon.models.TinyViTBackbone"}
    backbone["init_args"] = {"image_size": image_size, "patch_size": 8}
    return {
        "net": {
            "class_path": "lightning_canon.models.CanonNet",
            "init_args": {"backbone": backbone},
        }
    }


@pytest.mark.parametrize(
    ("checkpoint", "argument", "expected"),
    [
        ({"datamodule_hyper_parameters": {"crop_size": 48}}, 96, (96, "argument")),
        (
            {
                "datamodule_hyper_parameters": {"crop_size": 48},
                "hyper_parameters": {"crop_size": 80, **_vit_hparams(112)},
            },
            None,
            (48, "datamodule"),
        ),
        ({"hyper_parameters": {"crop_size": 80, **_vit_hparams(112)}}, None, (80, "module")),
        ({"hyper_parameters": _vit_hparams(112)}, None, (112, "backbone")),
        ({"hyper_parameters": {"net": {"init_args": []}}}, None, (DEFAULT_CROP_SIZE, "default")),
        (
            {"datamodule_hyper_parameters": {"crop_size": True}},
            None,
            (DEFAULT_CROP_SIZE, "default"),
        ),
        ({"datamodule_hyper_parameters": "not a dict"}, None, (DEFAULT_CROP_SIZE, "default")),
    ],
    ids=["argument", "datamodule", "module", "backbone", "default", "bool_ignored", "bad_dict"],
)
def test_crop_size_order(checkpoint, argument, expected):
    settings = crop_settings(checkpoint, crop_size=argument)
    assert (settings.size, settings.source) == expected


def test_crop_padding_order():
    both = {
        "datamodule_hyper_parameters": {"crop_padding": 0.2},
        "hyper_parameters": {"crop_padding": 0.3},
    }
    assert crop_settings(both, crop_padding=0.05).padding == 0.05
    assert crop_settings(both).padding == 0.2
    assert crop_settings({"hyper_parameters": {"crop_padding": 0.3}}).padding == 0.3
    assert crop_settings({"datamodule_hyper_parameters": {"crop_padding": "x"}}).padding == 0.1


@pytest.mark.parametrize("size", [4, 10**9])
def test_a_crop_size_the_checkpoint_states_out_of_bounds_is_bad_input(tmp_path, size):
    path = inference_helpers.make_checkpoint(tmp_path / "run")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    ckpt["datamodule_hyper_parameters"]["crop_size"] = size
    torch.save(ckpt, path)
    with pytest.raises(CheckpointError, match=rf"crop size {size} \(datamodule\) is outside"):
        load_checkpoint(path)
