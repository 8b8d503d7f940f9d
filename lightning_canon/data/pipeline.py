"""Reading sequence-group shards with webdataset: shard lists, splitting, skipping, batching.

Stream of one reader (one DataLoader worker of one rank)::

    shard urls --(split or resample)--> tar members --(group by key)--> raw sample
        --(shuffle raw bytes)--> schema.decode_sample --> transform(group, rng) --> example
        --(collate B examples)--> batch_transform(batch, rng) --> batch

* **Training** (``resampled=True``): an infinite stream; each ``iter()`` yields the next
  ``epoch_batches`` batches of that same stream (the stream and its shuffle buffer survive epochs
  in persistent workers). Shards are drawn either

  - with replacement (``replacement=True``): ``wds.ResampledShards``, seeded per (seed, rank,
    worker); any shard may be read by several readers, or none, in a given stretch; with
    ``shard_stages`` (a curriculum) each draw is from the shards of the stage that the trainer's
    global step (``step``, shared with the workers) has reached, by the same generator, so a
    single stage of every shard draws exactly what ``wds.ResampledShards`` does; or
  - in passes without replacement (``replacement=False``): pass ``e`` shuffles the shard list
    with (seed, e), the same on every reader, and reader ``p`` of ``n`` (as for evaluation,
    below) reads shards ``p, p + n, ...`` of it (:func:`pass_shards`), then goes on to pass
    ``e + 1``; with fewer than ``n`` shards every reader reads the pass's shards and keeps raw
    samples ``j % n == p``. The shuffle buffer drains at the end of each pass, so over a pass
    every sample is read once, by exactly one reader. A pass
    is a *data* epoch: it is the trainer's epoch (``epoch_batches`` per reader) only when every
    reader holds as many groups as it reads per epoch (equal shards, a multiple of ``n`` of
    them); otherwise readers move on to the next pass at slightly different times.
 ``gt.json`` members are dropped while the tar is read, so ground truth is never
  decoded, nor even held in memory.
* **Evaluation** (``resampled=False``): every group exactly once over all ranks and workers.
  Partition ``p = rank * num_workers + worker`` of ``n = world_size * num_workers`` reads shards
  ``p, p + n, ...`` (:func:`partition_shards`) when there are at least ``n`` shards; otherwise,
  or when ``max_groups`` is set, every partition reads all shards in order and keeps the raw
  samples ``j`` with ``j % n == p`` (and ``j < max_groups``).
* **Safety**: :func:`lightning_canon.data.schema.decode_sample` refuses pickles and unknown types
  (:class:`~lightning_canon.data.schema.UnsafeShardError` propagates: a shard holding one is
  refused). A corrupt member (bad JPEG, truncated tar, missing member, a value of the wrong
  shape, a NaN or infinity in any decoded member) skips that sample or the rest of that shard
  with a :class:`CorruptSampleWarning`, counted by kind in a :class:`SkipCounter` shared by all
  workers.
* **Manifests**: :func:`expand_shards` holds the shards against their folder's
  ``manifest.json`` (:func:`lightning_canon.data.manifest.check_shards`): a disagreement is a
  :class:`~lightning_canon.data.manifest.ManifestError`, a folder without a manifest a
  :class:`~lightning_canon.data.manifest.ManifestWarning`.
"""

from __future__ import annotations

import bisect
import glob
import io
import itertools
import json
import multiprocessing as mp
import os
import random
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import webdataset as wds
from torch.utils.data import IterableDataset

from lightning_canon.data import schema, storage
from lightning_canon.data.manifest import ManifestWarning, check_shards
from lightning_canon.data.tar_stream import tar_file_expander

if TYPE_CHECKING:
    from lightning_canon.data.augment import SharedStep

__all__ = [
    "SKIP_KINDS",
    "CorruptSampleWarning",
    "StageError",
    "GroupStream",
    "SkipCounter",
    "check_shard_stages",
    "collate_examples",
    "pack_tensors",
    "expand_shards",
    "partition_shards",
    "pass_shards",
    "single_threaded_opencv",
    "subset_views",
]

