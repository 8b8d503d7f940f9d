"""Omni6DPose adapter against a fixture in the owners' format, checked with the owners' formulas.

Taken from Omni6DPose/Omni6DPoseAPI ``common/`` (the ``cutoop`` package, MIT licence, (c) 2024
Jiyao Zhang), as one-liners or data: ``data_loader.Dataset.load_mask`` (its last line, on the
decoded channel), ``image_meta.ImageMetaData`` (the mask id from the object key),
``data_types.Pose.to_affine`` (the quaternion order), ``rotation.rot_diff_theta`` /
``rot_diff_axis`` / ``rot_diff_sym``'s cylinder branch, the groups of ``rotation.rots_of_sym``
(``cube_flip_group``, ``qtr``) and the ``STANDARD_SYMMETRY`` name table.
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from data_prep.benchmarks import convert
from lightning_canon.eval.benchmarks import EntryFault
from lightning_canon.eval.benchmarks.omni6dpose import (
    Omni6DPoseAdapter,
    read_exr_channel,
    read_mask_ids,
    symmetry_class,
    symmetry_name,
)
from lightning_canon.eval.metrics import rotation_error_deg, symmetric_rotation_error_deg
from lightning_canon.geometry.rotations import rotation_y


def _load(name: str):
    if name not in sys.modules:  # --import-mode=importlib: load the sibling module by path
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


fx = _load("fixtures_omni6dpose")

# cutoop rotation.STANDARD_SYMMETRY: name -> (any, x, y, z)
STANDARD_SYMMETRY = {
    "any": (True, "any", "any", "any"),
    "cube": (False, "quarter", "quarter", "quarter"),
    "box": (False, "half", "half", "half"),
    "none": (False, "none", "none", "none"),
    "x-flip": (False, "half", "none", "none"),
    "y-flip": (False, "none", "half", "none"),
    "z-flip": (False, "none", "none", "half"),
    "x-square-tube": (False, "quarter", "half", "half"),
    "y-square-tube": (False, "half", "quarter", "half"),
    "z-square-tube": (False, "half", "half", "quarter"),
    "x-square-pyramid": (False, "quarter", "none", "none"),
    "y-square-pyramid": (False, "none", "quarter", "none"),
    "z-square-pyramid": (False, "none", "none", "quarter"),
    "x-cylinder": (False, "any", "half", "half"),
    "y-cylinder": (False, "half", "any", "half"),
    "z-cylinder": (False, "half", "half", "any"),
    "x-cone": (False, "any", "none", "none"),
    "y-cone": (False, "none", "any", "none"),
    "z-cone": (False, "none", "none", "any"),
}


def _label(name: str) -> dict:
    a, x, y, z = STANDARD_SYMMETRY[name]
    return {"any": a, "x": x, "y": y, "z": z}


ROT180 = {a: Rotation.from_rotvec(math.pi * np.eye(3)[i]).as_matrix() for i, a in enumerate("xyz")}
QTR_Y = [Rotation.from_rotvec(k * math.pi / 2 * np.eye(3)[1]).as_matrix() for k in range(4)]
CUBE_FLIP_GROUP = [np.eye(3), ROT180["x"], ROT180["y"], ROT180["z"]]


def cutoop_rot_diff_theta(rA, rB_Nx3x3):
    R = rA @ rB_Nx3x3.reshape(-1, 3, 3).transpose(0, 2, 1)
    return np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))


def cutoop_rot_diff_axis(rA, rB_Nx3x3, axis):
    y1 = rA.reshape(3, 3) @ axis
    y2 = rB_Nx3x3.reshape(-1, 3, 3) @ axis
    val = y2.dot(y1) / (np.linalg.norm(y1) * np.linalg.norm(y2, axis=1))
    return np.arccos(np.clip(val, -1, 1))


def owners_error_deg(R_gt: np.ndarray, R_pred: np.ndarray, name: str) -> float:
    """``rot_diff_sym(R_gt, R_pred, sym)`` for the labels of the fixture, in degrees."""
    y = np.array([0, 1, 0])
    if name == "none":
        theta = cutoop_rot_diff_theta(R_gt, R_pred[None])[0]
    elif name == "y-cone":
        theta = cutoop_rot_diff_axis(R_gt, R_pred[None], y)[0]
    elif name == "y-cylinder":
        theta = min(
            cutoop_rot_diff_axis(R_gt @ ROT180["x"], R_pred[None], y)[0],
            cutoop_rot_diff_axis(R_gt, R_pred[None], y)[0],
        )
    else:  # discrete groups: min over R_pred @ g (rot_canonical_sym)
        group = {
            "box": CUBE_FLIP_GROUP,
            "y-square-pyramid": QTR_Y,
            "z-flip": [np.eye(3), ROT180["z"]],
        }
        theta = cutoop_rot_diff_theta(R_gt, R_pred @ np.array(group[name])).min()
    return math.degrees(theta)


@pytest.fixture(scope="module")
def omni(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("omni6dpose")
    truths = fx.write_omni6dpose(root)
    adapter = Omni6DPoseAdapter()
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
    return root, truths, records, faults


def test_symmetry_names_follow_the_owners_table() -> None:
    for name in STANDARD_SYMMETRY:
        assert symmetry_name(_label(name)) == name
    assert symmetry_name({"any": False, "x": "any", "y": "any", "z": "none"}) == "any"
    assert symmetry_name({"any": False, "x": "quarter", "y": "any", "z": "none"}) == "any"
    classes = {name: symmetry_class(_label(name)) for name in STANDARD_SYMMETRY}
    assert classes["y-cone"] == classes["y-cylinder"] == classes["any"] == 0
    assert classes["y-flip"] == classes["box"] == classes["x-cylinder"] == 2
    assert classes["y-square-pyramid"] == classes["cube"] == 4
    assert classes["none"] == classes["x-flip"] == classes["z-cone"] == 1
    with pytest.raises(ValueError):
        symmetry_name({"any": False, "x": "inf", "y": "none", "z": "none"})


def test_records_read_the_owners_format(omni) -> None:
    root, truths, records, faults = omni
    assert set(records) == set(truths)
    assert sorted(f.reason for f in faults) == ["invalid_object", "unreadable_annotation"]
    instances = json.loads((root / "Meta" / "real_obj_meta.json").read_text())["instance_dict"]
    for key, truth in truths.items():
        rec = records[key]
        assert rec.category == truth.extra["category"].replace(" ", "_")
        assert rec.symmetry == truth.extra["symmetry"], (key, rec.extra["symmetry_label"])
        assert rec.extra["oid"] == truth.extra["oid"]
        assert np.allclose(rec.K, truth.K)
        assert np.allclose(rec.points, truth.points)
        assert np.array_equal(rec.box, truth.box)
        label = instances[truth.extra["oid"]]["tag"]["symmetry"]
        assert rec.extra["symmetry_label"] == symmetry_name(label)


def test_masks_rotations_and_sizes_agree_with_cutoop(omni) -> None:
    root, truths, records, _ = omni
    for entry in ("ROPE/000000/000000", "ROPE/000000/000001"):
        meta = json.loads(Path(root / f"{entry}_meta.json").read_text())
        img = cv2.imread(str(root / f"{entry}_mask.exr"), cv2.IMREAD_ANYCOLOR | cv2.IMREAD_ANYDEPTH)
        if img is None:  # this OpenCV has no EXR codec: decode the same channel ourselves
            img = read_exr_channel(root / f"{entry}_mask.exr", prefer=("R",)).astype(np.float32)
        if img.ndim == 3:
            img = img[:, :, 2]
        mask = np.array(img * 255, dtype=np.uint8)  # cutoop Dataset.load_mask
        assert np.array_equal(mask, read_mask_ids(root / f"{entry}_mask.exr"))
        for k, obj in meta["objects"].items():
            mask_id = int(k.split("_")[0])  # cutoop ImageMetaData.__post_init__
            key = f"{entry}_{mask_id}"
            if not obj["is_valid"]:
                assert key not in records
                continue
            rec = records[key]
            q = obj["quaternion_wxyz"]
            R_cutoop = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # Pose.to_affine
            err = rotation_error_deg(torch.from_numpy(R_cutoop), torch.from_numpy(rec.R_gt))
            assert float(err) < 1e-3
            assert np.allclose(rec.t_gt, obj["translation"])
            assert np.array_equal(rec.mask > 0, mask == mask_id)
            assert rec.mask.any()
            dims = fx.INSTANCES[obj["meta"]["oid"]][2]
            size = np.array(obj["meta"]["scale"]) * np.array(dims)  # eval_utils gt_size
            assert np.allclose(2 * np.abs(rec.points).max(axis=0), size)


def test_symmetric_error_against_the_owners(omni) -> None:
    _, _, records, _ = omni
    rng = np.random.default_rng(1)
    for rec in records.values():
        name = rec.extra["symmetry_label"]
        R_gt = torch.from_numpy(rec.R_gt)
        for angle in (0.4, 2.0, math.pi, 5.1):  # turned about the up axis (+y)
            R_turned = R_gt @ rotation_y(torch.tensor(angle, dtype=torch.float64))
            ours = float(symmetric_rotation_error_deg(R_gt, R_turned, rec.symmetry))
            if name in ("y-cone", "y-cylinder"):  # a bottle or can turned: looks the same
                assert ours < 1e-6
                assert owners_error_deg(rec.R_gt, R_turned.numpy(), name) < 1e-3
        for _ in range(20):
            R_pred = Rotation.random(random_state=rng).as_matrix()
            ours = float(symmetric_rotation_error_deg(R_gt, torch.from_numpy(R_pred), rec.symmetry))
            owners = owners_error_deg(rec.R_gt, R_pred, name)
            if name in ("none", "y-cone", "y-square-pyramid"):  # our class is the owners' group
                assert ours == pytest.approx(owners, abs=1e-3), name
            else:  # our group is a subgroup of the owners': never a smaller error
                assert ours >= owners - 1e-3, name


def test_mask_ids_are_rounded_not_truncated(tmp_path: Path) -> None:
    """Every id survives values a step below ``id / 255`` (HALF storage), which the owners'
    truncating cast would lose; float32 ``id / 255`` (the fixture's storage) agrees with it."""
    ids = np.arange(256, dtype=np.float64).reshape(16, 16)
    for dtype in (np.float16, np.float32):
        plane = (ids / 255).astype(dtype).astype(np.float32)
        fx.write_exr_channels(tmp_path / "m.exr", {"R": plane, "G": plane, "B": plane})
        assert np.array_equal(read_mask_ids(tmp_path / "m.exr"), ids.astype(np.int64))
    truncated = np.array((ids / 255).astype(np.float16).astype(np.float32) * 255, dtype=np.uint8)
    assert (truncated != ids).sum() == 131


def test_unknown_objects_and_missing_metadata(tmp_path: Path) -> None:
    fx.write_omni6dpose(tmp_path)
    meta_path = tmp_path / "Meta" / "real_obj_meta.json"
    content = json.loads(meta_path.read_text())
    del content["instance_dict"]["omniobject3d-mug_002"]
    meta_path.write_text(json.dumps(content))
    results = Omni6DPoseAdapter().load(tmp_path, "ROPE/000000/000000", "test")
    reasons = sorted(r.reason for r in results if isinstance(r, EntryFault))
    assert reasons == ["invalid_object", "unknown_object"]
    # the ROPE folder itself as the root, with Meta beside it
    rope = tmp_path / "ROPE"
    entries = Omni6DPoseAdapter().entries(rope, "test")
    assert entries[0] == "000000/000000"
    meta_path.unlink()
    with pytest.raises(FileNotFoundError, match="real_obj_meta.json"):
        Omni6DPoseAdapter().entries(tmp_path, "test")
    explicit = tmp_path / "elsewhere.json"
    explicit.write_text(json.dumps(content))
    assert Omni6DPoseAdapter(object_meta=explicit).entries(tmp_path, "test")


def test_converter_takes_the_per_object_labels(omni, tmp_path: Path) -> None:
    root, truths, _, _ = omni
    manifest = convert("omni6dpose", root, tmp_path / "out", size=32, show_progress=False)
    assert manifest["num_written"] == len(truths)
    assert manifest["categories_without_symmetry_label"] == []  # toy_plant has no table row
