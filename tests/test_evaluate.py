"""``python -m lightning_canon.evaluate``: files and columns, mapping path, oracle, bad input."""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
import inference_helpers  # noqa: E402

from lightning_canon import evaluate as ev  # noqa: E402
from lightning_canon.eval import evaluation  # noqa: E402
from lightning_canon.eval.metrics import rotation_error_deg  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SUMMARY_COLUMNS = [
    "benchmark",
    "protocol",
    "error",
    "scope",
    "count",
    "median_deg",
    "acc15",
    "acc30",
    "pnp_failure_rate",
]
PER_CATEGORY_COLUMNS = [
    "category",
    "symmetry_class",
    "num_images",
    "pnp_failure_rate",
    "mapping_source",
    "protocol",
    "error",
    "median_deg",
    "acc15",
    "acc30",
]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    ckpt = inference_helpers.make_checkpoint(root / "run", mask_bias=20.0)
    data = inference_helpers.make_shards(root / "data")
    return ckpt, data


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def _header(path: Path) -> list[str]:
    with open(path) as f:
        return next(csv.reader(f))


def test_evaluate_with_mapping_writes_every_file(world, tmp_path):
    ckpt, data = world
    out = tmp_path / "report"
    report = ev.evaluate(
        ckpt, str(data), mapping_from=str(data), out=out, benchmark="synthetic", progress=False
    )
    # --data DIR -> held-out shards, --mapping-from DIR -> train shards
    assert all("heldout-" in s for s in report["data"]["shards"])
    assert all("train-" in s for s in report["mapping"]["shards"])
    assert report["mapping"]["status"] == "fitted"
    assert report["headline_protocol"] == "mapped"
    assert set(report["results"]) == {"mapped", "unmapped", "oracle"}
    assert "ORACLE" in report["oracle_note"]
    # held-out categories have no own mapping: the pooled one is used and labelled so
    assert {c["mapping_source"] for c in report["per_category"].values()} == {"global"}
    assert report["num_images"] > 0 and 0.0 <= report["pnp_failure_rate"] <= 1.0
    for protocol in report["results"].values():
        for error in ("raw", "symmetric"):
            stats = protocol[error]
            assert set(stats) == {"overall", "category_mean", "per_category", "per_symmetry_class"}
            assert set(stats["overall"]) == {"median_deg", "acc15", "acc30", "count"}
    for name in ("summary.json", "summary.csv", "per_category.csv", "per_image.csv"):
        assert (out / name).stat().st_size > 0
    assert _header(out / "summary.csv") == SUMMARY_COLUMNS
    assert _header(out / "per_category.csv") == PER_CATEGORY_COLUMNS
    rows = _rows(out / "summary.csv")
    assert {r["protocol"] for r in rows} == {"mapped", "unmapped", "oracle"}
    assert {r["error"] for r in rows} == {"raw", "symmetric"}
    assert {"overall", "category_mean"} <= {r["scope"] for r in rows}
    assert any(r["scope"].startswith("symmetry_") for r in rows)
    per_image = _rows(out / "per_image.csv")
    assert len(per_image) == report["num_images"]
    assert {"mapped_symmetric_deg", "oracle_raw_deg", "ok"} <= set(per_image[0])
    saved = json.loads((out / "summary.json").read_text())
    assert saved["results"]["mapped"]["symmetric"]["overall"]["count"] == report["num_images"]
    plot = Image.open(out / "accuracy_by_symmetry.png")
    assert plot.format == "PNG" and plot.size[0] > 100


def _planted(n_per_category: int, B: dict, seed: int) -> dict:
    """Predictions with ``R_gt = R_pred @ B_c`` exactly; PnP failed on one view per category."""
    from lightning_canon.geometry.rotations import random_rotation

    g = torch.Generator().manual_seed(seed)
    cats = [c for c in B for _ in range(n_per_category)]
    R_gt = random_rotation(len(cats), generator=g).double()
    R_pred = torch.stack([R_gt[i] @ B[c].T for i, c in enumerate(cats)])
    ok = torch.ones(len(cats), dtype=torch.bool)
    ok[n_per_category - 1 :: n_per_category] = False
    n = len(cats)
    return {
        "R_pred": R_pred,
        "R_gt": R_gt,
        "ok": ok,
        "symmetry": torch.ones(n, dtype=torch.long),
        "num_inliers": torch.full((n,), 50),
        "inlier_ratio": torch.full((n,), 0.5, dtype=torch.float64),
        "entropy": torch.full((n,), 0.3, dtype=torch.float64),
        "view": torch.zeros(n, dtype=torch.long),
        "category": cats,
        "sequence_id": [f"s{i}" for i in range(n)],
        "skipped": 0,
        "skipped_by_kind": {"non_finite": 0, "malformed": 0, "unreadable": 0},
        "skip_examples": {},
    }


