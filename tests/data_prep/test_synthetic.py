import json
import tarfile

import cv2
import numpy as np
import pytest
import webdataset as wds
from scipy.spatial import cKDTree

from data_prep.synthetic import main
from lightning_canon.data import procedural, schema
from lightning_canon.data.shards import ShardWriter, contact_sheet, read_shard
from lightning_canon.data.synthetic import SPLITS, generate_dataset, plan_sequences

TINY = dict(
    sequences=12, frames_per_sequence=4, image_size=48, seed=3, shard_size=4, progress=False
)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("synthetic")
    manifest = generate_dataset(out, workers=1, **TINY)
    return out, manifest


def _groups(out, manifest, split=None):
    for s in [split] if split else SPLITS:
        for name in manifest["splits"][s]["shards"]:
            for raw in read_shard(out / name):
                yield schema.decode_sample(raw, with_ground_truth=True)


def _angle_deg(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1.0, 1.0)))


def _rot_y(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def test_writes_three_splits_and_manifest(tiny):
    out, manifest = tiny
    on_disk = json.loads((out / "manifest.json").read_text())
    assert on_disk == json.loads(json.dumps(manifest))
    assert manifest["schema_version"] == schema.SCHEMA_VERSION
    assert manifest["seed"] == TINY["seed"]
    assert sum(manifest["splits"][s]["sequences"] for s in SPLITS) == TINY["sequences"]
    for split in SPLITS:
        entry = manifest["splits"][split]
        assert entry["sequences"] > 0 and entry["shards"], split
        assert sum(entry["categories"].values()) == entry["sequences"]
        for name in entry["shards"]:
            assert name.startswith(f"{split}-") and (out / name).is_file()
    assert set(manifest["splits"]["heldout"]["categories"]) <= {"truck", "sofa"}
    for split in ("train", "val"):
        assert not set(manifest["splits"][split]["categories"]) & {"truck", "sofa"}
    assert not list(out.glob("*.partial"))


def test_shards_readable_by_tarfile_and_webdataset(tiny):
    out, manifest = tiny
    shard = out / manifest["splits"]["train"]["shards"][0]
    with tarfile.open(shard) as tar:
        names = tar.getnames()
    assert all("." in n and "/" not in n for n in names)
    # The schema's member names are case-sensitive ("K.npy"): read without lower-casing.
    files = wds.tariterators.tar_file_expander([{"url": str(shard), "stream": open(shard, "rb")}])
    samples = list(wds.tariterators.group_by_keys(files, lcase=False))
    assert len(samples) == len(list(read_shard(shard))) <= TINY["shard_size"]
    for sample in samples:
        group = schema.decode_sample(sample)  # training view: gt.json not decoded
        assert group.ground_truth is None
        assert group.rgb.shape == (4, 48, 48, 3)
        assert (group.valid == 255).all()
        assert group.meta.frame_index == [0, 1, 2, 3]
        assert group.meta.split == "train"
        assert 500 <= len(group.points) <= 2000


def test_split_and_category_of_every_group(tiny):
    out, manifest = tiny
    for split in SPLITS:
        for group in _groups(out, manifest, split):
            assert group.meta.split == split
            assert (group.meta.category in ("truck", "sofa")) == (split == "heldout")
            assert group.ground_truth.symmetry == procedural.SYMMETRY[group.meta.category]


def test_cameras_cloud_and_truth_agree(tiny):
    out, manifest = tiny
    fractions = []
    for group in _groups(out, manifest):
        R_seq_src = np.asarray(group.meta.R_seq_src)
        np.testing.assert_allclose(R_seq_src @ R_seq_src.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(R_seq_src) == pytest.approx(1.0, abs=1e-6)
        lo, hi = np.quantile(group.points, [0.1, 0.9], axis=0)
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=0.03)

        R_seq_obj = np.asarray(group.ground_truth.R_seq_obj)
        for v in range(group.meta.num_views):
            R_cam_obj = np.asarray(group.ground_truth.R_cam_obj[v])
            assert _angle_deg(group.R_cam_seq[v].astype(np.float64) @ R_seq_obj, R_cam_obj) < 5.0

        x_cam = np.einsum("vij,pj->vpi", group.R_cam_seq, group.points) + group.t_cam_seq[:, None]
        assert (x_cam[..., 2] > 0).all()
        uv = np.einsum("vij,vpj->vpi", group.K, x_cam)
        pix = np.floor(uv[..., :2] / uv[..., 2:]).astype(int)  # (V, P, 2) column, row
        for v in range(group.meta.num_views):
            dilated = cv2.dilate(group.mask[v], np.ones((5, 5), np.uint8)) > 0
            ok = ((pix[v] >= 0) & (pix[v] < 48)).all(1)
            inside = np.zeros(len(ok), bool)
            inside[ok] = dilated[pix[v, ok, 1], pix[v, ok, 0]]
            fractions.append(inside.mean())
    # Up to 10 % of the cloud are outliers by construction; the rest lies on the object.
    assert min(fractions) > 0.8
    assert np.mean(fractions) > 0.9


def test_sequence_frames_disagree(tiny):
    out, manifest = tiny
    rotations = [np.asarray(g.ground_truth.R_seq_obj) for g in _groups(out, manifest)]
    angles = [_angle_deg(a, b) for i, a in enumerate(rotations) for b in rotations[i + 1 :]]
    assert max(angles) > 60.0


def test_deterministic_across_workers(tiny, tmp_path):
    out, manifest = tiny
    again = generate_dataset(tmp_path, workers=2, **TINY)
    for split in SPLITS:
        assert again["splits"][split]["shards"] == manifest["splits"][split]["shards"]
        for name in manifest["splits"][split]["shards"]:
            assert (tmp_path / name).read_bytes() == (out / name).read_bytes(), name


def test_categories_honoured_and_cli(tmp_path):
    manifest = main(
        [
            "--out", str(tmp_path), "--sequences", "5", "--frames-per-sequence", "2",
            "--image-size", "32", "--seed", "1", "--categories", "mug", "bench",
            "--heldout-categories", "bench", "--val-fraction", "0.3", "--no-progress",
            "--contact-sheet", str(tmp_path / "sheet.png"),
        ]
    )  # fmt: skip
    assert manifest["splits"]["heldout"]["categories"] == {"bench": 2}
    trained = {
        **manifest["splits"]["train"]["categories"],
        **manifest["splits"]["val"]["categories"],
    }
    assert set(trained) == {"mug"}
    assert (tmp_path / "sheet.png").stat().st_size > 0


def test_plan_spreads_val_over_categories():
    plans = plan_sequences(400, procedural.WORLDS["demo"].categories, ("truck", "sofa"), 0.1)
    val = [p.category for p in plans if p.split == "val"]
    assert len(val) == 32 and len(set(val)) == 8
    assert all(p.split == "heldout" for p in plans if p.category in ("truck", "sofa"))


def _vertex_groups(mesh):
    """Vertices grouped by colour (every part has one colour, so a group is a set of parts)."""
    colours = np.zeros((len(mesh.vertices), 3))
    colours[mesh.faces.reshape(-1)] = np.repeat(mesh.face_colors, 3, axis=0)
    keys = [tuple(c) for c in np.round(colours, 6)]
    return {k: mesh.vertices[[i for i, kk in enumerate(keys) if kk == k]] for k in set(keys)}


def _symmetry_error(mesh, R):
    """Largest distance from a rotated vertex to the nearest vertex of the same colour."""
    return max(cKDTree(pts).query(pts @ R.T)[0].max() for pts in _vertex_groups(mesh).values())


@pytest.mark.parametrize(
    "category,angle",
    [
        ("table", np.pi / 2),
        ("bench", np.pi),
        ("bottle", 2 * np.pi / 32),
        ("bottle", 2 * np.pi * 5 / 32),
    ],
)
def test_symmetric_categories_invariant(category, angle):
    for seed in range(4):
        mesh = procedural.make_instance(category, np.random.default_rng(seed))
        assert _symmetry_error(mesh, _rot_y(angle)) < 1e-9
    # Continuous symmetry: any angle moves vertices by at most the tessellation's chord.
    mesh = procedural.make_instance("bottle", np.random.default_rng(0))
    assert _symmetry_error(mesh, _rot_y(0.3)) < 0.05


@pytest.mark.parametrize("category", procedural.ASYMMETRIC_CATEGORIES)
def test_asymmetric_categories_have_a_front(category):
    mesh = procedural.make_instance(category, np.random.default_rng(0))
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    np.testing.assert_allclose(lo + hi, 0.0, atol=1e-9)
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0)
    for k in (1, 2, 3):  # no rotation about up maps shape and colours onto themselves
        assert _symmetry_error(mesh, _rot_y(k * np.pi / 2)) > 0.02


def test_shard_writer_rolls_over_and_never_leaves_partials(tmp_path):
    sample = {"__key__": "a_0", "meta.json": b"{}"}
    with ShardWriter(tmp_path, "train", max_samples=2) as writer:
        for i in range(5):
            writer.write({**sample, "__key__": f"s{i}_0"})
    assert writer.shards == ["train-000000.tar", "train-000001.tar", "train-000002.tar"]
    assert [len(list(read_shard(tmp_path / n))) for n in writer.shards] == [2, 2, 1]
    with pytest.raises(RuntimeError), ShardWriter(tmp_path, "val") as writer:
        writer.write(sample)
        raise RuntimeError("interrupted")
    assert not list(tmp_path.glob("val-*"))
    with pytest.raises(schema.UnsafeShardError), ShardWriter(tmp_path, "x") as writer:
        writer.write({"__key__": "k", "model.pkl": b""})


def test_contact_sheet(tiny, tmp_path):
    out, manifest = tiny
    png = contact_sheet(
        out / manifest["splits"]["train"]["shards"][0], tmp_path / "sheet.png", max_sequences=2
    )
    from PIL import Image

    with Image.open(png) as img:
        assert img.size[0] == 4 * 48 and img.size[1] > 2 * 2 * 48
