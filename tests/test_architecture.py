"""The shape of the package: the folders are the layers, and imports run one way.

The contract is import-linter's ``layers`` contract in ``pyproject.toml`` (every import counts,
function-local ones included); these tests run it on the package as it is and on a copy with an
upward import planted in it, pin the names scripts import, and keep the commands in ``cmde/cli/``.
"""

from __future__ import annotations

import importlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "src" / "cmde"
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

# the names scripts built on cmde import: they survive moves inside the package
PUBLIC = {
    "cmde": ["load"],
    "cmde.models": ["DepthAnything", "Predictor", "load_depth_anything", "save"],
    "cmde.stereo": ["GMStereo", "load_unimatch"],
    "cmde.video": ["FlowEstimator", "Stabiliser", "flicker"],
    "cmde.confidence": ["ConfidenceRule"],
    "cmde.metrics": [
        "DepthErrors",
        "RegionDepthErrors",
        "KeypointErrors",
        "Memorisation",
        "SparsificationErrors",
        "CalibrationError",
        "ConfidenceErrorSpearman",
        "TemporalAlignmentError",
        "ScaleDrift",
        "SequenceAbsRel",
        "ConfidenceTemporalChange",
    ],
    "cmde.files": [
        "read_camera",
        "write_camera",
        "read_sidecar",
        "write_sidecar",
        "read_depth",
        "write_depth",
        "read_image",
        "read_manifest",
    ],
}


def lint_imports(src: Path) -> subprocess.CompletedProcess:
    """import-linter with the project's contract on the package under ``src``."""
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(ROOT / "pyproject.toml"), "--no-cache"],
        cwd=src,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(src)},
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_import_contract_holds():
    result = lint_imports(PACKAGE.parent)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_the_contract_catches_an_upward_import_even_inside_a_function(tmp_path):
    shutil.copytree(PACKAGE, tmp_path / "cmde", ignore=shutil.ignore_patterns("__pycache__", "*.yaml"))
    reader = tmp_path / "cmde" / "data" / "hamlyn.py"
    reader.write_text(reader.read_text() + "\n\ndef _planted():\n    from cmde.training import derived_data\n")
    result = lint_imports(tmp_path)
    assert result.returncode == 1, result.stdout
    assert "cmde.data.hamlyn -> cmde.training.derived_data" in result.stdout


def test_every_folder_is_a_package_the_contract_places():
    """A new top-level folder or module must be given a layer (``exhaustive``), and import-linter
    sees only regular packages."""
    contract = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"][0]
    placed = {name.strip() for layer in contract["layers"] for name in layer.replace(":", "|").split("|")}
    children = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    children |= {p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name not in ("conf", "__pycache__")}
    assert children == placed
    for folder in PACKAGE.rglob("*"):
        if folder.is_dir() and "conf" not in folder.relative_to(PACKAGE).parts and folder.name != "__pycache__":
            assert (folder / "__init__.py").is_file(), folder


def test_commands_live_in_cli():
    """``@hydra_main`` (an entry point's config) appears in ``cmde/cli/`` only, and every console
    script runs a ``main`` there."""
    for path in PACKAGE.rglob("*.py"):
        if "@hydra_main(" in path.read_text():
            assert path.parent.name == "cli", path
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    for name, target in scripts.items():
        module, _, function = target.partition(":")
        assert module.startswith("cmde.cli."), name
        assert callable(getattr(importlib.import_module(module), function)), name


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_the_public_names(module):
    imported = importlib.import_module(module)
    for name in PUBLIC[module]:
        assert getattr(imported, name) is not None, f"{module}.{name}"
        if hasattr(imported, "__all__"):
            assert name in imported.__all__, f"{module}.{name}"


def test_no_module_is_over_450_lines():
    """A file a reader takes in whole: a longer one is two concepts, to be split by what it holds."""
    long = {
        str(p.relative_to(PACKAGE)): n for p in PACKAGE.rglob("*.py") if (n := len(p.read_text().splitlines())) > 450
    }
    assert long == {}
