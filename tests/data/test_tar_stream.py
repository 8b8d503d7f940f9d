"""The loader's tar reader gives what webdataset's own reader gives, on the archives tar writes.

References: ``webdataset.tariterators.tar_file_expander`` (the format owner's reader, over
Python's ``tarfile`` in stream mode) run on the same bytes; archives written by
``webdataset.TarWriter`` and by ``tarfile`` in its ustar, GNU and pax formats (long names,
a ustar name prefix, empty and block-sized members, directories and links, which are not
yielded), gzip-compressed, cut short, and not a tar at all.
"""

from __future__ import annotations

import io
import tarfile

import pytest
import webdataset as wds

from lightning_canon.data.tar_stream import TruncatedMember, tar_file_expander, tar_members

LONG = "seq_" + "x" * 120 + "/frame.0.rgb.jpg"  # past ustar's 100-character name field


def _tar(format: int, members: list[tuple[str, bytes]], extra: bool = True) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=format) as tar:
        if extra:
            directory = tarfile.TarInfo("seq_dir")
            directory.type = tarfile.DIRTYPE
            tar.addfile(directory)
            link = tarfile.TarInfo("seq_link.txt")
            link.type, link.linkname = tarfile.SYMTYPE, "a.txt"
            tar.addfile(link)
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


MEMBERS = [
    ("s000.meta.json", b'{"num_views": 2}'),
    ("s000.empty.bin", b""),
    ("s000.block.bin", bytes(range(256)) * 2),  # exactly one block
    ("s000.big.bin", bytes(range(251)) * 9),  # over several blocks, not a multiple
    ("__meta__", b"skipped by webdataset"),
    ("a" * 90 + "/" + "b" * 60 + ".rgb.png", b"prefix"),  # ustar splits it into a prefix
    (LONG, b"long name"),
    ("s001.meta.json", "é".encode()),
]


def _reference(data: bytes) -> tuple[list, list]:
    errors: list[BaseException] = []
    source = {"url": "shard.tar", "stream": io.BytesIO(data)}
    out = list(wds.tariterators.tar_file_expander([source], handler=_record(errors)))
    return out, errors


def _ours(data: bytes) -> tuple[list, list]:
    errors: list[BaseException] = []
    source = {"url": "shard.tar", "stream": io.BytesIO(data)}
    return list(tar_file_expander([source], handler=_record(errors))), errors


def _record(errors):
    def handler(exn: BaseException) -> bool:
        errors.append(exn)
        return True

    return handler


@pytest.mark.parametrize(
    "format", [tarfile.USTAR_FORMAT, tarfile.GNU_FORMAT, tarfile.PAX_FORMAT], ids=str
)
def test_every_tar_format_reads_as_webdataset_reads_it(format):
    members = MEMBERS if format != tarfile.USTAR_FORMAT else [m for m in MEMBERS if m[0] != LONG]
    data = _tar(format, members)
    ours, errors = _ours(data)
    reference, reference_errors = _reference(data)
    assert ours == reference and not errors and not reference_errors
    assert ours[-1] == {} and len(ours) == len(members)  # "__meta__" skipped, end marker added
    assert [m["fname"] for m in ours[:-1]] == [n for n, _ in members if n != "__meta__"]


def test_webdataset_tar_writer_shards_read_the_same():
    buf = io.BytesIO()
    with wds.TarWriter(buf) as sink:
        for i in range(3):
            sink.write({"__key__": f"seq{i:03d}", "meta.json": b"{}", "K.npy": bytes(300 + i)})
    data = buf.getvalue()
    assert _ours(data) == _reference(data)
    names = [name for name, _ in tar_members(io.BytesIO(data))]
    assert names == [f"seq{i:03d}.{m}" for i in range(3) for m in ("K.npy", "meta.json")]


def test_a_compressed_shard_is_read_through_tarfile():
    import gzip

    data = gzip.compress(_tar(tarfile.PAX_FORMAT, MEMBERS))
    assert _ours(data) == _reference(data)


def test_a_shard_cut_inside_a_member_is_reported_as_webdataset_reports_it():
    data = _tar(tarfile.USTAR_FORMAT, MEMBERS[:4], extra=False)
    cut = data[: 5 * 512 + 1000]  # 3 headers, 2 data blocks, the big member's header, 1000 bytes
    ours, errors = _ours(cut)
    reference, reference_errors = _reference(cut)
    assert ours == reference and ours[-1]["fname"] == "s000.block.bin"  # no end marker
    assert len(errors) == len(reference_errors) == 2  # the member, then the shard
    assert isinstance(errors[0], TruncatedMember)
    assert all(isinstance(e, tarfile.ReadError) for e in errors + reference_errors)


def test_a_shard_cut_inside_a_header_or_damaged_after_the_first_member_just_ends():
    data = _tar(tarfile.USTAR_FORMAT, MEMBERS[:3], extra=False)
    for broken in (data[: 512 + 512 + 100], data[:1024] + b"\x01" * 512 + data[1536:]):
        ours, errors = _ours(broken)
        assert ours == _reference(broken)[0] and not errors
        assert [m["fname"] for m in ours[:-1]] == ["s000.meta.json"] and ours[-1] == {}


@pytest.mark.parametrize("data", [b"", b"not a tar archive" * 40], ids=["empty", "garbage"])
def test_what_is_not_a_tar_goes_to_the_handler_without_an_end_marker(data):
    ours, errors = _ours(data)
    reference, reference_errors = _reference(data)
    assert ours == reference == []
    assert len(errors) == len(reference_errors) == 1
    assert isinstance(errors[0], tarfile.ReadError)
