"""Rotation metrics against hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from lightning_canon.eval.metrics import (
    accuracy_at,
    frame_agreement,
    rotation_error_deg,
    summarize,
    symmetric_rotation_error_deg,
    up_axis_error_deg,
    view_agreement,
)
from lightning_canon.eval.symmetry import load_symmetry_table, normalize_category, symmetry_of
from lightning_canon.geometry.rotations import random_rotation, rotation_x, rotation_y, rotation_z

EYE = torch.eye(3, dtype=torch.float64)


def _deg(x: float) -> torch.Tensor:
    """Angle in radians as a float64 tensor, so the axis rotations are built in float64."""
    return torch.tensor(math.radians(x), dtype=torch.float64)


def test_geodesic_hand_cases() -> None:
    assert rotation_error_deg(EYE, rotation_y(_deg(90))).item() == pytest.approx(90)
    assert rotation_error_deg(EYE, EYE).item() == pytest.approx(0, abs=1e-12)
    assert rotation_error_deg(EYE, rotation_x(_deg(180))).item() == pytest.approx(180)
    # Slightly non-orthonormal input must not give NaN.
    assert torch.isfinite(rotation_error_deg(EYE, EYE * (1 + 1e-9)))


def test_geodesic_matches_scipy_batched() -> None:
    g = torch.Generator().manual_seed(0)
    A = random_rotation(64, generator=g, dtype=torch.float64)
    B = random_rotation(64, generator=g, dtype=torch.float64)
    ref = Rotation.from_matrix((A.transpose(-1, -2) @ B).numpy()).magnitude() * 180 / math.pi
    assert torch.allclose(rotation_error_deg(A, B), torch.from_numpy(ref), atol=1e-8)


@pytest.mark.parametrize(
    ("symmetry", "yaw_deg", "expected"),
    [
        (1, 180, 180),
        (2, 180, 0),
        (2, 90, 90),
        (2, 200, 20),
        (4, 90, 0),
        (4, 270, 0),
        (4, 100, 10),
        (4, 45, 45),
        (0, 137, 0),
    ],
)
def test_symmetry_about_object_up(symmetry: int, yaw_deg: float, expected: float) -> None:
    g = torch.Generator().manual_seed(1)
    R_gt = random_rotation(5, generator=g, dtype=torch.float64)
    R_pred = R_gt @ rotation_y(_deg(yaw_deg))  # object-side yaw
    err = symmetric_rotation_error_deg(R_gt, R_pred, symmetry)
    assert torch.allclose(err, torch.full((5,), float(expected), dtype=torch.float64), atol=1e-6)


def test_symmetry_acts_on_object_side_not_camera_side() -> None:
    R_gt = rotation_x(_deg(60))
    R_cam_side = rotation_y(_deg(180)) @ R_gt  # camera-side yaw is a real change
    assert symmetric_rotation_error_deg(R_gt, R_cam_side, 2).item() > 1.0


def test_continuous_symmetry_tilt() -> None:
    R_gt = rotation_z(_deg(20)) @ rotation_y(_deg(70))
    tilt = rotation_x(_deg(30))
    R_pred = R_gt @ rotation_y(_deg(-40)) @ tilt @ rotation_y(_deg(123))
    assert symmetric_rotation_error_deg(R_gt, R_pred, 0).item() == pytest.approx(30)
    assert up_axis_error_deg(R_gt, R_pred).item() == pytest.approx(30)
    upside_down = R_gt @ rotation_z(_deg(180))
    assert symmetric_rotation_error_deg(R_gt, upside_down, 0).item() == pytest.approx(180)


def test_mixed_symmetry_tensor() -> None:
    R_gt = EYE.expand(4, 3, 3)
    R_pred = rotation_y(torch.full((4,), math.pi, dtype=torch.float64))
    err = symmetric_rotation_error_deg(R_gt, R_pred, torch.tensor([1, 2, 4, 0]))
    assert torch.allclose(err, torch.tensor([180.0, 0, 0, 0], dtype=torch.float64), atol=1e-6)


def test_symmetric_error_bad_input() -> None:
    with pytest.raises(ValueError, match="symmetry"):
        symmetric_rotation_error_deg(EYE, EYE, 3)
    with pytest.raises(ValueError, match="symmetry"):
        symmetric_rotation_error_deg(EYE.expand(4, 3, 3), EYE.expand(4, 3, 3), torch.ones(3))
    with pytest.raises(ValueError, match="R_pred"):
        symmetric_rotation_error_deg(EYE, torch.eye(4), 1)


def test_accuracy_at() -> None:
    errors = torch.tensor([1.0, 14.0, 15.0, 29.0, 31.0, float("nan")])
    assert accuracy_at(errors, 15).item() == pytest.approx(3 / 6)
    assert accuracy_at(errors, 30).item() == pytest.approx(4 / 6)


def test_summarize_hand_case() -> None:
    errors = torch.tensor([5.0, 20.0, 40.0, 10.0, float("nan")])
    cats = ["car", "car", "car", "mug", "mug"]
    out = summarize(errors, cats)
    assert out["overall/count"] == 5
    assert out["overall/acc15"] == pytest.approx(2 / 5)
    assert out["overall/acc30"] == pytest.approx(3 / 5)
    assert out["overall/median"] == pytest.approx(20.0)
    assert out["car/median"] == pytest.approx(20.0)
    assert out["car/acc30"] == pytest.approx(2 / 3)
    assert out["mug/acc15"] == pytest.approx(0.5)
    assert out["category_mean/acc30"] == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert out["category_mean/count"] == 2


def test_symmetry_table() -> None:
    table = load_symmetry_table()
    assert all(v in (0, 1, 2, 4) for v in table.values())
    expected = {"bottle": 0, "bench": 2, "table": 4, "teapot": 1, "car": 1, "mug": 1}
    for name, cls in expected.items():
        assert symmetry_of(name) == cls
    pascal = (
        "aeroplane bicycle boat bottle bus car chair diningtable motorbike sofa train tvmonitor"
    )
    real275 = "bottle bowl camera can laptop mug"
    objectron = "bike book bottle camera cereal_box chair cup laptop shoe"
    common3d = (
        "backpack bench bicycle bus car cellphone chair sofa cup hair_dryer keyboard laptop "
        "microwave motorbike mouse remote_control suitcase toaster toilet tvmonitor"
    )
    for names in (pascal, real275, objectron, common3d):
        missing = [n for n in names.split() if n not in table]
        assert not missing
    assert symmetry_of("Dining Table".replace(" ", "")) == table["diningtable"]
    assert normalize_category(" Cereal-Box ") == "cereal_box"
    with pytest.raises(KeyError, match="unknown category"):
        symmetry_of("definitely_not_a_category")
    assert symmetry_of("definitely_not_a_category", default=1) == 1


def test_symmetry_table_custom_file(tmp_path) -> None:
    path = tmp_path / "sym.csv"
    path.write_text("category,symmetry_class\nwidget,4\n")
    table = load_symmetry_table(path)
    assert symmetry_of("widget", table=table) == 4
    path.write_text("category,symmetry_class\nwidget,3\n")
    with pytest.raises(ValueError, match="symmetry_class"):
        load_symmetry_table(path)


def test_frame_agreement_counts_sequences_near_the_category_medoid():
    g = torch.Generator().manual_seed(0)
    shared = random_rotation(1, generator=g)[0].double()
    small = rotation_x(torch.tensor(0.1, dtype=torch.float64))  # 5.7 deg off
    car = [shared @ small] * 6 + list(random_rotation(4, generator=g).double())  # 6 of 10 agree
    # A 2-fold symmetric category: a yaw flip on the object side is the same frame.
    flip = rotation_y(torch.tensor(math.pi, dtype=torch.float64))
    bench = [shared, shared @ flip, shared, shared @ flip]
    frames = torch.stack(car + bench)
    cats = ["car"] * 10 + ["bench"] * 4
    agreement = frame_agreement(frames, cats, [1] * 10 + [2] * 4)
    assert agreement["car"] == pytest.approx(5 / 9)  # the medoid itself is not counted
    assert agreement["bench"] == pytest.approx(1.0)
    # The same bench frames as an asymmetric class only half agree.
    assert frame_agreement(frames[10:], cats[10:], [1] * 4)["bench"] == pytest.approx(1 / 3)
    # Random frames are at chance, and a single sequence has nothing to agree with.
    rand = random_rotation(200, generator=g).double()
    assert frame_agreement(rand, ["x"] * 200, [1] * 200)["x"] < 0.1
    assert frame_agreement(frames[:1], ["solo"], [1]) == {}
    with pytest.raises(ValueError, match="categories"):
        frame_agreement(frames, cats[:3], [1] * 14)


def test_view_agreement_needs_only_the_sfm_cameras():
    # Two sequences of 5 views, each in its own arbitrary sequence frame (no object frame).
    # A network tied to the object predicts R_cam_cube = R_cam_seq R_seq_cube for a fixed
    # per-sequence R_seq_cube; views that stray or fail do not agree.
    g = torch.Generator().manual_seed(0)
    G, V = 2, 5
    R_cam_seq = random_rotation(G * V, generator=g).double().view(G, V, 3, 3)
    R_seq_cube = random_rotation(G, generator=g).double()
    small = rotation_x(torch.tensor(0.1, dtype=torch.float64))  # 5.7 deg of noise
    R_cam_cube = R_cam_seq @ R_seq_cube[:, None] @ small
    ok = torch.ones(G, V, dtype=torch.bool)
    assert view_agreement(R_cam_cube, R_cam_seq, ok).tolist() == pytest.approx([1.0, 1.0])
    # Sequence 0: one view predicts a random frame; sequence 1: two views have no pose.
    R_cam_cube[0, 4] = random_rotation(1, generator=g).double()[0]
    ok[1, :2] = False
    assert view_agreement(R_cam_cube, R_cam_seq, ok).tolist() == pytest.approx([3 / 4, 2 / 4])
    # The same poses seen without the cameras (R_cam_seq = I) do not agree: it is the SfM
    # cameras that carry the views into one frame.
    eye = torch.eye(3, dtype=torch.float64).expand(G, V, 3, 3)
    assert view_agreement(R_cam_cube, eye, torch.ones(G, V, dtype=torch.bool)).max() < 0.5
    # No posed view at all scores 0; random single-view frames are near chance.
    none = torch.zeros(G, V, dtype=torch.bool)
    assert view_agreement(R_cam_cube, R_cam_seq, none).tolist() == [0.0, 0.0]
    rand = random_rotation(400 * 4, generator=g).double().view(400, 4, 3, 3)
    eye = torch.eye(3, dtype=torch.float64).expand(400, 4, 3, 3)
    assert view_agreement(rand, eye, torch.ones(400, 4)).mean() < 0.1
    with pytest.raises(ValueError, match="at least 2 views"):
        view_agreement(R_cam_cube[:, :1], R_cam_seq[:, :1], ok[:, :1])