def test_mapping_path_recovers_planted_conventions(world, tmp_path, monkeypatch, capsys):
    """--mapping-from: B_c fitted on the mapping set and applied to the test predictions."""
    from lightning_canon.geometry.rotations import rotation_y

    ckpt, data = world
    B = {"car": rotation_y(torch.tensor(0.7, dtype=torch.float64)), "mug": torch.eye(3).double()}
    B["mug"] = B["mug"][[1, 2, 0]]  # a cube rotation (axis permutation)

    def fake_collect(checkpoint, shards, *args, desc="evaluate", **kwargs):
        return _planted(12, B, seed=0 if desc == "mapping set" else 1)

    monkeypatch.setattr(evaluation, "collect_predictions", fake_collect)
    loaded = evaluation.load_checkpoint(ckpt)
    out = tmp_path / "report"
    report = ev.evaluate(loaded, str(data), mapping_from=str(data), out=out, progress=False)
    failure = 1 / 12
    for cat in B:
        mapped = report["results"]["mapped"]["raw"]["per_category"][cat]
        assert mapped["median_deg"] < 1e-3
        assert mapped["acc15"] == pytest.approx(1 - failure)  # the failed view is a miss
        assert report["per_category"][cat]["mapping_source"] == "category"
        assert report["per_category"][cat]["pnp_failure_rate"] == pytest.approx(failure)
        fitted = torch.tensor(report["mapping"]["categories"][cat]["B"])
        assert torch.allclose(fitted.double(), B[cat], atol=1e-6)
    # Each category's angle to the pooled mapping, and the share within 30 deg of it: the two
    # planted frames are 145 deg apart, so at most one of them is near the pooled one.
    pooled = torch.tensor(report["mapping"]["global_B"], dtype=torch.float64)
    angles = {c: report["mapping"]["categories"][c]["angle_to_global_deg"] for c in B}
    for cat in B:
        assert angles[cat] == pytest.approx(float(rotation_error_deg(pooled, B[cat])), abs=1e-3)
    assert report["mapping"]["frame_shared30"] == sum(a <= 30 for a in angles.values()) / 2
    assert report["mapping"]["frame_shared30"] <= 0.5
    ev._print_summary(report)
    shared = report["mapping"]["frame_shared30"]
    assert f"frame shared across categories: {shared:.3f}" in capsys.readouterr().out
    # unmapped: car is off by 40 deg; the oracle can only fix the cube-rotation convention
    assert report["results"]["unmapped"]["raw"]["per_category"]["car"]["median_deg"] > 30
    assert report["results"]["oracle"]["raw"]["per_category"]["mug"]["median_deg"] < 1e-3
    assert report["results"]["oracle"]["raw"]["per_category"]["car"]["median_deg"] > 30
    rows = _rows(out / "per_category.csv")
    car = [r for r in rows if r["category"] == "car" and r["protocol"] == "mapped"]
    assert len(car) == 2 and float(car[0]["median_deg"]) < 1e-3


def test_cli_without_mapping_warns_and_reports_unmapped_and_oracle(world, tmp_path, capsys):
    ckpt, data = world
    out = tmp_path / "report"
    code = ev.main(
        [
            "--ckpt",
            str(ckpt),
            "--benchmark",
            "my_bench",
            "--data",
            f"{data}/val-*.tar",
            "--out",
            str(out),
            "--limit",
            "1",
            "--readout",
            "argmax",
        ]
    )
    captured = capsys.readouterr()
    assert code == ev.EXIT_OK, captured.err
    assert "WARNING: no --mapping-from" in captured.err
    assert "ORACLE" in captured.out
    report = json.loads((out / "summary.json").read_text())
    assert report["benchmark"] == "my_bench" and report["readout"] == "argmax"
    assert report["mapping"]["status"] == "absent" and report["headline_protocol"] == "unmapped"
    assert set(report["results"]) == {"unmapped", "oracle"}
    assert report["num_images"] == 2  # --limit 1 group of 2 views
    assert {r["protocol"] for r in _rows(out / "summary.csv")} == {"unmapped", "oracle"}
    assert {r["mapping_source"] for r in _rows(out / "per_category.csv")} == {"absent"}


