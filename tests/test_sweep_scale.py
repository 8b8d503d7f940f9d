"""The data-scale study: its rows (configs/scale/ over configs/study_transfer.yaml), the dry run,
and the scale and per-category tables from a sweep whose training and evaluation are fakes of
known results."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml

from lightning_canon import sweep
from lightning_canon.data.procedural import WORLDS
from lightning_canon.sweep import (
    CONTROL_COLUMNS,
    SCALE_COLUMNS,
    STUDY_RECORD_KEYS,
    control_lines,
    main,
    scale_lines,
    training_categories,
)

REPO = Path(__file__).resolve().parents[1]
BASE = "configs/study_transfer.yaml"
GRID = "configs/scale/"
TRAINING = WORLDS["transfer"].training
SCALE_ROWS = ["scale_n02", "scale_n05", "scale_n10", "scale_n20"]
SINGLE_ROWS = ["single_airplane", "single_car", "single_chair", "single_mug"]


def _categories_of(diff: Path) -> list[str]:
    return yaml.safe_load(diff.read_text())["data"]["init_args"]["train_categories"]


def test_scale_rows_train_on_the_first_categories_and_single_rows_on_one():
    files = {p.stem: p for p in (REPO / GRID).glob("*.yaml")}
    assert sorted(files) == SCALE_ROWS + SINGLE_ROWS
    for row in SCALE_ROWS:
        n = int(row.removeprefix("scale_n"))
        assert _categories_of(files[row]) == list(TRAINING[:n])
    for row in SINGLE_ROWS:
        assert _categories_of(files[row]) == [row.removeprefix("single_")]
    study = sweep._load_yaml(REPO / BASE)["data"]["init_args"]
    assert study["synthetic"]["world"] == "transfer" and study["synthetic"]["shard_by_category"]
    assert study["train_categories"] == list(TRAINING)  # the full row, in the world's order
    # The curriculum: the first 10 categories, then 16, then all; rows of at most 10 are
    # unchanged by it.
    assert study["category_schedule"] == [[0, 10], [2300, 16], [3150, None]]
    # The in-training frame check runs at the last step, whose checkpoint is evaluated.
    config = sweep._load_yaml(REPO / BASE)
    steps_per_epoch = study["epoch_groups"] // study["groups_per_batch"]
    trainer = config["trainer"]
    assert trainer["check_val_every_n_epoch"] * steps_per_epoch == trainer["max_steps"]


def test_dry_run_lists_the_scale_and_control_rows(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(REPO)
    out = tmp_path / "transfer"
    assert main(["--base", BASE, "--grid", GRID, "--out", str(out), "--dry-run"]) == 0
    lines = [x for x in capsys.readouterr().out.splitlines() if x[:1] == "["]
    rows = [line.split("]", 1)[1].split(":", 1)[0].strip() for line in lines]
    assert rows == ["full", *SCALE_ROWS, *SINGLE_ROWS]
    for row, line in zip(rows, lines, strict=True):
        assert f" train.py fit --config {BASE} " in line
        assert (f"--config configs/scale/{row}.yaml" in line) == (row != "full")
        assert f"--trainer.default_root_dir {out / row}" in line
    assert not out.exists()


# ------------------------------------------------------------------------------- with fakes
# Known results: held-out-category Acc@30 rises with the number of categories; on its own
# category a per-category model scores SINGLE, the agnostic ones 0.6 + 0.01 n.
HELDOUT = {"full": 0.5, "scale_n02": 0.1, "scale_n05": 0.2, "scale_n10": 0.3, "scale_n20": 0.4}
SINGLE = {"car": 0.8, "chair": 0.55}


class FakeScaleRuns:
    """A training leaves the config.yaml train.py would (its data block naming the row's
    training categories, or the world's training shards for ``full``) and a metrics.csv; the
    evaluation returns per-category numbers that depend on the row."""

    def __init__(self, shards: Path) -> None:
        self.shards = shards
        self.trained: list[str] = []

    def train(self, row_dir: Path, settings, cmd: list[str]) -> tuple[int, float]:
        configs = [Path(cmd[i + 1]) for i, a in enumerate(cmd) if a == "--config"]
        data = {"train_shards": f"{self.shards}/train-*.tar"}
        for config in configs[1:]:
            data.update(yaml.safe_load(config.read_text())["data"]["init_args"])
        row = row_dir.name
        self.trained.append(row)
        run = row_dir / "train" / "run"
        run.mkdir(parents=True, exist_ok=True)
        (row_dir / "train.log").write_text("fake\n")
        (run / "config.yaml").write_text(yaml.safe_dump({"row": row, "data": {"init_args": data}}))
        (run / "metrics.csv").write_text("step,val/frame_agree30\n3,0.9\n")
        return 0, 5.0

    def evaluate(self, row_dir: Path, settings, config: dict) -> dict:
        row = config["row"]
        categories = training_categories(config)
        n = len(categories)
        per_category = {
            c: {"acc30": SINGLE[c] if n == 1 else 0.6 + 0.01 * n, "median_deg": 20.0 - n}
            for c in categories
        }
        heldout = HELDOUT.get(row, 0.05)
        split = {
            "acc30_sym0": None,
            "acc30_sym2": None,
            "acc30_sym4": None,
            "acc15": 0.1,
            "pnp_failure_rate": 0.0,
            "num_images": 8,
            "global_step": 3,
        }
        return {
            "val": {
                **split,
                "acc30": 0.6 + 0.01 * n,
                "acc30_asymmetric": 0.6,
                "category_mean_acc30": 0.6,
                "median_deg": 20.0 - n,
                "per_category": per_category,
            },
            "heldout": {
                **split,
                "acc30": heldout,
                "acc30_asymmetric": heldout - 0.05,
                "category_mean_acc30": heldout,
                "median_deg": 90.0 - 100 * heldout,
                "per_category": {},
            },
        }


def _fake_world(tmp_path: Path) -> Path:
    """Empty training shards, one per category, and the manifest that names them."""
    shards = tmp_path / "world"
    shards.mkdir()
    for c in TRAINING:
        (shards / f"train-{c}-000000.tar").write_bytes(b"")
    (shards / "manifest.json").write_text(
        json.dumps(
            {
                "categories": list(WORLDS["transfer"].categories),
                "splits": {"train": {"categories": dict.fromkeys(sorted(TRAINING), 9)}},
            }
        )
    )
    return shards


@pytest.fixture
def fake_scale(monkeypatch, tmp_path) -> FakeScaleRuns:
    fakes = FakeScaleRuns(_fake_world(tmp_path))
    monkeypatch.chdir(REPO)
    monkeypatch.setattr(sweep, "_prepare_data", lambda settings: 0.0)
    monkeypatch.setattr(sweep, "_train", fakes.train)
    monkeypatch.setattr(sweep, "_evaluate", fakes.evaluate)
    return fakes


def _csv(path: Path) -> tuple[tuple[str, ...], list[dict[str, str]]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return tuple(reader.fieldnames or ()), list(reader)


def test_scale_and_control_tables_from_known_results(fake_scale, tmp_path):
    out = tmp_path / "transfer"
    rows = "full,scale_n02,scale_n05,scale_n10,scale_n20,single_car,single_chair"
    assert main(["--base", BASE, "--grid", GRID, "--out", str(out), "--rows", rows]) == 0
    assert fake_scale.trained == rows.split(",")

    columns, scale = _csv(out / "scale.csv")
    assert columns == SCALE_COLUMNS
    assert [(line["row"], int(line["n_categories"])) for line in scale] == [
        ("single_car", 1),
        ("single_chair", 1),
        ("scale_n02", 2),
        ("scale_n05", 5),
        ("scale_n10", 10),
        ("scale_n20", 20),
        ("full", 22),
    ]
    assert [float(line["heldout_acc30"]) for line in scale[2:]] == [0.1, 0.2, 0.3, 0.4, 0.5]
    assert scale[-1]["categories"].split() == list(TRAINING)
    assert (out / "scale.png").stat().st_size > 0

    columns, control = _csv(out / "control.csv")
    assert columns == CONTROL_COLUMNS
    assert [line["category"] for line in control] == ["car", "chair"]
    for line in control:
        assert line["single_row"] == f"single_{line['category']}"
        assert line["agnostic_row"] == "full" and line["agnostic_n_categories"] == "22"
        assert float(line["single_acc30"]) == SINGLE[line["category"]]
        assert float(line["agnostic_acc30"]) == pytest.approx(0.82)
        assert float(line["difference"]) == pytest.approx(0.82 - SINGLE[line["category"]])
        assert float(line["agnostic_heldout_acc30"]) == 0.5

    summary = (out / "summary.md").read_text()
    assert "## Data scale" in summary and "## Per-category control" in summary
    assert "| scale_n05 | 5 | 1 | 20.0% |" in summary
    assert "| car | 0 | 80.0% | 82.0% (full) | +2.0 points |" in summary
    records = json.loads((out / "study.json").read_text())
    assert all(tuple(r) == STUDY_RECORD_KEYS for r in records)
    assert {(r["row"], r["split"]) for r in records} == {
        (row, split) for row in rows.split(",") for split in ("val", "heldout")
    }


def test_lines_without_categories_or_single_rows_write_no_extra_tables(fake_scale, tmp_path):
    out = tmp_path / "only_full"
    assert main(["--base", BASE, "--grid", GRID, "--out", str(out), "--rows", "full"]) == 0
    assert not (out / "scale.csv").exists() and not (out / "control.csv").exists()
    assert "## Data scale" not in (out / "summary.md").read_text()


def test_control_pairs_each_single_run_with_the_widest_run_at_its_seed():
    def run(row, categories, seed, acc, status="ok"):
        per = {c: {"acc30": acc, "median_deg": 10.0} for c in categories}
        splits = {"val": {"acc30": acc, "per_category": per}, "heldout": {"acc30": 0.2}}
        return {"row": row, "seed": seed, "status": status, "train_categories": categories,
                "splits": splits}  # fmt: skip

    results = [
        run("full", ["car", "mug", "van"], 0, 0.7),
        run("two", ["car", "mug"], 0, 0.65),
        run("full", ["car", "mug", "van"], 1, 0.6, status="failed"),
        run("two", ["car", "mug"], 1, 0.5),
        run("single_car", ["car"], 0, 0.9),
        run("single_car", ["car"], 1, 0.4),
        run("single_bus", ["bus"], 0, 0.3),
    ]
    lines = control_lines(results)
    assert [(ln["category"], ln["seed"], ln["agnostic_row"]) for ln in lines] == [
        ("car", 0, "full"),
        ("car", 1, "two"),
        ("bus", 0, None),
    ]
    assert lines[0]["difference"] == pytest.approx(-0.2)
    assert lines[1]["difference"] == pytest.approx(0.1)
    assert lines[2]["difference"] is None
    assert [ln["n_categories"] for ln in scale_lines(results)] == [1, 1, 1, 2, 2, 3]


# ------------------------------------------------------- held-out categories, own mapping
def _own_world(root: Path) -> tuple[Path, dict]:
    """A tiny run folder for the real ``_evaluate``: a random network's checkpoint and a world
    written one sequence per shard, whose held-out shards are split into scored ones and ones
    for the held-out categories' own mapping."""
    import sys

    sys.path.insert(0, str(REPO / "tests"))
    import inference_helpers

    data = inference_helpers.make_shards(root / "data", sequences=20, shard_size=1)
    heldout = sorted(data.glob("heldout-*.tar"))
    assert len(heldout) >= 2
    row_dir = root / "full"
    inference_helpers.make_checkpoint(row_dir / "train" / "run", mask_bias=20.0)
    config = {
        "data": {
            "init_args": {
                "train_shards": f"{data}/train-*.tar",
                "val_shards": f"{data}/val-*.tar",
                "mapping_shards": f"{data}/train-*.tar",
                "heldout_shards": str(heldout[0]),
                "heldout_mapping_shards": ",".join(str(p) for p in heldout[1:]),
            }
        }
    }
    return row_dir, config


def test_heldout_own_split_maps_each_heldout_category_on_its_own_shards(tmp_path):
    row_dir, config = _own_world(tmp_path)
    assert sweep.wanted_splits(config) == ("val", "heldout", "heldout_own")
    settings = sweep.SweepSettings(base=REPO / BASE, out=tmp_path, eval_limit=8, mapping_limit=8)
    splits = sweep._evaluate(row_dir, settings, config)
    assert list(splits) == ["val", "heldout", "heldout_own"]
    pooled, own = splits["heldout"], splits["heldout_own"]
    assert own["num_images"] == pooled["num_images"] > 0  # the same images
    assert {v["mapping_source"] for v in pooled["per_category"].values()} == {"global"}
    assert {v["mapping_source"] for v in own["per_category"].values()} == {"category"}
    assert own["frame_shared30"] is None
    report = json.loads((row_dir / "eval" / "heldout_own" / "summary.json").read_text())
    named = config["data"]["init_args"]["heldout_mapping_shards"].split(",")
    assert [Path(s).name for s in report["mapping"]["shards"]] == [Path(s).name for s in named]
    # without the shards named: the two splits of every run
    del config["data"]["init_args"]["heldout_mapping_shards"]
    assert sweep.wanted_splits(config) == ("val", "heldout")


def test_heldout_own_mapping_on_scored_shards_is_refused(tmp_path):
    row_dir, config = _own_world(tmp_path)
    data = config["data"]["init_args"]
    data["heldout_mapping_shards"] += "," + data["heldout_shards"]
    settings = sweep.SweepSettings(base=REPO / BASE, out=tmp_path, eval_limit=8, mapping_limit=8)
    with pytest.raises(sweep.SweepError, match="share 1 shard"):
        sweep._evaluate(row_dir, settings, config, ["heldout_own"])


def test_the_transfer_study_scores_and_maps_heldout_categories_on_disjoint_shards():
    data = sweep._load_yaml(REPO / BASE)["data"]["init_args"]
    from webdataset.shardlists import expand_urls

    scored, own = expand_urls(data["heldout_shards"]), expand_urls(data["heldout_mapping_shards"])
    assert len(scored) == 25 and len(own) == 38 and not set(scored) & set(own)


class FakeOwnRuns(FakeScaleRuns):
    """:class:`FakeScaleRuns` whose configs name held-out mapping shards; ``old`` evaluates as a
    sweep before the ``heldout_own`` split did (val and heldout only)."""

    def __init__(self, shards: Path) -> None:
        super().__init__(shards)
        self.old = True
        self.evaluated: list[tuple[str, tuple[str, ...]]] = []

    def train(self, row_dir: Path, settings, cmd: list[str]) -> tuple[int, float]:
        code = super().train(row_dir, settings, cmd)
        path = row_dir / "train" / "run" / "config.yaml"
        config = yaml.safe_load(path.read_text())
        config["data"]["init_args"]["heldout_mapping_shards"] = f"{self.shards}/heldout-9*.tar"
        path.write_text(yaml.safe_dump(config))
        return code

    def evaluate(self, row_dir: Path, settings, config: dict, splits=None) -> dict:
        every = super().evaluate(row_dir, settings, config)
        wanted = ("val", "heldout") if self.old else sweep.wanted_splits(config)
        wanted = wanted if splits is None else tuple(splits)
        self.evaluated.append((config["row"], wanted))
        every["heldout_own"] = {**every["heldout"], "acc30": every["heldout"]["acc30"] + 0.25}
        return {s: every[s] for s in wanted}


def test_resume_evaluates_the_heldout_own_split_of_runs_evaluated_before_it(monkeypatch, tmp_path):
    monkeypatch.chdir(REPO)
    fakes = FakeOwnRuns(_fake_world(tmp_path))
    monkeypatch.setattr(sweep, "_prepare_data", lambda settings: 0.0)
    monkeypatch.setattr(sweep, "_train", fakes.train)
    monkeypatch.setattr(sweep, "_evaluate", fakes.evaluate)
    out = tmp_path / "transfer"
    argv = ["--base", BASE, "--grid", GRID, "--out", str(out), "--rows", "full,scale_n02"]
    assert main(argv) == 0
    records = json.loads((out / "study.json").read_text())
    assert {r["split"] for r in records} == {"val", "heldout"}
    header = next(csv.reader(open(out / "scale.csv")))
    assert header == list(SCALE_COLUMNS)
    assert "own mapping" not in (out / "summary.md").read_text()

    fakes.old = False
    fakes.evaluated.clear()
    assert main([*argv, "--resume"]) == 0
    assert fakes.trained == ["full", "scale_n02"]  # nothing trained again
    assert fakes.evaluated == [("full", ("heldout_own",)), ("scale_n02", ("heldout_own",))]
    records = json.loads((out / "study.json").read_text())
    own = {r["row"]: r["acc30"] for r in records if r["split"] == "heldout_own"}
    assert own == pytest.approx({"full": 0.75, "scale_n02": 0.35})
    result = json.loads((out / "full" / "result.json").read_text())
    assert set(result["splits"]) == {"val", "heldout", "heldout_own"}
    with open(out / "scale.csv") as f:
        scale = {ln["row"]: ln for ln in csv.DictReader(f)}
    assert float(scale["full"]["heldout_own_acc30"]) == pytest.approx(0.75)
    assert float(scale["full"]["heldout_acc30"]) == pytest.approx(0.5)
    summary = (out / "summary.md").read_text()
    assert "held-out cat., own mapping" in summary and "75.0%" in summary
    # a third resume has nothing left to evaluate
    fakes.evaluated.clear()
    assert main([*argv, "--resume"]) == 0
    assert fakes.evaluated == []
