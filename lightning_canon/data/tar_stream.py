"""Reading the members of a tar stream in order, for the training loader.

Python's :mod:`tarfile` (which ``webdataset`` reads shards with) builds a ``TarInfo`` per member
by decoding every header field through several layers of calls; with the schema's ~30 small
members per sequence that bookkeeping costs the loader's worker about as much as decoding the
images. :func:`tar_members` reads the same POSIX (ustar / pax) and GNU tar headers with one
``struct`` unpack each and yields ``(name, data)`` of the regular files, nothing else. It follows
``tarfile``'s stream mode where a shard is damaged:

- a header whose checksum fails, or a stream that ends inside a header, ends the archive
  (:class:`tarfile.ReadError` when this happens at the very first header: not a tar);
- a member whose data is cut short raises :class:`TruncatedMember` (a
  :class:`tarfile.ReadError`) and ends the archive; :func:`tar_file_expander` then reports it
  as webdataset does (twice: the member, then the shard).

A compressed stream (gzip, bzip2, xz) goes to ``tarfile`` itself, as ``mode="r|*"`` would.
:func:`tar_file_expander` is ``webdataset.tariterators.tar_file_expander`` over this reader: the
same samples, the same end-of-shard marker, the same error handler protocol.
"""

from __future__ import annotations

import re
import struct
import tarfile
from collections.abc import Callable, Iterable, Iterator
from typing import IO, Any

__all__ = ["TruncatedMember", "tar_file_expander", "tar_members"]

BLOCK = 512
_HEADER = struct.Struct("100s8s8s8s12s12s8sc100s6s2s32s32s8s8s155s12x")
_COMPRESSED = (b"\x1f\x8b", b"BZh", b"\xfd7zXZ\x00")
_REGULAR = (b"0", b"\x00", b"7")  # file, old-style file, contiguous file
_SKIP_META = re.compile(r"__[^/]*__($|/)")  # webdataset's skip_meta default


class TruncatedMember(tarfile.ReadError):
    """A member's data ends before its stated size (a cut-off shard)."""


def _number(field: bytes) -> int:
    """A numeric header field: octal text, or GNU base-256 (high bit of the first byte set)."""
    if field[:1] and field[0] & 0x80:
        value = int.from_bytes(field[1:], "big")
        return value - (1 << (8 * len(field) - 8)) if field[0] & 0x40 else value
    text = field.split(b"\x00", 1)[0].strip()
    return int(text, 8) if text else 0


def _checksum_ok(header: bytes, stored: bytes) -> bool:
    try:
        expected = _number(stored)
    except ValueError:
        return False
    unsigned = sum(header[:148]) + 256 + sum(header[156:])
    if expected == unsigned:
        return True
    signed = (
        sum(struct.unpack("148b", header[:148])) + 256 + sum(struct.unpack("356b", header[156:]))
    )
    return expected == signed


def _read(stream: IO[bytes], size: int) -> bytes:
    """``size`` bytes, fewer only at the end of the stream."""
    data = stream.read(size)
    if len(data) == size or not data:
        return data
    parts = [data]
    got = len(data)
    while got < size:
        more = stream.read(size - got)
        if not more:
            break
        parts.append(more)
        got += len(more)
    return b"".join(parts)


def _pax_records(data: bytes) -> dict[str, str]:
    """The ``length key=value\\n`` records of a pax extended header."""
    records: dict[str, str] = {}
    pos = 0
    while pos < len(data):
        space = data.index(b" ", pos)
        length = int(data[pos:space])
        if length <= 0:
            raise tarfile.ReadError("invalid pax header record")
        key, _, value = data[space + 1 : pos + length - 1].partition(b"=")
        records[key.decode("utf-8", "surrogateescape")] = value.decode("utf-8", "surrogateescape")
        pos += length
    return records


