"""Hostile values and folders: a NaN, an infinity or a wrong shape in any decoded member skips
that sample, counted by kind, in training, validation, evaluation and the mapping set alike; a
folder whose ``manifest.json`` is missing or disagrees with its shards is refused or reported."""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import time
import warnings
from pathlib import Path

import inference_helpers
import numpy as np
import pytest
import torch
from test_pipeline import make_toy_group, write_shards

from lightning_canon import evaluate as ev
from lightning_canon.data import schema, synthetic
from lightning_canon.data.augment import SharedStep
from lightning_canon.data.datamodule import SequenceGroupDataModule, TrainTransform
from lightning_canon.data.manifest import ManifestError, ManifestWarning, check_shards
from lightning_canon.data.pipeline import (
    CorruptSampleWarning,
    GroupStream,
    SkipCounter,
    expand_shards,
)
from lightning_canon.data.shards import read_shard

REPO = Path(__file__).resolve().parents[2]
FRAMES = 2


# ------------------------------------------------------------------------------------ helpers
def _rewrite(path: Path, index: int, edit) -> str:
    """Apply ``edit(sample)`` to the ``index``-th sample of shard ``path`` in place; its key."""
    samples = list(read_shard(path))
    edit(samples[index])
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tar:
        for sample in samples:
            for name, data in sample.items():
                if name == "__key__":
                    continue
                info = tarfile.TarInfo(f"{sample['__key__']}.{name}")
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    return samples[index]["__key__"]


def _edit_json(name: str, change):
    def edit(sample: dict) -> None:
        obj = json.loads(sample[name])
        change(obj)
        sample[name] = json.dumps(obj).encode()  # json writes NaN / Infinity as Python reads

    return edit


def _nan_gt(gt: dict) -> None:
    gt["R_cam_obj"][0][1][1] = float("nan")


def _inf_seq_src(meta: dict) -> None:
    meta["R_seq_src"][0][0] = float("inf")


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _flat_K(sample: dict) -> None:
    K = np.load(io.BytesIO(sample[schema.INTRINSICS]))
    sample[schema.INTRINSICS] = _npy(K[0])  # (3, 3) instead of (V, 3, 3)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("values")
    ckpt = inference_helpers.make_checkpoint(root / "run", mask_bias=20.0)
    data = inference_helpers.make_shards(root / "data", sequences=24, frames=FRAMES)
    return ckpt, data


@pytest.fixture
def data(world, tmp_path):
    """A private copy of the world's synthetic shards (with its manifest)."""
    return Path(shutil.copytree(world[1], tmp_path / "data"))


def _evaluate(ckpt, data: Path, out: Path, capsys, mapping: bool = True, extra=()):
    argv = ["--ckpt", str(ckpt), "--data", str(data), "--out", str(out), "--no-progress"]
    if mapping:
        argv += ["--mapping-from", str(data)]
    code = ev.main([*argv, *extra])
    captured = capsys.readouterr()
    report = json.loads((out / "summary.json").read_text()) if code == 0 else None
    return code, report, captured.out, captured.err


def _sequences(data: Path, split: str) -> int:
    return json.loads((data / "manifest.json").read_text())["splits"][split]["sequences"]


# ------------------------------------------------------------------------ evaluation and mapping
def test_nan_in_evaluation_ground_truth_is_skipped_and_counted(world, data, tmp_path, capsys):
    key = _rewrite(data / "heldout-000000.tar", 0, _edit_json(schema.GROUND_TRUTH, _nan_gt))
    code, report, out, err = _evaluate(world[0], data, tmp_path / "out", capsys)
    assert code == 0, err
    skipped = report["skipped"]["evaluation"]
    assert skipped["total"] == 1 and skipped["by_kind"]["non_finite"] == 1
    assert key in skipped["examples"]["non_finite"]
    assert "gt.R_cam_obj" in skipped["examples"]["non_finite"]
    assert report["skipped_samples"] == 1 and report["skipped"]["mapping"]["total"] == 0
    assert report["num_images"] == (_sequences(data, "heldout") - 1) * FRAMES
    lines = [line for line in err.splitlines() if "skipped for" in line]
    assert len(lines) == 1 and lines[0].startswith("WARNING: evaluation set: 1 sample(s)")
    assert "skipped samples: evaluation set 1 (non_finite 1); mapping set 0" in out
    assert any("evaluation set: 1 sample(s)" in w for w in report["warnings"])
    assert "manifest" not in err  # data_prep's folder agrees with its manifest


