"""Did the jobs of one sweep folder come from the same configs? ``cmde-report``'s check.

Two signs that they did not, for the jobs under one folder:

* their ``.hydra/config_tree.json`` (:mod:`cmde.config.snapshot`) names different config trees;
* their composed configs (Hydra's ``.hydra/config.yaml``, interpolations unresolved, so a
  value derived from a swept key reads the same in every job) differ in a key that no swept
  override explains (an override all the jobs share explains no difference between them). An
  override explains its key and everything under it; choosing an option
  of a config group explains the group's node, and for an option of package ``_global_``
  (``arm=``, ``experiment=``) every key that option's file sets, and the nodes of the groups
  its defaults list overrides (an option whose file is no longer where the job found it
  explains every key: there is nothing to check against). Runs of earlier versions have no
  tree record; the second check still covers them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

from cmde import files
from cmde.config.runner import parse_overrides
from cmde.config.snapshot import TREE
from cmde.files.run_format import upgrade_config, upgrade_overrides

ABSENT = "(absent)"
SHOWN = 5  # keys named in full


def _yaml(path: Path) -> dict | list | None:
    try:
        return yaml.safe_load(path.read_text()) if path.is_file() else None
    except yaml.YAMLError:
        return None


def _flat(node, prefix: str = "") -> dict[str, str]:
    if isinstance(node, dict) and node:
        return {k: v for key, value in node.items() for k, v in _flat(value, f"{prefix}{key}.").items()}
    return {prefix[:-1]: repr(node)}


@dataclass
class Composition:
    """What a run folder says about how its config was composed."""

    tree: str | None  # the config tree's hash, None for a run of an earlier version
    config: dict[str, str]  # the composed config, flattened, values as written
    overrides: dict[str, str]  # override key → its value as written
    explains: dict[str, tuple[str, ...]]  # override key → the keys (and prefixes) it explains


def _option_keys(sources: list[Path], group: str, option: str) -> list[str] | None:
    """The keys a ``_global_`` option sets, None if its file is not found (explains all)."""
    for source in sources:
        path = source / group / f"{option}.yaml"
        if path.is_file():
            text = path.read_text()
            if "@package _global_" not in text.split("\n", 1)[0]:
                return [group.replace("/", ".")]
            node = yaml.safe_load(text) or {}
            keys = [k for k in _flat({k: v for k, v in node.items() if k != "defaults"})]
            for entry in node.get("defaults", []) or []:
                if isinstance(entry, dict):
                    keys += [k.removeprefix("override ").strip().lstrip("/").replace("/", ".") for k in entry]
            return keys
    return None


def composition(path: Path) -> Composition | None:
    """The folder's :class:`Composition`, None where it has no composed config."""
    config = _yaml(path / ".hydra" / "config.yaml")
    if not isinstance(config, dict):
        return None
    tree = files.read_json(path / ".hydra" / TREE).get("hash") if (path / ".hydra" / TREE).is_file() else None
    hydra = (_yaml(path / ".hydra" / "hydra.yaml") or {}).get("hydra", {})
    runtime = hydra.get("runtime", {})
    choices = runtime.get("choices", {}) or {}
    sources = [Path(s["path"]) for s in runtime.get("config_sources", []) if s.get("schema") == "file"]
    overrides, explains = {}, {}
    for override in parse_overrides(upgrade_overrides((hydra.get("overrides") or {}).get("task", []) or [])):
        keys = [override.key.split("@")[-1].replace("/", ".")]
        if override.key in choices and override.text:
            option = _option_keys(sources, override.key, override.text)
            keys += [""] if option is None else option
        overrides[override.key], explains[override.key] = override.text, tuple(keys)
    return Composition(tree, _flat(upgrade_config(config)), overrides, explains)


def _is_explained(key: str, explained: set[str]) -> bool:
    return any(e == "" or key == e or key.startswith(f"{e}.") or e.startswith(f"{key}.") for e in explained)


def unexplained(folders: list[Path]) -> list[str]:
    """One line per folder whose jobs came from different configs (module docstring)."""
    lines = []
    for folder in sorted(set(folders)):
        jobs = {p.name: c for p in sorted(folder.iterdir()) if p.is_dir() and (c := composition(p)) is not None}
        if len(jobs) < 2:
            continue
        trees: dict[str, list[str]] = {}
        for name, job in jobs.items():
            if job.tree is not None:
                trees.setdefault(job.tree, []).append(name)
        if len(trees) > 1:
            parts = "; ".join(f"job(s) {', '.join(names)} from {tree[:10]}" for tree, names in trees.items())
            lines.append(f"{folder}: the jobs were composed from different config trees ({parts})")
        swept = {k for job in jobs.values() for k in job.overrides}
        swept = {k for k in swept if len({job.overrides.get(k) for job in jobs.values()}) > 1}
        explained = {e for job in jobs.values() for k in swept for e in job.explains.get(k, ())}
        keys = sorted({k for job in jobs.values() for k in job.config})
        differ = [
            k
            for k in keys
            if len({job.config.get(k, ABSENT) for job in jobs.values()}) > 1 and not _is_explained(k, explained)
        ]
        if differ:
            named = ", ".join(
                f"{k} ({'; '.join(f'{n}: {job.config.get(k, ABSENT)}' for n, job in jobs.items())})"
                for k in differ[:SHOWN]
            )
            more = f" and {len(differ) - SHOWN} more" if len(differ) > SHOWN else ""
            lines.append(f"{folder}: the jobs differ in {named}{more}, which no swept override explains")
    return lines
