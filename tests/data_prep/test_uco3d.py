"""uCO3D reader, camera adapter, undistortion and the resumable shard converter, on a fake tree."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sqlite3
import struct
import subprocess
import sys
import tarfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from data_prep.shards import read_shard
from data_prep.uco3d import (
    MANIFEST,
    PARTS,
    ConvertConfig,
    convert,
    crop_view,
    sample_key,
    stratified_groups,
)
from data_prep.uco3d_fixture import FAULTS, make_fixture, render_ellipsoid
from data_prep.uco3d_format import (
    FRAME_TABLE,
    SEQUENCE_TABLE,
    SequenceFault,
    VideoReader,
    distort_normalized,
    opencv_to_pytorch3d_ndc,
    pytorch3d_ndc_to_opencv,
    read_ply_points,
    undistort_pixels,
    write_ply_points,
)
from lightning_canon.data import schema

EVIL = "../../evil"
SIZE = 128
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("uco3d")
    root = base / "root"
    truths = make_fixture(root, extra_names=(EVIL,))
    return base, root, truths


def _config(root: Path, out: Path, **kw) -> ConvertConfig:
    defaults = dict(
        views=4, groups_per_sequence=2, size=SIZE, margin=0.5, sequences_per_shard=3, workers=0
    )
    return ConvertConfig(root=root, out=out, **{**defaults, **kw})


@pytest.fixture(scope="module")
def converted(world):
    base, root, truths = world
    out = base / "out"
    manifest = convert(_config(root, out), show_progress=False)
    groups = [
        schema.decode_sample(raw)
        for s in manifest["shard_files"]
        for raw in read_shard(out / s["file"])
    ]
    return out, manifest, groups


def _shard_hashes(out: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.glob("*.tar"))}


# ---------------------------------------------------------------------------- real format


def test_fixture_has_the_real_tables_and_blob_packing(world):
    _, root, truths = world
    db = sqlite3.connect(root / "metadata.sqlite")
    frame_cols = {r[1] for r in db.execute(f"PRAGMA table_info({FRAME_TABLE})")}
    seq_cols = {r[1] for r in db.execute(f"PRAGMA table_info({SEQUENCE_TABLE})")}
    assert {
        "sequence_name",
        "frame_number",
        "frame_timestamp",
        "_image_size",
        "_mask_mass",
        "_viewpoint_R",
        "_viewpoint_T",
        "_viewpoint_focal_length",
        "_viewpoint_principal_point",
        "_viewpoint_colmap_distortion_coeffs",
        "_viewpoint_intrinsics_format",
    } <= frame_cols
    assert {
        "category",
        "super_category",
        "_video_path",
        "_mask_video_path",
        "_segmented_point_cloud_path",
        "_alignment_R",
        "_alignment_T",
        "_alignment_scale",
    } <= seq_cols
    size, R, dist = db.execute(
        f"SELECT _image_size, _viewpoint_R, _viewpoint_colmap_distortion_coeffs FROM {FRAME_TABLE}"
        " WHERE sequence_name = 'seq_000' AND frame_number = 3"
    ).fetchone()
    assert struct.unpack("<2i", size) == truths["seq_000"].image_size_hw  # int32 (H, W)
    assert len(R) == 9 * 4 and len(dist) == 12 * 4  # float32 little-endian
    np.testing.assert_allclose(struct.unpack("<12f", dist), truths["seq_000"].D, rtol=1e-6)
    sl = sqlite3.connect(root / "set_lists" / "set_lists_all-categories.sqlite")
    cols = [r[1] for r in sl.execute("PRAGMA table_info(set_lists)")]
    assert cols == ["frame_number", "sequence_name", "subset"]


def test_camera_adapter_round_trip_and_projection():
    rng = np.random.default_rng(0)
    for H, W in [(120, 160), (1920, 1080), (64, 64)]:
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        R = q * np.sign(np.linalg.det(q))
        T = rng.normal(size=3) + [0, 0, 5]
        focal, pp = rng.uniform(1, 3, size=2), rng.uniform(-0.1, 0.1, size=2)
        R_cv, t_cv, K = pytorch3d_ndc_to_opencv(R, T, focal, pp, (H, W))
        R2, T2, f2, p2 = opencv_to_pytorch3d_ndc(R_cv, t_cv, K, (H, W))
        np.testing.assert_allclose(R2, R, atol=1e-12)
        np.testing.assert_allclose(T2, T, atol=1e-12)
        np.testing.assert_allclose(f2, focal, atol=1e-12)
        np.testing.assert_allclose(p2, pp, atol=1e-12)
        assert np.isclose(np.linalg.det(R_cv), 1.0)
        # PyTorch3D's own projection: row vectors, NDC (+x left, +y up), shorter side = [-1, 1].
        X = rng.normal(size=(10, 3))
        Xv = X @ R + T
        ndc = focal * Xv[:, :2] / Xv[:, 2:] + pp
        s = min(H, W) / 2
        uv_p3d = np.stack([W / 2 - ndc[:, 0] * s, H / 2 - ndc[:, 1] * s], -1)
        x_cam = X @ R_cv.T + t_cv
        uv = (x_cam @ K.T)[:, :2] / (x_cam @ K.T)[:, 2:]
        np.testing.assert_allclose(uv, uv_p3d, atol=1e-9)


def test_distortion_model_is_opencvs_12_coefficient_order():
    rng = np.random.default_rng(1)
    D = np.array(
        [-0.2, 0.05, 0.003, -0.002, -0.01, 0.04, -0.01, 0.003, 0.004, -0.002, 0.003, 0.001]
    )
    xy = rng.uniform(-0.5, 0.5, size=(50, 2))
    pts3 = np.concatenate([xy, np.ones((50, 1))], 1)
    projected, _ = cv2.projectPoints(pts3, np.zeros(3), np.zeros(3), np.eye(3), D)
    np.testing.assert_allclose(distort_normalized(xy, D), projected.reshape(-1, 2), atol=1e-10)


def test_undistortion_round_trip_points():
    D = np.array(
        [-0.18, 0.05, 0.002, -0.0015, -0.01, 0.03, -0.01, 0.002, 0.003, -0.001, -0.002, 0.001]
    )
    K = np.array([[150.0, 0, 81.2], [0, 152.0, 58.7], [0, 0, 1]])
    rng = np.random.default_rng(2)
    uv = rng.uniform([0, 0], [160, 120], size=(200, 2))  # undistorted pixels
    xy = (uv - K[:2, 2]) / [K[0, 0], K[1, 1]]
    xy_d = distort_normalized(xy, D)
    uv_d = xy_d * [K[0, 0], K[1, 1]] + K[:2, 2]
    np.testing.assert_allclose(undistort_pixels(uv_d, K, D), uv, atol=1e-4)


def test_undistortion_round_trip_image(world, converted):
    """Distorted fixture frames -> converted crops == the pinhole render with the stored K."""
    _, _, truths = world
    _, _, groups = converted
    jj, ii = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5)
    pix = np.stack([jj.ravel(), ii.ravel()], -1)
    for g in groups:
        t = truths[g.meta.sequence_id]
        for v, f in enumerate(g.meta.frame_index):
            K = g.K[v].astype(np.float64)
            xy = (pix - K[:2, 2]) / [K[0, 0], K[1, 1]]
            rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)
            hit, _ = render_ellipsoid(rays, t.R_cam_aligned[f], t.t_cam_aligned[f], t.radii)
            hit, mask = hit.reshape(SIZE, SIZE), g.mask[v] > 0
            assert (hit & mask).sum() / (hit | mask).sum() > 0.96
            np.testing.assert_allclose(
                np.argwhere(mask).mean(0), np.argwhere(hit).mean(0), atol=0.3
            )


def test_video_reads_forward_exactly_like_seeks(world):
    _, root, _ = world
    for name in ("rgb_video.mp4", "mask_video.mkv"):
        path = root / "toys" / "ball" / "seq_001" / name
        seek = VideoReader(path, "video", sequential_frames=0)
        forward = VideoReader(path, "video", sequential_frames=1000)
        for t in [0.0, 0.1, 0.3, 0.32, 0.5, 0.8, 1.1]:
            np.testing.assert_array_equal(forward.read(t), seek.read(t))
        with pytest.raises(SequenceFault, match="unreadable_frame"):
            forward.read(5.0)


def test_ply_reader_binary_and_ascii(tmp_path):
    xyz = np.random.default_rng(3).normal(size=(7, 3))
    write_ply_points(tmp_path / "b.ply", xyz)
    np.testing.assert_allclose(read_ply_points(tmp_path / "b.ply"), xyz, atol=1e-6)
    lines = [
        "ply",
        "format ascii 1.0",
        "element vertex 7",
        "property double x",
        "property double y",
    ]
    lines += ["property double z", "end_header"] + [" ".join(map(repr, p)) for p in xyz.tolist()]
    (tmp_path / "a.ply").write_text("\n".join(lines) + "\n")
    np.testing.assert_allclose(read_ply_points(tmp_path / "a.ply"), xyz)
    (tmp_path / "t.ply").write_bytes((tmp_path / "b.ply").read_bytes()[:-10])
    with pytest.raises(SequenceFault, match="bad_point_cloud"):
        read_ply_points(tmp_path / "t.ply")


# ------------------------------------------------------------------------------ conversion


def test_stratified_groups():
    rng = np.random.default_rng(0)
    sel = stratified_groups(20, 4, 3, rng)
    assert sel.shape == (3, 4)
    assert (np.diff(sel, axis=1) > 0).all()
    for k in range(4):  # one frame per stratum [5k, 5k + 5), distinct across groups
        assert ((sel[:, k] >= 5 * k) & (sel[:, k] < 5 * k + 5)).all()
        assert len(set(sel[:, k])) == 3
    again = stratified_groups(20, 4, 3, np.random.default_rng(0))
    np.testing.assert_array_equal(sel, again)
    with pytest.raises(ValueError):
        stratified_groups(3, 4, 1, rng)


def test_fixture_converts(converted):
    out, manifest, groups = converted
    names = {"seq_000", "seq_001", "seq_002", "seq_003", EVIL}
    assert {c["sequence_name"] for c in manifest["converted"]} == names  # val_000 is not train
    assert manifest["num_samples"] == len(groups) == 2 * len(names)
    for g in groups:
        assert g.rgb.shape == (4, SIZE, SIZE, 3) and g.meta.source == "uco3d"
        assert g.meta.split == "train" and g.meta.category in {"teapot", "ball", "stool"}
        assert set(np.unique(g.mask)) <= {0, 255} and set(np.unique(g.valid)) <= {0, 255}
        assert (g.mask[g.valid == 0] == 0).all()
        assert g.meta.frame_index == sorted(g.meta.frame_index)
    for s in manifest["shard_files"]:
        assert hashlib.sha256((out / s["file"]).read_bytes()).hexdigest() == s["sha256"]
    on_disk = json.loads((out / MANIFEST).read_text())["splits"]["train"]
    assert on_disk["num_converted"] == len(names)
    assert on_disk["shards"] == [s["file"] for s in manifest["shard_files"]]


def test_points_project_inside_masks(converted):
    _, _, groups = converted
    for g in groups:
        P = g.points.astype(np.float64)
        for v in range(g.meta.num_views):
            x = P @ g.R_cam_seq[v].astype(np.float64).T + g.t_cam_seq[v]
            assert (x[:, 2] > 0).all()
            uv = (x @ g.K[v].astype(np.float64).T)[:, :2] / x[:, 2:]
            ij = np.floor(uv).astype(int)
            ok = ((ij >= 0) & (ij < SIZE)).all(1)
            inside = np.zeros(len(P), bool)
            inside[ok] = g.mask[v][ij[ok, 1], ij[ok, 0]] > 0
            assert inside.mean() >= 0.9, (g.key, v, inside.mean())


def test_normalisation_applies_the_stored_alignment(world, converted):
    base, root, truths = world
    _, manifest, groups = converted
    assert {c["alignment"] for c in manifest["converted"]} == {"stored"}
    for g in groups:
        P = g.points.astype(np.float64)
        lo, hi = np.quantile(P, [0.1, 0.9], axis=0)
        assert abs(np.linalg.norm(hi - lo) - 1) < 0.03 and np.abs((lo + hi) / 2).max() < 0.02
        R_a = truths[g.meta.sequence_id].R_a
        np.testing.assert_allclose(np.array(g.meta.R_seq_src), R_a.T, atol=1e-5)
        cov = np.cov(P.T)  # the ellipsoid's axes are the aligned frame's axes
        assert np.abs(cov - np.diag(np.diag(cov))).max() < 0.1 * np.diag(cov).min()

    raw = convert(_config(root, base / "out_noalign", alignment=False, limit=1), False)
    assert raw["converted"][0]["sequence_name"] == EVIL
    assert raw["converted"][0]["alignment"] == "none"
    (g,) = [
        schema.decode_sample(r)
        for r in read_shard(base / "out_noalign" / raw["shard_files"][0]["file"])
        if r["__key__"].endswith("_00")
    ]
    np.testing.assert_allclose(np.array(g.meta.R_seq_src), np.eye(3))
    cov = np.cov(g.points.astype(np.float64).T)
    assert np.abs(cov - np.diag(np.diag(cov))).max() > 0.02  # SfM frame: axes not aligned
    lo, hi = np.quantile(g.points, [0.1, 0.9], axis=0)
    assert abs(np.linalg.norm(hi - lo) - 1) < 0.03


def test_missing_alignment_falls_back_to_the_pca_frame(world):
    base, root, _ = world
    pca_root = base / "root_pca"
    shutil.copytree(root, pca_root)
    with sqlite3.connect(pca_root / "metadata.sqlite") as db:
        db.execute(
            f"UPDATE {SEQUENCE_TABLE} SET _alignment_R = NULL WHERE sequence_name = ?",
            (EVIL,),
        )
    manifest = convert(_config(pca_root, base / "out_pca", limit=1), show_progress=False)
    assert manifest["converted"][0]["alignment"] == "pca"
    raw = next(read_shard(base / "out_pca" / manifest["shard_files"][0]["file"]))
    g = schema.decode_sample(raw)
    R = np.array(g.meta.R_seq_src)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(R) > 0
    cov = np.cov(g.points.astype(np.float64).T)  # PCA axes = the ellipsoid's axes
    assert np.abs(cov - np.diag(np.diag(cov))).max() < 0.1 * np.diag(cov).min()


@pytest.mark.parametrize("fault", FAULTS)
def test_each_fault_is_skipped_and_reported(converted, fault):
    _, manifest, _ = converted
    (entry,) = [s for s in manifest["skipped"] if s["sequence_name"] == f"fault_{fault}"]
    assert entry["fault"] == fault and entry["reason"]
    assert manifest["skipped_by_fault"][fault] == 1


def test_crop_view_rejects_an_empty_mask():
    with pytest.raises(SequenceFault, match="empty_mask"):
        crop_view(
            np.zeros((40, 50, 3), np.uint8),
            np.zeros((40, 50), np.uint8),
            np.eye(3),
            np.zeros(12),
            16,
            0.5,
        )


def test_malicious_name_stays_inside_out(world, converted):
    base, root, _ = world
    out, manifest, groups = converted
    evil = [g for g in groups if g.meta.sequence_id == EVIL]
    assert len(evil) == 2 and all(g.key == sample_key(EVIL, i) for i, g in enumerate(evil))
    for s in manifest["shard_files"]:
        with tarfile.open(out / s["file"]) as tar:
            for name in tar.getnames():
                assert "/" not in name and ".." not in name and not name.startswith(".")
    assert not (base.parent / "evil").exists() and not (base / "evil").exists()
    assert not (base.parent / "outside").exists()
    allowed = {"conversion-train.json", MANIFEST, "set_list_index-train.sqlite", PARTS}
    for p in out.iterdir():
        assert p.name in allowed or (p.name.startswith("train-") and p.suffix == ".tar"), p
    for p in (out / PARTS).iterdir():
        assert p.name.startswith("train-") and p.suffix == ".json"


# --------------------------------------------------------------------------------- resume


def test_resume_after_simulated_interruption_gives_the_same_shards(world, converted):
    base, root, _ = world
    out, manifest, _ = converted
    reference = _shard_hashes(out)
    work = base / "out_resume"
    shutil.copytree(out, work)
    first, second = [s["file"] for s in manifest["shard_files"]][:2]
    (work / first).unlink()  # a lost shard: its record says it exists
    (work / second).write_bytes((work / second).read_bytes()[:1000])  # truncated
    (work / PARTS / "train-000003.json").unlink()  # finished tar, record never written
    (work / "train-000001.tar.partial").write_bytes(b"half a shard")  # an interrupted writer
    (work / PARTS / "train-000001.json.partial").write_text("{")
    (work / MANIFEST).unlink()
    again = convert(_config(root, work), show_progress=False)
    assert _shard_hashes(work) == reference
    assert not list(work.glob("*.partial")) and not list((work / PARTS).glob("*.partial"))
    redone = {first, second, "train-000003.tar"}
    expected = sum(len(s["sequences"]) for s in manifest["shard_files"] if s["file"] in redone)
    assert again["timing"]["this_run_sequences"] == expected
    assert again["converted"] == manifest["converted"] and again["skipped"] == manifest["skipped"]


def test_resume_after_kill_gives_the_same_shards(world):
    base, root, _ = world
    reference_out, killed_out = base / "out_ref1", base / "out_kill"
    convert(_config(root, reference_out, sequences_per_shard=1), show_progress=False)
    cmd = [sys.executable, "-m", "data_prep.uco3d", "--root", str(root), "--out", str(killed_out)]
    cmd += ["--views", "4", "--groups-per-sequence", "2", "--size", str(SIZE)]
    cmd += ["--sequences-per-shard", "1", "--workers", "0"]
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        if len(list((killed_out / PARTS).glob("*.json"))) >= 2:
            break
        time.sleep(0.01)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (killed_out / MANIFEST).exists() or proc.returncode == 0
    convert(_config(root, killed_out, sequences_per_shard=1), show_progress=False)
    assert _shard_hashes(killed_out) == _shard_hashes(reference_out)


def test_resume_refuses_other_settings(world, converted):
    _, root, _ = world
    out, _, _ = converted
    with pytest.raises(SystemExit, match="other settings"):
        convert(replace(_config(root, out), size=SIZE // 2), show_progress=False)
