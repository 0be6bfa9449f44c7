"""The errors that mean "the user gave cmde something wrong".

Only a :class:`UserError` becomes a one-line ``error: …`` message (exit status 2) at an entry
point (:func:`cmde.config.runner.hydra_main`); every other exception is a bug and keeps its traceback.
Each message names the file or the config key and says what was expected.

* :class:`DataError` — a file is missing, unreadable, or does not hold what was expected
  (images, depth maps, sidecars, manifests, calibrations, checkpoints);
* :class:`ConfigError` — a config value or command-line argument is out of its range.

Both are also ``ValueError``\\ s, so Python callers that catch ``ValueError`` keep working.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input from the user: a file, a config value or a command-line argument."""


class DataError(UserError):
    """A file is missing, unreadable, or does not hold what was expected."""


class ConfigError(UserError):
    """A config value or command-line argument is invalid; the message names the key."""
