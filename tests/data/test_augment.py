"""Augmentation: reproducible photometric aug, geometric schedule, step shared with workers."""

import colorsys
import math
import multiprocessing as mp
import sys
from pathlib import Path

import kornia
import numpy as np
import pytest
import torch

from lightning_canon.data import schema
from lightning_canon.data.augment import (
    GeometricAugmentation,
    PhotometricAugmentation,
    SharedStep,
    adjust_brightness,
    adjust_contrast,
    adjust_hue,
    adjust_saturation,
    gaussian_blur,
    sample_crop_params,
)
from lightning_canon.data.datamodule import TrainTransform

sys.path.insert(0, str(Path(__file__).parent))  # pytest's importlib mode: reach the shard helpers
from test_pipeline import make_toy_group  # noqa: E402


def test_photometric_is_seeded_per_view_and_leaves_global_rng_alone():
    images = torch.rand(2, 4, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    aug = PhotometricAugmentation()
    state = torch.random.get_rng_state()
    a, b = aug(images, seed=7), aug(images, seed=7)
    assert torch.equal(torch.random.get_rng_state(), state)
    torch.testing.assert_close(a, b)
    assert a.shape == images.shape and float(a.min()) >= 0 and float(a.max()) <= 1
    assert not torch.allclose(aug(images, seed=8), a)
    changed = (a - images).abs().flatten(2).amax(-1) > 1e-4  # (2, 4): views drawn independently
    assert changed.any()


def _images(n=6, size=9, seed=0):
    return torch.rand(n, 3, size, size, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize(
    "ours, theirs, lo, hi",
    [
        (adjust_brightness, kornia.enhance.adjust_brightness_accumulative, 0.6, 1.4),
        (adjust_contrast, kornia.enhance.adjust_contrast_with_mean_subtraction, 0.6, 1.4),
        (adjust_saturation, kornia.enhance.adjust_saturation_with_gray_subtraction, 0.8, 1.2),
    ],
)
def test_colour_steps_match_kornias_torchvision_formulas(ours, theirs, lo, hi):
    x = _images()
    f = torch.linspace(lo, hi, x.shape[0])
    torch.testing.assert_close(ours(x, f), theirs(x, f), atol=1e-6, rtol=0)


def test_jitter_with_kornias_drawn_factors_and_order_gives_kornias_output():
    torch.manual_seed(0)
    x = _images(n=64, size=8)
    jitter = kornia.augmentation.ColorJitter(0.4, 0.4, 0.2, 0.1, p=1.0)
    theirs = jitter(x)
    drawn = jitter._params  # factors per image (hue in turns) and the batch's order
    factors = [drawn[f"{name}_factor"] for name in ("brightness", "contrast", "saturation", "hue")]
    steps = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)
    ours = x
    for i in drawn["order"].tolist():
        ours = steps[i](ours, factors[i])
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=0)


def test_hue_shift_matches_kornia_and_colorsys():
    x = _images(n=5)
    x[0, :, :2, :2] = 0.5  # grey pixels keep their colour
    x[1, 1] = x[1, 0]  # red and green tie for the largest channel
    shift = torch.tensor([-0.1, -0.03, 0.0, 0.04, 0.1])
    ours = adjust_hue(x, shift)
    torch.testing.assert_close(
        ours, kornia.enhance.adjust_hue(x, shift * 2 * math.pi), atol=1e-5, rtol=0
    )
    torch.testing.assert_close(ours[2], x[2], atol=1e-6, rtol=0)
    for i, j, k in [(0, 0, 0), (1, 3, 4), (3, 8, 2), (4, 5, 5)]:
        h, s, v = colorsys.rgb_to_hsv(*x[i, :, j, k].tolist())
        expected = colorsys.hsv_to_rgb((h + float(shift[i])) % 1.0, s, v)
        torch.testing.assert_close(ours[i, :, j, k], torch.tensor(expected), atol=1e-6, rtol=0)