def test_nan_in_mapping_ground_truth_is_skipped_and_the_mapping_stays_finite(
    world, data, tmp_path, capsys
):
    _rewrite(data / "train-000000.tar", 0, _edit_json(schema.GROUND_TRUTH, _nan_gt))
    code, report, out, err = _evaluate(world[0], data, tmp_path / "out", capsys)
    assert code == 0, err
    mapping = report["mapping"]
    assert mapping["status"] == "fitted" and mapping["skipped_samples"] == 1
    assert report["skipped"]["mapping"]["by_kind"]["non_finite"] == 1
    assert report["skipped"]["evaluation"]["total"] == 0
    assert mapping["num_images"] == (_sequences(data, "train") - 1) * FRAMES
    fitted = [c["B"] for c in mapping["categories"].values() if c["B"] is not None]
    assert fitted and mapping["global_B"] is not None
    for B in [*fitted, mapping["global_B"]]:
        assert B is not None and np.isfinite(np.asarray(B, dtype=float)).all()
    assert report["results"]["mapped"]["raw"]["overall"]["median_deg"] is not None
    assert "mapping set: 1 sample(s) skipped for a NaN or infinity" in err
    assert "mapping set 1 (non_finite 1)" in out


def test_each_kind_of_skip_gives_one_line_not_one_per_sample(world, data, tmp_path, capsys):
    """Two NaN groups and a K.npy of the wrong shape: two lines (one per kind), three skips."""
    shard = data / "heldout-000000.tar"
    assert _sequences(data, "heldout") >= 4
    _rewrite(shard, 0, _edit_json(schema.GROUND_TRUTH, _nan_gt))
    _rewrite(shard, 1, _edit_json(schema.META, _inf_seq_src))
    _rewrite(shard, 2, _flat_K)
    code, report, _, err = _evaluate(world[0], data, tmp_path / "out", capsys, mapping=False)
    assert code == 0, err
    skipped = report["skipped"]["evaluation"]
    assert skipped["total"] == 3
    assert skipped["by_kind"] == {"non_finite": 2, "malformed": 1, "unreadable": 0}
    assert "K must be float32" in skipped["examples"]["malformed"]
    assert report["skipped"]["mapping"] is None
    lines = [line for line in err.splitlines() if "skipped for" in line]
    assert len(lines) == 2, err
    assert "2 sample(s) skipped for a NaN" in err and "1 sample(s) skipped for a missing" in err


# ------------------------------------------------------------------------------ the decoder
def _raw(group: schema.SequenceGroup, edit=None) -> dict:
    sample = schema.encode_sample(group)
    if edit is not None:
        edit(sample)
    return sample


