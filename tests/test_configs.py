"""Every YAML under configs/ parses through the real CLI parser; diffs stack onto every base."""

from __future__ import annotations

import contextlib
import io
import sys
from pathlib import Path

import pytest
import yaml

from lightning_canon.training.cli import main

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
BASES = sorted(p.name for p in CONFIGS.glob("*.yaml"))  # full configs: demo, paper, study
SWEEPS = sorted(CONFIGS.glob("sweeps/*.yaml"))  # W&B sweep specs, not LightningCLI configs
DIFFS = sorted(
    str(p.relative_to(CONFIGS))
    for p in CONFIGS.rglob("*.yaml")
    if p.parent != CONFIGS and p.parent.name != "sweeps"
)


@pytest.fixture(autouse=True)
def _env(monkeypatch):
    monkeypatch.setenv("DINOV3_WEIGHTS", "/path/to/dinov3-vitl16")
    monkeypatch.setattr(sys, "argv", ["train.py"])


def resolved(*files: str) -> dict:
    """The fully resolved ``fit`` config of the stacked files, as printed by --print_config."""
    args = ["fit"]
    for f in files:
        args += ["--config", str(CONFIGS / f)]
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exit_info:
        main([*args, "--print_config"])
    assert exit_info.value.code in (0, None), out.getvalue()
    return yaml.safe_load(out.getvalue())


@pytest.mark.parametrize("sweep", SWEEPS, ids=lambda p: p.name)
def test_sweep_files_name_existing_configs(sweep):
    spec = yaml.safe_load(sweep.read_text())
    names = [v for p in spec.get("parameters", {}).values() for v in p.get("values", [])]
    for name in names:
        if isinstance(name, str) and name.endswith(".yaml"):
            assert (CONFIGS.parent / name).exists(), name


def test_there_are_configs_to_check():
    assert {"demo.yaml", "paper.yaml"} <= set(BASES)
    assert {"trainer/cpu.yaml", "trainer/gpu.yaml", "trainer/ddp_4gpu.yaml"} <= set(DIFFS)
    assert {f"ablations/{n}.yaml" for n in ("sphere", "no_pca", "no_alignment", "k2", "k1")} <= set(
        DIFFS
    )


@pytest.mark.parametrize("base", BASES)
def test_base_parses_fully_resolved(base):
    cfg = resolved(base)
    assert "${" not in yaml.safe_dump(cfg)
    model = cfg["model"]["init_args"]
    M = 6 * model["n_per_edge"] ** 2 - 12 * model["n_per_edge"] + 8
    assert model["net"]["init_args"]["num_vertices"] == M
    assert cfg["trainer"]["gradient_clip_val"] == 1.0


def test_paper_base_matches_the_paper():
    cfg = resolved("paper.yaml")
    model, data, trainer = cfg["model"]["init_args"], cfg["data"]["init_args"], cfg["trainer"]
    assert model["n_per_edge"] == 14 and model["net"]["init_args"]["num_vertices"] == 1016
    backbone = model["net"]["init_args"]["backbone"]
    assert backbone["class_path"].endswith("DINOv3Backbone")
    assert backbone["init_args"]["weights"] == "/path/to/dinov3-vitl16"
    assert backbone["init_args"]["layers"] == [6, 14, 18, 23]
    assert data["crop_size"] == 256 and data["views_per_group"] == 4
    assert data["groups_per_batch"] == 8 and trainer["devices"] == 4
    assert trainer["precision"] == "bf16-mixed" and trainer["max_epochs"] == 15
    assert model["lr"] == 1e-4 and model["lora_lr"] == 1e-5 and model["weight_decay"] == 0.05


def test_paper_validates_where_labels_exist(monkeypatch):
    # Pose metrics on Pascal3D+ (mapping fitted on its train split), the unlabelled uCO3D
    # val sequences as the frames set, and a checkpoint monitor that these sets log.
    monkeypatch.setenv("UCO3D_SHARDS", "/u")
    monkeypatch.setenv("PASCAL3D_SHARDS", "/p")
    for files in (["paper.yaml"], ["demo.yaml", "data/uco3d.yaml"]):
        cfg = resolved(*files)
        data = cfg["data"]["init_args"]
        assert data["train_shards"] == "/u/train-*.tar"
        assert data["frames_shards"] == "/u/val-*.tar"
        assert data["val_shards"] == "/p/val/val-*.tar"
        assert data["mapping_shards"] == "/p/train/train-*.tar"
    monitors = [
        c["init_args"]["monitor"]
        for c in resolved("paper.yaml")["trainer"]["callbacks"]
        if c["class_path"].endswith("ModelCheckpoint") and c["init_args"].get("monitor")
    ]
    assert monitors == ["val/acc30"]


def test_demo_has_no_frames_set():
    # The demo validates on its labelled mapping and val sets only, as before.
    data = resolved("demo.yaml")["data"]["init_args"]
    assert data["frames_shards"] is None and data["max_frames_groups"] is None


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("diff", DIFFS)
def test_diff_stacks_onto_base(base, diff):
    cfg = resolved(base, diff)
    model, data = cfg["model"]["init_args"], cfg["data"]["init_args"]
    expected = {
        "ablations/sphere.yaml": lambda: model["mesh"] == "sphere",
        "ablations/no_pca.yaml": lambda: data["pca_alignment"] is False,
        "ablations/no_alignment.yaml": lambda: model["aligner"]["init_args"]["strategy"] == "none",
        "ablations/k2.yaml": lambda: data["views_per_group"] == 2,
        "ablations/k1.yaml": lambda: data["views_per_group"] == 1,
        "trainer/cpu.yaml": lambda: cfg["trainer"]["accelerator"] == "cpu",
        "trainer/gpu.yaml": lambda: cfg["trainer"]["precision"] == "bf16-mixed",
        "trainer/ddp_4gpu.yaml": lambda: cfg["trainer"]["devices"] == 4,
        "trainer/multinode.yaml": lambda: cfg["trainer"]["num_nodes"] == 2,
    }
    assert expected.get(diff, lambda: True)(), diff
    # The rest of the base survives the diff.
    assert model["net"]["class_path"].endswith("CanonNet")


@pytest.mark.parametrize("diff", [None, "ablations/sphere.yaml", "ablations/no_alignment.yaml"])
def test_demo_config_instantiates(diff):
    args = ["--config", str(CONFIGS / "demo.yaml")]
    if diff:
        args += ["--config", str(CONFIGS / diff)]
    cli = main(args, run=False)
    assert cli.model.num_vertices == cli.model.net.num_vertices
    assert cli.datamodule.views_per_group == 4
