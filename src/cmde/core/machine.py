"""What the machine gives this process."""

from __future__ import annotations

import os


def cores() -> int:
    """The CPU cores this process may run on.

    Its affinity where the system tells it, else the machine's count.

    Returns:
        At least 1.
    """
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
