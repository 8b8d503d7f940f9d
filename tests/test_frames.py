"""``python -m lightning_canon.frames``: the picture and its JSON, and one-line errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import inference_helpers  # noqa: E402

from lightning_canon import frames  # noqa: E402
from lightning_canon.command_line import EXIT_BAD_INPUT, EXIT_OK  # noqa: E402


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("frames")
    ckpt = inference_helpers.make_checkpoint(root / "run", mask_bias=20.0)
    data = inference_helpers.make_shards(root / "data", sequences=16, frames=3)
    return ckpt, data


def test_command_writes_the_picture_and_the_json(world, tmp_path, capsys):
    ckpt, data = world
    out = tmp_path / "figs" / "frames.png"
    code = frames.main(["--ckpt", str(ckpt), "--data", str(data), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == EXIT_OK, captured.err
    assert out.is_file()
    report = json.loads(out.with_suffix(".json").read_text())
    assert all("train-" in s for s in report["shards"])
    assert report["sequences"] == sum(r["sequences"] for r in report["per_category"].values())
    for rec in report["per_category"].values():
        assert sum(rec["mode_sizes"]) == rec["sequences"]
        assert rec["num_modes"] == len(rec["mode_sizes"])
    assert "mode(s)" in captured.out


def test_categories_outside_the_runs_train_categories_are_marked_held_out(world, tmp_path, capsys):
    import torch

    ckpt, data = world
    saved = torch.load(ckpt, map_location="cpu", weights_only=False)
    out = tmp_path / "all.png"
    assert frames.main(["--ckpt", str(ckpt), "--data", str(data), "--out", str(out)]) == EXIT_OK
    everything = json.loads(out.with_suffix(".json").read_text())
    names = sorted(everything["per_category"])
    assert len(names) >= 2 and everything["heldout"] == []  # no train_categories: none held out
    saved["datamodule_hyper_parameters"]["train_categories"] = names[:1]
    restricted = tmp_path / "restricted.ckpt"
    torch.save(saved, restricted)
    out = tmp_path / "restricted.png"
    capsys.readouterr()
    assert frames.main(["--ckpt", str(restricted), "--data", str(data), "--out", str(out)]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["heldout"] == names[1:]
    assert [report["per_category"][n]["heldout"] for n in names] == [False] + [True] * (
        len(names) - 1
    )
    assert f"{names[1]} (held out)" in capsys.readouterr().out
    # --heldout names them whatever the checkpoint says
    out = tmp_path / "named.png"
    argv = ["--ckpt", str(ckpt), "--data", str(data), "--out", str(out), "--heldout", names[0]]
    assert frames.main(argv) == EXIT_OK
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["heldout"] == names[:1]
    means = report["mean_agreement"]
    per = report["per_category"]
    assert means["heldout"] == per[names[0]]["agreement"]


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_bad_inputs_give_one_line_and_exit_2(world, tmp_path, capsys):
    ckpt, data = world
    out = ["--out", str(tmp_path / "f.png")]
    cases = [
        (["--ckpt", str(tmp_path / "missing.ckpt"), "--data", str(data), *out], "not found"),
        (["--ckpt", str(ckpt), "--data", str(tmp_path / "none-*.tar"), *out], "matches no"),
        (["--ckpt", str(ckpt), "--data", str(data), "--limit", "0", *out], "--limit"),
        (["--ckpt", str(ckpt), "--data", str(data), "--out", str(tmp_path / "f.jpg")], ".png"),
        (["--data", str(data), *out], "--ckpt"),
        (["--ckpt", str(ckpt), "--data", str(data), "--heldout", "unicorn", *out], "unicorn"),
    ]
    for argv, expected in cases:
        code = frames.main(argv)
        err = capsys.readouterr().err
        assert code == EXIT_BAD_INPUT, (argv, err)
        assert expected in _one_line(err), (argv, err)


def test_a_loaded_module_aligns_at_the_step_of_its_checkpoint(world, tmp_path):
    import torch

    from lightning_canon.checkpoint import load_checkpoint

    ckpt, _ = world
    saved = torch.load(ckpt, map_location="cpu", weights_only=False)
    saved["global_step"] = 1234
    path = tmp_path / "step.ckpt"
    torch.save(saved, path)
    module = load_checkpoint(path).module
    assert module.alignment_step == 1234  # no trainer: the aligner runs as at step 1234
