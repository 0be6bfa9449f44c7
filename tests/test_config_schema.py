"""Every config value is checked before a command starts: a fuzz over every leaf of every entry
point's default config, the schema rules by hand, the generated key docs, and the commands
themselves on bad values (exit 2, the key named, nothing rendered or written)."""

from __future__ import annotations

import copy
import dataclasses
import functools
import importlib
import json
import math
import re
import subprocess
import typing
from pathlib import Path
from typing import Annotated, Any, Literal

import commands
import jsonschema
import pydantic
import pytest
import torch
from omegaconf import OmegaConf

from cmde.cli import config_keys
from cmde.config.runner import CONFIG_DIR, ENTRY_POINTS, compose
from cmde.config.schema import MISSING, UNRESOLVED, Leaf, check, checked, plain, problems, walk
from cmde.config.values import DepthRange, Ordered, PositiveInt, Range, mismatch
from cmde.core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]

for module in config_keys.ENTRY_MODULES:
    importlib.import_module(module)


def _bad_values(hint: Any) -> list[Any]:
    """Values that ``hint`` must refuse: one of another type and, where it has a range or
    choices, one outside them."""
    constraints: list[Any] = []
    while typing.get_origin(hint) is Annotated:
        constraints += list(typing.get_args(hint)[1:])
        hint = typing.get_args(hint)[0]
    options = (
        [a for a in typing.get_args(hint) if a is not type(None)]
        if typing.get_origin(hint) in (typing.Union, __import__("types").UnionType)
        else [hint]
    )
    if len(options) > 1:
        return [{"not": "this"}]
    base = options[0]
    out: list[Any] = {bool: ["flase", 2], int: ["x", 1.5], float: ["abc", True], str: [[1, 2]]}.get(base, [])
    if typing.get_origin(base) is Literal:
        out = ["nonsense" if isinstance(typing.get_args(base)[0], str) else 99]
    if typing.get_origin(base) in (tuple, list):
        out = ["x"]
    for c in constraints:
        if isinstance(c, Range) and c.lo is not None:
            out.append(c.lo if c.lo_open else (c.lo - 1 if base is int else c.lo - 0.5))
        if isinstance(c, Range) and c.hi is not None:
            out.append(c.hi if c.hi_open else c.hi + 1)
        if isinstance(c, Ordered):
            out.append([5.0, 1.0])
    return out


REQUIRED = {
    "evaluate": ["ckpt=a.ckpt"],
    "export": ["ckpt=a.ckpt"],
    "predict": ["ckpt=a.ckpt", "input=b"],
    "demo": ["ckpt=a.ckpt"],
}
VALUES = {name: plain(compose(name, REQUIRED.get(name, []))) for name in ENTRY_POINTS}


def _cases() -> list:
    """Every bad value of every leaf; the first of each leaf runs in the default suite, the
    others are ``slow``."""
    cases = []
    for name, schema in ENTRY_POINTS.items():
        for leaf in walk(VALUES[name], schema):
            if isinstance(leaf, Leaf) and leaf.value is not MISSING and leaf.value is not UNRESOLVED:
                cases += [
                    pytest.param(
                        name, leaf.key, bad, id=f"{name}:{leaf.key}={bad!r}", marks=[pytest.mark.slow] if i else []
                    )
                    for i, bad in enumerate(_bad_values(leaf.hint))
                ]
    return cases


CASES = _cases()


def _set(values: dict, key: str, value: Any) -> None:
    parts = [int(p) if p.isdigit() else p for p in re.findall(r"[^.\[\]]+", key)]
    node = values
    for part in parts[:-1]:
        node = node[part]
    node[parts[-1]] = value


def test_the_fuzz_covers_every_entry_point_with_enough_cases() -> None:
    assert {case.values[0] for case in CASES} == set(ENTRY_POINTS)
    assert len(CASES) >= 200, len(CASES)


@pytest.mark.parametrize("name,key,bad", CASES)
def test_a_bad_value_is_one_config_error_naming_its_key(name: str, key: str, bad: Any) -> None:
    values = copy.deepcopy(VALUES[name])
    _set(values, key, bad)
    with pytest.raises(ConfigError) as err:
        check(values, ENTRY_POINTS[name])
    message = str(err.value)
    assert message.startswith(key), message
    assert "\n" not in message


@pytest.mark.parametrize("name", list(ENTRY_POINTS))
def test_the_default_configs_pass(name: str) -> None:
    check(compose(name, REQUIRED.get(name, [])), ENTRY_POINTS[name])


def test_the_rules_by_hand() -> None:
    assert mismatch(True, bool) is None and mismatch("true", bool) and mismatch(1, bool)
    assert mismatch(3, float) is None and mismatch(3.5, int) and mismatch(True, int)
    assert mismatch(0, PositiveInt) == "an integer ≥ 1" and mismatch(None, PositiveInt | None) is None
    assert mismatch(math.nan, Annotated[float, Range(0)]) and mismatch(math.inf, Annotated[float, Range(0)])
    assert mismatch([1.0, 2.0], DepthRange) is None and mismatch([2.0, 2.0], DepthRange) and mismatch([1.0], DepthRange)
    assert mismatch("median", Literal["median", "none"]) is None and mismatch(1, Literal["1"])
    assert mismatch([1, 2], list[PositiveInt]) is None and mismatch([1, 0], list[PositiveInt])


