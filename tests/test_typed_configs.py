"""Each config typed once: the dataclass of a command is its schema, the YAML holds the values, and
no code restates a default. Every command's composed config becomes its typed object; no field of
a command's dataclass has a default but an optional group's None; no ``.get(key, default)`` stands
in ``cmde/cli/``; ``predict()`` takes its config; a range of one concept is one alias."""

from __future__ import annotations

import ast
import dataclasses
import typing
from pathlib import Path

import pytest
from test_dependencies import PACKAGE

from cmde.cli import config_keys
from cmde.cli.predict import PredictConfig, predict
from cmde.config.runner import ENTRY_POINTS, compose, configured
from cmde.config.typed import typed
from cmde.core.errors import ConfigError

for module in config_keys.ENTRY_MODULES:  # each registers its schema
    __import__(module)

REQUIRED = {  # the keys a command needs given (??? in its YAML)
    "evaluate": ["ckpt=a.ckpt"],
    "export": ["ckpt=a.ckpt"],
    "predict": ["ckpt=a.ckpt", "input=b", "out=c"],
    "demo": ["ckpt=a.ckpt"],
}


@pytest.mark.parametrize("name", sorted(config_keys.COMMANDS))
def test_every_command_s_config_is_its_typed_object(name, tmp_path):
    schema = ENTRY_POINTS[name]
    cfg = compose(name, [f"paths.log_dir={tmp_path}", "paths.output_dir=" + str(tmp_path), *REQUIRED.get(name, [])])
    built = typed(cfg, schema)
    assert isinstance(built, schema)
    for field in dataclasses.fields(schema):
        if field.init and field.name in cfg and field.name != "paths":
            value = getattr(built, field.name)
            assert not isinstance(value, str) or "${" not in value, (name, field.name, value)  # resolved


def _own_fields(schema: type) -> list[dataclasses.Field]:
    """The fields a command's dataclass declares itself (a library base's, e.g. SynthConfig's, not)."""
    inherited = {
        f.name for base in schema.__mro__[1:] if dataclasses.is_dataclass(base) for f in dataclasses.fields(base)
    }
    return [f for f in dataclasses.fields(schema) if f.name not in inherited]


@pytest.mark.parametrize("name", sorted(config_keys.COMMANDS))
def test_no_command_dataclass_restates_a_yaml_value(name):
    """Only an optional group (null on the command line: absent) has a default, and it is None."""
    schema = ENTRY_POINTS[name]
    for field in _own_fields(schema):
        if field.default is not dataclasses.MISSING or field.default_factory is not dataclasses.MISSING:
            assert field.default is None, f"{schema.__name__}.{field.name} = {field.default!r}: the YAML's value"


def _gets_with_a_default(path: Path) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get":
            receiver = ast.unparse(node.func.value)
            if receiver.startswith("cfg") and (len(node.args) > 1 or node.keywords):
                found.append(f"{path.name}:{node.lineno}: {ast.unparse(node)}")
    return found


def test_no_command_restates_a_default_when_it_reads_its_config(tmp_path):
    found = [line for path in sorted((PACKAGE / "cli").glob("*.py")) for line in _gets_with_a_default(path)]
    assert found == []
    planted = tmp_path / "planted.py"
    planted.write_text("def main(cfg):\n    return cfg.get('test', True), cfg.data.get('root')\n")
    assert _gets_with_a_default(planted) == ["planted.py:2: cfg.get('test', True)"]


def test_predict_takes_its_config_and_python_gets_the_yaml_s_values(tmp_path):
    assert list(typing.get_type_hints(predict)) == ["cfg", "model", "return"]
    cfg = configured("predict", PredictConfig, ckpt="a.ckpt", input=tmp_path / "in", out=tmp_path / "out")
    assert (cfg.batch_size, cfg.memory, cfg.fov, cfg.device) == (4, 0.9, 70.0, "auto")  # conf/predict.yaml's
    assert cfg.input == str(tmp_path / "in")
    with pytest.raises(ConfigError, match=r"^memory=1\.5: expected a number in \[0, 1\]$"):
        configured("predict", PredictConfig, ckpt="a", input="b", out="c", memory=1.5)
    with pytest.raises(ConfigError, match=r"^batchsize: not a key .*did you mean batch_size\?"):
        configured("predict", PredictConfig, ckpt="a", input="b", out="c", batchsize=2)


def test_a_concept_s_range_is_defined_once():
    """The stabiliser's memory, the pinhole's field of view: one alias each, used by every schema."""
    from cmde.cli.demo import DemoConfig
    from cmde.config.values import FieldOfView
    from cmde.video.stabiliser import Memory, Stabiliser

    hints = {cls: typing.get_type_hints(cls, include_extras=True) for cls in (PredictConfig, DemoConfig, Stabiliser)}
    assert hints[PredictConfig]["memory"] == hints[Stabiliser]["memory"] == Memory
    assert hints[PredictConfig]["fov"] == hints[DemoConfig]["fov"] == FieldOfView
    with pytest.raises(ConfigError, match="memory=1.5"):
        Stabiliser(memory=1.5)
