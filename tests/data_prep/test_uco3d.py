"""uCO3D reader, camera adapter, undistortion and the resumable shard converter, on a fake tree."""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import tarfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from data_prep.uco3d import (
    MANIFEST,
    PARTS,
    ConversionError,
    ConvertConfig,
    convert,
    crop_view,
    main,
    sample_key,
    stratified_groups,
)
from data_prep.uco3d_fixture import FAULTS, make_fixture, render_ellipsoid
from data_prep.uco3d_format import (
    FRAME_TABLE,
    SEQUENCE_TABLE,
    SequenceFault,
    UCO3DMetadata,
    VideoReader,
    distort_normalized,
    keyframe_indices,
    open_capture,
    opencv_to_pytorch3d_ndc,
    plan_reads,
    pytorch3d_ndc_to_opencv,
    read_ply_points,
    undistort_pixels,
    write_ply_points,
)
from lightning_canon.data import schema
from lightning_canon.data.shards import read_shard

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


def _owner_orm():
    """facebookresearch/uco3d's own ORM (vendored unchanged under tests/data_prep/uco3d_owner)."""
    pytest.importorskip("sqlalchemy", minversion="2.0")
    return importlib.import_module("tests.data_prep.uco3d_owner.orm_types")


def test_fixture_has_every_column_of_the_owner_schema(world):
    orm = _owner_orm()
    from sqlalchemy.dialects import sqlite as sqlite_dialect

    _, root, _ = world
    db = sqlite3.connect(root / "metadata.sqlite")
    for model in (orm.UCO3DFrameAnnotation, orm.UCO3DSequenceAnnotation):
        table = model.__table__
        owner = [
            (c.name, str(c.type.compile(dialect=sqlite_dialect.dialect())), not c.nullable)
            for c in table.columns
        ]
        ours = [
            (r[1], r[2], bool(r[3]) or bool(r[5]))
            for r in db.execute(f"PRAGMA table_info({table.name})")
        ]
        assert ours == owner  # every column, in order, with the owner's types and NOT NULLs
        for name, _, _ in owner:  # and every one of them written in every row
            nulls = db.execute(f'SELECT COUNT(*) FROM {table.name} WHERE "{name}" IS NULL')
            assert nulls.fetchone()[0] == 0, (table.name, name)
        indexes = {r[1] for r in db.execute(f"PRAGMA index_list({table.name})")}
        assert {i.name for i in table.indexes} <= indexes
    sl = sqlite3.connect(root / "set_lists" / "set_lists_all-categories.sqlite")
    cols = [r[1] for r in sl.execute("PRAGMA table_info(set_lists)")]
    assert cols == ["frame_number", "sequence_name", "subset"]  # the owner README's to_sql


def test_owner_orm_and_our_reader_agree_on_the_fixture(world):
    orm = _owner_orm()
    import sqlalchemy as sa

    _, root, truths = world
    engine = sa.create_engine(f"sqlite:///{root / 'metadata.sqlite'}")
    meta = UCO3DMetadata(root / "metadata.sqlite")
    F, S = orm.UCO3DFrameAnnotation, orm.UCO3DSequenceAnnotation
    with sa.orm.Session(engine) as session:
        for name, truth in truths.items():
            owner = session.scalars(sa.select(S).where(S.sequence_name == name)).one()
            ours = meta.sequence(name)
            assert (owner.category, owner.super_category) == (ours.category, ours.super_category)
            assert owner.video.path == ours.video_path
            assert owner.mask_video.path == ours.mask_video_path
            assert owner.segmented_point_cloud.path == ours.segmented_point_cloud_path
            np.testing.assert_array_equal(np.array(owner.alignment.R), ours.alignment_R)
            np.testing.assert_array_equal(np.array(owner.alignment.T), ours.alignment_T)
            assert owner.alignment.scale == ours.alignment_scale
            np.testing.assert_allclose(ours.alignment_R, truth.R_a, atol=1e-6)  # float32
            assert owner.caption.text and owner.short_caption.text
            rows = session.scalars(sa.select(F).where(F.sequence_name == name)).all()
            by_number = {f.frame_number: f for f in meta.frames(name)}
            assert sorted(by_number) == sorted(r.frame_number for r in rows)
            for row in rows:
                f = by_number[row.frame_number]
                assert row.frame_timestamp == f.timestamp
                assert tuple(row.image.size) == f.image_size_hw == truth.image_size_hw
                vp = row.viewpoint
                np.testing.assert_array_equal(np.array(vp.R), f.R)
                np.testing.assert_array_equal(np.array(vp.T), f.T)
                np.testing.assert_array_equal(np.array(vp.focal_length), f.focal_length)
                np.testing.assert_array_equal(np.array(vp.principal_point), f.principal_point)
                np.testing.assert_array_equal(np.array(vp.colmap_distortion_coeffs), f.distortion)
                assert row.mask.mass == f.mask_mass
                _, _, K = pytorch3d_ndc_to_opencv(
                    np.array(vp.R),
                    np.array(vp.T),
                    vp.focal_length,
                    vp.principal_point,
                    row.image.size,
                )
                np.testing.assert_allclose(K, truth.K, rtol=1e-6)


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
            hit, _ = render_ellipsoid(rays, *t.camera(f), t.radii)
            hit, mask = hit.reshape(SIZE, SIZE), g.mask[v] > 0
            assert (hit & mask).sum() / (hit | mask).sum() > 0.96
            np.testing.assert_allclose(
                np.argwhere(mask).mean(0), np.argwhere(hit).mean(0), atol=0.3
            )


