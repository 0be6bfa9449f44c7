"""The format of a run folder, and how the runs of earlier cmde versions read.

A run folder holds ``metrics.json`` (since format 3 with ``"format_version"``) and Hydra's
``.hydra/`` (``overrides.yaml``, ``config.yaml``, ``hydra.yaml``; since format 3 also
``resolved.yaml`` and ``config_tree.json``, :mod:`cmde.config.snapshot`).

========  ============  ==================================================================
format    written       what changed
========  ============  ==================================================================
1         to 2026-12-18  the P_c rule's keys under ``confidence.`` (group ``confidence=``)
2         to 2026-12-22  renamed ``label_confidence.``; no ``format_version``
3         to 2026-12-23  ``format_version`` in ``metrics.json``; each run's resolved config
                         and its config tree's hash
4         to 2026-12-23  the arm of a study the run is, declared: ``study.arm`` and
                         ``study.arm_name`` in its config (``conf/arm/*.yaml`` set them);
                         the runs of formats 1–3 have theirs told from their config
                         (:mod:`cmde.studies.arms`)
5         since          ``sequences.json``: each test sequence's sums (ARE, δ1 and keypoint
                         error against the true depth), per tested weights (``test``,
                         ``test_last``), and each training sequence's memorisation-slope
                         sums (``test/memorisation``, …); ``cmde-report``'s intervals
                         resample them, and fall back to the seeds alone without the file
========  ============  ==================================================================

A key of an older run reads under its current name (:data:`RENAMES`): in its overrides (the
``.hydra/overrides.yaml`` entries and sweep parameters) and in its configs. A run without
``format_version`` is format 1 or 2; a rename then applies where the old key is there and the
new one is not. Metric names have not changed since ``metrics.json`` was first written.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from cmde.core.errors import DataError

RUN_FORMAT = 5
SEQUENCES_FILE = "sequences.json"  # each test sequence's sums (format 5)
RENAMES: dict[int, dict[str, str]] = {  # format → {old key: new key}, the renames that format made
    2: {"confidence": "label_confidence"},
}


def format_of(results: dict[str, Any], path: Path) -> int | None:
    """The format of a run's ``metrics.json`` content; None where it has no version (1 or 2).

    A run of a newer cmde is refused, naming the file.

    Args:
        results: The content of the run's ``metrics.json``.
        path: That file, for messages.

    Returns:
        Its ``format_version``, or None where it has none (format 1 or 2).

    Raises:
        DataError: A ``format_version`` that is not a whole number from 1 to :data:`RUN_FORMAT`.
    """
    version = results.get("format_version")
    if version is None:
        return None
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= RUN_FORMAT:
        raise DataError(
            f"'{path}': format_version {version!r}; this cmde reads run formats 1 to {RUN_FORMAT} "
            "(a newer cmde wrote it: upgrade cmde)"
        )
    return version


def _renames(version: int | None) -> list[tuple[str, str]]:
    return [
        pair for made, table in sorted(RENAMES.items()) if version is None or version < made for pair in table.items()
    ]


def upgrade_key(key: str, version: int | None = None) -> str:
    """A key (or config group) of a run of format ``version`` under its current name.

    Args:
        key: The dotted key or config group.
        version: The run's format (None: 1 or 2, every rename applies).

    Returns:
        The key under its current name.

    Examples:
        >>> upgrade_key("confidence.sigma"), upgrade_key("data.confidence"), upgrade_key("confidence.sigma", 3)
        ('label_confidence.sigma', 'data.confidence', 'confidence.sigma')
    """
    for old, new in _renames(version):
        if key == old or key.startswith(f"{old}."):
            key = new + key[len(old) :]
    return key


def upgrade_overrides(items: list[Any], version: int | None = None) -> list[str]:
    """Command-line overrides (``+key=value``, ``~key``, ``group=option``) with their keys renamed.

    Args:
        items: The overrides (sweep parameters too); each is read as a string.
        version: The run's format (None: 1 or 2).

    Returns:
        The overrides with :func:`upgrade_key` applied to each key, values unchanged.

    Examples:
        >>> upgrade_overrides(["confidence.sigma=0.5,0.7", "+confidence.x=1", "model.ch=true"])
        ['label_confidence.sigma=0.5,0.7', '+label_confidence.x=1', 'model.ch=true']
    """
    upgraded = []
    for item in map(str, items):
        head, eq, value = item.partition("=")
        sign = head[: len(head) - len(head.lstrip("+~"))]
        key, at, package = head[len(sign) :].partition("@")
        upgraded.append(f"{sign}{upgrade_key(key, version)}{at}{package}{eq}{value}")
    return upgraded


def upgrade_config(config: dict[str, Any], version: int | None = None) -> dict[str, Any]:
    """A run's config (nested dict) with its renamed nodes moved to their current keys.

    A new key already there wins (a rename applies only where the old key stands alone).

    Args:
        config: The run's config as a nested dict (not modified).
        version: The run's format (None: 1 or 2).

    Returns:
        An upgraded deep copy.

    Examples:
        >>> upgrade_config({"confidence": {"sigma": 0.5}, "seed": 1})
        {'seed': 1, 'label_confidence': {'sigma': 0.5}}
    """
    config = copy.deepcopy(config)
    for old, new in _renames(version):
        *parents, leaf = old.split(".")
        *new_parents, new_leaf = new.split(".")
        source, target = _node(config, parents), _node(config, new_parents)
        if isinstance(source, dict) and leaf in source and isinstance(target, dict) and new_leaf not in target:
            target[new_leaf] = source.pop(leaf)
    return config


def _node(config: dict, parts: list[str]) -> Any:
    for part in parts:
        config = config.get(part) if isinstance(config, dict) else None
    return config
