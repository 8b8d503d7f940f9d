"""SequenceGroupDataModule: batch keys, evaluation loaders, seeds, step in workers, errors."""

import json
import sys
import types
from pathlib import Path

import pytest
import torch

from lightning_canon.data import schema
from lightning_canon.data.augment import GeometricAugmentation
from lightning_canon.data.datamodule import SequenceGroupDataModule

sys.path.insert(0, str(Path(__file__).parent))  # pytest's importlib mode: reach the shard helpers
from test_crops import fraction_in_mask  # noqa: E402
from test_pipeline import write_shards  # noqa: E402

TRAIN_KEYS = {
    schema.BATCH_IMAGE,
    schema.BATCH_MASK,
    schema.BATCH_VALID,
    schema.BATCH_K,
    schema.BATCH_R,
    schema.BATCH_T,
    schema.BATCH_POINTS,
    schema.BATCH_CATEGORY,
    schema.BATCH_SEQUENCE,
}


@pytest.fixture(scope="module")
def shard_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    write_shards(d, "train", shards=2, groups_per_shard=4, V=6, size=64, P=120)
    write_shards(d, "val", shards=1, groups_per_shard=3, V=5, size=64, P=120)
    return d


def make_dm(shard_dir, **kw):
    args = dict(
        train_shards=str(shard_dir / "train-{000000..000001}.tar"),
        val_shards=str(shard_dir / "val-*.tar"),
        mapping_shards=str(shard_dir / "train-*.tar"),
        views_per_group=3,
        groups_per_batch=2,
        crop_size=32,
        num_points=50,
        num_workers=0,
        shuffle_buffer=4,
        epoch_groups=6,
    )
    args.update(kw)
    dm = SequenceGroupDataModule(**args)
    dm.setup("fit")
    return dm


def test_training_batch_has_schema_keys_and_no_ground_truth(shard_dir):
    dm = make_dm(shard_dir)
    loader = dm.train_dataloader()
    batches = list(loader)
    assert len(loader) == 3 and len(batches) == 3
    batch = batches[0]
    assert set(batch) == TRAIN_KEYS and not set(batch) & schema.GROUND_TRUTH_BATCH_KEYS
    assert (
        batch[schema.BATCH_IMAGE].shape == (2, 3, 3, 32, 32)
        and batch[schema.BATCH_IMAGE].dtype == torch.float32
    )
    assert (
        batch[schema.BATCH_MASK].shape == (2, 3, 32, 32)
        and batch[schema.BATCH_VALID].dtype == torch.bool
    )
    assert batch[schema.BATCH_K].shape == (2, 3, 3, 3) and batch[schema.BATCH_T].shape == (2, 3, 3)
    assert batch[schema.BATCH_POINTS].shape == (2, 50, 3)
    assert batch[schema.BATCH_CATEGORY] == ["mug", "mug"] and len(batch[schema.BATCH_SEQUENCE]) == 2


def test_validation_loaders_are_evaluation_batches(shard_dir):
    dm = make_dm(shard_dir, max_eval_groups=3)
    assert dm.val_loader_names == ["mapping", "val"]
    mapping, val = dm.val_dataloader()
    val_batches = list(val)
    assert [b[schema.BATCH_IMAGE].shape[:2] for b in val_batches] == [
        (2, 5),
        (1, 5),
    ]  # all stored views
    assert set(val_batches[0]) == TRAIN_KEYS | schema.GROUND_TRUTH_BATCH_KEYS
    assert val_batches[0][schema.BATCH_R_GT].shape == (2, 5, 3, 3)
    assert val_batches[0][schema.BATCH_SYMMETRY].dtype == torch.int64
    assert sum(len(b[schema.BATCH_SEQUENCE]) for b in mapping) == 3  # max_eval_groups
    again = list(dm.val_dataloader()[1])  # deterministic
    assert torch.equal(again[0][schema.BATCH_IMAGE], val_batches[0][schema.BATCH_IMAGE])
    ev = next(
        iter(dm.eval_dataloader(str(shard_dir / "val-*.tar"), with_ground_truth=False, views=2))
    )
    assert ev[schema.BATCH_IMAGE].shape[1] == 2 and schema.BATCH_R_GT not in ev


