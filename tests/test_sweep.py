"""The ablation sweep: dry run, a tiny real two-row run, resume, a failing row, the config files.

The real run stacks a tiny network and a tiny synthetic dataset in ``tmp_path`` onto
``configs/study.yaml`` (as ``tests/training/test_cli.py`` does onto the demo) and trains each
row for 3 steps through the real entry point, in subprocesses.
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from lightning_canon.sweep import TABLE_COLUMNS, main, plan_rows
from lightning_canon.training.cli import main as cli_main
from tests.training.training_helpers import tiny_model_override

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
STUDY = CONFIGS / "study.yaml"
ABLATIONS = sorted((CONFIGS / "ablations").glob("*.yaml"))
MESHES = sorted((CONFIGS / "study").glob("*.yaml"))
ROWS = ["full", "no_pca", "sphere", "no_alignment", "k2", "k1", "mesh_n6", "mesh_n10", "mesh_n14"]


def _tiny(root: Path) -> dict:
    data = root / "data"
    return {
        "trainer": {"log_every_n_steps": 1, "check_val_every_n_epoch": 1000},
        "model": tiny_model_override(),
        "data": {
            "init_args": {
                "train_shards": f"{data}/train-*.tar",
                "val_shards": f"{data}/val-*.tar",
                "mapping_shards": f"{data}/train-*.tar",
                "heldout_shards": f"{data}/heldout-*.tar",
                "groups_per_batch": 2,
                "crop_size": 32,
                "num_workers": 0,
                "epoch_groups": 100,
                "max_eval_groups": 2,
                "synthetic": {
                    "out_dir": str(data),
                    "sequences": 12,
                    "frames_per_sequence": 3,
                    "image_size": 48,
                    "seed": 0,
                    "val_fraction": 0.2,
                    "workers": 1,
                    "progress": False,
                },
            }
        },
    }


def _sweep(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1", WANDB_MODE="disabled")
    return subprocess.run(
        [sys.executable, "-m", "lightning_canon.sweep", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=240,
    )


def test_dry_run_lists_rows_and_exact_commands(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)
    out = tmp_path / "study"
    argv = ["--base", "configs/study.yaml", "--grid", "configs/ablations/", "--out", str(out)]
    assert main([*argv, "--max-steps", "7", "--seed", "3", "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split("]", 1)[1].split(":", 1)[0].strip() for line in lines if line[:1] == "["]
    assert rows == ROWS
    assert not out.exists()  # a dry run writes nothing
    by_row = {r: line for r, line in zip(rows, [x for x in lines if x[:1] == "["], strict=True)}
    for name in ROWS:
        line = by_row[name]
        if name == "mesh_n6":  # the base's own mesh size: the same run as full
            assert "reuses full" in line
            continue
        assert " train.py fit --config configs/study.yaml " in line
        assert "--seed_everything 3 --trainer.max_steps 7" in line
        assert f"--trainer.default_root_dir {out / name}" in line
        folder = "study" if name.startswith("mesh") else "ablations"
        assert (f"--config configs/{folder}/{name}.yaml" in line) == (name != "full")

    # Row selection keeps table order; an unknown row is an error (exit 2).
    assert [r.name for r in plan_rows(STUDY, CONFIGS / "ablations", select=["k1", "full"])] == [
        "full",
        "k1",
    ]
    assert main([*argv, "--rows", "full,nonsense", "--dry-run"]) == 2
    assert "unknown row(s) nonsense" in capsys.readouterr().err


def test_tiny_sweep_writes_table_plot_configs_resumes_and_survives_a_failure(tmp_path):
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text(yaml.safe_dump(_tiny(tmp_path)))
    grid = tmp_path / "grid"
    grid.mkdir()
    (grid / "no_alignment.yaml").write_text((CONFIGS / "ablations/no_alignment.yaml").read_text())
    (grid / "broken.yaml").write_text("model:\n  init_args:\n    mesh: not_a_mesh\n")
    out = tmp_path / "study"
    args = [
        "--base",
        str(STUDY),
        "--grid",
        str(grid),
        "--out",
        str(out),
        "--override",
        str(tiny),
        "--rows",
        "full,broken,no_alignment",
        "--max-steps",
        "3",
        "--seed",
        "0",
        "--eval-limit",
        "2",
        "--mapping-limit",
        "2",
    ]
    proc = _sweep(*args)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 1, log  # one row failed, the others finished
    assert "[3/3] broken: FAILED" in log and "[2/3] no_alignment: done" in log, log
    assert "ETA" in log

    with open(out / "table.csv") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == TABLE_COLUMNS
        lines = list(reader)
    assert [(r["row"], r["split"]) for r in lines] == [
        (row, split) for row in ("full", "no_alignment", "broken") for split in ("val", "heldout")
    ]
    for line in lines:
        if line["row"] == "broken":
            assert line["status"].startswith("failed: training exited with code")
            assert line["acc30"] == ""
            continue
        assert line["status"] == "ok", line
        assert 0.0 <= float(line["acc30"]) <= 1.0 and 0.0 <= float(line["acc15"]) <= 1.0
        assert float(line["median_deg"]) >= 0 and 0 <= float(line["pnp_failure_rate"]) <= 1
        assert int(line["steps"]) == 3 and float(line["train_wall_s"]) > 0
    assert (out / "table.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| no_alignment |" in (out / "summary.md").read_text()
    saved = yaml.safe_load((out / "no_alignment" / "config.yaml").read_text())
    assert saved["model"]["init_args"]["aligner"]["init_args"]["strategy"] == "none"
    assert saved["trainer"]["max_steps"] == 3
    assert (out / "full" / "eval" / "heldout" / "per_category.csv").is_file()

    # --resume skips the finished rows (a failed one would be retried: not repeated here).
    args[args.index("--rows") + 1] = "full,no_alignment"
    proc = _sweep(*args, "--resume")
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log
    assert "[1/2] full: skipped" in log and "[2/2] no_alignment: skipped" in log, log
    assert "preparing data" not in log and "training ..." not in log, log


def test_wandb_sweep_file_names_every_row_and_its_command_parses():
    sweep = yaml.safe_load((CONFIGS / "sweeps" / "ablations.yaml").read_text())
    assert sweep["method"] == "grid" and sweep["program"] == "train.py"
    command = sweep["command"]
    assert command[:3] == ["${env}", "python", "${program}"] and command[-1] == "${args}"
    values = sweep["parameters"]["config"]["values"]
    expected = ["configs/study.yaml"] + [str(p.relative_to(REPO)) for p in ABLATIONS + MESHES]
    assert sorted(values) == sorted(expected)
    assert all((REPO / v).is_file() for v in values)
    # The agent's command for one row, with ${args} expanded as wandb does (--name=value).
    fixed = [
        f"--{name}={spec['value']}" for name, spec in sweep["parameters"].items() if "value" in spec
    ]
    args = [a for a in command[4:-1]] + [f"--config={values[-1]}", *fixed]
    cfg = _resolved(*[a.replace("configs/", f"{CONFIGS}/", 1) for a in args])
    assert cfg["model"]["init_args"]["n_per_edge"] == 14
    assert cfg["trainer"]["logger"][0]["class_path"].endswith("WandbLogger")


def _resolved(*args: str) -> dict:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_info:
        cli_main(["fit", *args, "--print_config"])
    assert exit_info.value.code in (0, None), out.getvalue()
    return yaml.safe_load(out.getvalue())


@pytest.mark.parametrize("diff", [None, *ABLATIONS, *MESHES], ids=lambda p: p and p.stem)
def test_every_diff_parses_stacked_on_the_study_base(diff, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["train.py"])
    args = ["--config", str(STUDY)] + (["--config", str(diff)] if diff else [])
    cfg = _resolved(*args)
    model, data = cfg["model"]["init_args"], cfg["data"]["init_args"]
    n = model["n_per_edge"]
    # Cube and sphere alike: the module sizes the net to its mesh; no row states M.
    assert "num_vertices" not in model["net"]["init_args"]
    name = diff.stem if diff else "full"
    if name.startswith("mesh_n"):
        assert n == int(name.removeprefix("mesh_n"))
    expected = {
        "full": lambda: model["mesh"] == "cube" and data["views_per_group"] == 4,
        "sphere": lambda: model["mesh"] == "sphere",
        "no_pca": lambda: data["pca_alignment"] is False,
        "no_alignment": lambda: model["aligner"]["init_args"]["strategy"] == "none",
        "k2": lambda: data["views_per_group"] == 2,
        "k1": lambda: data["views_per_group"] == 1,
    }
    assert expected.get(name, lambda: True)(), name


@pytest.mark.parametrize("diff", ["ablations/sphere.yaml", "study/mesh_n14.yaml"])
def test_mesh_changing_rows_instantiate(diff, monkeypatch, tmp_path):
    monkeypatch.setattr(sys, "argv", ["train.py"])
    cli = cli_main(
        [
            "--config",
            str(STUDY),
            "--config",
            str(CONFIGS / diff),
            "--trainer.logger",
            "false",
            "--trainer.default_root_dir",
            str(tmp_path),
        ],
        run=False,
    )
    assert cli.model.num_vertices == cli.model.net.num_vertices


def test_frame_agreement_column_reads_the_last_logged_value(tmp_path):
    from lightning_canon.sweep import _last_logged

    run = tmp_path / "full" / "train" / "run"
    run.mkdir(parents=True)
    (run / "metrics.csv").write_text(
        "step,train/loss,val/frame_agree30\n10,1.0,\n499,,0.25\n510,0.9,\n999,,0.5\n"
    )
    assert _last_logged(tmp_path, "full") == 0.5
    assert _last_logged(tmp_path, "missing") is None
    (run / "metrics.csv").write_text("step,train/loss\n10,1.0\n")
    assert _last_logged(tmp_path, "full") is None
