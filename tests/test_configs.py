"""Every option of every config group composes into each command that uses it and passes the
schema check; every sweep composes with its command, each of its jobs passes the check, and
its job count (its overrides expanded by Hydra's parser) equals the count its file states."""

from __future__ import annotations

import importlib
import itertools
import math
import re

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser

from cmde.cli import config_keys
from cmde.config.runner import CONFIG_DIR, ENTRY_POINTS
from cmde.config.schema import plain, problems

for module in config_keys.ENTRY_MODULES:  # each registers its config's schema
    importlib.import_module(module)

SWEEP_COMMANDS = {"stereo_members": "train_stereo"}  # every other sweep is one of train's


def composed(config_name: str, overrides: list[str], hydra: bool = True):
    with initialize_config_dir(version_base="1.3", config_dir=str(CONFIG_DIR)):
        return compose(config_name, overrides, return_hydra_config=hydra)


def bad_values(config_name: str, overrides: list[str]) -> list[str]:
    """What the schema check of the composed config would stop on, except required values a
    user must give (a dataset's root, a paper run's pretrained weights)."""
    values = plain(composed(config_name, overrides, hydra=False))
    return [p for p in problems(values, ENTRY_POINTS[config_name]) if "required, no value given" not in p]


def group_options() -> list[tuple[str, str, str]]:
    """(command config, group override key, option) for every option file of every group in
    each command's defaults tree (Hydra's own groups aside, its launcher included)."""
    cases = []
    for name in sorted(ENTRY_POINTS):
        choices = composed(name, []).hydra.runtime.choices
        for key in sorted(choices):
            folder = key.split("@")[0]
            if folder.startswith("hydra") and folder != "hydra/launcher":
                continue
            cases += [(name, key, p.stem) for p in sorted((CONFIG_DIR / folder).glob("*.yaml"))]
    return cases


CASES = group_options()


def params() -> list:
    """Each option once in the default suite (with train where train uses it), again with every
    other command that uses it in the slow one."""
    first, out = {}, []
    for name, key, option in sorted(CASES, key=lambda c: (c[0] != "train", c)):
        if key == "sweep":
            continue
        fast = first.setdefault((key, option), name) == name
        out.append(
            pytest.param(name, key, option, id=f"{name}:{key}={option}", marks=[] if fast else [pytest.mark.slow])
        )
    return out


def test_the_cases_cover_every_group_and_command():
    groups = {key.split("@")[0] for _, key, _ in CASES}
    assert {
        "data",
        "model",
        "loss",
        "optimizer",
        "trainer",
        "label_confidence",
        "ensemble",
        "sweep",
        "experiment",
        "debug",
        "hydra/launcher",
        "benchmark",
    } <= groups
    assert {name for name, _, _ in CASES} >= {"train", "train_stereo", "sidecars", "evaluate", "label_quality", "check"}
    assert ("train", "optimizer", "sgd") in CASES and ("train", "data", "mix") in CASES


@pytest.mark.parametrize(("config_name", "group", "option"), params())
def test_every_option_of_every_group_composes_and_passes_the_check(config_name, group, option):
    if option.startswith("slurm"):
        pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    assert bad_values(config_name, [f"{group}={option}"]) == []


def stated_jobs(sweep: str) -> int:
    text = (CONFIG_DIR / "sweep" / f"{sweep}.yaml").read_text()
    (count,) = re.findall(r"sweeper:\s+# (\d+) jobs", text)
    return int(count)


@pytest.mark.parametrize("sweep", sorted(p.stem for p in (CONFIG_DIR / "sweep").glob("*.yaml")))
def test_every_sweep_composes_and_each_job_passes_the_check(sweep):
    command = SWEEP_COMMANDS.get(sweep, "train")
    cfg = composed(command, [f"sweep={sweep}"])
    assert cfg.task_name == sweep  # its runs go to logs/<sweep>/multiruns
    params = [f"{k}={v}" for k, v in cfg.hydra.sweeper.params.items()]
    swept = OverridesParser.create().parse_overrides(params)  # as Hydra's basic sweeper expands them
    jobs = list(itertools.product(*[[f"{o.key_or_group}={v}" for v in o.sweep_string_iterator()] for o in swept]))
    grid = math.prod(len(str(v).split(",")) for v in cfg.hydra.sweeper.params.values())
    assert len(jobs) == grid == stated_jobs(sweep)
    # every combination of the other parameters at one seed, and every seed with one of them: a
    # training seed changes no other value, and each composition costs 0.3 s (45 jobs in regime)
    seeds = [i for i, o in enumerate(swept) if o.key_or_group == "seed"]
    checked = {tuple(v for i, v in enumerate(job) if i not in seeds): job for job in reversed(jobs)}
    checked |= {tuple(job[i] for i in seeds): job for job in reversed(jobs)} if seeds else {}
    for job in checked.values():
        assert bad_values(command, [f"sweep={sweep}", *job]) == [], job


def test_a_sweep_of_another_command_is_refused_by_the_check():
    found = bad_values("train", ["sweep=stereo_members"])
    assert any(p.startswith("stereo_data") for p in found), found
