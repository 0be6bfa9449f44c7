"""The list of config keys, generated from the schemas: ``python -m cmde.cli.config_keys [out=FILE]``.

For every entry point, every key of its default config with what it accepts (type, choices,
range: :func:`cmde.config.values.describe`) and its default; for the ``data`` and ``ensemble`` groups,
the keys of each of their configs. ``docs/config-keys.md`` is this output, and a test keeps it so.
"""

from __future__ import annotations

import importlib
import json
import re
import sys
from pathlib import Path

from omegaconf import OmegaConf

from cmde import files
from cmde.config.runner import CONFIG_DIR, ENTRY_POINTS, compose, exit_with_error, user_message
from cmde.config.schema import HYDRA_KEYS, MISSING, UNRESOLVED, Call, Leaf, node_hint, plain, walk
from cmde.config.values import describe, json_schema, mismatch
from cmde.core.errors import ConfigError, UserError
from cmde.files import tables

ENTRY_MODULES = (
    "cmde.cli.train",
    "cmde.cli.train_stereo",
    "cmde.cli.sidecars",
    "cmde.cli.evaluate",
    "cmde.cli.label_quality",
    "cmde.cli.check",
    "cmde.cli.predict",
    "cmde.cli.export",
    "cmde.cli.synth",
    "cmde.cli.demo",
)
COMMANDS = {
    "train": "python train.py",
    "train_stereo": "cmde-train-stereo",
    "sidecars": "cmde-sidecars",
    "evaluate": "cmde-evaluate",
    "label_quality": "cmde-label-quality",
    "check": "cmde-check",
    "predict": "cmde-predict",
    "export": "cmde-export",
    "synth": "cmde-synth",
    "demo": "cmde-demo",
}
GROUPS = ("data", "ensemble")  # groups whose every config is listed (under train)


def _show(value: object) -> str:
    if value is MISSING:
        return "required"
    text = "null" if value is None else str(value).replace("True", "true").replace("False", "false")
    return f"`{text}`" if text else "`''`"


def _raw(node: object, key: str) -> object:
    """The value of ``key`` (``a.b[0].c``) as the config files write it, interpolations unresolved."""
    for part in re.findall(r"[^.\[\]]+", key):
        node = node[int(part)] if isinstance(node, list) else node[part]
    return node


def _listed(leaf: Leaf) -> bool:
    """In the tables: not paths, and not a reference to a whole node (``model.loss: ${loss}``,
    listed there)."""
    return not leaf.key.startswith("paths.") and not (leaf.value is UNRESOLVED and node_hint(leaf.hint) is not None)


def _items(config_name: str, overrides: list[str] | None = None, only: str = "", skip: tuple = ()):
    """The leaves and calls of a composed config under ``only`` and not under ``skip``, and the
    config as written (interpolations kept)."""
    for module in ENTRY_MODULES:  # each registers its config's schema
        importlib.import_module(module)
    if config_name not in COMMANDS:
        raise ConfigError(f"schema={config_name}: not a command's config; one of {', '.join(COMMANDS)}")
    cfg = compose(config_name, overrides)
    items = [
        item
        for item in walk(plain(cfg), ENTRY_POINTS[config_name])
        if not isinstance(item, str) and f"{item.key}.".startswith(only) and not f"{item.key}.".startswith(skip)
    ]
    return items, OmegaConf.to_container(cfg, resolve=False)


def _section(config_name: str, overrides: list[str] | None = None, only: str = "", skip: tuple = ()) -> list[str]:
    items, raw = _items(config_name, overrides, only, skip)
    rows = [
        [f"`{leaf.key}`", describe(leaf.hint), _show(leaf.value if leaf.value is MISSING else _raw(raw, leaf.key))]
        for leaf in (item for item in items if isinstance(item, Leaf) and _listed(item))
    ]
    return [tables.markdown(["key", "accepts", "default"], rows), ""]


def _node(parent: dict, part: str) -> dict:
    """The schema of ``parent``'s key or ``[index]`` ``part``, made on first use."""
    if part.startswith("["):
        items = parent.setdefault("prefixItems", [])
        index = int(part[1:-1])
        items += [{} for _ in range(index + 1 - len(items))]
        parent["type"] = "array"
        return items[index]
    parent["type"] = "object"
    return parent.setdefault("properties", {}).setdefault(part, {})


HYDRA_KEY_PATTERN = "^(" + "|".join(sorted(HYDRA_KEYS)) + ")$"


