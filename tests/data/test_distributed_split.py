"""How the training stream splits shards across ranks x DataLoader workers.

2 ranks x 2 workers: each rank is a DataLoader with 2 worker processes over a GroupStream that is
told its rank (as the datamodule does from the trainer); the ranks run one after the other in
this process. With ``replacement=False`` every group is read exactly once per pass over all
4 readers, pass after pass; with ``replacement=True`` (resampled) readers draw shards
independently, so one stretch of the stream repeats some groups and misses others.
"""

import collections

import pytest
import torch
from torch.utils.data import DataLoader

from lightning_canon.data import schema
from lightning_canon.data.datamodule import SequenceGroupDataModule
from lightning_canon.data.pipeline import GroupStream, pass_shards, single_threaded_opencv
from tests.data.test_pipeline import identity_transform, write_shards

WORLD, WORKERS = 2, 2


def keys_per_epoch(paths, epochs, epoch_batches, **kw):
    """keys[epoch] -> list of group keys read by all ranks and workers in that trainer epoch."""
    single_threaded_opencv()  # in the parent, before the workers fork (as the datamodule does)
    out = [[] for _ in range(epochs)]
    for rank in range(WORLD):
        stream = GroupStream(
            paths,
            identity_transform,
            batch_size=1,
            resampled=True,
            epoch_batches=epoch_batches,
            num_workers=WORKERS,
            rank=rank,
            world_size=WORLD,
            **kw,
        )
        loader = DataLoader(stream, batch_size=None, num_workers=WORKERS, persistent_workers=True)
        for epoch in range(epochs):
            out[epoch].extend(k for batch in loader for k in batch["key"])
    return out


def test_pass_shards_partition_every_pass_and_change_owner():
    shards = [f"s{i:02d}" for i in range(10)]
    owners = []
    for epoch in range(4):
        parts = {
            (r, w): pass_shards(shards, 7, epoch, r, WORLD, w, WORKERS)
            for r in range(WORLD)
            for w in range(WORKERS)
        }
        flat = [s for part in parts.values() for s in part]
        assert sorted(flat) == shards  # disjoint and covering, in every pass
        assert sorted(len(p) for p in parts.values()) == [2, 2, 3, 3]
        owners.append({s: reader for reader, part in parts.items() for s in part})
    assert len({tuple(sorted(o.items())) for o in owners}) > 1  # reshuffled between passes
    # another seed, another order
    assert pass_shards(shards, 8, 0, 0, WORLD, 0, WORKERS) != pass_shards(
        shards, 7, 0, 0, WORLD, 0, WORKERS
    )


@pytest.mark.parametrize("shuffle_buffer", [0, 4, 256])
def test_passes_read_every_group_once_per_epoch_over_2_ranks_x_2_workers(tmp_path, shuffle_buffer):
    # 8 shards x 3 groups = 24 groups; 4 readers x 2 shards x 3 groups = 6 batches of 1 each
    paths = write_shards(tmp_path, shards=8, groups_per_shard=3, V=2, size=32, P=20)
    every = sorted(f"train{s}x{i}_0" for s in range(8) for i in range(3))
    # the shuffle buffer drains at the end of each pass, even one larger than the pass (256)
    epochs = keys_per_epoch(
        paths, epochs=3, epoch_batches=6, replacement=False, shuffle_buffer=shuffle_buffer
    )
    for keys in epochs:
        assert sorted(keys) == every, collections.Counter(keys).most_common(2)
    assert epochs[0] != epochs[1]  # another order (and other owners) in the next pass


def test_passes_with_fewer_shards_than_readers_split_samples(tmp_path):
    # 3 shards < 4 readers: every reader reads the pass's shards, keeps samples j % 4 == p
    paths = write_shards(tmp_path, shards=3, groups_per_shard=4, V=2, size=32, P=20)
    every = sorted(f"train{s}x{i}_0" for s in range(3) for i in range(4))
    epochs = keys_per_epoch(paths, epochs=2, epoch_batches=3, replacement=False)
    for keys in epochs:
        assert sorted(keys) == every


def test_resampled_stream_repeats_and_misses_groups_within_an_epoch(tmp_path):
    # What "epoch" means with replacement: epoch_groups draws, not a pass over the data.
    paths = write_shards(tmp_path, shards=8, groups_per_shard=3, V=2, size=32, P=20)
    (keys,) = keys_per_epoch(paths, epochs=1, epoch_batches=6, replacement=True)
    assert len(keys) == 24
    assert len(set(keys)) < 24  # some shards drawn by two readers (or twice), others by none
    # ranks are seeded apart: the rank given to the stream changes what it draws
    first = [keys_per_epoch_rank(paths, rank) for rank in range(WORLD)]
    assert first[0] != first[1]


def keys_per_epoch_rank(paths, rank):
    stream = GroupStream(
        paths,
        identity_transform,
        batch_size=1,
        resampled=True,
        epoch_batches=6,
        rank=rank,
        world_size=WORLD,
    )
    return [k for batch in stream for k in batch["key"]]


def test_rank_given_to_the_stream_wins_over_the_environment(tmp_path, monkeypatch):
    # A spawned worker does not see torch.distributed: the rank comes from the trainer.
    paths = write_shards(tmp_path, shards=4, groups_per_shard=1, V=2, size=32, P=20)
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "1")
    kw = dict(batch_size=1, resampled=True, epoch_batches=2, replacement=False, world_size=2)
    got = [
        sorted(k for b in GroupStream(paths, identity_transform, rank=r, **kw) for k in b["key"])
        for r in range(2)
    ]
    assert sorted(got[0] + got[1]) == [f"train{s}x0_0" for s in range(4)]
    with pytest.raises(ValueError, match="rank < world_size"):
        GroupStream(paths, identity_transform, batch_size=1, rank=2, world_size=2)
    with pytest.raises(ValueError, match="or neither"):
        GroupStream(paths, identity_transform, batch_size=1, rank=0)


def test_datamodule_passes_the_trainers_rank_and_sampling(tmp_path):
    write_shards(tmp_path, shards=4, groups_per_shard=2, V=4, size=64, P=60)
    dm = SequenceGroupDataModule(
        train_shards=str(tmp_path / "train-*.tar"),
        views_per_group=2,
        groups_per_batch=1,
        crop_size=32,
        num_points=20,
        num_workers=0,
        epoch_groups=8,
        train_sampling="passes",
    )
    dm.trainer = type("T", (), {"global_rank": 1, "world_size": 2})()
    dm.setup("fit")
    stream = dm.train_dataloader().dataset
    assert (stream.rank, stream.world_size, stream.replacement) == (1, 2, False)
    assert len(stream) == 4  # 8 groups / (1 per batch x 2 ranks)
    seqs = [s for batch in dm.train_dataloader() for s in batch[schema.BATCH_SEQUENCE]]
    assert len(seqs) == 4 and len(set(seqs)) == 4  # rank 1's half of a pass: 2 shards x 2
    assert torch.is_tensor(next(iter(dm.train_dataloader()))[schema.BATCH_IMAGE])
    with pytest.raises(ValueError, match="train_sampling must be one of"):
        SequenceGroupDataModule(train_shards="x", train_sampling="shuffled")
