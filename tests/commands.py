"""Run cmde's commands as the tests' subprocesses, without paying their imports every time.

``run(["-m", "cmde.cli.train", ...], cwd=...)`` returns what ``subprocess.run([sys.executable, ...],
capture_output=True, text=True)`` would. Starting Python and importing torch, Lightning and
torchmetrics costs a command about 7 s on 2 cores, more than most test commands then do. So
the first call starts a *command server* (this file run as a script): one process per test
worker that imports every cmde entry point once and then forks a child per command. The child
is the command's own process, as fresh as a new interpreter after those imports: it gets the
test's working folder, environment, argv, ``sys.path[0]``, new random seeds and files as
stdin/stdout/stderr, runs the module (``-m``) or script as ``__main__`` and exits as Python
does (``atexit``, flushed streams, a traceback and status 1 on an uncaught exception, the
status of ``SystemExit``).

The server fails closed. A command forks only when its environment equals the server's but for
variables known to be read at run time, not at import (:data:`RUN_TIME_ENV`); any other
difference (``TIMM_FUSED_ATTN``, ``PYTORCH_*``, a variable nobody listed) gets a real
subprocess, as do ``-c`` snippets, every command off Linux (forking a process that has loaded
system frameworks is unsafe on macOS) and ``CMDE_TEST_FORK=0`` (to rule the server out). Before
each fork the server checks that it is still safe to fork (:func:`fork_hazard`: CUDA not
initialised, no thread pool started since its imports, such as torch's OpenMP pool); if not, it
refuses, and that command and every later one run as real subprocesses.
The real interpreter start is still tested: the shared training fixtures (``conftest.py``), the
DDP and kill tests and the wheel test run real processes.
"""

from __future__ import annotations

import atexit
import gc
import importlib
import json
import os
import random
import runpy
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from importlib import metadata
from pathlib import Path

import numpy as np

TRAIN = str(Path(__file__).resolve().parents[1] / "train.py")  # the card's entry
SMOKE = ["experiment=smoke", "trainer.enable_progress_bar=false"]
# read when a command runs, never while the server imports: these may differ from the server's
RUN_TIME_ENV = frozenset(
    {
        "PYTEST_CURRENT_TEST",
        "PWD",
        "OLDPWD",
        "CMDE_MALLOC_TUNING",
        "CMDE_KILL_SEED",
        "HYDRA_FULL_ERROR",
        "OPENCV_FFMPEG_LOGLEVEL",  # read by OpenCV when a process first opens a video
    }
)


def can_fork(args: list[str], env: dict[str, str], server_env: dict[str, str]) -> bool:
    """Whether the server (started with ``server_env``) may run ``args`` in ``env`` as a fork."""
    if not (args and (args[0] == "-m" or args[0].endswith(".py"))):
        return False
    return all(env.get(k) == server_env.get(k) for k in (set(env) | set(server_env)) - RUN_TIME_ENV)


def os_threads() -> int:
    return len(os.listdir("/proc/self/task"))


def fork_hazard(imported_threads: int) -> str | None:
    """Why this process must not fork, or None: CUDA initialised, or more OS threads than it had
    right after its imports (``imported_threads``). The pools imports start (OpenBLAS's,
    OpenCV's) fork cleanly; one started later — torch's OpenMP pool after a parallel op — does
    not: a forked child of it can hang in its first parallel region."""
    import torch

    if torch.cuda.is_initialized():
        return "CUDA is initialised"
    threads = os_threads()
    if threads > imported_threads:
        return f"{threads} OS threads, {imported_threads} after its imports: a thread pool started since"
    return None


