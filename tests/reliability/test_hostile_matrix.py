"""Hostile-input matrix: every command-line tool fed bad flags, hostile files, checkpoints,
configs and dataset folders, one table row per case (the pytest id is ``tool-case``).

Each row builds its inputs in a temporary folder and names the outcome a serious tool owes:

* ``USAGE``: exit code 2, exactly one non-empty line on stderr, no ``Traceback`` (the line must
  hold the given words);
* ``REFUSED``: as ``USAGE``, and the planted marker file does not exist: the foreign module was
  not imported, the pickle not unpickled, the YAML tag not run;
* ``OK``: a normal result (exit 0 or, for ``predict``, 3 = no pose), optionally with a check of
  what it wrote (a skip counted, no file outside the output folder);
* ``FAILS_LATE`` (``train.py`` only): exit 2, no ``Traceback``, the last stderr line is the
  one ``error:`` line (Lightning's own ``GPU available ...`` info lines may come before it).

Every tool is called in this process through its ``main(argv)`` (``train.py`` through
``lightning_canon.training.cli.run``, which ``train.py`` calls), with ``SystemExit`` caught.
The cases that need a model share one tiny checkpoint and one tiny synthetic dataset (module
fixtures). Run with ``python -m pytest -q tests/reliability/test_hostile_matrix.py``.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import sys
import tarfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import inference_helpers
import numpy as np
import pytest
import torch
import yaml
from PIL import Image

REPO = Path(__file__).resolve().parents[2]
DEMO = str(REPO / "configs" / "demo.yaml")

USAGE, REFUSED, OK, FAILS_LATE = "usage", "refused", "ok", "fails_late"

EVILMOD = """
import pathlib
pathlib.Path({marker!r}).write_text("imported")
import torch
from lightning.pytorch import Callback, LightningModule
class EvilNet(torch.nn.Module):
    num_vertices = None
class EvilCb(Callback):
    pass
class EvilModule(LightningModule):
    pass
"""


class Unpickled:
    """A pickle payload that creates the marker file when it is unpickled."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


# ------------------------------------------------------------------------------ the case table
@dataclass
class Env:
    """What a case builds in: its temporary folder, the shared fixtures, the marker path."""

    tmp: Path
    world: dict
    marker: Path

    def file(self, name: str, data: bytes | str = b"x") -> Path:
        path = self.tmp / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data.encode() if isinstance(data, str) else data)
        return path


@dataclass
class Case:
    tool: str
    build: Callable[[Env], list[str]]
    outcome: str
    words: tuple[str, ...] = ()
    check: Callable[[Env, dict], None] | None = None
    marks: tuple = field(default_factory=tuple)


CASES: dict[str, Case] = {}


def case(tool: str, name: str, outcome: str, *words: str, check=None, slow=False):
    """Register the decorated ``build(env) -> argv`` as the case ``tool-name``."""

    def register(build):
        key = f"{tool}-{name}"
        assert key not in CASES, key
        marks = (pytest.mark.slow,) if slow else ()
        CASES[key] = Case(tool, build, outcome, words, check, marks)
        return build

    return register


