"""Pascal3D+, ObjectNet3D, ImageNet3D: owner-format fixtures -> records in the +y-up object frame.

The owners' camera is ``project_3d.m`` (Pascal3D+ / ObjectNet3D toolboxes) and ImageNet3D's
``render_utils.proj2d`` (the same formula), see ``fixtures_pascal_family``. Each record must
agree with it after the one fixed frame change (CAD z-up -> object y-up), and identical-looking
views of symmetric categories must score 0 deg through the symmetry-aware error.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from data_prep.benchmarks import main as convert_main
from lightning_canon.eval.benchmarks import EntryFault, get_adapter
from lightning_canon.eval.benchmarks.pascal3d import (
    CAD_TO_OBJECT,
    CATEGORIES,
    COMMON3D_CATEGORIES,
    Pascal3DAdapter,
)
from lightning_canon.eval.metrics import rotation_error_deg, symmetric_rotation_error_deg


def _load(name: str):
    # --import-mode=importlib: load the sibling module by path, not as a package import.
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


fx = _load("fixtures_pascal_family")
KWARGS = {"objectnet3d": {"categories": "all"}}  # bottle/diningtable are outside Common3D's 20


def _deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(rotation_error_deg(torch.from_numpy(A)[None], torch.from_numpy(B)[None])[0])


def _records(name: str, root: Path, **kwargs):
    adapter = get_adapter(name, **kwargs)
    records, faults = {}, []
    for entry in adapter.entries(root, "test"):
        for r in adapter.load(root, entry, "test"):
            if isinstance(r, EntryFault):
                faults.append(r)
            else:
                records[r.key] = r
    return records, faults


@pytest.fixture(scope="module")
def roots(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict]]:
    out = {}
    for name, writer in fx.WRITERS.items():
        root = tmp_path_factory.mktemp(f"{name}_owner")
        out[name] = (root, writer(root))
    return out


@pytest.mark.parametrize("name", sorted(fx.WRITERS))
def test_rotation_agrees_with_owner_camera_after_frame_change(name: str, roots) -> None:
    root, truths = roots[name]
    records, faults = _records(name, root, **KWARGS.get(name, {}))
    assert set(records) == set(truths)
    assert [f.reason for f in faults] == (["ignored"] * len(truths) if name == "imagenet3d" else [])
    for key, truth in truths.items():
        rec = records[key]
        R_owner = truth["R_owner"]  # OpenCV rotation of project_3d.m, z-up CAD frame
        # the fixed frame change, object side: x_obj = CAD_TO_OBJECT @ x_cad
        assert _deg(rec.R_gt, R_owner @ CAD_TO_OBJECT.T) < 1e-3
        # independently of the constant: our +y is the owner's up axis (+z) seen by the camera,
        # and our +z is the owner's -y (the side azimuth 0 looks at)
        assert np.allclose(rec.R_gt[:, 1], R_owner[:, 2], atol=1e-9)
        assert np.allclose(rec.R_gt[:, 2], -R_owner[:, 1], atol=1e-9)
        # the owner's own projection of the CAD points, fitted back with our (y-up) points
        uv_owner = truth["uv_proj2d"] if name == "imagenet3d" else truth["uv_matlab"] - 0.5
        ok, rvec, tvec = cv2.solvePnP(
            rec.points, uv_owner, rec.K, None, flags=cv2.SOLVEPNP_ITERATIVE
        )
        assert ok
        R_fit = cv2.Rodrigues(rvec)[0]
        assert _deg(R_fit, rec.R_gt) < 1e-3, f"{name} {key}"
        assert np.allclose(rec.points, fx.KP_CAD @ CAD_TO_OBJECT.T)


@pytest.mark.parametrize("name", sorted(fx.WRITERS))
def test_identical_looking_symmetric_views_score_zero(name: str, roots) -> None:
    root, truths = roots[name]
    records, _ = _records(name, root, **KWARGS.get(name, {}))
    by_cat: dict[str, list] = {}
    for key in sorted(truths):
        by_cat.setdefault(truths[key]["category"], []).append((records[key], truths[key]))
    for category, turn, symmetry in (("bottle", 90.0, 0), ("diningtable", 180.0, 2)):
        (r1, t1), (r2, t2) = by_cat[category]
        assert r1.symmetry == r2.symmetry == symmetry
        assert abs((t2["angles"][0] - t1["angles"][0]) % 360 - turn % 360) < 1e-9
        R1, R2 = (torch.from_numpy(r.R_gt)[None] for r in (r1, r2))
        assert float(rotation_error_deg(R1, R2)[0]) == pytest.approx(turn, abs=1e-6)
        assert float(symmetric_rotation_error_deg(R1, R2, symmetry)[0]) < 1e-4
        # the same views in the z-up CAD frame are what the y-up metric must not see
        C1, C2 = (torch.from_numpy(t["R_owner"])[None] for t in (t1, t2))
        assert float(symmetric_rotation_error_deg(C1, C2, symmetry)[0]) > 10.0


def test_azimuth_turns_about_object_y(roots) -> None:
    """A turn of the azimuth by delta is the object-side factor R_y(-delta)."""
    root, truths = roots["pascal3d"]
    records, _ = _records("pascal3d", root)
    r1, r2 = (records[k] for k in sorted(k for k in truths if k.startswith("bottle")))
    d = math.radians(90.0)
    Ry = np.array([[math.cos(-d), 0, math.sin(-d)], [0, 1, 0], [-math.sin(-d), 0, math.cos(-d)]])
    assert np.allclose(r2.R_gt, r1.R_gt @ Ry, atol=1e-9)


def test_category_sets() -> None:
    assert Pascal3DAdapter().categories == CATEGORIES
    assert Pascal3DAdapter("common3d").categories == COMMON3D_CATEGORIES
    assert set(COMMON3D_CATEGORIES) == {
        "bicycle",
        "bus",
        "car",
        "chair",
        "motorbike",
        "sofa",
        "tvmonitor",
    }
    assert Pascal3DAdapter("car, Bus").categories == ("car", "bus")
    with pytest.raises(ValueError, match="unknown categories"):
        Pascal3DAdapter("car,teapot")
    assert len(get_adapter("objectnet3d").categories) == 20
    assert get_adapter("objectnet3d", categories="all").categories is None


def test_objectnet3d_default_keeps_common3d_only(roots) -> None:
    root, truths = roots["objectnet3d"]
    records, _ = _records("objectnet3d", root)
    assert {r.category for r in records.values()} == {"car"}


def test_cli_categories(roots, tmp_path: Path, capsys) -> None:
    import json

    root, _ = roots["pascal3d"]
    out = tmp_path / "p3d"
    assert (
        convert_main(
            [
                "pascal3d",
                "--root",
                str(root),
                "--out",
                str(out),
                "--size",
                "32",
                "--categories",
                "common3d",
            ]
        )
        == 0
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["categories"] == {"car": 1}
    assert manifest["options"] == {"categories": "common3d"}
    capsys.readouterr()
    for args in (
        ["pascal3d", "--categories", "teapot"],
        ["real275", "--categories", "can"],
        ["pascal3d", "--objectron-source", "oa2"],
    ):
        code = convert_main(
            [*args[:1], "--root", str(root), "--out", str(tmp_path / "x"), *args[1:]]
        )
        assert code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("python -m data_prep.benchmarks: error: ")
    assert not (tmp_path / "x").exists()
