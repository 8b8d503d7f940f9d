"""The emerging frame as a picture: ``python -m lightning_canon.frames --help``.

Usage::

    python -m lightning_canon.frames --ckpt runs/demo/version_0/checkpoints/last.ckpt \
        --data data/synthetic_demo --out reports/demo_frames.png --limit 160

Each training sequence is aligned from its views as validation does, and its object axes are
drawn on the sphere of the cube frame, one panel per category, with the number of modes
(:mod:`lightning_canon.eval.frames`); a JSON of the per-category modes and agreement is written
beside the PNG. Categories the network was not trained on (``--heldout``, or those outside the
checkpoint's ``train_categories``) are drawn last on grey panels, and their mean agreement is
reported apart from the training categories'.

Exit codes: 0 done; 2 bad input (missing checkpoint or shards, a bad or untrusted checkpoint,
bad arguments); 1 an unexpected internal error. Errors print one line on stderr; ``--debug``
shows the traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from lightning_canon.command_line import (
    EXIT_OK,
    OneLineArgumentParser,
    add_checkpoint_arguments,
    run_command,
)
from lightning_canon.eval.frames import frames_report, print_report


def _parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="python -m lightning_canon.frames",
        description="Per category, the aligned frames of the training sequences on the sphere.",
        epilog="Exit codes: 0 done, 2 bad input, 1 internal error.",
    )
    parser.add_argument("--ckpt", required=True, help="CanonModule checkpoint (.ckpt)")
    parser.add_argument(
        "--data",
        required=True,
        help="training shards with ground truth and SfM cameras: folder (train-*.tar), glob "
        "or list",
    )
    parser.add_argument("--out", required=True, help="output PNG (the JSON goes beside it)")
    parser.add_argument("--limit", type=int, help="at most N sequences")
    parser.add_argument("--batch-size", type=int, default=8, help="sequences per batch")
    parser.add_argument(
        "--heldout",
        help="comma list of the categories the network was not trained on (default: those "
        "outside the checkpoint's train_categories; none if it trained on every category)",
    )
    add_checkpoint_arguments(parser)
    return parser


def _names(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (see the module docstring)."""

    def body(args: argparse.Namespace) -> int:
        report = frames_report(
            args.ckpt,
            args.data,
            args.out,
            limit=args.limit,
            batch_size=args.batch_size,
            device=args.device,
            trust_checkpoint=args.trust_checkpoint,
            heldout=None if args.heldout is None else _names(args.heldout),
        )
        print_report(report)
        return EXIT_OK

    return run_command(_parser(), argv, body)


if __name__ == "__main__":
    sys.exit(main())
