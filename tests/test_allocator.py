"""cmde.core.allocator: glibc's thresholds are raised in the process (and can be turned off)."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from cmde.core.allocator import keep_freed_memory

pytestmark = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's allocator only")

PROBE = """
import ctypes, ctypes.util, sys
from cmde.core.allocator import keep_freed_memory
libc = ctypes.CDLL(ctypes.util.find_library("c"))
class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                               "fsmblks", "uordblks", "fordblks", "keepcost")]
libc.mallinfo2.restype = MallInfo2
print(keep_freed_memory())
block = ctypes.create_string_buffer(64 << 20)  # 64 MiB: above glibc's default mmap threshold
print(libc.mallinfo2().hblkhd)  # bytes in mmap-ed blocks
"""


def probe(env: dict[str, str]) -> tuple[bool, int]:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True)
    tuned, mmapped = out.stdout.split()
    return tuned == "True", int(mmapped)


def test_a_large_block_comes_from_the_heap_once_tuned(monkeypatch):
    import os

    tuned, mmapped = probe(os.environ | {"CMDE_MALLOC_TUNING": "1"})
    assert tuned and mmapped < (64 << 20)  # served from the heap, which keeps it for reuse
    untouched, mmapped = probe(os.environ | {"CMDE_MALLOC_TUNING": "0"})
    assert not untouched and mmapped >= (64 << 20)  # glibc's default: its own mapping, unmapped on free
    monkeypatch.setenv("CMDE_MALLOC_TUNING", "0")
    assert keep_freed_memory() is False
