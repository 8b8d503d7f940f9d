"""Writing (and, for checks and previews, reading) webdataset shards of schema samples.

A shard is a plain tar ``{prefix}-{index:06d}.tar`` whose members are ``{key}.{member}`` for the
members of :mod:`lightning_canon.data.schema`. Shards are written under a temporary name
(``...tar.partial``) and renamed only once complete, so a crashed or interrupted writer never
leaves a file that looks like a valid shard. Members carry fixed metadata (mtime 0, uid/gid 0,
mode 0644), so the same samples always give byte-identical shards.

A writer owns the shard set of its prefix in its folder: when it closes, the
``{prefix}-{index:06d}.tar`` (and ``.partial``) files it did not write, left by an earlier and
larger run, are removed, so the folder holds exactly the shards the new manifest lists. Writers
that stage and publish each shard themselves (``data_prep.uco3d`` on any store) use
:func:`write_tar`, which writes the same bytes. What every writer checks first lives here too: that
its output folder can be written (:func:`out_folder_problem`) and the largest stored image side
(:data:`MAX_IMAGE_SIDE`).
"""

from __future__ import annotations

import io
import os
import re
import tarfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from lightning_canon.command_line import InputError, check_output_folder
from lightning_canon.data import schema

__all__ = [
    "MAX_IMAGE_SIDE",
    "ShardWriter",
    "check_prefix",
    "contact_sheet",
    "out_folder_problem",
    "read_shard",
    "write_tar",
]

MAX_IMAGE_SIDE = 4096  # stored crops larger than this are a typo, not a dataset

_PARTIAL_SUFFIX = ".partial"
_PREFIX_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*")


def out_folder_problem(out: str | os.PathLike) -> str | None:
    """Why ``out`` cannot be made a writable folder (``None`` when it can); nothing is created
    (:func:`lightning_canon.command_line.check_output_folder`)."""
    try:
        check_output_folder(out)
    except InputError as exn:
        return str(exn)
    return None


def check_prefix(prefix: str) -> None:
    """Raise ``ValueError`` unless ``prefix`` is a safe shard name prefix."""
    if not _PREFIX_RE.fullmatch(prefix):
        # The prefix becomes a file name in out_dir: never a path that could leave it.
        raise ValueError(f"shard prefix must match [A-Za-z0-9][A-Za-z0-9_-]*, got {prefix!r}")


def _check_key(sample: Mapping[str, Any]) -> None:
    key = str(sample["__key__"])
    if "." in key or "/" in key:
        raise ValueError(f"sample key must not contain '.' or '/': {key!r}")


def _open_tar(path: Path) -> tarfile.TarFile:
    return tarfile.open(path, "w", format=tarfile.USTAR_FORMAT)


def _add_sample(tar: tarfile.TarFile, sample: Mapping[str, Any]) -> None:
    """Members ``{key}.{member}`` with fixed metadata (USTAR, mtime 0, uid/gid 0, mode 0644)."""
    key = str(sample["__key__"])
    for name, data in sample.items():
        if name.startswith("__"):
            continue
        schema.check_member_safe(name)
        info = tarfile.TarInfo(f"{key}.{name}")
        info.size = len(data)
        info.mtime, info.mode, info.uid, info.gid = 0, 0o644, 0, 0
        info.uname = info.gname = ""
        tar.addfile(info, io.BytesIO(data))


def write_tar(path: str | os.PathLike, samples: Iterable[Mapping[str, Any]]) -> None:
    """Write ``samples`` as one tar at ``path`` (no rename, no folder bookkeeping).

    The bytes are those :class:`ShardWriter` writes for the same samples; for writers that
    stage and publish a shard themselves (e.g. to a URL store).
    """
    with _open_tar(Path(path)) as tar:
        for sample in samples:
            _check_key(sample)
            _add_sample(tar, sample)


