"""Config values checked against the types they are built into, before a command does any work.

cmde's configs are Hydra ``_target_`` nodes, and the schema of a node is the signature of its
target: the parameter names are its keys, the parameter annotations their types, and
``Annotated[type, constraint]`` their ranges (:class:`Range`, :class:`Ordered`, ``Literal`` for
enums). An entry point's own keys (``seed``, ``test``, ``ckpt``…) are a dataclass of the same
kind. :func:`check` walks a composed config and raises one :class:`~cmde.errors.ConfigError`
naming the full key, the value and what is allowed:

* a key that is not a parameter of its target (a misspelt key) — unless the target takes
  ``**kwargs``, which is how a node leaves room for keys of the user's own;
* a value of another type: booleans are only ``true``/``false`` (``model.ch=flase`` or
  ``loss.cal=2`` are errors, not a truthy string or number), integers are not floats, a float
  accepts an integer;
* a value outside its ``Literal`` choices or its constraint;
* a required value left as ``???``, or an interpolation that does not resolve.

The same annotations check a Python caller's arguments (:func:`checked`), so a rule is written
once. Lightning's classes carry their own annotations; the ranges cmde relies on for them are in
:data:`THIRD_PARTY`. Nothing here builds an object: checking imports the targets' modules only.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import inspect
import math
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import InterpolationResolutionError

from cmde.errors import ConfigError

HYDRA_KEYS = {"_target_", "_partial_", "_recursive_", "_convert_", "_args_"}


@dataclass(frozen=True)
class Range:
    """A number in [lo, hi] (``open``: excluding the bounds given as open); None: unbounded.

    >>> str(Range(1)), str(Range(0, 1)), str(Range(0, lo_open=True))
    ('≥ 1', 'in [0, 1]', '> 0')
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def allows(self, value: float) -> bool:
        if isinstance(value, float) and not math.isfinite(value):
            return False
        if self.lo is not None and (value < self.lo or (self.lo_open and value == self.lo)):
            return False
        return self.hi is None or not (value > self.hi or (self.hi_open and value == self.hi))

    def __str__(self) -> str:
        lo = None if self.lo is None else f"{'>' if self.lo_open else '≥'} {_number(self.lo)}"
        hi = None if self.hi is None else f"{'<' if self.hi_open else '≤'} {_number(self.hi)}"
        if lo and hi:
            return f"in {'(' if self.lo_open else '['}{_number(self.lo)}, {_number(self.hi)}{')' if self.hi_open else ']'}"
        return lo or hi or "any number"


@dataclass(frozen=True)
class Ordered:
    """A pair [lo, hi] with lo < hi, each within ``within``."""

    within: Range = Range()

    def allows(self, value: Sequence[float]) -> bool:
        return len(value) == 2 and all(self.within.allows(v) for v in value) and value[0] < value[1]

    def __str__(self) -> str:
        inner = "" if self.within == Range() else f", both {self.within}"
        return f"[lo, hi] with lo < hi{inner}"


def _number(x: float) -> str:
    return f"{x:g}"


# Annotated aliases for the common cases
Count = Annotated[int, Range(0)]                         # ≥ 0
PositiveInt = Annotated[int, Range(1)]                   # ≥ 1
PositiveFloat = Annotated[float, Range(0, lo_open=True)]  # > 0
NonNegative = Annotated[float, Range(0)]                 # ≥ 0
Probability = Annotated[float, Range(0, 1)]              # in [0, 1]
DepthRange = Annotated[tuple[float, float], Ordered(Range(0))]  # mm, 0 ≤ lo < hi

