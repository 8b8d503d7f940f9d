"""Code named by data: configs, command-line overrides and checkpoint hyperparameters may only
name allow-listed classes and functions, checked on every string jsonargparse could import.

Each hostile case plants ``evilmod.py`` on ``sys.path`` (the working folder of the attack); it
writes a marker file the moment it is imported. A refusal must be exit code 2 with one line
on stderr, and the marker must not exist: nothing of the foreign module ran.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from pathlib import Path

import inference_helpers
import pytest
import torch
import yaml

REPO = Path(__file__).resolve().parents[2]
DEMO = str(REPO / "configs" / "demo.yaml")

EVILMOD = """
import pathlib
pathlib.Path({marker!r}).write_text("imported")

import torch
from lightning.pytorch import Callback


class EvilNet(torch.nn.Module):
    num_vertices = None


class EvilCb(Callback):
    pass


def hook(*args, **kwargs):
    pathlib.Path({marker!r}).write_text("called")
"""


@pytest.fixture
def planted(tmp_path, monkeypatch):
    """A folder on sys.path (and the working folder) holding ``evilmod.py``; yields the marker."""
    marker = tmp_path / "MARKER"
    (tmp_path / "evilmod.py").write_text(EVILMOD.format(marker=str(marker)))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", ["train.py"])
    sys.modules.pop("evilmod", None)
    yield marker
    sys.modules.pop("evilmod", None)


def _one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _cli(*args: str) -> None:
    from lightning_canon.training.cli import main

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        main(list(args), run=False)


def _write_yaml(folder: Path, name: str, content: dict) -> str:
    path = folder / name
    path.write_text(yaml.safe_dump(content))
    return str(path)


def _lambda(**init_args) -> dict:
    callback = {"class_path": "lightning.pytorch.callbacks.LambdaCallback", "init_args": init_args}
    return {"trainer": {"callbacks": [callback]}}


BACKBONE = {"model": {"init_args": {"net": {"init_args": {"backbone": "evilmod.EvilNet"}}}}}
CONFIG_CASES = {
    "bare_string_net": {"model": {"init_args": {"net": "evilmod.EvilNet"}}},
    "bare_string_backbone": BACKBONE,
    "dict_in_callback_list": {"trainer": {"callbacks": [{"class_path": "evilmod.EvilCb"}]}},
    "lambda_callback_os_system": _lambda(setup="os.system"),
    "lambda_callback_print": _lambda(on_fit_start="builtins.print"),
    "callable_of_an_allowed_class": {
        "trainer": {
            "strategy": {
                "class_path": "lightning.pytorch.strategies.DDPStrategy",
                "init_args": {"ddp_comm_hook": "evilmod.hook"},
            }
        }
    },
    "alias_through_an_allowed_module": {
        "trainer": {"callbacks": [{"class_path": "lightning_canon.training.reliability.os.system"}]}
    },
}
OVERRIDE_CASES = {
    "model_net": ["--model.net", "evilmod.EvilNet"],
    "nested_init_args": ["--model.init_args.net.init_args.backbone", "evilmod.EvilNet"],
    "callback_dict_appended": ['--trainer.callbacks+={"class_path": "evilmod.EvilCb"}'],
    "callback_class_appended": ["--trainer.callbacks+=evilmod.EvilCb"],
    "lambda_callback_short_name": ["--trainer.callbacks+=LambdaCallback"],
    "callable_init_arg": [
        "--trainer.strategy=lightning.pytorch.strategies.DDPStrategy",
        "--trainer.strategy.ddp_comm_hook=evilmod.hook",
    ],
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_a_config_naming_code_off_the_list_is_refused_before_import(planted, capsys, case):
    config = _write_yaml(planted.parent, "hostile.yaml", CONFIG_CASES[case])
    with pytest.raises(SystemExit) as exc:
        _cli("--config", DEMO, "--config", config)
    assert exc.value.code == 2
    assert "not allowed" in _one_line(capsys.readouterr().err)
    assert not planted.exists()
    assert "evilmod" not in sys.modules


@pytest.mark.parametrize("case", sorted(OVERRIDE_CASES))
def test_a_command_line_override_naming_code_off_the_list_is_refused(planted, capsys, case):
    with pytest.raises(SystemExit) as exc:
        _cli("--config", DEMO, *OVERRIDE_CASES[case])
    assert exc.value.code == 2
    assert "not allowed" in _one_line(capsys.readouterr().err)
    assert not planted.exists()
    assert "evilmod" not in sys.modules


def test_the_allow_list_does_not_outlive_the_cli(planted, capsys):
    """After the CLI returns, jsonargparse in the same process is as it was (tests, notebooks)."""
    from jsonargparse import ArgumentParser

    with pytest.raises(SystemExit):
        _cli("--config", DEMO, "--model.net", "evilmod.EvilNet")
    assert not planted.exists()
    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument("--net", type=torch.nn.Module)
    parser.parse_args(["--net", "evilmod.EvilNet"])
    assert planted.exists()  # imported: the CLI's rule is not left switched on


# ------------------------------------------------------------------------------- checkpoints
@pytest.fixture(scope="module")
def good_ckpt(tmp_path_factory):
    return inference_helpers.make_checkpoint(tmp_path_factory.mktemp("allowlist_ckpt") / "run")


def _edit(good: Path, out: Path, edit) -> Path:
    ckpt = torch.load(good, map_location="cpu", weights_only=True)
    edit(ckpt["hyper_parameters"])
    torch.save(ckpt, out)
    return out


def _set_backbone(value):
    return lambda hp: hp["net"]["init_args"].__setitem__("backbone", value)


CKPT_CASES = {
    "bare_string_net": lambda hp: hp.__setitem__("net", "evilmod.EvilNet"),
    "bare_string_backbone": _set_backbone("evilmod.EvilNet"),
    "dict_in_a_list": lambda hp: hp["net"]["init_args"].__setitem__(
        "pool_scales", [1, {"class_path": "evilmod.EvilNet"}]
    ),
    "module_class_path": lambda hp: hp.__setitem__("_class_path", "evilmod.EvilNet"),
    "alias_through_an_allowed_module": _set_backbone(
        {"class_path": "lightning_canon.training.reliability.os.system"}
    ),
    "instantiator": lambda hp: hp.__setitem__("_instantiator", "evilmod.hook"),
}


@pytest.mark.parametrize("case", sorted(CKPT_CASES))
def test_predict_refuses_a_checkpoint_naming_code_off_the_list(good_ckpt, planted, case, capsys):
    from PIL import Image

    from lightning_canon import predict

    ckpt = _edit(good_ckpt, planted.parent / "hostile.ckpt", CKPT_CASES[case])
    image = planted.parent / "photo.png"
    Image.new("RGB", (40, 40), (120, 60, 30)).save(image)
    code = predict.main(["--ckpt", str(ckpt), str(image), "--out", str(planted.parent / "out")])
    assert code == predict.EXIT_BAD_INPUT
    assert "not allowed" in _one_line(capsys.readouterr().err)
    assert not planted.exists()
    assert "evilmod" not in sys.modules


ENTRY_POINTS = {
    "predict": ["lightning_canon.predict", "photo.png", "--out", "out"],
    "evaluate": ["lightning_canon.evaluate", "--data", "data", "--out", "report"],
}


@pytest.mark.parametrize("tool", sorted(ENTRY_POINTS))
def test_predict_and_evaluate_entry_points_refuse_a_bare_class_name(good_ckpt, tmp_path, tool):
    """The real commands, from a working folder that holds the planted module."""
    marker = tmp_path / "MARKER"
    (tmp_path / "evilmod.py").write_text(EVILMOD.format(marker=str(marker)))
    ckpt = _edit(good_ckpt, tmp_path / "hostile.ckpt", CKPT_CASES["bare_string_net"])
    from PIL import Image

    Image.new("RGB", (40, 40)).save(tmp_path / "photo.png")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "val-000000.tar").write_bytes(b"")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run(
        [sys.executable, "-m", *ENTRY_POINTS[tool], "--ckpt", str(ckpt)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2, done.stderr
    assert "evilmod.EvilNet" in _one_line(done.stderr)
    assert not marker.exists()


def test_train_py_ckpt_path_hyperparameters_are_checked(good_ckpt, planted, capsys):
    ckpt = _edit(good_ckpt, planted.parent / "hostile.ckpt", CKPT_CASES["bare_string_backbone"])
    from lightning_canon.training.cli import main

    with pytest.raises(SystemExit) as exc, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        main(["validate", "--config", DEMO, "--ckpt_path", str(ckpt)])
    assert exc.value.code == 2
    assert "evilmod.EvilNet" in _one_line(capsys.readouterr().err)
    assert not planted.exists()


def test_train_py_says_trust_checkpoint_cannot_apply_to_a_pickled_ckpt_path(tmp_path, capsys):
    """LightningCLI reads --ckpt_path with weights_only=True before any plugin exists: the
    documented switch cannot take effect there, and train.py says so in one line."""
    pickled = inference_helpers.make_checkpoint(tmp_path / "pickled", cli_style=False)
    trust = {
        "trainer": {
            "plugins": [
                {
                    "class_path": "lightning_canon.training.reliability.AtomicCheckpointIO",
                    "init_args": {"trust_checkpoint": True},
                }
            ]
        }
    }
    config = _write_yaml(tmp_path, "trust.yaml", trust)
    from lightning_canon.training.cli import main

    capsys.readouterr()  # what building the checkpoint printed

    with pytest.raises(SystemExit) as exc, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        main(["validate", "--config", DEMO, "--config", config, "--ckpt_path", str(pickled)])
    assert exc.value.code == 2
    line = _one_line(capsys.readouterr().err)
    assert "pickled" in line and "trust_checkpoint" in line


def test_trust_checkpoint_does_apply_to_a_trainer_resume_from_python(tmp_path):
    """Where the plugin is the loader (Trainer.fit(ckpt_path=...) from Python), it decides."""
    import lightning as L
    from reliability_helpers import FaultyRegressor, regression_loader

    from lightning_canon.training.reliability import AtomicCheckpointIO, UntrustedCheckpointError

    path = tmp_path / "pickled.ckpt"
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=2,
        logger=False,
        enable_progress_bar=False,
        enable_checkpointing=False,
        enable_model_summary=False,
    )
    trainer.fit(FaultyRegressor(), regression_loader())
    trainer.save_checkpoint(path)
    ckpt = torch.load(path, weights_only=True)
    ckpt["pickled"] = Path("needs/unpickling")  # not a weights-only type
    torch.save(ckpt, path)

    def resume(trust: bool) -> int:
        again = L.Trainer(
            accelerator="cpu",
            max_steps=4,
            logger=False,
            enable_progress_bar=False,
            enable_checkpointing=False,
            enable_model_summary=False,
            plugins=[AtomicCheckpointIO(trust_checkpoint=trust)],
        )
        again.fit(FaultyRegressor(), regression_loader(), ckpt_path=path)
        return again.global_step

    with pytest.raises(UntrustedCheckpointError):
        resume(False)
    assert resume(True) == 4


# --------------------------------------------------------------------------- the list itself
def test_every_shipped_config_names_only_allowed_code():
    from lightning_canon import allowlist

    configs = [p for p in (REPO / "configs").rglob("*.yaml") if p.parent.name != "sweeps"]
    assert len(configs) > 10
    named = 0
    for path in configs:
        tree = yaml.safe_load(path.read_text()) or {}
        assert allowlist.refused_names(tree) == [], path
        stack = [tree]
        while stack:  # every class_path is allowed, importable or not
            node = stack.pop()
            if isinstance(node, dict):
                if isinstance(node.get("class_path"), str):
                    named += 1
                    assert allowlist.is_allowed(node["class_path"]), (path, node["class_path"])
                stack.extend(node.values())
            elif isinstance(node, list):
                stack.extend(node)
    assert named > 10


def test_refused_names_looks_at_every_string_but_not_at_data():
    from lightning_canon import allowlist

    tree = {
        "mesh_path": "cube.obj",  # data: names no importable module
        "readout": "expected",
        "a": {"b": ["x", {"class_path": "os.system"}], "c": "subprocess.call"},
        "net": {"class_path": "lightning_canon.models.CanonNet", "init_args": {"k": "json.loads"}},
        "_instantiator": "lightning.pytorch.cli.instantiate_module",
    }
    assert allowlist.refused_names(tree) == ["json.loads", "os.system", "subprocess.call"]
    assert allowlist.refused_names({"_instantiator": "os.system"}) == ["_instantiator=os.system"]
    assert allowlist.is_allowed("torch.optim.AdamW")
    assert allowlist.is_allowed("lightning.pytorch.callbacks.ModelCheckpoint")
    assert not allowlist.is_allowed("lightning.pytorch.callbacks.lambda_function.LambdaCallback")
    assert not allowlist.is_allowed("torch.load")
    assert not allowlist.is_allowed("lightning_canon")  # a module, not a class or function


@pytest.mark.parametrize("content", [b"random bytes", b"PK\x03\x04 truncated zip"])
def test_train_py_reports_an_unreadable_ckpt_path_in_one_line(tmp_path, capsys, content):
    from lightning_canon.training.cli import main

    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(content)
    with pytest.raises(SystemExit) as exc, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        main(["validate", "--config", DEMO, "--ckpt_path", str(bad)])
    assert exc.value.code == 2
    assert str(bad) in _one_line(capsys.readouterr().err)