def test_an_unlabelled_frames_set_is_read_without_ground_truth(shard_dir, tmp_path):
    # uCO3D-like shards: no gt.json member. As the labelled val set every sample would be
    # skipped; as the frames set each is read whole, and the loaders keep the demo's order.
    write_shards(
        tmp_path,
        "val",
        shards=1,
        groups_per_shard=3,
        V=4,
        size=64,
        P=120,
        edit=lambda sample, s, i: sample.pop("gt.json"),
    )
    dm = make_dm(shard_dir, frames_shards=str(tmp_path / "val-*.tar"), max_frames_groups=3)
    assert dm.val_loader_names == ["mapping", "val", "frames"]
    frames = dm.val_dataloader()[2]
    batches = list(frames)
    assert [b[schema.BATCH_IMAGE].shape[:2] for b in batches] == [(2, 4), (1, 4)]
    assert not set(batches[0]) & schema.GROUND_TRUTH_BATCH_KEYS
    capped = make_dm(shard_dir, frames_shards=str(tmp_path / "val-*.tar"), max_eval_groups=1)
    assert sum(len(b[schema.BATCH_SEQUENCE]) for b in capped.val_dataloader()[2]) == 1
    capped.max_frames_groups = 2  # its own cap, the other sets keep max_eval_groups
    mapping, _, frames = capped.val_dataloader()
    assert [sum(len(b[schema.BATCH_SEQUENCE]) for b in x) for x in (mapping, frames)] == [1, 2]
    assert dm.skipped == 0
    labelled = dm.eval_dataloader(str(tmp_path / "val-*.tar"))
    with pytest.warns(UserWarning, match="gt.json"):
        assert list(labelled) == []
    assert dm.skipped == 3
    # Named as a labelled set, such shards are refused before any loader starts.
    with pytest.raises(ValueError, match="val_shards: .* has no gt.json .*frames_shards"):
        make_dm(shard_dir, val_shards=str(tmp_path / "val-*.tar"))
    with pytest.raises(ValueError, match="mapping_shards: .* has no gt.json"):
        make_dm(shard_dir, mapping_shards=str(tmp_path / "val-*.tar"))
    # Without a labelled set, validation is the frames set alone.
    alone = make_dm(
        shard_dir, val_shards=None, mapping_shards=None, frames_shards=str(tmp_path / "val-*.tar")
    )
    assert alone.val_loader_names == ["frames"]
    with pytest.raises(FileNotFoundError, match="frames_shards"):
        make_dm(shard_dir, frames_shards=str(tmp_path / "nothing-*.tar"))


def test_same_seed_same_batches_with_workers(shard_dir):
    def first_batches(seed):
        dm = make_dm(
            shard_dir, seed=seed, num_workers=2, epoch_groups=8, geometric_aug_start_step=0
        )
        return list(dm.train_dataloader())

    a, b, c = first_batches(0), first_batches(0), first_batches(1)
    assert len(a) == 4
    for x, y in zip(a, b, strict=True):
        assert x[schema.BATCH_SEQUENCE] == y[schema.BATCH_SEQUENCE]
        for key in (
            schema.BATCH_IMAGE,
            schema.BATCH_K,
            schema.BATCH_R,
            schema.BATCH_VALID,
            schema.BATCH_POINTS,
        ):
            assert torch.equal(x[key], y[key]), key
    assert not all(
        torch.equal(x[schema.BATCH_IMAGE], z[schema.BATCH_IMAGE]) for x, z in zip(a, c, strict=True)
    )


def test_global_step_reaches_persistent_workers_and_survives_resume(shard_dir):
    dm = make_dm(shard_dir, num_workers=1, photometric_aug=False, geometric_aug_start_step=50)
    loader = dm.train_dataloader()
    loader.dataset.transform.geometric = GeometricAugmentation(
        occlusion_p=1.0
    )  # visible in `valid`
    assert all(b[schema.BATCH_VALID].all() for b in loader)  # step 0: no geometric aug
    dm.set_global_step(50)  # what the schedule callback does each step
    assert all(
        not b[schema.BATCH_VALID].all(dim=(2, 3)).any() for b in loader
    )  # same worker, now on
    state = dm.state_dict()
    resumed = make_dm(shard_dir)
    resumed.load_state_dict(state)
    assert resumed.global_step == 50