def _object(items: list[Leaf | Call], raw: dict) -> dict:
    """The JSON Schema of the mapping that ``items`` walk: a
    mapping built by a call that takes no keys of the user's own allows only its parameters
    (and Hydra's ``_target_``-like keys), as :func:`~cmde.config.schema.check` does. Defaults
    as the files write them (``raw``), so that no machine's paths end up in the schema."""
    root: dict = {}
    for item in items:
        *path, last = ["", *re.findall(r"[^.\[\]]+|\[\d+\]", item.key)]
        parent = root
        for part in path[1:]:
            parent = _node(parent, part)
        node = _node(parent, last) if last else parent
        if isinstance(item, Call):
            node.update(type=["object", "null"] if mismatch(None, item.hint) is None else "object")
            node["patternProperties"] = {HYDRA_KEY_PATTERN: {}}
            properties = node.setdefault("properties", {})
            for name, hint in item.parameters.items():
                properties.setdefault(name, json_schema(hint))
            if not item.free:
                node["additionalProperties"] = False
            continue
        node.update(json_schema(item.hint))
        if item.value is MISSING:
            parent.setdefault("required", []).append(last)
        else:
            node["default"] = _raw(raw, item.key)
    return root


def schema(config_name: str, overrides: list[str] | None = None) -> dict:
    """The JSON Schema of a command's config as composed with ``overrides`` and resolved (as a
    job sees it): every key with what it accepts and its default, every parameter of a node's
    target, and no other key where the target takes none."""
    items, raw = _items(config_name, overrides)
    title = " ".join([COMMANDS[config_name], *(overrides or [])])
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, **_object(items, raw)}


def document() -> str:
    """The markdown page."""
    lines = [
        "# Config keys",
        "",
        "Generated by `python -m cmde.cli.config_keys` from the schemas that check every command's config before",
        "it starts (`cmde.config.schema`): a value of another type, outside its choices or range, or a key that is",
        "not listed here stops the command with one line naming the key, e.g.",
        "",
        "```",
        "error: model.ch='flase': expected a boolean (true or false)",
        "```",
        "",
        "(exit status 2; in a multirun the job's `error.txt`, or, when every job shares the bad value, once",
        "before the first job). `paths.*` are strings; Hydra's own keys (`hydra.*`) are Hydra's, and an",
        "override of a key that no config has (`model.chh=1`, without `+`) is refused by Hydra itself,",
        "with its own message.",
        "",
        "The same schemas as JSON Schema (draft 2020-12), for tools outside Python: `docs/config-schema/<command>",
        ".schema.json` is each command's default config, resolved as a job sees it (`.hydra/config.yaml` with its",
        "interpolations resolved); `python -m cmde.cli.config_keys schema=train data=hamlyn` prints the schema of any",
        "composition. It refuses what the check refuses, but that a pair [lo, hi] has lo < hi (JSON Schema cannot",
        "compare two items; the description says it) and it takes any mapping where a key also takes an object built",
        "by a node (Lightning's `accelerator`, `strategy`).",
        "",
    ]
    for name in COMMANDS:
        lines += [f"## `{COMMANDS[name]}` (`conf/{name}.yaml`)", ""]
        lines += _section(name, skip=tuple(f"{g}." for g in GROUPS) if name == "train" else ())
        if name == "train":
            for group in GROUPS:
                for option in sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml")):
                    lines += [f"### `{group}={option}`", "", *_section(name, [f"{group}={option}"], f"{group}.")]
    return "\n".join(lines).rstrip("\n")


def main(argv: list[str] | None = None) -> None:
    """``out=FILE`` (the markdown page, else printed), ``schemas=DIR`` (each command's default
    config's JSON Schema), or ``schema=COMMAND [OVERRIDES…]`` (one composition's, printed)."""
    args = sys.argv[1:] if argv is None else argv
    options = {k: v for k, _, v in (a.partition("=") for a in args) if k in ("out", "schemas", "schema")}
    overrides = [a for a in args if a.partition("=")[0] not in options]
    if "schema" in options:
        try:
            print(json.dumps(schema(options["schema"], overrides), indent=1, ensure_ascii=False))
        except UserError as err:
            exit_with_error(user_message(err))
        return
    text = document()
    if "out" in options:
        files.atomic_write(Path(options["out"]), lambda tmp: tmp.write_text(text + "\n", encoding="utf-8"))
    else:
        print(text)
    for name in COMMANDS if "schemas" in options else ():
        body = json.dumps(schema(name), indent=1, ensure_ascii=False) + "\n"
        path = Path(options["schemas"]) / f"{name}.schema.json"
        files.atomic_write(path, lambda tmp, b=body: tmp.write_text(b, encoding="utf-8"))


if __name__ == "__main__":
    main()
