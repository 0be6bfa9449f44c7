"""Hydra plumbing shared by every entry point: where the configs are (``cmde/conf``, packaged),
the ``cmde.*`` resolvers, and the rule that only a :class:`~cmde.core.errors.UserError` becomes a
one-line message."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, NoReturn, TypeVar

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, ListConfig, OmegaConf

from cmde.config import snapshot
from cmde.config.schema import check, plain, problems
from cmde.config.typed import typed
from cmde.core.allocator import keep_freed_memory
from cmde.core.errors import UserError
from cmde.core.machine import cores
from cmde.files.atomic import process_running

T = TypeVar("T")
CONFIG_DIR = Path(os.environ.get("CMDE_CONFIG_DIR", Path(__file__).resolve().parents[1] / "conf"))  # in the package
_CHECKOUT = Path(__file__).resolve().parents[3]  # the source checkout, when the package runs from one


def root_dir() -> Path:
    """``paths.root_dir``: the source checkout an editable install runs from (its ``logs/``,
    ``data/``), else the current folder (an installed wheel writes ``./logs``)."""
    return (
        _CHECKOUT if (_CHECKOUT / "pyproject.toml").is_file() and (_CHECKOUT / "src" / "cmde").is_dir() else Path.cwd()
    )


def digest(node: Any) -> str:
    """A short hash of a config node's resolved content, e.g. one folder per benchmark config
    in the generated-data cache: ``${cmde.digest:${.prepare.benchmark}}``.

    >>> digest({"frames": 4, "seed": 0}) == digest({"seed": 0, "frames": 4}) != digest({"frames": 5, "seed": 0})
    True
    """
    data = OmegaConf.to_container(node, resolve=True) if isinstance(node, (DictConfig, ListConfig)) else node
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:10]


if not OmegaConf.has_resolver("cmde.root"):
    OmegaConf.register_new_resolver("cmde.root", lambda: str(root_dir()))
    OmegaConf.register_new_resolver("cmde.digest", digest)
    # depth (mm) at disparity d (px) for focal length f (px) and baseline b (mm): a dataset
    # without a published camera (DaVinci) states its depth range as disparities
    OmegaConf.register_new_resolver("cmde.depth", lambda f, b, d: float(f) * float(b) / float(d))
    # a generator seed offset by another seed: the prior's domain, rendered once per prior.seed
    OmegaConf.register_new_resolver("cmde.sum", lambda *terms: sum(int(t) for t in terms))
    # the depth range that spans every member of data=mix: [min of the minima, max of the maxima]
    OmegaConf.register_new_resolver(
        "cmde.min_depth", lambda members: min(float(m["depth_range"][0]) for m in members.values())
    )
    OmegaConf.register_new_resolver(
        "cmde.max_depth", lambda members: max(float(m["depth_range"][1]) for m in members.values())
    )


ERROR_FILE = "error.txt"  # a multirun job that stopped on a user error leaves its message here
SKIPPED_FILE = "skipped.txt"  # a job its study runs at another seed only (study.only_seed) says so here
STOPPED_FILE = "stopped.txt"  # a run stopped by SIGTERM (a cluster's time limit, pre-emption, kill) says so here


SMALL_MACHINE = 4  # CPU cores: two jobs at once on a machine this small run several times slower each
RUNNING = Path(tempfile.gettempdir()) / f"cmde-running-{os.getuid() if hasattr(os, 'getuid') else 'user'}"
_warned_busy = False


def announce_run(command: str) -> Path | None:
    """Record this process as a running cmde command (``RUNNING/<pid>``) and, on a machine of at
    most :data:`SMALL_MACHINE` cores, warn once per process when another one runs already
    (two jobs side by side run several times slower: docs/benchmarks.md). Returns the record to
    remove when the run ends (entries of killed processes are ignored and cleared)."""
    global _warned_busy
    try:
        RUNNING.mkdir(parents=True, exist_ok=True)
        others = []
        for entry in RUNNING.iterdir():
            if entry.name.isdigit() and int(entry.name) != os.getpid():
                if process_running(int(entry.name)):
                    others.append(f"pid {entry.name}: {entry.read_text().strip()}")
                else:
                    entry.unlink(missing_ok=True)
        record = RUNNING / str(os.getpid())
        record.write_text(command)
    except OSError:  # a read-only or shared temp folder: no bookkeeping, no warning
        return None
    if others and cores() <= SMALL_MACHINE and not _warned_busy:
        _warned_busy = True
        print(
            f"warning: another cmde command is running on this {cores()}-core machine ({'; '.join(others)}); two "
            "at once run several times slower each (~8× measured on 2 cores)",
            file=sys.stderr,
        )
    return record


class Stopped(BaseException):
    """SIGTERM arrived (a BaseException, as KeyboardInterrupt: nothing catches it by accident)."""


def _stop(signum: int, frame: Any) -> None:
    raise Stopped(f"stopped by signal {signal.Signals(signum).name}")


@dataclass
class Paths:
    """``paths``: where cmde reads and writes (``conf/paths/default.yaml``)."""

    root_dir: str
    log_dir: str
    cache_dir: str
    data_dir: str
    output_dir: str


ENTRY_POINTS: dict[str, type] = {}  # config name → the schema of its entry point's own keys


def hydra_main(config_name: str, schema: type, aliases: Mapping[str, str] | None = None) -> Callable:
    """``@hydra.main`` bound to the project's ``conf/`` folder (Hydra 1.3 semantics, no chdir).

    Before the function runs, the composed config is checked (:func:`cmde.config.schema.check`; ``schema``
    is the dataclass of the entry point's own top-level keys): a bad value stops the run before
    anything is rendered, written or built. In a multirun, a bad value that every job shares
    (not one of the swept keys) stops the sweep once, before its first job. The function then
    gets the config as ``schema``'s typed object (:func:`cmde.config.typed.typed`).

    ``aliases`` name a config group's defaults entry by its group alone on the command line
    (``{"benchmark": "benchmark@_global_"}``: ``benchmark=wild`` for ``benchmark@_global_=wild``),
    for a command whose defaults list places a group outside the group's own package.

    A :class:`~cmde.core.errors.UserError` ends the run with ``error: <message>`` on stderr and exit
    status 2; any other exception is a bug and keeps its traceback. In a multirun a job's user
    error is that line, naming the job's overrides, and its ``error.txt`` (what
    ``cmde-report`` lists); the other jobs still run, and the multirun then exits 2
    (:class:`MultirunSummary`). SIGTERM stops the run (and a multirun's remaining jobs) with exit
    status 143 and leaves ``stopped.txt`` in the run's folder, so the report tells a stopped job
    from an unfinished or failed one. Every run first tunes the allocator (:mod:`cmde.core.allocator`)."""
    import hydra

    ENTRY_POINTS[config_name] = schema

    def wrap(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def clean_errors(cfg: DictConfig) -> Any:
            keep_freed_memory()
            record = announce_run(" ".join(sys.argv))
            main_thread = threading.current_thread() is threading.main_thread()
            previous = signal.signal(signal.SIGTERM, _stop) if main_thread else None
            try:
                check(cfg, schema)
                snapshot.record(cfg)
                return fn(typed(cfg, schema))
            except Stopped as stop:
                from hydra.core.hydra_config import HydraConfig

                if HydraConfig.initialized():
                    stamp = datetime.now(timezone.utc).isoformat(timespec="seconds")
                    (Path(HydraConfig.get().runtime.output_dir) / STOPPED_FILE).write_text(f"{stop} at {stamp}\n")
                print(f"stopped: {_job()}{stop}", file=sys.stderr)
                raise SystemExit(143) from None
            except Exception as err:
                cause = _user_error(err)
                if cause is None:
                    raise
                job = _job()
                if not job:
                    exit_with_error(user_message(cause))
                print(f"error: {job}{user_message(cause)}", file=sys.stderr)
                from hydra.core.hydra_config import HydraConfig

                (Path(HydraConfig.get().runtime.output_dir) / ERROR_FILE).write_text(user_message(cause) + "\n")
                return None
            finally:
                if main_thread:
                    signal.signal(signal.SIGTERM, previous)
                if record is not None:
                    record.unlink(missing_ok=True)

        if not (CONFIG_DIR / f"{config_name}.yaml").exists():
            return lambda: exit_with_error(
                f"{CONFIG_DIR / (config_name + '.yaml')} not found: CMDE_CONFIG_DIR names a folder "
                "without cmde's configs (unset it to use the packaged ones)"
            )
        hydra_entry = hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name=config_name)(clean_errors)
        if not aliases:
            return hydra_entry

        @functools.wraps(hydra_entry)
        def aliased() -> Any:
            sys.argv[1:] = [_alias(arg, aliases) for arg in sys.argv[1:]]
            return hydra_entry()

        return aliased

    return wrap


def _alias(arg: str, aliases: Mapping[str, str]) -> str:
    """A command-line override with its group named as the defaults list names it.

    >>> _alias("benchmark=wild", {"benchmark": "benchmark@_global_"}), _alias("seed=1", {"benchmark": "x"})
    ('benchmark@_global_=wild', 'seed=1')
    """
    key, eq, value = arg.partition("=")
    return f"{aliases[key]}={value}" if eq and key in aliases else arg


def _user_error(err: BaseException | None) -> UserError | None:
    """The :class:`~cmde.core.errors.UserError` behind ``err``, or None for a bug (which keeps its
    traceback). Hydra wraps errors raised while instantiating a config in its own exception,
    with the original as ``__cause__``."""
    while err is not None:
        if isinstance(err, UserError):
            return err
        err = err.__cause__
    return None


def exit_with_error(message: str) -> NoReturn:
    """How every command ends on a user error: ``error: <message>`` on stderr, exit status 2."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def user_message(err: UserError) -> str:
    r"""The error's message. An error raised in a DataLoader worker comes back from torch as
    ``Caught DataError in DataLoader worker process 0. Original Traceback (…)``; its original
    message is the traceback's last line, after the exception's name.

    >>> user_message(UserError("Caught DataError in DataLoader worker process 0.\nOriginal Traceback "
    ...                        "(most recent call last):\n  ...\ncmde.errors.DataError: image 'a.png': not found"))
    "image 'a.png': not found"
    """
    text = str(err)
    if text.startswith("Caught ") and "\nOriginal Traceback" in text:
        last = text.rstrip().splitlines()[-1]
        return last.split(": ", 1)[1] if ": " in last else last
    return text


def _job() -> str:
    """``(job N: overrides) `` inside a Hydra multirun, else nothing."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized() or HydraConfig.get().mode != RunMode.MULTIRUN:
        return ""
    job = HydraConfig.get().job
    return f"(job {job.num}: {job.override_dirname or 'no overrides'}) "


def compose(config_name: str, overrides: list[str] | None = None) -> DictConfig:
    """The config an entry point would see, for tests and notebooks."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        return hydra_compose(config_name=config_name, overrides=overrides or [])


def configured(config_name: str, schema: type[T], **values: Any) -> T:
    """A command's config as Python code gets it: the keys of ``schema`` with the values that
    ``conf/<config_name>.yaml`` writes, ``values`` set over them, checked (one
    :class:`~cmde.core.errors.ConfigError` naming the key) and typed
    (:func:`cmde.config.typed.typed`). Read from the file itself, not composed by Hydra, so it
    works inside a running command too; a key whose value there refers to another group
    (``out: ${paths.output_dir}``) must be given.

    Args:
        config_name: The command's config (``predict``).
        schema: The dataclass of the keys wanted (:class:`cmde.cli.predict.PredictConfig`).
        **values: Values over the file's (a path may be a ``Path``).

    Returns:
        The typed config.

    Raises:
        ConfigError: A value out of its range, or a key of neither the file nor ``schema``.
    """
    written = OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / f"{config_name}.yaml"), resolve=False)
    node = OmegaConf.create({f.name: written[f.name] for f in dataclasses.fields(schema) if f.name in written})
    for key, value in values.items():
        node[key] = str(value) if isinstance(value, os.PathLike) else value
    check(node, schema)
    return typed(node, schema)


