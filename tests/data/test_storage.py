"""Shards read by URL: fsspec ``memory://`` in-process, ``file://``, ``pipe:``, and ``s3://``
against a moto server on loopback (slow; skipped without ``moto[server]`` and ``s3fs``).

The reference in every test is the same shards read from local paths: the same bytes, the same
decoded samples in the same order.
"""

import json
import os
import shlex
import socket
import subprocess
import sys
import time
import uuid

import fsspec
import numpy as np
import pytest

from lightning_canon.data import storage
from lightning_canon.data.manifest import ManifestError, ManifestWarning, check_shards
from lightning_canon.data.pipeline import GroupStream, expand_shards
from tests.data.test_pipeline import write_shards


def groups_of(shards, with_ground_truth=False):
    stream = GroupStream(
        shards,
        lambda g, rng: {"key": g.key, "group": g},
        batch_size=1,
        with_ground_truth=with_ground_truth,
    )
    return [(b["key"][0], b["group"][0]) for b in stream]


def assert_same_groups(got, ref):
    assert [k for k, _ in got] == [k for k, _ in ref]
    for (_, a), (_, b) in zip(got, ref, strict=True):
        assert a.meta == b.meta
        for name in ("rgb", "mask", "K", "R_cam_seq", "t_cam_seq", "points"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def upload(local_paths, url_folder, manifest=True, sizes=False):
    """Copy local shards to ``url_folder`` (an fsspec URL) with a manifest as data_prep writes."""
    fs, folder = fsspec.core.url_to_fs(url_folder)
    for path in local_paths:
        fs.put_file(path, f"{folder}/{os.path.basename(path)}")
    names = [os.path.basename(p) for p in local_paths]
    if manifest:
        entry = {"shards": names}
        if sizes:
            entry["shard_files"] = [
                {"file": n, "bytes": os.path.getsize(p)}
                for n, p in zip(names, local_paths, strict=True)
            ]
        fs.pipe_file(f"{folder}/manifest.json", json.dumps({"splits": {"train": entry}}).encode())
    return fs, folder


@pytest.fixture
def memory_folder():
    url = f"memory://bucket-{uuid.uuid4().hex[:8]}/uco3d"
    yield url
    fs, path = fsspec.core.url_to_fs(url)
    if fs.exists(path):
        fs.rm(path, recursive=True)


def test_memory_url_reads_the_same_bytes_and_samples_as_local(tmp_path, memory_folder):
    local = write_shards(tmp_path, shards=3, groups_per_shard=2, V=2, size=32, P=20)
    upload(local, memory_folder, sizes=True)
    with warnings_as_errors():
        urls = expand_shards(f"{memory_folder}/train-*.tar")  # remote glob + manifest check
    assert [u.rsplit("/", 1)[-1] for u in urls] == [os.path.basename(p) for p in local]
    assert all(u.startswith("memory://") for u in urls)
    for url, path in zip(urls, local, strict=True):
        with storage.open_shard(url) as f, open(path, "rb") as g:
            assert f.read() == g.read()
    assert_same_groups(groups_of(urls), groups_of(local))
    # brace notation is expanded before the store is asked
    assert expand_shards(f"{memory_folder}/train-{{000000..000001}}.tar") == urls[:2]


def test_file_url_and_pipe_read_the_same_samples(tmp_path):
    local = write_shards(tmp_path, shards=2, groups_per_shard=2, V=2, size=32, P=20)
    ref = groups_of(local)
    with warnings_as_errors(except_=ManifestWarning):  # no manifest in tmp_path
        file_urls = expand_shards(f"file://{tmp_path}/train-*.tar")
    assert file_urls == local
    piped = [f"pipe:cat {shlex.quote(p)}" for p in local]
    with pytest.warns(ManifestWarning, match="pipe: shard"):
        assert expand_shards(",".join(piped)) == sorted(piped)
    assert_same_groups(groups_of(piped), ref)


def test_pipe_shards_are_read_unchecked():
    notes = check_shards(["pipe:cat a.tar", "pipe:cat b.tar"])
    assert notes == [notes[0]] and "2 pipe: shard(s) are read unchecked" in notes[0]


def test_remote_pattern_matching_nothing_names_it(memory_folder):
    with pytest.raises(FileNotFoundError, match="matches no existing file"):
        expand_shards(f"{memory_folder}/train-*.tar")


def test_unknown_protocol_is_one_clear_error():
    with pytest.raises(ValueError, match="cannot read nosuch://"):
        expand_shards("nosuch://bucket/train-*.tar")


def test_manifest_checks_hold_on_a_remote_folder(tmp_path, memory_folder):
    local = write_shards(tmp_path, shards=3, groups_per_shard=1, V=2, size=32, P=20)
    fs, folder = upload(local[:2], memory_folder, sizes=True)
    listed = expand_shards(f"{memory_folder}/train-*.tar")
    assert len(listed) == 2
    # a stray shard next to the listed ones: the folder mixes runs
    fs.put_file(local[2], f"{folder}/train-000002.tar")
    with pytest.raises(ManifestError, match="train-000002.tar is not listed"):
        expand_shards(f"{memory_folder}/train-*.tar")
    with pytest.raises(ManifestError, match="train-000002.tar is not listed"):
        expand_shards(listed)  # even when only listed shards are read
    fs.rm(f"{folder}/train-000002.tar")
    # a replaced shard: another size than recorded
    fs.pipe_file(f"{folder}/train-000001.tar", b"\0" * 512)
    with pytest.raises(ManifestError, match="records"):
        expand_shards(listed)
    fs.put_file(local[1], f"{folder}/train-000001.tar")
    # a writer's unfinished file
    fs.pipe_file(f"{folder}/train-000002.tar.partial", b"")
    with pytest.raises(ManifestError, match="unfinished shard"):
        expand_shards(listed)
    fs.rm(f"{folder}/train-000002.tar.partial")
    # no manifest: read unchecked, with a warning
    fs.rm(f"{folder}/manifest.json")
    with pytest.warns(ManifestWarning, match="has no manifest.json"):
        assert expand_shards(f"{memory_folder}/train-*.tar") == listed


class warnings_as_errors:
    """Fail on any warning (but ``except_``) inside the block."""

    def __init__(self, except_=None):
        self.except_ = except_

    def __enter__(self):
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("error")
        if self.except_ is not None:
            warnings.simplefilter("ignore", self.except_)
        return self

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)


