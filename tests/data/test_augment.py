"""Augmentation: reproducible photometric aug, geometric schedule, step shared with workers."""

import multiprocessing as mp
import sys
from pathlib import Path

import numpy as np
import torch

from lightning_canon.data import schema
from lightning_canon.data.augment import (
    GeometricAugmentation,
    PhotometricAugmentation,
    SharedStep,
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
