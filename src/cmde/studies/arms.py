"""A study's arms. A run declares the arm it is: ``study.arm`` (an ASCII id) and ``study.arm_name``,
which the option files of ``conf/arm/`` set (``arm=ca`` → ``C``, "CA (CH + CAL)"), recorded in its
``metrics.json`` config since run format 4. Adding an arm is one such file.

Runs of formats 1–3 declared nothing; their arm is told from their config as those versions did
(:func:`legacy_option`), and its id and name are then those the packaged option file declares now:

* ``trainer.max_epochs=0`` → ``zero_shot`` (A);
* ``data.reader.label=depth`` → ``true_labelled`` (D) with ``label_mask=ensemble``, else
  ``true_all`` (D_all, written D′ then);
* CAL with ``cal_weights`` ``oracle`` → ``oracle`` (E), ``shuffled`` → ``shuffled`` (F), else
  ``ca`` (C) with the confidence head and ``cal`` (C_cal, written C′ then) without;
* neither CH nor CAL → ``baseline`` (B); CH alone is no arm.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import yaml

from cmde.config.runner import CONFIG_DIR

#: the options a CH × CAL grid of format 1–3 is told as: runs of those alone are no regime study
LEGACY_ABLATION = ("baseline", "ca", "cal")


def _true(value: str) -> bool:
    return str(value).lower() in ("true", "1")


def legacy_option(value: Callable[[str], str]) -> str | None:
    """The ``conf/arm/`` option of a run of format 1–3, told from its config values ``value(key)``
    (strings, "" where absent), or None for a run that is no arm (module docstring).

    >>> config = {"model.ch": "False", "loss.cal": "True", "loss.cal_weights": "shuffled"}
    >>> legacy_option(lambda key: config.get(key, ""))
    'shuffled'
    """
    if value("trainer.max_epochs") == "0":
        return "zero_shot"
    if value("data.reader.label") == "depth":
        return "true_labelled" if value("data.reader.label_mask") == "ensemble" else "true_all"
    ch, cal, weights = _true(value("model.ch")), _true(value("loss.cal")), value("loss.cal_weights") or "confidence"
    if cal:
        return {"oracle": "oracle", "shuffled": "shuffled"}.get(weights, "ca" if ch else "cal")
    return None if ch else "baseline"


@functools.cache
def declared(option: str) -> dict[str, str]:
    """The ``study`` node (``arm``, ``arm_name``) that the packaged ``conf/arm/<option>.yaml`` sets.

    >>> declared("cal")
    {'arm': 'C_cal', 'arm_name': 'CAL alone'}
    """
    return yaml.safe_load((CONFIG_DIR / "arm" / f"{option}.yaml").read_text())["study"]
