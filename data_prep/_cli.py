"""What the data-preparation commands share: a parser whose usage errors are one line (exit
code 2), a check that ``--out`` can be written, and the largest image side they accept."""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

__all__ = ["MAX_IMAGE_SIDE", "OneLineParser", "out_folder_problem"]

MAX_IMAGE_SIDE = 4096  # stored crops larger than this are a typo, not a dataset


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line on stderr (not the usage screen) and exit 2."""

    def error(self, message: str):  # noqa: D102 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def out_folder_problem(out: str | os.PathLike) -> str | None:
    """Why ``out`` cannot be made a writable folder (``None`` when it can); nothing is created.

    The nearest existing folder on the way to ``out`` must be a folder in which a temporary
    file can be made (at once removed).
    """
    out = Path(out)
    existing = next((p for p in (out, *out.parents) if p.exists()), Path.cwd())
    if not existing.is_dir():
        return f"--out {out}: {existing} exists and is not a folder"
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exn:
        return f"--out {out}: {existing} is not writable ({exn.strerror or type(exn).__name__})"
    return None