class Server:
    """The command server of this test process, started at its first command."""

    def __init__(self):
        self.env = dict(os.environ)
        self.refused: str | None = None
        self.proc = subprocess.Popen([sys.executable, __file__], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self.pending = b""
        atexit.register(self.proc.kill)

    def serves(self, args: list[str], env: dict[str, str]) -> bool:
        return self.refused is None and can_fork(args, env, self.env)

    def run(
        self, args: list[str], cwd: Path, env: dict[str, str], timeout: float
    ) -> subprocess.CompletedProcess | None:
        """The command's result, or None when the server refuses to fork (:func:`fork_hazard`)."""
        with tempfile.TemporaryDirectory() as tmp:
            out, err = Path(tmp) / "stdout", Path(tmp) / "stderr"
            request = {"args": args, "cwd": str(cwd), "env": env, "stdout": str(out), "stderr": str(err)}
            self.proc.stdin.write(json.dumps(request).encode() + b"\n")
            self.proc.stdin.flush()
            started = self.reply(None)
            if "refused" in started:
                self.refused = started["refused"]
                print(f"tests/commands.py: the command server stopped forking: {self.refused}", file=sys.stderr)
                return None
            pid = started["pid"]
            done = self.reply(timeout)
            if done is None:  # ran past the timeout: killed, as subprocess.run kills it
                os.kill(pid, signal.SIGKILL)
                self.reply(None)
            argv = [sys.executable, *args]
            stdout, stderr = out.read_text(errors="replace"), err.read_text(errors="replace")
            if done is None:
                raise subprocess.TimeoutExpired(argv, timeout, stdout, stderr)
            return subprocess.CompletedProcess(argv, done["status"], stdout, stderr)

    def reply(self, timeout: float | None) -> dict | None:
        """The server's next JSON line; None if none came within ``timeout`` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        while b"\n" not in self.pending:
            wait = None if deadline is None else max(deadline - time.monotonic(), 0)
            if not select.select([fd], [], [], wait)[0]:
                return None
            chunk = os.read(fd, 65536)
            if not chunk:
                raise RuntimeError(f"the command server stopped (status {self.proc.wait()})")
            self.pending += chunk
        line, self.pending = self.pending.split(b"\n", 1)
        return json.loads(line)


_server: Server | None = None


def run(
    args: list[str], cwd: Path | None = None, timeout: float = 600, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    """``subprocess.run([sys.executable, *args], capture_output=True, text=True, ...)``, served
    by a forked child of the command server where it can be (module docstring)."""
    global _server
    env = dict(os.environ if env is None else env)
    forks = sys.platform == "linux" and os.environ.get("CMDE_TEST_FORK", "1") != "0"
    if forks and _server is None:
        _server = Server()
    served = (
        _server.run(list(args), Path(cwd or os.getcwd()), env, timeout) if forks and _server.serves(args, env) else None
    )
    if served is None:
        return subprocess.run(
            [sys.executable, *args], capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env
        )
    return served


CACHE: Path | None = None  # the test session's shared benchmark cache (conftest.py's smoke_cache)


def shared_cache(*overrides: str) -> list[str]:
    """``paths.cache_dir=`` the session's shared cache, unless ``overrides`` name a cache of their
    own (or there is no session): the smoke benchmark is rendered once, by whichever command needs
    it first, while the cache's lock holds the others back."""
    if CACHE is None or any(o.startswith("paths.cache_dir=") for o in overrides):
        return []
    return [f"paths.cache_dir={CACHE}"]


def smoke_training(tmp: Path, *overrides: str, multirun: bool = False, timeout: float = 900, own_cache: bool = False):
    """``python train.py [-m] experiment=smoke paths.log_dir=<tmp> <overrides>`` run in ``tmp``,
    with the session's shared benchmark cache unless ``own_cache`` (then ``<tmp>/cache``)."""
    cache = [] if own_cache else shared_cache(*overrides)
    return run([TRAIN, *(["-m"] if multirun else []), *SMOKE, f"paths.log_dir={tmp}", *cache, *overrides], tmp, timeout)


def entry_modules() -> list[str]:
    """The modules of cmde's console scripts (pyproject.toml's ``[project.scripts]``)."""
    scripts = metadata.entry_points(group="console_scripts")
    return sorted({s.value.split(":")[0] for s in scripts if s.name.startswith("cmde-")})


def execute(request: dict) -> None:
    """In the forked child: become the command of ``request`` and run it to its exit."""
    for fd, path, flags in (
        (0, os.devnull, os.O_RDONLY),
        (1, request["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC),
        (2, request["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC),
    ):
        opened = os.open(path, flags)
        os.dup2(opened, fd)
        os.close(opened)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    tempfile.tempdir = None
    random.seed()
    np.random.seed()
    args = request["args"]
    if args[0] == "-m":
        name, sys.argv = args[1], [args[1], *args[2:]]
        for loaded in (name, f"{name}.__main__"):  # run afresh as __main__, as ``python -m`` does
            sys.modules.pop(loaded, None)
        sys.path[0] = os.getcwd()
        runpy.run_module(name, run_name="__main__", alter_sys=True)
    else:
        sys.argv = list(args)
        sys.path[0] = str(Path(args[0]).resolve().parent)
        runpy.run_path(args[0], run_name="__main__")


def exit_as_python(main) -> None:
    """Run ``main()`` and end the process as the interpreter ends a program: the status of its
    ``SystemExit`` (a message printed, status 1), or the traceback and status 1; then its other
    threads joined, ``atexit`` run and the streams flushed. The teardown of every module that
    follows in a real interpreter is skipped (half a second with torch loaded)."""
    try:
        main()
        status = 0
    except SystemExit as stop:
        status = stop.code
        if not (status is None or isinstance(status, int)):
            print(status, file=sys.stderr)
            status = 1
    except BaseException:
        traceback.print_exc()
        status = 1
    for thread in threading.enumerate():
        if thread is not threading.main_thread() and not thread.daemon:
            thread.join()
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status or 0)


def serve() -> None:
    """The server's loop: one JSON request per line on stdin, the child's pid and then its
    status as JSON lines on stdout."""
    for name in entry_modules():
        importlib.import_module(name)
    imported_threads = os_threads()
    gc.freeze()  # the imports stay out of every child's collections: its pages stay shared
    requests, replies = os.fdopen(os.dup(0)), os.fdopen(os.dup(1), "w")
    for line in requests:
        request = json.loads(line)
        hazard = fork_hazard(imported_threads)
        if hazard:
            replies.write(json.dumps({"refused": hazard}) + "\n")
            replies.flush()
            continue
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            requests.close()
            replies.close()
            exit_as_python(lambda: execute(request))  # noqa: B023 (the child runs it at once)
        replies.write(json.dumps({"pid": pid}) + "\n")
        replies.flush()
        _, status = os.waitpid(pid, 0)
        replies.write(json.dumps({"status": os.waitstatus_to_exitcode(status)}) + "\n")
        replies.flush()


if __name__ == "__main__":
    serve()
