"""Config values checked against the types they are built into, before a command does any work.

cmde's configs are Hydra ``_target_`` nodes, and the schema of a node is the signature of its
target: the parameter names are its keys, the parameter annotations their types, and
``Annotated[type, constraint]`` their ranges (:mod:`cmde.config.values`: what a value may be,
checked by pydantic). An entry point's own keys (``seed``, ``test``, ``ckpt``…) are a dataclass of the same
kind. :func:`check` walks a composed config and raises one :class:`~cmde.core.errors.ConfigError`
naming the full key, the value and what is allowed:

* a key that is not a parameter of its target (a misspelt key) — unless the target takes
  ``**kwargs``, which is how a node leaves room for keys of the user's own;
* a value of another type (:func:`~cmde.config.values.mismatch`): booleans are only
  ``true``/``false`` (``model.ch=flase`` or ``loss.cal=2`` are errors, not a truthy string or
  number), integers are not floats, a float accepts an integer;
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
import re
import types
import typing
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal, Union

import pydantic
from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import InterpolationResolutionError

from cmde.config.values import PositiveInt, Range, as_python, bare, mismatch, show, strict
from cmde.core.errors import ConfigError

HYDRA_KEYS = {"_target_", "_partial_", "_recursive_", "_convert_", "_args_"}


@dataclass(frozen=True)
class Unchecked:
    """A key this check leaves alone, e.g. ``Annotated[Any, Unchecked("…")]``: the command checks
    it itself (``why`` says how)."""

    why: str = ""


@dataclass(frozen=True)
class KwargsOf:
    """A mapping that the code passes as keyword arguments to ``target`` (no ``_target_``), e.g.
    ``trainer: Annotated[dict, KwargsOf(L.Trainer)]``: its keys are checked as ``target``'s."""

    target: Any


# ranges cmde relies on for arguments of other libraries' classes (their annotations give the types)
THIRD_PARTY: dict[str, dict[str, Any]] = {
    "lightning.pytorch.trainer.trainer.Trainer": {
        "max_epochs": Annotated[int | None, Range(0)],  # 0: cmde-train evaluates the starting weights (zero-shot)
        "max_steps": Annotated[int, Range(-1)],
        "num_nodes": PositiveInt,
        "log_every_n_steps": Annotated[int | None, Range(1)],
        "check_val_every_n_epoch": Annotated[int | None, Range(1)],
        "gradient_clip_val": Annotated[float | None, Range(0)],
        "accumulate_grad_batches": PositiveInt,
    },
    "lightning.pytorch.callbacks.model_checkpoint.ModelCheckpoint": {
        "mode": Literal["min", "max"],
        "save_top_k": Annotated[int, Range(-1)],
        "every_n_train_steps": Annotated[int | None, Range(0)],
        "every_n_epochs": Annotated[int | None, Range(0)],
    },
    "torch.optim.adamw.AdamW": {
        "weight_decay": Annotated[float, Range(0)],
        "eps": Annotated[float, Range(0, lo_open=True)],
    },
    "torch.optim.sgd.SGD": {"weight_decay": Annotated[float, Range(0)], "momentum": Annotated[float, Range(0, 1)]},
}


class _Sentinel:
    """A marker value that copies as itself."""

    def __init__(self, text: str):
        self.text = text

    def __repr__(self) -> str:
        return self.text

    def __copy__(self) -> _Sentinel:
        return self

    def __deepcopy__(self, memo: dict) -> _Sentinel:
        return self


MISSING = _Sentinel("???")  # a required value not given
UNRESOLVED = _Sentinel("(unresolved)")  # not checked here: a reference to another key, or ``${hydra:…}`` outside a run
_REFERENCE = re.compile(r"\$\{(oc\.select:)?[\w.\[\]]+(,[^${}]*)?\}")  # ${key}, ${oc.select:key,default}


def plain(node: Any, key: str = "") -> Any:
    """The config as plain Python values, resolved key by key: a required value left as ``???``
    is :data:`MISSING`, an interpolation that fails is a :class:`ConfigError` naming its key."""
    if isinstance(node, DictConfig):
        out = {}
        written = OmegaConf.to_container(node, resolve=False, throw_on_missing=False)  # the values as written
        for k in node.keys():
            path = f"{key}.{k}" if key else str(k)
            if OmegaConf.is_missing(node, k):
                out[k] = MISSING
                continue
            if OmegaConf.is_interpolation(node, k) and _REFERENCE.fullmatch(str(written[k])):
                out[k] = UNRESOLVED  # another key's value (``${loss}``, ``${seed}``): checked there
                continue
            try:
                value = node[k]
            except InterpolationResolutionError as err:
                # Hydra's runtime keys outside a job; Hydra says so only in words (pinned by
                # tests/test_config_schema.py::test_hydra_runtime_keys_outside_a_job_are_left_unchecked)
                if "HydraConfig was not set" in str(err):
                    out[k] = UNRESOLVED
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
    found = problems(plain(cfg) if isinstance(cfg, (DictConfig, ListConfig)) else cfg, schema)
    if found:
        more = f" (and {len(found) - 1} more: {', '.join(_key(p) for p in found[1:])})" if len(found) > 1 else ""
        raise ConfigError(found[0] + more)


