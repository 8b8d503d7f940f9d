"""The ablation sweep: dry run, a tiny real two-row run, resume, a failing row, the config files.

The real run stacks a tiny network and a tiny synthetic dataset in ``tmp_path`` onto
``configs/study.yaml`` (as ``tests/training/test_cli.py`` does onto the demo) and trains each
row for 3 steps through the real entry point, in subprocesses. The tests of sweeps at several
seeds run in-process with training and evaluation replaced by fakes of known results.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from lightning_canon import sweep
from lightning_canon.sweep import (
    SEED_TABLE_COLUMNS,
    STUDY_RECORD_KEYS,
    TABLE_COLUMNS,
    aggregate,
    main,
    parse_seeds,
    plan_rows,
)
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


@pytest.mark.slow  # about a minute on a slow host; `-m slow` runs it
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
        report = json.loads((out / line["row"] / "eval" / "val" / "summary.json").read_text())
        shared = report["mapping"]["frame_shared30"]
        assert line["frame_shared30"] == ("" if shared is None else str(shared))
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
    seeds = sweep["parameters"]["seed_everything"]["values"]
    assert seeds == [0, 1, 2]  # every row at the seeds of the study's --seeds 0,1,2
    args = [a for a in command[4:-1]] + [f"--config={values[-1]}", f"--seed_everything={seeds[-1]}"]
    args += fixed
    cfg = _resolved(*[a.replace("configs/", f"{CONFIGS}/", 1) for a in args])
    assert cfg["model"]["init_args"]["n_per_edge"] == 14 and cfg["seed_everything"] == 2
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
    assert _last_logged(tmp_path / "full") == 0.5
    assert _last_logged(tmp_path / "missing") is None
    (run / "metrics.csv").write_text("step,train/loss\n10,1.0\n")
    assert _last_logged(tmp_path / "full") is None


# ------------------------------------------------------------------ several seeds, with fakes
# Known results: Acc@30 per (row, seed); median error and frame agreement per seed.
FAKE_ACC30 = {
    ("full", 0): 0.70,
    ("full", 1): 0.62,
    ("full", 2): 0.66,
    ("k1", 0): 0.37,
    ("k1", 1): 0.30,
    ("k1", 2): 0.40,
}
FAKE_MEDIAN = {0: 18.0, 1: 24.0, 2: 21.0}
FAKE_AGREEMENT = {0: 0.875, 1: 0.85, 2: 0.9}
FAKE_SPLIT_OFFSET = {"val": 0.0, "heldout": -0.3}


class FakeRuns:
    """``_train`` and ``_evaluate`` of the sweep, replaced: a training writes what train.py
    would leave (``config.yaml``, ``metrics.csv``) and exits 0 unless told to fail; the
    evaluation returns its copy of :data:`FAKE_ACC30` for the run's row and seed."""

    def __init__(self) -> None:
        self.trained: list[tuple[str, int | None]] = []
        self.fail: set[tuple[str, int | None]] = set()
        self.acc30 = dict(FAKE_ACC30)
        self.median = dict(FAKE_MEDIAN)
        self.agreement = dict(FAKE_AGREEMENT)

    @staticmethod
    def _row_seed(cmd: list[str]) -> tuple[str, int | None]:
        root = Path(cmd[cmd.index("--trainer.default_root_dir") + 1])
        seed = int(cmd[cmd.index("--seed_everything") + 1]) if "--seed_everything" in cmd else None
        return (root.parent.name if root.name.startswith("seed") else root.name), seed

    def train(self, row_dir: Path, settings, cmd: list[str]) -> tuple[int, float]:
        row, seed = self._row_seed(cmd)
        self.trained.append((row, seed))
        row_dir.mkdir(parents=True, exist_ok=True)
        (row_dir / "train.log").write_text("$ " + " ".join(cmd) + "\n")
        if (row, seed) in self.fail:
            return 1, 1.0
        run = row_dir / "train" / "run"
        run.mkdir(parents=True, exist_ok=True)
        (run / "config.yaml").write_text(yaml.safe_dump({"row": row, "seed": seed}))
        agreement = self.agreement[0 if seed is None else seed]
        (run / "metrics.csv").write_text(f"step,val/frame_agree30\n3,{agreement}\n")
        return 0, 10.0 + (seed or 0)

    def evaluate(self, row_dir: Path, settings, config: dict) -> dict:
        seed = 0 if config["seed"] is None else config["seed"]
        acc = self.acc30[config["row"], seed]
        return {
            split: {
                "acc30": acc + offset,
                "acc30_asymmetric": acc + offset - 0.05,
                "acc30_sym0": 1.0 if split == "val" else None,
                "acc30_sym2": None,
                "acc30_sym4": None,
                "category_mean_acc30": acc + offset,
                "median_deg": self.median[seed] - 10 * offset,
                "acc15": (acc + offset) / 2,
                "pnp_failure_rate": 0.0,
                "num_images": 8,
                "global_step": 3,
            }
            for split, offset in FAKE_SPLIT_OFFSET.items()
        }


