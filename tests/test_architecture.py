"""The shape of the package: imports run one way.

file formats → data readers → stereo, models → losses, metrics → LightningModules → builder →
Python API → entry points → the package's ``__init__``. Every import in ``src/cmde`` is parsed
(function-local ones included); an import may only reach the same layer or a lower one,
``data/`` never imports ``stereo/`` or the derived-data builder, and the graph of folders and
top-level modules has no cycle.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = SRC / "cmde"

# (layer name, module prefixes); the longest matching prefix decides a module's layer ("cmde"
# itself is only the package's __init__, so that a new module must be placed here explicitly)
LAYERS = [
    (
        "foundations",
        [
            "cmde.errors",
            "cmde.schema",
            "cmde.allocator",
            "cmde.config",
            "cmde.resume",
            "cmde.optim",
            "cmde.geometry",
            "cmde.label_confidence",
            "cmde.files",
            "cmde.video",
        ],
    ),
    ("data readers", ["cmde.data", "cmde.synth"]),
    ("stereo matchers, depth models", ["cmde.stereo", "cmde.models"]),
    ("losses, metrics", ["cmde.losses", "cmde.metrics"]),
    ("LightningModules", ["cmde.module", "cmde.calibrate"]),
    ("builder", ["cmde.prepare"]),
    ("Python API", ["cmde.api", "cmde.sequences", "cmde.prior", "cmde.regime"]),
    (
        "entry points",
        [
            "cmde.train",
            "cmde.evaluate",
            "cmde.sidecars",
            "cmde.synth.__main__",
            "cmde.stereo.train",
            "cmde.data.check",
            "cmde.report",
            "cmde.predict",
            "cmde.export",
            "cmde.label_quality",
            "cmde.config_keys",
            "cmde.confidence",
        ],
    ),
    ("the package's own names (cmde.load)", ["cmde"]),
]


def module_names() -> dict[str, Path]:
    names = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        names[".".join(parts)] = path
    return names


def imports(modules: dict[str, Path]) -> set[tuple[str, str]]:
    """(importer, imported) for every import of a cmde module anywhere in a file."""
    edges = set()
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                # `from cmde import files` imports the module cmde.files
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for target in targets:
                while target and target not in modules:  # `import cmde.synth.render as r` etc.
                    target = target.rpartition(".")[0]
                if target.startswith("cmde") and target != name:
                    edges.add((name, target))
    return edges


def layer(module: str) -> int:
    best, found = -1, None
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            inside = module == prefix or (prefix != "cmde" and module.startswith(prefix + "."))
            if inside and len(prefix) > best:
                best, found = len(prefix), index
    assert found is not None, module
    return found


def unit(module: str) -> str:
    """A folder (cmde.data, cmde.stereo, …) or a top-level module."""
    return ".".join(module.split(".")[:2])


def violations(edges: set[tuple[str, str]], modules: dict[str, Path]) -> list[str]:
    found = []
    for a, b in sorted(edges):
        if layer(b) > layer(a):
            found.append(f"{a} ({LAYERS[layer(a)][0]}) imports {b} ({LAYERS[layer(b)][0]}), a higher layer")
        if unit(a) == "cmde.data" and unit(b) in ("cmde.stereo", "cmde.prepare"):
            found.append(f"{a} imports {b}: data/ only reads")
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        if unit(a) != unit(b) and unit(a) != "cmde" and unit(b) != "cmde":
            graph.setdefault(unit(a), set()).add(unit(b))
    for a in graph:
        for b in graph[a]:
            if a in graph.get(b, ()):
                found.append(f"{a} and {b} import each other")
    state: dict[str, int] = {}

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                found.append("import cycle: " + " → ".join(path[path.index(nxt) :] + [nxt]))
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    return found


@pytest.fixture(scope="module")
def graph() -> tuple[dict[str, Path], set[tuple[str, str]]]:
    modules = module_names()
    return modules, imports(modules)


def test_imports_run_one_way(graph):
    modules, edges = graph
    assert len(edges) > 50  # the parser sees the real imports (lazy ones included)
    assert violations(edges, modules) == []


def test_every_module_has_a_layer(graph):
    modules, _ = graph
    for name in modules:
        layer(name)
    with pytest.raises(AssertionError):  # an unplaced module is an error, not the bottom layer
        layer("cmde.newcomer")


def test_the_check_catches_what_it_forbids(graph):
    modules, edges = graph
    assert ("cmde.data.datamodule", "cmde.data.base") in edges
    assert ("cmde.models.checkpoints", "cmde.files.checkpoint") in edges
    upward = {("cmde.data.base", "cmde.stereo.ensemble")}
    assert any("data/ only reads" in v for v in violations(edges | upward, modules))
    assert any("higher layer" in v for v in violations(edges | {("cmde.metrics", "cmde.module")}, modules))
    assert any(
        "import each other" in v
        for v in violations(
            edges | {("cmde.models.heads", "cmde.stereo.sgbm"), ("cmde.stereo.sgbm", "cmde.models.heads")}, modules
        )
    )
    assert any(
        "cycle" in v
        for v in violations(
            edges
            | {
                ("cmde.files.images", "cmde.geometry"),
                ("cmde.geometry", "cmde.label_confidence"),
                ("cmde.label_confidence", "cmde.files.atomic"),
            },
            modules,
        )
    )


def test_lazy_imports_are_seen(tmp_path, monkeypatch):
    pkg = tmp_path / "cmde"
    (pkg / "data").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "data" / "__init__.py").write_text("")
    (pkg / "data" / "reader.py").write_text("def f():\n    from cmde.prepare import Preparer\n    return Preparer\n")
    (pkg / "prepare.py").write_text("from .data import reader\n")
    monkeypatch.setattr(sys.modules[__name__], "SRC", tmp_path)
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", pkg)
    modules = module_names()
    edges = imports(modules)
    assert edges == {("cmde.data.reader", "cmde.prepare"), ("cmde.prepare", "cmde.data.reader")}
    assert any("data/ only reads" in v for v in violations(edges, modules))