def _key(message: str) -> str:
    return re.split(r"[=:]", message, maxsplit=1)[0]


@dataclass(frozen=True)
class Leaf:
    """A value of a config and the annotation it is checked against (``hint``)."""

    key: str
    value: Any
    hint: Any


@dataclass(frozen=True)
class Call:
    """A mapping of a config that is built as keyword arguments: the callee's ``parameters``
    (name → annotation, ``Any`` where it has none); ``free``: it takes keys of the user's own
    too; ``hint``: the annotation of the key the mapping is the value of."""

    key: str
    parameters: Mapping[str, Any]
    free: bool
    hint: Any = Any


def walk(values: Mapping, schema: type | None = None) -> Iterator[Leaf | Call | str]:
    """The leaves of a plain config with their annotations, in order, each mapping built by a
    call before its keys, and a message (str) for each key that is not a parameter of its
    target or cannot be imported. A mapping is never a leaf unless its annotation is a scalar's."""
    values = {k: v for k, v in values.items() if k != "hydra"}
    if schema is None:
        yield from _walk_value(values, Any, "")
    else:
        yield from _walk_call(schema, values, "", partial=False)


def problems(values: Mapping, schema: type | None = None) -> list[str]:
    """Every bad value of a plain config: one message per key."""
    return _messages(walk(values, schema))


def _messages(items: Iterator[Leaf | Call | str]) -> list[str]:
    out = []
    for item in items:
        if isinstance(item, str):
            out.append(item)
        elif isinstance(item, Call):
            continue
        elif item.value is MISSING:
            out.append(f"{item.key}: required, no value given ({item.key}=…)")
        elif item.value is not UNRESOLVED and (expected := mismatch(item.value, item.hint)):
            out.append(f"{item.key}={show(item.value)}: expected {expected}")
    return out


def _join(path: str, key: Any) -> str:
    return f"{path}.{key}" if path else str(key)


@functools.cache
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


def _walk_call(fn: Any, kwargs: Mapping, path: str, partial: bool, hint: Any = Any) -> Iterator[Leaf | Call | str]:
    """``kwargs`` as the keyword arguments of ``fn`` (a class, a function or a dataclass)."""
    params, hints, free = _hints(fn)
    free = free or bool(getattr(fn, "open_keys", False))  # an entry point that takes keys of the user's own
    yield Call(path, {name: hints.get(name, Any) for name in params}, free, hint)
    for key, value in kwargs.items():
        if key in HYDRA_KEYS:
            continue
        if key not in params:
            if not free:
                close = difflib.get_close_matches(str(key), list(params), n=1)
                hint = f"; did you mean {close[0]}?" if close else f"; its keys: {', '.join(params)}"
                yield f"{_join(path, key)}: not a key of {path or 'the config'} ({_name(fn)}){hint}"
            continue
        yield from _walk_value(value, hints.get(key, Any), _join(path, key))
    if not partial and dataclasses.is_dataclass(fn):
        for name, p in params.items():
            if p.default is inspect.Parameter.empty and name not in kwargs:
                yield Leaf(_join(path, name), MISSING, hints.get(name, Any))


@functools.cache
def _locate(target: str) -> Any:
    from hydra.utils import get_object

    return get_object(target)


def _walk_value(value: Any, hint: Any, path: str) -> Iterator[Leaf | Call | str]:
    if typing.get_origin(hint) is Annotated and any(isinstance(c, Unchecked) for c in typing.get_args(hint)[1:]):
        return
    if isinstance(value, Mapping) and "_target_" in value:
        try:
            fn = _locate(value["_target_"])
        except Exception as err:  # noqa: BLE001 — whatever the import raised, the key is what the user must fix
            yield f"{_join(path, '_target_')}={value['_target_']!r}: cannot be imported ({type(err).__name__})"
            return
        yield from _walk_call(fn, value, path, partial=bool(value.get("_partial_", False)), hint=hint)
        return
    node = node_hint(hint)
    if isinstance(value, Mapping) and node is not None:
        if node.builds is not None:
            yield from _walk_call(node.builds, value, path, partial=False, hint=hint)
        else:
            for k, v in value.items():
                yield from _walk_value(v, node.values, _join(path, k))
        return
    if isinstance(value, list) and (
        bare(hint) is Any or any(isinstance(v, Mapping) and "_target_" in v for v in value)
    ):
        for i, v in enumerate(value):
            yield from _walk_value(v, Any, f"{path}[{i}]")
        return
    yield Leaf(path, value, hint)


@dataclass(frozen=True)
class Node:
    """How a mapping without ``_target_`` is checked under an annotation: as the keyword
    arguments of ``builds`` (a dataclass, or :class:`KwargsOf`'s target), else each value
    against ``values``."""

    builds: Any = None
    values: Any = Any