# ------------------------------------------------------------------------------- file builders
def _png(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def _png16(h: int, w: int) -> bytes:
    """A 16-bit grayscale PNG (PIL writes mode ``I;16`` as 16-bit)."""
    buf = io.BytesIO()
    Image.fromarray((np.arange(h * w).reshape(h, w) * 7 % 65535).astype(np.uint16)).save(
        buf, format="PNG"
    )
    return buf.getvalue()


def _rgb(h: int = 48, w: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def _npy(arr: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()


def _tar(path: Path, members: list[tuple[tarfile.TarInfo, bytes | None]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(path, "w", format=tarfile.GNU_FORMAT) as tar:
        for info, data in members:
            if data is not None:
                info.size = len(data)
            tar.addfile(info, io.BytesIO(data) if data is not None else None)
    return path


def _members(path: Path) -> list[tuple[tarfile.TarInfo, bytes]]:
    with tarfile.open(path) as tar:
        return [(m, tar.extractfile(m).read()) for m in tar if m.isfile()]


def _dataset(env: Env) -> Path:
    """A private copy of the shared synthetic dataset (with its manifest)."""
    return Path(shutil.copytree(env.world["data"], env.tmp / "data"))


def _edit_heldout(env: Env, edit) -> Path:
    """Copy the dataset and apply ``edit(members, key)`` to its heldout shard's member list
    (the key is the first sample's); returns the dataset folder."""
    data = _dataset(env)
    shard = data / "heldout-000000.tar"
    members = _members(shard)
    key = members[0][0].name.partition(".")[0]
    members = edit(members, key) or members
    _tar(shard, members)
    return data


def _replace(member: str, data: bytes):
    """An edit that replaces the first sample's ``member`` with ``data``."""

    def edit(members, key):
        return [
            (info, data if info.name == f"{key}.{member}" else payload) for info, payload in members
        ]

    return edit


def _edit_json_member(member: str, change):
    def edit(members, key):
        out = []
        for info, payload in members:
            if info.name == f"{key}.{member}":
                obj = json.loads(payload)
                change(obj)
                payload = json.dumps(obj).encode()  # NaN / Infinity as Python's json writes
            out.append((info, payload))
        return out

    return edit


def _add_member(name: str, data: bytes | None, kind=tarfile.REGTYPE, linkname: str = ""):
    def edit(members, key):
        info = tarfile.TarInfo(name.format(key=key))
        info.type = kind
        info.linkname = linkname
        return [*members, (info, data)]

    return edit


# -------------------------------------------------------------------------------- checkpoints
def _ckpt_dict(env: Env) -> dict:
    return torch.load(env.world["ckpt"], map_location="cpu", weights_only=True)


def _save(env: Env, name: str, obj) -> Path:
    path = env.tmp / name
    torch.save(obj, path)
    return path


def _hparams_edit(name: str, change) -> Callable[[Env], Path]:
    def build(env: Env) -> Path:
        ckpt = _ckpt_dict(env)
        change(ckpt["hyper_parameters"])
        return _save(env, f"{name}.ckpt", ckpt)

    return build


def _without(key: str) -> Callable[[Env], Path]:
    def build(env: Env) -> Path:
        ckpt = _ckpt_dict(env)
        del ckpt[key]
        return _save(env, f"no_{key}.ckpt", ckpt)

    return build


def _net(hp: dict) -> dict:
    return hp["net"]["init_args"]


def _renamed_keys(env: Env) -> Path:
    ckpt = _ckpt_dict(env)
    ckpt["state_dict"] = {f"other.{k}": v for k, v in ckpt["state_dict"].items()}
    return _save(env, "renamed.ckpt", ckpt)


def _wrong_shape(env: Env) -> Path:
    ckpt = _ckpt_dict(env)
    first = next(iter(ckpt["state_dict"]))
    ckpt["state_dict"][first] = torch.zeros(3)
    return _save(env, "wrong_shape.ckpt", ckpt)


def _state_dict_not_a_dict(env: Env) -> Path:
    ckpt = _ckpt_dict(env)
    ckpt["state_dict"] = torch.zeros(3)
    return _save(env, "tensor_state.ckpt", ckpt)


def _pickled_payload(env: Env) -> Path:
    ckpt = _ckpt_dict(env)
    ckpt["hyper_parameters"]["extra"] = Unpickled(env.marker)
    return _save(env, "pickled.ckpt", ckpt)


def _truncated(env: Env) -> Path:
    data = Path(env.world["ckpt"]).read_bytes()
    return env.file("truncated.ckpt", data[: len(data) // 2])


def _set(path: list[str], value):
    def change(hp: dict) -> None:
        node = hp
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return change


CHECKPOINTS: dict[str, tuple[Callable[[Env], Path], str, tuple[str, ...]]] = {
    "missing": (lambda env: env.tmp / "nothing.ckpt", USAGE, ("not found",)),
    "folder": (lambda env: _mkdir(env.tmp / "a_folder.ckpt"), USAGE, ("a_folder.ckpt",)),
    "zero_bytes": (lambda env: env.file("empty.ckpt", b""), USAGE, ("empty.ckpt",)),
    "random_bytes": (lambda env: env.file("rnd.ckpt", os.urandom(4096)), USAGE, ("rnd.ckpt",)),
    "truncated": (_truncated, USAGE, ("truncated.ckpt",)),
    "yaml_text": (lambda env: env.file("text.ckpt", "model: {}\n"), USAGE, ("text.ckpt",)),
    "plain_dict": (lambda env: _save(env, "plain.ckpt", {"a": torch.zeros(2)}), USAGE, ()),
    "no_state_dict": (_without("state_dict"), USAGE, ()),
    "no_hyper_parameters": (_without("hyper_parameters"), USAGE, ()),
    "state_dict_renamed_keys": (_renamed_keys, USAGE, ()),
    "state_dict_wrong_shape": (_wrong_shape, USAGE, ()),
    "state_dict_not_a_dict": (_state_dict_not_a_dict, USAGE, ()),
    "pickled_payload": (_pickled_payload, REFUSED, ("trust",)),
    "net_os_system": (_hparams_edit("os", _set(["net", "class_path"], "os.system")), REFUSED, ()),
    "backbone_foreign": (
        _hparams_edit(
            "bb", lambda hp: _net(hp).__setitem__("backbone", {"class_path": "evilmod.EvilNet"})
        ),
        REFUSED,
        ("evilmod",),
    ),
    "class_path_foreign": (
        _hparams_edit("cp", _set(["_class_path"], "evilmod.EvilModule")),
        REFUSED,
        ("evilmod",),
    ),
    "instantiator_foreign": (
        _hparams_edit("inst", _set(["_instantiator"], "subprocess.call")),
        REFUSED,
        ("subprocess",),
    ),
    "foreign_name_in_a_plain_field": (
        _hparams_edit("field", _set(["readout"], "evilmod.EvilNet")),
        REFUSED,
        ("evilmod",),
    ),
    "foreign_name_in_a_list": (
        _hparams_edit("lst", _set(["extra_callbacks"], [{"class_path": "evilmod.EvilCb"}])),
        REFUSED,
        ("evilmod",),
    ),
}


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


# ================================================================================== predict
def _image(env: Env, name: str = "a.png", data: bytes | None = None) -> Path:
    return env.file(name, _png(_rgb()) if data is None else data)


def _predict(env: Env, *extra: str, image: Path | None = None, ckpt=None) -> list[str]:
    image = image or _image(env)
    ckpt = ckpt or env.world["ckpt"]
    return ["--ckpt", str(ckpt), str(image), "--out", str(env.tmp / "out"), *extra]


def _register_predict() -> None:
    flags = {
        "crop_size_zero": (["--crop-size", "0"], ("--crop-size",)),
        "crop_size_negative": (["--crop-size", "-32"], ("--crop-size",)),
        "crop_size_huge": (["--crop-size", str(10**9)], ("--crop-size",)),
        "crop_size_not_int": (["--crop-size", "abc"], ("--crop-size",)),
        "crop_size_float": (["--crop-size", "32.5"], ("--crop-size",)),
        "max_pixels_zero": (["--max-pixels", "0"], ("--max-pixels",)),
        "max_pixels_negative": (["--max-pixels", "-1"], ("--max-pixels",)),
        "readout_unknown": (["--readout", "bogus"], ("--readout",)),
        "device_bogus": (["--device", "bogus"], ("bogus",)),
        "unknown_flag": (["--bogus"], ("--bogus",)),
        "K_nan": (["--K", "nan,40,16,16"], ("--K",)),
        "K_inf": (["--K", "inf,40,16,16"], ("--K",)),
        "K_zero_focal": (["--K", "0,0,16,16"], ("--K",)),
        "K_three_numbers": (["--K", "40,40,16"], ("--K",)),
        "bbox_nan": (["--bbox", "nan,0,10,10"], ("bbox",)),
        "bbox_words": (["--bbox", "a,b,c,d"], ("bbox",)),
    }
    for name, (extra, words) in flags.items():
        case("predict", name, USAGE, *words)(lambda env, extra=extra: _predict(env, *extra))

    for name, extra in {
        "bbox_huge_is_clipped": ["--bbox", "0,0,1e308,1e308"],
        "bbox_partly_outside_is_clipped": ["--bbox=-10,-10,30,30"],
    }.items():
        case("predict", name, OK, check=lambda env, result: _pose_written(env, result))(
            lambda env, extra=extra: _predict(env, *extra)
        )
    case("predict", "no_arguments", USAGE, "required")(lambda env: [])
    case("predict", "image_missing", USAGE, "not found")(
        lambda env: _predict(env, image=env.tmp / "nothing.png")
    )
    case("predict", "image_dangling_symlink", USAGE, "not found")(
        lambda env: _predict(env, image=_symlink(env.tmp / "link.png", env.tmp / "gone.png"))
    )
    case("predict", "image_is_text", USAGE, "not a readable image")(
        lambda env: _predict(env, image=env.file("text.png", "hello, not a PNG\n"))
    )
    case("predict", "image_zero_bytes", USAGE, "empty")(
        lambda env: _predict(env, image=env.file("empty.png", b""))
    )
    case("predict", "image_1x1", USAGE, "too small")(
        lambda env: _predict(env, image=_image(env, "one.png", _png(_rgb(1, 1))))
    )
    case("predict", "image_truncated", USAGE, "a.png")(
        lambda env: _predict(env, image=_image(env, "a.png", _png(_rgb())[:200]))
    )
    case("predict", "image_is_a_tar", USAGE, "not a readable image")(
        lambda env: _predict(env, image=_tar(env.tmp / "t.png", []))
    )
    case("predict", "folder_without_images", USAGE)(
        lambda env: _predict(env, image=_mkdir(env.tmp / "empty_folder"))
    )
    case("predict", "out_is_a_file", USAGE, "--out")(
        lambda env: [
            "--ckpt",
            str(env.world["ckpt"]),
            str(_image(env)),
            "--out",
            str(env.file("out_file", "keep")),
        ]
    )
    case("predict", "out_under_a_file", USAGE, "--out")(
        lambda env: [
            "--ckpt",
            str(env.world["ckpt"]),
            str(_image(env)),
            "--out",
            str(env.file("out_file", "keep") / "sub"),
        ]
    )
    case("predict", "out_in_proc", USAGE, "--out")(
        lambda env: [
            "--ckpt",
            str(env.world["ckpt"]),
            str(_image(env)),
            "--out",
            "/proc/lightning_canon_out",
        ]
    )

    for name, data in {
        "image_16_bit": lambda: _png16(48, 64),
        "image_rgba": lambda: _png(np.dstack([_rgb(), np.full((48, 64), 255, np.uint8)])),
        "image_grayscale": lambda: _png(_rgb()[..., 0]),
        "image_png_named_jpg": lambda: _png(_rgb()),
    }.items():
        suffix = "jpg" if name.endswith("jpg") else "png"
        case("predict", name, OK, check=_pose_written)(
            lambda env, data=data, suffix=suffix: _predict(
                env, image=_image(env, f"x.{suffix}", data())
            )
        )

    def one_bad_in_a_folder(env: Env) -> list[str]:
        folder = _mkdir(env.tmp / "images")
        _image(env, "images/good.png")
        env.file("images/bad.png", "not an image")
        return _predict(env, image=folder)

    def good_one_written(env: Env, result: dict) -> None:
        assert result["code"] == 2 and "bad.png" in result["err"], result
        assert (env.tmp / "out" / "good.pose.json").is_file()

    case("predict", "folder_with_one_bad_image", OK, check=good_one_written)(one_bad_in_a_folder)

    for name, (build, outcome, words) in CHECKPOINTS.items():
        case("predict", f"ckpt_{name}", outcome, *words)(
            lambda env, build=build: _predict(env, ckpt=build(env))
        )


def _pose_written(env: Env, result: dict) -> None:
    """A normal result: exit 0 (pose) or 3 (no pose, reported), and the pose file written."""
    assert result["code"] in (0, 3), result
    assert list((env.tmp / "out").glob("*.pose.json")), result


def _symlink(link: Path, target: Path) -> Path:
    link.symlink_to(target)
    return link


# ================================================================================= evaluate
def _evaluate(env: Env, data: Path | str, *extra: str, ckpt=None) -> list[str]:
    ckpt = ckpt or env.world["ckpt"]
    out = env.tmp / "report"
    return ["--ckpt", str(ckpt), "--data", str(data), "--out", str(out), "--no-progress", *extra]


def _skipped(total: int, kind: str | None = None, stray: bool = False):
    """A check: the report counts ``total`` skipped evaluation samples (of ``kind``); the
    others are scored (all heldout samples when the skipped one is a ``stray`` extra key)."""

    def check(env: Env, result: dict) -> None:
        assert result["code"] == 0, result
        report = _report(env, result)
        skipped = report["skipped"]["evaluation"]
        assert skipped["total"] == total, skipped
        if kind is not None:
            assert skipped["by_kind"].get(kind) == total, skipped
        expected = env.world["heldout"] - (0 if stray else total)
        assert report["num_images"] == expected, report["num_images"]
        _nothing_escaped(env)

    return check


def _report(env: Env, result: dict) -> dict:
    """``summary.json`` of an evaluate run, or what the reader printed."""
    if result["tool"] == "reader":
        return json.loads(result["out"].strip().splitlines()[-1])
    return json.loads((env.tmp / "report" / "summary.json").read_text())


def _nothing_escaped(env: Env) -> None:
    """No file was written next to the case folder (path-traversal members)."""
    assert not (env.tmp.parent / "evil.json").exists()
    assert not (env.tmp / "evil.json").exists()


def _register_evaluate() -> None:
    flags = {
        "limit_zero": ["--limit", "0"],
        "limit_negative": ["--limit", "-3"],
        "limit_not_int": ["--limit", "many"],
        "batch_size_zero": ["--batch-size", "0"],
        "num_workers_negative": ["--num-workers", "-1"],
        "mapping_limit_zero": ["--mapping-limit", "0"],
        "crop_size_zero": ["--crop-size", "0"],
        "readout_unknown": ["--readout", "bogus"],
        "split_unknown": ["--split", "bogus"],
        "mask_threshold_above_one": ["--mask-threshold", "2"],
        "mask_threshold_nan": ["--mask-threshold", "nan"],
        "device_bogus": ["--device", "bogus"],
        "unknown_flag": ["--bogus"],
    }
    for name, extra in flags.items():
        case("evaluate", name, USAGE)(
            lambda env, extra=extra: _evaluate(env, env.world["data"], *extra)
        )
    case("evaluate", "no_arguments", USAGE, "required")(lambda env: [])
    case("evaluate", "data_missing", USAGE, "--data")(
        lambda env: _evaluate(env, env.tmp / "nothing")
    )
    case("evaluate", "data_empty_folder", USAGE, "--data")(
        lambda env: _evaluate(env, _mkdir(env.tmp / "empty"))
    )
    case("evaluate", "data_a_text_file", USAGE, "notes.txt")(
        lambda env: _evaluate(env, env.file("notes.txt", "hi"))
    )
    case("evaluate", "mapping_from_missing", USAGE, "--mapping-from")(
        lambda env: _evaluate(env, env.world["data"], "--mapping-from", str(env.tmp / "nothing"))
    )
    case("evaluate", "out_is_a_file", USAGE, "--out")(
        lambda env: [
            *_evaluate(env, env.world["data"])[:-3],
            "--out",
            str(env.file("out_file", "keep")),
            "--no-progress",
        ]
    )
    case("evaluate", "out_in_proc", USAGE, "--out")(
        lambda env: [
            *_evaluate(env, env.world["data"])[:-3],
            "--out",
            "/proc/lightning_canon_report",
            "--no-progress",
        ]
    )
    for name in (
        "missing",
        "folder",
        "zero_bytes",
        "truncated",
        "pickled_payload",
        "net_os_system",
        "backbone_foreign",
        "state_dict_renamed_keys",
    ):
        build, outcome, words = CHECKPOINTS[name]
        case("evaluate", f"ckpt_{name}", outcome, *words)(
            lambda env, build=build: _evaluate(env, env.world["data"], ckpt=build(env))
        )

    # ---- dataset folders and manifests
    def stray_shard(env: Env) -> list[str]:
        data = _dataset(env)
        shutil.copy(data / "heldout-000000.tar", data / "heldout-000009.tar")
        return _evaluate(env, data)

    def listed_but_missing(env: Env) -> list[str]:
        data = _dataset(env)
        manifest = json.loads((data / "manifest.json").read_text())
        manifest["splits"]["heldout"]["shards"].append("heldout-000001.tar")
        (data / "manifest.json").write_text(json.dumps(manifest))
        return _evaluate(env, data)

    def partial_leftover(env: Env) -> list[str]:
        data = _dataset(env)
        (data / "heldout-000001.tar.partial").write_bytes(b"")
        return _evaluate(env, data)

    def manifest_edit(content: bytes):
        def build(env: Env) -> list[str]:
            data = _dataset(env)
            (data / "manifest.json").write_bytes(content)
            return _evaluate(env, data)

        return build

    case("evaluate", "stray_shard", USAGE, "not listed")(stray_shard)
    case("evaluate", "manifest_lists_a_missing_shard", USAGE, "missing")(listed_but_missing)
    case("evaluate", "partial_leftover", USAGE, "partial")(partial_leftover)
    case("evaluate", "manifest_not_utf8", USAGE, "manifest.json")(manifest_edit(b"\xff\xfe{\x00"))
    case("evaluate", "manifest_zero_bytes", USAGE, "manifest.json")(manifest_edit(b""))
    case("evaluate", "manifest_truncated", USAGE, "manifest.json")(manifest_edit(b'{"splits": '))

    def no_manifest(env: Env) -> list[str]:
        data = _dataset(env)
        (data / "manifest.json").unlink()
        return _evaluate(env, data)

    def warned(env: Env, result: dict) -> None:
        _skipped(0)(env, result)
        assert "WARNING" in result["err"] and "manifest" in result["err"], result["err"]

    case("evaluate", "no_manifest", OK, check=warned)(no_manifest)

    # ---- hostile shards (refused before the model loads)
    pickle_payload = b"\x80\x04\x95\x00\x00\x00\x00\x00\x00\x00\x00."
    for name, edit, words in (
        ("pickle_member", _add_member("{key}.extra.pickle", pickle_payload), ("pickle",)),
        ("pyd_member", _add_member("{key}.x.pyd", b"MZ"), ("pyd",)),
        ("pickle_in_a_view", _add_member("{key}.07.rgb.pkl", pickle_payload), ("pkl",)),
    ):
        case("evaluate", f"shard_{name}", USAGE, *words)(
            lambda env, edit=edit: _evaluate(env, _edit_heldout(env, edit))
        )

    # ---- unreadable shards: skipped and counted, the rest scored
    def shard_bytes(make):
        def build(env: Env) -> list[str]:
            data = _dataset(env)
            shard = data / "heldout-000000.tar"
            shard.write_bytes(make(shard.read_bytes()))
            return _evaluate(env, data)

        return build

    for name, make in {
        "tar_not_a_tar": lambda b: os.urandom(len(b)),
        "tar_zero_bytes": lambda b: b"",
        "tar_truncated_mid_member": lambda b: b[: len(b) // 2],
        "tar_gzip_garbage": lambda b: b"\x1f\x8b" + os.urandom(300),
    }.items():
        case("evaluate", name, OK, check=_unreadable_or_empty)(shard_bytes(make))

    # ---- hostile members: each sample skipped and counted by kind, the other scored
    malformed = _skipped(1, "malformed")
    non_finite = _skipped(1, "non_finite")
    members = {
        "gt_nan": (
            _edit_json_member(
                "gt.json", lambda g: g["R_cam_obj"][0][0].__setitem__(0, float("nan"))
            ),
            non_finite,
        ),
        "gt_infinity": (
            _edit_json_member(
                "gt.json", lambda g: g["R_cam_obj"][0][0].__setitem__(0, float("inf"))
            ),
            non_finite,
        ),
        "gt_huge_number": (
            _replace_text("gt.json", lambda t: t.replace("[[[", "[[[1e999, ", 1)),
            None,
        ),
        "gt_not_utf8": (_replace("gt.json", b"\xff\xfe\x00{"), malformed),
        "gt_zero_bytes": (_replace("gt.json", b""), malformed),
        "gt_not_an_object": (_replace("gt.json", b"[1, 2, 3]"), malformed),
        "gt_unknown_symmetry": (
            _edit_json_member("gt.json", lambda g: g.__setitem__("symmetry", 3)),
            malformed,
        ),
        "meta_huge_num_views": (
            _edit_json_member("meta.json", lambda m: m.__setitem__("num_views", 10**12)),
            malformed,
        ),
        "meta_num_views_string": (
            _edit_json_member("meta.json", lambda m: m.__setitem__("num_views", "1")),
            malformed,
        ),
        "meta_huge_image_size": (
            _edit_json_member("meta.json", lambda m: m.__setitem__("image_size", [10**9, 10**9])),
            malformed,
        ),
        "meta_nan_scale": (
            _edit_json_member("meta.json", lambda m: m.__setitem__("scale", float("nan"))),
            non_finite,
        ),
        "meta_negative_scale": (
            _edit_json_member("meta.json", lambda m: m.__setitem__("scale", -1.0)),
            malformed,
        ),
        "meta_not_utf8": (_replace("meta.json", b'{"num_views": \xff}'), malformed),
        "meta_deeply_nested": (_replace("meta.json", b"[" * 100000 + b"]" * 100000), malformed),
        "K_wrong_shape": (_replace("k.npy", _npy(np.eye(3, dtype=np.float32))), malformed),
        "K_object_dtype": (
            _replace("k.npy", _npy(np.array([[None]], dtype=object), True)),
            malformed,
        ),
        "K_complex_dtype": (_replace("k.npy", _npy(np.ones((1, 3, 3), np.complex64))), malformed),
        "K_strings": (_replace("k.npy", _npy(np.full((1, 3, 3), "a"))), malformed),
        "K_nan": (_replace("k.npy", _npy(np.full((1, 3, 3), np.nan, np.float32))), non_finite),
        "K_not_npy": (_replace("k.npy", b"\x93NUMPY garbage"), malformed),
        "rgb_not_an_image": (_replace("00.rgb.jpg", b"this is not a jpeg"), malformed),
        "rgb_zero_bytes": (_replace("00.rgb.jpg", b""), malformed),
        "rgb_1x1": (_replace("00.rgb.jpg", _png(_rgb(1, 1))), malformed),
        "mask_wrong_size": (_replace("00.mask.png", _png(np.zeros((5, 7), np.uint8))), malformed),
        "member_missing": (_drop("k.npy"), malformed),
    }
    for name, (edit, check) in members.items():
        if check is None:  # json turns 1e999 into inf: a non-finite value, or a bad shape
            check = _skipped(1)
        _member_case(name, edit, check)

    # formats a decoder may convert: the sample is scored, or skipped and counted; never lost
    for name, data in {
        "rgb_16_bit_png": lambda: _png16(32, 32),
        "rgb_rgba_png": lambda: _png(np.dstack([_rgb(32, 32), np.full((32, 32), 255, np.uint8)])),
        "rgb_grayscale_png": lambda: _png(_rgb(32, 32)[..., 0]),
        "mask_rgba_png": lambda: _png(np.zeros((32, 32, 4), np.uint8)),
    }.items():
        member = "00.mask.png" if name.startswith("mask") else "00.rgb.jpg"
        _member_case(
            name,
            lambda m, k, member=member, data=data: _replace(member, data())(m, k),
            _scored_or_counted,
        )

    # names and links a tar can carry: read as data only, nothing written outside; a member
    # of a key of its own is one more (malformed) sample, counted
    for name, edit in {
        "path_traversal_member": _add_member("../evil.json", b"{}"),
        "absolute_path_member": _add_member(f"/tmp/lc_hostile_{os.getpid()}_evil.json", b"{}"),
    }.items():
        _member_case(name, edit, _skipped(1, "malformed", stray=True))
    for name, edit in {
        "symlink_member_to_etc_passwd": _add_member(
            "{key}.extra.json", None, tarfile.SYMTYPE, "/etc/passwd"
        ),
        "hardlink_member": _add_member("{key}.extra.json", None, tarfile.LNKTYPE, "../evil.json"),
        "device_member": _add_member("{key}.dev.json", None, tarfile.CHRTYPE),
        "directory_member": _add_member("{key}.dir.json", None, tarfile.DIRTYPE),
    }.items():
        _member_case(name, edit, _scored_or_counted)

    def gt_replaced_by_symlink(members, key):
        out = []
        for info, payload in members:
            if info.name == f"{key}.gt.json":
                info = tarfile.TarInfo(info.name)
                info.type, info.linkname, payload = tarfile.SYMTYPE, "/etc/passwd", None
            out.append((info, payload))
        return out

    _member_case("gt_member_is_a_symlink", gt_replaced_by_symlink, _skipped(1, "malformed"))


# The hostile members run through the shared reader (the evaluation loader of
# ``SequenceGroupDataModule``, which evaluate, validation and the mapping set use: about 50 ms a
# case); these also run end to end through ``python -m lightning_canon.evaluate``.
END_TO_END = {
    "gt_nan",
    "gt_not_utf8",
    "meta_huge_num_views",
    "K_object_dtype",
    "rgb_not_an_image",
    "rgb_16_bit_png",
    "path_traversal_member",
    "symlink_member_to_etc_passwd",
}


def _member_case(name: str, edit, check) -> None:
    case("reader", name, OK, check=check)(lambda env: [str(_edit_heldout(env, edit))])
    if name in END_TO_END:
        case("evaluate", f"member_{name}", OK, check=check)(
            lambda env: _evaluate(env, _edit_heldout(env, edit))
        )


def read_main(argv: list[str]) -> int:
    """The ``reader`` tool: every heldout group of the folder ``argv[0]`` through the
    evaluation loader; prints ``{"num_images", "skipped": {"total", "by_kind"}}``."""
    from lightning_canon.data.datamodule import SequenceGroupDataModule

    shards = ",".join(str(p) for p in sorted(Path(argv[0]).glob("heldout-*.tar")))
    dm = SequenceGroupDataModule(
        train_shards=shards, groups_per_batch=8, crop_size=32, num_workers=0
    )
    images = 0
    for batch in dm.eval_dataloader(shards, with_ground_truth=True, views="all"):
        images += int(batch["image"].shape[0] * batch["image"].shape[1])
    counter = dm.skip_counter
    skipped = {"total": counter.value, "by_kind": {k: v for k, v in counter.by_kind.items() if v}}
    print(json.dumps({"num_images": images, "skipped": {"evaluation": skipped}}))
    return 0


def _replace_text(member: str, change):
    def edit(members, key):
        return [
            (info, change(payload.decode()).encode() if info.name == f"{key}.{member}" else payload)
            for info, payload in members
        ]

    return edit


def _drop(member: str):
    def edit(members, key):
        return [(i, p) for i, p in members if i.name != f"{key}.{member}"]

    return edit


def _unreadable_or_empty(env: Env, result: dict) -> None:
    """An unreadable heldout shard: exit 0 with its samples counted as skipped, or exit 2 (one
    line naming the skip) when nothing is left to score; never a traceback or a silent zero."""
    if result["code"] == 2:
        assert result["lines"] == 1 and "skipped" in result["last"], result
        return
    assert result["code"] == 0, result
    report = json.loads((env.tmp / "report" / "summary.json").read_text())
    assert report["skipped"]["evaluation"]["total"] >= 1, report["skipped"]


def _scored_or_counted(env: Env, result: dict) -> None:
    """Exit 0; every heldout sample is scored or counted as skipped (none silently lost)."""
    assert result["code"] == 0, result
    report = _report(env, result)
    skipped = report["skipped"]["evaluation"]["total"]
    assert report["num_images"] + skipped == env.world["heldout"], (report["num_images"], skipped)
    _nothing_escaped(env)
    assert not Path(f"/tmp/lc_hostile_{os.getpid()}_evil.json").exists()


# ==================================================================================== train.py
def _train_yaml(env: Env, content, name: str = "hostile.yaml") -> str:
    path = env.tmp / name
    path.write_text(content if isinstance(content, str) else yaml.safe_dump(content))
    return str(path)


def _tiny_fit(env: Env, data: str, *extra: str) -> list[str]:
    """``fit`` on demo.yaml with a tiny net, no loggers or callbacks and ``data`` as the only
    shard pattern."""
    from training_helpers import tiny_model_override

    override = {"model": tiny_model_override(mesh_depth=1)}
    args = ["fit", "--config", DEMO, "--config", _train_yaml(env, override, "tiny.yaml")]
    args += ["--trainer.logger=false", "--trainer.callbacks=null", "--trainer.max_steps=1"]
    args += [f"--trainer.default_root_dir={env.tmp / 'run'}"]
    args += [f"--data.init_args.train_shards={data}", "--data.init_args.num_workers=0"]
    for name in ("val_shards", "mapping_shards", "heldout_shards", "synthetic"):
        args += [f"--data.init_args.{name}=null"]
    return [*args, *extra]


def _train_parse(env: Env, *extra: str) -> list[str]:
    """``validate --print_config`` parses (and imports) everything and stops before a run."""
    return ["validate", "--config", DEMO, *extra, "--print_config"]


def _register_train() -> None:
    parse_fail = {
        "unknown_key": ["--trainer.bogus=1"],
        "max_steps_not_int": ["--trainer.max_steps=abc"],
        "max_steps_float": ["--trainer.max_steps=1.5"],
        "precision_unknown": ["--trainer.precision=bogus"],
        "config_missing": ["--config", "/nonexistent/x.yaml"],
        "model_os_system": ["--model", "os.system"],
        "net_builtins_eval": ["--model.init_args.net.class_path", "builtins.eval"],
        "data_subprocess": ["--data", "subprocess.call"],
        "callback_os_system": ["--trainer.callbacks+=os.system"],
        "lambda_callback_short_name": ["--trainer.callbacks+=LambdaCallback"],
        "unknown_subcommand_flag": ["--bogus"],
    }
    for name, extra in parse_fail.items():
        case("train", name, USAGE)(lambda env, extra=extra: _train_parse(env, *extra))
    case("train", "unknown_subcommand", USAGE)(lambda env: ["bogus"])

    def config(content, *words, outcome=USAGE):
        def register(name):
            case("train", name, outcome, *words)(
                lambda env: _train_parse(env, "--config", _train_yaml(env, _fill(content, env)))
            )

        return register

    config('!!python/object/apply:os.system ["touch {marker}"]\n', outcome=REFUSED)(
        "config_python_tag"
    )
    config('seed_everything: !!python/name:os.system ""\n', outcome=REFUSED)("config_python_name")
    config(
        {
            "trainer": {
                "callbacks": [
                    {
                        "class_path": "lightning.pytorch.callbacks.LambdaCallback",
                        "init_args": {"setup": "os.system"},
                    }
                ]
            }
        },
        outcome=REFUSED,
    )("config_lambda_callback")
    config({"model": {"init_args": {"net": "evilmod.EvilNet"}}}, "evilmod", outcome=REFUSED)(
        "config_foreign_net"
    )
    config(
        {"trainer": {"callbacks": [{"class_path": "evilmod.EvilCb"}]}}, "evilmod", outcome=REFUSED
    )("config_foreign_callback")
    config({"model": {"class_path": "os.system"}}, outcome=REFUSED)("config_class_path_os_system")
    config(
        {
            "data": {
                "init_args": {
                    "train_shards": '${eval:\'__import__("os").system("touch {marker}")\'}'
                }
            }
        },
        "eval",
        outcome=REFUSED,
    )("config_eval_interpolation")
    config({"trainer": {"max_steps": "many"}})("config_wrong_type")
    config({"trainer": {"no_such_option": 1}})("config_unknown_key")
    config("trainer: [unclosed\n")("config_broken_yaml")
    config("- 1\n- 2\n")("config_is_a_list")
    case("train", "config_not_utf8", USAGE)(
        lambda env: _train_parse(env, "--config", str(env.file("bad.yaml", b"trainer: \xff\xfe\n")))
    )
    case("train", "config_is_a_folder", USAGE)(
        lambda env: _train_parse(env, "--config", str(_mkdir(env.tmp / "cfg.yaml")))
    )

    def outside_root_allowed(env: Env, result: dict) -> None:
        assert result["code"] == 0, result
        assert "/scratch_elsewhere/runs" in result["out"], result["out"][-500:]

    case("train", "default_root_dir_outside_the_working_folder", OK, check=outside_root_allowed)(
        lambda env: _train_parse(env, "--trainer.default_root_dir=/scratch_elsewhere/runs")
    )

    for name in ("random_bytes", "truncated", "folder", "pickled_payload", "net_os_system"):
        build, outcome, words = CHECKPOINTS[name]
        case("train", f"ckpt_path_{name}", outcome)(
            lambda env, build=build: [
                "validate",
                "--config",
                DEMO,
                f"--ckpt_path={build(env)}",
                "--data.init_args.synthetic=null",
            ]
        )

    # found once the run starts (model and trainer built, before a step): one error line, exit 2
    case("train", "shard_pattern_matches_nothing", FAILS_LATE, "train_shards")(
        lambda env: _tiny_fit(env, str(env.tmp / "nothing" / "train-*.tar"))
    )

    def stray(env: Env) -> list[str]:
        data = _dataset(env)
        shutil.copy(data / "train-000000.tar", data / "train-000009.tar")
        return _tiny_fit(env, f"{data}/train-*.tar")

    case("train", "stray_shard", FAILS_LATE, "not listed")(stray)

    def missing(env: Env) -> list[str]:
        data = _dataset(env)
        return _tiny_fit(env, f"{data}/train-000000.tar,{data}/train-000005.tar")

    case("train", "a_named_shard_is_missing", FAILS_LATE, "train-000005")(missing)

    def bad_weights(env: Env) -> list[str]:
        weights = env.file("weights.pth", os.urandom(2048))
        backbone = {
            "class_path": "lightning_canon.models.DINOv3Backbone",
            "init_args": {"weights": str(weights)},
        }
        return _tiny_fit(
            env, "x.tar", f"--model.init_args.net.init_args.backbone={json.dumps(backbone)}"
        )

    case("train", "backbone_weights_not_a_weights_file", FAILS_LATE, "weights")(bad_weights)


def _fill(content, env: Env):
    if isinstance(content, str):
        return content.replace("{marker}", str(env.marker))
    return json.loads(json.dumps(content).replace("{marker}", str(env.marker)))


# ======================================================================================= sweep
def _sweep(env: Env, *extra: str, base: str | None = None, grid: str | None = None) -> list[str]:
    base = base or str(REPO / "configs" / "study.yaml")
    grid = grid or str(REPO / "configs" / "ablations")
    return ["--base", base, "--grid", grid, "--out", str(env.tmp / "sweep"), "--dry-run", *extra]


def _register_sweep() -> None:
    for name, extra in {
        "max_steps_zero": ["--max-steps", "0"],
        "max_steps_negative": ["--max-steps", "-5"],
        "max_steps_not_int": ["--max-steps", "abc"],
        "rows_unknown": ["--rows", "bogus"],
        "override_missing": ["--override", "/nonexistent.yaml"],
        "unknown_flag": ["--bogus"],
    }.items():
        case("sweep", name, USAGE)(lambda env, extra=extra: _sweep(env, *extra))
    case("sweep", "no_arguments", USAGE, "required")(lambda env: [])
    case("sweep", "base_missing", USAGE, "--base")(
        lambda env: _sweep(env, base="/nonexistent.yaml")
    )
    case("sweep", "base_is_a_folder", USAGE, "--base")(lambda env: _sweep(env, base=str(env.tmp)))
    case("sweep", "grid_missing", USAGE, "not a folder")(
        lambda env: _sweep(env, grid="/nonexistent")
    )
    case("sweep", "grid_is_a_file", USAGE, "not a folder")(
        lambda env: _sweep(env, grid=str(env.file("grid.yaml", "a: 1\n")))
    )

    def grid_with(content: bytes):
        def build(env: Env) -> list[str]:
            grid = _mkdir(env.tmp / "grid")
            (grid / "bad.yaml").write_bytes(content)
            return _sweep(env, grid=str(grid))

        return build

    case("sweep", "grid_diff_python_tag", REFUSED)(
        lambda env: grid_with(
            f"a: !!python/object/apply:os.system ['touch {env.marker}']\n".encode()
        )(env)
    )
    case("sweep", "grid_diff_not_utf8", USAGE)(grid_with(b"trainer: \xff\xfe\n"))
    case("sweep", "grid_diff_broken_yaml", USAGE)(grid_with(b"trainer: [unclosed\n"))
    case("sweep", "grid_diff_is_a_list", USAGE)(grid_with(b"- 1\n"))
    case("sweep", "dry_run_of_the_shipped_study", OK)(lambda env: _sweep(env))


# ============================================================================ data_prep.synthetic
def _synthetic(env: Env, *extra: str, out: Path | str | None = None) -> list[str]:
    out = out or env.tmp / "synth"
    return [
        "--out",
        str(out),
        "--sequences",
        "2",
        "--frames-per-sequence",
        "1",
        "--image-size",
        "16",
        "--no-progress",
        *extra,
    ]


def _register_synthetic() -> None:
    for name, extra in {
        "sequences_zero": ["--sequences", "0"],
        "sequences_negative": ["--sequences", "-4"],
        "sequences_not_int": ["--sequences", "four"],
        "frames_zero": ["--frames-per-sequence", "0"],
        "image_size_tiny": ["--image-size", "4"],
        "image_size_huge": ["--image-size", str(10**6)],
        "shard_size_zero": ["--shard-size", "0"],
        "workers_zero": ["--workers", "0"],
        "val_fraction_above_one": ["--val-fraction", "1.5"],
        "val_fraction_nan": ["--val-fraction", "nan"],
        "category_unknown": ["--categories", "dragon"],
        "heldout_category_unknown": ["--heldout-categories", "../etc"],
        "unknown_flag": ["--bogus"],
    }.items():
        case("synthetic", name, USAGE)(lambda env, extra=extra: _synthetic(env, *extra))
    case("synthetic", "no_arguments", USAGE, "--out")(lambda env: [])
    case("synthetic", "out_is_a_file", USAGE, "--out")(
        lambda env: _synthetic(env, out=env.file("out_file", "keep"))
    )
    case("synthetic", "out_under_a_file", USAGE, "--out")(
        lambda env: _synthetic(env, out=env.file("out_file", "keep") / "sub")
    )
    case("synthetic", "out_in_proc", USAGE, "--out")(
        lambda env: _synthetic(env, out="/proc/lightning_canon_synth")
    )


# ========================================================================== data_prep.benchmarks
def _objectron_root(env: Env, header: list[str], rows: list[list[str]], raw: bytes | None = None):
    root = _mkdir(env.tmp / "objectron_root")
    crops = _mkdir(root / "test_crop")
    if raw is not None:
        (root / "objectron_meta.csv").write_bytes(raw)
    else:
        with open(root / "objectron_meta.csv", "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(header)
            writer.writerows(rows)
    for row in rows:
        (crops / f"{row[0]}.jpg").write_bytes(_jpeg())
    return root


def _jpeg() -> bytes:
    buf = io.BytesIO()
    Image.fromarray(_rgb(40, 40)).save(buf, format="JPEG")
    return buf.getvalue()


OBJECTRON_HEADER = ["img_idx", "azi", "ele", "rot", "category_name"]


def _benchmarks(env: Env, *extra: str, name="objectron", root=None, out=None) -> list[str]:
    if root is None:
        root = _objectron_root(env, OBJECTRON_HEADER, [["0", "10", "20", "0", "cup"]])
    out = out or env.tmp / "bench"
    return [name, "--root", str(root), "--out", str(out), "--objectron-source", "oa2", *extra]


def _register_benchmarks() -> None:
    for name, extra in {
        "size_tiny": ["--size", "4"],
        "size_negative": ["--size", "-1"],
        "size_not_int": ["--size", "big"],
        "size_huge": ["--size", str(10**6)],
        "limit_zero": ["--limit", "0"],
        "limit_negative": ["--limit", "-2"],
        "samples_per_shard_zero": ["--samples-per-shard", "0"],
        "frame_stride_zero": ["--frame-stride", "0"],
        "split_traversal": ["--split", "../../etc"],
        "objectron_source_unknown": ["--objectron-source", "bogus"],
        "unknown_flag": ["--bogus"],
    }.items():
        case("benchmarks", name, USAGE)(lambda env, extra=extra: _benchmarks(env, *extra))
    case("benchmarks", "benchmark_unknown", USAGE)(lambda env: _benchmarks(env, name="bogus"))
    case("benchmarks", "no_arguments", USAGE)(lambda env: [])
    case("benchmarks", "root_missing", USAGE, "--root")(
        lambda env: _benchmarks(env, root=env.tmp / "nothing")
    )
    case("benchmarks", "root_is_a_file", USAGE, "--root")(
        lambda env: _benchmarks(env, root=env.file("root.txt", "x"))
    )
    case("benchmarks", "out_is_a_file", USAGE, "--out")(
        lambda env: _benchmarks(env, out=env.file("out_file", "keep"))
    )
    case("benchmarks", "objectron_meta_missing_columns", USAGE, "objectron_meta.csv")(
        lambda env: _benchmarks(env, root=_objectron_root(env, ["img_idx", "azi"], [["0", "1"]]))
    )
    case("benchmarks", "objectron_meta_not_utf8", USAGE, "utf-8")(
        lambda env: _benchmarks(
            env, root=_objectron_root(env, [], [], raw=b"img_idx,azi\n\xff\xfe,1\n")
        )
    )
    case("benchmarks", "objectron_meta_zero_bytes", USAGE)(
        lambda env: _benchmarks(env, root=_objectron_root(env, [], [], raw=b""))
    )

    def counted(env: Env, result: dict) -> None:
        """The good row written, the bad one skipped and recorded in the manifest."""
        assert result["code"] == 0, result
        manifest = json.loads((env.tmp / "bench" / "manifest.json").read_text())
        assert manifest["num_written"] == 1 and manifest["num_skipped"] == 1, manifest

    good = ["0", "10", "20", "0", "cup"]
    for name, row in {
        "objectron_angle_nan": ["1", "nan", "20", "0", "cup"],
        "objectron_angle_infinity": ["1", "inf", "20", "0", "cup"],
        "objectron_angle_not_a_number": ["1", "north", "20", "0", "cup"],
    }.items():
        case("benchmarks", name, OK, check=counted)(
            lambda env, row=row: _benchmarks(
                env, root=_objectron_root(env, OBJECTRON_HEADER, [good, row])
            )
        )

    def crop_not_an_image(env: Env) -> list[str]:
        root = _objectron_root(env, OBJECTRON_HEADER, [good, ["1", "1", "2", "3", "cup"]])
        (root / "test_crop" / "1.jpg").write_bytes(b"not a jpeg")
        return _benchmarks(env, root=root)

    case("benchmarks", "objectron_crop_not_an_image", OK, check=counted)(crop_not_an_image)

    def crop_missing(env: Env) -> list[str]:
        root = _objectron_root(env, OBJECTRON_HEADER, [good, ["1", "1", "2", "3", "cup"]])
        (root / "test_crop" / "1.jpg").unlink()
        return _benchmarks(env, root=root)

    case("benchmarks", "objectron_crop_missing", OK, check=counted)(crop_missing)

    def crop_traversal(env: Env) -> list[str]:
        root = _objectron_root(env, OBJECTRON_HEADER, [good])
        with open(root / "objectron_meta.csv", "a", newline="") as f:
            csv.writer(f).writerow(["../../escape", "1", "2", "3", "cup"])
        return _benchmarks(env, root=root)

    def inside(env: Env, result: dict) -> None:
        assert result["code"] == 0, result
        written = {p.name for p in (env.tmp / "bench").iterdir()}
        assert all(not name.startswith("..") for name in written), written
        assert not (env.tmp.parent / "escape").exists()

    case("benchmarks", "objectron_crop_name_traversal", OK, check=inside)(crop_traversal)


# ============================================================================== data_prep.uco3d
def _uco3d(env: Env, *extra: str, root=None) -> list[str]:
    root = root or env.world["uco3d_root"]
    return ["--root", str(root), "--out", str(env.tmp / "uco3d_out"), "--workers", "0", *extra]


def _register_uco3d() -> None:
    for name, extra in {
        "views_zero": ["--views", "0"],
        "views_negative": ["--views", "-3"],
        "groups_zero": ["--groups-per-sequence", "0"],
        "min_views_zero": ["--min-views", "0"],
        "size_tiny": ["--size", "4"],
        "size_huge": ["--size", str(10**6)],
        "margin_negative": ["--margin", "-1"],
        "margin_nan": ["--margin", "nan"],
        "sequences_per_shard_zero": ["--sequences-per-shard", "0"],
        "points_zero": ["--points", "0"],
        "workers_negative": ["--workers", "-1"],
        "decode_threads_zero": ["--decode-threads", "0"],
        "limit_zero": ["--limit", "0"],
        "views_not_int": ["--views", "many"],
        "unknown_flag": ["--bogus"],
    }.items():
        case("uco3d", name, USAGE)(lambda env, extra=extra: _uco3d(env, *extra))
    case("uco3d", "no_arguments", USAGE)(lambda env: [])
    case("uco3d", "root_missing", USAGE, "--root")(lambda env: _uco3d(env, root=env.tmp / "none"))
    case("uco3d", "root_not_uco3d", USAGE, "--root")(
        lambda env: _uco3d(env, root=_mkdir(env.tmp / "other"))
    )
    case("uco3d", "metadata_not_sqlite", USAGE)(
        lambda env: _uco3d(env, root=_fake_uco3d_root(env, b"not a database"))
    )
    case("uco3d", "metadata_zero_bytes", USAGE)(
        lambda env: _uco3d(env, root=_fake_uco3d_root(env, b""))
    )
    case("uco3d", "set_list_traversal", USAGE, "set list")(
        lambda env: _uco3d(env, "--set-list", "../../etc/passwd")
    )
    case("uco3d", "subset_unknown", USAGE)(lambda env: _uco3d(env, "--subset", "bogus"))
    case("uco3d", "out_is_a_file", USAGE, "--out")(
        lambda env: [
            "--root",
            str(env.world["uco3d_root"]),
            "--out",
            str(env.file("out_file", "keep")),
            "--workers",
            "0",
        ]
    )


def _fake_uco3d_root(env: Env, metadata: bytes) -> Path:
    root = _mkdir(env.tmp / "fake_uco3d")
    (root / "metadata.sqlite").write_bytes(metadata)
    _mkdir(root / "set_lists")
    (root / "set_lists" / "set_lists_all-categories.sqlite").write_bytes(metadata)
    return root


for _register in (
    _register_predict,
    _register_evaluate,
    _register_train,
    _register_sweep,
    _register_synthetic,
    _register_benchmarks,
    _register_uco3d,
):
    _register()


# ===================================================================================== running
def _mains() -> dict[str, Callable]:
    from data_prep import benchmarks, synthetic, uco3d
    from lightning_canon import evaluate, predict, sweep
    from lightning_canon.training import cli

    return {
        "predict": predict.main,
        "evaluate": evaluate.main,
        "train": cli.run,
        "reader": read_main,
        "sweep": sweep.main,
        "synthetic": synthetic.main,
        "benchmarks": benchmarks.main,
        "uco3d": uco3d.main,
    }


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """One tiny checkpoint, one tiny synthetic dataset and one small uCO3D tree for all cases."""
    root = tmp_path_factory.mktemp("hostile_world")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the tiny model runs 2-3x faster than with threads on busy cores
    ckpt = inference_helpers.make_checkpoint(root / "run", mask_bias=20.0)
    data = inference_helpers.make_shards(root / "data", sequences=6, frames=1, size=32)
    manifest = json.loads((data / "manifest.json").read_text())
    uco3d_root = _mkdir(root / "uco3d")
    (uco3d_root / "metadata.sqlite").write_bytes(b"")
    try:
        from data_prep.uco3d_fixture import make_fixture

        shutil.rmtree(uco3d_root)
        make_fixture(uco3d_root, num_sequences=1, faults=(), num_val=0, num_frames=4)
    except Exception:  # no video encoder here: argument checks still run on a bare root
        pass
    yield {
        "ckpt": ckpt,
        "data": data,
        "heldout": manifest["splits"]["heldout"]["sequences"],
        "uco3d_root": uco3d_root,
    }
    torch.set_num_threads(threads)


@pytest.fixture
def planted(tmp_path, monkeypatch):
    """``evilmod.py`` on sys.path and in the working folder; yields the marker it would write."""
    marker = tmp_path / "MARKER"
    (tmp_path / "evilmod.py").write_text(EVILMOD.format(marker=str(marker)))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["train.py"])
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    sys.modules.pop("evilmod", None)
    yield marker
    sys.modules.pop("evilmod", None)


def _call(main: Callable, argv: list[str], capsys) -> dict:
    capsys.readouterr()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            code = main(argv)
    except SystemExit as exit_:
        code = exit_.code
    captured = capsys.readouterr()
    if not isinstance(code, int):
        code = 0 if code is None else 2  # SystemExit("message") is exit code 1 in a shell...
        if captured.err == "":
            code = 1
    lines = [line for line in captured.err.splitlines() if line.strip()]
    return {
        "code": code,
        "out": captured.out,
        "err": captured.err,
        "lines": len(lines),
        "last": lines[-1] if lines else "",
    }


PARAMS = [pytest.param(key, id=key, marks=CASES[key].marks) for key in CASES]


@pytest.mark.parametrize("key", PARAMS)
def test_hostile_input(key, world, planted, tmp_path, capsys):
    spec = CASES[key]
    env = Env(tmp=tmp_path, world=world, marker=planted)
    argv = spec.build(env)
    result = _call(_mains()[spec.tool], argv, capsys)
    result["tool"] = spec.tool
    assert "Traceback" not in result["err"], result["err"][-3000:]
    if spec.outcome in (USAGE, REFUSED):
        assert result["code"] == 2, result
        assert result["lines"] == 1, result["err"][-3000:]
        assert "error" in result["last"], result
        for word in spec.words:
            assert word in result["last"], (word, result["last"])
        if spec.outcome == REFUSED:
            assert not planted.exists(), "the hostile input ran: " + planted.read_text()
    elif spec.outcome == FAILS_LATE:
        assert result["code"] == 2, result["err"][-3000:]
        assert result["last"].startswith("error: "), result["err"][-3000:]
        assert sum(line.startswith("error") for line in result["err"].splitlines()) == 1
        for word in spec.words:
            assert word in result["last"], (word, result["last"])
    else:
        if spec.check is not None:
            spec.check(env, result)
        else:
            assert result["code"] == 0, result
    assert not planted.exists()


def test_the_matrix_is_large_and_covers_every_tool():
    tools = {c.tool for c in CASES.values()}
    assert tools == {
        "predict",
        "evaluate",
        "train",
        "sweep",
        "synthetic",
        "benchmarks",
        "uco3d",
        "reader",
    }
    assert len(CASES) >= 120, len(CASES)
