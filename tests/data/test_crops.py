"""Crops keep cameras and pixels consistent: the stored cloud projects into each crop's mask."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lightning_canon.data import schema
from lightning_canon.data.augment import GeometricAugmentation, sample_crop_params
from lightning_canon.data.crops import (
    crop_group,
    deterministic_params,
    mask_box,
    pad_box,
    recrop_box,
    resample_points,
    square_box,
    stratified_view_indices,
    warp_view,
)
from lightning_canon.geometry.cameras import affine_to_cv2, crop_resize_camera, project
from lightning_canon.geometry.rotations import rotation_y

sys.path.insert(0, str(Path(__file__).parent))  # pytest's importlib mode: reach the shard helpers
from test_pipeline import make_toy_group  # noqa: E402


def fraction_in_mask(example, points=None):
    """Per view: fraction of cloud points that project inside the crop's mask."""
    pts = example[schema.BATCH_POINTS] if points is None else points
    K, R, t = example[schema.BATCH_K], example[schema.BATCH_R], example[schema.BATCH_T]
    uv, z = project(pts.expand(K.shape[0], -1, -1), K, R, t)  # (V, P, 2)
    mask = example[schema.BATCH_MASK]
    S = mask.shape[-1]
    ij = uv.floor().long()
    inside = (ij >= 0).all(-1) & (ij < S).all(-1) & (z > 0)
    ij = ij.clamp(0, S - 1)
    hit = mask[torch.arange(mask.shape[0])[:, None], ij[..., 1], ij[..., 0]] > 0.5
    return (inside & hit).float().mean(-1)


def test_stratified_views_one_per_stratum():
    rng = np.random.default_rng(0)
    frames = [50, 0, 10, 40, 20, 30, 60, 70]  # shuffled storage order
    for _ in range(20):
        idx = stratified_view_indices(frames, 4, rng)
        strata = [sorted(range(8), key=lambda v: frames[v])[2 * s : 2 * s + 2] for s in range(4)]
        assert all(v in stratum for v, stratum in zip(idx, strata, strict=True))
    assert list(stratified_view_indices(frames, 4)) == [1, 4, 3, 6]  # lower middle of each
    assert len(stratified_view_indices(frames[:2], 4, rng)) == 4  # repeats when V < K


def test_boxes():
    mask = np.zeros((10, 12), np.uint8)
    mask[2:5, 3:9] = 255
    np.testing.assert_array_equal(mask_box(mask), [3, 2, 9, 5])
    np.testing.assert_array_equal(pad_box([3, 2, 9, 5], 0.5), [0, -1, 12, 8])
    np.testing.assert_allclose(
        recrop_box(np.array([0.0, 0, 10, 10]), np.array([0.9, 1.0, 0.0])), [1, 0, 10, 9]
    )
    assert resample_points(np.zeros((5, 3), np.float32), 8, np.random.default_rng(0)).shape == (
        8,
        3,
    )
    assert resample_points(np.zeros((0, 3), np.float32), 4).shape == (4, 3)


def test_mask_box_threshold_and_empty_mask():
    mask = np.zeros((10, 12), np.uint8)
    mask[2:5, 3:9] = 100  # below the default threshold of a 0..255 mask
    np.testing.assert_array_equal(mask_box(mask), [0, 0, 12, 10])  # nothing above 127: whole image
    np.testing.assert_array_equal(mask_box(mask, threshold=0), [3, 2, 9, 5])
    np.testing.assert_array_equal(mask_box(mask > 0, threshold=0), [3, 2, 9, 5])  # bool masks


def test_square_box_is_the_padded_box_the_crop_camera_squares():
    """The benchmarks' square box and the training crop's padded box give one crop camera."""
    rng = np.random.default_rng(0)
    K = torch.tensor([[90.0, 0, 40], [0, 90.0, 30], [0, 0, 1]], dtype=torch.float64)
    for _ in range(20):
        x0, y0, w, h = rng.uniform(-20, 60), rng.uniform(-20, 60), *rng.uniform(1, 80, 2)
        box, padding = np.array([x0, y0, x0 + w, y0 + h]), rng.uniform(0, 0.4)
        square = square_box(box, padding)
        side = max(w, h) * (1 + 2 * padding)
        np.testing.assert_allclose(square[2:] - square[:2], [side, side], rtol=1e-12)
        np.testing.assert_allclose((square[2:] + square[:2]) / 2, (box[2:] + box[:2]) / 2)
        a = crop_resize_camera(K, torch.from_numpy(square), 32).K
        b = crop_resize_camera(K, torch.from_numpy(pad_box(box, padding)), 32).K
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-9)


