"""uCO3D conversion at scale: parts (a Slurm array as separate processes), merge, Ray, URLs.

Every path must give the same shard bytes as one process converting everything.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from data_prep.uco3d import (
    MANIFEST,
    PARTS,
    ConversionError,
    ConvertConfig,
    convert,
    convert_ray,
    main,
    merge,
    part_range,
)
from data_prep.uco3d_fixture import make_fixture
from data_prep.uco3d_format import SetListIndex, set_list_path
from lightning_canon.data.manifest import ManifestError, check_shards

REPO = Path(__file__).resolve().parents[2]
SIZE = 64
#: 6 sequences, one shard each (the faulty one gives a shard record without a tar)
NUM_SEQUENCES = 5
CONVERT_ARGS = ["--views", "4", "--groups-per-sequence", "1", "--size", str(SIZE)]
CONVERT_ARGS += ["--sequences-per-shard", "1", "--workers", "0", "--points", "256"]


def _config(root: Path, out, **kw) -> ConvertConfig:
    defaults = dict(
        views=4, groups_per_sequence=1, size=SIZE, sequences_per_shard=1, workers=0, points=256
    )
    return ConvertConfig(root=root, out=out, **{**defaults, **kw})


def _hashes(out: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.glob("*.tar"))}


def _cli(*args: object, **popen) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "data_prep.uco3d", *map(str, args)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        cmd,
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        **popen,
    )


def _run(*args: object) -> subprocess.CompletedProcess:
    proc = _cli(*args)
    _, err = proc.communicate(timeout=300)
    return subprocess.CompletedProcess(proc.args, proc.returncode, "", err)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("uco3d_scale")
    root = base / "root"
    make_fixture(root, num_sequences=NUM_SEQUENCES, faults=("empty_mask",), num_frames=8)
    reference = base / "reference"
    start = time.perf_counter()
    split = convert(_config(root, reference), show_progress=False)
    seconds = time.perf_counter() - start
    return base, root, reference, split, seconds


def _listed_once(out: Path, subset: str = "train") -> dict:
    manifest = json.loads((out / MANIFEST).read_text())
    split = manifest["splits"][subset]
    files = [s["file"] for s in split["shard_files"]]
    assert len(files) == len(set(files)) and files == split["shards"]
    assert set(files) == {p.name for p in out.glob(f"{subset}-*.tar")}
    return split


def test_part_ranges_cover_every_shard_once():
    for shards in (0, 1, 5, 6, 64, 2655):
        for parts in (1, 2, 3, 7, 100):
            got = [i for p in range(parts) for i in part_range(shards, p, parts)]
            assert got == list(range(shards)), (shards, parts)


def test_reference_has_a_shard_without_samples(world):
    _, _, reference, split, _ = world
    assert split["num_sequences"] == NUM_SEQUENCES + 1 and split["num_skipped"] == 1
    assert len(split["shards"]) == NUM_SEQUENCES  # the faulty sequence's shard has no tar
    assert split["timing"]["parts"] == 1
    _listed_once(reference)
    assert check_shards([reference / s for s in split["shards"]]) == []


def test_array_parts_as_processes_then_merge_equal_one_process(world):
    """A Slurm array in miniature: index step, three concurrent ``--part i/3`` processes, merge."""
    base, root, reference, ref_split, _ = world
    out = base / "array"
    index = _run("index", "--root", root, "--out", out)
    assert index.returncode == 0, index.stderr
    assert (out / "set_list_index-train.sqlite").is_file()
    start = time.perf_counter()
    procs = [
        _cli("--root", root, "--out", out, "--part", f"{i}/3", *CONVERT_ARGS) for i in range(3)
    ]
    errors = [p.communicate(timeout=300)[1] for p in procs]
    parts_seconds = time.perf_counter() - start
    assert [p.returncode for p in procs] == [0, 0, 0], errors
    # mid-conversion: parts done, no manifest.json yet; readers read unchecked with a note
    assert not (out / MANIFEST).exists()
    notes = check_shards(sorted(out.glob("train-*.tar")))
    assert len(notes) == 1 and "has no manifest.json" in notes[0]
    merged = _run("merge", "--out", out)
    assert merged.returncode == 0, merged.stderr
    assert _hashes(out) == _hashes(reference)
    split = _listed_once(out)
    assert split["shard_files"] == ref_split["shard_files"]
    assert split["converted"] == ref_split["converted"] and split["skipped"] == ref_split["skipped"]
    assert split["timing"]["parts"] == 3
    assert check_shards([out / s for s in split["shards"]]) == []
    print(f"array: 3 processes {NUM_SEQUENCES + 1} sequences in {parts_seconds:.1f} s")


def test_a_lost_part_is_refused_by_merge_and_rerun_alone(world, tmp_path):
    base, root, reference, _, _ = world
    out = tmp_path / "lost"
    for i in range(3):
        convert(_config(root, out, part=(i, 3)), show_progress=False)
    # part 1 lost on its machine: its shards, records and part manifest are gone
    for i in part_range(NUM_SEQUENCES + 1, 1, 3):
        (out / f"train-{i:06d}.tar").unlink(missing_ok=True)
        (out / PARTS / f"train-{i:06d}.json").unlink()
    (out / PARTS / "manifest.train.part-1-of-3.json").unlink()
    with pytest.raises(ConversionError, match=r"1 of 3 parts .* --part 1/3"):
        merge(out)
    assert not (out / MANIFEST).exists()
    again = convert(_config(root, out, part=(1, 3)), show_progress=False)
    assert again["timing"]["this_run_sequences"] == 2  # only its own shards were redone
    merge(out)
    assert _hashes(out) == _hashes(reference)
    _listed_once(out)


def test_merge_checks_every_shard(world, tmp_path):
    base, root, reference, _, _ = world
    out = tmp_path / "bad"
    for i in range(2):
        convert(_config(root, out, part=(i, 2)), show_progress=False)
    shard = out / "train-000001.tar"
    data = bytearray(shard.read_bytes())
    data[600] ^= 0xFF  # same size, other bytes
    shard.write_bytes(bytes(data))
    with pytest.raises(ConversionError, match=r"sha256 .* --part 0/2"):
        merge(out)
    shard.unlink()
    with pytest.raises(ConversionError, match="missing"):
        merge(out)
    convert(_config(root, out, part=(0, 2)), show_progress=False)  # finds its shard gone: redoes it
    (out / "train-000999.tar").write_bytes(b"stray")
    with pytest.raises(ConversionError, match="train-000999.tar is listed by no part"):
        merge(out)
    (out / "train-000999.tar").unlink()
    (out / "train-000004.tar.partial").write_bytes(b"a part is writing")
    with pytest.raises(ConversionError, match="unfinished"):
        merge(out)
    (out / "train-000004.tar.partial").unlink()
    merge(out)
    assert _hashes(out) == _hashes(reference)


def test_a_part_leaves_other_parts_files_alone(world, tmp_path):
    """A part starting (or restarting) must not delete what other machines are writing."""
    _, root, _, _, _ = world
    out = tmp_path / "shared"
    convert(_config(root, out, part=(0, 3)), show_progress=False)
    other = [f"train-{i:06d}.tar.partial" for i in part_range(NUM_SEQUENCES + 1, 2, 3)]
    for name in other:
        (out / name).write_bytes(b"part 2 is writing this")
    (out / PARTS / "train-000005.json.partial").write_text("{")
    own = out / "train-000000.tar.partial"
    own.write_bytes(b"left by a killed part 0")
    convert(_config(root, out, part=(0, 3)), show_progress=False)
    assert all((out / name).exists() for name in other)
    assert (out / PARTS / "train-000005.json.partial").exists()
    assert not own.exists()
    # and a reader refuses the folder while a writer's file is there
    with pytest.raises(ManifestError, match="interrupted"):
        check_shards(sorted(out.glob("train-*.tar")))


def test_a_killed_part_process_rerun_alone_completes_the_dataset(world, tmp_path):
    base, root, reference, _, _ = world
    out = tmp_path / "killed"
    for i in (0, 2):
        convert(_config(root, out, part=(i, 3)), show_progress=False)
    proc = _cli("--root", root, "--out", out, "--part", "1/3", *CONVERT_ARGS)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if list((out / PARTS).glob("train-00000[23].json")):
            break
        time.sleep(0.01)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    if proc.returncode != 0:  # killed before it finished: merge must refuse
        with pytest.raises(ConversionError, match="--part 1/3"):
            merge(out)
    rerun = _run("--root", root, "--out", out, "--part", "1/3", *CONVERT_ARGS)
    assert rerun.returncode == 0, rerun.stderr
    merge(out)
    assert _hashes(out) == _hashes(reference)
    _listed_once(out)


def test_memory_url_output_equals_local(world):
    fsspec = pytest.importorskip("fsspec")
    _, root, reference, ref_split, _ = world
    url = "memory://uco3d-scale/out"
    split = convert(_config(root, url), show_progress=False)
    fs = fsspec.filesystem("memory")
    remote = {
        Path(p).name: hashlib.sha256(fs.cat_file(p)).hexdigest()
        for p in fs.glob("/uco3d-scale/out/train-*.tar")
    }
    assert remote == _hashes(reference)
    assert split["shard_files"] == ref_split["shard_files"]
    manifest = json.loads(fs.cat_file("/uco3d-scale/out/" + MANIFEST))
    assert manifest["splits"]["train"]["shard_files"] == ref_split["shard_files"]
    assert not [p for p in fs.find("/uco3d-scale/out") if p.endswith(".partial")]
    # parts to a URL, then merge there
    parts_url = "memory://uco3d-scale/parts"
    for i in range(2):
        convert(_config(root, parts_url, part=(i, 2)), show_progress=False)
    assert merge(parts_url)["shard_files"] == ref_split["shard_files"]
    fs.rm("/uco3d-scale", recursive=True)


@pytest.fixture
def s3_server(monkeypatch):
    """A local S3 (moto's server) that s3fs reaches through ``AWS_ENDPOINT_URL``."""
    pytest.importorskip("s3fs")
    server_mod = pytest.importorskip("moto.server")
    server = server_mod.ThreadedMotoServer(port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    env = dict(AWS_ENDPOINT_URL=f"http://{host}:{port}", AWS_ACCESS_KEY_ID="test")
    env.update(AWS_SECRET_ACCESS_KEY="test", AWS_DEFAULT_REGION="us-east-1")
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    import fsspec

    fs = fsspec.filesystem("s3", skip_instance_cache=True)
    fs.mkdir("shards")
    yield fs
    server.stop()


def test_s3_output_equals_local(world, s3_server, tmp_path):
    _, root, reference, ref_split, _ = world
    for i in range(2):
        cfg = _config(root, "s3://shards/uco3d", part=(i, 2), stage=tmp_path / "stage")
        convert(cfg, show_progress=False)
    assert merge("s3://shards/uco3d")["shard_files"] == ref_split["shard_files"]
    s3_server.invalidate_cache()
    remote = {
        Path(p).name: hashlib.sha256(s3_server.cat_file(p)).hexdigest()
        for p in s3_server.glob("shards/uco3d/train-*.tar")
    }
    assert remote == _hashes(reference)
    assert not [p for p in s3_server.find("shards/uco3d") if p.endswith(".partial")]
    assert not list((tmp_path / "stage").rglob("*.partial"))  # staged shards are removed


FAKE_SBATCH = """#!{python}
# A stand-in for Slurm's sbatch: runs the --wrap command at once, for each array index with
# SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT set as Slurm sets them; logs its arguments.
import json, os, subprocess, sys
args = sys.argv[1:]
opts = dict(a[2:].split("=", 1) for a in args if a.startswith("--") and "=" in a)
with open(os.environ["FAKE_SBATCH_LOG"], "a") as log:
    log.write(json.dumps(opts) + "\\n")
ids = [None]
if "array" in opts:
    lo, hi = map(int, opts["array"].split("-"))
    ids = list(range(lo, hi + 1))
for i in ids:
    env = dict(os.environ)
    if i is not None:
        env.update(SLURM_ARRAY_TASK_ID=str(i), SLURM_ARRAY_TASK_COUNT=str(len(ids)))
    if subprocess.run(["bash", "-c", opts["wrap"]], env=env).returncode:
        sys.exit(1)
print(1000 + len(open(os.environ["FAKE_SBATCH_LOG"]).readlines()))
"""


@pytest.mark.slow
def test_slurm_script_runs_an_array_then_a_merge(world, tmp_path):
    """scripts/uco3d_slurm.sh against a stand-in sbatch: index, 3 array tasks, merge afterok."""
    _, root, reference, _, _ = world
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    sbatch = bin_dir / "sbatch"
    sbatch.write_text(FAKE_SBATCH.format(python=sys.executable))
    sbatch.chmod(0o755)
    log = tmp_path / "sbatch.log"
    out = tmp_path / "slurm out"  # a space: the commands must be quoted
    env = {**os.environ, "PYTHONPATH": str(REPO), "FAKE_SBATCH_LOG": str(log)}
    env.update(PATH=f"{bin_dir}:{os.environ['PATH']}", CPUS_PER_TASK="0")
    args = [str(a) for a in CONVERT_ARGS if a not in ("--workers", "0")]
    cmd = ["bash", str(REPO / "scripts" / "uco3d_slurm.sh"), str(root), str(out), "3", *args]
    done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    assert calls[0]["array"] == "0-2" and "--part $SLURM_ARRAY_TASK_ID/" in calls[0]["wrap"]
    assert calls[1]["dependency"] == "afterok:1001" and " merge " in calls[1]["wrap"]
    assert _hashes(out) == _hashes(reference)
    assert _listed_once(out)["timing"]["parts"] == 3


def test_racing_index_builds_are_safe(world, tmp_path):
    _, root, _, _, _ = world
    index = tmp_path / "set_list_index-train.sqlite"
    names, errors = [], []

    def build() -> None:
        try:
            db = SetListIndex(set_list_path(root, "all-categories"), "train", index)
            names.append(db.sequence_names())
            db.close()
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=build) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(names) == 4 and all(n == names[0] for n in names)
    assert len(names[0]) == NUM_SEQUENCES + 1
    assert not list(tmp_path.glob("*.partial"))


@pytest.mark.parametrize(
    "args, named",
    [
        (["--part", "3/3"], "--part must be I/N with 0 <= I < N"),
        (["--part", "one"], "--part must be I/N"),
        (["--parts", "2"], "--parts goes with --ray"),
        (["--ray", "--part", "0/2"], "--ray converts every part"),
    ],
)
def test_part_errors_exit_2_with_one_line(world, tmp_path, capsys, args, named):
    _, root, _, _, _ = world
    with pytest.raises(SystemExit) as exit_:
        main(["--root", str(root), "--out", str(tmp_path / "out"), *args])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and named in err, err
    assert not (tmp_path / "out").exists()


def test_merge_without_parts_exits_2_with_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["merge", "--out", str(tmp_path)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "holds no conversion" in err


def test_merge_refuses_parts_of_other_settings(world, tmp_path):
    _, root, _, _, _ = world
    out = tmp_path / "mixed"
    convert(_config(root, out, part=(0, 2)), show_progress=False)
    with pytest.raises(ConversionError, match="other settings"):
        convert(_config(root, out, part=(1, 2), size=SIZE * 2), show_progress=False)


@pytest.mark.slow
def test_ray_parts_equal_one_process(world, tmp_path):
    """The Ray path on a local 2-CPU instance. Ray is the ``cluster`` extra, not ``dev``: the
    default CI does not install it and this test skips there."""
    ray = pytest.importorskip("ray", reason="ray is the optional 'cluster' extra")
    _, root, reference, ref_split, _ = world
    out = tmp_path / "ray"
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}},
    )
    try:
        split = convert_ray(_config(root, out), parts=3)
    finally:
        ray.shutdown()
    assert _hashes(out) == _hashes(reference)
    assert split["shard_files"] == ref_split["shard_files"] and split["timing"]["parts"] == 3
    _listed_once(out)
    assert check_shards([out / s for s in split["shards"]]) == []


def test_ray_missing_is_one_line(world, tmp_path, monkeypatch):
    _, root, _, _, _ = world
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ConversionError, match=r"pip install -e '\.\[cluster\]'"):
        convert_ray(replace(_config(root, tmp_path / "out")))