def _seek_read(path: Path, t: float) -> np.ndarray:
    """The uCO3D loader's read: a fresh capture, a CAP_PROP_POS_MSEC seek, one read."""
    cap = cv2.VideoCapture(str(path))
    cap.set(cv2.CAP_PROP_POS_MSEC, t * 1000)
    ok, bgr = cap.read()
    cap.release()
    assert ok
    return bgr[..., ::-1]


def test_one_pass_reads_the_frames_the_owner_seeks_to(world):
    _, root, _ = world
    stamps = [0.0, 0.1, 0.1, 0.3, 0.32, 0.5, 0.8, 1.1]
    for name in ("rgb_video.mp4", "mask_video.mkv"):
        path = root / "toys" / "ball" / "seq_001" / name
        with VideoReader(path, "video") as reader:
            frames = list(reader.iter_frames(stamps))
        assert len(frames) == len(stamps)
        for t, frame in zip(stamps, frames, strict=True):
            np.testing.assert_array_equal(frame, _seek_read(path, t))
        with VideoReader(path, "video") as reader:
            with pytest.raises(SequenceFault, match="unreadable_frame"):
                list(reader.iter_frames([0.2, 5.0]))
        with VideoReader(path, "video") as reader, pytest.raises(ValueError, match="non-decr"):
            list(reader.iter_frames([0.5, 0.2]))


def test_capture_threads_are_capped_per_capture(world):
    _, root, _ = world
    path = root / "toys" / "ball" / "seq_001" / "rgb_video.mp4"
    for threads in (1, 3):
        cap = open_capture(path, threads)
        assert cap.isOpened() and cap.get(cv2.CAP_PROP_N_THREADS) == threads
        cap.release()
    assert keyframe_indices(path)[0] == 0


def test_plan_reads_seeks_only_where_a_keyframe_makes_it_cheaper():
    keys = np.arange(0, 720, 45)
    # 10: forward (10 decodes); 400: seek (from keyframe 360 <= 400 - 16: 40 decodes, not 389);
    # 420: forward (18, not 60 from 360); 480: seek (30 from 450, not 39 forward from 441)
    assert plan_reads(np.array([10, 400, 401, 420, 480]), keys) == [
        (10, False),
        (400, True),
        (401, False),
        (420, False),
        (480, True),
    ]
    assert all(not seek for _, seek in plan_reads(np.array([10, 400]), np.arange(0)))
    intra = np.arange(720)  # every frame a keyframe: every long gap is a seek
    assert [seek for _, seek in plan_reads(np.array([0, 100, 200]), intra)] == [False, True, True]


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


def test_stratified_groups_take_the_cheapest_frames_per_stratum():
    rng = np.random.default_rng(0)
    cost = np.array([5, 1, 9, 9, 2, 7, 3, 3.5, 8, 0, 6, 4])  # strata of 4
    sel = stratified_groups(12, 3, 2, rng, cost=cost)
    np.testing.assert_array_equal(sel[0], [1, 4, 9])  # the cheapest of each stratum
    np.testing.assert_array_equal(sel[1], [0, 6, 11])  # then the next cheapest
    tied = stratified_groups(12, 3, 1, rng, cost=np.zeros(12))
    assert all(4 * k <= i < 4 * k + 4 for k, i in enumerate(tied[0]))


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


