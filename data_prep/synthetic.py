"""Generate the synthetic world (docs/design.md section 11) as shards in the schema of
:mod:`lightning_canon.data.schema`.

The command line of :func:`lightning_canon.data.synthetic.generate_dataset`, which documents the
world.

Usage::

    python -m data_prep.synthetic --out data/synthetic --sequences 400 --frames-per-sequence 8 \
        --image-size 96 --seed 0 --workers 2
    python -m data_prep.synthetic --out data/synthetic_transfer --world transfer \
        --shard-by-category --sequences 2700 --val-fraction 0.07 --shard-size 16 --workers 2
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lightning_canon.command_line import OneLineArgumentParser
from lightning_canon.data.procedural import CATEGORIES, WORLDS
from lightning_canon.data.shards import contact_sheet
from lightning_canon.data.synthetic import SPLITS, check_arguments, generate_dataset

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (``python -m data_prep.synthetic --help``)."""
    parser = OneLineArgumentParser(
        prog="python -m data_prep.synthetic", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--sequences", type=int, default=400)
    parser.add_argument("--frames-per-sequence", type=int, default=8)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--world",
        default="demo",
        choices=tuple(WORLDS),
        help="the categories and held-out categories (default: demo)",
    )
    parser.add_argument(
        "--categories",
        nargs="+",
        default=None,
        choices=CATEGORIES,
        help="generate these categories instead of the world's",
    )
    parser.add_argument(
        "--heldout-categories",
        nargs="*",
        default=None,
        choices=CATEGORIES,
        help="held-out categories instead of the world's (none: no heldout split)",
    )
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--shard-size", type=int, default=64)
    parser.add_argument(
        "--shard-by-category",
        action="store_true",
        help="write train and val one category per shard ({split}-{category}-NNNNNN.tar)",
    )
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument(
        "--contact-sheet", default=None, help="also save a PNG of the first train shard"
    )
    args = parser.parse_args(argv)
    options = dict(
        sequences=args.sequences,
        frames_per_sequence=args.frames_per_sequence,
        image_size=args.image_size,
        categories=args.categories,
        heldout_categories=args.heldout_categories,
        val_fraction=args.val_fraction,
        workers=args.workers,
        shard_size=args.shard_size,
        world=args.world,
        shard_by_category=args.shard_by_category,
    )
    try:
        check_arguments(args.out, **options)
    except ValueError as exn:  # a user mistake: one line, exit 2, the output untouched
        print(f"{parser.prog}: error: {exn}", file=sys.stderr)
        raise SystemExit(2) from None
    manifest = generate_dataset(args.out, seed=args.seed, progress=not args.no_progress, **options)
    if args.contact_sheet:
        split = next(s for s in SPLITS if manifest["splits"][s]["shards"])
        contact_sheet(Path(args.out) / manifest["splits"][split]["shards"][0], args.contact_sheet)
    return manifest


if __name__ == "__main__":
    main()