def _strip_ground_truth(src: Path, dst: Path) -> None:
    with tarfile.open(src) as tin, tarfile.open(dst, "w") as tout:
        for member in tin:
            if member.name.endswith("gt.json"):
                continue
            tout.addfile(member, tin.extractfile(member) if member.isfile() else None)


def _one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_bad_inputs_give_one_line_and_exit_2(world, tmp_path, capsys):
    ckpt, data = world
    no_gt = tmp_path / "no_gt"
    no_gt.mkdir()
    _strip_ground_truth(next(data.glob("val-*.tar")), no_gt / "val-000000.tar")
    empty_dir = tmp_path / "empty"
    empty_dir.mkdir()
    bad_ckpt = tmp_path / "bad.ckpt"
    bad_ckpt.write_bytes(b"not a checkpoint")
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1)}}, other)
    base = ["--out", str(tmp_path / "out"), "--no-progress"]
    cases = [
        (["--ckpt", str(ckpt), "--data", str(tmp_path / "nothing-*.tar")], "matches no"),
        (["--ckpt", str(ckpt), "--data", str(empty_dir)], "no .tar shards"),
        (["--ckpt", str(ckpt), "--data", str(data), "--split", "test"], "no test-*.tar"),
        (["--ckpt", str(ckpt), "--data", str(no_gt)], "gt.json"),
        (["--ckpt", str(tmp_path / "missing.ckpt"), "--data", str(data)], "not found"),
        (["--ckpt", str(bad_ckpt), "--data", str(data)], "not a PyTorch checkpoint"),
        (["--ckpt", str(other), "--data", str(data)], "not a lightning_canon"),
        (["--ckpt", str(ckpt), "--data", str(data), "--limit", "0"], "--limit"),
        (["--ckpt", str(ckpt), "--data", str(data), "--readout", "mean"], "invalid choice"),
    ]
    for argv, expected in cases:
        code = ev.main([*argv, *base])
        err = capsys.readouterr().err
        assert code == ev.EXIT_BAD_INPUT, (argv, err)
        assert expected in _one_line_error(err), (argv, err)


def test_entry_point_one_line_error(tmp_path):
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "lightning_canon.evaluate", "--ckpt", str(tmp_path / "x.ckpt")]
    cmd += ["--data", str(tmp_path / "none-*.tar"), "--out", str(tmp_path / "out")]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == ev.EXIT_BAD_INPUT
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr


def test_resolve_shards_prefers_eval_splits(tmp_path):
    for name in ("train-000000.tar", "val-000000.tar", "heldout-000000.tar"):
        with tarfile.open(tmp_path / name, "w") as tar:
            info = tarfile.TarInfo("x.meta.json")
            payload = b"{}"
            info.size = len(payload)
            tar.addfile(info, io.BytesIO(payload))
    assert ev.resolve_shards(str(tmp_path)) == [str(tmp_path / "heldout-000000.tar")]
    assert ev.resolve_shards(str(tmp_path), split="val") == [str(tmp_path / "val-000000.tar")]
    assert ev.resolve_shards(str(tmp_path), "mapping") == [str(tmp_path / "train-000000.tar")]


def test_mask_threshold_and_untrained_baseline(world, tmp_path):
    _, data = world
    # A mask head that marks every pixel as background: no pose, unless the mask is ignored.
    ckpt = inference_helpers.make_checkpoint(tmp_path / "bg", mask_bias=-20.0)
    none = ev.evaluate(ckpt, str(data), progress=False)
    assert none["pnp_failure_rate"] == 1.0 and none["mask_threshold"] == 0.5
    every = ev.evaluate(ckpt, str(data), progress=False, mask_threshold=0.0)
    assert every["pnp_failure_rate"] < 1.0 and every["mask_threshold"] == 0.0
    with pytest.raises(evaluation.InputError, match="mask-threshold"):
        ev.evaluate(ckpt, str(data), progress=False, mask_threshold=1.0)
    # --untrained: the same architecture at a fresh random init, not the stored weights.
    trained = evaluation.load_checkpoint(ckpt)
    fresh = evaluation._untrained_copy(trained, seed=3, device="cpu")
    again = evaluation._untrained_copy(trained, seed=3, device="cpu")
    ref, new, same = (m.module.state_dict() for m in (trained, fresh, again))
    assert ref.keys() == new.keys()
    weights = [k for k, v in ref.items() if v.is_floating_point() and v.ndim >= 2]
    assert any(not torch.equal(ref[k], new[k]) for k in weights)
    assert all(torch.equal(new[k], same[k]) for k in new)
    assert torch.equal(ref["vertices"], new["vertices"])
    report = ev.evaluate(ckpt, str(data), progress=False, untrained=True, mask_threshold=0.0)
    assert report["untrained"] is True and report["global_step"] == 0