# ranges cmde relies on for arguments of other libraries' classes (their annotations give the types)
THIRD_PARTY: dict[str, dict[str, Any]] = {
    "lightning.pytorch.trainer.trainer.Trainer": {
        "max_epochs": Annotated[int | None, Range(1)], "max_steps": Annotated[int, Range(-1)],
        "num_nodes": PositiveInt, "log_every_n_steps": Annotated[int | None, Range(1)],
        "check_val_every_n_epoch": Annotated[int | None, Range(1)],
        "gradient_clip_val": Annotated[float | None, Range(0)],
        "accumulate_grad_batches": PositiveInt},
    "lightning.pytorch.callbacks.model_checkpoint.ModelCheckpoint": {
        "mode": Literal["min", "max"], "save_top_k": Annotated[int, Range(-1)],
        "every_n_train_steps": Annotated[int | None, Range(0)], "every_n_epochs": Annotated[int | None, Range(0)]},
}


class _Missing:
    def __repr__(self) -> str:
        return "???"


MISSING = _Missing()
_UNRESOLVABLE = object()  # not checked here: a reference to another key, or ``${hydra:…}`` outside a run
_REFERENCE = re.compile(r"\$\{(oc\.select:)?[\w.\[\]]+(,[^${}]*)?\}")  # ${key}, ${oc.select:key,default}


def plain(node: Any, key: str = "") -> Any:
    """The config as plain Python values, resolved key by key: a required value left as ``???``
    is :data:`MISSING`, an interpolation that fails is a :class:`ConfigError` naming its key."""
    if isinstance(node, DictConfig):
        out = {}
        for k in node.keys():
            path = f"{key}.{k}" if key else str(k)
            if OmegaConf.is_missing(node, k):
                out[k] = MISSING
                continue
            if OmegaConf.is_interpolation(node, k) and _REFERENCE.fullmatch(str(node._get_node(k)._value())):
                out[k] = _UNRESOLVABLE  # another key's value (``${loss}``, ``${seed}``): checked there
                continue
            try:
                value = node[k]
            except InterpolationResolutionError as err:
                if "HydraConfig was not set" in str(err):  # Hydra's runtime keys, outside a job
                    out[k] = _UNRESOLVABLE
                    continue
                raise ConfigError(f"{path}: {str(err).splitlines()[0]}") from None
            out[k] = plain(value, path)
        return out
    if isinstance(node, ListConfig):
        return [plain(node[i], f"{key}[{i}]") for i in range(len(node))]
    return node


def check(cfg: DictConfig | Mapping, schema: type | None = None) -> None:
    """Raise a :class:`ConfigError` for the first bad value of ``cfg`` (with how many more there
    are); ``schema``: the dataclass of the entry point's own top-level keys."""
    values = plain(cfg) if isinstance(cfg, (DictConfig, ListConfig)) else cfg
    found = problems(values, schema)
    if found:
        more = f" (and {len(found) - 1} more: {', '.join(p.split(':')[0].split('=')[0] for p in found[1:])})" \
            if len(found) > 1 else ""
        raise ConfigError(found[0] + more)


def problems(values: Mapping, schema: type | None = None) -> list[str]:
    """Every bad value of a plain config: one message per key."""
    out: list[str] = []
    if schema is None:
        for k, v in values.items():
            _value(v, Any, str(k), out)
    else:
        _call(schema, {k: v for k, v in values.items() if k != "hydra"}, "", out, partial=False)
    return out


def _target(path: str, name: Any, out: list[str]) -> Any:
    from hydra.utils import get_object

    try:
        return get_object(name)
    except Exception as err:  # noqa: BLE001 — whatever the import raised, the key is what the user must fix
        out.append(f"{path}._target_={name!r}: cannot be imported ({type(err).__name__})")
        return None


