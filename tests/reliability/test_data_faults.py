"""Bad training data: corrupt members are skipped and counted, odd but valid groups train, and
the count reaches the logs as ``data/skipped``."""

from __future__ import annotations

import io
import math
import os
import warnings

import numpy as np
import pytest
import torch
from lightning.pytorch import Callback, Trainer
from PIL import Image
from test_pipeline import write_shards

from lightning_canon.data import schema
from lightning_canon.data.augment import SharedStep
from lightning_canon.data.datamodule import SequenceGroupDataModule, TrainTransform
from lightning_canon.data.pipeline import CorruptSampleWarning, GroupStream, SkipCounter
from lightning_canon.training.reliability import DataHealthMonitor, NonFiniteGuard

V, SIZE, P = 3, 48, 60
CORRUPT = "train0x1_0"  # every JPEG broken
EMPTY_MASK = "train0x2_0"  # every mask empty
DEGENERATE = "train0x3_0"  # all cloud points identical
NAN_CAMERA = "train1x0_0"  # a NaN in the intrinsics


def _png(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _tamper(sample: dict, shard: int, index: int) -> None:
    key = sample["__key__"]
    for v in range(V):
        if key == CORRUPT:
            sample[schema.RGB.format(view=v)] = b"\xff\xd8\xff\xe0 truncated jpeg"
        if key == EMPTY_MASK:
            sample[schema.MASK.format(view=v)] = _png(np.zeros((SIZE, SIZE), np.uint8))
    if key == DEGENERATE:
        sample[schema.POINTS] = _npy(np.full((P, 3), 0.25, np.float32))
    if key == NAN_CAMERA:
        K = np.load(io.BytesIO(sample[schema.INTRINSICS]))
        K[0, 0, 0] = np.nan
        sample[schema.INTRINSICS] = _npy(K)


@pytest.fixture(scope="module")
def bad_shards(tmp_path_factory):
    """train-000000: 4 groups (3 faulty), train-000001: 4 groups (1 NaN camera), train-000002:
    truncated after its first groups."""
    d = tmp_path_factory.mktemp("bad_shards")
    paths = write_shards(
        d, "train", shards=3, groups_per_shard=4, edit=_tamper, V=V, size=SIZE, P=P
    )
    size = os.path.getsize(paths[2])
    with open(paths[2], "r+b") as f:
        f.truncate(int(size * 0.6))
    return d, paths


def _transform() -> TrainTransform:
    return TrainTransform(V, 32, 0.1, 50, SharedStep(0), start_step=10**9)


def test_each_fault_is_skipped_or_survives_and_the_count_is_exact(bad_shards):
    _, paths = bad_shards
    counter = SkipCounter()
    stream = GroupStream(paths[:2], _transform(), batch_size=1, skip_counter=counter)
    with pytest.warns(CorruptSampleWarning) as record:
        batches = list(stream)
    keys = [b[schema.BATCH_SEQUENCE][0] for b in batches]
    skipped = " ".join(str(w.message) for w in record)
    assert CORRUPT in skipped and NAN_CAMERA in skipped
    assert counter.value == 2 and len(batches) == 6
    for batch in batches:  # every example that survives is finite and well formed
        for key in (schema.BATCH_IMAGE, schema.BATCH_K, schema.BATCH_R, schema.BATCH_POINTS):
            assert torch.isfinite(batch[key]).all(), key
    assert {EMPTY_MASK.split("_")[0], DEGENERATE.split("_")[0]} <= set(keys)


def test_empty_mask_crop_uses_the_whole_view(bad_shards):
    _, paths = bad_shards
    stream = GroupStream(paths[:1], _transform(), batch_size=1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CorruptSampleWarning)
        empty = [b for b in stream if b[schema.BATCH_SEQUENCE][0] == EMPTY_MASK.split("_")[0]]
    assert len(empty) == 1
    batch = empty[0]
    assert batch[schema.BATCH_MASK].sum() == 0 and batch[schema.BATCH_VALID].any()
    # the crop is the whole view padded by 10 %: x' = (x + 0.1 * SIZE) * 32 / (1.2 * SIZE)
    K = batch[schema.BATCH_K][0, 0]
    cx = SIZE / 2 + 3  # the toy group's principal point
    assert float(K[0, 2]) == pytest.approx((cx + 0.1 * SIZE) * 32 / (1.2 * SIZE), abs=1e-4)


class _Losses(Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []
        self.skipped: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses.append(float(outputs["loss"]))
        self.skipped.append(float(trainer.callback_metrics.get("data/skipped", math.nan)))


def test_training_goes_on_and_logs_the_skips(bad_shards):
    from training_helpers import tiny_net

    from lightning_canon.training import CanonModule

    d, _ = bad_shards
    dm = SequenceGroupDataModule(
        train_shards=str(d / "train-*.tar"),
        views_per_group=2,
        groups_per_batch=2,
        crop_size=32,
        num_points=50,
        num_workers=0,
        shuffle_buffer=4,
        epoch_groups=12,
        photometric_aug=False,
        seed=1,
    )
    torch.manual_seed(0)
    model = CanonModule(tiny_net(56), n_per_edge=4)
    losses = _Losses()
    trainer = Trainer(
        accelerator="cpu",
        max_steps=6,
        callbacks=[NonFiniteGuard(), DataHealthMonitor(every_n_steps=1), losses],
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        gradient_clip_val=1.0,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer.fit(model, datamodule=dm)
    assert trainer.global_step == 6
    assert all(math.isfinite(x) for x in losses.losses)
    assert dm.skipped >= 1 and losses.skipped[-1] == dm.skipped
    assert losses.skipped == sorted(losses.skipped)  # a running count
