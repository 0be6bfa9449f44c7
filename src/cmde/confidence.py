"""Deprecated: ``python -m cmde.confidence`` is :mod:`cmde.sidecars` (``cmde-sidecars``) under its
old name, kept for one release (0.2 removes it)."""

import sys

from cmde.sidecars import main

if __name__ == "__main__":
    print(
        "warning: 'python -m cmde.confidence' is deprecated and will be removed in cmde 0.2: use 'cmde-sidecars' "
        "(or 'python -m cmde.sidecars'), which takes the same arguments",
        file=sys.stderr,
    )
    main()
