"""cmde's optional extras (``pip install 'cmde[<extra>]'``).

The imports of a feature that the bare package does not install.

Such an import stands inside the function of its feature, in a ``with extra(...)`` block, so the
bare package imports without it and a missing extra is one line naming the feature, the module
and the install command::

    with extra("viz", "pointcloud=true"):
        import plyfile

tests/test_dependencies.py holds every import to this: outside such a block a module imports only
what ``pyproject.toml`` declares for every install, inside it only what its extra declares.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from cmde.core.errors import ConfigError


@contextlib.contextmanager
def extra(name: str, feature: str) -> Iterator[None]:
    """Turn an ``ImportError`` raised in the block into a :class:`~cmde.core.errors.ConfigError`.

    Args:
        name: The extra that installs the block's imports, as ``pyproject.toml`` names it.
        feature: What needs them, as the user asked for it (an option such as ``pointcloud=true``,
            or a command).

    Raises:
        ConfigError: ``<feature> needs <module>: pip install 'cmde[<name>]'``.

    >>> with extra("viz", "pointcloud=true"):
    ...     import not_a_module_of_anyone
    Traceback (most recent call last):
    cmde.core.errors.ConfigError: pointcloud=true needs not_a_module_of_anyone: pip install 'cmde[viz]'
    """
    try:
        yield
    except ImportError as err:
        module = (err.name or str(err)).split(".")[0]
        raise ConfigError(f"{feature} needs {module}: pip install 'cmde[{name}]'") from None
