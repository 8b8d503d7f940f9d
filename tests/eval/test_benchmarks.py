"""Benchmark adapters against tiny fixtures written in each benchmark's real on-disk format."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from data_prep.benchmarks import main as convert_main
from lightning_canon.data import schema
from lightning_canon.data.shards import read_shard
from lightning_canon.eval.benchmarks import BENCHMARKS, EntryFault, EvalRecord, get_adapter
from lightning_canon.eval.benchmarks.common import record_to_group
from lightning_canon.eval.benchmarks.omni6dpose import read_exr_channel
from lightning_canon.eval.benchmarks.pascal3d import viewpoint_to_opencv
from lightning_canon.eval.benchmarks.real275 import remove_scale


def _load_fixtures():
    # --import-mode=importlib: load the sibling module by path, not as a package import.
    name = "fixtures_benchmarks"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


fx = _load_fixtures()

# the broken entry each fixture plants, as the reason the converter must report
EXPECTED_FAULTS = {
    "pascal3d": {"unreadable_annotation", "coarse_viewpoint"},
    "objectnet3d": {"missing_annotation"},
    "imagenet3d": {"unreadable_annotation", "bad_status"},
    "real275": {"missing_image"},
    "omni6dpose": {"unreadable_annotation", "invalid_object"},
    "objectron": {"unreadable_annotation"},
}


def _project(points: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    h = (points @ R.T + t) @ K.T
    assert np.all(h[:, 2] > 0)
    return h[:, :2] / h[:, 2:3]


# every annotated frame of the 3-frame Objectron fixture (the default keeps every 30th)
ADAPTER_KWARGS = {"objectron": {"frame_stride": 1}}
CLI_ARGS = {"objectron": ["--frame-stride", "1"]}


def _records(name: str, root: Path) -> tuple[dict[str, EvalRecord], list[EntryFault]]:
    adapter = get_adapter(name, **ADAPTER_KWARGS.get(name, {}))
    records, faults = {}, []
    for entry in adapter.entries(root, "test"):
        try:
            results = adapter.load(root, entry, "test")
        except EntryFault as fault:
            faults.append(fault)
            continue
        for r in results:
            if isinstance(r, EntryFault):
                faults.append(r)
            else:
                records[r.key] = r
    return records, faults


@pytest.fixture(scope="module")
def fixture_roots(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict]]:
    out = {}
    for name, writer in fx.WRITERS.items():
        root = tmp_path_factory.mktemp(name)
        out[name] = (root, writer(root))
    return out


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_adapter_reprojects_fixture(name: str, fixture_roots) -> None:
    root, truths = fixture_roots[name]
    records, faults = _records(name, root)
    assert set(truths) <= set(records), (sorted(truths), sorted(records))
    assert {f.reason for f in faults} == EXPECTED_FAULTS[name]
    for key, truth in truths.items():
        rec = records[key]
        assert rec.source == name and rec.split == "test"
        assert rec.R_gt.shape == (3, 3) and np.allclose(rec.R_gt @ rec.R_gt.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(rec.R_gt) == pytest.approx(1.0, abs=1e-6)
        assert rec.symmetry in (0, 1, 2, 4)
        uv = _project(rec.points, rec.K, rec.R_gt, rec.t_gt)
        assert np.abs(uv - truth.uv).max() < 1.0, f"{name} {key}: reprojection off"
        if rec.points_2d is not None:  # the benchmark's own 2D annotation
            seen = np.isfinite(rec.points_2d).all(1)
            assert seen.any()
            assert np.abs(uv[seen] - rec.points_2d[seen]).max() < 1.0
        if truth.box is not None:
            assert np.abs(rec.box - truth.box).max() < 1.0

        # the stored crop: same points through the crop's K land where the crop put the pixels
        S = 128
        group = record_to_group(rec, size=S)
        group.validate()
        side = max(rec.box[2] - rec.box[0], rec.box[3] - rec.box[1]) * 1.2
        centre = np.array([rec.box[0] + rec.box[2], rec.box[1] + rec.box[3]]) / 2
        expected = (truth.uv - centre) * (S / side) + S / 2
        uv_crop = _project(
            group.points.astype(np.float64),
            group.K[0].astype(np.float64),
            group.R_cam_seq[0].astype(np.float64),
            group.t_cam_seq[0].astype(np.float64),
        )
        assert np.abs(uv_crop - expected).max() < 1.0, f"{name} {key}: crop reprojection off"
        assert group.ground_truth.symmetry == rec.symmetry
        assert np.allclose(group.ground_truth.R_cam_obj[0], rec.R_gt, atol=1e-6)


def test_pascal3d_angles_match_independent_construction() -> None:
    rng = np.random.default_rng(7)
    for _ in range(20):
        a, e, th = rng.uniform(0, 360), rng.uniform(-80, 80), rng.uniform(-180, 180)
        d, f, vp, px, py = rng.uniform(2, 20), 1.0, 3000.0, 250.0, 180.0
        cam = viewpoint_to_opencv(a, e, th, d, f, vp, px, py)
        R_ref = fx._opencv_from_angles(*np.deg2rad([a, e, th]))
        assert np.allclose(cam.R, R_ref, atol=1e-9)
        assert np.allclose(cam.t, [0, 0, d])
        pts = rng.uniform(-0.5, 0.5, (10, 3))
        uv_toolbox = fx.pascal_toolbox_project(
            pts, *np.deg2rad([a, e]), d, f, np.deg2rad(th), px, py, vp
        )
        assert np.abs(_project(pts, cam.K, cam.R, cam.t) - (uv_toolbox - 0.5)).max() < 1e-6
        # radians input (ImageNet3D) gives the same camera
        cam_rad = viewpoint_to_opencv(*np.deg2rad([a, e, th]), d, f, vp, px, py, degrees=False)
        assert np.allclose(cam_rad.R, cam.R)


def test_real275_scale_removal(fixture_roots) -> None:
    R = Rotation.random(random_state=3).as_matrix()
    RT = np.eye(4)
    RT[:3, :3], RT[:3, 3] = 0.37 * R, [1, 2, 3]
    R_out, t_out, s = remove_scale(RT)
    assert s == pytest.approx(0.37) and np.allclose(R_out, R) and np.allclose(t_out, [1, 2, 3])
    with pytest.raises(EntryFault):
        remove_scale(np.diag([1.0, 1.0, -1.0, 1.0]))
    root, truths = fixture_roots["real275"]
    records, _ = _records("real275", root)
    for key, truth in truths.items():
        rec = records[key]
        assert np.allclose(rec.R_gt, truth.R, atol=1e-9)
        assert rec.extra["nocs_scale"] == pytest.approx(truth.extra["scale"])
        assert rec.mask is not None and rec.category == truth.extra["category"]


def test_omni6dpose_quaternion_order(fixture_roots) -> None:
    root, truths = fixture_roots["omni6dpose"]
    records, _ = _records("omni6dpose", root)
    for key, truth in truths.items():
        assert np.allclose(records[key].R_gt, truth.R, atol=1e-9)
        assert np.allclose(records[key].K, truth.K)


@pytest.mark.parametrize("zipped", [False, True])
def test_exr_reader_round_trip(tmp_path: Path, zipped: bool) -> None:
    plane = np.zeros((37, 23), np.float32)
    plane[5:20, 3:9] = 3
    plane[30, 22] = 7.5
    fx.write_exr(tmp_path / "m.exr", plane, zip_compression=zipped)
    assert np.array_equal(read_exr_channel(tmp_path / "m.exr"), plane)


def test_objectron_opengl_to_opencv_flip(fixture_roots) -> None:
    root, truths = fixture_roots["objectron"]
    records, _ = _records("objectron", root)
    for key, truth in truths.items():
        rec = records[key]
        assert np.allclose(rec.R_gt, np.diag([1, -1, -1]) @ truth.extra["R_gl"], atol=1e-5)
        assert np.allclose(rec.K, truth.K, atol=0.05)
        assert rec.extra["k_fit_px"] < 0.05
        assert rec.image is not None and rec.image.shape == (256, 192, 3)


def test_objectron_fit_absorbs_a_quarter_turn() -> None:
    from lightning_canon.eval.benchmarks.objectron import fit_intrinsics

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-0.2, 0.2, (9, 2)), rng.uniform(0.8, 1.2, (9, 1))], 1)
    K = np.array([[300.0, 0, 100], [0, 310, 140], [0, 0, 1]])
    Rz = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    uv = _project(x, K, Rz, np.zeros(3))
    K_fit, Rz_fit, rms = fit_intrinsics(x, uv)
    assert rms < 1e-6 and np.allclose(K_fit, K) and np.allclose(Rz_fit, Rz)


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_cli_writes_decodable_shards(name: str, fixture_roots, tmp_path: Path) -> None:
    root, truths = fixture_roots[name]
    out = tmp_path / "out"
    args = [name, "--root", str(root), "--out", str(out), "--size", "64", *CLI_ARGS.get(name, [])]
    code = convert_main(args)
    assert code == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["num_written"] == len(truths)
    assert set(manifest["skipped_by_reason"]) == EXPECTED_FAULTS[name]
    assert all({"entry", "reason", "detail"} <= set(s) for s in manifest["skipped"])
    groups = [
        schema.decode_sample(raw, with_ground_truth=True)
        for shard in manifest["shards"]
        for raw in read_shard(out / shard)
    ]
    assert len(groups) == len(truths)
    for g in groups:
        assert g.meta.num_views == 1 and g.meta.image_size == (64, 64)
        assert g.meta.source == name and g.meta.split == "test"
        assert g.ground_truth is not None and len(g.ground_truth.R_cam_obj) == 1
        assert np.allclose(g.ground_truth.R_seq_obj, np.eye(3))
        assert g.valid.any() and g.mask.any()
        assert np.allclose(np.asarray(g.ground_truth.R_cam_obj[0]), g.R_cam_seq[0], atol=1e-6)


def test_cli_limit_and_unknown_root(fixture_roots, tmp_path: Path) -> None:
    root, _ = fixture_roots["objectron"]
    out = tmp_path / "lim"
    assert convert_main(["objectron", "--root", str(root), "--out", str(out), "--limit", "1"]) == 0
    assert json.loads((out / "manifest.json").read_text())["num_written"] == 1
    # A missing root is a user error (exit 2), found before the output is touched.
    assert convert_main(["pascal3d", "--root", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    assert json.loads((out / "manifest.json").read_text())["num_written"] == 1


def test_broken_record_is_reported_not_raised(tmp_path: Path) -> None:
    rec = EvalRecord(
        key="x",
        category="car",
        source="t",
        split="test",
        box=np.array([5.0, 5, 4, 9]),
        K=np.eye(3),
        R_gt=np.eye(3),
        t_gt=np.zeros(3),
        symmetry=1,
        image=np.zeros((10, 10, 3), np.uint8),
    )
    with pytest.raises(EntryFault, match="bad_box"):
        record_to_group(rec)
    rec.box = np.array([1.0, 1, 8, 8])
    rec.R_gt = np.diag([1.0, 1, -1])
    with pytest.raises(EntryFault, match="bad_rotation"):
        record_to_group(rec)
