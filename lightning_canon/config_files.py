"""Config files that are diffs over a base: the ``base:`` key and the stack it names.

A config file may start with a top-level line ``base: <file>`` naming the config it is a diff
of, relative to the file's own folder (``configs/demo.yaml`` has ``base: base.yaml``).
``--config configs/demo.yaml`` then applies the base first and the file (without that line)
over it, with the same merging as two stacked ``--config`` files; a base may itself name a
base. Reading the key runs no code (``yaml.safe_load``, and the files are then parsed
by jsonargparse as any other config file).

``train.py`` (:mod:`lightning_canon.training.cli`) and the sweep (:mod:`lightning_canon.sweep`)
both read bases through this module.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

__all__ = ["BASE_KEY", "ConfigBaseError", "config_stack", "read_config", "without_base_line"]

BASE_KEY = "base"
_BASE_LINE = re.compile(rf"^{BASE_KEY}[ \t]*:.*$", re.MULTILINE)


class ConfigBaseError(ValueError):
    """A ``base:`` key that does not name a usable config file."""


def without_base_line(text: str) -> str:
    """``text`` with its top-level ``base:`` line blanked (line numbers are kept)."""
    return _BASE_LINE.sub("", text, count=1)


def read_config(path: str | os.PathLike) -> tuple[dict[str, Any], Path | None]:
    """One config file's mapping without its ``base`` key, and the base file that key names.

    Args:
        path: a YAML (or JSON) config file.

    Returns:
        ``(mapping, base)``: ``base`` resolved against the file's folder, None without the key.

    Raises:
        ConfigBaseError: the file is not a mapping, or its ``base`` is not a file name on a
            top-level line of its own, or names no file.
        OSError, UnicodeDecodeError, yaml.YAMLError: the file cannot be read.
    """
    import yaml

    path = Path(path)
    text = path.read_text(encoding="utf-8")
    loaded = yaml.safe_load(text)
    if loaded is None:
        return {}, None
    if not isinstance(loaded, dict):
        raise ConfigBaseError(f"config {path} is not a mapping")
    if BASE_KEY not in loaded:
        return loaded, None
    name = loaded.pop(BASE_KEY)
    if not isinstance(name, str) or not name.strip():
        raise ConfigBaseError(f"{path}: {BASE_KEY} must name a config file, got {name!r}")
    if yaml.safe_load(without_base_line(text)) != (loaded or None):
        raise ConfigBaseError(
            f"{path}: write the base as a top-level line of its own, '{BASE_KEY}: {name}'"
        )
    base = path.parent / name
    if not base.is_file():
        raise ConfigBaseError(f"{path}: {BASE_KEY} {name} is not a file (looked for {base})")
    return loaded, base


def config_stack(path: str | os.PathLike) -> list[Path]:
    """The files that ``--config path`` applies, in order: the root base first, ``path`` last.

    Raises:
        ConfigBaseError: a ``base`` that names no file, or a chain that comes back to a file.
    """
    stack = [Path(path)]
    seen = {Path(path).resolve()}
    while (base := read_config(stack[0])[1]) is not None:
        if base.resolve() in seen:
            chain = " -> ".join(str(p) for p in [*reversed(stack), base])
            raise ConfigBaseError(f"config bases form a cycle: {chain}")
        seen.add(base.resolve())
        stack.insert(0, base)
    return stack