def _hints(fn: Any) -> tuple[dict[str, inspect.Parameter], dict[str, Any], bool]:
    """``fn``'s keyword parameters, their annotations and whether it takes any other keyword. A
    class whose ``__init__`` passes ``**kwargs`` on to its base's has the base's parameters too."""
    params: dict[str, inspect.Parameter] = {}
    hints: dict[str, Any] = {}
    inits = [c.__init__ for c in fn.__mro__ if "__init__" in vars(c)] if inspect.isclass(fn) else [fn]
    if inspect.isclass(fn) and dataclasses.is_dataclass(fn):
        inits = [fn]
    free = False
    for init in inits:
        signature = inspect.signature(init)
        try:
            own = typing.get_type_hints(init, include_extras=True)
        except Exception:  # noqa: BLE001 — an annotation that does not evaluate: its names are still checked
            own = {}
        for name, p in signature.parameters.items():
            if name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
                params.setdefault(name, p)
                if name in own:
                    hints.setdefault(name, own[name])
        free = any(p.kind is p.VAR_KEYWORD for p in signature.parameters.values())
        if not free:
            break
    if inspect.isclass(fn):
        hints |= THIRD_PARTY.get(f"{fn.__module__}.{fn.__qualname__}", {})
    return params, hints, free


def _call(fn: Any, kwargs: Mapping, path: str, out: list[str], partial: bool) -> None:
    """``kwargs`` as the keyword arguments of ``fn`` (a class, a function or a dataclass)."""
    params, hints, free = _hints(fn)
    where = f"{path}." if path else ""
    for key, value in kwargs.items():
        if key in HYDRA_KEYS:
            continue
        if key not in params:
            if not free:
                names = list(params)
                close = difflib.get_close_matches(str(key), names, n=1)
                hint = f"; did you mean {close[0]}?" if close else f"; its keys: {', '.join(names)}"
                out.append(f"{where}{key}: not a key of {path or 'the config'} ({_name(fn)}){hint}")
            continue
        _value(value, hints.get(key, Any), f"{where}{key}", out)
    if not partial:
        for name, p in params.items():
            if p.default is inspect.Parameter.empty and name not in kwargs and dataclasses.is_dataclass(fn):
                out.append(f"{where}{name}: required")


def _name(fn: Any) -> str:
    return f"{fn.__module__}.{fn.__qualname__}"


def _value(value: Any, hint: Any, path: str, out: list[str]) -> None:
    if value is _UNRESOLVABLE:
        return
    if value is MISSING:
        out.append(f"{path}: required, no value given ({path}=…)")
        return
    if isinstance(value, Mapping) and "_target_" in value:
        fn = _target(path, value["_target_"], out)
        if fn is not None:
            _call(fn, value, path, out, partial=bool(value.get("_partial_", False)))
        return
    message = _mismatch(value, hint, path, out)
    if message:
        out.append(f"{path}={_show(value)}: expected {message}")


def _show(value: Any) -> str:
    return repr(value) if isinstance(value, str) else str(value).replace("True", "true").replace("False", "false") \
        .replace("None", "null")


