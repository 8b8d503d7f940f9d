"""Bad user input to predict and evaluate beyond ``tests/test_predict.py``'s matrix: a one-line
error and exit code 2, or, for odd but usable input, a normal result."""

from __future__ import annotations

import warnings

import inference_helpers
import numpy as np
import pytest
from lightning.pytorch import Trainer
from PIL import Image
from reliability_helpers import FaultyRegressor, regression_loader

from lightning_canon import evaluate, predict


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad_input")
    files = {"ckpt": inference_helpers.make_checkpoint(root / "run", mask_bias=20.0)}
    rng = np.random.default_rng(0)
    files["image"] = root / "photo.png"
    Image.fromarray((rng.random((40, 50, 3)) * 255).astype(np.uint8)).save(files["image"])
    files["mask_text"] = root / "mask.png"
    files["mask_text"].write_text("not an image")
    files["mask16"] = root / "mask16.png"
    Image.fromarray(np.full((40, 50), 65535, np.uint16)).save(files["mask16"])
    files["mask_rgba"] = root / "mask_rgba.png"
    Image.fromarray(np.full((40, 50, 4), 255, np.uint8), "RGBA").save(files["mask_rgba"])
    files["empty_dir"] = root / "no_images"
    files["empty_dir"].mkdir()
    files["out_file"] = root / "a_file"
    files["out_file"].write_text("x")
    with warnings.catch_warnings():  # a Lightning checkpoint of some other LightningModule
        warnings.simplefilter("ignore")
        trainer = Trainer(
            max_steps=1,
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
        )
        trainer.fit(FaultyRegressor(), regression_loader())
    files["foreign_ckpt"] = root / "regressor.ckpt"
    trainer.save_checkpoint(files["foreign_ckpt"])
    files["data"] = inference_helpers.make_shards(root / "data")
    return root, files


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


PREDICT_BAD = {
    "mask_missing": (["{image}", "--mask", "{root}/none.png"], "mask not found"),
    "mask_not_an_image": (["{image}", "--mask", "{mask_text}"], "not a readable image"),
    "folder_without_images": (["{empty_dir}"], "holds no images"),
    "out_is_a_file": (["{image}", "--out", "{out_file}"], "not a folder"),
    "zero_area_box": (["{image}", "--bbox", "10,10,10,20"], "x2 > x1"),
}


@pytest.mark.parametrize("case", sorted(PREDICT_BAD))
def test_predict_bad_input(world, capsys, case):
    root, files = world
    args, expected = PREDICT_BAD[case]
    names = {k: str(v) for k, v in files.items()} | {"root": str(root)}
    argv = ["--ckpt", names["ckpt"], *[a.format(**names) for a in args]]
    if "--out" not in argv:
        argv += ["--out", str(root / "out")]
    assert predict.main(argv) == predict.EXIT_BAD_INPUT
    assert expected in _one_line(capsys.readouterr().err)


@pytest.mark.parametrize("mask", ["mask16", "mask_rgba"])
def test_predict_accepts_16_bit_and_rgba_masks(world, capsys, mask):
    root, files = world
    argv = ["--ckpt", files["ckpt"], files["image"], "--mask", files[mask], "--out", root / "ok"]
    assert predict.main([str(a) for a in argv]) == predict.EXIT_OK, capsys.readouterr().err


def test_a_checkpoint_of_another_lightning_module_is_bad_input(world, capsys):
    root, files = world
    argv = ["--ckpt", files["foreign_ckpt"], files["image"], "--out", root / "out"]
    assert predict.main([str(a) for a in argv]) == predict.EXIT_BAD_INPUT
    assert "not a lightning_canon" in _one_line(capsys.readouterr().err)
    argv = ["--ckpt", files["foreign_ckpt"], "--data", files["data"], "--out", root / "ev"]
    assert evaluate.main([*map(str, argv), "--no-progress"]) == evaluate.EXIT_BAD_INPUT
    assert "not a lightning_canon" in _one_line(capsys.readouterr().err)