Example = dict[str, Any]
ViewSelector = Callable[[schema.SequenceMeta, np.random.Generator], np.ndarray]
Transform = Callable[[schema.SequenceGroup, np.random.Generator], Example]
BatchTransform = Callable[[Example, np.random.Generator], Example]


def single_threaded_opencv() -> None:
    """One OpenCV thread in this process and in the dataloader workers it forks next.

    Each worker decodes and warps small crops, so OpenCV threads inside workers only fight over
    the cores. The setting must be made here, in the parent: ``cv2.setNumThreads`` in a forked
    child waits on the parent's pool threads, which the fork did not copy, and can hang forever.
    """
    import cv2

    cv2.setNumThreads(1)


#: consecutive failures after which a stream gives up (something systematic, not a bad member)
MAX_CONSECUTIVE_SKIPS = 200

#: why a sample was skipped, by kind
SKIP_KINDS = {
    "non_finite": "a NaN or infinity in a decoded member",
    "malformed": "a missing, undecodable or malformed member",
    "unreadable": "shard data that could not be read (truncated or broken tar)",
}
_KINDS = tuple(SKIP_KINDS)
_EXAMPLE_BYTES = 240  # per kind, the first skip's message


class CorruptSampleWarning(UserWarning):
    """A shard member or sample could not be read or decoded and was skipped."""


class SkipCounter:
    """Count of skipped samples by kind, shared by the main process and its dataloader workers.

    Shared memory created in the main process before the workers start; workers add to it, the
    training loop reads :attr:`value` (e.g. to log ``data/skipped``), a report :attr:`by_kind`
    and :attr:`examples` (the first skip's message of each kind, cut to 240 bytes).
    """

    def __init__(self) -> None:
        ctx = mp.get_context()
        self._value = ctx.Value("q", 0)
        self._kinds = ctx.Array("q", len(_KINDS), lock=False)  # under _value's lock
        self._examples = ctx.Array("c", _EXAMPLE_BYTES * len(_KINDS), lock=False)

    def add(self, n: int = 1, kind: str = "malformed", example: str = "") -> None:
        i = _KINDS.index(kind)
        with self._value.get_lock():
            self._value.value += n
            if self._kinds[i] == 0 and example:
                text = example.encode("utf-8", "replace")[: _EXAMPLE_BYTES - 1]
                start = i * _EXAMPLE_BYTES
                self._examples[start : start + len(text)] = text
            self._kinds[i] += n

    @property
    def value(self) -> int:
        return int(self._value.value)

    @property
    def by_kind(self) -> dict[str, int]:
        """Skips per kind of :data:`SKIP_KINDS` (all kinds, zeros included)."""
        with self._value.get_lock():
            return {kind: int(self._kinds[i]) for i, kind in enumerate(_KINDS)}

    @property
    def examples(self) -> dict[str, str]:
        """The first skip's message of each kind that has one."""
        out = {}
        with self._value.get_lock():
            for i, kind in enumerate(_KINDS):
                raw = self._examples[i * _EXAMPLE_BYTES : (i + 1) * _EXAMPLE_BYTES]
                text = raw.split(b"\0", 1)[0].decode("utf-8", "replace")
                if text:
                    out[kind] = text
        return out


def _named_local_file(name: str) -> bool:
    """A local shard named as such (no glob, no URL, no ``pipe:``): it must exist."""
    return not (glob.has_magic(name) or "://" in name or name.startswith("pipe:"))


