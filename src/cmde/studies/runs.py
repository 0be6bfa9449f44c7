"""The runs of a study as :class:`Job` records: a folder's overrides, how it ended and what it
measured (``metrics.json``, ``curves.json``, ``sequences.json``), for :mod:`cmde.studies.report`."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml
from hydra.errors import HydraException

from cmde import files
from cmde.config.runner import ERROR_FILE, SKIPPED_FILE, STOPPED_FILE, parse_overrides
from cmde.core.errors import DataError
from cmde.files.run_format import SEQUENCES_FILE, format_of, upgrade_config, upgrade_overrides
from cmde.studies.arms import declared, legacy_option

ARM = "study.arm"  # the arm a run declares (cmde.studies.arms)
SIGMA = "label_confidence.sigma"
STUDY_KEYS = (SIGMA, "model.ch", "loss.cal", "data", ARM)
BENCHMARK_SEED = "data.prepare.benchmark.seed"
PRIOR_SEED = "prior.seed"  # which prior a fine-tuning run starts from (model.pretrained=prior)


def scene_set(jobs: list[Job]) -> dict[Path, str]:
    """Each job's benchmark seed, with its prior (``"0, prior 1"``) where the jobs start from
    several: the unit the regime tables pair seeds within."""
    several = len({j.value(PRIOR_SEED) or "0" for j in jobs if j.status == "done"}) > 1
    return {
        j.path: f"{j.value(BENCHMARK_SEED)}, prior {j.value(PRIOR_SEED) or '0'}" if several else j.value(BENCHMARK_SEED)
        for j in jobs
    }


def trains_on_pc(job: Job) -> bool:
    """Whether the job's training uses the ensemble's P_c: a confidence head, or CAL with weights
    from P_c (the oracle's come from the true error instead, prior_agreement's from a teacher)."""
    if job.value("loss.cal").lower() == "true" and job.value("loss.cal_weights") not in ("oracle", "prior_agreement"):
        return True
    return job.value("model.ch").lower() == "true"


def _sigma(job: Job) -> str:
    value = job.value(SIGMA)
    return f"{float(value):g}" if value else ""


def arms_per_sigma(jobs: list[Job]) -> list[Job]:
    """The jobs with each arm that trains with P_c (:func:`trains_on_pc`) split by σ, where the
    finished jobs ran at several: its id becomes ``<arm>@<σ>`` and its name ``<name>, σ <σ>``
    (``C@0.2``), so that the tables pair it within its σ; an arm that does not use P_c (B, D, A,
    the oracle E) keeps its id and pairs with every σ, and is refused if it ran at several (which
    of its runs would pair with which σ?).

    >>> def job(arm, sigma, cal):
    ...     config = {"label_confidence": {"sigma": sigma}, "model": {"ch": False}, "loss": {"cal": cal}}
    ...     return Job(Path(arm + str(sigma)), {ARM: arm}, "done", config=config)
    >>> [j.value(ARM) for j in arms_per_sigma([job("B", 0.7, False), job("C", 0.7, True), job("C", 0.2, True)])]
    ['B', 'C@0.7', 'C@0.2']
    """
    done = [j for j in jobs if j.status == "done" and j.value(ARM)]
    if len({_sigma(j) for j in done}) < 2:
        return jobs
    sigmas: dict[str, set[str]] = {}
    for job in done:
        if not trains_on_pc(job):
            sigmas.setdefault(job.value(ARM), set()).add(_sigma(job))
    for arm, values in sigmas.items():
        if len(values) > 1:
            raise DataError(
                f"arm {arm} does not train with P_c but ran at several {SIGMA} ({', '.join(sorted(values))}): "
                "run it at one σ, or report each σ's runs on their own"
            )

    def split(job: Job) -> Job:
        if job.status != "done" or not job.value(ARM) or not trains_on_pc(job):
            return job
        sigma, name = _sigma(job), job.value("study.arm_name")
        named = {ARM: f"{job.value(ARM)}@{sigma}", **({"study.arm_name": f"{name}, σ {sigma}"} if name else {})}
        return replace(job, overrides={**job.overrides, **named})

    return [split(j) for j in jobs]


@dataclass
class Job:
    """One run: where it is, its overrides, how it ended and what it measured."""

    path: Path
    overrides: dict[str, str]
    status: str  # done | skipped (study.only_seed) | failed | stopped (SIGTERM) | unfinished
    error: str = ""
    metrics: dict[str, float] = field(default_factory=dict)  # "are", "true/are", … of the reported split
    split: str = "test"
    curves: dict[str, list] = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    legacy_arm: str | None = None  # a run of format 1–3: the conf/arm option told from its config
    sequences: dict = field(default_factory=dict)  # sequences.json (format 5): per-sequence sums
    validation: dict[str, float] = field(default_factory=dict)  # the best checkpoint's val/* (prefix dropped)

    def value(self, key: str) -> str:
        """The key's override, else its value in the resolved config ("" if neither has it, or null)."""
        if key in self.overrides:
            return self.overrides[key]
        node = self.config
        for part in ("data", "name") if key == "data" else key.split("."):
            node = node.get(part, {}) if isinstance(node, dict) else {}
        return "" if node == {} or node is None else str(node)