class _Prefixed:
    """A stream whose first bytes were already read: ``head`` followed by the rest."""

    def __init__(self, head: bytes, stream: IO[bytes]) -> None:
        self._head, self._stream = head, stream

    def read(self, size: int = -1) -> bytes:
        if not self._head:
            return self._stream.read(size)
        if size is None or size < 0:
            head, self._head = self._head, b""
            return head + self._stream.read()
        head, self._head = self._head[:size], self._head[size:]
        return head if len(head) == size else head + self._stream.read(size - len(head))


def tar_members(stream: IO[bytes]) -> Iterator[tuple[str, bytes]]:
    """``(name, data)`` of every regular file of a tar stream, in order.

    Raises:
        tarfile.ReadError: the stream is not a tar archive.
        TruncatedMember: a member's data is cut short.
    """
    first = _read(stream, BLOCK)
    if first.startswith(_COMPRESSED):
        with tarfile.open(fileobj=_Prefixed(first, stream), mode="r|*") as tar:
            for info in tar:
                if info.isreg():
                    yield info.name, tar.extractfile(info).read()
        return
    header, offset = first, 0
    long_name: str | None = None
    pax: dict[str, str] = {}
    while True:
        if len(header) < BLOCK or header == bytes(BLOCK):  # end of the stream or of the archive
            if offset == 0:
                raise tarfile.ReadError("empty file" if not header else "truncated header")
            return
        fields = _HEADER.unpack(header)
        if not _checksum_ok(header, fields[6]):
            if offset == 0:
                raise tarfile.ReadError("bad checksum: not a tar archive")
            return  # tarfile's stream mode stops at a damaged header
        size = int(pax["size"]) if "size" in pax else _number(fields[4])
        kind = fields[7]
        padded = -(-size // BLOCK) * BLOCK
        data = _read(stream, padded)
        if len(data) < size:
            raise TruncatedMember("unexpected end of data")
        data = data[:size]
        offset += BLOCK + padded
        if kind == b"L":  # GNU long name of the next member
            long_name = data.split(b"\x00", 1)[0].decode("utf-8", "surrogateescape")
        elif kind == b"x":  # pax header of the next member
            pax = _pax_records(data)
        elif kind != b"g":  # (a pax global header holds nothing the members need)
            name = fields[0].split(b"\x00", 1)[0].decode("utf-8", "surrogateescape")
            prefix = fields[15].split(b"\x00", 1)[0]
            if fields[9] == b"ustar\x00" and prefix:  # POSIX: the name's leading directories
                name = prefix.decode("utf-8", "surrogateescape") + "/" + name
            name = pax.get("path", long_name or name)
            long_name, pax = None, {}
            if kind in _REGULAR:
                yield name, data
        header = _read(stream, BLOCK)


def tar_file_expander(
    sources: Iterable[dict[str, Any]],
    handler: Callable[[BaseException], bool],
    select_files: Callable[[str], bool] | None = None,
) -> Iterator[dict[str, Any]]:
    """``{"fname", "data", "__url__"}`` of every member of every opened shard, ``{}`` after each.

    Args:
        sources: dicts with the shard's ``url`` and its open ``stream``.
        handler: called with any error; True skips on (the rest of that shard), False stops.
        select_files: keep only the members whose name it accepts.
    """
    for source in sources:
        url, stream = source["url"], source["stream"]
        try:
            try:
                for name, data in tar_members(stream):
                    if "/" not in name and name.startswith("__") and name.endswith("__"):
                        continue
                    if _SKIP_META.match(name) or (select_files and not select_files(name)):
                        continue
                    yield {"fname": name, "data": data, "__url__": url}
            except TruncatedMember as exn:
                # As webdataset over tarfile: reported once for the member, then once more for
                # the shard, which ends without its end marker.
                exn.args = (f"{exn.args[0]} @ {stream}",)
                handler(exn)
                raise tarfile.ReadError("unexpected end of data") from None
            yield {}
        except Exception as exn:
            exn.args = (*exn.args, stream, url)
            if handler(exn):
                continue
            break