@dataclass(frozen=True)
class Override:
    """One command-line override as Hydra's own parser reads it (``+key=``, ``~key``,
    ``group@package=``, sweeps ``a,b`` and ``range(…)``): its key, its value as written and
    whether it sweeps."""

    key: str
    text: str
    sweep: bool

    @property
    def is_setting(self) -> bool:
        """Whether it changes what a run computes (not where it writes, Hydra's own keys or the
        progress bar): the overrides a run records and a report shows."""
        return not self.key.startswith(("paths.", "hydra.", "trainer.enable_progress_bar"))


def parse_overrides(items: Iterable[Any]) -> list[Override]:
    """The overrides ``items`` (strings); Hydra's ``OverrideParseException`` on a malformed one.

    >>> [(o.key, o.text, o.sweep) for o in parse_overrides(["model.ch=true", "+seed=0,1", "~logger"])]
    [('model.ch', 'true', False), ('seed', '0,1', True), ('logger', '', False)]
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides([str(item) for item in items])
    return [Override(o.key_or_group, (o.input_line or "").partition("=")[2], o.is_sweep_override()) for o in parsed]


def swept_keys(config: DictConfig) -> set[str]:
    """The keys a multirun sweeps over: command-line overrides with several values and the
    sweeper's ``params``."""
    keys = set((OmegaConf.select(config, "hydra.sweeper.params") or {}).keys())
    return keys | {o.key for o in parse_overrides(OmegaConf.select(config, "hydra.overrides.task") or []) if o.sweep}


