"""OrientAnything V2's Objectron crops: records agree with the owner's rotation code."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from data_prep.benchmarks import main as convert_main
from lightning_canon.data import schema
from lightning_canon.data.shards import read_shard
from lightning_canon.eval.benchmarks import EntryFault, record_to_group
from lightning_canon.eval.benchmarks.objectron_oa2 import (
    OA2_TO_OPENCV,
    OBJECT_TO_OA2,
    OA2ObjectronAdapter,
    oa2_angles_to_opencv,
)
from lightning_canon.eval.metrics import rotation_error_deg, symmetric_rotation_error_deg


def _load(name: str):
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


fx = _load("fixtures_oa2_objectron")


def _deg(A, B) -> float:
    A, B = (torch.as_tensor(np.asarray(M, dtype=np.float64))[None] for M in (A, B))
    return float(rotation_error_deg(A, B)[0])


def _owner_opencv(azi: float, ele: float, rot: float) -> np.ndarray:
    """The owner's object rotation, moved to OpenCV by the owner's axis change ``L`` and to our
    object frame by a fixed object-side matrix."""
    R_obj = fx.azi_ele_rot_to_Obj_Rmatrix_batch(azi, ele, rot)[0].double().numpy()
    L = fx.R_TRANS_AXIS_LEFT.double().numpy()
    return L @ R_obj @ OBJECT_TO_OA2


def _read(root: Path, **kwargs):
    adapter = OA2ObjectronAdapter(**kwargs)
    records, faults = {}, []
    for entry in adapter.entries(root, "test"):
        try:
            results = adapter.load(root, entry, "test")
        except EntryFault as fault:
            faults.append(fault)
            continue
        for r in results:
            records[r.key] = r
    return records, faults


@pytest.mark.parametrize("flat", [False, True])
def test_records_agree_with_owner_rotation(tmp_path: Path, flat: bool) -> None:
    truths = fx.write_oa2_objectron(tmp_path, flat=flat)
    records, faults = _read(tmp_path)
    assert set(records) == set(truths)
    assert [f.reason for f in faults] == ["missing_image"]
    assert np.allclose(OA2_TO_OPENCV, fx.R_TRANS_AXIS_LEFT.numpy())
    for idx, (cat, azi, ele, rot) in truths.items():
        rec = records[idx]
        assert rec.category == cat.rstrip("s")  # "cups" -> "cup"
        assert rec.source == "objectron" and not rec.t_known
        assert _deg(rec.R_gt, _owner_opencv(azi, ele, rot)) < 1e-3
        H, W = rec.image.shape[:2]
        assert rec.box.tolist() == [0.0, 0.0, W, H]
        assert rec.K[0, 2] == W / 2 and rec.K[1, 2] == H / 2
        group = record_to_group(rec, size=32)
        assert np.allclose(group.ground_truth.R_cam_obj[0], rec.R_gt, atol=1e-6)


def test_geometry_of_the_angles() -> None:
    """azi turns about the object's +y, ele > 0 looks from above, rot > 0 is counter-clockwise."""
    R0 = oa2_angles_to_opencv(0, 0, 0)
    assert np.allclose(R0[:, 1], [0, -1, 0]) and np.allclose(R0[:, 2], [0, 0, -1])
    d = math.radians(90)
    Ry = np.array([[math.cos(-d), 0, math.sin(-d)], [0, 1, 0], [-math.sin(-d), 0, math.cos(-d)]])
    assert np.allclose(oa2_angles_to_opencv(123, 20, 5), oa2_angles_to_opencv(33, 20, 5) @ Ry)
    up = oa2_angles_to_opencv(0, 30, 0)[:, 1]  # the up axis tilts toward the camera (-z)
    assert np.allclose(up, [0, -math.cos(math.radians(30)), -0.5])
    up = oa2_angles_to_opencv(0, 0, 30)[:, 1]  # image x right, y down: tilted to the left
    assert up[0] < 0 and up[1] < 0


def test_pairwise_errors_match_owner_metric_without_roll() -> None:
    """OrientAnything V2 scores with ``rotation_err``: the geodesic between two
    ``angles_to_matrix``. With ``rot = 0`` (the owner zeroes the predicted roll) our rotations
    give the same errors."""
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(200):
        a = rng.uniform(0, 360, 2)
        e = rng.uniform(-85, 85, 2)
        X = fx.angles_to_matrix(torch.tensor(np.stack([a, e, np.zeros(2)], 1)) * math.pi / 180)
        X = X.double().reshape(2, 3, 3).numpy()
        ours = [oa2_angles_to_opencv(a[i], e[i], 0.0) for i in range(2)]
        worst = max(worst, abs(_deg(X[0], X[1]) - _deg(*ours)))
    assert worst < 1e-3


def test_symmetric_views_score_zero(tmp_path: Path) -> None:
    fx.write_oa2_objectron(tmp_path)
    records, _ = _read(tmp_path, categories="bottle")
    assert sorted(records) == ["0", "1"]
    r0, r1 = records["0"], records["1"]
    assert r0.symmetry == 0
    R0, R1 = (torch.from_numpy(r.R_gt)[None] for r in (r0, r1))
    assert float(rotation_error_deg(R0, R1)[0]) == pytest.approx(90.0, abs=1e-6)
    assert float(symmetric_rotation_error_deg(R0, R1, 0)[0]) < 1e-4


def test_cli_oa2_source(tmp_path: Path, capsys) -> None:
    truths = fx.write_oa2_objectron(tmp_path / "root")
    out = tmp_path / "out"
    args = ["objectron", "--root", str(tmp_path / "root"), "--out", str(out), "--size", "32"]
    assert convert_main([*args, "--objectron-source", "oa2"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["num_written"] == len(truths)
    assert manifest["skipped_by_reason"] == {"missing_image": 1}
    assert manifest["options"] == {"objectron_source": "oa2"}
    assert manifest["categories"] == {"bottle": 2, "chair": 2, "cup": 1}
    groups = [
        schema.decode_sample(raw, with_ground_truth=True)
        for shard in manifest["shards"]
        for raw in read_shard(out / shard)
    ]
    assert {g.meta.source for g in groups} == {"objectron"}
    capsys.readouterr()
    bad = convert_main([*args, "--objectron-source", "oa2", "--frame-stride", "5"])
    assert bad == 2
    assert (
        capsys.readouterr()
        .err.strip()
        .startswith("python -m data_prep.benchmarks: error: --frame-stride")
    )
