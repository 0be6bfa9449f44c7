"""What cmde imports is what it declares.

Every third-party import in ``src/cmde`` (and every ``_target_`` of the packaged configs) maps, by
``importlib.metadata.packages_distributions()``, to a distribution that ``pyproject.toml`` declares:
for every install where the import stands outside a ``with extra(...)`` block
(:mod:`cmde.core.extras`), for that extra where it stands inside one, which must be in a function
(the feature), never at a module's top. A planted undeclared import, an extra's import at a
module's top and an import of another extra's package are each caught. With an extra's modules
hidden, each feature ends in the one-line hint naming the extra.
"""

from __future__ import annotations

import ast
import shutil
import sys
from dataclasses import dataclass
from importlib.metadata import packages_distributions
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomllib
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from cmde.core.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "cmde"


def declared(pyproject: Path = ROOT / "pyproject.toml") -> dict[str | None, set[str]]:
    """None → the distributions every install gets; extra → those ``pip install 'cmde[extra]'``
    adds (``cmde[other]`` expanded), all canonical names."""
    project = tomllib.loads(pyproject.read_text())["project"]
    raw = {None: project["dependencies"], **project["optional-dependencies"]}

    def expand(extra: str | None, seen: frozenset = frozenset()) -> set[str]:
        names = set()
        for line in raw[extra]:
            req = Requirement(line)
            if canonicalize_name(req.name) == canonicalize_name(project["name"]):
                names |= {n for e in req.extras if e not in seen for n in expand(e, seen | {e})}
            else:
                names.add(canonicalize_name(req.name))
        return names

    return {extra: expand(extra) for extra in raw}


@dataclass(frozen=True)
class Import:
    """A third-party import: where, the top-level module, and the extra whose block holds it
    (None: outside any), and whether it stands in a function."""

    where: str
    module: str
    extra: str | None
    in_function: bool


def _extra_of(node: ast.With) -> str | None:
    for item in node.items:
        call = item.context_expr
        if isinstance(call, ast.Call) and getattr(call.func, "id", getattr(call.func, "attr", None)) == "extra":
            first = call.args[0] if call.args else None
            return first.value if isinstance(first, ast.Constant) else "?"
    return None


def _visit(node: ast.AST, where: str, package: str, extra: str | None, in_function: bool) -> list[Import]:
    found = []
    if isinstance(node, ast.Import | ast.ImportFrom):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
        for name in names if not getattr(node, "level", 0) else []:
            top = name.split(".")[0]
            if top not in sys.stdlib_module_names and top != package:
                found.append(Import(f"{where}:{node.lineno}", top, extra, in_function))
    if isinstance(node, ast.With):
        extra = _extra_of(node) or extra
    in_function = in_function or isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda)
    for child in ast.iter_child_nodes(node):
        found += _visit(child, where, package, extra, in_function)
    return found