def _overrides(path: Path, version: int | None) -> dict[str, str]:
    listing = path / ".hydra" / "overrides.yaml"
    if not listing.is_file():
        return {}
    try:
        items = yaml.safe_load(listing.read_text()) or []
    except yaml.YAMLError as err:
        raise DataError(f"overrides '{listing}': not valid YAML: {err}") from err
    try:
        overrides = parse_overrides(upgrade_overrides(items, version))
    except HydraException as err:
        raise DataError(f"overrides '{listing}': not Hydra overrides: {err}") from err
    return {o.key: o.text for o in overrides if o.is_setting}


CHECKPOINTS = {"best": "test", "last": "test_last"}  # report option → metrics.json split


def read_job(path: Path, checkpoint: str = "best") -> Job:
    """The run in ``path``, its keys under their current names (:mod:`cmde.files.run_format`)."""
    results = files.read_json(path / "metrics.json") if (path / "metrics.json").is_file() else None
    version = None if results is None else format_of(results, path / "metrics.json")
    overrides = _overrides(path, version)
    if results is not None:
        split = "test" if results.get("test") else "val"
        if checkpoint == "last":
            split = CHECKPOINTS[checkpoint]
            if not results.get(split):
                return Job(path, overrides, "failed", error="no test_last metrics (trained with test_last=false)")
        metrics = {k[len(split) + 1 :]: v for k, v in results.get(split, {}).items()}
        curves = files.read_json(path / "curves.json") if (path / "curves.json").is_file() else {}
        curves = {k[len("test/") :]: v for k, v in curves.items() if k.startswith("test/") and checkpoint == "best"}
        config = upgrade_config(results.get("config") or {}, version)
        sums = files.read_json(path / SEQUENCES_FILE) if (path / SEQUENCES_FILE).is_file() else {}
        validation = {k[len("val/") :]: v for k, v in results.get("val", {}).items()}
        job = Job(
            path,
            overrides,
            "done",
            metrics=metrics,
            split=split,
            curves=curves,
            config=config,
            sequences=sums,
            validation=validation,
        )
        if (version or 0) < 4 and (option := legacy_option(job.value)):  # an arm declared nothing then
            config["study"] = declared(option)
            job.legacy_arm = option
        return job
    if (path / SKIPPED_FILE).is_file():
        return Job(path, overrides, "skipped", error=(path / SKIPPED_FILE).read_text().strip())
    if (path / ERROR_FILE).is_file():
        return Job(path, overrides, "failed", error=(path / ERROR_FILE).read_text().strip())
    if (path / STOPPED_FILE).is_file():
        return Job(path, overrides, "stopped", error=(path / STOPPED_FILE).read_text().strip())
    logs = sorted(path.glob("*.log"))
    failed = logs and "Traceback" in logs[0].read_text(errors="replace")
    return Job(
        path,
        overrides,
        "failed" if failed else "unfinished",
        error=f"a bug: see {logs[0]}" if failed else "no metrics.json (still running, or killed)",
    )


def is_run(folder: Path) -> bool:
    """Whether ``folder`` is one run (a ``.hydra/`` or a ``metrics.json``), not a multirun's folder."""
    return (folder / ".hydra").is_dir() or (folder / "metrics.json").is_file()


def collect(dirs: list[Path], checkpoint: str = "best") -> list[Job]:
    """Every job under ``dirs``: a folder with a ``.hydra/`` (or a ``metrics.json``) is a run."""
    jobs = []
    for folder in dirs:
        if not folder.is_dir():
            raise DataError(f"run folder '{folder}': not found")
        runs = (
            [folder]
            if is_run(folder)
            else sorted((p for p in folder.iterdir() if (p / ".hydra").is_dir()), key=lambda p: (len(p.name), p.name))
        )
        if not runs:
            raise DataError(f"'{folder}': no runs (sub-folders with .hydra/ or metrics.json)")
        jobs += [read_job(p, checkpoint) for p in runs]
    return jobs


def varying(jobs: list[Job]) -> list[str]:
    """Keys (overridden, or the study keys and ``seed``) whose value differs between finished jobs."""
    done = [j for j in jobs if j.status == "done"] or jobs
    keys = list(dict.fromkeys([k for j in jobs for k in j.overrides] + [*STUDY_KEYS, "seed"]))
    return [k for k in keys if len({j.value(k) for j in done}) > 1]
