"""SequenceGroupDataModule(train_categories=...): training, validation and mapping read only the
shards of those categories (written one category per shard); the held-out set stays whole."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from lightning_canon.data import schema
from lightning_canon.data.datamodule import category_shards
from lightning_canon.data.synthetic import generate_dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import inference_helpers  # noqa: E402


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("by_category")
    return inference_helpers.make_category_shards(out, ["car", "mug", "van"], sequences=12)


def _dm(out, **kw):
    return inference_helpers.category_datamodule(
        out, heldout_shards=f"{out}/heldout-*.tar", epoch_groups=4, **kw
    )


def _categories(loader):
    return {c for batch in loader for c in batch[schema.BATCH_CATEGORY]}


def test_train_categories_restrict_train_val_and_mapping_not_heldout(world):
    dm = _dm(world, train_categories=["car"])
    for name in ("train", "val", "mapping"):
        assert dm._shards[name] and all("-car-" in s for s in dm._shards[name]), name
    assert _categories(dm.train_dataloader()) == {"car"}
    assert [_categories(loader) for loader in dm.val_dataloader()] == [{"car"}, {"car"}]
    assert _categories(dm.test_dataloader()) == {"van"}
    assert dm.hparams["train_categories"] == ["car"]
    everything = _dm(world)
    assert _categories(everything.val_dataloader()[0]) == {"car", "mug"}


def test_bad_train_categories_are_one_line_errors(world, tmp_path):
    with pytest.raises(ValueError, match="train_shards hold no shard of bowl"):
        _dm(world, train_categories=["car", "bowl"])
    with pytest.raises(ValueError, match="at least one category"):
        _dm(world, train_categories=[])
    mixed = tmp_path / "mixed"
    generate_dataset(
        mixed, sequences=3, frames_per_sequence=2, image_size=32, seed=0, progress=False
    )
    with pytest.raises(ValueError, match="one category per shard.*train-000000.tar holds several"):
        _dm(mixed, train_categories=["car"])


def test_category_shards_keeps_order_and_may_miss_some_in_val():
    shards = ["/d/val-car-000000.tar", "/d/val-car-000001.tar", "/d/val-mug-000000.tar"]
    assert category_shards(shards, ["mug", "car"]) == shards
    assert category_shards(shards, ["mug"]) == shards[2:]
    assert category_shards(shards, ["mug", "van"], every=False) == shards[2:]
    with pytest.raises(ValueError, match="hold no shard of van"):
        category_shards(shards, ["mug", "van"])