def test_missing_or_empty_patterns_fail_at_setup(tmp_path, shard_dir):
    dm = SequenceGroupDataModule(train_shards=str(tmp_path / "none-{000000..000003}.tar"))
    with pytest.raises(FileNotFoundError, match=r"train_shards.*none-"):
        dm.setup("fit")
    dm = SequenceGroupDataModule(train_shards=str(shard_dir / "train-*.tar"), val_shards=" ")
    with pytest.raises(FileNotFoundError, match="val_shards: empty shard pattern"):
        dm.setup("fit")


def test_prepare_data_generates_synthetic_when_missing(tmp_path, monkeypatch):
    calls = []

    def generate_dataset(out_dir, **kw):
        calls.append(kw)
        write_shards(out_dir, "train", shards=1, groups_per_shard=2, V=4, size=32, P=20)
        manifest = {"arguments": {**kw, "workers": 1}}  # written last by the generator
        (Path(out_dir) / "manifest.json").write_text(json.dumps(manifest))
        return {}

    monkeypatch.setitem(
        sys.modules,
        "lightning_canon.data.synthetic",
        types.SimpleNamespace(generate_dataset=generate_dataset),
    )
    out = tmp_path / "synth"
    dm = SequenceGroupDataModule(
        train_shards=str(out / "train-*.tar"),
        synthetic={"out_dir": str(out), "sequences": 2},
        num_workers=0,
        groups_per_batch=2,
        epoch_groups=2,
    )
    dm.prepare_data()
    dm.prepare_data()  # shards exist now: not generated again
    dm.setup("fit")
    assert len(calls) == 1 and calls[0] == {"sequences": 2}
    assert next(iter(dm.train_dataloader()))[schema.BATCH_IMAGE].shape[:2] == (2, 4)
    # A config asking for another world regenerates; the worker count does not matter.
    dm.synthetic = {"out_dir": str(out), "sequences": 2, "workers": 4}
    dm.prepare_data()
    assert len(calls) == 1
    dm.synthetic = {"out_dir": str(out), "sequences": 3}
    with pytest.warns(UserWarning, match="other arguments"):
        dm.prepare_data()
    assert len(calls) == 2 and calls[1] == {"sequences": 3}


def test_geometric_augmentation_consistent_through_the_loader(shard_dir):
    dm = make_dm(shard_dir, geometric_aug_start_step=0, epoch_groups=8)
    for batch in dm.train_dataloader():
        for g in range(len(batch[schema.BATCH_SEQUENCE])):
            example = {k: v[g] for k, v in batch.items()}
            assert (fraction_in_mask(example) >= 0.9).all()


def test_arguments_are_saved_as_plain_data_that_loads_with_weights_only(tmp_path):
    import io

    import numpy as np

    dm = SequenceGroupDataModule(
        train_shards=tmp_path / "train-*.tar",
        crop_size=np.int64(48),
        crop_padding=0.2,
        synthetic={"out_dir": tmp_path / "data", "sizes": (32, 48)},
    )
    saved = dict(dm.hparams)  # what Lightning writes as datamodule_hyper_parameters
    assert saved["crop_size"] == 48 and type(saved["crop_size"]) is int
    assert saved["crop_padding"] == 0.2 and saved["train_shards"] == str(tmp_path / "train-*.tar")
    assert saved["synthetic"] == {"out_dir": str(tmp_path / "data"), "sizes": (32, 48)}
    buffer = io.BytesIO()
    torch.save({"datamodule_hyper_parameters": saved}, buffer)
    buffer.seek(0)
    assert torch.load(buffer, weights_only=True)["datamodule_hyper_parameters"] == saved


def test_an_argument_that_is_not_plain_data_is_left_out_of_the_checkpoint():
    with pytest.warns(UserWarning, match="'synthetic' is not stored"):
        dm = SequenceGroupDataModule(train_shards="x-*.tar", synthetic={"generator": object()})
    assert "synthetic" not in dm.hparams and dm.hparams["crop_size"] == 64