@pytest.mark.parametrize(
    ("edit", "error", "match"),
    [
        (_edit_json(schema.GROUND_TRUTH, _nan_gt), schema.NonFiniteValueError, "gt.R_cam_obj"),
        (
            _edit_json(schema.GROUND_TRUTH, lambda g: g.update(R_seq_obj=[[1, 0, 0]])),
            ValueError,
            "gt.R_seq_obj must have shape",
        ),
        (
            _edit_json(schema.GROUND_TRUTH, lambda g: g.update(symmetry=3)),
            ValueError,
            "gt.symmetry",
        ),
        (_edit_json(schema.META, _inf_seq_src), schema.NonFiniteValueError, "meta.R_seq_src"),
        (
            _edit_json(schema.META, lambda m: m.update(center_src=[0, float("nan"), 0])),
            schema.NonFiniteValueError,
            "meta.center_src",
        ),
        (
            _edit_json(schema.META, lambda m: m.update(scale=float("inf"))),
            schema.NonFiniteValueError,
            "meta.scale",
        ),
        (_edit_json(schema.META, lambda m: m.update(scale=0.0)), ValueError, "meta.scale"),
        (
            _edit_json(schema.META, lambda m: m.update(num_views=10**12)),
            ValueError,
            "meta.frame_index must be a list of 1000000000000",
        ),
        (
            _edit_json(schema.META, lambda m: m.update(num_views=10**12, frame_index=[0] * 10**3)),
            ValueError,
            "meta.frame_index must be a list",
        ),
        (
            _edit_json(schema.META, lambda m: m.update(image_size=[60000, 60000])),
            ValueError,
            "meta.image_size says 60000x60000",
        ),
        (_edit_json(schema.META, lambda m: m.update(num_views=True)), ValueError, "num_views"),
        (_flat_K, ValueError, "K must be float32"),
        (
            lambda s: s.update({schema.TRANSLATION: _npy(np.full((3, 3), np.inf, np.float32))}),
            schema.NonFiniteValueError,
            "t_cam_seq",
        ),
        (
            lambda s: s.update({schema.POINTS: _npy(np.array([[0, np.nan, 0]], np.float64))}),
            schema.NonFiniteValueError,
            "points",
        ),
        (
            lambda s: s.update({schema.INTRINSICS: _npy(np.zeros((3, 3, 3), np.float32))}),
            ValueError,
            "positive focal",
        ),
        (
            lambda s: s.update({schema.ROTATION: _npy(np.full((3, 3, 3), "x"))}),
            ValueError,
            "real-valued",
        ),
    ],
)
def test_decode_sample_checks_every_value(edit, error, match):
    group = make_toy_group(V=3, size=32, P=20)
    sample = _raw(group, edit)
    for valid in range(3):  # without valid.png a bad image_size would size the default masks
        sample.pop(schema.VALID.format(view=valid))
    with pytest.raises(error, match=match):
        schema.decode_sample(sample, with_ground_truth=True)


def test_a_huge_num_views_with_matching_frame_index_is_refused_before_decoding():
    group = make_toy_group(V=2, size=32, P=20)
    sample = _raw(group, _edit_json(schema.META, lambda m: m.update(num_views=10**6)))
    meta = json.loads(sample[schema.META])
    meta["frame_index"] = list(range(10**6))
    sample[schema.META] = json.dumps(meta).encode()
    start = time.perf_counter()
    with pytest.raises(ValueError, match="num_views is 1000000 but the sample stores 2 views"):
        schema.decode_sample(sample)
    assert time.perf_counter() - start < 5.0


def test_a_clean_sample_still_decodes():
    group = make_toy_group(V=3, size=32, P=20)
    got = schema.decode_sample(_raw(group), with_ground_truth=True)
    np.testing.assert_array_equal(got.K, group.K)
    assert got.ground_truth.symmetry == 1


# --------------------------------------------------------------------------------- training
def _tamper_training_data(sample: dict, shard: int, index: int) -> None:
    if index == 0:
        _edit_json(schema.META, _inf_seq_src)(sample)
    if index == 1:
        _edit_json(schema.GROUND_TRUTH, _nan_gt)(sample)  # never decoded in training


def _tamper_val(sample: dict, shard: int, index: int) -> None:
    if index == 0:
        _edit_json(schema.GROUND_TRUTH, _nan_gt)(sample)
    if index == 1:
        _edit_json(schema.META, _inf_seq_src)(sample)