@pytest.mark.slow  # ~10 s alone, a minute on a loaded machine
def test_throughput_script_reads_local_and_memory(tmp_path):
    write_shards(tmp_path, shards=2, groups_per_shard=2, V=4, size=64, P=60)
    cmd = [sys.executable, "scripts/loader_throughput.py", "--shards", f"{tmp_path}/train-*.tar"]
    small = ["--batches", "1", "--runs", "1", "--groups-per-batch", "1", "--views", "2"]
    small += ["--crop-size", "32", "--num-points", "20", "--shuffle-buffer", "0"]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    proc = subprocess.run([*cmd, "--via-memory", *small], capture_output=True, text=True, cwd=root)
    assert proc.returncode == 0, proc.stderr
    assert "memory:///throughput/*.tar" in proc.stdout and "(same run)" in proc.stdout
    bad = subprocess.run(
        [*cmd[:3], f"{tmp_path}/none-*.tar"], capture_output=True, text=True, cwd=root
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "matches no" in bad.stderr


# -- s3:// against a local moto server ------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def moto_s3(monkeypatch):
    """An S3 endpoint on loopback (moto's server), credentials and endpoint in the environment."""
    pytest.importorskip("s3fs")
    pytest.importorskip("moto.server")
    pytest.importorskip("flask_cors")
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    pytest.skip("moto server did not start")
                time.sleep(0.2)
        endpoint = f"http://127.0.0.1:{port}"
        monkeypatch.setenv("AWS_ENDPOINT_URL", endpoint)
        monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
        monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
        import s3fs

        s3fs.S3FileSystem.clear_instance_cache()
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@pytest.mark.slow
def test_s3_url_reads_the_same_samples_as_local(tmp_path, moto_s3):
    local = write_shards(tmp_path, shards=3, groups_per_shard=2, V=2, size=32, P=20)
    fs = fsspec.filesystem("s3")  # endpoint and credentials from AWS_* in the environment
    fs.mkdir("shards")
    upload(local, "s3://shards/uco3d", sizes=True)
    with warnings_as_errors():
        urls = expand_shards("s3://shards/uco3d/train-*.tar")
    assert urls == [f"s3://shards/uco3d/{os.path.basename(p)}" for p in local]
    for url, path in zip(urls, local, strict=True):
        with storage.open_shard(url) as f, open(path, "rb") as g:
            assert f.read() == g.read()
    assert_same_groups(groups_of(urls), groups_of(local))
    fs.rm("s3://shards/uco3d/train-000001.tar")
    with pytest.raises(ManifestError, match="lists train-000001.tar, which is missing"):
        expand_shards("s3://shards/uco3d/train-*.tar")