def expand_shards(spec: str | Sequence[str], check_manifest: bool = True) -> list[str]:
    """Shard spec -> sorted list of existing shard files.

    ``spec`` is a list of paths or URLs or a string of comma-separated parts; each part may use
    brace notation (``dir/train-{000000..000009}.tar``) and glob wildcards (``dir/train-*.tar``).
    A part is a local path, a ``file://`` URL, an fsspec URL (``s3://bucket/prefix/train-*.tar``:
    the glob lists the bucket) or a ``pipe:`` command (kept as it is, unchecked); see
    :mod:`lightning_canon.data.storage`.
    With ``check_manifest`` the shards are held against their folders' ``manifest.json``
    (:func:`~lightning_canon.data.manifest.check_shards`; a folder without one warns).

    Raises:
        FileNotFoundError: naming the pattern, when it is empty or matches no existing file, or
            naming a shard that the pattern names as a path (or by braces) and that does not
            exist: a missing shard is never dropped silently.
        ManifestError: the shards disagree with their folder's manifest.
    """
    parts = [spec] if isinstance(spec, str) else list(spec)
    parts = [p.strip() for part in parts for p in str(part).split(",") if p.strip()]
    if not parts:
        raise FileNotFoundError(
            f"empty shard pattern {spec!r}: give shard paths, a brace pattern or a glob"
        )
    found: list[str] = []
    for part in parts:
        for url in wds.shardlists.expand_urls(part):
            found.extend(storage.expand_pattern(url))
    if not found:
        raise FileNotFoundError(f"shard pattern {spec!r} matches no existing file")
    for name in (n for part in parts for n in wds.shardlists.expand_urls(part)):
        if _named_local_file(name) and not os.path.isfile(os.path.expanduser(name)):
            raise FileNotFoundError(f"shard {name} (named by {spec!r}) does not exist")
    shards = sorted(dict.fromkeys(found))
    if check_manifest:
        for note in check_shards(shards):
            warnings.warn(note, ManifestWarning, stacklevel=2)
    return shards


def partition_shards(
    shards: Sequence[str], rank: int, world_size: int, worker: int, num_workers: int
) -> list[str]:
    """Shards of reader (rank, worker): every ``n``-th shard from ``p``.

    ``p = rank * num_workers + worker``, ``n = world_size * num_workers``.

    The partitions are disjoint and cover ``shards``; it is ``wds.split_by_node`` followed by
    ``wds.split_by_worker`` up to the order of interleaving.
    """
    if not (0 <= rank < world_size and 0 <= worker < num_workers):
        raise ValueError(
            "need 0 <= rank < world_size and 0 <= worker < num_workers, "
            f"got {rank}/{world_size}, {worker}/{num_workers}"
        )
    p, n = rank * num_workers + worker, world_size * num_workers
    return list(shards[p::n])


def pass_shards(
    shards: Sequence[str],
    seed: int,
    epoch: int,
    rank: int,
    world_size: int,
    worker: int,
    num_workers: int,
) -> list[str]:
    """Shards of reader (rank, worker) in training pass ``epoch`` without replacement.

    The shard list is permuted with (``seed``, ``epoch``), identically on every reader, then
    split by :func:`partition_shards`: over one pass the readers' shards are disjoint and cover
    ``shards``, and which reader reads which shard changes from pass to pass.
    """
    order = np.random.default_rng([seed, epoch]).permutation(len(shards))
    permuted = [shards[i] for i in order]
    return partition_shards(permuted, rank, world_size, worker, num_workers)


