"""Evaluate a checkpoint with the paper's protocol: ``python -m lightning_canon.evaluate --help``.

Usage::

    python -m lightning_canon.evaluate --ckpt runs/demo/version_0/checkpoints/last.ckpt \
        --benchmark synthetic --data data/synthetic_demo --mapping-from data/synthetic_demo \
        --out reports/demo

What is scored and written: :mod:`lightning_canon.eval.evaluation`.

Exit codes: 0 done; 2 bad input (missing shards, shards without ground truth or with a member
that could run code when decoded, a bad or untrusted checkpoint, bad arguments; all but the
ground truth checked before the model is loaded); 1 an unexpected internal error. Errors print
one line on stderr; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from lightning_canon.command_line import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    OneLineArgumentParser,
    add_checkpoint_arguments,
    run_command,
)
from lightning_canon.eval.evaluation import (
    collect_predictions,
    evaluate,
    kinds_text,
    resolve_shards,
)

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_OK",
    "collect_predictions",
    "evaluate",
    "main",
    "resolve_shards",
]


# --------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="python -m lightning_canon.evaluate",
        description="Single-view pose accuracy of a checkpoint with the paper's protocol.",
        epilog=(
            "Protocols: 'mapped' (per-category convention mapping fitted on --mapping-from; "
            "the headline), 'unmapped' (B = I) and 'oracle' (best of 24 cube rotations by Acc@30 "
            "chosen ON THE TEST SET: an upper bound, labelled ORACLE). Errors: 'raw' geodesic and "
            "'symmetric'. Exit codes: 0 done, 2 bad input, 1 internal error."
        ),
    )
    parser.add_argument("--ckpt", required=True, help="CanonModule checkpoint (.ckpt)")
    parser.add_argument("--benchmark", default="synthetic", help="name recorded in the report")
    parser.add_argument(
        "--data", required=True, help="evaluation shards with ground truth: folder, glob or list"
    )
    parser.add_argument(
        "--mapping-from", help="training shards with ground truth for the convention mapping"
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument(
        "--split",
        help="for a --data folder, read <split>-*.tar (default: test, heldout, val, or all)",
    )
    parser.add_argument(
        "--readout",
        choices=("argmax", "expected"),
        help="3D point per pixel (default: the checkpoint's)",
    )
    parser.add_argument("--limit", type=int, help="at most N evaluation groups")
    parser.add_argument(
        "--mapping-limit", type=int, help="at most N mapping groups (default: --limit)"
    )
    parser.add_argument("--batch-size", type=int, default=8, help="groups per batch")
    parser.add_argument(
        "--crop-size",
        type=int,
        help="network crop side (default: the training run's, from the datamodule settings "
        "saved in the checkpoint)",
    )
    parser.add_argument("--num-workers", type=int, default=0, help="dataloader workers")
    parser.add_argument(
        "--mask-threshold",
        type=float,
        help="foreground threshold on the mask head (default: the checkpoint's; 0 = every pixel)",
    )
    parser.add_argument(
        "--untrained",
        action="store_true",
        help="the checkpoint's network at random init (--seed): the untrained baseline",
    )
    parser.add_argument("--seed", type=int, default=0, help="random init of --untrained")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    add_checkpoint_arguments(parser)
    return parser


def _print_summary(report: dict[str, Any]) -> None:
    print(
        f"{report['benchmark']}: {report['num_images']} images, PnP failure rate "
        f"{report['pnp_failure_rate']:.3f}"
    )
    parts = []
    for name, label in (("evaluation", "evaluation set"), ("mapping", "mapping set")):
        rec = report["skipped"][name]
        if rec is not None:
            kinds = f" ({kinds_text(rec['by_kind'])})" if rec["total"] else ""
            parts.append(f"{label} {rec['total']}{kinds}")
    print(f"  skipped samples: {'; '.join(parts)}")

    def fmt(v):
        return "nan" if v is None else f"{v:.3f}"

    for p, by_error in report["results"].items():  # in PROTOCOLS order
        label = "ORACLE" if p == "oracle" else p
        for e, stats in by_error.items():
            o, c = stats["overall"], stats["category_mean"]
            print(
                f"  {label:>8} {e:>9}: median {fmt(o['median_deg'])} deg, Acc@15 "
                f"{fmt(o['acc15'])}, Acc@30 {fmt(o['acc30'])} | category mean Acc@30 "
                f"{fmt(c['acc30'])}"
            )
    shared = (report.get("mapping") or {}).get("frame_shared30")
    if shared is not None:
        print(
            f"  frame shared across categories: {shared:.3f} of the asymmetric mapping "
            "categories within 30 deg of the pooled mapping"
        )
    if "files" in report:
        print(f"  wrote {report['files']['summary_json']}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (see the module docstring)."""

    def body(args: argparse.Namespace) -> int:
        options = {k: v for k, v in vars(args).items() if k not in ("no_progress", "debug")}
        report = evaluate(**options, progress=not args.no_progress)
        _print_summary(report)
        return EXIT_OK

    return run_command(_parser(), argv, body)


if __name__ == "__main__":
    sys.exit(main())