class ShardWriter:
    """Writes samples into ``out_dir/{prefix}-{index:06d}.tar``, at most ``max_samples`` each.

    Use as a context manager; on a clean exit the last shard is finalised and the folder's other
    shards of the same prefix are removed (see :meth:`close`); on an exception the shard being
    written is deleted (the shards already finalised stay).

    Args:
        out_dir: folder to write into (created if missing).
        prefix: shard name prefix, e.g. the split name (letters, digits, ``_`` and ``-``).
        max_samples: samples per shard (the last shard may hold fewer).
    """

    def __init__(self, out_dir: str | os.PathLike, prefix: str, max_samples: int = 64) -> None:
        if max_samples < 1:
            raise ValueError(f"max_samples must be >= 1, got {max_samples}")
        check_prefix(prefix)
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.max_samples = max_samples
        self.shards: list[str] = []
        self._tar: tarfile.TarFile | None = None
        self._partial: Path | None = None
        self._count = 0

    def shard_name(self, index: int) -> str:
        return f"{self.prefix}-{index:06d}.tar"

    def write(self, sample: Mapping[str, Any]) -> None:
        """Append one sample: ``__key__`` plus member name -> bytes."""
        _check_key(sample)
        if self._tar is None or self._count >= self.max_samples:
            self._finish_shard()
            self._partial = self.out_dir / (self.shard_name(len(self.shards)) + _PARTIAL_SUFFIX)
            self._tar = _open_tar(self._partial)
            self._count = 0
        _add_sample(self._tar, sample)
        self._count += 1

    def _finish_shard(self) -> None:
        if self._tar is None:
            return
        self._tar.close()
        final = self.out_dir / self.shard_name(len(self.shards))
        os.replace(self._partial, final)
        self.shards.append(final.name)
        self._tar, self._partial = None, None

    def close(self) -> list[str]:
        """Finalise the open shard and drop stale shards of this prefix.

        Stale: a ``{prefix}-{index:06d}.tar`` or ``.tar.partial`` in the folder that this
        writer did not write (e.g. ``test-000001.tar`` of an earlier run that wrote more
        samples); readers that glob the folder would read it although no manifest lists it.

        Returns:
            The file names of all shards written.
        """
        self._finish_shard()
        stale = re.compile(rf"{re.escape(self.prefix)}-\d{{6}}\.tar({re.escape(_PARTIAL_SUFFIX)})?")
        keep = set(self.shards)
        for path in self.out_dir.iterdir():
            if stale.fullmatch(path.name) and path.name not in keep and not path.is_dir():
                path.unlink(missing_ok=True)
        return list(self.shards)

    def abort(self) -> None:
        """Drop the shard being written (finalised shards stay)."""
        if self._tar is not None:
            self._tar.close()
            Path(self._partial).unlink(missing_ok=True)
            self._tar, self._partial = None, None

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def read_shard(path: str | os.PathLike) -> Iterator[dict[str, Any]]:
    """Yield the raw samples of one shard: ``{"__key__": key, member: bytes, ...}``.

    Members are grouped by key the way webdataset does (key = name up to the first dot of the
    base name); members must be contiguous per key, as :class:`ShardWriter` writes them. Nothing
    is decoded here; pass the samples to :func:`schema.decode_sample`.
    """
    current: dict[str, Any] | None = None
    with tarfile.open(path, "r") as tar:
        for info in tar:
            if not info.isfile():
                continue
            key, _, member = info.name.partition(".")
            if current is not None and current["__key__"] != key:
                yield current
                current = None
            if current is None:
                current = {"__key__": key}
            current[member] = tar.extractfile(info).read()
    if current is not None:
        yield current


def contact_sheet(
    shard_path: str | os.PathLike,
    out_png: str | os.PathLike,
    max_sequences: int = 6,
    max_views: int = 8,
) -> Path:
    """Save a PNG grid of a shard's first sequences: one row per sequence, one column per view.

    Each cell shows the RGB view above the same view with the stored (imperfect) mask outline
    in red; rows are labelled with the category.

    Args:
        shard_path: a shard written by :class:`ShardWriter`.
        out_png: output PNG path.
        max_sequences: rows.
        max_views: columns.

    Returns:
        The PNG path.
    """
    import cv2
    from PIL import Image, ImageDraw

    rows, labels = [], []
    for i, raw in enumerate(read_shard(shard_path)):
        if i >= max_sequences:
            break
        group = schema.decode_sample(raw)
        cells = []
        for v in range(min(max_views, group.meta.num_views)):
            rgb = group.rgb[v]
            overlay = rgb.copy()
            edge = (
                cv2.morphologyEx(group.mask[v], cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
            )
            overlay[edge] = (255, 0, 0)
            cells.append(np.concatenate([rgb, overlay], axis=0))
        row = np.concatenate(cells, axis=1)
        rows.append(row)
        labels.append(f"{group.meta.category} ({group.meta.split})")
    if not rows:
        raise ValueError(f"{shard_path} holds no samples")
    width = max(r.shape[1] for r in rows)
    label_h = 12
    padded = []
    for row, label in zip(rows, labels, strict=True):
        canvas = np.full((row.shape[0] + label_h, width, 3), 255, np.uint8)
        canvas[label_h:, : row.shape[1]] = row
        img = Image.fromarray(canvas)
        ImageDraw.Draw(img).text((2, 0), label, fill=(0, 0, 0))
        padded.append(np.asarray(img))
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(padded, axis=0)).save(out)
    return out
