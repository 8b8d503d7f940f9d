"""Where a converter writes: a local folder, or a URL through fsspec (``s3://``, ``memory://``).

A local folder (a plain path or ``file://``) is written the usual way: a file goes to a
temporary name next to its final one and is renamed when complete, so no reader ever sees half
a file. On an object store a file is staged in a local folder and uploaded in one request when
complete (an object appears whole or not at all); nothing temporary is left at the URL.

Temporary names end in ``.partial``. A file that several processes may write at once (a shared
configuration, a manifest) takes a unique temporary name; a file only one process writes (a
shard, its record) takes its fixed ``<name>.partial``, which its owner deletes before it starts.
"""

from __future__ import annotations

import fnmatch
import hashlib
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import fsspec

__all__ = ["PARTIAL", "Store", "is_url"]

PARTIAL = ".partial"
_CHUNK = 1 << 22


def is_url(location: str | os.PathLike) -> bool:
    """True for ``scheme://...`` other than ``file://`` (a local path is not a URL)."""
    text = str(location)
    return "://" in text and urlparse(text).scheme not in ("", "file")


def _local_path(location: str | os.PathLike) -> Path:
    text = str(location)
    if text.startswith("file://"):
        return Path(urlparse(text).path)
    return Path(text)


class Store:
    """Files under one folder or URL prefix, addressed by relative names (``parts/x.json``).

    Args:
        location: a folder, ``file://`` folder, or an fsspec URL prefix.
        stage: local folder for files on their way to a URL (default: a temporary folder).
        storage_options: passed to fsspec (e.g. ``{"anon": False}`` for s3).
    """

    def __init__(
        self,
        location: str | os.PathLike,
        stage: str | os.PathLike | None = None,
        storage_options: dict[str, Any] | None = None,
    ) -> None:
        self.location = str(location)
        self.remote = is_url(location)
        self.local = None if self.remote else _local_path(location)
        self._stage = Path(stage) if stage is not None else None
        self._options = storage_options or {}
        # Reading goes through fsspec for a folder too (its local filesystem); writing a local
        # folder keeps the rename of a complete file.
        if self.remote:
            self._fs, self._root = fsspec.core.url_to_fs(self.location, **self._options)
        else:
            self._fs, self._root = fsspec.core.url_to_fs(str(self.local))
        self._root = self._root.rstrip("/")

    def __repr__(self) -> str:
        return f"Store({self.location!r})"

    def url(self, name: str) -> str:
        """The full path or URL of ``name`` (for messages and readers)."""
        if self.local is not None:
            return str(self.local / name)
        return f"{self.location.rstrip('/')}/{name}"

    def _remote(self, name: str) -> str:
        return f"{self._root}/{name}"

    # ---------------------------------------------------------------------------- reading

    def exists(self, name: str) -> bool:
        return bool(self._fs.isfile(self._remote(name)))

    def size(self, name: str) -> int | None:
        """Bytes of ``name``, or None if it is not there."""
        try:
            return int(self._fs.info(self._remote(name))["size"])
        except (FileNotFoundError, NotADirectoryError):
            return None

    def read_bytes(self, name: str) -> bytes:
        return bytes(self._fs.cat_file(self._remote(name)))

    def read_text(self, name: str) -> str:
        return self.read_bytes(name).decode()

    def sha256(self, name: str) -> str:
        """sha256 of ``name``'s bytes, read in chunks."""
        digest = hashlib.sha256()
        with self._fs.open(self._remote(name), "rb") as stream:
            while chunk := stream.read(_CHUNK):
                digest.update(chunk)
        return digest.hexdigest()

    def list(self, folder: str = "", pattern: str = "*") -> list[str]:
        """Sorted names (relative to the store) of the files in ``folder`` matching ``pattern``."""
        if self.local is not None:  # links followed, which fsspec's local listing does not
            base = self.local / folder
            found = [p.name for p in base.iterdir() if p.is_file()] if base.is_dir() else []
        else:
            base_remote = self._remote(folder).rstrip("/") if folder else self._root
            self._fs.invalidate_cache(base_remote)  # other machines may have written since
            try:
                entries = self._fs.ls(base_remote, detail=True)
            except FileNotFoundError:
                return []
            found = [
                e["name"].rstrip("/").rsplit("/", 1)[-1] for e in entries if e["type"] == "file"
            ]
        prefix = f"{folder.rstrip('/')}/" if folder else ""
        return sorted(prefix + n for n in found if fnmatch.fnmatchcase(n, pattern))

    # ---------------------------------------------------------------------------- writing

    def makedirs(self, folder: str = "") -> None:
        self._fs.makedirs(self._remote(folder) if folder else self._root, exist_ok=True)

    def write_bytes(self, name: str, data: bytes, shared: bool = True) -> None:
        """Write ``name`` whole. ``shared``: other processes may write it at the same time (a
        unique temporary name); otherwise its fixed ``name.partial``."""
        if self.local is not None:
            final = self.local / name
            final.parent.mkdir(parents=True, exist_ok=True)
            token = f".{os.getpid()}-{uuid.uuid4().hex[:8]}" if shared else ""
            partial = final.with_name(final.name + token + PARTIAL)
            partial.write_bytes(data)
            os.replace(partial, final)
        else:
            self._fs.pipe_file(self._remote(name), data)

    def staging_path(self, name: str) -> Path:
        """A local file to write ``name`` into before :meth:`commit`: ``name.partial`` in the
        folder itself, or in the stage folder for a URL."""
        if self.local is not None:
            final = self.local / name
            final.parent.mkdir(parents=True, exist_ok=True)
            return final.with_name(final.name + PARTIAL)
        if self._stage is None:
            self._stage = Path(tempfile.mkdtemp(prefix="data_prep-stage-"))
        folder = self._stage / uuid.uuid4().hex[:12]
        folder.mkdir(parents=True, exist_ok=True)
        return folder / (Path(name).name + PARTIAL)

    def commit(self, staged: Path, name: str) -> None:
        """Publish the complete local file ``staged`` (from :meth:`staging_path`) as ``name``."""
        if self.local is not None:
            os.replace(staged, self.local / name)
            return
        try:
            self._fs.put_file(str(staged), self._remote(name))
        finally:
            shutil.rmtree(staged.parent, ignore_errors=True)

    def remove(self, name: str) -> None:
        try:
            self._fs.rm_file(self._remote(name))
        except FileNotFoundError:
            pass
