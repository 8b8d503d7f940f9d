"""Convert an evaluation benchmark into shards of :mod:`lightning_canon.data.schema` samples.

Usage::

    python -m data_prep.benchmarks NAME --root ROOT --out OUT [--split test] [--size 256]
        [--limit N] [--samples-per-shard 256] [--frame-stride 30] [--categories SEL]
        [--objectron-source {videos,oa2}]

``NAME`` is one of :data:`lightning_canon.eval.benchmarks.BENCHMARKS` (pascal3d, objectnet3d,
imagenet3d, real275, omni6dpose, objectron). Every annotated object becomes one ``V = 1`` sample
(:func:`lightning_canon.eval.benchmarks.record_to_group`: square crop of the dataset's box with
10 % padding, ``K`` of the crop, the OpenCV object-to-camera pose, ``gt.json``), written to
``OUT/<split>-{index:06d}.tar``. An entry or object that cannot be converted (missing or corrupt
file, no viewpoint, empty mask, ...) is skipped and reported; the run goes on. ``--limit N``
stops after ``N`` written samples. ``OUT/manifest.json`` (written last) records the benchmark,
split, options, shards, counts per category, the skipped entries with their reason, and the
categories missing from the packaged symmetry table (evaluated as asymmetric, class 1; none for
REAL275 and Omni6DPose, whose adapters take each object's symmetry from the benchmark's own
labels).

``--categories`` selects categories for pascal3d, objectnet3d, imagenet3d and the OrientAnything
V2 Objectron crops: a named set (pascal3d: ``all`` = the 12, the default, or ``common3d`` = the
7 of Common3D's protocol; objectnet3d: ``common3d`` = the 20, the default, or ``all``;
imagenet3d and oa2: ``all``) or a comma-separated list. ``--objectron-source oa2`` reads
OrientAnything V2's Objectron test crops and ``objectron_meta.csv``
(:mod:`lightning_canon.eval.benchmarks.objectron_oa2`, the set the paper scores) instead of
sampling the raw videos (``videos``, the default).

A rerun into the same folder replaces the split's shard set: the old manifest is removed before
the first shard is written, the split's shards that the new run did not write are removed when
the writer closes, and the new manifest lands last (written beside and renamed), so a folder
with a manifest holds exactly the shards it lists. Bad arguments (a missing or empty root, an
``--out`` that is a file, ``--limit 0``, ...) are reported as one line with exit code 2 before
anything is written.

REAL275 pickles and ImageNet3D's pickled ``.npz`` records are unpickled by their adapters, so
converting those benchmarks requires trusting the downloaded files; the shards written here
contain no pickle.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lightning_canon.command_line import OneLineArgumentParser
from lightning_canon.data import schema
from lightning_canon.data.shards import MAX_IMAGE_SIDE, ShardWriter, check_prefix
from lightning_canon.eval.benchmarks import BENCHMARKS, EntryFault, get_adapter, record_to_group
from lightning_canon.eval.symmetry import load_symmetry_table

__all__ = ["BenchmarkInputError", "build_adapter", "convert", "main"]

MANIFEST = "manifest.json"
MIN_SIZE = 8
CATEGORY_BENCHMARKS = ("pascal3d", "objectnet3d", "imagenet3d")
OBJECTRON_SOURCES = ("videos", "oa2")


def build_adapter(
    name: str,
    frame_stride: int | None = None,
    categories: str | None = None,
    objectron_source: str = "videos",
) -> tuple[Any, dict[str, Any]]:
    """The adapter for ``name`` with the converter's options, and those options as a dict.

    Raises:
        ValueError: an option that does not apply to the benchmark, or unknown categories.
    """
    if objectron_source not in OBJECTRON_SOURCES:
        raise ValueError(f"--objectron-source must be one of {list(OBJECTRON_SOURCES)}")
    oa2 = name == "objectron" and objectron_source == "oa2"
    if objectron_source != "videos" and name != "objectron":
        raise ValueError("--objectron-source applies to objectron only")
    if categories and not (name in CATEGORY_BENCHMARKS or oa2):
        raise ValueError(
            f"--categories applies to {', '.join(CATEGORY_BENCHMARKS)} and objectron "
            "--objectron-source oa2"
        )
    if frame_stride and oa2:
        raise ValueError("--frame-stride applies to the objectron videos, not the oa2 crops")
    kwargs: dict[str, Any] = {}
    if name == "objectron" and frame_stride:
        kwargs["frame_stride"] = frame_stride
    if categories:
        kwargs["categories"] = categories
    if oa2:
        from lightning_canon.eval.benchmarks.objectron_oa2 import OA2ObjectronAdapter

        return OA2ObjectronAdapter(**kwargs), {**kwargs, "objectron_source": "oa2"}
    return get_adapter(name, **kwargs), kwargs


class BenchmarkInputError(ValueError):
    """A bad argument or benchmark root, found before anything is written."""


def _check_arguments(
    root: Path,
    out: Path,
    split: str,
    size: int,
    limit: int | None,
    samples_per_shard: int,
    frame_stride: int | None,
) -> None:
    try:
        check_prefix(split)
    except ValueError as exn:
        raise BenchmarkInputError(f"--split: {exn}") from None
    if not root.exists():
        raise BenchmarkInputError(f"--root {root} does not exist")
    if not root.is_dir():
        raise BenchmarkInputError(f"--root {root} is not a folder")
    if not any(root.iterdir()):
        raise BenchmarkInputError(f"--root {root} is empty")
    for parent in (out, *out.parents):
        if parent.exists():
            if not parent.is_dir():
                raise BenchmarkInputError(f"--out {out}: {parent} exists and is not a folder")
            break
    if not MIN_SIZE <= size <= MAX_IMAGE_SIDE:
        raise BenchmarkInputError(f"--size must be in [{MIN_SIZE}, {MAX_IMAGE_SIDE}], got {size}")
    for flag, value in (
        ("--limit", limit),
        ("--samples-per-shard", samples_per_shard),
        ("--frame-stride", frame_stride),
    ):
        if value is not None and value < 1:
            raise BenchmarkInputError(f"{flag} must be >= 1, got {value}")


def convert(
    name: str,
    root: str | Path,
    out: str | Path,
    split: str = "test",
    size: int = 256,
    limit: int | None = None,
    samples_per_shard: int = 256,
    frame_stride: int | None = None,
    show_progress: bool = True,
    categories: str | None = None,
    objectron_source: str = "videos",
) -> dict[str, Any]:
    """Convert benchmark ``name`` at ``root`` into shards under ``out``.

    Args:
        name: benchmark name.
        root: the benchmark's download folder.
        out: output folder (created).
        split: split to convert.
        size: side of the stored crops.
        limit: stop after this many written samples (None: all).
        samples_per_shard: samples per tar.
        frame_stride: Objectron only: keep every n-th annotated frame.
        show_progress: draw a tqdm bar over the entries.
        categories: a named category set or a comma-separated list (see the module docstring).
        objectron_source: Objectron only: ``"videos"`` (raw videos) or ``"oa2"`` (OrientAnything
            V2's crops).

    Returns:
        The manifest (also written to ``out/manifest.json``).

    Raises:
        BenchmarkInputError: a bad argument, or ``root`` holds no entries of ``split``
            (nothing written).
    """
    from tqdm import tqdm

    root, out = Path(root), Path(out)
    _check_arguments(root, out, split, size, limit, samples_per_shard, frame_stride)
    try:
        adapter, kwargs = build_adapter(name, frame_stride, categories, objectron_source)
    except ValueError as exn:
        raise BenchmarkInputError(str(exn)) from None
    try:
        entries = adapter.entries(root, split)
    except (FileNotFoundError, NotADirectoryError) as exn:
        raise BenchmarkInputError(f"--root {root}: {exn}") from None
    if not entries:
        raise BenchmarkInputError(f"--root {root}: no {name} entries for split {split!r}")
    skipped: list[dict[str, str]] = []
    categories: Counter[str] = Counter()
    keys: set[str] = set()
    written = 0
    table = load_symmetry_table()
    bar = tqdm(entries, desc=f"{name}/{split}", unit="entry", disable=not show_progress)
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)  # incomplete until the new manifest lands
    with ShardWriter(out, prefix=split, max_samples=samples_per_shard) as writer:
        for entry in bar:
            bar.set_postfix(written=written, skipped=len(skipped), refresh=False)
            if limit is not None and written >= limit:
                break
            try:
                results = adapter.load(root, entry, split)
            except EntryFault as fault:
                results = [fault]
            for result in results:
                if limit is not None and written >= limit:
                    break
                try:
                    if isinstance(result, EntryFault):
                        raise result
                    group = record_to_group(result, size=size)
                except EntryFault as fault:
                    where = entry if fault is result else result.key
                    skipped.append({"entry": where, "reason": fault.reason, "detail": fault.detail})
                    continue
                if group.key in keys:
                    skipped.append({"entry": result.key, "reason": "duplicate_key", "detail": ""})
                    continue
                keys.add(group.key)
                writer.write(schema.encode_sample(group))
                categories[result.category] += 1
                written += 1
        bar.set_postfix(written=written, skipped=len(skipped))
        bar.close()
        shards = writer.close()
    manifest = {
        "converter": "data_prep.benchmarks",
        "benchmark": name,
        "root": str(root),
        "split": split,
        "size": size,
        "limit": limit,
        "options": kwargs,
        "split_file": str(getattr(adapter, "split_file", "") or ""),
        "num_entries": len(entries),
        "num_written": written,
        "num_skipped": len(skipped),
        "skipped_by_reason": dict(Counter(s["reason"] for s in skipped)),
        "categories": dict(sorted(categories.items())),
        "categories_without_symmetry_label": (
            []
            if getattr(adapter, "symmetry_per_object", False)
            else sorted(c for c in categories if c not in table)
        ),
        "shards": shards,
        "skipped": skipped,
        "schema_version": schema.SCHEMA_VERSION,
    }
    partial = out / (MANIFEST + ".partial")
    partial.write_text(json.dumps(manifest, indent=2))
    os.replace(partial, out / MANIFEST)
    return manifest


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = OneLineArgumentParser(
        prog="python -m data_prep.benchmarks",
        description="Convert an evaluation benchmark into V=1 evaluation shards.",
    )
    p.add_argument("name", choices=sorted(BENCHMARKS), help="benchmark")
    p.add_argument("--root", required=True, help="the benchmark's download folder")
    p.add_argument("--out", required=True, help="output folder for shards and manifest.json")
    p.add_argument("--split", default="test", help="split to convert (default: test)")
    p.add_argument("--size", type=int, default=256, help="side of the stored crops (default 256)")
    p.add_argument("--limit", type=int, default=None, help="stop after N written samples")
    p.add_argument("--samples-per-shard", type=int, default=256, help="samples per tar")
    p.add_argument(
        "--frame-stride", type=int, default=None, help="objectron: every n-th annotated frame"
    )
    p.add_argument(
        "--categories",
        default=None,
        help="pascal3d/objectnet3d/imagenet3d/oa2: a category set (pascal3d: all, common3d; "
        "objectnet3d: common3d, all) or a comma-separated list",
    )
    p.add_argument(
        "--objectron-source",
        choices=OBJECTRON_SOURCES,
        default="videos",
        help="objectron: sample the raw videos (default) or read OrientAnything V2's crops (oa2)",
    )
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns the exit code (0; 1 when nothing could be converted; 2 for a
    bad argument or root, reported as one line on stderr)."""
    args = _parse(argv)
    try:
        build_adapter(args.name, args.frame_stride, args.categories, args.objectron_source)
        manifest = convert(**vars(args))
    except (BenchmarkInputError, ValueError) as exn:
        print(f"python -m data_prep.benchmarks: error: {exn}", file=sys.stderr)
        return 2
    print(
        f"{args.name}/{args.split}: {manifest['num_written']} samples written, "
        f"{manifest['num_skipped']} skipped {manifest['skipped_by_reason']}, "
        f"{len(manifest['shards'])} shards in {args.out}",
        file=sys.stderr,
    )
    if manifest["categories_without_symmetry_label"]:
        print(
            "warning: no symmetry label (evaluated as class 1) for "
            f"{manifest['categories_without_symmetry_label']}; add rows to "
            "lightning_canon/eval/symmetry.csv",
            file=sys.stderr,
        )
    return 0 if manifest["num_written"] > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
