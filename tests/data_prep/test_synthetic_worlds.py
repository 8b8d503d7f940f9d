"""The synthetic worlds: the demo world unchanged, the transfer world's categories, per-category
shards.

The demo world's reference hashes were first recorded from the generator before the transfer
world existed (main at 74cb6e0): the same arguments must still give the same bytes, so that the
demo and study configs keep the shards they were measured on. The hashes cover the encoded
samples (JPEG and PNG bytes included) and the meshes' arrays, so the libraries that build and
encode them can change them too: with numpy 2.4.6, trimesh 5.2.5, Pillow 13.0.0 and OpenCV
5.1.0 (2026-12-21) the table's sequences and the meshes hash differently while the car's and
the airplane's do not, and the demo trained on the world generated there reproduced its
recorded validation numbers to the last digit; the hashes below are that environment's. On a
fixed environment a mismatch means the world changed.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from data_prep.synthetic import main
from lightning_canon.data import procedural, schema
from lightning_canon.data.pipeline import expand_shards
from lightning_canon.data.shards import read_shard
from lightning_canon.data.synthetic import (
    SPLITS,
    category_of_shard,
    generate_dataset,
    generate_sequence,
    plan_sequences,
    resolve_categories,
)
from lightning_canon.eval.symmetry import load_symmetry_table
from lightning_canon.sweep import _load_yaml

REPO = Path(__file__).resolve().parents[2]
TRANSFER = procedural.WORLDS["transfer"]
DEMO = procedural.WORLDS["demo"]

# Recorded from the generator (module docstring).
TINY_DEMO_SHARDS = "c6a6f6441ff953107795488a22064745af6f1acabd399eb903692c1672395e42"
STUDY_PLAN = "48aaa5d53821889ac637c1803f0bf2263e1118b630f129b727e1c048edb8954f"
STUDY_SEQUENCES = {
    0: "0bb4f56e54793e3275cea069656333503a8c00eb06565c8d04ef65eead89d59c",
    5: "c1f5989b48d530f426cc7f81be099c57aac73c478f856cf754b0b58068f8909a",
    9: "7b1bf2c9099ff98a1685f85aa7c3624482f8a5503645ad1f5eb4c77da81242e9",
    1599: "9aab6bdbe8700716d830f6d317651ca9de160799eb1cc36d319f6eddd667f051",
}
DEMO_MESHES = "01179457ff005301d4b61da4490aec27d0c25c137488bdfcd2caf876a6ccdfdd"


def _shards_hash(out: Path, manifest: dict) -> str:
    h = hashlib.sha256()
    for split in SPLITS:
        for name in manifest["splits"][split]["shards"]:
            h.update(name.encode())
            h.update((out / name).read_bytes())
    return h.hexdigest()


def _sample_hash(sample: dict) -> str:
    h = hashlib.sha256()
    for key in sorted(sample):
        value = sample[key]
        h.update(key.encode())
        h.update(value if isinstance(value, bytes) else str(value).encode())
    return h.hexdigest()


# ------------------------------------------------------------------------------ the demo world
@pytest.mark.parametrize("world", [{}, {"world": "demo"}])
def test_demo_world_shards_are_byte_identical(tmp_path, world):
    manifest = generate_dataset(
        tmp_path,
        sequences=14,
        frames_per_sequence=3,
        image_size=48,
        seed=0,
        shard_size=4,
        progress=False,
        **world,
    )
    assert _shards_hash(tmp_path, manifest) == TINY_DEMO_SHARDS
    assert manifest["categories"] == list(DEMO.categories)
    assert manifest["heldout_categories"] == ["truck", "sofa"]
    assert manifest["arguments"]["heldout_categories"] == ["truck", "sofa"]


@pytest.mark.parametrize("config", ["base.yaml", "demo.yaml", "study.yaml"])
def test_demo_and_study_configs_plan_and_render_the_recorded_world(config):
    block = _load_yaml(REPO / "configs" / config)["data"]["init_args"]["synthetic"]
    assert "world" not in block and "categories" not in block  # the default world
    categories, heldout = resolve_categories(
        block.get("world", "demo"), block.get("categories"), block.get("heldout_categories")
    )
    plans = plan_sequences(block["sequences"], categories, heldout, block["val_fraction"])
    digest = hashlib.sha256(json.dumps([asdict(p) for p in plans]).encode()).hexdigest()
    assert digest == STUDY_PLAN
    for index in (0, 1599):
        group = generate_sequence(
            plans[index], block["frames_per_sequence"], block["image_size"], block["seed"]
        )
        assert _sample_hash(schema.encode_sample(group)) == STUDY_SEQUENCES[index]


def test_demo_sequences_and_meshes_match_the_recorded_ones():
    plans = plan_sequences(1600, DEMO.categories, DEMO.heldout, 0.1)
    for index in (5, 9):
        group = generate_sequence(plans[index], 8, 96, 0)
        assert _sample_hash(schema.encode_sample(group)) == STUDY_SEQUENCES[index]
    h = hashlib.sha256()
    for category in DEMO.categories:
        for seed in range(3):
            mesh = procedural.make_instance(category, np.random.default_rng(seed))
            for array in (mesh.vertices, mesh.faces, mesh.face_colors):
                h.update(np.ascontiguousarray(array).tobytes())
    assert h.hexdigest() == DEMO_MESHES


# -------------------------------------------------------------------------- the categories
def test_worlds_name_known_categories():
    assert DEMO.categories == (
        "car", "truck", "chair", "sofa", "mug", "airplane", "teapot", "bottle", "bench", "table"
    )  # fmt: skip
    assert DEMO.training == (
        "car",
        "chair",
        "mug",
        "airplane",
        "teapot",
        "bottle",
        "bench",
        "table",
    )
    assert len(TRANSFER.training) >= 20 and len(TRANSFER.heldout) >= 4
    assert set(TRANSFER.categories) == set(procedural.CATEGORIES)
    assert len(set(TRANSFER.categories)) == len(TRANSFER.categories)
    assert {procedural.SYMMETRY[c] for c in TRANSFER.training} == {0, 1, 2, 4}
    assert {procedural.SYMMETRY[c] for c in TRANSFER.heldout} >= {0, 1, 4}
    assert set(TRANSFER.training[:2]) == {"car", "chair"}


def test_symmetry_classes_agree_with_the_packaged_table():
    table = load_symmetry_table()
    assert {c: table.get(c) for c in procedural.SYMMETRY} == procedural.SYMMETRY


@pytest.mark.parametrize("category", procedural.CATEGORIES)
def test_every_category_is_a_valid_mesh_in_its_canonical_frame(category):
    for seed in range(3):
        mesh = procedural.make_instance(category, np.random.default_rng(seed))
        V, F, C = mesh.vertices, mesh.faces, mesh.face_colors
        assert mesh.category == category
        assert V.ndim == 2 and V.shape[1] == 3 and np.isfinite(V).all()
        assert F.ndim == 2 and F.shape[1] == 3 and F.min() >= 0 and F.max() < len(V)
        assert C.shape == F.shape and (C >= 0).all() and (C <= 1).all()
        tri = V[F]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        assert (area > 0).mean() > 0.99  # no collapsed parts (a few sliver triangles allowed)
        lo, hi = V.min(0), V.max(0)
        np.testing.assert_allclose(lo + hi, 0.0, atol=1e-9)  # bounding box centred
        assert np.linalg.norm(hi - lo) == pytest.approx(1.0)  # diagonal 1


def _vertex_groups(mesh):
    """Vertices grouped by colour (every part has one colour, so a group is a set of parts)."""
    colours = np.zeros((len(mesh.vertices), 3))
    colours[mesh.faces.reshape(-1)] = np.repeat(mesh.face_colors, 3, axis=0)
    keys = [tuple(c) for c in np.round(colours, 6)]
    return {k: mesh.vertices[[i for i, kk in enumerate(keys) if kk == k]] for k in set(keys)}


def _symmetry_error(mesh, R):
    """Largest distance from a rotated vertex to the nearest vertex of the same colour."""
    return max(cKDTree(pts).query(pts @ R.T)[0].max() for pts in _vertex_groups(mesh).values())


def _rot_y(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# The rotations that must map shape and colours onto themselves, per symmetry class.
EXACT = {0: (2 * np.pi / 32, 2 * np.pi * 5 / 32, np.pi / 2), 2: (np.pi,), 4: (np.pi / 2, np.pi)}


@pytest.mark.parametrize("category", procedural.SYMMETRIC_CATEGORIES)
def test_symmetric_categories_are_symmetric_in_shape_and_colour(category):
    sym = procedural.SYMMETRY[category]
    for seed in range(4):
        mesh = procedural.make_instance(category, np.random.default_rng(seed))
        for angle in EXACT[sym]:
            assert _symmetry_error(mesh, _rot_y(angle)) < 1e-9, (seed, angle)
        if sym == 0:  # any angle: at most the 32-fold tessellation's chord
            assert _symmetry_error(mesh, _rot_y(0.3)) < 0.05
        if sym == 2:  # and no more than 2-fold
            assert _symmetry_error(mesh, _rot_y(np.pi / 2)) > 0.02


@pytest.mark.parametrize("category", procedural.ASYMMETRIC_CATEGORIES)
def test_asymmetric_categories_have_a_unique_front(category):
    for seed in range(2):
        mesh = procedural.make_instance(category, np.random.default_rng(seed))
        for k in (1, 2, 3):
            assert _symmetry_error(mesh, _rot_y(k * np.pi / 2)) > 0.02


# ------------------------------------------------------------------- per-category shards
def test_transfer_world_by_category_shards_and_layout_switch(tmp_path):
    args = dict(
        sequences=2 * len(TRANSFER.categories) + 3,
        frames_per_sequence=2,
        image_size=32,
        seed=1,
        shard_size=2,
        val_fraction=0.5,
        progress=False,
        world="transfer",
    )
    manifest = generate_dataset(tmp_path, shard_by_category=True, **args)
    assert manifest["world"] == "transfer"
    assert manifest["categories"] == list(TRANSFER.categories)
    assert manifest["heldout_categories"] == list(TRANSFER.heldout)
    for split in ("train", "val"):
        by_category = manifest["splits"][split]["category_shards"]
        assert set(by_category) <= set(TRANSFER.training)
        for category, names in by_category.items():
            for name in names:
                assert category_of_shard(name) == category
                for raw in read_shard(tmp_path / name):
                    assert schema.decode_sample(raw).meta.category == category
    assert set(manifest["splits"]["train"]["category_shards"]) == set(TRANSFER.training)
    heldout = manifest["splits"]["heldout"]
    assert "category_shards" not in heldout
    assert set(heldout["categories"]) == set(TRANSFER.heldout)
    assert all(category_of_shard(n) is None for n in heldout["shards"])
    # Every shard on disk is listed; a glob over a split or a category passes the check.
    assert len(expand_shards(f"{tmp_path}/train-*.tar")) == len(
        manifest["splits"]["train"]["shards"]
    )
    assert expand_shards(f"{tmp_path}/train-car-*.tar") == [
        str(tmp_path / n) for n in manifest["splits"]["train"]["category_shards"]["car"]
    ]
    # The mixed layout in the same folder leaves no per-category shard behind, and back.
    mixed = generate_dataset(tmp_path, **args)
    on_disk = sorted(p.name for p in tmp_path.glob("*.tar"))
    assert on_disk == sorted(n for s in SPLITS for n in mixed["splits"][s]["shards"])
    assert all(category_of_shard(n) is None for n in on_disk)
    generate_dataset(tmp_path, shard_by_category=True, **args)
    assert not (tmp_path / "train-000000.tar").exists()


def test_category_of_shard():
    assert category_of_shard("train-office_chair-000003.tar") == "office_chair"
    assert category_of_shard("/x/val-car-000000.tar") == "car"
    assert category_of_shard("train-000003.tar") is None
    assert category_of_shard("heldout-000000.tar") is None


def test_cli_world_and_bad_world(tmp_path, capsys):
    manifest = main(
        [
            "--out", str(tmp_path), "--world", "transfer", "--categories", "van", "car",
            "--sequences", "4", "--frames-per-sequence", "2", "--image-size", "32",
            "--no-progress", "--shard-by-category",
        ]
    )  # fmt: skip
    assert manifest["heldout_categories"] == ["van"]
    assert manifest["splits"]["heldout"]["categories"] == {"van": 2}
    assert set(manifest["splits"]["train"]["category_shards"]) == {"car"}
    with pytest.raises(SystemExit) as exit_:
        main(["--out", str(tmp_path / "x"), "--world", "nowhere"])
    assert exit_.value.code == 2
    assert "invalid choice: 'nowhere'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown world 'nowhere'"):
        resolve_categories("nowhere")
