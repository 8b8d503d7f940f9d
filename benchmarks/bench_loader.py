"""Training-loader throughput in sequence groups per second (after warm-up).

Usage::

    python benchmarks/bench_loader.py                      # generates a demo-size synthetic set
    python benchmarks/bench_loader.py --shards 'data/synthetic/train-*.tar' --workers 2

The demo training step consumes 8 groups in ~0.3-0.5 s (16-27 groups/s); the loader should
deliver at least 3x that with 2 workers.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from typing import Any

from lightning_canon.command_line import OneLineArgumentParser


def _cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds of processes ``pids`` (Linux ``/proc``; 0 where unavailable)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        except (OSError, IndexError, ValueError):
            pass
    return total


def bench_loader(
    shards: str,
    num_workers: int = 2,
    batches: int = 30,
    warmup: int = 5,
    views_per_group: int = 4,
    groups_per_batch: int = 8,
    crop_size: int = 64,
    geometric: bool = True,
    photometric: bool = True,
) -> dict[str, Any]:
    """Time ``batches`` training batches after ``warmup`` ones (worker start-up excluded).

    Args:
        shards: training shard pattern.
        num_workers: dataloader workers.
        batches: timed batches.
        warmup: batches drawn before timing starts.
        views_per_group, groups_per_batch, crop_size: the demo's K, B and S.
        geometric: geometric augmentation on (its start step set to 0), the slower path.
        photometric: photometric augmentation on.

    Returns:
        ``groups_per_s`` (wall clock), ``batches_per_s``, ``seconds``, ``groups``, the settings,
        and CPU accounting that does not depend on other load on the machine:
        ``cpu_ms_per_group`` (worker + main-process CPU per group) and
        ``cpu_bound_groups_per_s = max(1, num_workers) / cpu_s_per_group``, the rate with one
        otherwise idle core per worker.
    """
    from lightning_canon.data.datamodule import SequenceGroupDataModule

    dm = SequenceGroupDataModule(
        train_shards=shards,
        views_per_group=views_per_group,
        groups_per_batch=groups_per_batch,
        crop_size=crop_size,
        num_workers=num_workers,
        epoch_groups=(batches + warmup) * groups_per_batch,
        geometric_aug_start_step=0 if geometric else 10**12,
        photometric_aug=photometric,
    )
    dm.setup("fit")
    iterator = iter(dm.train_dataloader())
    for _ in range(warmup):
        next(iterator)
    source = getattr(iterator, "source", iterator)  # PrefetchingDataLoader: the inner iterator
    pids = [os.getpid()] + [w.pid for w in getattr(source, "_workers", [])]
    cpu_start = _cpu_seconds(pids)
    start = time.perf_counter()
    groups = 0
    for _ in range(batches):
        groups += len(next(iterator)["sequence_id"])
    seconds = time.perf_counter() - start
    cpu_per_group = (_cpu_seconds(pids) - cpu_start) / groups
    return {
        "cpu_ms_per_group": 1000 * cpu_per_group,
        "cpu_bound_groups_per_s": max(1, num_workers) / cpu_per_group if cpu_per_group else None,
        "groups_per_s": groups / seconds,
        "batches_per_s": batches / seconds,
        "seconds": seconds,
        "batches": batches,
        "groups": groups,
        "num_workers": num_workers,
        "views_per_group": views_per_group,
        "groups_per_batch": groups_per_batch,
        "crop_size": crop_size,
        "geometric": geometric,
        "photometric": photometric,
    }


def main() -> None:
    parser = OneLineArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", default=None, help="training shard pattern (default: generate)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--batches", type=int, default=30)
    parser.add_argument("--image-size", type=int, default=96, help="stored size when generating")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        shards = args.shards
        if shards is None:
            from lightning_canon.data.synthetic import generate_dataset

            generate_dataset(tmp, sequences=48, frames_per_sequence=8, image_size=args.image_size,
                             seed=0, workers=2, progress=False)  # fmt: skip
            shards = f"{tmp}/train-*.tar"
        for geometric in (False, True):
            result = bench_loader(
                shards, num_workers=args.workers, batches=args.batches, geometric=geometric
            )
            print(json.dumps(result))


if __name__ == "__main__":
    main()
