"""The background-thread DataLoader yields what the plain one yields, in order, and fails and
restarts as it does."""

from __future__ import annotations

import pytest
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from lightning_canon.data.loader import PrefetchingDataLoader


class _Numbers(IterableDataset):
    """0..n-1 split over the workers; ``fail_at`` raises there."""

    def __init__(self, n: int, fail_at: int | None = None) -> None:
        self.n, self.fail_at = n, fail_at

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        for i in range(worker, self.n, workers):
            if i == self.fail_at:
                raise ValueError(f"bad sample {i}")
            yield torch.full((3,), i)


def _values(loader) -> list[int]:
    return [int(batch[0]) for batch in loader]


@pytest.mark.parametrize("workers", [0, 2])
def test_the_same_batches_in_the_same_order_as_the_plain_loader(workers):
    kwargs = dict(batch_size=None, num_workers=workers)
    plain = _values(DataLoader(_Numbers(23), **kwargs))
    threaded = PrefetchingDataLoader(_Numbers(23), **kwargs)
    assert _values(threaded) == plain and sorted(plain) == list(range(23))
    assert threaded.__dict__.get("_threaded_pass") is None or workers > 0


def test_persistent_workers_restart_after_a_full_and_an_interrupted_pass():
    loader = PrefetchingDataLoader(
        _Numbers(17), batch_size=None, num_workers=2, persistent_workers=True
    )
    first = _values(loader)
    it = iter(loader)
    head = [int(next(it)[0]) for _ in range(3)]  # stopped early, as at max_steps
    again = _values(loader)  # a new pass stops the old thread, then resets the workers
    assert sorted(first) == sorted(again) == list(range(17))
    assert head == first[:3]


def test_an_error_while_loading_reaches_the_loop_at_its_batch():
    loader = PrefetchingDataLoader(_Numbers(10, fail_at=6), batch_size=None, num_workers=1)
    seen = []
    with pytest.raises(ValueError, match="bad sample 6"):
        for batch in loader:
            seen.append(int(batch[0]))
    assert seen == [0, 1, 2, 3, 4, 5]
