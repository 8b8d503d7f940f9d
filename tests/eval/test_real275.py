"""REAL275 adapter against a fixture in the NOCS release's format, checked with NOCS's own logic.

The two functions ``nocs_process_data`` and ``nocs_compute_RT_degree_cm_symmetry`` below are
taken from hughw19/NOCS_CVPR2019 (MIT licence, (c) 2019 He Wang, Srinath Sridhar, Jingwei Huang,
Julien Valentin, Shuran Song, Leonidas J. Guibas): ``dataset.py`` ``NOCSDataset.process_data``
cut to its instance-order and scale logic (the coordinate-map lines dropped, the config passed
as arguments), and ``utils.py`` ``compute_RT_degree_cm_symmetry`` without its docstring and its
``exit()`` on a malformed last row, with the arccos arguments clipped to [-1, 1] (unclipped they
return NaN where two axes agree to the last bit).
"""

from __future__ import annotations

import importlib.util
import math
import os
import pickle
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from lightning_canon.eval.benchmarks import EntryFault
from lightning_canon.eval.benchmarks.real275 import K_REAL, Real275Adapter
from lightning_canon.eval.metrics import rotation_error_deg, symmetric_rotation_error_deg
from lightning_canon.geometry.rotations import rotation_y


def _load(name: str):
    if name not in sys.modules:  # --import-mode=importlib: load the sibling module by path
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name(f"{name}.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


fx = _load("fixtures_real275")
SYNSET_NAMES = ["BG", "bottle", "bowl", "camera", "can", "laptop", "mug"]  # detect_eval.py


# ---------------------------------------------------------------- vendored from NOCS (see top)
def nocs_process_data(mask_im, inst_dict, meta_path, obj_model_dir, subset):
    cdata = mask_im
    cdata = np.array(cdata, dtype=np.int32)

    # instance ids
    instance_ids = list(np.unique(cdata))
    instance_ids = sorted(instance_ids)
    # remove background
    assert instance_ids[-1] == 255
    del instance_ids[-1]

    cdata[cdata == 255] = -1
    assert np.unique(cdata).shape[0] < 20

    num_instance = len(instance_ids)
    class_ids = np.zeros([num_instance], dtype=np.int_)
    scales = np.zeros([num_instance, 3], dtype=np.float32)

    with open(meta_path) as f:
        lines = f.readlines()

    scale_factor = np.zeros((len(lines), 3), dtype=np.float32)
    for i, line in enumerate(lines):
        words = line[:-1].split(" ")
        if len(words) == 3:
            ## real scanned objs
            bbox_file = os.path.join(obj_model_dir, "real_" + subset, words[2] + ".txt")
            scale_factor[i, :] = np.loadtxt(bbox_file)
            scale_factor[i, :] /= np.linalg.norm(scale_factor[i, :])

    i = 0

    # delete ids of background objects and non-existing objects
    inst_id_to_be_deleted = []
    for inst_id in inst_dict.keys():
        if inst_dict[inst_id] == 0 or (inst_id not in instance_ids):
            inst_id_to_be_deleted.append(inst_id)
    for delete_id in inst_id_to_be_deleted:
        del inst_dict[delete_id]

    for inst_id in instance_ids:  # instance mask is one-indexed
        if inst_id not in inst_dict:
            continue
        # class ids is also one-indexed
        class_ids[i] = inst_dict[inst_id]
        scales[i, :] = scale_factor[inst_id - 1, :]
        i += 1

    class_ids = class_ids[:i]
    scales = scales[:i]
    return class_ids, scales


def nocs_compute_RT_degree_cm_symmetry(RT_1, RT_2, class_id, handle_visibility, synset_names):
    R1 = RT_1[:3, :3] / np.cbrt(np.linalg.det(RT_1[:3, :3]))
    T1 = RT_1[:3, 3]

    R2 = RT_2[:3, :3] / np.cbrt(np.linalg.det(RT_2[:3, :3]))
    T2 = RT_2[:3, 3]

    if synset_names[class_id] in ["bottle", "can", "bowl"]:  ## symmetric about the y-axis
        y = np.array([0, 1, 0])
        y1 = R1 @ y
        y2 = R2 @ y
        theta = np.arccos(np.clip(y1.dot(y2) / (np.linalg.norm(y1) * np.linalg.norm(y2)), -1, 1))
    elif synset_names[class_id] == "mug" and handle_visibility == 0:  ## symmetric about y
        y = np.array([0, 1, 0])
        y1 = R1 @ y
        y2 = R2 @ y
        theta = np.arccos(np.clip(y1.dot(y2) / (np.linalg.norm(y1) * np.linalg.norm(y2)), -1, 1))
    elif synset_names[class_id] in ["phone", "eggbox", "glue"]:
        y_180_RT = np.diag([-1.0, 1.0, -1.0])
        R = R1 @ R2.transpose()
        R_rot = R1 @ y_180_RT @ R2.transpose()
        theta = min(
            np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)),
            np.arccos(np.clip((np.trace(R_rot) - 1) / 2, -1, 1)),
        )
    else:
        R = R1 @ R2.transpose()
        theta = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))

    theta *= 180 / np.pi
    shift = np.linalg.norm(T1 - T2) * 100
    result = np.array([theta, shift])

    return result


