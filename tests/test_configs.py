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
BASES = sorted(p.name for p in CONFIGS.glob("*.yaml"))  # full configs: base, demo, paper, study
RUNS = ("demo.yaml", "paper.yaml", "study.yaml")  # diffs over base.yaml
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
    # The network's vertex count is the mesh's, which the module passes: no config states it.
    assert "num_vertices" not in cfg["model"]["init_args"]["net"]["init_args"]
    assert cfg["trainer"]["gradient_clip_val"] == 1.0


# Key values of each run, pinned so that a change to the shared base shows in every run.
PINNED = {
    "demo.yaml": {
        "trainer": ("cpu", 1, "bf16-mixed", 2800, -1, None, True, ["demo", "demo"], 11),
        "model": ("ConvBackbone", "batch", 32, 0, 6, 200, 4e-3, 20, True, "argmax"),
        "data": ("data/synthetic_demo/train-*.tar", 64, 256, 1, 3200, 100000, False, 160),
    },
    "study.yaml": {
        "trainer": ("cpu", 1, "bf16-mixed", 3200, -1, 8, False, ["study"], 5),
        "model": ("ConvBackbone", "batch", 32, 0, 6, 200, 4e-3, 20, True, "argmax"),
        "data": ("data/synthetic_study/train-*.tar", 64, 256, 1, 3200, 100000, False, 160),
    },
    "paper.yaml": {
        "trainer": ("gpu", 4, "bf16-mixed", -1, 15, 1, None, ["paper", "paper"], 11),
        "model": ("DINOv3Backbone", "group", 512, 6, 14, 1000, 1e-4, 0, False, "argmax"),
        "data": ("/u/train-*.tar", 256, 1024, 8, 160000, 7500, True, None),
    },
}


@pytest.mark.parametrize("run", RUNS)
def test_runs_are_diffs_over_the_base_and_resolve_as_pinned(run, monkeypatch):
    monkeypatch.setenv("UCO3D_SHARDS", "/u")
    assert (CONFIGS / run).read_text().count("\nbase: base.yaml\n") == 1
    cfg = resolved(run)
    trainer, model, data = cfg["trainer"], cfg["model"]["init_args"], cfg["data"]["init_args"]
    net = model["net"]["init_args"]
    assert (
        trainer["accelerator"],
        trainer["devices"],
        trainer["precision"],
        trainer["max_steps"],
        trainer["max_epochs"],
        trainer["check_val_every_n_epoch"],
        trainer["enable_model_summary"],
        [logger["init_args"]["name"] for logger in trainer["logger"]],
        len(trainer["callbacks"]),
    ) == PINNED[run]["trainer"]
    assert (
        net["backbone"]["class_path"].rsplit(".", 1)[1],
        net["norm"],
        net["decoder_channels"] if run != "paper.yaml" else net["embed_dim"],
        net["mesh_depth"],
        model["n_per_edge"],
        model["aligner"]["init_args"]["start_step"],
        model["lr"],
        model["warmup_steps"],
        model["fused_optimizer"],
        model["readout"],
    ) == PINNED[run]["model"]
    assert (
        data["train_shards"],
        data["crop_size"],
        data["num_points"],
        data["num_workers"],
        data["epoch_groups"],
        data["geometric_aug_start_step"],
        data["photometric_aug"],
        data["max_eval_groups"],
    ) == PINNED[run]["data"]
    # Shared by every run, stated once in base.yaml; the temperature only by the schedule.
    for text in ((CONFIGS / "base.yaml").read_text(), (CONFIGS / run).read_text()):
        assert "\n    tau:" not in text and "values:" not in text
    (schedule,) = [
        c for c in trainer["callbacks"] if c["class_path"].endswith("TemperatureSchedule")
    ]
    assert schedule["init_args"]["values"] == [0.2, 0.17, 0.13, 0.1] and model["tau"] == 0.2
    assert trainer["gradient_clip_val"] == 1.0 and trainer["num_sanity_val_steps"] == 0
    assert model["mesh"] == "cube" and model["mask_other_weight"] == 0.1
    assert data["views_per_group"] == 4 and data["groups_per_batch"] == 8
    assert (trainer["plugins"] is None) == (run == "study.yaml")


def test_paper_base_matches_the_paper():
    cfg = resolved("paper.yaml")
    model, data, trainer = cfg["model"]["init_args"], cfg["data"]["init_args"], cfg["trainer"]
    assert model["n_per_edge"] == 14 and model["mesh"] == "cube"  # M = 1016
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
