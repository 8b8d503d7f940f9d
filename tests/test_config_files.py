"""``base:`` in a config file: the stack it names, through the real CLI parser and the sweep."""

from __future__ import annotations

import contextlib
import io
import sys

import pytest
import yaml

from lightning_canon.config_files import ConfigBaseError, config_stack, read_config
from lightning_canon.training.cli import main

TINY = """\
seed_everything: 1
trainer:
  max_steps: 7
  log_every_n_steps: 3
model:
  class_path: lightning_canon.training.CanonModule
  init_args:
    net:
      class_path: lightning_canon.models.CanonNet
      init_args:
        backbone:
          class_path: lightning_canon.models.ConvBackbone
          init_args:
            channels: [8, 16]
        mesh_dim: 16
    n_per_edge: 4
    lr: 1.0e-3
data:
  class_path: lightning_canon.data.datamodule.SequenceGroupDataModule
  init_args:
    train_shards: data/x/train-*.tar
    crop_size: 32
"""


@pytest.fixture(autouse=True)
def _argv(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["train.py"])


def resolved(*files) -> dict:
    args = ["fit"]
    for f in files:
        args += ["--config", str(f)]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_info:
        main([*args, "--print_config"])
    assert exit_info.value.code in (0, None), out.getvalue()
    return yaml.safe_load(out.getvalue())


def test_a_diff_is_its_base_then_itself(tmp_path):
    (tmp_path / "runs").mkdir()
    (tmp_path / "base.yaml").write_text(TINY)
    diff = "trainer:\n  max_steps: 9\nmodel:\n  init_args:\n    lr: 2.0e-3\n"
    (tmp_path / "diff.yaml").write_text(diff)
    # The base is named relative to the diff's folder, not the working directory.
    (tmp_path / "runs" / "row.yaml").write_text("base: ../based.yaml\n" + diff)
    (tmp_path / "based.yaml").write_text("# a diff over the tiny base\nbase: base.yaml\n")
    stacked = resolved(tmp_path / "base.yaml", tmp_path / "diff.yaml")
    assert resolved(tmp_path / "runs" / "row.yaml") == stacked
    assert stacked["trainer"]["max_steps"] == 9 and stacked["trainer"]["log_every_n_steps"] == 3
    model = stacked["model"]["init_args"]
    assert model["lr"] == 2e-3 and model["n_per_edge"] == 4  # nested keys merge
    assert model["net"]["init_args"]["backbone"]["init_args"]["channels"] == [8, 16]
    assert "base" not in stacked
    assert [p.name for p in config_stack(tmp_path / "runs" / "row.yaml")] == [
        "base.yaml",
        "based.yaml",
        "row.yaml",
    ]
    # A diff stacked after a based file still overrides it.
    (tmp_path / "late.yaml").write_text("trainer:\n  max_steps: 11\n")
    assert (
        resolved(tmp_path / "runs" / "row.yaml", tmp_path / "late.yaml")["trainer"]["max_steps"]
        == 11
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("base: missing.yaml\n", "missing.yaml is not a file"),
        ("base: [a.yaml]\n", "must name a config file"),
        ("{base: base.yaml, seed_everything: 2}\n", "top-level line of its own"),
        ("base: loop.yaml\n", "cycle"),
    ],
)
def test_a_bad_base_is_one_line_naming_the_file(tmp_path, capsys, text, message):
    (tmp_path / "base.yaml").write_text(TINY)
    (tmp_path / "loop.yaml").write_text(text)
    with pytest.raises(ConfigBaseError, match=message):
        config_stack(tmp_path / "loop.yaml")
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(tmp_path / "loop.yaml"), "--print_config"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err, err


def test_read_config_drops_only_the_base_key(tmp_path):
    (tmp_path / "base.yaml").write_text(TINY)
    (tmp_path / "d.yaml").write_text(
        "# comment\nbase: base.yaml\nmodel:\n  init_args:\n    base_lr: 1\n"
    )
    mapping, base = read_config(tmp_path / "d.yaml")
    assert mapping == {"model": {"init_args": {"base_lr": 1}}}
    assert base == tmp_path / "base.yaml"
    assert read_config(tmp_path / "base.yaml")[1] is None


def test_a_base_with_python_tags_is_refused_without_running_them(tmp_path, capsys):
    marker = tmp_path / "MARKER"
    (tmp_path / "evil.yaml").write_text(f'x: !!python/object/apply:os.system ["touch {marker}"]\n')
    (tmp_path / "diff.yaml").write_text("base: evil.yaml\n")
    with pytest.raises(SystemExit) as exit_info:
        main(["fit", "--config", str(tmp_path / "diff.yaml"), "--print_config"])
    assert exit_info.value.code == 2 and not marker.exists()
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