# ----------------------------------------------------------------------------- the fixture


@pytest.fixture(scope="module")
def real275(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("real275")
    truths = fx.write_real275(root)
    adapter = Real275Adapter()
    entry = "gts/real_test/results_real_test_scene_1_0000.pkl"
    records = adapter.load(root, entry, "test")
    assert all(not isinstance(r, EntryFault) for r in records)
    return root, truths, {r.key: r for r in records}


def _gt(root: Path) -> dict:
    with open(root / "gts" / "real_test" / "results_real_test_scene_1_0000.pkl", "rb") as f:
        return pickle.load(f)


def test_pickle_has_only_the_public_keys_and_records_follow_nocs_order(real275) -> None:
    root, truths, records = real275
    gt = _gt(root)
    assert set(gt) == {"image_path", "gt_RTs", "handle_visibility"}
    assert list(records) == list(truths)
    assert [r.extra["instance_id"] for r in records.values()] == [1, 4, 5, 6]
    assert [r.category for r in records.values()] == ["bottle", "laptop", "mug", "can"]
    assert Real275Adapter().entries(root, "test") == [
        "gts/real_test/results_real_test_scene_1_0000.pkl",
        "gts/real_test/results_real_test_scene_1_0001.pkl",
    ]


def test_class_ids_and_scales_agree_with_nocs_process_data(real275) -> None:
    root, _, records = real275
    prefix = root / "real" / "test" / "scene_1" / "0000"
    inst_dict = {}
    for line in open(f"{prefix}_meta.txt"):  # dataset.py load_real_scenes
        words = line.split(" ")
        inst_dict[int(words[0])] = int(words[1])
    mask_im = cv2.imread(f"{prefix}_mask.png")[:, :, 2]  # dataset.py load_mask
    class_ids, scales = nocs_process_data(
        mask_im, inst_dict, f"{prefix}_meta.txt", str(root / "obj_models"), "test"
    )
    assert len(class_ids) == len(records) == len(_gt(root)["gt_RTs"])
    for k, rec in enumerate(records.values()):
        assert rec.category == SYNSET_NAMES[class_ids[k]]
        # the stored corners are s * (+-scales / 2): extents = 2 max |corner| / s
        extents = 2 * np.abs(rec.points).max(axis=0) / rec.extra["nocs_scale"]
        assert np.allclose(extents, scales[k], atol=1e-6)
        assert np.array_equal(rec.mask > 0, mask_im == rec.extra["instance_id"])


def test_rotation_agrees_with_nocs_decomposition_to_1e3_deg(real275) -> None:
    root, truths, records = real275
    gt_RTs = _gt(root)["gt_RTs"]
    for k, (key, rec) in enumerate(records.items()):
        RT = gt_RTs[k]
        R_nocs = RT[:3, :3] / np.cbrt(np.linalg.det(RT[:3, :3]))  # utils.py, every RT metric
        err = rotation_error_deg(torch.from_numpy(R_nocs), torch.from_numpy(rec.R_gt))
        assert float(err) < 1e-3
        assert np.allclose(rec.t_gt, RT[:3, 3])
        assert rec.extra["nocs_scale"] == pytest.approx(truths[key].extra["scale"])
        # our record, put back together as an sRT, is NOCS's ground truth (0 deg, 0 cm)
        RT_ours = np.eye(4)
        RT_ours[:3, :3], RT_ours[:3, 3] = rec.extra["nocs_scale"] * rec.R_gt, rec.t_gt
        theta, shift = nocs_compute_RT_degree_cm_symmetry(RT, RT_ours, 5, 1, SYNSET_NAMES)
        assert theta < 1e-3 and shift < 1e-6


def test_intrinsics_are_the_nocs_real_camera() -> None:
    K_nocs = np.array([[591.0125, 0, 322.525], [0, 590.16775, 244.11084], [0, 0, 1]])
    assert np.array_equal(K_REAL, K_nocs + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]))


