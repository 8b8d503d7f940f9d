"""Security: shards never unpickle, config files cannot run code."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import yaml
from omegaconf.errors import UnsupportedInterpolationType
from test_pipeline import write_shards

from lightning_canon.data import schema
from lightning_canon.data.datamodule import StratifiedViews
from lightning_canon.data.pipeline import GroupStream

REPO = Path(__file__).resolve().parents[2]
DEMO = str(REPO / "configs" / "demo.yaml")
PICKLE = b"\x80\x04\x95\x1f\x00\x00\x00\x00\x00\x00\x00\x8c\x02os\x8c\x06system\x93."


def test_pickle_hidden_in_a_view_the_training_stream_never_uses_is_refused(tmp_path):
    def hide(sample, s, i):
        sample["05.rgb.pkl"] = PICKLE  # view 5 of 6: never among the 2 stratified views below

    paths = write_shards(tmp_path, shards=1, groups_per_shard=2, edit=hide, V=6, size=32, P=20)
    stream = GroupStream(
        paths,
        lambda group, rng: {"views": group.meta.num_views},
        batch_size=1,
        select_views=lambda meta, rng: np.array([0, 1]),
    )
    with pytest.raises(schema.UnsafeShardError, match="05.rgb.pkl"):
        list(stream)
    stream.select_views = StratifiedViews(2)  # the datamodule's selector: same answer
    with pytest.raises(schema.UnsafeShardError):
        list(stream)


def _parse(tmp_path: Path, *args: str) -> None:
    from lightning_canon.training.cli import main

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        main(["--config", DEMO, *args], run=False)


HOSTILE_ARGS = {
    "model_function": ["--model", "os.system"],
    "model_builtin": ["--model.class_path", "builtins.eval"],
    "net_function": ["--model.init_args.net.class_path", "os.system"],
    "callback_function": ["--trainer.callbacks+=os.system"],
    "data_function": ["--data", "subprocess.call"],
}


@pytest.mark.parametrize("case", sorted(HOSTILE_ARGS))
def test_class_path_must_name_a_subclass_of_the_declared_type(tmp_path, capsys, case):
    with pytest.raises(SystemExit) as exc:
        _parse(tmp_path, *HOSTILE_ARGS[case])
    assert exc.value.code == 2
    assert "error:" in capsys.readouterr().err


def test_yaml_python_tags_and_unknown_resolvers_do_not_run(tmp_path):
    witness = tmp_path / "pwned"
    tagged = tmp_path / "tagged.yaml"
    tagged.write_text(f'seed_everything: !!python/object/apply:os.system ["touch {witness}"]\n')
    with pytest.raises(SystemExit):
        _parse(tmp_path, "--config", str(tagged))
    resolver = tmp_path / "resolver.yaml"
    command = f'${{eval:\'__import__("os").system("touch {witness}")\'}}'
    resolver.write_text(yaml.safe_dump({"data": {"init_args": {"train_shards": command}}}))
    with pytest.raises(UnsupportedInterpolationType, match="eval"):
        _parse(tmp_path, "--config", str(resolver))
    assert not witness.exists()