def _axes_aligned(P: np.ndarray) -> bool:
    """Whether the cloud's covariance is diagonal up to sampling noise (4 standard errors of a
    product moment of ``len(P)`` points)."""
    cov = np.cov(P.T)
    noise = 4 * np.sqrt(np.outer(np.diag(cov), np.diag(cov)) / len(P))
    return bool((np.abs(cov - np.diag(np.diag(cov))) < noise).all())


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
        assert _axes_aligned(P)  # the ellipsoid's axes are the aligned frame's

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
    assert _axes_aligned(g.points.astype(np.float64))  # PCA axes = the ellipsoid's axes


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
        part_manifest = re.fullmatch(r"manifest\.train\.part-\d+-of-\d+\.json", p.name)
        assert part_manifest or (p.name.startswith("train-") and p.suffix == ".json"), p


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
    with pytest.raises(ConversionError, match="other settings"):
        convert(replace(_config(root, out), size=SIZE // 2), show_progress=False)


# ----------------------------------------------------------------------- acceptance (official)


def _cli(*args: object) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "data_prep.uco3d", *map(str, args)]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def fresh_views(world):
    """The CLI's layout: one sample of V = 8 stored views per sequence, through a worker pool."""
    base, root, _ = world
    out = base / "out_views"
    run = _cli("--root", root, "--out", out, "--views", 8, "--size", SIZE, "--workers", 1)
    assert run.returncode == 0, run.stderr
    manifest = json.loads((out / MANIFEST).read_text())["splits"]["train"]
    groups = [
        schema.decode_sample(raw)
        for s in manifest["shard_files"]
        for raw in read_shard(out / s["file"])
    ]
    return out, run, manifest, groups


def test_acceptance_exactly_the_good_sequences_faults_by_kind(world, fresh_views):
    _, _, truths = world
    _, run, manifest, groups = fresh_views
    good = {n for n, t in truths.items() if t.split == "train" and t.fault is None}
    assert {c["sequence_name"] for c in manifest["converted"]} == good
    assert {g.meta.sequence_id for g in groups} == good and len(groups) == len(good)
    assert {s["sequence_name"]: s["fault"] for s in manifest["skipped"]} == {
        f"fault_{f}": f for f in FAULTS
    }
    assert manifest["skipped_by_fault"] == dict.fromkeys(sorted(FAULTS), 1)
    summary = run.stderr.strip().splitlines()[-1]  # the CLI's one-line summary names each kind
    assert f"{len(good)} converted, {len(FAULTS)} skipped" in summary
    assert all(f"'{f}': 1" in summary for f in FAULTS)


def _seq_from_aligned(g: schema.SequenceGroup, t) -> tuple[np.ndarray, np.ndarray, float]:
    """``x_seq = M @ x_aligned + m`` of the stored normalisation, and the scale ratio.

    ``x_raw = R_a @ (x_aligned / s - T_a)`` (the fixture's SfM frame) and
    ``x_seq = scale * R_seq_src @ (x_raw - center_src)``.
    """
    R_seq_src = np.array(g.meta.R_seq_src)
    c = np.array(g.meta.center_src)
    M = g.meta.scale * R_seq_src @ t.R_a / t.s
    m = -g.meta.scale * R_seq_src @ (t.R_a @ t.T_a + c)
    return M, m, g.meta.scale / t.s


def test_acceptance_stored_cameras_are_the_truth_under_the_stored_normalisation(world, fresh_views):
    _, _, truths = world
    _, _, _, groups = fresh_views
    for g in groups:
        t = truths[g.meta.sequence_id]
        assert g.meta.num_views == 8
        M, m, k = _seq_from_aligned(g, t)
        M_inv = np.linalg.inv(M)
        for v, f in enumerate(g.meta.frame_index):
            R, tt = t.camera(f)  # x_cam = R x_aligned + tt; x_aligned = M^-1 (x_seq - m)
            np.testing.assert_allclose(g.R_cam_seq[v], k * R @ M_inv, atol=2e-5)
            np.testing.assert_allclose(g.t_cam_seq[v], k * (tt - R @ M_inv @ m), atol=1e-4)


def test_acceptance_truth_points_project_into_the_stored_masks(world, fresh_views):
    _, _, truths = world
    _, _, _, groups = fresh_views
    rng = np.random.default_rng(5)
    for g in groups:
        t = truths[g.meta.sequence_id]
        dirs = rng.normal(size=(3000, 3))
        surface = dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * t.radii  # aligned frame
        M, m, _ = _seq_from_aligned(g, t)
        x_seq = surface @ M.T + m
        for v in range(g.meta.num_views):
            x = x_seq @ g.R_cam_seq[v].astype(np.float64).T + g.t_cam_seq[v]
            uv = (x @ g.K[v].astype(np.float64).T)[:, :2] / x[:, 2:]
            ij = np.floor(uv).astype(int)
            assert ((ij >= 0) & (ij < SIZE)).all(), (g.key, v)
            mask = g.mask[v] > 0
            inside = mask[ij[:, 1], ij[:, 0]]
            near = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8))[ij[:, 1], ij[:, 0]]
            # all within a pixel of the mask; the misses are rim points on the silhouette's edge
            assert near.all() and inside.mean() > 0.9, (g.key, v, near.mean(), inside.mean())