@pytest.fixture
def fake_runs(monkeypatch) -> FakeRuns:
    fakes = FakeRuns()
    monkeypatch.chdir(REPO)
    monkeypatch.setattr(sweep, "_prepare_data", lambda settings: 0.0)
    monkeypatch.setattr(sweep, "_train", fakes.train)
    monkeypatch.setattr(sweep, "_evaluate", fakes.evaluate)
    return fakes


def _fake_sweep(out: Path, rows: str, *args: str) -> int:
    argv = ["--base", "configs/study.yaml", "--grid", "configs/ablations/", "--out", str(out)]
    return main([*argv, "--rows", rows, *args])


def _csv(path: Path) -> tuple[tuple[str, ...], list[dict[str, str]]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return tuple(reader.fieldnames or ()), list(reader)


def test_seeds_parse_as_a_comma_list():
    assert parse_seeds("0,1,2") == (0, 1, 2)
    assert parse_seeds(" 7 , 3 ") == (7, 3)
    assert parse_seeds("5") == (5,)


@pytest.mark.parametrize(
    "value, message",
    [
        ("", "expected a comma list of seeds"),
        (",", "expected a comma list of seeds"),
        ("0,,1", "empty item in '0,,1'"),
        ("0,a", "'a' is not an integer seed"),
        ("1.5", "'1.5' is not an integer seed"),
        ("-1", "seed -1 is outside 0..4294967295"),
        ("4294967296", "outside 0..4294967295"),
        ("0,1,0", "seed 0 is given twice"),
    ],
)
def test_bad_seeds_are_one_line_and_exit_2(value, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(REPO)
    out = tmp_path / "study"
    assert _fake_sweep(out, "full", f"--seeds={value}", "--dry-run") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: argument --seeds: " in err and message in err, err
    assert not out.exists()


def test_seed_and_seeds_together_are_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(REPO)
    assert _fake_sweep(tmp_path / "s", "full", "--seed", "1", "--seeds", "0,1", "--dry-run") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not allowed with argument" in err, err


def test_dry_run_lists_every_row_at_every_seed(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(REPO)
    out = tmp_path / "headline"
    assert _fake_sweep(out, "full,no_alignment,k1", "--seeds", "0,1,2", "--dry-run") == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x[:1] == "["]
    assert len(lines) == 9
    for i, (seed, row) in enumerate(
        (s, r) for s in (0, 1, 2) for r in ("full", "no_alignment", "k1")
    ):
        assert lines[i].startswith(f"[{i + 1}/9] {row} (seed {seed}): ")
        assert f"--seed_everything {seed} " in lines[i]
        assert f"--trainer.default_root_dir {out / row / f'seed{seed}'} " in lines[i]
    assert not out.exists()


def test_every_row_runs_at_every_seed_in_its_own_folder_and_resumes_per_seed(
    fake_runs, tmp_path, capsys
):
    out = tmp_path / "study"
    fake_runs.fail = {("k1", 2)}
    assert _fake_sweep(out, "full,k1,mesh_n6", "--seeds", "0,1,2") == 1  # one run failed
    # Seed by seed; mesh_n6 (no change to the base) is never trained: it reuses full.
    assert fake_runs.trained == [(r, s) for s in (0, 1, 2) for r in ("full", "k1")]
    for seed in (0, 1, 2):
        for row in ("full", "k1", "mesh_n6"):
            result = json.loads((out / row / f"seed{seed}" / "result.json").read_text())
            assert result["row"] == row and result["seed"] == seed
            assert result["status"] == ("failed" if (row, seed) == ("k1", 2) else "ok")
        alias = json.loads((out / "mesh_n6" / f"seed{seed}" / "result.json").read_text())
        assert alias["same_as"] == "full"
        assert alias["splits"]["val"]["acc30"] == FAKE_ACC30["full", seed]
        assert (out / "mesh_n6" / f"seed{seed}" / "config.yaml").read_text() == (
            out / "full" / f"seed{seed}" / "config.yaml"
        ).read_text()
    assert not (out / "full" / "result.json").exists()
    assert "[6/9] mesh_n6 (seed 1): same run as full" in capsys.readouterr().out

    # --resume: only the failed run is retried.
    fake_runs.trained.clear()
    fake_runs.fail.clear()
    assert _fake_sweep(out, "full,k1,mesh_n6", "--seeds", "0,1,2", "--resume") == 0
    assert fake_runs.trained == [("k1", 2)]
    log = capsys.readouterr().out
    assert "[1/9] full (seed 0): skipped" in log and "[8/9] k1 (seed 2): training" in log

    # A run whose result is gone is run again; one more seed adds its runs only.
    fake_runs.trained.clear()
    (out / "full" / "seed1" / "result.json").unlink()
    assert _fake_sweep(out, "full,k1,mesh_n6", "--seeds", "0,1,2", "--resume") == 0
    assert fake_runs.trained == [("full", 1)]
    fake_runs.trained.clear()
    fake_runs.acc30.update({("full", 3): 0.5, ("k1", 3): 0.2})
    fake_runs.median[3], fake_runs.agreement[3] = 30.0, 0.5
    assert _fake_sweep(out, "full,k1", "--seeds", "0,1,2,3", "--resume") == 0
    assert fake_runs.trained == [("full", 3), ("k1", 3)]


def test_aggregate_gives_mean_std_and_worst_seed():
    def line(seed, acc30, median, status="ok"):
        return {"seed": seed, "status": status, "acc30": acc30, "median_deg": median}

    stats = aggregate(
        [line(0, 0.70, 18.0), line(1, 0.62, 24.0), line(2, 0.66, 21.0), line(3, 0.0, 90.0, "x")]
    )
    assert stats.n == 3  # the failed seed is left out
    assert stats.mean["acc30"] == pytest.approx(0.66)
    assert stats.std["acc30"] == pytest.approx(0.04)  # sample std: sqrt((0.04^2 + 0.04^2) / 2)
    assert (stats.worst["acc30"], stats.worst_seed["acc30"]) == (0.62, 1)  # the lowest accuracy
    assert stats.mean["median_deg"] == pytest.approx(21.0)
    assert stats.std["median_deg"] == pytest.approx(3.0)
    assert (stats.worst["median_deg"], stats.worst_seed["median_deg"]) == (24.0, 1)  # the highest
    assert stats.mean["acc30_sym2"] is None and stats.worst_seed["acc30_sym2"] is None
    single = aggregate([line(5, 0.5, 10.0)])
    assert (single.n, single.mean["acc30"], single.std["acc30"]) == (1, 0.5, None)
    assert single.worst_seed["acc30"] == 5


def test_several_seeds_write_per_seed_and_aggregate_lines_summary_plot_and_study_json(
    fake_runs, tmp_path
):
    out = tmp_path / "headline"
    fake_runs.fail = {("k1", 1)}
    assert _fake_sweep(out, "full,k1", "--seeds", "0,1,2") == 1
    columns, lines = _csv(out / "table.csv")
    assert columns == SEED_TABLE_COLUMNS
    expected = [
        (row, split, stat, seed)
        for row in ("full", "k1")
        for split in ("val", "heldout")
        for stat, seed in [("seed", "0"), ("seed", "1"), ("seed", "2")]
        + [(s, "") for s in sweep.STATS]
    ]
    assert [(ln["row"], ln["split"], ln["stat"], ln["seed"]) for ln in lines] == expected
    by = {(ln["row"], ln["split"], ln["stat"], ln["seed"]): ln for ln in lines}
    full_val = {s: by["full", "val", s, ""] for s in sweep.STATS}
    assert float(full_val["mean"]["acc30"]) == pytest.approx(0.66)
    assert float(full_val["std"]["acc30"]) == pytest.approx(0.04)
    assert float(full_val["worst"]["acc30"]) == pytest.approx(0.62)
    assert float(full_val["worst"]["median_deg"]) == pytest.approx(24.0)
    assert float(full_val["mean"]["frame_agree30"]) == pytest.approx(0.875)
    assert full_val["mean"]["n_seeds"] == "3" and full_val["mean"]["status"] == "ok"
    assert full_val["mean"]["num_images"] == "8" and full_val["mean"]["steps"] == "3"
    held = by["full", "heldout", "mean", ""]
    assert float(held["acc30"]) == pytest.approx(0.36) and held["acc30_sym0"] == ""
    k1 = {s: by["k1", "val", s, ""] for s in sweep.STATS}  # seed 1 failed: seeds 0 and 2
    assert k1["mean"]["n_seeds"] == "2" and k1["mean"]["status"] == "failed at seed 1"
    assert float(k1["mean"]["acc30"]) == pytest.approx(0.385)
    assert float(k1["worst"]["acc30"]) == pytest.approx(0.37)
    assert by["k1", "val", "seed", "1"]["status"].startswith("failed: training exited")

    summary = (out / "summary.md").read_text()
    assert "seeds = 0, 1, 2." in summary
    assert "| full | 3/3 | 66.0 \u00b1 4.0% (worst 62.0%, seed 1) |" in summary
    assert "21.0 \u00b1 3.0 deg (worst 24.0 deg, seed 1)" in summary
    assert "| k1 | 2/3 | 38.5 \u00b1 2.1% (worst 37.0%, seed 0) |" in summary
    assert "| full | 1 | 62.0% |" in summary  # the per-seed table
    assert (out / "table.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    records = json.loads((out / "study.json").read_text())
    assert [(r["row"], r["seed"], r["split"]) for r in records] == [
        (row, seed, split)
        for row in ("full", "k1")
        for seed in (0, 1, 2)
        for split in ("val", "heldout")
    ]
    assert all(tuple(r) == STUDY_RECORD_KEYS for r in records)
    first = records[0]
    assert first == {
        "row": "full",
        "seed": 0,
        "split": "val",
        "acc30": 0.70,
        "acc30_asymmetric": pytest.approx(0.65),
        "median_deg": 18.0,
        "frame_agree30": 0.875,
    }
    assert records[1]["acc30"] == pytest.approx(0.40) and records[1]["median_deg"] == 21.0
    failed = [r for r in records if (r["row"], r["seed"]) == ("k1", 1)]
    assert all(r[k] is None for r in failed for k in STUDY_RECORD_KEYS[3:])
    settings = json.loads((out / "sweep.json").read_text())
    assert settings["seeds"] == [0, 1, 2] and settings["seed"] is None
    assert [(r["row"], r["seed"]) for r in settings["rows"]] == [
        (row, seed) for row in ("full", "k1") for seed in (0, 1, 2)
    ]


def test_resume_fills_frame_shared_from_the_stored_mapping_of_runs_evaluated_before_it(
    fake_runs, tmp_path
):
    out = tmp_path / "study"
    assert _fake_sweep(out, "full,k1", "--seed", "0") == 0
    _, lines = _csv(out / "table.csv")
    assert {ln["frame_shared30"] for ln in lines} == {""}  # the fake reports have no mapping
    # The stored reports' mappings: car on the pooled frame, chair 90 deg off it, the table
    # (4-fold) a quarter turn off it, i.e. on it.
    quarter = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]  # 90 deg about x
    turn = [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]  # 90 deg about y
    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    mapping = {
        "global_B": eye,
        "categories": {
            "car": {"B": eye, "symmetry_class": 1},
            "chair": {"B": quarter, "symmetry_class": 1},
            "table": {"B": turn, "symmetry_class": 4},
        },
    }
    for row in ("full", "k1"):
        report = out / row / "eval" / "val" / "summary.json"
        report.parent.mkdir(parents=True)
        report.write_text(json.dumps({"mapping": mapping}))
    assert _fake_sweep(out, "full,k1", "--seed", "0", "--resume") == 0
    assert fake_runs.trained == [("full", 0), ("k1", 0)]  # nothing trained again
    _, lines = _csv(out / "table.csv")
    assert [float(ln["frame_shared30"]) for ln in lines] == [0.5] * 4
    assert "| 50.0% |" in (out / "summary.md").read_text()


@pytest.mark.parametrize("seed_args", [["--seed", "4"], ["--seeds", "4"], []])
def test_one_seed_keeps_the_one_seed_layout_and_table(fake_runs, tmp_path, seed_args):
    fake_runs.acc30.update({("full", 4): 0.6, ("k1", 4): 0.3})
    fake_runs.median[4], fake_runs.agreement[4] = 20.0, 0.8
    out = tmp_path / "study"
    assert _fake_sweep(out, "full,k1,mesh_n6", *seed_args) == 0
    seed = 4 if seed_args else None
    assert fake_runs.trained == [("full", seed), ("k1", seed)]
    for row in ("full", "k1", "mesh_n6"):
        assert (out / row / "result.json").is_file() and (out / row / "config.yaml").is_file()
        assert not list((out / row).glob("seed*"))
    columns, lines = _csv(out / "table.csv")
    assert columns == TABLE_COLUMNS
    assert [(ln["row"], ln["split"]) for ln in lines] == [
        (row, split) for row in ("full", "k1", "mesh_n6") for split in ("val", "heldout")
    ]
    summary = (out / "summary.md").read_text()
    assert "\u00b1" not in summary and "Per seed" not in summary
    assert "| full | 60.0% |" in summary if seed else "| full | 70.0% |" in summary
    base_seed = sweep._load_yaml(STUDY)["seed_everything"]
    records = json.loads((out / "study.json").read_text())
    assert {r["seed"] for r in records} == {seed if seed is not None else base_seed}
    assert len(records) == 6 and records[4]["row"] == "mesh_n6"
    settings = json.loads((out / "sweep.json").read_text())
    assert settings["seed"] == seed and settings["seeds"] == [seed]


def test_jobs_run_trainings_at_once_and_write_what_one_job_writes(
    fake_runs, tmp_path, capsys, monkeypatch
):
    """--jobs 2: two fake trainings overlap (each waits until the other has started), the
    evaluations never do, and every output equals that of the sequential sweep."""
    both_started = threading.Barrier(2, timeout=20)
    lock, evaluating, overlapped = threading.Lock(), [0], []

    def train(row_dir, settings, cmd):
        if settings.jobs > 1 and FakeRuns._row_seed(cmd)[1] == 0:
            both_started.wait()  # full and k1 at seed 0 train at the same time, or this times out
        return fake_runs.train(row_dir, settings, cmd)

    def evaluate(row_dir, settings, config):
        with lock:
            evaluating[0] += 1
            overlapped.append(evaluating[0] > 1)
        time.sleep(0.05)
        with lock:
            evaluating[0] -= 1
        return fake_runs.evaluate(row_dir, settings, config)

    monkeypatch.setattr(sweep, "_train", train)
    monkeypatch.setattr(sweep, "_evaluate", evaluate)
    outs = {jobs: tmp_path / f"jobs{jobs}" for jobs in ("1", "2")}
    for jobs, out in outs.items():
        assert _fake_sweep(out, "full,k1,mesh_n6", "--seeds", "0,1", "--jobs", jobs) == 0
        log = capsys.readouterr().out
        # Progress in table order, whichever training finished first.
        done = [x.split(":")[0] for x in log.splitlines() if x.startswith("[") and "done" in x]
        assert done == [
            f"[{i}/6] {r} (seed {s})"
            for i, r, s in ((1, "full", 0), (2, "k1", 0), (4, "full", 1), (5, "k1", 1))
        ], log
    assert len(overlapped) == 8 and not any(overlapped)

    def same(jobs: str, name: str) -> object:  # measured times and the folder aside
        if name.endswith(".csv"):
            return [
                {k: v for k, v in x.items() if "wall" not in k} for x in _csv(outs[jobs] / name)[1]
            ]
        text = (outs[jobs] / name).read_text().replace(str(outs[jobs]), "OUT")
        return [x for x in text.splitlines() if "Wall time" not in x]

    for name in ("table.csv", "study.json", "summary.md"):
        assert same("1", name) == same("2", name), name
    for row in ("full", "k1", "mesh_n6"):
        for seed in (0, 1):
            one, two = (
                json.loads((outs[j] / row / f"seed{seed}" / "result.json").read_text())
                for j in ("1", "2")
            )
            varies = ("command", "eval_wall_s")  # the output folder; a measured time
            assert {k: v for k, v in one.items() if k not in varies} == {
                k: v for k, v in two.items() if k not in varies
            }


def test_an_interrupted_sweep_stops_every_training_it_started(tmp_path, monkeypatch):
    """Ctrl-C while two trainings run (--jobs 2): both process groups are stopped, the third
    run never starts and no run is recorded."""
    monkeypatch.chdir(REPO)
    monkeypatch.setattr(sweep, "_prepare_data", lambda settings: 0.0)
    started = []
    real_popen = subprocess.Popen

    def popen(cmd, **kwargs):  # a training that would not end on its own
        proc = real_popen([sys.executable, "-c", "import time; time.sleep(600)"], **kwargs)
        started.append(proc)
        return proc

    def say(message):  # the user presses Ctrl-C once both trainings run
        if message.startswith("[1/3] full: training"):
            deadline = time.monotonic() + 20
            while len(started) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
            raise KeyboardInterrupt

    monkeypatch.setattr(sweep.subprocess, "Popen", popen)
    monkeypatch.setattr(sweep, "_say", say)
    out = tmp_path / "study"
    rows = sweep.plan_rows(STUDY, CONFIGS / "ablations", None, [], ["full", "k1", "no_pca"])
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(rows, sweep.SweepSettings(base=STUDY, out=out, jobs=2))
    assert len(started) == 2
    for proc in started:
        assert proc.wait(timeout=20) == -signal.SIGTERM
    time.sleep(0.5)  # the pool's threads see their trainings end
    assert len(started) == 2  # no_pca never started
    assert not list(out.glob("*/result.json"))


@pytest.mark.parametrize(
    "value, message", [("0", "must be >= 1, got 0"), ("x", "expected a positive integer, got 'x'")]
)
def test_bad_jobs_are_one_line_and_exit_2(value, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(REPO)
    out = tmp_path / "study"
    assert _fake_sweep(out, "full", "--jobs", value, "--dry-run") == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error: argument --jobs: " in err and message in err, err
    assert not out.exists()
