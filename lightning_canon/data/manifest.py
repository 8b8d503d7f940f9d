"""Checking shards against the ``manifest.json`` their writer left in the folder.

Every converter of ``data_prep`` writes ``manifest.json`` last, once all its shards are complete:

* ``data_prep.synthetic``: ``splits.<split>.shards`` (it deletes the old manifest first, so a
  killed run leaves none);
* ``data_prep.uco3d``: ``splits.<subset>.shards`` and ``splits.<subset>.shard_files`` with each
  file's size (the subset's entry is removed while it is being converted);
* ``data_prep.benchmarks``: ``shards``.

:func:`check_shards` holds the shards a reader is about to read against that record, per
folder:

* a manifest that does not list exactly the folder's shards is an error
  (:class:`ManifestError`): a shard read but not listed, a listed shard missing or of another
  size, or an unlisted shard on disk next to listed ones of the same name prefix (a folder
  mixing runs);
* a writer's unfinished ``*.partial`` file is an error: without a manifest in the folder, any
  one; with a manifest, one of the same name prefix as the shards read (a converter that keeps
  its old manifest while it writes, ``data_prep.benchmarks``, was killed or is running);
* the folder may be local or on an object store (``s3://bucket/prefix/``, any fsspec URL,
  :mod:`lightning_canon.data.storage`): the same checks list the prefix; ``pipe:`` shards
  cannot be listed and give a note;
* a folder without a manifest otherwise (shards written by hand or another tool), or with a
  manifest in no known layout, gives a note: the shards are read unchecked.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from typing import Any

from lightning_canon.data import storage

__all__ = ["MANIFEST", "ManifestError", "ManifestWarning", "check_shards"]

MANIFEST = "manifest.json"
_SHARD_RE = re.compile(r"^(?P<prefix>.+)-\d{6}\.tar$")
_PARTIAL = ".partial"


class ManifestError(ValueError):
    """Shards disagree with their folder's ``manifest.json``, or a writer was killed there."""


class ManifestWarning(UserWarning):
    """Shards read from a folder without a (recognised) ``manifest.json``: unchecked."""


def _listed(manifest: Any) -> tuple[set[str], dict[str, int]] | None:
    """(listed shard names, recorded sizes) of a manifest, or None for an unknown layout."""
    if not isinstance(manifest, dict):
        return None
    names: set[str] = set()
    sizes: dict[str, int] = {}
    known = False
    if isinstance(manifest.get("shards"), list):
        known = True
        names.update(str(n) for n in manifest["shards"])
    splits = manifest.get("splits")
    if isinstance(splits, dict):
        known = True
        for entry in splits.values():
            if not isinstance(entry, dict):
                continue
            names.update(str(n) for n in entry.get("shards") or [])
            for record in entry.get("shard_files") or []:
                if isinstance(record, dict) and "file" in record and "bytes" in record:
                    sizes[str(record["file"])] = int(record["bytes"])
    return (names, sizes) if known else None


def _prefix(name: str) -> str | None:
    match = _SHARD_RE.match(name)
    return match.group("prefix") if match else None


def _check_folder(folder: str, selected: list[str]) -> str | None:
    path = storage.join(folder, MANIFEST)
    try:
        on_store = storage.list_folder(folder)
        text = storage.read_text(path)
    except UnicodeDecodeError as exn:
        raise ManifestError(f"{path} is unreadable ({type(exn).__name__}: {exn})") from None
    except OSError as exn:
        raise ManifestError(f"cannot list {folder} ({type(exn).__name__}: {exn})") from None
    if text is None:
        partial = sorted(n for n in on_store if n.endswith(_PARTIAL))
        if partial:
            raise ManifestError(
                f"{folder} has no {MANIFEST} and holds {partial[0]}: a writer was interrupted "
                "there, so its shards may mix two runs; convert or generate it again"
            )
        return (
            f"{folder} has no {MANIFEST}: its {len(selected)} shard(s) are read unchecked "
            "(data_prep writes one last; a folder without it may hold an unfinished run)"
        )
    try:
        listing = _listed(json.loads(text))
    except ValueError as exn:
        raise ManifestError(f"{path} is unreadable ({type(exn).__name__}: {exn})") from None
    if listing is None:
        return f"{path} lists no shards in a known layout: shards read unchecked"
    names, sizes = listing
    for name in selected:
        if name not in names:
            raise ManifestError(
                f"{storage.join(folder, name)} is not listed in {path}: the folder mixes shards "
                "of different runs, or the run writing it has not finished"
            )
    prefixes = {_prefix(n) for n in selected} - {None}
    on_disk = {n for n in on_store if _prefix(n) in prefixes}
    writing = sorted(
        n for n in on_store if n.endswith(_PARTIAL) and _prefix(n[: -len(_PARTIAL)]) in prefixes
    )
    if writing:
        raise ManifestError(
            f"{storage.join(folder, writing[0])} is an unfinished shard: a writer is running or "
            f"was interrupted in {folder}, so its shards may not be those {path} lists"
        )
    for name in sorted(n for n in names if _prefix(n) in prefixes):
        if name not in on_disk:
            raise ManifestError(f"{path} lists {name}, which is missing from {folder}")
        if name in sizes and on_store[name] != sizes[name]:
            raise ManifestError(
                f"{storage.join(folder, name)} is {on_store[name]} bytes, {path} records "
                f"{sizes[name]}: the shard was replaced or truncated"
            )
    stray = sorted(on_disk - names)
    if stray:
        raise ManifestError(
            f"{storage.join(folder, stray[0])} is not listed in {path}: the folder mixes shards "
            "of different runs; delete the stray shards or write the folder again"
        )
    return None


def check_shards(shards: Sequence[str | os.PathLike]) -> list[str]:
    """Check ``shards`` against their folders' manifests (module docstring).

    Returns:
        One note per folder whose shards could not be checked (no or an unknown manifest).

    Raises:
        ManifestError: a manifest disagrees with the shards, or a folder holds a killed
            writer's leftovers.
    """
    by_folder: dict[str, list[str]] = {}
    for shard in shards:
        shard = os.fspath(shard)
        if storage.is_pipe(shard):
            by_folder.setdefault(storage.PIPE, []).append(shard)
            continue
        name = (
            os.path.basename(os.path.realpath(storage.local_path(shard)))
            if not storage.is_remote(shard)
            else shard.rsplit("/", 1)[-1]
        )
        by_folder.setdefault(storage.folder_of(shard), []).append(name)
    notes = []
    for folder, names in by_folder.items():
        if folder == storage.PIPE:
            notes.append(
                f"{len(names)} {storage.PIPE} shard(s) are read unchecked "
                "(a command's output has no folder or manifest to hold it against)"
            )
            continue
        note = _check_folder(folder, names)
        if note is not None:
            notes.append(note)
    return notes
