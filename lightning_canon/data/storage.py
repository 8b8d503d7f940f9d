"""Where shards live: local paths, ``file://``, fsspec URLs (``s3://``, ``gs://``, ``memory://``,
...) and webdataset's ``pipe:`` commands.

* :func:`is_remote` tells a URL served by fsspec from a local path;
* :func:`expand_pattern` turns one brace-expanded part of a shard spec into existing shards
  (a glob is expanded by the store itself: ``fs.glob`` lists the bucket);
* :func:`open_shard` opens one shard for streaming;
* :func:`folder_of` / :func:`list_folder` / :func:`read_text` give ``manifest`` what it needs to
  check a folder on any store.

Credentials are the store's own: for S3, the usual ``AWS_ACCESS_KEY_ID`` /
``AWS_SECRET_ACCESS_KEY`` / ``AWS_PROFILE`` and ``AWS_ENDPOINT_URL`` (a MinIO, Ceph or other
S3-compatible server) read by ``s3fs``/``botocore``; for GCS, ``GOOGLE_APPLICATION_CREDENTIALS``
read by ``gcsfs``. ``s3fs`` and ``gcsfs`` are not dependencies: install the one your store needs.
``gs://`` shards are read through fsspec (``gcsfs``), not webdataset's ``gsutil`` pipe.
"""

from __future__ import annotations

import glob
import os
import posixpath
from typing import IO, Any
from urllib.parse import urlparse
from urllib.request import url2pathname

__all__ = [
    "PIPE",
    "expand_pattern",
    "folder_of",
    "is_pipe",
    "is_remote",
    "join",
    "list_folder",
    "local_path",
    "open_shard",
    "read_text",
]

PIPE = "pipe:"


def is_pipe(url: str) -> bool:
    """A webdataset ``pipe:CMD`` shard: the bytes are the command's standard output."""
    return str(url).startswith(PIPE)


def _scheme(url: str) -> str:
    scheme = urlparse(str(url)).scheme
    # "C:\\data" parses as scheme "c"; a real scheme is followed by "://"
    return scheme if scheme and f"{scheme}://" in str(url) else ""


def is_remote(url: str) -> bool:
    """A URL with a scheme other than ``file``, read through fsspec."""
    return not is_pipe(url) and _scheme(url) not in ("", "file")


def local_path(url: str) -> str:
    """``file:///a/b`` -> ``/a/b``; a plain path unchanged (``~`` expanded)."""
    url = str(url)
    if _scheme(url) == "file":
        return url2pathname(urlparse(url).path)
    return os.path.expanduser(url)


def _fs(url: str) -> tuple[Any, str]:
    import fsspec

    try:
        return fsspec.core.url_to_fs(url)
    except ImportError as exn:  # e.g. s3fs or gcsfs not installed
        raise ImportError(f"cannot read {url}: {exn}") from None
    except ValueError as exn:  # an unknown protocol
        raise ValueError(f"cannot read {url}: {exn}") from None


def expand_pattern(part: str) -> list[str]:
    """Existing shards matching one (already brace-expanded) part of a shard spec, sorted.

    A ``pipe:`` command is kept as it is (it cannot be listed); a glob on a remote store is
    expanded by listing the store; a remote file that does not exist matches nothing.
    """
    if is_pipe(part):
        return [part]
    if not is_remote(part):
        path = local_path(part)
        if glob.has_magic(path):
            return sorted(glob.glob(path))
        return [path] if os.path.isfile(path) else []
    fs, path = _fs(part)
    if glob.has_magic(path):
        found = [p for p in fs.glob(path) if fs.isfile(p)]
    else:
        found = [path] if fs.isfile(path) else []
    return sorted(fs.unstrip_protocol(p) for p in found)


def open_shard(url: str) -> IO[bytes]:
    """A readable binary stream of shard ``url`` (closed by whoever reads it)."""
    if is_pipe(url):
        import webdataset as wds

        return wds.gopen(url, "rb")
    if not is_remote(url):
        return open(local_path(url), "rb")
    fs, path = _fs(url)
    # a large read-ahead block: shards are read front to back, in one pass
    return fs.open(path, "rb", block_size=8 << 20, cache_type="readahead")


def folder_of(url: str) -> str:
    """The folder (prefix) holding shard ``url``: a resolved local path, or a URL."""
    if is_remote(url):
        scheme, rest = url.split("://", 1)
        return f"{scheme}://{posixpath.dirname(rest)}"
    return os.path.dirname(os.path.realpath(local_path(url)))


def list_folder(folder: str) -> dict[str, int]:
    """Names and sizes in bytes of the files directly in ``folder`` (links followed)."""
    if not is_remote(folder):
        out = {}
        with os.scandir(folder) as entries:
            for entry in entries:
                if entry.is_file():
                    out[entry.name] = entry.stat().st_size
        return out
    fs, path = _fs(folder)
    out = {}
    for info in fs.ls(path, detail=True):
        if info.get("type") == "file":
            out[posixpath.basename(str(info["name"]).rstrip("/"))] = int(info.get("size") or 0)
    return out


def read_text(url: str) -> str | None:
    """Text of file ``url``, or None when there is no such file."""
    fs, path = _fs(url if is_remote(url) else local_path(url))
    if not fs.isfile(path):
        return None
    with fs.open(path, "rb") as f:
        return f.read().decode("utf-8")


def join(folder: str, name: str) -> str:
    """``folder/name`` for a local folder or a URL."""
    return posixpath.join(folder, name) if is_remote(folder) else os.path.join(folder, name)