def test_a_short_fit_survives_nan_ground_truth_and_inf_alignment_and_counts_them(tmp_path):
    """pca_alignment: false uses meta.R_seq_src; a NaN in val gt.json used to crash the first
    validation (LinAlgError in project_to_so3)."""
    from lightning.pytorch import Trainer
    from training_helpers import tiny_net

    from lightning_canon.training import CanonModule, PnPValidation
    from lightning_canon.training.reliability import DataHealthMonitor, NonFiniteGuard

    toy = dict(V=3, size=48, P=60)
    write_shards(tmp_path, "train", shards=1, groups_per_shard=5, edit=_tamper_training_data, **toy)
    write_shards(tmp_path, "val", shards=1, groups_per_shard=4, edit=_tamper_val, **toy)
    dm = SequenceGroupDataModule(
        train_shards=str(tmp_path / "train-*.tar"),
        val_shards=str(tmp_path / "val-*.tar"),
        mapping_shards=str(tmp_path / "train-*.tar"),
        views_per_group=2,
        groups_per_batch=2,
        crop_size=32,
        num_points=50,
        num_workers=0,
        shuffle_buffer=4,
        epoch_groups=4,
        photometric_aug=False,
        pca_alignment=False,
        seed=1,
    )
    torch.manual_seed(0)
    model = CanonModule(tiny_net(56), n_per_edge=4)
    trainer = Trainer(
        accelerator="cpu",
        max_epochs=1,
        callbacks=[PnPValidation(), NonFiniteGuard(), DataHealthMonitor(every_n_steps=1)],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        gradient_clip_val=1.0,
    )
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        trainer.fit(model, datamodule=dm)
    assert trainer.global_step == 2
    metrics = trainer.callback_metrics
    assert "val/acc30" in metrics and math.isfinite(float(metrics["val/acc30"]))
    skipped = [str(w.message) for w in record if issubclass(w.category, CorruptSampleWarning)]
    val_skips = [m for m in skipped if "val-000000" in m]
    assert any("gt.R_cam_obj" in m and "val0x0_0" in m for m in val_skips), skipped
    assert any("meta.R_seq_src" in m and "val0x1_0" in m for m in val_skips), skipped
    # training and mapping reads skip train0x0_0 (inf); gt.json is not decoded in training
    assert any("meta.R_seq_src" in m and "train0x0_0" in m for m in skipped), skipped
    by_kind = dm.skip_counter.by_kind
    assert by_kind["non_finite"] == dm.skipped >= 4 and by_kind["malformed"] == 0
    # the mapping loader reads train-000000 with ground truth: train0x1_0 is skipped there
    assert any("gt.R_cam_obj" in m and "train0x1_0" in m for m in skipped), skipped
    health = [str(w.message) for w in record if "by the validation at step 2" in str(w.message)]
    assert health, "the validation's skips are reported when it ends"


def test_skips_by_kind_are_shared_by_dataloader_workers(tmp_path):
    def tamper(sample, shard, index):
        if index == 0:
            _edit_json(schema.META, _inf_seq_src)(sample)
        if index == 1:
            _flat_K(sample)

    paths = write_shards(tmp_path, "train", shards=2, groups_per_shard=3, edit=tamper, V=2,
                         size=32, P=20)  # fmt: skip
    counter = SkipCounter()
    transform = TrainTransform(2, 32, 0.1, 20, SharedStep(0), start_step=10**9)
    stream = GroupStream(paths, transform, batch_size=1, skip_counter=counter)
    loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CorruptSampleWarning)
        batches = list(loader)
    assert len(batches) == 2
    assert counter.value == 4
    assert counter.by_kind == {"non_finite": 2, "malformed": 2, "unreadable": 0}
    assert "meta.R_seq_src" in counter.examples["non_finite"]
    assert "K must be float32" in counter.examples["malformed"]


# -------------------------------------------------------------------------------- manifests
SYNTH = dict(sequences=14, frames_per_sequence=2, image_size=32, shard_size=2)


def _synthetic_cli(out: Path, seed: int) -> list[str]:
    cmd = [sys.executable, "-m", "data_prep.synthetic", "--out", str(out), "--no-progress"]
    for name, value in {**SYNTH, "seed": seed}.items():
        cmd += [f"--{name.replace('_', '-')}", str(value)]
    return cmd