class MultirunSummary(Callback):
    """Hydra callback (``conf/hydra/default.yaml``): before a multirun, a bad value that every
    job shares stops it once (exit status 2); at its end, the command that turns its folder into
    tables, and exit status 2 when a job stopped on a user error."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        swept = swept_keys(config)
        job = OmegaConf.masked_copy(config, [k for k in config if k != "hydra"])
        if "paths" in job:  # each job's own folder is made when it starts (Hydra 1.4 leaves it unset until then)
            job.paths.output_dir = str(config.hydra.sweep.dir)
        values = plain(job)
        shared = [
            p
            for p in problems(values, ENTRY_POINTS.get(config.hydra.job.config_name))
            if not any(p == k or p.startswith((f"{k}=", f"{k}:", f"{k}.")) for k in swept)
        ]
        if shared:
            exit_with_error(f"every job of this sweep would stop: {shared[0]}")

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep = Path(config.hydra.sweep.dir)
        print(f"report: cmde-report {sweep}")
        failed = sorted(p.parent.name for p in sweep.glob(f"*/{ERROR_FILE}"))
        if failed:
            exit_with_error(
                f"{len(failed)} job(s) stopped on bad input: {', '.join(failed)} "
                f"(their {ERROR_FILE}; the report lists them)"
            )