def imports(package: Path) -> list[Import]:
    """Every import of a module outside the standard library and the package, in ``package``'s
    Python files."""
    found = []
    for path in sorted(package.rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        found += _visit(tree, str(path.relative_to(package.parent)), package.name, None, False)
    return found


def _targets(node: Any, where: str) -> list[Import]:
    if isinstance(node, list):
        return [i for value in node for i in _targets(value, where)]
    if not isinstance(node, dict):
        return []
    target = node.get("_target_")
    own = [Import(where, target.split(".")[0], None, True)] if isinstance(target, str) and "${" not in target else []
    return own + [i for value in node.values() for i in _targets(value, where)]


def targets(conf: Path) -> list[Import]:
    """The modules the packaged configs' ``_target_`` values import (for every install)."""
    return [
        i
        for path in sorted(conf.rglob("*.yaml"))
        for document in yaml.safe_load_all(path.read_text())
        for i in _targets(document, f"conf/{path.relative_to(conf)}")
    ]


def problems(found: list[Import], declared: dict[str | None, set[str]], package: str = "cmde") -> list[str]:
    """One line per import that the declared distributions do not cover."""
    owners = packages_distributions()
    out = []
    for imp in found:
        if imp.module == package:
            continue
        dists = {canonicalize_name(d) for d in owners.get(imp.module, [])}
        if imp.extra is not None and imp.extra not in declared:
            out.append(f"{imp.where}: {imp.module} in a block of extra {imp.extra!r}, which pyproject.toml lacks")
        elif imp.extra is not None and not imp.in_function:
            out.append(f"{imp.where}: {imp.module} of extra {imp.extra!r} at the module's top (not in its feature)")
        elif not dists:
            out.append(f"{imp.where}: {imp.module} is installed by no distribution here")
        elif not dists & declared[imp.extra]:
            whose = sorted(e or "every install" for e, names in declared.items() if dists & names)
            place = f"extra {imp.extra!r}" if imp.extra else "every install (outside a `with extra(...)` block)"
            declared_by = f"; declared by {', '.join(whose)}" if whose else "; declared nowhere"
            out.append(f"{imp.where}: {imp.module} ({', '.join(sorted(dists))}) not declared for {place}{declared_by}")
    return out


def test_every_import_of_the_package_and_its_configs_is_declared():
    found = imports(PACKAGE) + targets(PACKAGE / "conf")
    assert {"torch", "pydantic", "cv2", "gradio", "plyfile", "rerun"} <= {i.module for i in found}
    assert {i.module for i in found if i.where.startswith("conf/")} == {"cmde", "lightning", "torch"}
    assert problems(found, declared()) == []


def test_a_planted_undeclared_import_is_caught(tmp_path):
    copy = tmp_path / "cmde"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__", "conf"))
    (copy / "data" / "planted.py").write_text(
        "import jsonschema\n"  # installed here (dev), declared for no install
        "from cmde.core.extras import extra\n"
        "with extra('viz', 'x'):\n"
        "    import plyfile\n"  # an extra's package at the module's top
        "def feature():\n"
        "    with extra('viz', 'x'):\n"
        "        import gradio\n"  # the demo extra's package in viz's block
        "    import huggingface_hub\n"  # an extra's package outside any block
        "    with extra('hub', 'y'):\n"
        "        import huggingface_hub\n"  # as it should be
    )
    found = problems(imports(copy), declared())
    assert [line.split(": ", 1)[0] for line in found] == [f"cmde/data/planted.py:{n}" for n in (1, 4, 7, 8)]
    assert found[0].endswith(
        "jsonschema (jsonschema) not declared for every install (outside a `with extra(...)` block); declared by dev"
    )
    assert "at the module's top" in found[1]
    assert "not declared for extra 'viz'; declared by demo" in found[2]
    assert "declared by dev, hub" in found[3]


def test_a_dependency_dropped_from_pyproject_is_caught(tmp_path):
    text = (ROOT / "pyproject.toml").read_text()
    assert '    "filelock>=3.12",\n' in text
    (tmp_path / "pyproject.toml").write_text(text.replace('    "filelock>=3.12",\n', ""))
    (found,) = problems(imports(PACKAGE), declared(tmp_path / "pyproject.toml"))
    assert found.startswith("cmde/training/derived_data.py:")
    assert found.endswith(
        "filelock (filelock) not declared for every install (outside a `with extra(...)` block); declared nowhere"
    )


@pytest.fixture
def hidden(monkeypatch):
    """Make the named modules unimportable (as if their extra were not installed)."""

    def hide(*modules: str) -> None:
        for name in list(sys.modules):
            if name.split(".")[0] in modules:
                monkeypatch.delitem(sys.modules, name)
        for name in modules:
            monkeypatch.setitem(sys.modules, name, None)

    return hide


def test_each_extra_missing_is_one_line_naming_it(hidden, tmp_path):
    from cmde.cli.demo import page
    from cmde.cli.export import check_onnx
    from cmde.files.scene3d import Recording, write_ply
    from cmde.models import DepthAnything
    from cmde.models.finetune import apply_finetune
    from cmde.models.hub import resolve

    hidden("plyfile", "rerun", "huggingface_hub", "peft", "gradio", "onnxruntime")
    cases = {
        "pointcloud=true needs plyfile: pip install 'cmde[viz]'": lambda: write_ply(
            tmp_path / "a.ply", np.zeros((1, 3)), np.zeros((1, 3), np.uint8)
        ),
        "viewer=rerun needs rerun: pip install 'cmde[viz]'": lambda: Recording(tmp_path / "a.rrd"),
        "'hf://a/b' (a hub name) needs huggingface_hub: pip install 'cmde[hub]'": lambda: resolve("hf://a/b"),
        "model.finetune=lora needs peft: pip install 'cmde[lora]'": lambda: apply_finetune(
            DepthAnything("tiny"), "lora"
        ),
        "cmde-demo needs gradio: pip install 'cmde[demo]'": lambda: page(None, [], tmp_path),
        "format=onnx needs onnxruntime: pip install 'cmde[export]'": lambda: check_onnx(None, tmp_path, []),
    }
    for message, call in cases.items():
        with pytest.raises(ConfigError) as err:
            call()
        assert str(err.value) == message
    assert list(tmp_path.iterdir()) == []
