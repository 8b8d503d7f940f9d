"""``python -m lightning_canon.predict``: outputs, image formats, crops, no pose, bad input."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
import inference_helpers  # noqa: E402

from lightning_canon import predict  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict_ckpts")
    return {
        # mask head forced to foreground: every pixel is used, PnP finds a pose
        "fg": inference_helpers.make_checkpoint(root / "fg", mask_bias=20.0),
        # mask head forced to background: no object is ever found
        "bg": inference_helpers.make_checkpoint(root / "bg", mask_bias=-20.0),
        # hyperparameters hold the network object: needs full unpickling
        "pickled": inference_helpers.make_checkpoint(root / "pickled", cli_style=False),
    }


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict_images")
    rng = np.random.default_rng(0)
    paths = {}
    paths["rgb"] = root / "odd.png"
    Image.fromarray((rng.random((75, 101, 3)) * 255).astype(np.uint8)).save(paths["rgb"])
    paths["jpg"] = root / "photo.jpg"
    Image.fromarray((rng.random((64, 48, 3)) * 255).astype(np.uint8)).save(paths["jpg"])
    paths["gray"] = root / "gray.png"
    Image.fromarray((rng.random((40, 57)) * 255).astype(np.uint8), "L").save(paths["gray"])
    paths["gray16"] = root / "gray16.png"
    Image.fromarray((rng.random((60, 40)) * 65535).astype(np.uint16)).save(paths["gray16"])
    rgba = np.zeros((50, 70, 4), np.uint8)
    rgba[..., :3] = 200
    rgba[10:40, 20:50, 3] = 255
    paths["rgba"] = root / "cutout.png"
    Image.fromarray(rgba, "RGBA").save(paths["rgba"])
    paths["palette"] = root / "palette.gif"
    Image.fromarray((rng.random((33, 47, 3)) * 255).astype(np.uint8)).convert("P").save(
        paths["palette"]
    )
    mask = np.zeros((75, 101), np.uint8)
    mask[20:60, 30:80] = 255
    paths["mask"] = root / "mask.png"
    Image.fromarray(mask).save(paths["mask"])
    paths["empty_mask"] = root / "empty_mask.png"
    Image.fromarray(np.zeros((75, 101), np.uint8)).save(paths["empty_mask"])
    paths["small_mask"] = root / "small_mask.png"
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(paths["small_mask"])
    paths["text"] = root / "notes.png"
    paths["text"].write_text("this is not an image\n")
    paths["empty"] = root / "empty.png"
    paths["empty"].write_bytes(b"")
    paths["tiny"] = root / "tiny.png"
    Image.new("RGB", (1, 1)).save(paths["tiny"])
    paths["huge"] = root / "huge.png"
    paths["huge"].write_bytes(_png_with_header_size(100_000, 100_000))
    paths["truncated"] = root / "truncated.png"
    paths["truncated"].write_bytes(paths["rgb"].read_bytes()[:200])
    return paths


def _png_with_header_size(width: int, height: int) -> bytes:
    """A tiny valid PNG whose IHDR claims ``width x height`` (a decompression-bomb header)."""
    import io

    buf = io.BytesIO()
    Image.new("L", (4, 4)).save(buf, format="PNG")
    data = bytearray(buf.getvalue())
    ihdr = data.index(b"IHDR")
    data[ihdr + 4 : ihdr + 12] = struct.pack(">II", width, height)
    crc = zlib.crc32(bytes(data[ihdr : ihdr + 17])) & 0xFFFFFFFF
    data[ihdr + 17 : ihdr + 21] = struct.pack(">I", crc)
    return bytes(data)


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = predict.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _one_line_error(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_default_intrinsics_is_documented_value():
    K = predict.default_intrinsics(75, 101)
    assert K.tolist() == [[101.0, 0.0, 50.5], [0.0, 101.0, 37.5], [0.0, 0.0, 1.0]]


def test_predict_writes_pose_json_and_overlay(ckpts, images, tmp_path, capsys):
    code, out, _ = _run(capsys, "--ckpt", ckpts["fg"], images["rgb"], "--out", tmp_path)
    assert code == predict.EXIT_OK, out
    record = json.loads((tmp_path / "odd.pose.json").read_text())
    assert record["status"] == "ok" and record["ok"] is True
    R = np.array(record["R"])
    assert R.shape == (3, 3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-4)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-4)
    assert len(record["t_up_to_scale"]) == 3
    assert set(record["confidence"]) == {"inlier_ratio", "entropy"}
    assert 0.0 < record["confidence"]["inlier_ratio"] <= 1.0
    assert record["num_inliers"] > 0 and record["num_points"] >= record["num_inliers"]
    assert record["K_source"] == "default"
    assert record["K"] == predict.default_intrinsics(75, 101).tolist()
    assert record["crop_size"] == inference_helpers.CROP_SIZE
    assert record["crop_box"] == [0.0, 0.0, 101.0, 75.0]  # whole image, no padding
    overlay = Image.open(tmp_path / "odd.overlay.png")
    assert overlay.size == (2 * 101, 75) and overlay.mode == "RGB"


@pytest.mark.parametrize("kind", ["jpg", "gray", "gray16", "rgba", "palette"])
def test_image_formats(ckpts, images, tmp_path, capsys, kind):
    code, out, err = _run(capsys, "--ckpt", ckpts["fg"], images[kind], "--out", tmp_path)
    assert code in (predict.EXIT_OK, predict.EXIT_NO_POSE), err
    stem = images[kind].stem
    record = json.loads((tmp_path / f"{stem}.pose.json").read_text())
    W, H = Image.open(images[kind]).size
    assert record["K"][0][2] == W / 2 and record["K"][1][2] == H / 2
    assert Image.open(tmp_path / f"{stem}.overlay.png").size == (2 * W, H)
    if kind == "rgba":  # the alpha channel's box, padded by 10 % of its larger side
        assert record["crop_box"] == pytest.approx([17.0, 7.0, 53.0, 43.0])


def test_loaders_normalise_formats(images):
    gray16 = predict.load_image(images["gray16"])
    assert gray16.rgb.dtype == np.float32 and gray16.rgb.shape == (60, 40, 3)
    assert gray16.rgb.max() > 0.9 and gray16.rgb.min() < 0.1  # 16-bit range used, not clipped
    rgba = predict.load_image(images["rgba"])
    assert rgba.alpha is not None and rgba.alpha[20, 30] == 1.0 and rgba.alpha[0, 0] == 0.0
    assert predict.load_image(images["rgb"]).alpha is None


def test_mask_and_bbox_crops(ckpts, images, tmp_path, capsys):
    code, _, err = _run(
        capsys, "--ckpt", ckpts["fg"], images["rgb"], "--mask", images["mask"], "--out", tmp_path
    )
    assert code == predict.EXIT_OK, err
    record = json.loads((tmp_path / "odd.pose.json").read_text())
    assert record["crop_box"] == pytest.approx([25.0, 15.0, 85.0, 65.0])  # mask box + 10 %
    code, _, err = _run(
        capsys,
        "--ckpt",
        ckpts["fg"],
        images["rgb"],
        "--bbox=-20,10,60,70",  # partly outside: clipped to the image
        "--K",
        "120,110,50,37",
        "--out",
        tmp_path,
    )
    assert code == predict.EXIT_OK, err
    record = json.loads((tmp_path / "odd.pose.json").read_text())
    assert record["K_source"] == "given" and record["K"][0] == [120.0, 0.0, 50.0]
    assert record["crop_box"] == pytest.approx([-6.0, 4.0, 66.0, 76.0])  # [0,10,60,70] + pad


def test_crop_camera_and_image_agree():
    """A 3D point projects, through the crop's K, where the warped image shows it."""
    H, W = 90, 130
    rgb = np.zeros((H, W, 3), np.float32)
    K = predict.default_intrinsics(H, W)
    x_cam = np.array([0.1, -0.05, 1.0])
    u = (K @ x_cam)[:2] / x_cam[2]
    rgb[int(u[1]), int(u[0])] = 1.0  # the pixel containing u
    crop = predict.crop_for_network(rgb, K, np.array([40.0, 20.0, 110.0, 80.0]), 64, 0.1)
    np.testing.assert_allclose(crop.K, np.vstack([crop.A, [0, 0, 1]]) @ K, atol=1e-9)
    u_crop = (crop.K @ x_cam)[:2] / x_cam[2]
    peak = np.unravel_index(crop.image[..., 0].argmax(), crop.image.shape[:2])
    assert abs(peak[1] + 0.5 - u_crop[0]) <= 1.0 and abs(peak[0] + 0.5 - u_crop[1]) <= 1.0
    big = np.zeros((900, 1300, 3), np.float32)  # strong downscale: anti-aliased path
    crop_big = predict.crop_for_network(big, K * [[10], [10], [1]], np.array([0, 0, 1300, 900]), 32)
    assert crop_big.image.shape == (32, 32, 3) and crop_big.valid[16].all()