def test_a_misspelt_key_is_an_error_with_the_close_match() -> None:
    cfg = compose("train", ["+model.chh=true", "+data.reader.lable=depth", "+data.prepare.benchmark.framez=3"])
    found = problems(plain(cfg), ENTRY_POINTS["train"])
    assert any(p.startswith("model.chh: not a key") and "did you mean ch?" in p for p in found), found
    assert any(p.startswith("data.reader.lable") and "did you mean label?" in p for p in found), found  # via **kwargs
    assert any(p.startswith("data.prepare.benchmark.framez") and "frames" in p for p in found), found
    assert len(found) == 3


def test_every_bad_value_is_counted_in_the_one_line() -> None:
    cfg = compose("train", ["model.ch=flase", "loss.cal=2", "seed=x"])
    with pytest.raises(
        ConfigError, match=r"^model\.ch='flase': expected a boolean .* \(and 2 more: loss\.cal, seed\)$"
    ):
        check(cfg, ENTRY_POINTS["train"])


REGENERATE = "python -m cmde.cli.config_keys out=docs/config-keys.md schemas=docs/config-schema"


def test_the_key_docs_are_generated_from_the_schemas() -> None:
    assert (ROOT / "docs" / "config-keys.md").read_text(encoding="utf-8") == config_keys.document() + "\n", (
        f"docs/config-keys.md is stale: {REGENERATE}"
    )
    for name in ENTRY_POINTS:
        written = json.loads((ROOT / "docs" / "config-schema" / f"{name}.schema.json").read_text(encoding="utf-8"))
        generated = json.loads(json.dumps(config_keys.schema(name)))
        assert written == generated, f"docs/config-schema/ is stale: {REGENERATE}"


@functools.cache
def _json_schema(name: str, overrides: tuple[str, ...] = ()) -> dict:
    return config_keys.schema(name, [*REQUIRED.get(name, []), *overrides])


def _resolved(name: str, overrides: list[str] = ()) -> dict:
    """A composed config as a job resolves it (``paths`` set as a run would)."""
    cfg = compose(name, [*REQUIRED.get(name, []), *overrides])
    for key in cfg.paths:
        cfg.paths[key] = f"/runs/{key}"
    values = OmegaConf.to_container(cfg, resolve=True)
    values.pop("hydra", None)
    return values


GIVEN = {"unimatch": ["ensemble.checkpoints=[a.pth,b.pth]"], "mixed": ["ensemble.checkpoints=[a.pth,b.pth]"]}
SHIPPED = [
    *[(name, []) for name in ENTRY_POINTS],
    *[
        ("train", [f"{group}={p.stem}", *GIVEN.get(p.stem, [])])
        for group in config_keys.GROUPS
        for p in (CONFIG_DIR / group).glob("*.yaml")
    ],
    *[("train", [f"experiment={p.stem}"]) for p in (CONFIG_DIR / "experiment").glob("*.yaml")],
]


@pytest.mark.parametrize("name,overrides", SHIPPED, ids=[f"{n}:{' '.join(o)}" for n, o in SHIPPED])
def test_the_json_schemas_accept_every_shipped_config(name: str, overrides: list[str]) -> None:
    validator = jsonschema.Draft202012Validator(_json_schema(name, tuple(overrides)))
    errors = list(validator.iter_errors(_resolved(name, overrides)))
    assert not errors, [f"{list(e.path)}: {e.message}" for e in errors]


def test_the_json_schemas_refuse_the_fuzz_values_that_json_can_express() -> None:
    """Every bad value of the default-suite fuzz, but a pair given as [hi, lo] (JSON Schema
    cannot compare two items) and a mapping where a key also takes an object (e.g. Lightning's
    ``Accelerator``), which a config writes as a node."""
    validators = {name: jsonschema.Draft202012Validator(_json_schema(name)) for name in ENTRY_POINTS}
    resolved = {name: _resolved(name) for name in ENTRY_POINTS}
    accepted = []
    for name, key, bad in (case.values for case in CASES if not case.marks):
        values = copy.deepcopy(resolved[name])
        _set(values, key, bad)
        if validators[name].is_valid(values):
            accepted.append((name, key, bad))
    assert accepted and all(bad in ([5.0, 1.0], {"not": "this"}) for _, _, bad in accepted), accepted
    values = copy.deepcopy(resolved["train"])
    values["model"]["chh"] = True
    assert not validators["train"].is_valid(values)  # a misspelt key, as check() refuses it