@pytest.mark.parametrize(
    "breakage, named",
    [
        (f"ALTER TABLE {SEQUENCE_TABLE} DROP COLUMN _alignment_R", "_alignment_R"),
        # the names an older reader (and fixture) used instead of the owner's
        (
            f"ALTER TABLE {SEQUENCE_TABLE} RENAME COLUMN _alignment_T TO alignment_translation",
            "_alignment_T",
        ),
        (f"ALTER TABLE {FRAME_TABLE} DROP COLUMN _viewpoint_focal_length", "_viewpoint_focal"),
        (f"DROP TABLE {FRAME_TABLE}", FRAME_TABLE),
    ],
)
def test_acceptance_metadata_lacking_a_column_stops_with_exit_2(
    world, tmp_path, capsys, breakage, named
):
    _, root, _ = world
    broken = tmp_path / "root"
    shutil.copytree(root, broken)
    with sqlite3.connect(broken / "metadata.sqlite") as db:
        db.execute(breakage)
    with pytest.raises(SystemExit) as exit_:
        main(["--root", str(broken), "--out", str(tmp_path / "out"), "--workers", "0"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and named in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_a_failure_hitting_every_sequence_stops_before_the_pool(world, tmp_path):
    _, root, _ = world
    bare = tmp_path / "root"
    shutil.copytree(root, bare)
    for video in bare.rglob("rgb_video.mp4"):
        video.unlink()  # e.g. a download without the rgb_videos modality
    # all 10 training sequences fail, 8 of them for the missing video (the others fail earlier)
    expected = "the first 10 sequences all failed {'missing_video': 8"
    with pytest.raises(ConversionError, match=re.escape(expected)):
        convert(_config(bare, tmp_path / "out", workers=2), show_progress=False)
    assert not list((tmp_path / "out" / PARTS).glob("*.json"))  # no shard was started


def test_a_run_that_converts_nothing_exits_non_zero(world, tmp_path, capsys):
    _, root, _ = world
    faulty = tmp_path / "root"
    shutil.copytree(root, faulty)
    with sqlite3.connect(faulty / "set_lists" / "set_lists_faulty.sqlite") as db:
        db.execute(
            "ATTACH DATABASE ? AS src",
            (str(root / "set_lists" / "set_lists_all-categories.sqlite"),),
        )
        faults_only = "SELECT * FROM src.set_lists WHERE sequence_name LIKE 'fault_%'"
        db.execute(f"CREATE TABLE set_lists AS {faults_only}")
    with pytest.raises(SystemExit) as exit_:
        main(["--root", str(faulty), "--set-list", "faulty", "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"the first {len(FAULTS)} sequences all failed" in err


@pytest.mark.parametrize(
    "args, named",
    [
        (["--subset", "nosuch"], "'nosuch' is not in set_lists_all-categories.sqlite (it has: "),
        (["--set-list", "nosuch"], "set_lists_nosuch.sqlite"),
        (["--views", "0"], "views"),
    ],
)
def test_user_errors_exit_2_with_one_line(world, tmp_path, capsys, args, named):
    _, root, _ = world
    with pytest.raises(SystemExit) as exit_:
        main(["--root", str(root), "--out", str(tmp_path / "out"), *args])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and named in err, err
    assert not (tmp_path / "out").exists()


def test_a_bad_root_exits_2_with_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no metadata.sqlite" in err


# ------------------------------------------------------------------- fresh views every visit


def test_loader_draws_fresh_stratified_views_on_every_visit(fresh_views):
    import torch

    from lightning_canon.data.datamodule import SequenceGroupDataModule, StratifiedViews
    from lightning_canon.data.pipeline import GroupStream, expand_shards

    out, _, _, groups = fresh_views
    stored = {g.meta.sequence_id: sorted(g.meta.frame_index) for g in groups}

    def frames_of(group, rng):
        return {"frames": torch.tensor(group.meta.frame_index), "seq": group.meta.sequence_id}

    stream = GroupStream(
        expand_shards(str(out / "train-*.tar")),
        frames_of,
        batch_size=1,
        resampled=True,
        epoch_batches=60,
        select_views=StratifiedViews(4),  # the training loader's own selector
    )
    visits: dict[str, list[tuple[int, ...]]] = {}
    for batch in stream:
        visits.setdefault(batch["seq"][0], []).append(tuple(batch["frames"][0].tolist()))
    assert sum(map(len, visits.values())) == 60
    for seq, picks in visits.items():
        strata = np.array_split(np.array(stored[seq]), 4)  # 8 stored views: 2 per stratum
        for pick in picks:
            assert all(f in stratum for f, stratum in zip(pick, strata, strict=True))
        if len(picks) >= 6:
            assert len(set(picks)) > 1, (seq, picks)  # a new draw on each visit

    dm = SequenceGroupDataModule(
        train_shards=str(out / "train-*.tar"),
        views_per_group=4,
        groups_per_batch=2,
        crop_size=32,
        num_points=64,
        num_workers=0,
        epoch_groups=4,
        photometric_aug=False,
    )
    batch = next(iter(dm.train_dataloader()))
    assert batch[schema.BATCH_IMAGE].shape == (2, 4, 3, 32, 32)
    assert batch[schema.BATCH_K].shape == (2, 4, 3, 3)


# --------------------------------------------------------------- phone-like video (slow)


@pytest.mark.slow
def test_phone_like_video_one_pass_equals_the_owners_seeks_and_costs_less(tmp_path):
    """1080p H.264 (High, B-frames, a keyframe every 45 frames), 200 annotated frames over 24 s
    at 30 fps: the converter's reads equal uCO3D's own seeks and cost less CPU than them."""
    from data_prep.uco3d_fixture import ffmpeg_executable

    if ffmpeg_executable() is None:
        pytest.skip("no ffmpeg with libx264 (PATH or imageio-ffmpeg)")
    root = tmp_path / "phone"
    make_fixture(
        root,
        num_sequences=1,
        faults=(),
        num_val=0,
        num_frames=200,
        video_frames=720,
        fps=30.0,
        image_size_hw=(1080, 1920),
        supersample=1,
        codec="h264",
        gop=45,
        render_scale=4,
    )
    (video,) = root.rglob("rgb_video.mp4")
    np.testing.assert_array_equal(keyframe_indices(video), np.arange(0, 720, 45))
    cfg = ConvertConfig(root=root, out=tmp_path / "out", size=256, workers=0)
    manifest = convert(cfg, show_progress=False)
    (entry,) = manifest["converted"]
    frames = entry["frames"][0]
    assert len(frames) == 24
    stamps = [round(f * 720 / 200) / 30.0 for f in frames]

    c0 = time.process_time()
    with VideoReader(video, "video") as reader:
        ours = list(reader.iter_frames(stamps))
    one_pass = time.process_time() - c0
    c0 = time.process_time()
    theirs = [_seek_read(video, t) for t in stamps]
    seeks = time.process_time() - c0
    for a, b in zip(ours, theirs, strict=True):
        np.testing.assert_array_equal(a, b)
    assert one_pass < seeks, (one_pass, seeks)