def test_no_pose_results(ckpts, images, tmp_path, capsys):
    code, out, _ = _run(
        capsys,
        "--ckpt",
        ckpts["fg"],
        images["rgb"],
        "--mask",
        images["empty_mask"],
        "--out",
        tmp_path,
    )
    assert code == predict.EXIT_NO_POSE
    record = json.loads((tmp_path / "odd.pose.json").read_text())
    assert record["status"] == "no_pose" and record["ok"] is False and record["R"] is None
    assert "empty" in record["reason"]
    assert "no pose" in out
    code, _, _ = _run(capsys, "--ckpt", ckpts["bg"], images["jpg"], "--out", tmp_path)
    assert code == predict.EXIT_NO_POSE
    record = json.loads((tmp_path / "photo.pose.json").read_text())
    assert record["status"] == "no_pose" and "no object" in record["reason"]
    assert (tmp_path / "photo.overlay.png").exists()


def test_folder_input(ckpts, images, tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    for kind in ("rgb", "gray"):
        (folder / images[kind].name).write_bytes(images[kind].read_bytes())
    (folder / "readme.txt").write_text("ignored: not an image extension")
    code, _, err = _run(capsys, "--ckpt", ckpts["fg"], folder, "--out", tmp_path / "out")
    assert code == predict.EXIT_OK, err
    assert sorted(p.name for p in (tmp_path / "out").glob("*.json")) == [
        "gray.pose.json",
        "odd.pose.json",
    ]


def test_pickled_checkpoint_needs_trust(ckpts, images, tmp_path, capsys):
    code, _, err = _run(capsys, "--ckpt", ckpts["pickled"], images["jpg"], "--out", tmp_path)
    assert code == predict.EXIT_BAD_INPUT
    assert "--trust-checkpoint" in _one_line_error(err)
    code, _, err = _run(
        capsys, "--ckpt", ckpts["pickled"], images["jpg"], "--out", tmp_path, "--trust-checkpoint"
    )
    assert code in (predict.EXIT_OK, predict.EXIT_NO_POSE), err


def _bad_checkpoints(root: Path, good: Path) -> dict[str, Path]:
    paths = {"ckpt_missing": root / "nope.ckpt"}
    paths["ckpt_random"] = root / "random.ckpt"
    paths["ckpt_random"].write_bytes(os.urandom(2048))
    paths["ckpt_truncated"] = root / "truncated.ckpt"
    paths["ckpt_truncated"].write_bytes(good.read_bytes()[:4096])
    paths["ckpt_other_kind"] = root / "other.ckpt"
    torch.save({"weights": torch.zeros(3)}, paths["ckpt_other_kind"])
    paths["ckpt_foreign_class"] = root / "foreign.ckpt"
    ckpt = torch.load(good, map_location="cpu", weights_only=True)
    ckpt["hyper_parameters"]["net"]["class_path"] = "os.system"
    torch.save(ckpt, paths["ckpt_foreign_class"])
    return paths


BAD_CASES = {
    "missing_image": (["{missing}"], "not found"),
    "non_image": (["{text}"], "not a readable image"),
    "zero_size": (["{empty}"], "empty"),
    "huge": (["{huge}"], "too large"),
    "tiny": (["{tiny}"], "too small"),
    "truncated_image": (["{truncated}"], "decoded"),
    "mask_wrong_size": (["{rgb}", "--mask", "{small_mask}"], "10x10"),
    "bbox_outside": (["{rgb}", "--bbox", "200,200,300,300"], "outside"),
    "bbox_malformed": (["{rgb}", "--bbox", "1,2,3"], "x1,y1,x2,y2"),
    "bbox_inverted": (["{rgb}", "--bbox", "50,10,20,60"], "x2 > x1"),
    "K_malformed": (["{rgb}", "--K", "100,abc,1,2"], "fx,fy,cx,cy"),
    "K_negative": (["{rgb}", "--K=-100,100,1,2"], "fx > 0"),
    "K_negative_no_equals": (["{rgb}", "--K", "-100,100,1,2"], "needs '='"),
    "mask_and_bbox": (["{rgb}", "--mask", "{mask}", "--bbox", "1,1,5,5"], "not allowed"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input_gives_one_line_and_exit_2(ckpts, images, tmp_path, capsys, case):
    args, expected = BAD_CASES[case]
    names = {k: str(v) for k, v in images.items()} | {"missing": str(tmp_path / "nope.png")}
    argv = [a.format(**names) for a in args]
    code, _, err = _run(capsys, "--ckpt", ckpts["fg"], *argv, "--out", tmp_path)
    assert code == predict.EXIT_BAD_INPUT
    assert expected in _one_line_error(err)


@pytest.mark.parametrize(
    "case",
    ["ckpt_missing", "ckpt_random", "ckpt_truncated", "ckpt_other_kind", "ckpt_foreign_class"],
)
def test_bad_checkpoint_gives_one_line_and_exit_2(ckpts, images, tmp_path, capsys, case):
    path = _bad_checkpoints(tmp_path, ckpts["fg"])[case]
    code, _, err = _run(capsys, "--ckpt", path, images["jpg"], "--out", tmp_path / "out")
    assert code == predict.EXIT_BAD_INPUT
    line = _one_line_error(err)
    assert str(path) in line or "checkpoint" in line


def test_entry_point_errors_without_traceback_unless_debug(tmp_path):
    env = dict(os.environ, PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "lightning_canon.predict", "--ckpt", str(tmp_path / "x.ckpt")]
    cmd += [str(tmp_path / "missing.png"), "--out", str(tmp_path / "out")]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == predict.EXIT_BAD_INPUT
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "image not found" in proc.stderr
    proc = subprocess.run(
        [*cmd, "--debug"], cwd=REPO, env=env, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode != 0 and "Traceback" in proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "lightning_canon.predict", "--help"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and "max(H, W)" in proc.stdout
