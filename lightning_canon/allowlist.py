"""The code that configs and checkpoints may name: one allow-list for train.py, predict, evaluate.

A LightningCLI config, a command-line override and the hyperparameters stored in a checkpoint
name code by its import path: ``class_path: lightning_canon.models.CanonNet``, a bare
``"package.Class"`` string where a class or a callable is expected (``net: evilmod.Net``,
``--model.net evilmod.Net``, ``on_fit_start: builtins.print``), in ``init_args``, in nested
dicts and lists. jsonargparse imports what they name and calls it, and importing a module runs
it, so a config or checkpoint from someone else could run any Python file it can reach, one in
the working folder included. Only these may be named:

* ``lightning_canon`` (this package);
* Lightning's callbacks, loggers, strategies, plugins (with the Fabric plugin classes they
  re-export), profilers and accelerators, except ``LambdaCallback``, whose only purpose is to
  call functions that a config names;
* ``torch.optim`` (optimisers, learning-rate schedulers) and ``torchmetrics``.

The rule is enforced where jsonargparse imports: :func:`enforced` sets its import-path policy
(``set_parsing_settings(import_path_denylist=["*"], import_path_allowlist=ALLOWED)``), so every
string that it would import, in whatever position and from whatever source, is checked before
the import, and so is the module that defines the object reached (``lightning_canon.x.os.system``
names ``posix.system``, which is refused). Refused means not imported at all: nothing of the
named module runs. :func:`refused_names` applies the same rule to a checkpoint's
hyperparameters read as plain data, before anything is rebuilt from them.
"""

from __future__ import annotations

import importlib.util
import re
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = [
    "ALLOWED",
    "ALLOWED_INSTANTIATORS",
    "DENIED",
    "NotAllowedError",
    "enforced",
    "is_allowed",
    "refused_import",
    "refused_names",
    "rule",
]

ALLOWED = (
    "lightning_canon",
    "lightning.pytorch.callbacks",
    "lightning.pytorch.loggers",
    "lightning.pytorch.strategies",
    "lightning.pytorch.plugins",
    "lightning.fabric.plugins",
    "lightning.pytorch.profilers",
    "lightning.pytorch.accelerators",
    "torch.optim",
    "torchmetrics",
)
DENIED = (
    "lightning.pytorch.callbacks.LambdaCallback",
    "lightning.pytorch.callbacks.lambda_function",
)
# Lightning rebuilds a module through the function a checkpoint names as ``_instantiator``.
ALLOWED_INSTANTIATORS = frozenset({"lightning.pytorch.cli.instantiate_module"})
_INSTANTIATOR_KEY = "_instantiator"
_REFUSED = re.compile(r"Importing '([A-Za-z_][\w.]*)' is not allowed")


class NotAllowedError(ValueError):
    """A config or checkpoint names code outside the allow-list (reported as one line, exit 2)."""


def rule() -> str:
    """The allow-list in words, for error messages."""
    return (
        "configs and checkpoints may only name classes and functions of lightning_canon, "
        "Lightning's callbacks, loggers, strategies, plugins, profilers and accelerators "
        "(not LambdaCallback), torch.optim and torchmetrics"
    )


def _verdict(path: str) -> bool:
    """The most specific entry of DENIED or ALLOWED that covers ``path`` decides; none: refused."""
    parts = path.split(".")
    for n in range(len(parts), 0, -1):
        entry = ".".join(parts[:n])
        if entry in DENIED:
            return False
        if entry in ALLOWED:
            return True
    return False


def is_allowed(path: str) -> bool:
    """Whether a config or checkpoint may name the import path ``path``.

    >>> is_allowed("lightning_canon.models.CanonNet"), is_allowed("evilmod.Net")
    (True, False)
    >>> is_allowed("lightning.pytorch.callbacks.LambdaCallback")
    False
    """
    return _is_import_path(path) and _verdict(path)


def _is_import_path(text: str) -> bool:
    parts = text.split(".")
    return len(parts) >= 2 and all(p.isidentifier() for p in parts)


def _importable(path: str) -> bool:
    """Whether the top-level module of ``path`` can be found (found, not imported: nothing runs)."""
    try:
        return importlib.util.find_spec(path.split(".", 1)[0]) is not None
    except (ImportError, ValueError):
        return False


def _strings(tree: Any, key: str = "") -> Iterator[tuple[str, str]]:
    """(key, string) for every string value anywhere in nested dicts, lists and tuples."""
    if isinstance(tree, str):
        yield key, tree
    elif isinstance(tree, dict):
        for k, value in tree.items():
            yield from _strings(value, str(k))
    elif isinstance(tree, (list, tuple)):
        for value in tree:
            yield from _strings(value, key)


def refused_names(tree: Any) -> list[str]:
    """The names of code in ``tree`` (e.g. a checkpoint's hyperparameters) that are not allowed.

    Every string anywhere in the structure is looked at, not only ``class_path`` values: one
    that has the form of an import path (``a.b``) of a module that exists is a name that
    jsonargparse could import, and must be allowed. (A string like ``cube.obj`` names nothing
    importable and is data.) ``_instantiator`` must be one of :data:`ALLOWED_INSTANTIATORS`.

    Returns:
        The refused names, sorted, each once (``_instantiator=...`` for an instantiator).
    """
    refused: set[str] = set()
    for key, text in _strings(tree):
        if key == _INSTANTIATOR_KEY:
            if text not in ALLOWED_INSTANTIATORS:
                refused.add(f"{_INSTANTIATOR_KEY}={text}")
        elif _is_import_path(text) and not _verdict(text) and _importable(text):
            refused.add(text)
    return sorted(refused)


def refused_import(error: BaseException | str) -> str | None:
    """The import path that :func:`enforced` refused, if that is why parsing failed."""
    seen: set[int] = set()
    current: BaseException | str | None = error
    while current is not None and id(current) not in seen:
        seen.add(id(current))
        match = _REFUSED.search(str(current))
        if match:
            return match.group(1)
        if isinstance(current, str):
            return None
        current = current.__cause__ or current.__context__
    return None


@contextmanager
def enforced(enabled: bool = True) -> Iterator[None]:
    """Within the block, jsonargparse imports only allowed names (and refuses before importing).

    jsonargparse's import-path policy is process-wide: the previous policy is put back on
    exit, so code outside the block (your own LightningCLI, other tests) is unaffected.

    Args:
        enabled: False makes this a no-op (for files the user said to trust).
    """
    if not enabled:
        yield
        return
    from jsonargparse import set_parsing_settings
    from jsonargparse._common import parsing_settings  # no public getter to restore from

    saved = {k: parsing_settings[k] for k in ("import_path_verdicts", "import_paths_enforced")}
    set_parsing_settings(import_path_denylist=["*", *DENIED], import_path_allowlist=list(ALLOWED))
    try:
        yield
    finally:
        parsing_settings.update(saved)
