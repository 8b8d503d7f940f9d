"""One rule for outputs (a run owns what it writes, nothing collides) and user errors exit 2.

* data prep: a rerun into a folder replaces the split's shard set, so the folder never holds a
  shard that its manifest does not list; every argument is checked before the output is
  touched, and bad arguments are one line with exit code 2.
* predict: output names never collide; bad ``--out``, ``--crop-size`` and ``--device`` are one
  line with exit code 2 before the model is loaded; evaluate refuses a shard with a pickle
  member the same way.
* training: concurrent runs in one ``runs/`` folder claim distinct versions, and W&B writes
  nothing outside the run folder.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from data_prep import benchmarks
from data_prep.synthetic import main as synthetic_main
from lightning_canon.data import synthetic
from lightning_canon.data.shards import ShardWriter

REPO = Path(__file__).resolve().parents[2]
SYNTH = dict(sequences=6, frames_per_sequence=2, image_size=16, seed=3, shard_size=1)


def _env(**extra: str) -> dict:
    return dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1", **extra)


def _run(*args: str, timeout: int = 240, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args],
        cwd=REPO,
        env=_env(**env),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _one_line_exit_2(proc: subprocess.CompletedProcess, *words: str) -> str:
    """The process failed as a user error: exit 2, one stderr line, no traceback."""
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def _in_process(main, argv: list[str], capsys) -> subprocess.CompletedProcess:
    """Run a CLI ``main`` here (faster than a subprocess); its exit code and output."""
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code
    captured = capsys.readouterr()
    code = code if isinstance(code, int) else 0
    return subprocess.CompletedProcess(argv, code, captured.out, captured.err)


def _benchmark_fixtures():
    """``tests/eval/fixtures_benchmarks.py``, loaded by path (pytest's importlib mode)."""
    name = "fixtures_benchmarks"
    if name not in sys.modules:
        path = REPO / "tests" / "eval" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


# ----------------------------------------------------------------------------------- data prep
def test_shard_writer_owns_its_prefix_in_the_folder(tmp_path):
    for name in ("train-000000.tar", "train-000003.tar", "train-000004.tar.partial"):
        (tmp_path / name).write_bytes(b"stale")
    others = ("val-000007.tar", "train_extra-000009.tar", "notes.txt")
    for name in others:
        (tmp_path / name).write_bytes(b"not ours")
    with ShardWriter(tmp_path, "train", max_samples=1) as writer:
        writer.write({"__key__": "a", "meta.json": b"{}"})
    assert sorted(p.name for p in tmp_path.glob("train-*")) == ["train-000000.tar"]
    assert (tmp_path / "train-000000.tar").read_bytes() != b"stale"
    assert all((tmp_path / name).read_bytes() == b"not ours" for name in others)


def test_benchmark_rerun_with_fewer_samples_leaves_no_stale_shard(tmp_path):
    from lightning_canon.evaluate import resolve_shards

    root = tmp_path / "pascal"
    root.mkdir()
    _benchmark_fixtures().write_pascal3d(root)
    out = tmp_path / "out"
    base = ["pascal3d", "--root", str(root), "--out", str(out), "--size", "32"]
    assert benchmarks.main([*base, "--samples-per-shard", "1"]) == 0
    assert len(list(out.glob("test-*.tar"))) >= 2
    assert benchmarks.main([*base, "--samples-per-shard", "1", "--limit", "1"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["shards"] == ["test-000000.tar"]
    assert sorted(p.name for p in out.glob("test-*")) == manifest["shards"]
    assert [Path(p).name for p in resolve_shards(str(out))] == manifest["shards"]
    assert not list(out.glob("*.partial"))


def test_synthetic_rerun_with_fewer_sequences_leaves_no_stale_shard(tmp_path):
    synthetic.generate_dataset(tmp_path, progress=False, **SYNTH)
    before = {p.name for p in tmp_path.glob("*.tar")}
    manifest = synthetic.generate_dataset(tmp_path, progress=False, **{**SYNTH, "sequences": 3})
    listed = {name for split in manifest["splits"].values() for name in split["shards"]}
    assert len(listed) < len(before)
    assert {p.name for p in tmp_path.glob("*.tar")} == listed


def test_synthetic_bad_argument_leaves_a_complete_dataset_untouched(tmp_path, capsys):
    synthetic.generate_dataset(tmp_path, progress=False, **SYNTH)
    files = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    # The real entry point once, the other arguments in this process.
    proc = _run("-m", "data_prep.synthetic", "--out", str(tmp_path), "--shard-size", "0")
    _one_line_exit_2(proc, "--shard-size")
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == files
    for flag, value in (
        ("--sequences", "0"),
        ("--image-size", "4"),
        ("--frames-per-sequence", "0"),
        ("--workers", "0"),
        ("--val-fraction", "1.5"),
    ):
        argv = ["--out", str(tmp_path), "--no-progress", flag, value]
        _one_line_exit_2(_in_process(synthetic_main, argv, capsys), flag)
        assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == files, flag


def test_synthetic_out_naming_a_file_is_a_user_error(tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("keep me")
    for out in (target, target / "sub"):
        argv = ["--out", str(out), "--sequences", "2", "--no-progress"]
        _one_line_exit_2(_in_process(synthetic_main, argv, capsys), "--out", "not a folder")
    assert target.read_text() == "keep me"


@pytest.mark.parametrize(
    "case",
    ["missing_root", "empty_root", "root_is_file", "out_is_file", "limit_0", "size_4", "shards_0"],
)
def test_benchmark_cli_user_errors_exit_2(tmp_path, case, capsys):
    root = tmp_path / "root"
    root.mkdir()
    (root / "Annotations").mkdir()  # not empty, but holds no entries
    out = tmp_path / "out"
    extra: list[str] = []
    if case == "missing_root":
        root = tmp_path / "nothing"
    elif case == "empty_root":
        root = tmp_path / "empty"
        root.mkdir()
    elif case == "root_is_file":
        root = tmp_path / "file"
        root.write_text("x")
    elif case == "out_is_file":
        out = tmp_path / "out.txt"
        out.write_text("keep me")
    else:
        flag = {"limit_0": "--limit", "size_4": "--size", "shards_0": "--samples-per-shard"}[case]
        extra = [flag, "4" if case == "size_4" else "0"]
    argv = ["pascal3d", "--root", str(root), "--out", str(out), *extra]
    if case == "missing_root":  # the real entry point once
        proc = _run("-m", "data_prep.benchmarks", *argv)
    else:
        proc = _in_process(benchmarks.main, argv, capsys)
    _one_line_exit_2(proc, "error:")
    if case == "out_is_file":
        assert out.read_text() == "keep me"
    else:
        assert not out.exists()


def test_benchmark_root_without_entries_is_a_user_error(tmp_path):
    root = tmp_path / "root"
    (root / "Annotations").mkdir(parents=True)
    with pytest.raises(benchmarks.BenchmarkInputError, match="--root"):
        benchmarks.convert("pascal3d", root, tmp_path / "out", show_progress=False)
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------- predict, evaluate
@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    import inference_helpers

    return inference_helpers.make_checkpoint(tmp_path_factory.mktemp("outputs_ckpt") / "run")


def _image(path: Path, seed: int) -> Path:
    import numpy as np
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.random.default_rng(seed).integers(0, 255, (40, 48, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(path)
    return path


def test_predict_output_names_never_collide(tiny_checkpoint, tmp_path, capsys):
    from lightning_canon import predict

    images = [
        _image(tmp_path / "x" / "d" / "a.png", 0),
        _image(tmp_path / "y" / "d" / "a.png", 1),
        _image(tmp_path / "y" / "d" / "a.jpg", 2),
        _image(tmp_path / "d_a.png", 3),
    ]
    out = tmp_path / "out"
    argv = ["--ckpt", str(tiny_checkpoint), *map(str, images), "--out", str(out)]
    assert predict.main(argv) in (predict.EXIT_OK, predict.EXIT_NO_POSE)
    records = [json.loads(p.read_text()) for p in sorted(out.glob("*.pose.json"))]
    assert sorted(r["image"] for r in records) == sorted(str(p) for p in images)
    assert len(list(out.glob("*.overlay.png"))) == len(images)
    # The same command line gives the same names.
    assert predict._output_stems(images) == predict._output_stems(list(images))
    assert len({s.casefold() for s in predict._output_stems(images)}) == len(images)


def test_predict_names_parent_folders_that_tell_images_apart():
    from lightning_canon.predict import _output_stems

    assert _output_stems([Path("/r/x/d/a.png"), Path("/r/y/d/a.png")]) == ["x_d_a", "y_d_a"]
    assert _output_stems([Path("/r/d/a.png"), Path("/r/d/a.jpg")]) == ["a_png", "a_jpg"]
    assert _output_stems([Path("/r/A.png"), Path("/s/a.png")]) == ["r_A", "s_a"]
    names = _output_stems([Path("/r/x/d/a.png"), Path("/r/y/d/a.png"), Path("/r/x_d_a.png")])
    assert len(set(names)) == 3


def test_predict_refuses_an_image_given_twice(tiny_checkpoint, tmp_path, capsys):
    from lightning_canon import predict

    image = _image(tmp_path / "a.png", 0)
    argv = ["--ckpt", str(tiny_checkpoint), str(image), str(tmp_path / "." / "a.png")]
    code = predict.main([*argv, "--out", str(tmp_path / "out")])
    assert code == predict.EXIT_BAD_INPUT
    assert "given twice" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def _unloadable_checkpoint(tmp_path: Path) -> Path:
    """A checkpoint that fails to load: an error about it means the model load was reached."""
    path = tmp_path / "not_reached.ckpt"
    path.write_bytes(b"never read")
    return path


def _unwritable_outs(tmp_path: Path) -> list[Path]:
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    outs = [a_file, a_file / "sub"]
    if Path("/proc/self").is_dir():  # nobody, root included, can make a folder in /proc
        outs.append(Path("/proc/lightning_canon_out"))
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        outs.append(locked / "out")
    return outs


def test_predict_argument_errors_exit_2_before_the_model_loads(tmp_path, capsys):
    import torch

    from lightning_canon import predict

    image = _image(tmp_path / "a.png", 0)
    ckpt = _unloadable_checkpoint(tmp_path)
    base = ["--ckpt", str(ckpt), str(image)]
    cases = [[*base, "--out", str(out)] for out in _unwritable_outs(tmp_path)]
    good_out = ["--out", str(tmp_path / "out")]
    cases += [[*base, *good_out, "--crop-size", "4"], [*base, *good_out, "--device", "bogus"]]
    if not torch.cuda.is_available():
        cases.append([*base, *good_out, "--device", "cuda"])
    for argv in cases:
        proc = _in_process(predict.main, argv, capsys)
        line = _one_line_exit_2(proc, "error:")
        assert str(ckpt) not in line, (argv, line)  # refused before the checkpoint is read
    assert not (tmp_path / "out").exists()


def test_predict_crop_size_the_network_cannot_take_is_exit_2(tiny_checkpoint, tmp_path, capsys):
    from lightning_canon import predict

    image = _image(tmp_path / "a.png", 0)
    argv = ["--ckpt", str(tiny_checkpoint), str(image), "--out", str(tmp_path / "out")]
    line = _one_line_exit_2(_in_process(predict.main, [*argv, "--crop-size", "13"], capsys))
    assert "patch size" in line and "13" in line
    assert not (tmp_path / "out").exists()


def test_predict_unwritable_out_through_the_entry_point(tmp_path):
    image = _image(tmp_path / "a.png", 0)
    ckpt = _unloadable_checkpoint(tmp_path)
    out = tmp_path / "a_file" / "sub"
    (tmp_path / "a_file").write_text("x")
    proc = _run("-m", "lightning_canon.predict", "--ckpt", str(ckpt), str(image), "--out", str(out))
    assert "not a folder" in _one_line_exit_2(proc, "--out")


def _pickle_shard(folder: Path) -> Path:
    """A copy of a good evaluation shard with one extra ``.pickle`` member."""
    import io
    import tarfile

    import inference_helpers

    data = inference_helpers.make_shards(folder / "clean", sequences=2, frames=1, size=32)
    clean = sorted(Path(data).glob("*.tar"))[0]
    bad = folder / "bad" / "test-000000.tar"
    bad.parent.mkdir(parents=True)
    with tarfile.open(clean) as src, tarfile.open(bad, "w") as dst:
        members = [(m, src.extractfile(m).read()) for m in src if m.isfile()]
        for member, payload in members:
            dst.addfile(member, io.BytesIO(payload))
        key = members[0][0].name.partition(".")[0]
        evil = tarfile.TarInfo(f"{key}.extra.pickle")
        payload = b"\x80\x04\x95\x00\x00\x00\x00\x00\x00\x00\x00."
        evil.size = len(payload)
        dst.addfile(evil, io.BytesIO(payload))
    return bad


def test_evaluate_refuses_a_pickle_member_before_the_model_loads(tiny_checkpoint, tmp_path, capsys):
    from lightning_canon import evaluate

    bad = _pickle_shard(tmp_path)
    out = tmp_path / "report"
    for ckpt in (_unloadable_checkpoint(tmp_path), tiny_checkpoint):
        argv = ["--ckpt", str(ckpt), "--data", str(bad), "--out", str(out), "--no-progress"]
        line = _one_line_exit_2(_in_process(evaluate.main, argv, capsys), "pickle")
        assert str(ckpt) not in line
    assert not out.exists()


def test_evaluate_argument_errors_exit_2_before_the_model_loads(tmp_path, capsys):
    import inference_helpers

    from lightning_canon import evaluate

    data = inference_helpers.make_shards(tmp_path / "data", sequences=2, frames=1, size=32)
    ckpt = _unloadable_checkpoint(tmp_path)
    base = ["--ckpt", str(ckpt), "--data", str(data), "--no-progress"]
    good_out = ["--out", str(tmp_path / "report")]
    cases = [[*base, "--out", str(out)] for out in _unwritable_outs(tmp_path)]
    cases += [[*base, *good_out, "--device", "bogus"], [*base, *good_out, "--crop-size", "0"]]
    for argv in cases:
        line = _one_line_exit_2(_in_process(evaluate.main, argv, capsys), "error:")
        assert str(ckpt) not in line, (argv, line)


# ---------------------------------------------------------------------------------- training
def _claim_in_a_process(args):
    from lightning_canon.training.run_folder import claim_version

    root, barrier = args
    barrier.wait()  # all processes claim at the same moment
    return claim_version(root)


def test_concurrent_claims_get_distinct_versions(tmp_path):
    import multiprocessing

    from lightning_canon.training.run_folder import claim_version

    (tmp_path / "version_2").mkdir()
    (tmp_path / "version_x").mkdir()
    context = multiprocessing.get_context("fork" if os.name == "posix" else "spawn")
    n = 6
    with context.Manager() as manager:
        barrier = manager.Barrier(n)
        with context.Pool(n) as pool:
            versions = pool.map(_claim_in_a_process, [(tmp_path, barrier)] * n)
    assert sorted(versions) == list(range(3, 3 + n))
    assert claim_version(tmp_path) == 3 + n


def test_all_loggers_and_wandb_folders_use_the_claimed_run_folder(tmp_path, monkeypatch):
    from lightning.pytorch import Trainer
    from lightning.pytorch.loggers import CSVLogger, WandbLogger

    from lightning_canon.training.run_folder import WANDB_FOLDER_VARIABLES, claim_run_folder

    for variable in WANDB_FOLDER_VARIABLES:
        monkeypatch.delenv(variable, raising=False)
    runs = tmp_path / "runs"
    (runs / "demo" / "version_0").mkdir(parents=True)  # an earlier run
    loggers = [
        CSVLogger(save_dir=runs, name="demo"),
        CSVLogger(save_dir=runs, name="demo"),  # a second logger of the same run
        CSVLogger(save_dir=runs, name="other", version=7),  # an explicit version is kept
        WandbLogger(save_dir=runs / "demo", offline=True, project="p", name="demo"),
    ]
    trainer = Trainer(logger=loggers, enable_progress_bar=False, enable_checkpointing=False)
    run = claim_run_folder(trainer)
    assert run == runs / "demo" / "version_1" and run.is_dir()
    assert loggers[0].log_dir == loggers[1].log_dir == str(run)
    assert loggers[2].version == 7
    assert loggers[3].save_dir == str(run) and loggers[3]._wandb_init["dir"] == str(run)
    assert trainer.log_dir == str(run)
    for variable, sub in WANDB_FOLDER_VARIABLES.items():
        assert os.environ[variable] == str((run / "wandb" / sub).resolve())
    # A second run beside it claims the next version.
    again = Trainer(logger=CSVLogger(save_dir=runs, name="demo"), enable_progress_bar=False)
    assert claim_run_folder(again) == runs / "demo" / "version_2"


def test_checkpoint_partials_never_collide_and_stale_ones_are_removed(tmp_path):
    import torch

    from lightning_canon.training.reliability import AtomicCheckpointIO

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], text=True,
                          capture_output=True, check=True)  # fmt: skip
    dead = int(gone.stdout)
    folder = tmp_path / "ckpts"
    folder.mkdir()
    stale = [folder / f".last.ckpt.{dead}.0badc0de.partial", folder / ".last.ckpt.partial"]
    live = folder / f".last.ckpt.{os.getppid()}.0123abcd.partial"  # a save under way elsewhere
    for path in [*stale, live]:
        path.write_bytes(b"half a checkpoint")
    before = {p.name for p in folder.iterdir()}
    seen: list[str] = []
    real_save = torch.save

    def spy(obj, f, *args, **kwargs):  # the partial being written: the one new file
        seen.extend(p.name for p in folder.iterdir() if p.name not in before | {"last.ckpt"})
        real_save(obj, f, *args, **kwargs)

    io = AtomicCheckpointIO()
    torch.save = spy
    try:
        io.save_checkpoint({"global_step": 1}, folder / "last.ckpt")
        io.save_checkpoint({"global_step": 2}, folder / "last.ckpt")
    finally:
        torch.save = real_save
    assert sorted(p.name for p in folder.iterdir()) == sorted(["last.ckpt", live.name])
    assert io.load_checkpoint(folder / "last.ckpt")["global_step"] == 2
    assert len(seen) == 2 and seen[0] != seen[1]  # a fresh partial name per save
    assert all(name.startswith(f".last.ckpt.{os.getpid()}.") for name in seen)


def _training_overrides(root: Path, data: Path, synthetic_args: dict) -> dict:
    from training_helpers import tiny_model_override

    return {
        "trainer": {
            "max_steps": 3,
            "log_every_n_steps": 1,
            "enable_progress_bar": False,
            "enable_model_summary": False,
            "logger": [
                {
                    "class_path": "lightning.pytorch.loggers.CSVLogger",
                    "init_args": {"save_dir": str(root / "runs"), "name": "tiny"},
                },
                {
                    "class_path": "lightning.pytorch.loggers.WandbLogger",
                    "init_args": {
                        "offline": True,
                        "save_dir": str(root / "runs" / "tiny"),
                        "project": "lightning_canon",
                        "name": "tiny",
                    },
                },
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
                "crop_size": 32,
                "num_workers": 0,
                "epoch_groups": 4,
                "max_eval_groups": 2,
                "synthetic": synthetic_args,
            }
        },
    }


@pytest.mark.slow
def test_two_trainings_started_together_get_their_own_run_folders(tmp_path):
    import csv

    import torch
    import yaml

    root = tmp_path
    data = root / "data"
    synthetic_args = {
        "out_dir": str(data), "sequences": 12, "frames_per_sequence": 3, "image_size": 48,
        "seed": 0, "val_fraction": 0.2, "workers": 1, "progress": False,
    }  # fmt: skip
    synthetic.generate_dataset(**synthetic_args)  # ready, so neither run regenerates it
    config = root / "tiny.yaml"
    config.write_text(yaml.safe_dump(_training_overrides(root, data, synthetic_args)))
    home = root / "home"
    home.mkdir()
    env = {k: v for k, v in _env(HOME=str(home)).items() if not k.startswith(("WANDB_", "XDG_"))}
    base = [sys.executable, str(REPO / "train.py"), "fit", "--config",
            str(REPO / "configs" / "demo.yaml"), "--config", str(config)]  # fmt: skip
    procs = [
        subprocess.Popen([*base, "--trainer.max_steps", str(steps)], cwd=REPO, env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        for steps in (3, 4)
    ]  # fmt: skip
    for proc in procs:
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err[-4000:]

    tiny = root / "runs" / "tiny"
    assert sorted(p.name for p in tiny.iterdir()) == ["version_0", "version_1"]
    steps_seen = set()
    for run in sorted(tiny.iterdir()):
        max_steps = yaml.safe_load((run / "config.yaml").read_text())["trainer"]["max_steps"]
        ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
        assert ckpt["global_step"] == max_steps, run
        with open(run / "metrics.csv") as f:
            logged = [int(r["step"]) for r in csv.DictReader(f) if r["step"]]
        assert max(logged) == max_steps - 1, (run, logged)
        assert len(list((run / "wandb").glob("offline-run-*"))) == 1, run
        assert not list((run / "checkpoints").glob(".*.partial"))
        steps_seen.add(max_steps)
    assert steps_seen == {3, 4}
    # W&B wrote nothing outside the run folders (its debug logs went to <run>/wandb/cache).
    assert not [p for p in home.rglob("*") if "wandb" in str(p.relative_to(home))], sorted(
        str(p) for p in home.rglob("*")
    )
    assert any((tiny / "version_0" / "wandb" / "cache").rglob("*.log"))