def _kill_when_writing(cmd: list[str], out: Path) -> None:
    """Run ``cmd`` and SIGKILL it once it has finished a shard and is writing another."""
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    start = time.time()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        finished = [p for p in out.glob("*.tar") if p.stat().st_mtime > start]
        if finished and list(out.glob("*.tar.partial")):
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.01)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL


def test_a_killed_synthetic_folder_is_refused_or_loudly_reported(world, tmp_path, capsys):
    out = tmp_path / "killed"
    synthetic.generate_dataset(out, seed=1, progress=False, workers=1, **SYNTH)
    old = {p.name: p.read_bytes() for p in out.glob("*.tar")}
    _kill_when_writing(_synthetic_cli(out, seed=2), out)
    assert not (out / synthetic.MANIFEST).exists()
    left = {p.name: p.read_bytes() for p in out.glob("*.tar")}
    assert any(old.get(n) != b for n, b in left.items())  # new shards ...
    assert any(old.get(n) == b for n, b in left.items())  # ... next to old ones
    # the writer's unfinished shard is still there: refused, one line, exit 2
    code, _, _, err = _evaluate(world[0], out, tmp_path / "r1", capsys)
    assert code == ev.EXIT_BAD_INPUT
    assert err.count("\n") == 1 and "interrupted" in err and "Traceback" not in err
    with pytest.raises(ManifestError, match="interrupted"):
        expand_shards(str(out / "train-*.tar"))
    # without it (a Ctrl-C cleans it up) the shards are read, with a warning on stderr and in
    # the report
    for partial in out.glob("*.partial"):
        partial.unlink()
    code, report, _, err = _evaluate(world[0], out, tmp_path / "r2", capsys)
    assert code == 0, err
    assert f"WARNING: --data: {out} has no manifest.json" in err
    assert f"WARNING: --mapping-from: {out} has no manifest.json" in err
    assert any("has no manifest.json" in w for w in report["warnings"])
    with pytest.warns(ManifestWarning, match="has no manifest.json"):
        expand_shards(str(out / "train-*.tar"))


def test_the_demo_regenerates_a_killed_or_mixed_synthetic_folder(tmp_path):
    out = tmp_path / "demo"
    config = {"out_dir": str(out), "seed": 3, "workers": 1, "progress": False, **SYNTH}
    synthetic.generate_dataset(**config)
    (out / "train-000099.tar").write_bytes((out / "train-000000.tar").read_bytes())
    dm = SequenceGroupDataModule(train_shards=str(out / "train-*.tar"), synthetic=config)
    with pytest.raises(ManifestError, match="train-000099.tar is not listed"):
        dm.setup("fit")
    dm.prepare_data()  # the folder disagrees with its manifest: generated again
    assert not (out / "train-000099.tar").exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error", ManifestWarning)
        SequenceGroupDataModule(train_shards=str(out / "train-*.tar")).setup("fit")


def test_a_manifest_that_disagrees_with_the_shards_is_an_error(world, data, tmp_path, capsys):
    # a shard of another run next to the listed ones
    shutil.copy(data / "train-000000.tar", data / "train-000007.tar")
    code, _, _, err = _evaluate(world[0], data, tmp_path / "r1", capsys)
    assert code == ev.EXIT_BAD_INPUT and err.count("\n") == 1
    assert "--mapping-from" in err and "train-000007.tar is not listed" in err
    with pytest.raises(ManifestError, match="train-000007.tar is not listed"):
        expand_shards(str(data / "train-000000.tar"))  # even when only a listed one is named
    (data / "train-000007.tar").unlink()
    # a listed shard gone
    listed = json.loads((data / "manifest.json").read_text())
    listed["splits"]["heldout"]["shards"].append("heldout-000001.tar")
    (data / "manifest.json").write_text(json.dumps(listed))
    code, _, _, err = _evaluate(world[0], data, tmp_path / "r2", capsys)
    assert code == ev.EXIT_BAD_INPUT and "lists heldout-000001.tar, which is missing" in err
    # a manifest that is not JSON
    (data / "manifest.json").write_text("{ truncated")
    code, _, _, err = _evaluate(world[0], data, tmp_path / "r3", capsys)
    assert code == ev.EXIT_BAD_INPUT and "manifest.json is unreadable" in err


