"""A tiny REAL275 download in the NOCS release's own format, from known geometry.

Written from the owner's code, hughw19/NOCS_CVPR2019:

- ``detect_eval.py``: ground truth per image in ``data/gts/real_test/
  results_real_test_<scene>_<iiii>.pkl``, of which NOCS reads ``gt_RTs`` and, where present,
  ``handle_visibility`` (``np.ones_like(gt_class_ids)`` otherwise); the REAL intrinsics
  ``[[591.0125, 0, 322.525], [0, 590.16775, 244.11084], [0, 0, 1]]``.
- ``dataset.py`` (``load_real_scenes``, ``process_data``, ``load_mask``): ``<iiii>_meta.txt``
  lines ``"<inst id> <class id> <model name>"``; the mask read as ``cv2.imread(path)[:, :, 2]``
  with 255 as background; instances = sorted mask ids present in the meta with class != 0, in
  that order; scales from ``obj_models/real_test/<model>.txt`` (``np.loadtxt``) divided by their
  norm, taken by the meta line ``inst_id - 1``.
- ``utils.py`` (``align``): ``RT[:3, :3] = diag(scales) / 1000 @ rotation.T``, ``RT[:3, 3] = t /
  1000`` brought to the computer-vision camera by ``diag(-1, -1, 1)``, i.e. ``RT[:3, :3] = s R``
  mapping centred NOCS coordinates to the OpenCV camera in metres.

The pickle here holds exactly the keys of the public ``gts`` release (``image_path``,
``gt_RTs``, ``handle_visibility``); class ids, instance order and sizes live only in the image's
files, as in the release. Model names are those of the NOCS ``obj_models/real_test`` set; their
extents here are made up. One pickle points at a missing image.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

K_NOCS = np.array([[591.0125, 0, 322.525], [0, 590.16775, 244.11084], [0, 0, 1.0]])  # OpenCV
K_CONTINUOUS = K_NOCS + np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
W, H = 640, 480


@dataclass
class Truth:
    """Known geometry of one fixture object (fields as ``fixtures_benchmarks.Truth``)."""

    points: np.ndarray
    uv: np.ndarray
    R: np.ndarray
    K: np.ndarray
    box: np.ndarray | None = None
    extra: dict | None = None


# (instance id, class id, model, object rotation seed, translation, NOCS scale s, in mask,
#  handle_visibility): instance 2 is listed but fully occluded (absent from the mask), instance 3
#  is class 0 (background) yet drawn, so the gt order is 1, 4, 5, 6.
OBJECTS = (
    (1, 1, "bottle_red_stanford_norm", 11, (-0.18, -0.05, 0.80), 0.22, True, 1),
    (2, 6, "mug_brown_starbucks_norm", 12, (0.00, 0.00, 0.90), 0.15, False, 1),
    (3, 0, "table_scene_1", 13, (0.00, 0.14, 0.95), 0.10, True, 1),
    (4, 5, "laptop_air_xin_norm", 14, (0.17, -0.06, 0.85), 0.30, True, 1),
    (5, 6, "mug_daniel_norm", 15, (-0.15, 0.12, 0.70), 0.14, True, 0),
    (6, 4, "can_arizona_tea_norm", 16, (0.16, 0.12, 0.75), 0.13, True, 1),
)
EXTENTS = {
    "bottle_red_stanford_norm": (0.0868, 0.2200, 0.0868),
    "mug_brown_starbucks_norm": (0.1290, 0.0870, 0.0950),
    "table_scene_1": (1.0, 0.1, 1.0),
    "laptop_air_xin_norm": (0.3200, 0.2300, 0.2600),
    "mug_daniel_norm": (0.1180, 0.0930, 0.0850),
    "can_arizona_tea_norm": (0.0680, 0.1460, 0.0680),
}
CATEGORY = {1: "bottle", 4: "can", 5: "laptop", 6: "mug"}


def nocs_box(extents: np.ndarray) -> np.ndarray:
    """The 8 corners ``+-extents / 2`` (NOCS ``get_3d_bbox``, as rows)."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    return signs * np.asarray(extents, np.float64) / 2


def make_RT(R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    """NOCS's ``sRT``: ``RT[:3, :3] = s R``, ``RT[:3, 3] = t`` (``align`` returns float64)."""
    RT = np.eye(4)
    RT[:3, :3], RT[:3, 3] = s * R, t
    return RT


def write_real275(root: Path, seed: int = 3) -> dict[str, Truth]:
    """``gts/real_test`` pickles, ``real/test/scene_1/0000_{color,mask,meta}``,
    ``obj_models/real_test/*.txt``; ``results_real_test_scene_1_0001.pkl`` has no image."""
    rng = np.random.default_rng(seed)
    scene = root / "real" / "test" / "scene_1"
    gts = root / "gts" / "real_test"
    models = root / "obj_models" / "real_test"
    for d in (scene, gts, models):
        d.mkdir(parents=True, exist_ok=True)
    inst = np.full((H, W), 255, np.uint8)
    meta_lines, RTs, handle, truths = [], [], [], {}
    for inst_id, class_id, model, rseed, t, s, drawn, hv in OBJECTS:
        meta_lines.append(f"{inst_id} {class_id} {model}")
        ext = np.asarray(EXTENTS[model], np.float64)
        np.savetxt(models / f"{model}.txt", ext[None])
        if not drawn:
            continue
        R = Rotation.random(random_state=rseed).as_matrix()
        ext_unit = ext / np.linalg.norm(ext)
        corners = nocs_box(ext_unit) * s  # metric object frame
        x = corners @ R.T + np.asarray(t)
        uv_idx = (x @ K_NOCS.T)[:, :2] / (x @ K_NOCS.T)[:, 2:]
        hull = cv2.convexHull(np.round(uv_idx).astype(np.int32))
        cv2.fillConvexPoly(inst, hull, int(inst_id))
        if class_id == 0:
            continue
        k = len(RTs)
        RTs.append(make_RT(R, np.asarray(t), s))
        handle.append(hv)
        ys, xs = np.nonzero(inst == inst_id)
        truths[f"results_real_test_scene_1_0000_{k:02d}"] = Truth(
            points=corners,
            uv=uv_idx + 0.5,
            R=R,
            K=K_CONTINUOUS,
            box=np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64),
            extra={
                "scale": s,
                "category": CATEGORY[class_id],
                "instance_id": inst_id,
                "symmetry": 0 if class_id in (1, 2, 4) or (class_id == 6 and hv == 0) else 1,
                "RT": RTs[-1],
            },
        )
    for key, truth in truths.items():  # no object may hide another: the mask box is the hull's
        ys, xs = np.nonzero(inst == truth.extra["instance_id"])
        box = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)
        assert np.array_equal(box, truth.box), key
    (scene / "0000_meta.txt").write_text("\n".join(meta_lines) + "\n")
    cv2.imwrite(str(scene / "0000_mask.png"), np.repeat(inst[..., None], 3, axis=2))
    cv2.imwrite(str(scene / "0000_color.png"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    gt = {
        "image_path": "data/real/test/scene_1/0000",
        "gt_RTs": np.stack(RTs),
        "handle_visibility": np.array(handle),
    }
    with open(gts / "results_real_test_scene_1_0000.pkl", "wb") as f:
        pickle.dump(gt, f)
    with open(gts / "results_real_test_scene_1_0001.pkl", "wb") as f:
        pickle.dump(dict(gt, image_path="data/real/test/scene_1/0001"), f)
    return truths
