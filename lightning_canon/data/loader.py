"""A DataLoader whose batches are taken from its workers by a background thread.

With worker processes, every ``next()`` of a ``DataLoader`` receives the batch from a worker:
the pickled batch from a pipe, then each tensor's shared memory (a file descriptor sent over a
fresh local connection). On the CPU demo that costs about 2 ms per step, spent in the training
loop even when the workers are well ahead. :class:`PrefetchingDataLoader` moves that receipt to
a thread that keeps up to ``prefetch_factor`` received batches ready (as the pin-memory thread
of a CUDA ``DataLoader`` does), so the loop only takes a batch from an in-process queue; torch
releases the interpreter lock inside its operations, so the thread's work overlaps the step.
Without workers it is a plain ``DataLoader``.

Errors raised while loading (a worker's exception, a dead worker) reach the loop at the
``next()`` that would have returned the failed batch. Starting a new pass (``iter()``, e.g. the
next epoch with persistent workers) first stops the previous pass's thread.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from typing import Any

import torch
from torch.utils.data import DataLoader

__all__ = ["PrefetchingDataLoader"]

_END = object()
_JOIN_TIMEOUT_S = 120.0


class _Failed:
    """An exception raised in the thread, carried to the loop."""

    def __init__(self, exn: BaseException) -> None:
        self.exn = exn


def _out_of_shared_memory(batch: Any) -> Any:
    """The batch with every tensor held in a worker's shared memory copied to private memory.

    Done in the thread, so that the training loop neither first touches the mapped pages nor
    unmaps them when it drops the batch (about a millisecond per CPU batch of the demo).
    """
    if isinstance(batch, torch.Tensor):
        return batch.clone() if batch.is_shared() else batch
    if isinstance(batch, dict):
        return {key: _out_of_shared_memory(value) for key, value in batch.items()}
    if isinstance(batch, list | tuple) and not hasattr(batch, "_fields"):
        return type(batch)(_out_of_shared_memory(value) for value in batch)
    return batch


class _ThreadedPass(Iterator[Any]):
    """One pass over a DataLoader iterator, received ahead by a daemon thread."""

    def __init__(self, inner: Iterator[Any], depth: int) -> None:
        self._inner = inner
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(target=self._run, name="batch-receiver", daemon=True)
        self._thread.start()

    def __len__(self) -> int:
        return len(self._inner)

    @property
    def source(self) -> Iterator[Any]:
        """The DataLoader's own iterator that the thread reads (its workers, for accounting)."""
        return self._inner

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        try:
            for batch in self._inner:
                if not self._put(_out_of_shared_memory(batch)):
                    return
            self._put(_END)
        except BaseException as exn:  # noqa: BLE001 - re-raised in the loop's thread
            self._put(_Failed(exn))

    def __next__(self) -> Any:
        if self._done:
            raise StopIteration
        item = self._queue.get()
        if item is _END:
            self._done = True
            raise StopIteration
        if isinstance(item, _Failed):
            self._done = True
            raise item.exn
        return item

    def close(self) -> None:
        """Stop the thread (waiting for a batch it is receiving) and drop what it holds."""
        self._stop.set()
        self._thread.join(_JOIN_TIMEOUT_S)
        if self._thread.is_alive():
            raise RuntimeError(
                f"the batch-receiving thread did not stop within {_JOIN_TIMEOUT_S:.0f} s "
                "(a data loader worker is stuck)"
            )
        self._done = True
        while not self._queue.empty():
            self._queue.get_nowait()


class PrefetchingDataLoader(DataLoader):
    """``torch.utils.data.DataLoader`` with its batches received by a background thread.

    Takes exactly the ``DataLoader`` arguments; with ``num_workers > 0`` each ``iter()`` returns
    a pass whose batches a daemon thread receives up to ``prefetch_factor`` ahead (module
    docstring). With ``num_workers == 0`` it is the plain ``DataLoader``.
    """

    def __iter__(self) -> Iterator[Any]:
        if self.num_workers == 0:
            return super().__iter__()
        previous = self.__dict__.get("_threaded_pass")
        if previous is not None:
            previous.close()  # before the persistent workers' iterator is reset
        current = _ThreadedPass(super().__iter__(), self.prefetch_factor or 2)
        self.__dict__["_threaded_pass"] = current
        return current