def test_manifest_layouts_of_every_converter(tmp_path):
    """synthetic / benchmarks / uco3d manifests (their layouts as data_prep writes them)."""
    paths = write_shards(tmp_path, "train", shards=2, groups_per_shard=1, V=2, size=32, P=20)
    names = [Path(p).name for p in paths]
    sizes = [os.path.getsize(p) for p in paths]
    layouts = {
        "synthetic": {"splits": {"train": {"shards": names}, "val": {"shards": []}}},
        "benchmarks": {"converter": "data_prep.benchmarks", "shards": names},
        "uco3d": {
            "converter": "data_prep.uco3d",
            "splits": {
                "train": {
                    "shards": names,
                    "shard_files": [
                        {"file": n, "bytes": b} for n, b in zip(names, sizes, strict=True)
                    ],
                }
            },
        },
    }
    for manifest in layouts.values():
        (tmp_path / "manifest.json").write_text(json.dumps(manifest))
        assert check_shards(paths) == []
        assert check_shards(paths[:1]) == []  # naming one listed shard is fine
    # uco3d records the sizes: a truncated or replaced shard is caught
    with open(paths[1], "ab") as f:
        f.write(b"\0" * 512)
    with pytest.raises(ManifestError, match="records"):
        check_shards(paths)
    # a converter that keeps its old manifest while writing (benchmarks) was killed or runs
    (tmp_path / "manifest.json").write_text(json.dumps(layouts["benchmarks"]))
    (tmp_path / "train-000001.tar.partial").write_bytes(b"")
    with pytest.raises(ManifestError, match="train-000001.tar.partial is an unfinished shard"):
        check_shards(paths[:1])
    (tmp_path / "train-000001.tar.partial").rename(tmp_path / "val-000000.tar.partial")
    assert check_shards(paths) == []  # another split's writer: not these shards
    (tmp_path / "val-000000.tar.partial").unlink()
    # an unfinished uco3d conversion has removed its subset from the manifest
    (tmp_path / "manifest.json").write_text(json.dumps({"splits": {}}))
    with pytest.raises(ManifestError, match="not listed"):
        check_shards(paths)
    # a manifest.json of some other tool: read, unchecked, with a note
    (tmp_path / "manifest.json").write_text(json.dumps({"name": "my shards"}))
    assert "no shards in a known layout" in check_shards(paths)[0]
    # a user's own shards without a manifest: a note, no error
    (tmp_path / "manifest.json").unlink()
    assert "has no manifest.json" in check_shards(paths)[0]
    # ... unless a writer left an unfinished file there
    (tmp_path / "train-000002.tar.partial").write_bytes(b"")
    with pytest.raises(ManifestError, match="interrupted"):
        check_shards(paths)


@pytest.mark.slow
def test_train_py_stops_on_a_killed_writers_folder_with_one_line_and_exit_2(tmp_path):
    write_shards(tmp_path / "d", "train", shards=2, groups_per_shard=2, V=4, size=48, P=60)
    (tmp_path / "d" / "train-000002.tar.partial").write_bytes(b"")
    cmd = [sys.executable, "train.py", "fit", "--config", "configs/demo.yaml"]
    cmd += ["--trainer.logger=false", "--trainer.callbacks=null", "--trainer.max_steps=1"]
    cmd += [f"--trainer.default_root_dir={tmp_path / 'run'}"]
    cmd += [f"--data.init_args.train_shards={tmp_path / 'd'}/train-*.tar"]
    for name in ("val_shards", "mapping_shards", "heldout_shards", "synthetic"):
        cmd += [f"--data.init_args.{name}=null"]
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "interrupted" in last
