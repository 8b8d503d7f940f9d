"""What the data-preparation commands share: a parser whose usage errors are one line (exit
code 2)."""

from __future__ import annotations

import argparse

__all__ = ["OneLineParser"]


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line on stderr (not the usage screen) and exit 2."""

    def error(self, message: str):  # noqa: D102 - argparse API
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")
