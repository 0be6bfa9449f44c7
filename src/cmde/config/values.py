"""What a config value may be, and the check of one value against its annotation.

A key's annotation says it: a type (``bool``, ``int``, ``float``, ``str``, ``Path``, ``Literal``
choices, lists and fixed-length tuples, unions with ``None``) and, in ``Annotated``, a range
(:class:`Range`, :class:`Ordered`, as annotated_types' constraints). Pydantic decides whether a
value fits (:func:`mismatch`, strict on scalars: booleans are only ``true``/``false``, integers
are not floats, a float accepts an integer); :func:`describe` says in words what fits, for the
one-line errors and the key docs. The walk over a whole config is :mod:`cmde.config.schema`.
"""

from __future__ import annotations

import functools
import inspect
import math
import numbers
import os
import re
import types
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import annotated_types
import pydantic
from omegaconf import ListConfig, OmegaConf


@dataclass(frozen=True)
class Range(annotated_types.GroupedMetadata):
    """A finite number in [lo, hi] (``open``: excluding the bounds given as open); None:
    unbounded. As annotated_types' ``Ge``/``Gt``/``Le``/``Lt`` (and a finiteness predicate), which
    pydantic applies.

    >>> str(Range(1)), str(Range(0, 1)), str(Range(0, lo_open=True))
    ('≥ 1', 'in [0, 1]', '> 0')
    >>> list(Range(0, 1, hi_open=True))[:2]
    [Ge(ge=0), Lt(lt=1)]
    """

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def __iter__(self) -> Iterator[Any]:
        if self.lo is not None:
            yield annotated_types.Gt(self.lo) if self.lo_open else annotated_types.Ge(self.lo)
        if self.hi is not None:
            yield annotated_types.Lt(self.hi) if self.hi_open else annotated_types.Le(self.hi)
        yield annotated_types.Predicate(_finite)

    def __str__(self) -> str:
        lo = None if self.lo is None else f"{'>' if self.lo_open else '≥'} {_number(self.lo)}"
        hi = None if self.hi is None else f"{'<' if self.hi_open else '≤'} {_number(self.hi)}"
        if lo and hi:
            return (
                f"in {'(' if self.lo_open else '['}{_number(self.lo)}, {_number(self.hi)}{')' if self.hi_open else ']'}"
            )
        return lo or hi or "any number"


@dataclass(frozen=True)
class Ordered(annotated_types.GroupedMetadata):
    """A pair [lo, hi] with lo < hi (``strict``; else lo ≤ hi: one value), each within ``within``."""

    within: Range = Range()
    strict: bool = True

    def allows(self, value: Sequence[float]) -> bool:
        inside = Annotated[float, self.within]
        ordered = len(value) == 2 and (value[0] < value[1] if self.strict else value[0] <= value[1])
        return ordered and all(mismatch(v, inside) is None for v in value)

    def __iter__(self) -> Iterator[Any]:
        yield annotated_types.Predicate(self.allows)

    def schema(self) -> dict[str, Any]:
        """The JSON Schema of the pair (as its own metadata in :func:`strict`: pydantic 2.14's
        ``validate_call`` drops a group's predicate when the group also yields a JSON Schema)."""
        item = json_schema(Annotated[float, self.within])
        return {"type": "array", "prefixItems": [item, item], "minItems": 2, "maxItems": 2}

    def __str__(self) -> str:
        inner = "" if self.within == Range() else f", both {self.within}"
        return f"[lo, hi] with lo {'<' if self.strict else '≤'} hi{inner}"


@dataclass(frozen=True)
class Matches(annotated_types.GroupedMetadata):
    """A string that matches ``pattern`` whole; ``what`` says in words what that is.

    >>> mismatch("C_cal", ArmId), mismatch("C′", ArmId)
    (None, 'a string that is an ASCII id (a letter, then letters, digits or _)')
    """

    pattern: str
    what: str

    def __iter__(self) -> Iterator[Any]:
        yield annotated_types.Predicate(lambda value: re.fullmatch(self.pattern, value) is not None)

    def schema(self) -> dict[str, Any]:
        """The JSON Schema of the string (as :meth:`Ordered.schema`)."""
        return {"type": "string", "pattern": f"^{self.pattern}$"}

    def __str__(self) -> str:
        return f"that is {self.what}"


