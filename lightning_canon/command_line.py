"""What the command-line tools share: the argument parser, exit codes, errors, checks.

``predict``, ``evaluate``, ``sweep`` and the ``data_prep`` converters (``synthetic``,
``benchmarks``, ``uco3d``) parse their flags with :class:`OneLineArgumentParser`, so a usage
error is one line on stderr and exit code 2. A tool's body raises :class:`InputError` for
anything the user can fix; :func:`run_guarded` turns it into one line on stderr and exit code
2, and any other failure into one line and exit code 1 (``--debug`` shows the traceback
instead). The argument checks here raise :class:`InputError` before anything slow (the model)
is loaded."""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

__all__ = [
    "EXIT_BAD_INPUT",
    "EXIT_ERROR",
    "EXIT_OK",
    "InputError",
    "OneLineArgumentParser",
    "check_device",
    "check_output_folder",
    "add_checkpoint_arguments",
    "one_line",
    "run_command",
    "run_guarded",
]

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_BAD_INPUT = 2


class InputError(ValueError):
    """Bad user input: reported as one line on stderr with exit code 2."""


class OneLineArgumentParser(argparse.ArgumentParser):
    """The parser of the command-line tools: a usage error is one line and exit code 2.

    The line is ``<prog>: error: <message> (see --help)`` instead of argparse's usage screen.
    Given ``dash_example`` (a flag with a value, e.g. ``--bbox=-5,0,40,60``), a flag left
    without its value is told that a value starting with ``-`` needs ``=``.

    This is :class:`argparse.ArgumentParser`, not ``jsonargparse.ArgumentParser`` (the
    parser of ``train.py``): jsonargparse (4.54) validates every value again after parsing, and
    for these flags that changes what the tools promise. Its type errors name the key, not
    the flag, over two lines (``Parser key "crop_size": Expected a <class 'int'>``); it
    refuses ``nan`` and ``inf`` floats, which the tools' own checks report more precisely; it
    calls a ``type`` again on its converted value (``type=Path`` with ``action="append"``
    fails on the default list); the "required" message names ``dest`` keys, not flags; and
    ``--help`` gains type and default notes on every flag.
    """

    def __init__(self, *args, dash_example: str | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.dash_example = dash_example

    def error(self, message: str) -> NoReturn:  # noqa: D102 - argparse API
        if self.dash_example is not None and "expected one argument" in message:
            message += f"; a value starting with '-' needs '=', e.g. {self.dash_example}"
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see --help)\n")


def one_line(exn: BaseException) -> str:
    """The exception's message on one line, at most 400 characters."""
    text = " ".join(str(exn).split())
    return text if len(text) <= 400 else text[:397] + "..."


def run_guarded(body: Callable[[], int], debug: bool) -> int:
    """Run a CLI body and turn failures into one stderr line and an exit code.

    ``InputError`` -> ``EXIT_BAD_INPUT``; Ctrl-C -> 130; anything else -> ``EXIT_ERROR`` with
    the exception's type. Warnings are silenced and tracebacks shown only with ``debug``.
    """
    try:
        with warnings.catch_warnings():
            if not debug:
                warnings.simplefilter("ignore")
            return body()
    except InputError as exn:
        if debug:
            raise
        print(f"error: {one_line(exn)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exn:
        if debug:
            raise
        print(
            f"error: {type(exn).__name__}: {one_line(exn)} (re-run with --debug for the traceback)",
            file=sys.stderr,
        )
        return EXIT_ERROR


def check_device(device: str) -> str:
    """Raise :class:`InputError` unless ``device`` names a torch device present here.

    An empty tensor is placed on it: that needs the device's runtime (CUDA, MPS, ...), not a
    model, so ``cuda`` on a machine without CUDA fails here, before anything is loaded.
    """
    import torch

    try:
        torch.empty(0, device=torch.device(device))
    except (RuntimeError, AssertionError, ValueError, TypeError) as exn:
        raise InputError(f"--device {device!r} is not usable here ({one_line(exn)})") from None
    return device


def check_output_folder(out: str | Path, flag: str = "--out") -> Path:
    """Raise :class:`InputError` unless ``out`` is, or can be made, a writable folder.

    Nothing is created: the nearest existing folder on the way to ``out`` must be a folder in
    which a (nameless, at once removed) temporary file can be made.
    """
    out = Path(out)
    existing = next((p for p in (out, *out.parents) if p.exists()), Path.cwd())
    if not existing.is_dir():
        raise InputError(f"{flag} {out}: {existing} exists and is not a folder")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exn:
        reason = exn.strerror or type(exn).__name__
        raise InputError(f"{flag} {out}: cannot write in {existing} ({reason})") from None
    return out


def add_checkpoint_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags every tool that runs a checkpoint shares: ``--device``, ``--trust-checkpoint``
    and ``--debug``."""
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help="allow checkpoints that need full unpickling (can run code)",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks")


def run_command(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    body: Callable[[argparse.Namespace], int],
) -> int:
    """Parse ``argv`` (default: ``sys.argv[1:]``) and run ``body(args)`` under
    :func:`run_guarded`; ``--help`` and usage errors (already one line) return their code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:
        return int(exit_.code or 0)
    return run_guarded(lambda: body(args), "--debug" in argv)
