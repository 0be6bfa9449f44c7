"""One checkpoint on several datasets in one run, as a Table-4-style table.

    cmde-evaluate ckpt=PATH data=[synthetic,stereokp] [alignment=median|scale_shift|none]
        [+stereokp.root=/data/stereokp]        # a setting of one dataset only
        [uncertainty=[flip,mc_dropout,deep_ensemble] passes=10 members=[PATH,…]]

``ckpt`` is any metric model :func:`cmde.load` takes (a training checkpoint or its
safetensors export), read once. For each dataset the test split is run through the model (a Lightning test loop, so
``trainer.devices`` works as in training) with that dataset's depth range and the chosen
per-image alignment; the rows are written to ``results.md``, ``results.csv`` and
``results.json`` in the run directory, which also state the alignment and the depth range.

Beside the confidence head's P̂ (``ch/*``) and a variance head's σ (``gnll/*``), which the test
scores where the model has them, ``uncertainty`` runs the inference-time estimators of the
model's own error over each test split (:class:`~cmde.training.steps.UncertaintyEstimators`):
flip test-time augmentation, MC dropout (``passes``; the model needs ``model.head_dropout`` > 0)
and a deep ensemble of ``ckpt`` with the ``members`` checkpoints; each with its AUSE, AURG,
Spearman ρ against the true depth and its cost per frame. A checkpoint with depth intervals
(:mod:`cmde.training.depth_intervals`) gets their coverage on each test split's true depth
(``pi90/*``: α = 0.1). ``results.json``'s rows also hold every value the test logged (``all``: each
fitted α, region and confidence bin, each estimator's ranking per region).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, ClassVar

import lightning as L
from hydra import compose
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.utils import instantiate
from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig

from cmde import files
from cmde.api import load
from cmde.cli.train import TrainConfig
from cmde.config.runner import Paths, hydra_main
from cmde.config.schema import KwargsOf, Unchecked, check
from cmde.config.values import Range
from cmde.core.errors import ConfigError, DataError
from cmde.files import tables
from cmde.metrics.depth import Alignment
from cmde.metrics.registry import entry
from cmde.models import Predictor, uncertainty
from cmde.training.depth_intervals import INTERVAL_COLUMNS, IntervalTest
from cmde.training.sequences import stabilised_key
from cmde.training.steps import ESTIMATORS, Estimator, UncertaintyEstimators, VideoMetrics

COLUMNS = (
    "are",
    "delta1",
    "true/are",
    "true/delta1",
    "kp_mae",
    "kp_acc2mm",
    "ch/ause_abs_rel",
    "ch/aurg_abs_rel",
    "ch/ece",
    "ch/spearman",
    *(f"{name}/{key}" for name in ("gnll", "pc", *ESTIMATORS) for key in ("ause_abs_rel", "aurg_abs_rel", "spearman")),
    *(f"{name}/ms_per_frame" for name in ESTIMATORS),
    "ensemble/ause_abs_rel",
    "ensemble/ece",
    *(f"pi90/{key}" for key in INTERVAL_COLUMNS),
)
VIDEO_COLUMNS = tuple(
    key
    for raw in (
        "tae",
        "flicker",
        "scale_drift",
        "video/true/are_sequence",
        "video/true/are_unaligned",
        "ch/temporal_change",
    )
    for key in (raw, stabilised_key(raw))
) + ("video/stabilised/true/are", "stabilised/scale_vs_raw")
DEFAULT_DATASETS = ["synthetic"]  # as in conf/evaluate.yaml
PASSED_ON = ("paths.", "label_confidence.", "data.", "ensemble", "benchmark=")  # overrides that shape each dataset


@dataclass
class EvaluateConfig:
    """``conf/evaluate.yaml``'s own keys; ``+<dataset>.KEY=V`` nodes are the user's own
    (``open_keys``), and each dataset's training config is checked as ``train``'s."""

    open_keys: ClassVar[bool] = True
    task_name: str
    paths: Paths
    ckpt: str
    data: Annotated[Any, Unchecked("the selected datasets' merged node is not used; each is checked alone")]
    trainer: Annotated[dict, KwargsOf(L.Trainer)]  # Lightning Trainer arguments
    alignment: Alignment
    uncertainty: list[Estimator]
    passes: Annotated[int, Range(2)]
    members: list[str]


def _dataset_config(name: str, overrides: list[str]) -> DictConfig:
    """The training config with ``data=<name>``, so the dataset resolves exactly as in training;
    ``+<name>.KEY=V`` overrides become ``data.KEY=V`` for that dataset only."""
    own = [f"data.{o[len(name) + 2 :]}" for o in overrides if o.startswith(f"+{name}.")]
    return compose("train", overrides=[f"data={name}", *[o for o in overrides if o.startswith(PASSED_ON)], *own])


def metric_model(ckpt: str) -> Predictor:
    """The model at ``ckpt``, refused unless it is metric (mm)."""
    model = load(ckpt)  # missing, unreadable or foreign: one error naming the file
    if not model.metric:
        raise DataError(
            f"checkpoint '{ckpt}': a relative model (inverse depth up to scale and shift); cmde-evaluate "
            "needs a metric one (mm): a cmde training checkpoint or its export"
        )
    return model


def evaluate(
    ckpt: str,
    datasets: list[str],
    alignment: str,
    trainer_cfg: dict,
    overrides: list[str],
    estimators: UncertaintyEstimators | None = None,
) -> list[dict]:
    from cmde.training.depth_module import DepthModule

    model = metric_model(ckpt)  # read once
    net = model.net
    if estimators and "mc_dropout" in estimators.estimators and not uncertainty.has_dropout(net):
        raise ConfigError(
            f"uncertainty=[mc_dropout]: checkpoint '{ckpt}' has no dropout; train it with model.head_dropout > 0"
        )
    configs = {name: _dataset_config(name, overrides) for name in datasets}
    for cfg in configs.values():  # every dataset's config, before any is evaluated
        check(cfg, TrainConfig)
    rows = []
    for name, cfg in configs.items():
        lo, hi = (float(d) for d in cfg.data.depth_range)
        module = DepthModule(
            instantiate(cfg.loss),
            encoder=net.encoder_name,
            ch=model.confidence,
            output=net.output,
            max_depth=net.max_depth,
            depth_range=(lo, hi),
            alignment=alignment,
            version=net.version,
            position_rule=net.position_rule,
            panels=0,
        )
        module.net, module.intervals = net, model.intervals
        trainer = L.Trainer(
            logger=False,
            enable_checkpointing=False,
            enable_model_summary=False,
            enable_progress_bar=False,
            # the benchmark's test sequences in order, the estimators (rank 0)
            callbacks=[VideoMetrics(cfg.data.get("root")), IntervalTest(), *([estimators] if estimators else [])],
            **trainer_cfg,
        )
        metrics = trainer.test(module, datamodule=instantiate(cfg.data), verbose=False)[0]
        row = {"dataset": name, "alignment": alignment, "depth_range_mm": f"{lo:g}-{hi:g}"}
        row |= {c: float(metrics[f"test/{c}"]) for c in COLUMNS + VIDEO_COLUMNS if f"test/{c}" in metrics}
        row["all"] = {k[len("test/") :]: float(v) for k, v in metrics.items()}  # per region, bin, α: results.json
        rows.append(row)
    return rows


def write_table(rows: list[dict], out_dir: Path, ckpt: str) -> None:
    """``results.md`` (the registry's headings), ``results.csv`` and ``results.json`` (the keys)."""
    keys = [c for c in COLUMNS + VIDEO_COLUMNS if any(c in r for r in rows)]
    heads = ["dataset", "alignment", "depth range (mm)", *(entry(c).heading for c in keys)]
    cells = [
        [r["dataset"], r["alignment"], r["depth_range_mm"], *(entry(c).show(r.get(c)) for c in keys)] for r in rows
    ]
    intro = (
        f"Checkpoint: `{ckpt}`. ARE and δ1 after per-image {rows[0]['alignment']} alignment on label pixels "
        "inside the depth range; true depth: the evaluation reference depth; kp metrics of the metric output."
    )
    files.write_text(out_dir / "results.md", f"{intro}\n\n{tables.markdown(heads, cells)}\n")
    columns = ["dataset", "alignment", "depth_range_mm", *keys]
    files.write_text(out_dir / "results.csv", tables.csv_text(columns, [[r.get(c) for c in columns] for r in rows]))
    files.write_json(out_dir / "results.json", {"checkpoint": ckpt, "rows": rows})


@hydra_main("evaluate", EvaluateConfig)
def main(cfg: EvaluateConfig) -> None:
    task = list(HydraConfig.get().overrides.task)
    selected = [o for o in OverridesParser.create().parse_overrides(task) if o.key_or_group == "data"]
    value = selected[-1].value() if selected else DEFAULT_DATASETS  # data=[a,b] selects several configs
    datasets = [str(v) for v in value] if isinstance(value, list) else [str(value)]
    overrides = [o for o in task if not o.startswith("data=")]
    if "deep_ensemble" in cfg.uncertainty and not cfg.members:
        raise ConfigError("uncertainty=[deep_ensemble]: members is empty; expected the ensemble's other checkpoints")
    members = [metric_model(m).net for m in cfg.members] if "deep_ensemble" in cfg.uncertainty else []
    estimators = UncertaintyEstimators(cfg.uncertainty, cfg.passes, members)
    rows = evaluate(cfg.ckpt, datasets, cfg.alignment, cfg.trainer, overrides, estimators)
    if rank_zero_only.rank != 0:  # under DDP every rank runs this; rank 0 alone has the video columns and writes
        return
    out_dir = Path(cfg.paths.output_dir)
    write_table(rows, out_dir, cfg.ckpt)
    print((out_dir / "results.md").read_text())


if __name__ == "__main__":
    main()