def _number(x: float) -> str:
    return f"{x:g}"


def _finite(value: Any) -> bool:
    return not isinstance(value, float) or math.isfinite(value)


# Annotated aliases for the common cases
Count = Annotated[int, Range(0)]  # ≥ 0
PositiveInt = Annotated[int, Range(1)]  # ≥ 1
PositiveFloat = Annotated[float, Range(0, lo_open=True)]  # > 0
NonNegative = Annotated[float, Range(0)]  # ≥ 0
Probability = Annotated[float, Range(0, 1)]  # in [0, 1]
DepthRange = Annotated[tuple[float, float], Ordered(Range(0))]  # mm, 0 ≤ lo < hi
FieldOfView = Annotated[float, Range(1, 179)]  # degrees, a pinhole camera's horizontal field of view
Device = Literal["auto", "cpu", "cuda"]  # auto: cuda if there is one
ArmId = Annotated[str, Matches(r"[A-Za-z][A-Za-z0-9_]*", "an ASCII id (a letter, then letters, digits or _)")]


def show(value: Any) -> str:
    if isinstance(value, str):
        return repr(value)
    return re.sub(
        r"\b(True|False|None)\b", lambda m: {"True": "true", "False": "false", "None": "null"}[m[0]], str(value)
    )


def mismatch(value: Any, hint: Any) -> str | None:
    """None if ``value`` (a plain value, not a node) fits ``hint``, else what was expected
    (:func:`describe`). Pydantic decides, strict on scalars: booleans are only ``True``/``False``,
    integers are not floats or booleans, a float accepts an integer, a ``Literal`` wants its own
    values of their own types, a range wants a finite number.

    >>> mismatch("flase", bool), mismatch(2, bool), mismatch(True, bool)
    ('a boolean (true or false)', 'a boolean (true or false)', None)
    >>> mismatch(0, PositiveInt), mismatch(3, float), mismatch([5.0, 1.0], DepthRange)
    ('an integer ≥ 1', None, 'a list [lo, hi] with lo < hi, both ≥ 0')
    """
    try:
        _adapter(hint).validate_python(as_python(value))
    except pydantic.ValidationError:
        return "a boolean (true or false)" if hint is bool else describe(hint)
    return None


def as_python(value: Any) -> Any:
    """A Python caller's numpy scalar as its Python number; a Hydra ``ListConfig`` as a list."""
    if isinstance(value, numbers.Number) and type(value).__module__ == "numpy":
        return value.item()
    if isinstance(value, ListConfig):  # Hydra passes lists as ListConfig unless _convert_ says otherwise
        return OmegaConf.to_container(value, resolve=True)
    return value


@functools.cache
def _adapter(hint: Any) -> pydantic.TypeAdapter:
    return pydantic.TypeAdapter(strict(hint))


