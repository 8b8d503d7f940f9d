"""SequenceGroupDataModule(category_schedule=...): a curriculum over the training categories.

From each stage's step on, the training stream draws only that stage's categories; validation
and the mapping keep every training category; a single stage of every category draws exactly
the stream without a schedule.
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import pytest
import torch
import webdataset as wds

from lightning_canon.data import schema
from lightning_canon.data.augment import SharedStep
from lightning_canon.data.pipeline import _staged_shards, check_shard_stages
from lightning_canon.data.synthetic import generate_dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import inference_helpers  # noqa: E402


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("schedule")
    return inference_helpers.make_category_shards(out, ["car", "mug", "chair", "van"], sequences=18)


def _dm(out, **kw):
    return inference_helpers.category_datamodule(
        out, "fit", epoch_groups=64, photometric_aug=False, **kw
    )


def _dm_mixed(out):
    mixed = out / "mixed"
    if not mixed.exists():
        generate_dataset(
            mixed, sequences=3, frames_per_sequence=2, image_size=32, seed=0, progress=False
        )
    return _dm(mixed, category_schedule=[[0, 1]])


def _categories(batches):
    return [set(batch[schema.BATCH_CATEGORY]) for batch in batches]


def test_each_stage_draws_only_its_categories_from_its_step_on(world):
    dm = _dm(world, category_schedule=[[0, ["car"]], [5, ["car", "mug"]], [10, None]])
    batches = iter(dm.train_dataloader())
    early = _categories(itertools.islice(batches, 6))
    assert set().union(*early) == {"car"}
    dm.set_global_step(5)
    middle = _categories(itertools.islice(batches, 12))
    assert set().union(*middle) == {"car", "mug"}
    assert {"mug"} <= set().union(*middle[2:])  # past the shuffle buffer's old samples
    dm.set_global_step(10)
    late = _categories(itertools.islice(batches, 24))
    assert set().union(*late[2:]) == {"car", "mug", "chair"}
    # Validation and the mapping see every training category from the start.
    assert [set().union(*_categories(loader)) for loader in dm.val_dataloader()] == [
        {"car", "mug", "chair"}
    ] * 2


def test_a_number_is_the_first_training_categories(world):
    dm = _dm(world, train_categories=["mug", "car", "chair"], category_schedule=[[0, 1], [4, 2]])
    batches = iter(dm.train_dataloader())
    assert set().union(*_categories(itertools.islice(batches, 6))) == {"mug"}
    dm.set_global_step(4)
    assert set().union(*_categories(itertools.islice(batches, 12))[2:]) == {"mug", "car"}
    # Without train_categories: the order of the categories' first shards (here by name).
    dm = _dm(world, category_schedule=[[0, 2], [4, 9]])
    batches = iter(dm.train_dataloader())
    assert set().union(*_categories(itertools.islice(batches, 6))) == {"car", "chair"}
    assert dm._shard_stages()[1][1] == dm._shards["train"]  # 9 >= 3: every category


def test_the_step_reaches_the_stage_in_a_loader_worker(world):
    dm = _dm(world, num_workers=1, category_schedule=[[0, ["car"]], [1, ["mug"]]])
    batches = iter(dm.train_dataloader())
    assert _categories([next(batches)]) == [{"car"}]
    dm.set_global_step(1)
    seen = _categories(itertools.islice(batches, 20))
    assert {"mug"} in seen  # the worker read the new step
    first = seen.index({"mug"})
    assert all(s == {"mug"} for s in seen[first + 2 :])  # no car once the buffer drained


def test_one_stage_of_every_category_is_the_plain_stream(world):
    plain = _dm(world)
    staged = _dm(world, category_schedule=[[0, None]])
    for a, b in zip(
        itertools.islice(plain.train_dataloader(), 5),
        itertools.islice(staged.train_dataloader(), 5),
        strict=True,
    ):
        assert a[schema.BATCH_CATEGORY] == b[schema.BATCH_CATEGORY]
        assert torch.equal(a[schema.BATCH_IMAGE], b[schema.BATCH_IMAGE])


def test_staged_draws_are_resampled_shards_draws_within_a_stage():
    urls = [f"shard-{i}" for i in range(7)]
    step = SharedStep(0)
    staged = [d["url"] for d in itertools.islice(_staged_shards([(0, urls)], step, 5, 1003), 60)]
    plain = wds.ResampledShards(urls, seed=5, worker_seed=lambda: 1003, deterministic=True)
    assert staged == [d["url"] for d in itertools.islice(iter(plain), 60)]
    stages = [(0, urls[:2]), (3, urls[5:])]
    draws = _staged_shards(stages, step, 5, 1003)
    assert {next(draws)["url"] for _ in range(30)} == set(urls[:2])
    step.set(3)
    assert {next(draws)["url"] for _ in range(30)} == set(urls[5:])


@pytest.mark.parametrize(
    ("schedule", "message"),
    [
        ([], "at least one stage"),
        ([[10, ["car"]]], "first stage must start at step 0"),
        ([[0, ["car"]], [0, ["mug"]]], "must increase"),
        ([[0, ["car"]], [5, []]], "step 5 is empty"),
        ([[0, 0]], "step 0 is empty"),
    ],
)
def test_bad_schedules_are_refused_at_construction(world, schedule, message):
    with pytest.raises(ValueError, match=message):
        _dm(world, category_schedule=schedule)


def test_categories_outside_the_training_set_or_without_shards_are_refused(world):
    dm = _dm(world, train_categories=["car", "mug"], category_schedule=[[0, ["chair"]]])
    with pytest.raises(ValueError, match=r"chair at step 0 is not a training category \(car, mug"):
        dm.train_dataloader()
    dm = _dm(world, category_schedule=[[0, ["car"]], [4, ["car", "bowl"]]])
    with pytest.raises(ValueError, match="bowl at step 4 is not a training category"):
        dm.train_dataloader()
    mixed = _dm_mixed(world)
    with pytest.raises(ValueError, match="one category per shard"):
        mixed.train_dataloader()
    with pytest.raises(ValueError, match='needs train_sampling: "resampled"'):
        _dm(world, train_sampling="passes", category_schedule=[[0, None]])


def test_check_shard_stages_accepts_a_good_curriculum():
    check_shard_stages([(0, ["a"]), (10, ["a", "b"]), (20, ["a", "b", "c"])])


def test_train_py_refuses_a_bad_schedule_with_one_line_and_exit_2(capsys):
    from lightning_canon.training.cli import run

    code = run(
        ["fit", "--config", "configs/demo.yaml", "--data.init_args.category_schedule", "[[5, 3]]"]
    )
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "error: category_schedule: the first stage must start at step 0, got 5"
    assert not any("Traceback" in line for line in err)
