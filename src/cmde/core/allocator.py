"""Keep freed memory for reuse: a CPU speed setting of glibc's allocator, for every entry point.

A training step on CPU allocates and frees the same large activation buffers every step. By
default glibc serves blocks above a (dynamic, at most 32 MB) threshold with ``mmap`` and returns
freed memory at the top of the heap to the system once it exceeds 128 KB, so each step maps
fresh pages and the kernel zero-fills them again. :func:`keep_freed_memory` raises both limits
(``mallopt(M_MMAP_THRESHOLD)``, ``mallopt(M_TRIM_THRESHOLD)``) so freed buffers are reused:
the tiny model's training step is faster (timings: docs/benchmarks.md), with bit-identical
results (only where memory comes from changes; ``benchmarks/bench_job.py``). The process keeps
its peak memory instead of handing it back between steps. It does nothing where the C library
is not glibc (macOS, musl) and can be turned off with ``CMDE_MALLOC_TUNING=0``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameter numbers (malloc.h)
LIMIT = 1 << 30  # 1 GiB: larger than any buffer a step frees and reallocates


def keep_freed_memory() -> bool:
    """Set glibc's trim and mmap thresholds to :data:`LIMIT`; True if it did."""
    if os.environ.get("CMDE_MALLOC_TUNING", "1") == "0" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    return bool(libc.mallopt(M_MMAP_THRESHOLD, LIMIT)) and bool(libc.mallopt(M_TRIM_THRESHOLD, LIMIT))
