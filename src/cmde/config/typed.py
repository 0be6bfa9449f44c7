"""A command's config as the dataclass that is its schema.

Every command gets its composed config (checked first, :func:`cmde.config.schema.check`) as that
typed object, so a value is read as
``cfg.test``, never as ``cfg.get("test", True)``: the YAML holds the values, the dataclass the
types and ranges, and no code restates a default.

A field whose annotation is a dataclass (``paths: Paths``, ``prior: PriorRecipe``) is built from
its node; a field annotated ``Any`` keeps its node (an OmegaConf ``DictConfig``, still part of the
whole config, so its interpolations resolve and ``hydra.utils.instantiate`` builds it); every other
value is plain Python, resolved. A field the config leaves out takes the dataclass's default, which
only an optional group has (``logger=null`` leaves no ``logger`` key): None.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Annotated, Any, TypeVar, Union

from omegaconf import DictConfig, ListConfig, OmegaConf

T = TypeVar("T")


def typed(node: DictConfig, schema: type[T]) -> T:
    """``node`` as an instance of the dataclass ``schema`` (module docstring).

    Args:
        node: A composed config, checked against ``schema``.
        schema: The dataclass whose fields are the node's keys (keys it has not are left out).

    Returns:
        The instance.

    >>> from dataclasses import make_dataclass
    >>> Inner = make_dataclass("Inner", [("size", int)])
    >>> Outer = make_dataclass("Outer", [("inner", Inner), ("data", Any), ("sizes", list[int]), ("logger", Any, None)])
    >>> cfg = OmegaConf.create({"inner": {"size": "${sizes[1]}"}, "data": {"_target_": "x.Y"}, "sizes": [1, 2]})
    >>> out = typed(cfg, Outer)
    >>> out.inner, type(out.data).__name__, out.sizes, out.logger
    (Inner(size=2), 'DictConfig', [1, 2], None)
    """
    hints = typing.get_type_hints(schema, include_extras=True)
    values = {
        f.name: _value(node[f.name], hints[f.name]) for f in dataclasses.fields(schema) if f.init and f.name in node
    }
    return schema(**values)


def _value(value: Any, hint: Any) -> Any:
    cls = _dataclass(hint)
    if isinstance(value, DictConfig) and cls is not None:
        return typed(value, cls)
    if isinstance(value, (DictConfig, ListConfig)):
        return value if _bare(hint) is Any else OmegaConf.to_container(value, resolve=True)
    return value


def _bare(hint: Any) -> Any:
    """``hint`` without ``Annotated`` and without None."""
    while typing.get_origin(hint) is Annotated:
        hint = typing.get_args(hint)[0]
    if typing.get_origin(hint) in (Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        return _bare(options[0]) if len(options) == 1 else hint
    return hint


def _dataclass(hint: Any) -> type | None:
    """The dataclass ``hint`` names (through ``Annotated`` and ``X | None``), else None."""
    bare = _bare(hint)
    return bare if isinstance(bare, type) and dataclasses.is_dataclass(bare) else None


def untyped(obj: Any) -> Any:
    """A typed config back as plain Python: nested dicts and lists, every node resolved.

    What a run records as its config.

    >>> from dataclasses import make_dataclass
    >>> Run = make_dataclass("Run", [("seed", int), ("data", Any)])
    >>> untyped(Run(3, OmegaConf.create({"root": "x"})))
    {'seed': 3, 'data': {'root': 'x'}}
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: untyped(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, (DictConfig, ListConfig)):
        return OmegaConf.to_container(obj, resolve=True)
    if isinstance(obj, dict):
        return {k: untyped(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [untyped(v) for v in obj]
    return obj