def test_warp_view_fill_and_validity():
    rgb = np.full((20, 30, 3), 200, np.uint8)
    mask = np.zeros((20, 30), np.uint8)
    mask[5:15, 10:20] = 255
    valid = np.full((20, 30), 255, np.uint8)
    valid[:, :3] = 0  # e.g. an undistortion border
    K = torch.eye(3, dtype=torch.float64)
    A = crop_resize_camera(K, torch.tensor([-10.0, -10.0, 30.0, 30.0], dtype=torch.float64), 40).A
    out_rgb, out_mask, out_valid = warp_view(
        rgb, mask, valid, affine_to_cv2(A).numpy(), 40, (1, 2, 3)
    )
    assert out_rgb.shape == (40, 40, 3) and out_mask.dtype == np.uint8 and out_valid.dtype == bool
    np.testing.assert_array_equal(out_rgb[0, 0], [1, 2, 3])  # outside the view: the fill colour
    assert not out_valid[:10].any() and not out_valid[:, 10:13].any()  # outside / invalid
    assert out_valid[10:30, 14:40].all()
    np.testing.assert_array_equal(out_mask[15:25, 20:30], 255)


def test_deterministic_crop_is_consistent_and_shaped():
    group = make_toy_group(V=5)
    ex = crop_group(group, deterministic_params(group, "all", 0.1), 64, 128, with_ground_truth=True)
    assert (
        ex[schema.BATCH_IMAGE].shape == (5, 3, 64, 64)
        and ex[schema.BATCH_IMAGE].dtype == torch.float32
    )
    assert ex[schema.BATCH_MASK].shape == (5, 64, 64) and ex[schema.BATCH_VALID].dtype == torch.bool
    assert ex[schema.BATCH_POINTS].shape == (128, 3) and ex[schema.BATCH_R_GT].shape == (5, 3, 3)
    assert float(ex[schema.BATCH_IMAGE].min()) >= 0 and float(ex[schema.BATCH_IMAGE].max()) <= 1
    assert (fraction_in_mask(ex) > 0.97).all()
    assert ex[schema.BATCH_VALID].all()  # the box lies inside the stored valid region
    # A box reaching past the image: out-of-image pixels are grey fill and not valid.
    wide = crop_group(group, deterministic_params(group, "all", 2.0), 64, 128)
    invalid = ~wide[schema.BATCH_VALID]
    assert invalid.any(dim=(1, 2)).all()
    assert (fraction_in_mask(wide) > 0.97).all()
    grey = (wide[schema.BATCH_IMAGE] - 128 / 255).abs().amax(1) < 1e-6  # (V, S, S)
    assert (grey & invalid).any(dim=(1, 2)).all()


@pytest.mark.parametrize("seed", range(4))
def test_geometric_augmentation_keeps_cameras_consistent(seed):
    """Geometric aug forced on, every transform at probability 1: >= 90% of points in the mask."""
    rng = np.random.default_rng(seed)
    aug = GeometricAugmentation(recrop_p=1.0, rotation_p=1.0, occlusion_p=1.0)
    group = make_toy_group(V=8, seed=seed)
    params = sample_crop_params(rng, group.meta.frame_index, 4, 64, geometric=aug)
    assert (np.abs(params.angle) > 0).all() and (params.recrop[:, 0] < 1).all()
    ex = crop_group(group, params, 64, 256, rng=rng)
    assert (fraction_in_mask(ex) >= 0.9).all(), fraction_in_mask(ex)
    # Occluders are removed from `valid`; rotation leaves invalid corners.
    assert (~ex[schema.BATCH_VALID]).float().mean() > 0.05
    R = ex[schema.BATCH_R].double()
    torch.testing.assert_close(
        R @ R.transpose(-1, -2),
        torch.eye(3, dtype=torch.float64).expand(4, 3, 3),
        atol=1e-5,
        rtol=0,
    )


def test_rotation_rolls_ground_truth_with_camera():
    group = make_toy_group(V=4)
    params = deterministic_params(group, "all", 0.2)._replace(angle=np.full(4, 0.3))
    ex = crop_group(group, params, 64, 64, with_ground_truth=True)
    # toy ground truth R_cam_obj == R_cam_seq, so it must stay equal after the roll
    torch.testing.assert_close(ex[schema.BATCH_R_GT], ex[schema.BATCH_R], atol=1e-5, rtol=0)


def test_no_pca_undoes_rotation_on_cameras_and_points():
    R_seq_src = rotation_y(torch.tensor(0.7, dtype=torch.float64)).numpy()
    group = make_toy_group(V=4, pca=R_seq_src)
    params = deterministic_params(group, "all", 0.1)
    a = crop_group(group, params, 64, 300)  # P equal to the stored count: same points, same order
    b = crop_group(group, params, 64, 300, pca_alignment=False)
    torch.testing.assert_close(
        b[schema.BATCH_POINTS].double(),
        a[schema.BATCH_POINTS].double() @ torch.from_numpy(R_seq_src),
        atol=1e-6,
        rtol=0,
    )
    uv_a, _ = project(
        a[schema.BATCH_POINTS].expand(4, -1, -1),
        a[schema.BATCH_K],
        a[schema.BATCH_R],
        a[schema.BATCH_T],
    )
    uv_b, _ = project(
        b[schema.BATCH_POINTS].expand(4, -1, -1),
        b[schema.BATCH_K],
        b[schema.BATCH_R],
        b[schema.BATCH_T],
    )
    torch.testing.assert_close(uv_a, uv_b, atol=1e-3, rtol=0)
    assert not torch.allclose(a[schema.BATCH_R], b[schema.BATCH_R])
