"""Training-loader throughput of one process: groups/s and the shard bytes/s it pulls.

Reads the training stream of :class:`~lightning_canon.data.datamodule.SequenceGroupDataModule`
(stratified views, crops, augmentation) for ``--batches`` batches after the first, per run; the
shard specs given are measured in turn within each run, so that their ratio is taken under the
same load. Multiply by the ranks of a node for the node's read rate from the store.

    python scripts/loader_throughput.py --shards 'data/uco3d/train-*.tar' \
        's3://bucket/uco3d/train-*.tar' --num-workers 8 --runs 5
    python scripts/loader_throughput.py --shards 'data/synthetic_demo/train-*.tar' --via-memory
    python scripts/loader_throughput.py --shards 's3://bucket/uco3d/train-00000{0..7}.tar' \
        --stage read                                  # what the store delivers to one reader

``--via-memory`` copies the first spec's shards (and their manifest) into fsspec's in-process
``memory://`` store and measures that URL as the second spec: the cost of the URL read path
(fsspec streams, remote listing) without a network.
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import sys
import time
import warnings

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from lightning_canon.command_line import OneLineArgumentParser  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = OneLineArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--shards", nargs="+", required=True, help="training shard specs (paths/URLs)")
    p.add_argument("--via-memory", action="store_true", help="also read spec 1 from memory://")
    p.add_argument("--batches", type=int, default=20, help="batches timed per spec and run")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--num-workers", type=int, default=0)
    p.add_argument("--groups-per-batch", type=int, default=8)
    p.add_argument("--views", type=int, default=4)
    p.add_argument("--crop-size", type=int, default=256)
    p.add_argument("--num-points", type=int, default=1024)
    p.add_argument("--shuffle-buffer", type=int, default=64)
    p.add_argument(
        "--stage",
        choices=["loader", "read"],
        default="loader",
        help="loader: the whole training loader; read: shard bytes to raw samples only (open, "
        "tar, group by key: the store's share), every shard of the spec once per run",
    )
    args = p.parse_args(argv)
    for name in ("batches", "runs", "groups_per_batch", "views", "crop_size", "num_points"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.num_workers < 0:
        p.error("--num-workers must be >= 0")
    return args


def copy_to_memory(shards: list[str]) -> str:
    """Copy local ``shards`` and their folder's manifest into ``memory://``; the new spec."""
    import fsspec

    fs = fsspec.filesystem("memory")
    folder = os.path.dirname(shards[0])
    for path in [*shards, os.path.join(folder, "manifest.json")]:
        if os.path.isfile(path):
            fs.put_file(path, f"/throughput/{os.path.basename(path)}")
    return "memory:///throughput/*.tar"


def bytes_per_group(shards: list[str], limit: int = 4) -> float:
    """Mean shard bytes per group over the first ``limit`` shards (read in full once)."""
    import tarfile

    from lightning_canon.data import storage

    size = groups = 0
    for shard in shards[:limit]:
        with storage.open_shard(shard) as f:
            data = f.read()
        size += len(data)
        with tarfile.open(fileobj=io.BytesIO(data)) as tar:
            groups += len({m.name.split(".", 1)[0] for m in tar})
    return size / max(1, groups)


def measure(spec: str, args: argparse.Namespace) -> float:
    """groups/s over ``args.batches`` batches after the first (``--stage read``: over a read of
    every shard to raw samples, nothing decoded)."""
    from lightning_canon.data.datamodule import SequenceGroupDataModule
    from lightning_canon.data.pipeline import GroupStream, expand_shards

    if args.stage == "read":
        shards = expand_shards(spec, check_manifest=False)
        stream = GroupStream(shards, lambda group, rng: group, batch_size=1)
        start = time.perf_counter()
        n = sum(1 for _ in stream._raw_samples(iter([{"url": u} for u in shards])))
        return n / (time.perf_counter() - start)

    dm = SequenceGroupDataModule(
        train_shards=spec,
        views_per_group=args.views,
        groups_per_batch=args.groups_per_batch,
        crop_size=args.crop_size,
        num_points=args.num_points,
        num_workers=args.num_workers,
        shuffle_buffer=args.shuffle_buffer,
        epoch_groups=(args.batches + 1) * args.groups_per_batch,
        train_sampling="passes",
    )
    dm.setup("fit")
    loader = iter(dm.train_dataloader())
    next(loader)  # worker start-up and the first shard's open are not counted
    start = time.perf_counter()
    n = 0
    for batch in loader:
        n += len(batch["sequence_id"])
    return n / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    warnings.simplefilter("ignore")
    from lightning_canon.data.pipeline import expand_shards

    specs = list(args.shards)
    try:
        first = expand_shards(specs[0], check_manifest=False)
    except (FileNotFoundError, ValueError, ImportError) as exn:  # a pattern matching nothing
        print(f"error: {exn}", file=sys.stderr)
        return 2
    if args.via_memory:
        specs.append(copy_to_memory(first))
    per_group = bytes_per_group(first)
    rates: dict[str, list[float]] = {s: [] for s in specs}
    ratios: dict[str, list[float]] = {s: [] for s in specs[1:]}
    for run in range(args.runs):
        this = {}
        for spec in specs if run % 2 == 0 else specs[::-1]:  # alternate who goes first
            this[spec] = g = measure(spec, args)
            rates[spec].append(g)
            print(f"run {run}: {spec}: {g:.1f} groups/s", flush=True)
        for spec in specs[1:]:
            ratios[spec].append(this[spec] / this[specs[0]])
    print(
        f"median of {args.runs} runs, stage {args.stage}, {args.num_workers} workers, "
        f"B={args.groups_per_batch}, "
        f"{per_group / 1e6:.3f} MB of shard per group:"
    )
    for spec in specs:
        rate = statistics.median(rates[spec])
        line = f"  {spec}: {rate:.1f} groups/s = {rate * per_group / 1e6:.1f} MB/s of shards"
        if spec in ratios:
            line += f", {statistics.median(ratios[spec]):.3f} x {specs[0]} (same run)"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