def test_symmetry_follows_nocs_and_symmetric_views_score_zero(real275) -> None:
    root, truths, records = real275
    gt = _gt(root)
    rng = np.random.default_rng(0)
    for k, (key, rec) in enumerate(records.items()):
        assert rec.symmetry == truths[key].extra["symmetry"]
        class_id = SYNSET_NAMES.index(rec.category)
        hv = gt["handle_visibility"][k]
        R_gt = torch.from_numpy(rec.R_gt)
        for angle in (0.3, 1.7, math.pi, 4.4):  # the object turned about its up axis (+y)
            R_turned = R_gt @ rotation_y(torch.tensor(angle, dtype=torch.float64))
            ours = float(symmetric_rotation_error_deg(R_gt, R_turned, rec.symmetry))
            RT_pred = np.eye(4)
            RT_pred[:3, :3], RT_pred[:3, 3] = 0.2 * R_turned.numpy(), rec.t_gt
            nocs = nocs_compute_RT_degree_cm_symmetry(
                gt["gt_RTs"][k], RT_pred, class_id, hv, SYNSET_NAMES
            )[0]
            assert ours == pytest.approx(nocs, abs=1e-3)
            if rec.symmetry == 0:
                assert ours < 1e-6  # identical-looking views: no error
            else:
                assert ours == pytest.approx(math.degrees(min(angle, 2 * math.pi - angle)))
        for _ in range(5):  # arbitrary predictions: our symmetric error is NOCS's
            q = rng.normal(size=4)
            R_pred = torch.from_numpy(_quat_to_matrix(q / np.linalg.norm(q)))
            RT_pred = np.eye(4)
            RT_pred[:3, :3], RT_pred[:3, 3] = 0.2 * R_pred.numpy(), rec.t_gt
            nocs = nocs_compute_RT_degree_cm_symmetry(
                gt["gt_RTs"][k], RT_pred, class_id, hv, SYNSET_NAMES
            )[0]
            ours = float(symmetric_rotation_error_deg(R_gt, R_pred, rec.symmetry))
            assert ours == pytest.approx(nocs, abs=1e-3)


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q).as_matrix()


def test_missing_handle_visibility_means_visible(tmp_path: Path) -> None:
    truths = fx.write_real275(tmp_path)
    path = tmp_path / "gts" / "real_test" / "results_real_test_scene_1_0000.pkl"
    gt = pickle.loads(path.read_bytes())
    del gt["handle_visibility"]
    path.write_bytes(pickle.dumps(gt))
    records = Real275Adapter().load(tmp_path, str(path.relative_to(tmp_path)), "test")
    by_cat = {r.category: r for r in records}
    assert by_cat["mug"].symmetry == 1 and by_cat["bottle"].symmetry == 0
    assert len(records) == len(truths)


def test_broken_entries_are_faults(tmp_path: Path) -> None:
    fx.write_real275(tmp_path)
    adapter = Real275Adapter()
    gts = tmp_path / "gts" / "real_test"
    gt = pickle.loads((gts / "results_real_test_scene_1_0000.pkl").read_bytes())
    cases = {
        "instance_mismatch": dict(gt, gt_RTs=gt["gt_RTs"][:3], handle_visibility=[1, 1, 0]),
        "unreadable_annotation": {"image_path": gt["image_path"]},
    }
    for reason, content in cases.items():
        (gts / "results_real_test_scene_1_0000.pkl").write_bytes(pickle.dumps(content))
        with pytest.raises(EntryFault) as err:
            adapter.load(tmp_path, "gts/real_test/results_real_test_scene_1_0000.pkl", "test")
        assert err.value.reason == reason
    (gts / "results_real_test_scene_1_0000.pkl").write_bytes(pickle.dumps(gt))
    (tmp_path / "real" / "test" / "scene_1" / "0000_meta.txt").unlink()
    with pytest.raises(EntryFault, match="missing_meta"):
        adapter.load(tmp_path, "gts/real_test/results_real_test_scene_1_0000.pkl", "test")


def test_missing_model_extents_leave_the_record_without_points(tmp_path: Path) -> None:
    fx.write_real275(tmp_path)
    (tmp_path / "obj_models" / "real_test" / "laptop_air_xin_norm.txt").unlink()
    (tmp_path / "obj_models" / "real_test" / "can_arizona_tea_norm.txt").write_text("0.1 0.2\n")
    records = Real275Adapter().load(
        tmp_path, "gts/real_test/results_real_test_scene_1_0000.pkl", "test"
    )
    points = {r.category: r.points for r in records}
    assert points["laptop"] is None and points["can"] is None
    assert points["bottle"].shape == (8, 3)
