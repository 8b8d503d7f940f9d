"""Shard reading: round trip, splitting, skipping corrupt members, safety, ground truth dropped.

Also home of the tiny geometrically consistent shard writer the other data tests import.
"""

import json
import os
import warnings

import cv2
import numpy as np
import pytest
import torch
import webdataset as wds

from lightning_canon.data import schema
from lightning_canon.data.pipeline import (
    CorruptSampleWarning,
    GroupStream,
    SkipCounter,
    collate_examples,
    expand_shards,
    pack_tensors,
    partition_shards,
)


def look_at(eye: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV world-to-camera (R, t) of a camera at ``eye`` looking at ``target``, y down."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, -1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ eye


def make_toy_group(
    key="seq0_0", V=6, size=96, P=300, seed=0, category="mug", with_gt=True, pca=None
):
    """A random cloud seen by V orbiting cameras; mask = dilated projected points (consistent)."""
    rng = np.random.default_rng(seed)
    pts = (rng.random((P, 3)) - 0.5) * np.array([0.5, 0.35, 0.3])
    K = np.array([[110.0, 0, size / 2 + 3], [0, 110.0, size / 2 - 2], [0, 0, 1]])
    Rs, ts, rgbs, masks, valids = [], [], [], [], []
    for v in range(V):
        a = 2 * np.pi * v / V + rng.uniform(-0.2, 0.2)
        eye = 2.0 * np.array([np.sin(a), -0.4 + 0.2 * rng.random(), np.cos(a)])
        R, t = look_at(eye, rng.normal(scale=0.03, size=3))
        x = pts @ R.T + t
        uv = x[:, :2] / x[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        mask = np.zeros((size, size), np.uint8)
        ij = np.floor(uv).astype(int)
        inside = (ij >= 0).all(1) & (ij < size).all(1)
        mask[ij[inside, 1], ij[inside, 0]] = 255
        mask = cv2.dilate(mask, np.ones((7, 7), np.uint8))
        rgb = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
        rgb[mask > 0] = (200, 60 + 20 * v, 40)
        valid = np.full((size, size), 255, np.uint8)
        valid[:, : 2 + v % 3] = 0  # a stored padding strip
        Rs.append(R), ts.append(t), rgbs.append(rgb), masks.append(mask), valids.append(valid)
    R_seq_src = np.eye(3) if pca is None else pca
    meta = schema.SequenceMeta(
        sequence_id=key.split("_")[0],
        category=category,
        num_views=V,
        image_size=(size, size),
        frame_index=[10 * v for v in range(V)],
        num_frames=10 * V,
        R_seq_src=np.asarray(R_seq_src).tolist(),
    )
    gt = (
        schema.GroundTruth(
            R_cam_obj=np.stack(Rs).tolist(), R_seq_obj=np.eye(3).tolist(), symmetry=1
        )
        if with_gt
        else None
    )
    return schema.SequenceGroup(
        key=key,
        meta=meta,
        rgb=np.stack(rgbs),
        mask=np.stack(masks),
        valid=np.stack(valids),
        K=np.tile(K, (V, 1, 1)).astype(np.float32),
        R_cam_seq=np.stack(Rs).astype(np.float32),
        t_cam_seq=np.stack(ts).astype(np.float32),
        points=pts.astype(np.float32),
        ground_truth=gt,
    )


def write_shards(directory, split="train", shards=2, groups_per_shard=3, edit=None, **kw):
    """Write ``shards`` tars of toy groups; ``edit(sample, shard, index)`` may tamper a sample."""
    os.makedirs(directory, exist_ok=True)
    paths = []
    for s in range(shards):
        path = os.path.join(str(directory), f"{split}-{s:06d}.tar")
        with wds.TarWriter(path) as sink:
            for i in range(groups_per_shard):
                group = make_toy_group(key=f"{split}{s}x{i}_0", seed=100 * s + i, **kw)
                sample = schema.encode_sample(group)
                if edit is not None:
                    edit(sample, s, i)
                sink.write(sample)
        paths.append(path)
    return paths


def identity_transform(group, rng):
    return {
        "sequence_id": group.meta.sequence_id,
        "key": group.key,
        "rgb": torch.from_numpy(group.rgb),
    }


def read_keys(stream):
    return [k for batch in stream for k in batch["key"]]


def test_writer_reader_round_trip(tmp_path):
    paths = write_shards(tmp_path)
    out = {}
    stream = GroupStream(paths, lambda g, rng: {"key": g.key, "group": g}, batch_size=1)
    for batch in stream:
        out[batch["key"][0]] = batch["group"][0]
    assert sorted(out) == sorted(f"train{s}x{i}_0" for s in range(2) for i in range(3))
    ref = make_toy_group(key="train1x2_0", seed=102)
    got = out["train1x2_0"]
    assert got.ground_truth is None  # training mode
    np.testing.assert_array_equal(got.mask, ref.mask)
    np.testing.assert_array_equal(got.K, ref.K)
    np.testing.assert_array_equal(got.points, ref.points)
    assert got.meta == ref.meta


def test_expand_shards_patterns_and_errors(tmp_path):
    paths = write_shards(tmp_path, shards=3, groups_per_shard=1)
    assert expand_shards(str(tmp_path / "train-{000000..000002}.tar")) == paths
    assert expand_shards(str(tmp_path / "train-*.tar")) == paths
    assert expand_shards(f"{paths[2]},{paths[0]}") == [paths[0], paths[2]]
    with pytest.raises(FileNotFoundError, match="empty shard pattern"):
        expand_shards("")
    missing = str(tmp_path / "nothing-{000000..000003}.tar")
    with pytest.raises(FileNotFoundError, match="nothing-"):
        expand_shards(missing)


def test_partitions_are_disjoint_and_cover():
    shards = [f"s{i}" for i in range(11)]
    for world in (1, 2, 3):
        for workers in (1, 2, 4):
            parts = [
                partition_shards(shards, r, world, w, workers)
                for r in range(world)
                for w in range(workers)
            ]
            flat = [s for p in parts for s in p]
            assert sorted(flat) == sorted(shards) and len(flat) == len(set(flat))


@pytest.mark.parametrize("shards,max_groups", [(4, None), (1, None), (4, 5)])
def test_eval_reading_disjoint_across_simulated_ranks_and_workers(
    tmp_path, monkeypatch, shards, max_groups
):
    """Shard-level split (enough shards), sample-level split (too few) and a group limit."""
    paths = write_shards(tmp_path, shards=shards, groups_per_shard=3, V=2, size=32, P=20)
    seen = []
    for rank in range(2):
        for worker in range(2):
            monkeypatch.setenv("RANK", str(rank))
            monkeypatch.setenv("WORLD_SIZE", "2")
            monkeypatch.setenv("WORKER", str(worker))
            monkeypatch.setenv("NUM_WORKERS", "2")
            seen.append(
                read_keys(
                    GroupStream(paths, identity_transform, batch_size=2, max_groups=max_groups)
                )
            )
    flat = [k for part in seen for k in part]
    assert len(flat) == len(set(flat))
    expected = 3 * shards if max_groups is None else max_groups
    assert len(flat) == expected
    if max_groups is not None:  # the first groups in shard order
        assert set(flat) == {f"train{i // 3}x{i % 3}_0" for i in range(max_groups)}


def test_training_stream_is_infinite_and_epoch_sized(tmp_path):
    paths = write_shards(tmp_path, shards=1, groups_per_shard=2, V=2, size=32, P=20)
    stream = GroupStream(
        paths, identity_transform, batch_size=3, resampled=True, epoch_batches=4, shuffle_buffer=4
    )
    assert len(stream) == 4
    for _ in range(2):  # two epochs
        batches = list(stream)
        assert len(batches) == 4 and all(len(b["key"]) == 3 for b in batches)


def test_ground_truth_never_decoded_in_training(tmp_path):
    def garbage_gt(sample, s, i):
        sample[schema.GROUND_TRUTH] = b"\x00 this is not json {{{"

    paths = write_shards(tmp_path, shards=1, edit=garbage_gt)
    seen = []

    def transform(group, rng):
        assert group.ground_truth is None
        seen.append(group.key)
        return {"key": group.key}

    with warnings.catch_warnings():
        warnings.simplefilter("error", CorruptSampleWarning)  # no sample may be skipped
        batches = list(GroupStream(paths, transform, batch_size=2))
    assert len(seen) == 3 and len(batches) == 2
    # The same shard read with ground truth fails on the garbage (counted), proving it is there.
    counter = SkipCounter()
    with pytest.warns(CorruptSampleWarning):
        list(
            GroupStream(
                paths, transform, batch_size=2, with_ground_truth=True, skip_counter=counter
            )
        )
    assert counter.value == 3


def test_corrupt_jpeg_is_skipped_and_counted(tmp_path):
    def corrupt(sample, s, i):
        if (s, i) == (0, 1):
            sample[schema.RGB.format(view=0)] = b"\xff\xd8 not a jpeg"

    paths = write_shards(tmp_path, edit=corrupt, V=2, size=32, P=20)
    counter = SkipCounter()
    with pytest.warns(CorruptSampleWarning, match="train0x1_0"):
        keys = read_keys(GroupStream(paths, identity_transform, batch_size=2, skip_counter=counter))
    assert counter.value == 1
    assert len(keys) == 5 and "train0x1_0" not in keys


def test_truncated_tar_is_skipped_and_counted(tmp_path):
    paths = write_shards(tmp_path, groups_per_shard=4, V=2, size=32, P=20)
    size = os.path.getsize(paths[0])
    with open(paths[0], "r+b") as f:
        f.truncate(int(size * 0.6))
    counter = SkipCounter()
    with pytest.warns(CorruptSampleWarning):
        keys = read_keys(GroupStream(paths, identity_transform, batch_size=2, skip_counter=counter))
    assert counter.value >= 1
    assert {f"train1x{i}_0" for i in range(4)} <= set(keys)  # the intact shard is read in full
    assert 0 < sum(k.startswith("train0") for k in keys) < 4


def test_pickle_member_refused(tmp_path):
    def add_pickle(sample, s, i):
        if i == 1:
            sample["extra.pkl"] = b"\x80\x04K\x01."

    paths = write_shards(tmp_path, shards=1, edit=add_pickle, V=2, size=32, P=20)
    with pytest.raises(schema.UnsafeShardError, match="pickle"):
        list(GroupStream(paths, identity_transform, batch_size=1))


def test_collate_examples():
    ex = [{"a": torch.zeros(2, 3), "s": f"x{i}", "n": i} for i in range(3)]
    batch = collate_examples(ex)
    assert batch["a"].shape == (3, 2, 3) and batch["s"] == ["x0", "x1", "x2"]
    assert batch["n"].dtype == torch.int64
    with pytest.raises(ValueError, match="'a'"):
        collate_examples([{"a": torch.zeros(2)}, {"a": torch.zeros(3)}])


def _mixed_transform(group, rng):
    return {
        "key": group.key,
        "rgb": torch.from_numpy(group.rgb).float(),
        "mask": torch.from_numpy(group.mask) > 0,
        "index": torch.tensor([len(group.key), 7]),
        "empty": torch.zeros(0, 3),
    }


def test_pack_tensors_keeps_values_in_one_shared_block():
    batch = {
        "a": torch.rand(3, 5),
        "b": torch.rand(2, 7) > 0.5,
        "i": torch.arange(5),
        "h": torch.rand(3).half(),
        "e": torch.zeros(0, 3),
        "t": torch.rand(4, 6).T,  # not contiguous
        "s": ["x", "y"],
    }
    packed = pack_tensors(batch)
    assert packed["s"] == ["x", "y"]
    storages = set()
    for key, value in batch.items():
        if isinstance(value, torch.Tensor):
            got = packed[key]
            assert got.dtype == value.dtype and torch.equal(got, value), key
            assert got.is_shared()
            storages.add(got.untyped_storage().data_ptr())
    assert len(storages) == 1


def test_worker_batches_arrive_packed_and_equal(tmp_path):
    paths = write_shards(tmp_path, shards=1, groups_per_shard=4, V=2, size=16, P=10)
    stream = GroupStream(paths, _mixed_transform, batch_size=2)
    in_process = list(stream)
    from_worker = list(torch.utils.data.DataLoader(stream, batch_size=None, num_workers=1))
    assert len(from_worker) == len(in_process) == 2
    for mine, theirs in zip(in_process, from_worker, strict=True):
        assert mine["key"] == theirs["key"]
        for key in ("rgb", "mask", "index", "empty"):
            assert theirs[key].dtype == mine[key].dtype and torch.equal(theirs[key], mine[key])
        ptrs = {theirs[k].untyped_storage().data_ptr() for k in ("rgb", "mask", "index")}
        assert len(ptrs) == 1  # one block per batch
        assert mine["rgb"].untyped_storage().data_ptr() != mine["mask"].untyped_storage().data_ptr()


def test_meta_json_is_valid_in_toy_shards(tmp_path):
    sample = schema.encode_sample(make_toy_group())
    assert json.loads(sample[schema.META])["num_views"] == 6


def test_subset_views_matches_decoding_all_then_indexing():
    from lightning_canon.data.pipeline import subset_views

    group = make_toy_group(V=6)
    sample = schema.encode_sample(group)
    views = [4, 1, 1]
    sub = schema.decode_sample(subset_views(sample, views), with_ground_truth=True)
    full = schema.decode_sample(sample, with_ground_truth=True)
    assert sub.meta.num_views == 3 and sub.meta.frame_index == [40, 10, 10]
    for name in ("rgb", "mask", "valid", "K", "R_cam_seq", "t_cam_seq"):
        np.testing.assert_array_equal(getattr(sub, name), getattr(full, name)[views])
    np.testing.assert_array_equal(
        np.asarray(sub.ground_truth.R_cam_obj), np.asarray(full.ground_truth.R_cam_obj)[views]
    )
    sample["05.rgb.pkl"] = b"\x80\x04K\x01."  # in a view that the subset drops: still refused
    with pytest.raises(schema.UnsafeShardError, match="pickle"):
        subset_views(sample, views)