def test_blur_matches_kornia_per_image_sigma_and_reflected_border():
    x = _images(n=4, size=12)
    sigma = torch.tensor([0.1, 0.5, 1.0, 1.5])
    theirs = kornia.filters.gaussian_blur2d(x, (5, 5), sigma[:, None].expand(-1, 2), "reflect")
    torch.testing.assert_close(gaussian_blur(x, sigma, 5), theirs, atol=1e-6, rtol=0)


def test_photometric_draws_each_step_with_its_probability():
    aug = PhotometricAugmentation(jitter_p=0.0, blur_p=0.0, grayscale_p=0.2)
    views = aug(_images(n=2000, size=4, seed=1), seed=3)
    gray = (views.amax(1) - views.amin(1)).flatten(1).amax(1) < 1e-6
    assert 0.17 < float(gray.float().mean()) < 0.23
    aug = PhotometricAugmentation(jitter_p=0.8, blur_p=0.0, grayscale_p=0.0)
    images = _images(n=2000, size=4, seed=2)
    changed = (aug(images, seed=4) - images).abs().flatten(1).amax(1) > 1e-4
    assert 0.77 < float(changed.float().mean()) < 0.83
    aug = PhotometricAugmentation(jitter_p=0.0, blur_p=0.4, grayscale_p=0.0, blur_sigma=(0.5, 1.5))
    changed = (aug(images, seed=5) - images).abs().flatten(1).amax(1) > 1e-4
    assert 0.37 < float(changed.float().mean()) < 0.43
    with pytest.raises(ValueError, match="blur_kernel"):
        PhotometricAugmentation(blur_kernel=4)


def test_geometric_params_ranges():
    rng = np.random.default_rng(0)
    g = GeometricAugmentation()
    pads, angles, scales, occluded = [], [], [], []
    for _ in range(200):
        p = sample_crop_params(rng, list(range(8)), 4, 64, geometric=g)
        pads.append(p.padding), angles.append(p.angle), scales.append(p.recrop[:, 0])
        occluded.append((p.occluders[..., 2] > p.occluders[..., 0]).any(-1))
    pads, angles, scales, occluded = map(np.concatenate, (pads, angles, scales, occluded))
    assert pads.min() >= 0.1 and pads.max() <= 0.25
    assert np.abs(angles).max() <= np.deg2rad(30) and 0.2 < (angles != 0).mean() < 0.4
    assert scales.min() >= 0.9 and 0.6 < (scales < 1).mean() < 0.8
    assert 0.4 < occluded.mean() < 0.6
    off = sample_crop_params(rng, list(range(8)), 4, 64, padding=0.1)
    assert (off.padding == 0.1).all() and (off.angle == 0).all() and off.occluders.shape[1] == 0


def _read_step(step, queue):
    queue.put(step.get())


def test_shared_step_reaches_a_forked_worker():
    step = SharedStep(3)
    step.set(12345)
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_read_step, args=(step, queue))
    proc.start()
    proc.join(10)
    assert queue.get(timeout=5) == 12345


def test_schedule_switches_geometric_augmentation_on():
    group = make_toy_group(V=6)
    step = SharedStep(0)
    transform = TrainTransform(
        4, 64, 0.1, 64, step, start_step=100, geometric=GeometricAugmentation(occlusion_p=1.0)
    )
    before = transform(group, np.random.default_rng(0))
    assert before[schema.BATCH_VALID].all()  # no occluders, crop inside the valid region
    step.set(100)
    after = transform(group, np.random.default_rng(0))
    assert not after[schema.BATCH_VALID].all(dim=(1, 2)).any()  # every view occluded


def test_same_seed_same_crops():
    group = make_toy_group(V=6)
    transform = TrainTransform(4, 32, 0.1, 64, SharedStep(10), start_step=0)
    a = transform(group, np.random.default_rng(5))
    b = transform(group, np.random.default_rng(5))
    for key in (
        schema.BATCH_IMAGE,
        schema.BATCH_K,
        schema.BATCH_R,
        schema.BATCH_POINTS,
        schema.BATCH_VALID,
    ):
        assert torch.equal(a[key], b[key]), key