def strict(hint: Any) -> Any:
    """``hint`` as pydantic checks a config value: scalars strict, ``Literal`` by value and type,
    a path a string or a ``Path``, cmde's markers other than ranges left out."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint in (Any, inspect.Parameter.empty, Callable) or origin is Callable or isinstance(hint, typing.TypeVar):
        return Any
    if origin is Annotated:
        constraints = [c for c in args[1:] if isinstance(c, annotated_types.GroupedMetadata)]
        base = args[0]
        if not constraints:
            return strict(base)
        if typing.get_origin(base) in (Union, types.UnionType):  # the range is the numbers' (not None's)
            options = [
                Annotated[(strict(a), *constraints)] if a in (int, float) else strict(a) for a in typing.get_args(base)
            ]
            return Union[tuple(options)]  # noqa: UP007 — built from a tuple
        schemas = [pydantic.WithJsonSchema(c.schema()) for c in constraints if isinstance(c, (Ordered, Matches))]
        return Annotated[(strict(base), *constraints, *schemas)]
    if origin in (Union, types.UnionType):
        options = tuple(strict(a) for a in args)
        return Any if Any in options else Union[options]  # noqa: UP007 — built from a tuple
    if origin is Literal:
        kinds = tuple(dict.fromkeys(Annotated[type(a), pydantic.Strict()] for a in args))
        enum = pydantic.WithJsonSchema({"enum": list(args)})
        return Annotated[Union[kinds], annotated_types.Predicate(lambda v: v in args), enum]  # noqa: UP007
    if hint in (bool, int, float, str):
        return Annotated[hint, pydantic.Strict()]
    if hint in (Path, os.PathLike):
        return Annotated[str, pydantic.Strict()] | pydantic.InstanceOf[Path]
    if origin is tuple:
        return tuple[tuple(a if a is Ellipsis else strict(a) for a in args)] if args else tuple
    if origin in (list, Sequence) or hint in (list, tuple, Sequence):
        return list[strict(args[0])] if args else list
    if origin in (dict, Mapping) or hint in (dict, Mapping) or typing.is_typeddict(hint):
        return dict[strict(args[0]), strict(args[1])] if len(args) == 2 else dict
    if hint is type(None):
        return None
    if inspect.isclass(hint):  # in a config file: a node that builds one
        return Annotated[pydantic.InstanceOf[hint], pydantic.WithJsonSchema({"type": "object"})]
    return Any


def json_schema(hint: Any) -> dict[str, Any]:
    """What :func:`mismatch` accepts as JSON Schema (pydantic's), with :func:`describe`'s words.

    >>> json_schema(PositiveInt)
    {'minimum': 1, 'type': 'integer', 'description': 'an integer ≥ 1'}
    """
    return {**_adapter(hint).json_schema(), "description": describe(hint)}


def bare(hint: Any) -> Any:
    """``hint`` without Annotated and without None."""
    if typing.get_origin(hint) is Annotated:
        return bare(typing.get_args(hint)[0])
    if typing.get_origin(hint) in (Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        return bare(options[0]) if len(options) == 1 else hint
    return hint


def _kind(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin is Annotated:
        return _kind(typing.get_args(hint)[0])
    if origin in (Union, types.UnionType):
        return " or ".join(_kind(a) for a in typing.get_args(hint))
    names = {
        bool: "a boolean",
        int: "an integer",
        float: "a number",
        str: "a string",
        type(None): "null",
        Path: "a path",
    }
    if hint in names:
        return names[hint]
    if origin in (tuple, list, Sequence) or hint in (tuple, list):
        return "a list"
    if origin is Literal:
        return "one of " + ", ".join(show(a) for a in typing.get_args(hint))
    return getattr(hint, "__name__", str(hint))


def describe(hint: Any) -> str:
    """What a key accepts, in words (the key docs).

    >>> describe(PositiveInt | None), describe(Literal["depth", "all"]), describe(DepthRange)
    ('an integer ≥ 1, or null', "one of 'depth', 'all'", 'a list [lo, hi] with lo < hi, both ≥ 0')
    """
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Annotated:
        constraints = [c for c in args[1:] if isinstance(c, annotated_types.GroupedMetadata)]
        base = args[0]
        if any(isinstance(c, Ordered) for c in constraints):
            text = f"a list {constraints[0]}"
        else:
            text = describe(bare(base)) + "".join(f" {c}" for c in constraints)
        return text + (", or null" if base is not bare(base) and _nullable(base) else "")
    if origin in (Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        text = " or ".join(dict.fromkeys(describe(a) for a in options))
        return text + (", or null" if len(options) < len(args) else "")
    if origin in (tuple, list, Sequence) and args:
        return (
            f"a list of {describe(args[0])}"
            if origin is not tuple or args[-1] is Ellipsis
            else f"a list of {len(args)}: {', '.join(describe(a) for a in args)}"
        )
    if origin in (dict, Mapping):
        return f"a mapping of {describe(args[1])}" if len(args) == 2 else "a mapping"
    if hint is Any or hint is inspect.Parameter.empty:
        return "any value"
    return _kind(hint)


def _nullable(hint: Any) -> bool:
    return typing.get_origin(hint) in (Union, types.UnionType) and type(None) in typing.get_args(hint)