def collate_examples(examples: Sequence[Example]) -> Example:
    """Stack examples into a batch: tensors on a new dim 0, strings as lists, ints as int64."""
    if not examples:
        raise ValueError("cannot collate an empty list of examples")
    batch: Example = {}
    for key, first in examples[0].items():
        values = [ex[key] for ex in examples]
        if isinstance(first, torch.Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                raise ValueError(
                    f"cannot collate {key!r}: shapes differ across groups {sorted(shapes)}"
                )
            batch[key] = torch.stack(values)
        elif isinstance(first, (bool, int, np.integer)):
            batch[key] = torch.tensor(values, dtype=torch.int64)
        else:
            batch[key] = list(values)
    return batch


def pack_tensors(batch: Example) -> Example:
    """The batch with its tensors as views of one shared-memory block (values unchanged).

    A DataLoader worker hands every tensor of a batch to the main process through a
    shared-memory segment and a file descriptor of its own, each costing the main process a
    socket round trip to the worker; as views of one block the batch travels as one. Offsets
    are 64-byte aligned, so every dtype can view its slice.
    """
    tensors = {key: value for key, value in batch.items() if isinstance(value, torch.Tensor)}
    offsets, total = {}, 0
    for key, value in tensors.items():
        offsets[key] = total
        total += -(-value.numel() * value.element_size() // 64) * 64
    block = torch.empty(total, dtype=torch.uint8).share_memory_()
    packed = dict(batch)
    for key, value in tensors.items():
        size = value.numel() * value.element_size()
        view = block[offsets[key] : offsets[key] + size].view(value.dtype).view(value.shape)
        packed[key] = view.copy_(value)
    return packed


def subset_views(sample: dict[str, Any], views: Sequence[int]) -> dict[str, Any]:
    """Raw sample restricted to stored ``views`` (renumbered 0..K-1 in the given order).

    Only ``meta.json`` and the small per-view arrays are decoded and re-encoded; images stay raw
    bytes, so :func:`~lightning_canon.data.schema.decode_sample` then decodes only the K views
    used instead of all V. Every member name is checked for safety first, so dropping views can
    never hide a pickle.
    """
    for name in sample:
        if not name.startswith("__"):
            schema.check_member_safe(name)
    meta = schema.decode_member(schema.META, sample[schema.META])
    views = [int(v) for v in views]
    out = {k: v for k, v in sample.items() if k.startswith("__") or k == schema.POINTS}
    meta["num_views"] = len(views)
    meta["frame_index"] = [meta["frame_index"][v] for v in views]
    out[schema.META] = json.dumps(meta).encode()
    for new, old in enumerate(views):
        for template in (schema.RGB, schema.MASK, schema.VALID):
            if template.format(view=old) in sample:
                out[template.format(view=new)] = sample[template.format(view=old)]
    for name in (schema.INTRINSICS, schema.ROTATION, schema.TRANSLATION):
        arr = schema.decode_member(name, sample[name])[views]
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
        out[name] = buf.getvalue()
    if schema.GROUND_TRUTH in sample:
        gt = schema.decode_member(schema.GROUND_TRUTH, sample[schema.GROUND_TRUTH])
        gt["R_cam_obj"] = [gt["R_cam_obj"][v] for v in views]
        out[schema.GROUND_TRUTH] = json.dumps(gt).encode()
    return out


def _raw_shuffle(samples: Iterator[dict], bufsize: int, rng: random.Random) -> Iterator[dict]:
    """Shuffle buffer: starts yielding after ``bufsize // 8`` samples, grows to ``bufsize``."""
    if bufsize <= 1:
        yield from samples
        return
    initial = max(1, bufsize // 8)
    buf: list[dict] = []
    for sample in samples:
        buf.append(sample)
        if len(buf) < bufsize:
            nxt = next(samples, None)  # grow the buffer while yielding
            if nxt is not None:
                buf.append(nxt)
        if len(buf) < initial:
            continue
        i = rng.randrange(len(buf))
        buf[i], buf[-1] = buf[-1], buf[i]
        yield buf.pop()
    rng.shuffle(buf)
    yield from buf


class GroupStream(IterableDataset):
    """Iterable of collated sequence-group batches read from webdataset shards.

    Args:
        shards: shard paths (already expanded, see :func:`expand_shards`).
        transform: ``(group, rng) -> example`` (crops; see :mod:`lightning_canon.data.crops`).
        batch_size: groups per batch B.
        resampled: infinite training stream instead of one pass.
        replacement: a resampled stream draws shards with replacement (``wds.ResampledShards``);
            False: in passes, every shard once per pass over all readers (module docstring).
        with_ground_truth: decode ``gt.json``; otherwise it is dropped while reading the tar.
        epoch_batches: batches per ``iter()`` *per reader* for a resampled stream.
        num_workers: DataLoader workers (for ``len()``: ``epoch_batches * max(1, num_workers)``).
        shuffle_buffer: raw samples held in the shuffle buffer (0 = no shuffling).
        batch_transform: ``(batch, rng) -> batch`` run on each collated batch (photometric aug).
        max_groups: evaluation only, read at most this many groups in total (the first ones).
        seed: run seed; reader streams are seeded from (seed, rank, worker).
        skip_counter: shared counter of skipped samples (a new one by default).
        drop_last: drop a last incomplete batch (never matters for the resampled stream).
        select_views: ``(meta, rng) -> view indices`` chosen before decoding (only those views
            are decoded and passed to ``transform``, in that order), or None for all views.
        rank, world_size: this process's place among the training processes, as the trainer
            knows it; None: read in each reader from ``RANK``/``WORLD_SIZE`` or
            ``torch.distributed`` (``wds.utils.pytorch_worker_info``). Give both or neither.
        shard_stages: a curriculum for the resampled stream with replacement: ``(start_step,
            shards)`` pairs, the first at step 0, steps increasing; from ``start_step`` on, shards
            are drawn from that stage's list only (the trainer's global step is read from
            ``step`` at every draw, so a stage begins within the prefetch and shuffle-buffer
            delay of its step). None: every draw from ``shards``.
        step: the global step shared with the workers (needed with ``shard_stages``).
    """

    def __init__(
        self,
        shards: Sequence[str],
        transform: Transform,
        batch_size: int,
        *,
        resampled: bool = False,
        replacement: bool = True,
        with_ground_truth: bool = False,
        epoch_batches: int | None = None,
        num_workers: int = 0,
        shuffle_buffer: int = 0,
        batch_transform: BatchTransform | None = None,
        max_groups: int | None = None,
        seed: int = 0,
        skip_counter: SkipCounter | None = None,
        drop_last: bool = False,
        select_views: ViewSelector | None = None,
        rank: int | None = None,
        world_size: int | None = None,
        shard_stages: Sequence[tuple[int, Sequence[str]]] | None = None,
        step: SharedStep | None = None,
    ) -> None:
        super().__init__()
        if not shards:
            raise ValueError("GroupStream needs at least one shard")
        if shard_stages is not None:
            try:
                check_shard_stages(shard_stages)
            except StageError as exn:
                raise StageError(f"shard_stages: {exn}") from None
            if not (resampled and replacement):
                raise ValueError("shard_stages needs the resampled stream with replacement")
            if step is None:
                raise ValueError("shard_stages needs the shared global step (step=...)")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if resampled and (epoch_batches is None or epoch_batches < 1):
            raise ValueError(f"a resampled stream needs epoch_batches >= 1, got {epoch_batches}")
        if (rank is None) != (world_size is None) or (
            rank is not None and not 0 <= rank < int(world_size)
        ):
            raise ValueError(
                f"need both 0 <= rank < world_size or neither, got {rank}/{world_size}"
            )
        self.shards = list(shards)
        self.replacement = replacement
        self.rank = rank
        self.world_size = world_size
        self.transform = transform
        self.batch_size = batch_size
        self.resampled = resampled
        self.with_ground_truth = with_ground_truth
        self.epoch_batches = epoch_batches
        self.num_workers = num_workers
        self.shuffle_buffer = shuffle_buffer
        self.batch_transform = batch_transform
        self.max_groups = max_groups
        self.seed = seed
        self.skip_counter = skip_counter if skip_counter is not None else SkipCounter()
        self.drop_last = drop_last
        self.select_views = select_views
        self.shard_stages = (
            None
            if shard_stages is None
            else [(int(start), list(stage)) for start, stage in shard_stages]
        )
        self.step = step
        self._stream: Iterator[Example] | None = None
        self._passes = 0

    def __len__(self) -> int:
        if not self.resampled:
            raise TypeError("an evaluation GroupStream has no length (one pass over its shards)")
        return int(self.epoch_batches) * max(1, self.num_workers)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_stream"] = None  # a running generator stays in its process
        return state

    # -- reading -------------------------------------------------------------------------------

    def _skip(self, what: str, exn: BaseException, kind: str) -> None:
        message = f"skipped {what}: {type(exn).__name__}: {exn}"
        self.skip_counter.add(1, kind, message)
        warnings.warn(message, CorruptSampleWarning, stacklevel=2)

    def _tar_handler(self, exn: BaseException) -> bool:
        if isinstance(exn, schema.UnsafeShardError):
            raise exn
        self._skip("unreadable shard data", exn, "unreadable")
        return True

    def _select_member(self, name: str) -> bool:
        return self.with_ground_truth or not name.endswith("." + schema.GROUND_TRUTH)

    def _raw_samples(self, urls: Iterator[dict]) -> Iterator[dict]:
        # As wds.tarfile_samples, but keeping the case of member names (the schema's "K.npy" and
        # "R_cam_seq.npy" would otherwise become "k.npy" and "r_cam_seq.npy"), and reading the
        # tar headers with the lighter reader of lightning_canon.data.tar_stream.
        streams = _open_shards(urls, handler=self._tar_handler)
        files = tar_file_expander(
            streams, handler=self._tar_handler, select_files=self._select_member
        )
        return wds.tariterators.group_by_keys(files, lcase=False, handler=self._tar_handler)

    def _groups(self, raw: Iterator[dict], rng: np.random.Generator) -> Iterator[Example]:
        consecutive = 0
        for sample in raw:
            try:
                if not self.with_ground_truth:
                    sample.pop(schema.GROUND_TRUTH, None)
                if self.select_views is not None:
                    meta = schema.SequenceMeta.from_dict(
                        schema.decode_member(schema.META, sample[schema.META])
                    )
                    sample = subset_views(sample, self.select_views(meta, rng))
                group = schema.decode_sample(sample, with_ground_truth=self.with_ground_truth)
                example = self.transform(group, rng)
            except schema.UnsafeShardError:
                raise
            except Exception as exn:  # corrupt or malformed sample: skip and count, never crash
                consecutive += 1
                kind = "non_finite" if isinstance(exn, schema.NonFiniteValueError) else "malformed"
                what = f"sample {sample.get('__key__')!r} of {sample.get('__url__')!r}"
                self._skip(what, exn, kind)
                if consecutive >= MAX_CONSECUTIVE_SKIPS:
                    raise RuntimeError(
                        f"{consecutive} consecutive samples failed to decode; last error: {exn!r}"
                    ) from exn
                continue
            consecutive = 0
            yield example

    def _batches(self, examples: Iterator[Example], rng: np.random.Generator) -> Iterator[Example]:
        buf: list[Example] = []
        for example in examples:
            buf.append(example)
            if len(buf) == self.batch_size:
                yield self._finish(buf, rng)
                buf = []
        if buf and not self.drop_last:
            yield self._finish(buf, rng)

    def _finish(self, examples: list[Example], rng: np.random.Generator) -> Example:
        batch = collate_examples(examples)
        if self.batch_transform is not None:
            batch = self.batch_transform(batch, rng)
        # In a loader worker: one shared-memory block per batch for the trip to the trainer.
        return batch if torch.utils.data.get_worker_info() is None else pack_tensors(batch)

    def _reader_setup(self) -> tuple[int, int, int, int]:
        if torch.utils.data.get_worker_info() is not None:
            # Many small ops per sample: threads inside each worker only oversubscribe the cores.
            # (OpenCV's thread count is set in the parent, before the fork: see
            # ``single_threaded_opencv``; changing it in a forked child can deadlock.)
            torch.set_num_threads(1)
        rank, world_size, worker, num_workers = wds.utils.pytorch_worker_info()
        if self.rank is not None:
            rank, world_size = int(self.rank), int(self.world_size)
        return rank, world_size, worker, num_workers

    def _training_stream(self) -> Iterator[Example]:
        rank, world_size, worker, num_workers = self._reader_setup()
        seeds = [self.seed, rank, worker]
        rng = np.random.default_rng(seeds)
        shuffle_rng = random.Random(int(rng.integers(2**63)))
        if self.replacement:
            if self.shard_stages is not None:
                urls = _staged_shards(self.shard_stages, self.step, self.seed, rank * 1000 + worker)
            else:
                urls = iter(
                    wds.ResampledShards(
                        self.shards,
                        seed=self.seed,
                        worker_seed=lambda: rank * 1000 + worker,  # wds.utils.pytorch_worker_seed
                        deterministic=True,
                    )
                )
            raw = _raw_shuffle(self._raw_samples(urls), self.shuffle_buffer, shuffle_rng)
        else:
            raw = self._passes_without_replacement(
                rank, world_size, worker, num_workers, shuffle_rng
            )
        return self._batches(self._groups(raw, rng), rng)

    def _passes_without_replacement(
        self, rank: int, world_size: int, worker: int, num_workers: int, shuffle_rng: random.Random
    ) -> Iterator[dict]:
        """This reader's raw samples, pass after pass; each pass shuffled on its own (the buffer
        drains at the end of a pass), so that a pass holds every sample once."""
        p, n = rank * num_workers + worker, world_size * num_workers
        for epoch in itertools.count():
            if len(self.shards) >= n:
                mine = pass_shards(
                    self.shards, self.seed, epoch, rank, world_size, worker, num_workers
                )
                raw = self._raw_samples(iter([{"url": u} for u in mine]))
            else:
                order = pass_shards(self.shards, self.seed, epoch, 0, 1, 0, 1)
                every = self._raw_samples(iter([{"url": u} for u in order]))
                raw = (s for j, s in enumerate(every) if j % n == p)
            read = 0
            for sample in _raw_shuffle(raw, self.shuffle_buffer, shuffle_rng):
                read += 1
                yield sample
            if read == 0:
                raise RuntimeError(
                    f"reader {p} of {n} read no sample in training pass {epoch} over "
                    f"{len(self.shards)} shard(s): they are empty or unreadable"
                )

    def _evaluation_stream(self) -> Iterator[Example]:
        rank, world_size, worker, num_workers = self._reader_setup()
        p, n = rank * num_workers + worker, world_size * num_workers
        rng = np.random.default_rng([self.seed, rank, worker, self._passes])
        self._passes += 1
        if self.max_groups is None and len(self.shards) >= n:
            mine = partition_shards(self.shards, rank, world_size, worker, num_workers)
            raw = self._raw_samples(iter([{"url": u} for u in mine]))
        else:
            every = self._raw_samples(iter([{"url": u} for u in self.shards]))
            limit = self.max_groups if self.max_groups is not None else float("inf")
            raw = (s for j, s in enumerate(_take_while_below(every, limit)) if j % n == p)
        return self._batches(self._groups(raw, rng), rng)

    def __iter__(self) -> Iterator[Example]:
        if not self.resampled:
            yield from self._evaluation_stream()
            return
        if self._stream is None:
            self._stream = self._training_stream()
        for _ in range(int(self.epoch_batches)):
            batch = next(self._stream, None)
            if batch is None:
                return
            yield batch


class StageError(ValueError):
    """A curriculum of stages that cannot run (``train.py``: one line, exit 2)."""


def check_shard_stages(stages: Sequence[tuple[int, Sequence[Any]]]) -> None:
    """Refuse (:class:`StageError`) a curriculum that is empty, does not start at step 0, has
    steps that do not increase, or a stage without shards."""
    if not stages:
        raise StageError("needs at least one stage")
    starts = [int(start) for start, _ in stages]
    if starts[0] != 0:
        raise StageError(f"the first stage must start at step 0, got {starts[0]}")
    if any(b <= a for a, b in itertools.pairwise(starts)):
        raise StageError(f"stage start steps must increase, got {starts}")
    for start, shards in stages:
        if not shards:
            raise StageError(f"the stage starting at step {start} is empty")


def _staged_shards(
    stages: Sequence[tuple[int, Sequence[str]]], step: SharedStep, seed: int, worker_seed: int
) -> Iterator[dict]:
    """Endless shard draws with replacement from the stage that ``step.get()`` has reached.

    The generator is seeded as ``wds.ResampledShards(deterministic=True)`` seeds its first
    epoch, and draws the same way, so one stage holding every shard reproduces it.
    """
    rng = random.Random(wds.utils.make_seed(worker_seed, 0, seed))
    starts = [start for start, _ in stages]
    while True:
        current = stages[bisect.bisect_right(starts, step.get()) - 1][1]
        yield {"url": current[rng.randint(0, len(current) - 1)]}


def _open_shards(urls: Iterator[dict], handler: Callable[[BaseException], bool]) -> Iterator[dict]:
    """As ``wds.tariterators.url_opener``, opening with :func:`storage.open_shard` (fsspec URLs)."""
    for sample in urls:
        try:
            sample["stream"] = storage.open_shard(sample["url"])
        except Exception as exn:
            exn.args = (*exn.args, sample["url"])
            if handler(exn):
                continue
            return
        yield sample
        sample["stream"].close()  # asked for the next shard: this one is read to its end


def _take_while_below(samples: Iterator[dict], limit: float) -> Iterator[dict]:
    for j, sample in enumerate(samples):
        if j >= limit:
            return
        yield sample
