"""The tests' command server (tests/commands.py) fails closed: it forks a command only when its
environment matches the server's but for variables read at run time, and refuses to fork once
forking is unsafe."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import commands

SERVER_ENV = {"PATH": "/usr/bin", "OMP_NUM_THREADS": "1", "PYTEST_CURRENT_TEST": "a (call)"}


def test_a_command_forks_only_in_the_server_s_environment():
    same = dict(SERVER_ENV, PYTEST_CURRENT_TEST="b (call)", CMDE_MALLOC_TUNING="0")  # read at run time
    assert commands.can_fork(["-m", "cmde.cli.train"], same, SERVER_ENV)
    assert commands.can_fork([commands.TRAIN], same, SERVER_ENV)
    for differs in (
        dict(SERVER_ENV, TIMM_FUSED_ATTN="0"),  # a variable nobody listed: read at import, perhaps
        dict(SERVER_ENV, OMP_NUM_THREADS="2"),
        {k: v for k, v in SERVER_ENV.items() if k != "OMP_NUM_THREADS"},
    ):
        assert not commands.can_fork(["-m", "cmde.cli.train"], differs, SERVER_ENV), differs
    assert not commands.can_fork(["-c", "print(1)"], SERVER_ENV, SERVER_ENV)


def test_forking_is_refused_once_a_thread_pool_has_started():
    probe = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import commands, torch; "
        "imported = commands.os_threads(); before = commands.fork_hazard(imported); "
        "torch.ones(512, 512) @ torch.ones(512, 512); print(before, '|', commands.fork_hazard(imported))"
    )
    env = {"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2"}
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    before, after = out.stdout.strip().split(" | ")
    assert before == "None" and "a thread pool started since" in after, out.stdout


def test_the_server_forks_in_the_tests_own_environment(tmp_path):
    """The suite's own commands are served by forks (else the server would have said why)."""
    result = commands.run(["-m", "cmde.cli.synth", "--help"], cwd=tmp_path, timeout=300)
    assert result.returncode == 0, result.stderr
    assert commands._server is not None and commands._server.refused is None