def node_hint(hint: Any) -> Node | None:
    """How ``hint`` checks a mapping without ``_target_``; None if it takes none (then the
    mapping is a leaf, and a type error)."""
    while True:
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if origin is Annotated:
            kwargs = [c.target for c in args[1:] if isinstance(c, KwargsOf)]
            if kwargs:
                return Node(builds=kwargs[0])
            hint = args[0]
        elif origin in (Union, types.UnionType):
            found = [n for a in args if a is not type(None) and (n := node_hint(a)) is not None]
            return found[0] if found else None
        else:
            break
    if hint is Any or hint is inspect.Parameter.empty or hint is Callable or typing.get_origin(hint) is Callable:
        return Node()
    if _is_schema_class(hint):
        return Node(builds=hint)
    if typing.get_origin(hint) in (dict, Mapping) or hint in (dict, Mapping):
        args = typing.get_args(hint)
        return Node(values=args[1] if len(args) == 2 else Any)
    return None


def _name(fn: Any) -> str:
    return f"{fn.__module__}.{fn.__qualname__}"


def _is_schema_class(hint: Any) -> bool:
    return inspect.isclass(hint) and dataclasses.is_dataclass(hint)


def checked(target: Callable) -> Callable:
    """Check a function's arguments, or a dataclass's fields, against their annotations on every
    call or construction, with the same rules as a config: a Python caller gets the same
    :class:`ConfigError`, naming the owner, the parameter and what is allowed.

    The check is :func:`pydantic.validate_call` of a copy of the function whose annotations are
    the hints as a config value reads them (:func:`~cmde.config.values.strict`: scalars strict, a
    path a string or a ``Path``, a list for a tuple), so the body runs on the validated arguments.
    pydantic's error becomes cmde's one line in one place (:func:`~cmde.config.values.mismatch`'s
    words). A mapping given where the hint takes a node (a dataclass, :class:`KwargsOf`, a
    ``dict``) is checked key by key by the walk of :func:`check` first, as in a config; a wrong
    call (a missing or unexpected argument) is left to the call's own ``TypeError``.
    """
    hints = functools.partial(typing.get_type_hints, target, include_extras=True)
    if inspect.isclass(target):  # a dataclass: its generated __init__, with the class's hints
        target.__init__ = _checked(target.__init__, target.__name__, hints)
        return target
    return _checked(target, target.__qualname__.split(".")[0], hints)


def _checked(fn: Callable, owner: str, hints: Callable[[], dict[str, Any]]) -> Callable:
    names = list(inspect.signature(fn).parameters)

    @functools.cache  # on the first call: the hints may name classes defined after ``fn``
    def validated() -> tuple[dict[str, Any], set[str], Callable]:
        found = {name: hint for name, hint in hints().items() if name in names}
        nodes = {name for name, hint in found.items() if node_hint(hint) is not None}  # may take a mapping
        twin = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__, fn.__defaults__, fn.__closure__)
        twin.__kwdefaults__, twin.__qualname__, twin.__module__ = fn.__kwdefaults__, fn.__qualname__, fn.__module__
        twin.__annotations__ = {name: _argument(hint, name in nodes) for name, hint in found.items()}
        return found, nodes, pydantic.validate_call(twin)

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        found, nodes, call = validated()
        args, kwargs = tuple(map(as_python, args)), {k: as_python(v) for k, v in kwargs.items()}
        if nodes:
            for name, value in {**dict(zip(names, args, strict=False)), **kwargs}.items():
                if name in nodes and isinstance(value, Mapping):
                    value = plain(value) if isinstance(value, DictConfig) else value
                    if bad := _messages(_walk_value(value, found[name], name)):
                        raise ConfigError(f"{owner}: {bad[0]}")
        try:
            return call(*args, **kwargs)
        except pydantic.ValidationError as err:
            first = err.errors()[0]
            if err.title != fn.__qualname__:  # the body's own
                raise
            if first["type"] in _BINDING:  # a wrong call: the function's own TypeError
                return fn(*args, **kwargs)
            where = first["loc"][0]
            name, value = (names[where], args[where]) if isinstance(where, int) else (where, kwargs[where])
            raise ConfigError(f"{owner}: {name}={show(value)}: expected {mismatch(value, found[name])}") from None

    return wrapper


def _argument(hint: Any, node: bool) -> Any:
    """A parameter's hint as :func:`checked` validates it: :func:`strict`, and any mapping where
    the hint takes a ``node`` (the walk checks its keys)."""
    taken = strict(hint)
    return Union[pydantic.InstanceOf[Mapping], taken] if node and taken is not Any else taken  # noqa: UP007


_BINDING = {  # pydantic's errors of a wrong call, not of a wrong value
    "missing_argument",
    "missing_positional_only_argument",
    "missing_keyword_only_argument",
    "unexpected_keyword_argument",
    "unexpected_positional_argument",
    "multiple_argument_values",
}