def _mismatch(value: Any, hint: Any, path: str, out: list[str]) -> str | None:
    """None if ``value`` fits ``hint`` (nested nodes append their own problems to ``out``),
    else what was expected."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any or hint is inspect.Parameter.empty or isinstance(hint, typing.TypeVar):
        if isinstance(value, Mapping):  # untyped: still check the targets inside
            for k, v in value.items():
                _value(v, Any, f"{path}.{k}", out)
        elif isinstance(value, list):
            for i, v in enumerate(value):
                _value(v, Any, f"{path}[{i}]", out)
        return None
    if origin is Annotated:
        base, constraints = args[0], args[1:]
        message = _mismatch(value, base, path, out)
        if message:
            return message + "".join(f" {c}" for c in constraints if hasattr(c, "allows"))
        for c in constraints:
            if hasattr(c, "allows") and value is not None and not c.allows(value):
                union = typing.get_origin(base) in (Union, types.UnionType)
                options = [a for a in typing.get_args(base) if a is not type(None)] if union else [base]
                null = " (or null)" if union and type(None) in typing.get_args(base) else ""
                return f"{' or '.join(_kind(a) for a in options)} {c}{null}"
        return None
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        classes = [a for a in options if _is_schema_class(a)]
        if isinstance(value, Mapping) and classes:  # a node: checked as the class it builds
            return _mismatch(value, classes[0], path, out)
        for option in options:
            scratch: list[str] = []
            if _mismatch(value, option, path, scratch) is None and not scratch:
                return None
        if len(options) == 1:
            return _mismatch(value, options[0], path, out)
        kinds = " or ".join(dict.fromkeys(_kind(a) for a in options))
        return kinds + (" or null" if type(None) in args else "")
    if origin is Literal:
        return None if any(value == a and type(value) is type(a) for a in args) else \
            "one of " + ", ".join(_show(a) for a in args)
    if hint is type(None):
        return None if value is None else "null"
    if hint is bool:
        return None if isinstance(value, bool) else "a boolean (true or false)"
    if hint is int:
        return None if isinstance(value, int) and not isinstance(value, bool) else "an integer"
    if hint is float:
        return None if isinstance(value, (int, float)) and not isinstance(value, bool) else "a number"
    if hint is str:
        return None if isinstance(value, str) else "a string"
    if hint in (Path, object):
        return None if isinstance(value, (str, Path)) or hint is object else "a path"
    if origin in (tuple, list, Sequence) or hint in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return _kind(hint)
        items = list(args)
        if origin is tuple and items and items[-1] is not Ellipsis:
            if len(value) != len(items):
                return f"{_kind(hint)} of {len(items)} values"
        else:
            items = [items[0] if items else Any] * len(value)
        bad = [m for i, (v, h) in enumerate(zip(value, items)) if (m := _mismatch(v, h, f"{path}[{i}]", out))]
        return f"{_kind(hint)} of {_kind(items[0])}" if bad else None
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        if not isinstance(value, Mapping):
            return "a mapping"
        inner = args[1] if len(args) == 2 else Any
        for k, v in value.items():
            _value(v, inner, f"{path}.{k}", out)
        return None
    if origin is Callable or hint is Callable:
        return None  # built by Hydra from a node, or given in Python
    if _is_schema_class(hint):
        if isinstance(value, Mapping):
            _call(hint, value, path, out, partial=False)
            return None
        return None if isinstance(value, hint) else f"a mapping of {_name(hint)}'s keys"
    if inspect.isclass(hint):
        return None if isinstance(value, hint) or isinstance(value, Mapping) else _kind(hint)
    return None


def _is_schema_class(hint: Any) -> bool:
    return inspect.isclass(hint) and (dataclasses.is_dataclass(hint) or getattr(hint, "__module__", "").startswith(
        ("cmde.", "lightning.")))


def _kind(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin is Annotated:
        return _kind(typing.get_args(hint)[0])
    if origin in (Union, types.UnionType):
        return " or ".join(_kind(a) for a in typing.get_args(hint))
    names = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", type(None): "null",
             Path: "a path"}
    if hint in names:
        return names[hint]
    if origin in (tuple, list, Sequence) or hint in (tuple, list):
        return "a list"
    if origin is Literal:
        return "one of " + ", ".join(_show(a) for a in typing.get_args(hint))
    return getattr(hint, "__name__", str(hint))


def checked(fn: Callable) -> Callable:
    """Check a function's (or ``__init__``'s) arguments against its annotations on every call,
    with the same rules as a config: a Python caller gets the same :class:`ConfigError`, naming
    the parameter."""
    signature = inspect.signature(fn)

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        bound = signature.bind(*args, **kwargs)
        hints = typing.get_type_hints(fn, include_extras=True)
        out: list[str] = []
        for name, value in bound.arguments.items():
            if name in hints and name != "return" and not isinstance(value, (DictConfig, ListConfig)):
                message = _mismatch(value, hints[name], name, out)
                if message:
                    out.append(f"{name}={_show(value)}: expected {message}")
        if out:
            raise ConfigError(f"{fn.__qualname__.split('.')[0]}: {out[0]}")
        return fn(*args, **kwargs)

    return wrapper