def _run(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    return commands.run([*args, f"paths.log_dir={tmp_path / 'logs'}"], cwd=ROOT, timeout=300)


def test_bad_training_values_stop_before_anything_is_built(tmp_path: Path) -> None:
    bad = ["model.ch=flase", "loss.cal=2", "trainer.max_epochs=-3", "data.batch_size=0", "seed=x"]
    proc = _run(["train.py", *bad], tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("error: ") and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    for key in ("model.ch", "loss.cal", "trainer.max_epochs", "data.batch_size", "seed"):
        assert key in line, line
    assert not (tmp_path / "logs" / "cache").exists()  # no benchmark rendered, no sidecar written


def test_a_sweep_whose_every_job_shares_a_bad_value_stops_once_before_its_first_job(tmp_path: Path) -> None:
    proc = _run(["train.py", "-m", "model.ch=flase", "seed=0,1", f"hydra.sweep.dir={tmp_path / 'sweep'}"], tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.count("error: ") == 1 and "every job of this sweep would stop: model.ch='flase'" in proc.stderr
    assert not list((tmp_path / "sweep").glob("*/train.log"))  # no job started


@pytest.mark.parametrize(
    "name",
    [
        "not-a-checkpoint.ckpt",
        pytest.param("empty.pth", marks=pytest.mark.slow),
        pytest.param("truncated.safetensors", marks=pytest.mark.slow),
    ],
)  # test_file_errors
def test_a_file_that_is_not_a_checkpoint_stops_predict_naming_it(name: str, tmp_path: Path) -> None:
    path = tmp_path / name
    if name.endswith(".ckpt"):
        path.write_text("hello, I am a text file")
    elif name.endswith(".safetensors"):
        torch.save({"state_dict": {"w": torch.zeros(256, 256)}}, path)
        path.write_bytes(path.read_bytes()[:1000])
    else:
        path.write_bytes(b"")
    proc = _run(["-m", "cmde.cli.predict", f"ckpt={path}", f"input={tmp_path}", f"out={tmp_path / 'out'}"], tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert str(path) in proc.stderr.strip().splitlines()[-1] and "Traceback" not in proc.stderr


def test_hydra_runtime_keys_outside_a_job_are_left_unchecked():
    """Outside a Hydra job, a key that resolves through ``${hydra:…}`` (even by way of another
    key) is left for the job; ``plain`` knows it only from Hydra's wording, which this pins."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.create({"out": "${hydra:runtime.output_dir}", "ckpt": "${out}/checkpoints", "seed": "${s}", "s": 1})
    values = plain(cfg)
    assert values["out"] is UNRESOLVED and values["ckpt"] is UNRESOLVED and values["seed"] is UNRESOLVED
    with pytest.raises(ConfigError, match="^bad: "):
        plain(OmegaConf.create({"bad": "${oc.env:CMDE_NO_SUCH_VARIABLE}"}))


def test_the_schema_of_one_composition_is_printed(capsys) -> None:
    config_keys.main(["schema=train", "data=hamlyn", "model.ch=false"])
    printed = json.loads(capsys.readouterr().out)
    assert printed["title"] == "python train.py data=hamlyn model.ch=false"
    assert printed["properties"]["data"]["properties"]["reader"]["additionalProperties"] is False
    assert printed["properties"]["model"]["properties"]["ch"]["default"] is False
    with pytest.raises(SystemExit) as exit_:
        config_keys.main(["schema=trian"])
    assert exit_.value.code == 2 and "schema=trian: not a command's config" in capsys.readouterr().err


@checked
def _pair(span: DepthRange, depth: float = 1.0, *, name: str = "x") -> tuple:
    if name == "body":  # a ValidationError of the body's own: not a wrong argument
        pydantic.TypeAdapter(int).validate_python("a")
    return span, depth


@checked
@dataclasses.dataclass
class _Settings:
    count: PositiveInt = 1
    span: DepthRange = (1.0, 2.0)
    weights: dict[str, PositiveInt] = dataclasses.field(default_factory=dict)


def test_a_python_caller_gets_the_config_rules_through_pydantic_validate_call():
    """``@checked`` is pydantic's ``validate_call`` over the hints as a config reads them: the
    function runs on the validated arguments (a list for a tuple, an integer for a float), a
    wrong value is one line naming the owner and the parameter, a wrong call stays a TypeError,
    and a ValidationError raised inside the body is not mistaken for a wrong argument."""
    assert _pair([1, 2], 3) == ((1.0, 2.0), 3.0)
    with pytest.raises(ConfigError, match=r"^_pair: span=\[2, 1\]: expected a list \[lo, hi\] with lo < hi, both ≥ 0$"):
        _pair([2, 1])  # the pair's order: a predicate pydantic 2.14 drops if its group also yields a JSON Schema
    with pytest.raises(ConfigError, match=r"^_pair: depth=true: expected a number$"):
        _pair((1, 2), depth=True)
    with pytest.raises(TypeError, match="missing 1 required positional argument: 'span'"):
        _pair()
    with pytest.raises(pydantic.ValidationError, match="int_parsing"):
        _pair((1, 2), name="body")
    assert _Settings(2, [0, 5]) == _Settings(count=2, span=(0.0, 5.0))
    with pytest.raises(ConfigError, match=r"^_Settings: count=0: expected an integer ≥ 1$"):
        _Settings(count=0)
    with pytest.raises(ConfigError, match=r"^_Settings: weights\.a=0: expected an integer ≥ 1$"):
        _Settings(weights=OmegaConf.create({"a": 0}))  # a mapping: the walk's keys and words