def test_mask_threshold_leaves_a_callers_checkpoint_as_it_was(world):
    ckpt, data = world
    loaded = evaluation.load_checkpoint(ckpt)
    before = float(loaded.module.hparams.mask_threshold)
    readout = loaded.module.readout
    report = ev.evaluate(loaded, str(data), progress=False, mask_threshold=0.0, readout="argmax")
    assert report["mask_threshold"] == 0.0 and report["readout"] == "argmax" != readout
    assert float(loaded.module.hparams.mask_threshold) == before
    assert loaded.module.readout == readout and not loaded.module.training


def test_validation_and_evaluate_score_the_same_predictions(world, monkeypatch):
    """The same views scored by PnPValidation and by evaluate: the same numbers, key by key.

    Noisy poses, failed views, mixed symmetry classes, a category the mapping set lacks (the
    global mapping) and a cube-rotated category (the ORACLE's job).
    """
    from lightning_canon.geometry.rotations import random_rotation, rotation_y
    from lightning_canon.training import PnPValidation

    ckpt, data = world
    B = {
        "car": rotation_y(torch.tensor(0.7, dtype=torch.float64)),
        "mug": torch.eye(3, dtype=torch.float64)[[1, 2, 0]],
    }

    def views(seed: int, cats: dict) -> dict:
        rows = _planted(16, cats, seed)
        g = torch.Generator().manual_seed(seed)
        n = len(rows["category"])
        noise = random_rotation(n, generator=g).double()
        # up to about 40 deg of noise: R_gt = exp(w) R_pred B, with |w| scaled down
        noise = torch.linalg.matrix_exp(0.35 * (noise - noise.transpose(-1, -2)) / 2)
        rows["R_pred"] = noise @ rows["R_pred"]
        rows["symmetry"] = torch.tensor([1, 2, 0, 4] * (n // 4))
        return rows

    test_cats = {**B, "bus": B["car"]}  # bus: not in the mapping set
    sets = {"mapping set": views(0, B), "evaluate": views(1, test_cats)}
    monkeypatch.setattr(
        evaluation, "collect_predictions", lambda *a, desc="evaluate", **k: sets[desc]
    )
    report = ev.evaluate(
        evaluation.load_checkpoint(ckpt), str(data), mapping_from=str(data), progress=False
    )

    cb = PnPValidation()
    for idx, name in enumerate(("mapping set", "evaluate")):
        cb._collect(
            {k: sets[name][k] for k in ("R_pred", "R_gt", "ok", "symmetry", "category")}, idx
        )
    val = cb.compute()
    mapped = report["results"]["mapped"]["symmetric"]
    assert report["per_category"]["bus"]["mapping_source"] == "global"
    assert val["val/acc30"] == mapped["overall"]["acc30"]
    assert val["val/acc15"] == mapped["overall"]["acc15"]
    assert val["val/median_deg"] == mapped["overall"]["median_deg"]
    assert val["val/category_acc30"] == mapped["category_mean"]["acc30"]
    for cat, stats in mapped["per_category"].items():
        assert val[f"val/acc30/{cat}"] == stats["acc30"]
        assert val[f"val/median_deg/{cat}"] == stats["median_deg"]
    oracle = report["results"]["oracle"]["symmetric"]["overall"]["acc30"]
    assert val["val/oracle_acc30"] == oracle
    assert 0.0 < val["val/acc30"] < 1.0
    assert val["val/pnp_ok"] == pytest.approx(1 - report["pnp_failure_rate"])


def test_ctrl_c_during_prediction_is_exit_130_and_leaves_sigint_as_it_was(
    world, tmp_path, monkeypatch, capsys
):
    import signal

    from lightning_canon.training import CanonModule

    def interrupted(self, batch, batch_idx, dataloader_idx=0):
        raise KeyboardInterrupt

    monkeypatch.setattr(CanonModule, "predict_step", interrupted)
    handler = signal.getsignal(signal.SIGINT)
    ckpt, data = world
    argv = ["--ckpt", str(ckpt), "--data", str(data), "--out", str(tmp_path / "out")]
    assert ev.main([*argv, "--no-progress"]) == 130
    assert _one_line_error(capsys.readouterr().err) == "error: interrupted"
    assert signal.getsignal(signal.SIGINT) is handler
