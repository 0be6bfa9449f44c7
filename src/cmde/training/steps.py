"""What a test measures beyond the test split's own metrics, as Lightning callbacks that
``cmde-train`` and ``cmde-evaluate`` put in their trainers: at the end of a test, on rank 0, each
logs its values as ``<stage>/<key>`` (the keys of :mod:`cmde.metrics.registry`), so they come back
from ``trainer.test`` with the rest.

* :class:`VideoMetrics` — the model over the synthetic benchmark's test sequences in order, raw and
  stabilised (:func:`cmde.training.sequences.video_metrics`): TAE, flicker, scale drift, …; only the
  test of the best weights (``test``), only where the motion is known;
* :class:`TrainingMemorisation` — the share of the training frames' wrong labels the tested
  weights learnt and the slope of their error on the labels' (:class:`~cmde.metrics.Memorisation`),
  where the training frames have a true depth (the synthetic benchmark); the slope's sums per
  training sequence go into the module's ``sequence_sums`` (``<stage>/memorisation``);
* :class:`UncertaintyEstimators` — the inference-time estimators of the tested model's own error
  (:mod:`cmde.models.uncertainty`: flip, MC dropout, a deep ensemble with other checkpoints) over
  the test split, scored against its true depth as the confidence head is
  (``<stage>/<estimator>/aurg_abs_rel``, AUSE, Spearman ρ; and inside each region,
  ``<stage>/<estimator>/<area>/…``, :class:`~cmde.training.stage_metrics.AreaRanking`) with their cost per frame
  (``<stage>/<estimator>/ms_per_frame``, after one untimed pass); only the test of the best
  weights (``test``). Like :class:`VideoMetrics` it runs on rank 0 while the other ranks wait:
  under DDP a long run (many MC passes, a large split) wants ``trainer.devices=1``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Literal, get_args

import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from torch.utils.data import DataLoader

from cmde.data.sample import REGIONS, collate
from cmde.metrics import Memorisation, align_batch
from cmde.metrics.memorisation import image_slope_sums
from cmde.metrics.per_sequence import PerSequence, sequence_keys
from cmde.models import DepthAnything, Predictor, uncertainty
from cmde.training.sequences import has_motion, video_metrics
from cmde.training.stage_metrics import AreaRanking, confidence_ranking, head_reference

log = logging.getLogger(__name__)


def _log(module: LightningModule, stage: str, values: dict[str, float]) -> None:
    """Log ``values`` from rank 0 alone, in float64 (so they come back as computed)."""
    module.log_dict(
        {f"{stage}/{k}": torch.tensor(float(v), dtype=torch.float64) for k, v in values.items()},
        rank_zero_only=True,
        add_dataloader_idx=False,
    )


class VideoMetrics(Callback):
    """The video metrics of the best weights' test (module docstring).

    Args:
        root: The dataset's folder: a synthetic benchmark (``benchmark.json``) has known motion;
            any other, or None, gets nothing.
        split: Whose sequences are run.
    """

    def __init__(self, root: str | None, split: str = "test"):
        self.root, self.split = root, split

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if pl_module.test_stage != "test" or not self.root or not has_motion(self.root) or not trainer.is_global_zero:
            return
        start, net = time.perf_counter(), pl_module.net
        model = Predictor.of(net, trainer.ckpt_path or "the weights under test", None, pl_module.device)
        _log(pl_module, pl_module.test_stage, video_metrics(model, self.root, self.split))
        log.info("video metrics of the %s sequences of %s (%.1f s)", self.split, self.root, time.perf_counter() - start)


class TrainingMemorisation(Callback):
    """The memorisation rate of the tested weights on the training frames (module docstring),
    against their evaluation labels: ``<stage>/memorisation`` and, per region,
    ``<stage>/<region>/memorisation``; nothing where the frames have no true depth or the
    datamodule has no single training reader (``data=mix``)."""

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        datamodule, start = trainer.datamodule, time.perf_counter()
        if not trainer.is_global_zero or not hasattr(datamodule, "evaluation_reader"):
            return
        reader = datamodule.evaluation_reader(datamodule.splits["train"])
        reader.check_sidecars()
        loader = DataLoader(reader, datamodule.batch_size, num_workers=datamodule.num_workers, collate_fn=collate)
        device = pl_module.device
        # rank 0 alone: its compute() must not sync (the other ranks are in the module's own gathers)
        metric = Memorisation(
            REGIONS, *pl_module.hparams.depth_range, pl_module.hparams.alignment, sync_on_compute=False
        ).to(device)
        by_sequence = PerSequence(("products", "squares"), sync_on_compute=False).to(device)
        with torch.inference_mode(), trainer.precision_plugin.forward_context():  # the test's precision
            for batch in loader:
                if "eval_depth" not in batch:
                    return
                out = pl_module(batch["image"].to(device))
                regions = batch["regions"].to(device) if "regions" in batch else None
                pred, label, truth = out["depth"].float(), batch["depth"].to(device), batch["eval_depth"].to(device)
                metric.update(pred, label, truth, regions)
                products, squares = image_slope_sums(pred, label, truth, *metric.range, metric.alignment)
                meta = batch["meta"]
                keys = sequence_keys(meta)
                by_sequence.update(keys, products=products, squares=squares)
        _log(pl_module, pl_module.test_stage, {k: float(v) for k, v in metric.compute().items()})
        pl_module.sequence_sums[f"{pl_module.test_stage}/memorisation"] = by_sequence.compute()
        seconds = time.perf_counter() - start
        log.info("memorisation of %s: %d training frames (%.1f s)", pl_module.test_stage, len(reader), seconds)


Estimator = Literal["flip", "mc_dropout", "deep_ensemble"]  # what UncertaintyEstimators can run
ESTIMATORS: tuple[str, ...] = get_args(Estimator)


class UncertaintyEstimators(Callback):
    """The tested model's inference-time uncertainty estimators (module docstring).

    Args:
        estimators: Which of :data:`ESTIMATORS` to run.
        passes: MC dropout's passes.
        members: The deep ensemble's other nets (the tested one is its first member).
    """

    def __init__(self, estimators: Sequence[Estimator], passes: int = 10, members: Sequence[DepthAnything] = ()):
        self.estimators, self.passes, self.members = tuple(estimators), passes, list(members)

    def _run(self, name: str, net: DepthAnything, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if name == "flip":
            return uncertainty.flip(net, image)
        if name == "mc_dropout":
            return uncertainty.mc_dropout(net, image, self.passes)
        return uncertainty.deep_ensemble([net, *self.members], image)

    @staticmethod
    def _batches(trainer: Trainer):
        """The test split's batches, over every dataloader (``data=mix`` has one per dataset)."""
        loaders = trainer.datamodule.test_dataloader()
        for loader in loaders if isinstance(loaders, list) else [loaders]:
            yield from loader

    def on_test_epoch_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if pl_module.test_stage != "test" or not self.estimators or not trainer.is_global_zero:
            return
        stage, device, (lo, hi) = pl_module.test_stage, pl_module.device, pl_module.hparams.depth_range
        alignment = pl_module.hparams.alignment
        ranking = {name: confidence_ranking(lo, hi, "none", f"{stage}/{name}/").to(device) for name in self.estimators}
        areas = {name: AreaRanking(lo, hi, "none", f"{stage}/{name}/").to(device) for name in self.estimators}
        collections = [*ranking.values(), *(c for a in areas.values() for c in a.values())]
        for metric in (m for c in collections for m in c.values()):
            metric.sync_on_compute = False  # rank 0 alone (the other ranks are in the module's gathers)
        self.members = [m.to(device).eval() for m in self.members]
        seconds, frames = dict.fromkeys(self.estimators, 0.0), 0
        with torch.inference_mode(), trainer.precision_plugin.forward_context():
            for i, batch in enumerate(self._batches(trainer)):
                image = batch["image"].to(device)
                reference = head_reference({k: v.to(device) for k, v in batch.items() if k in ("depth", "eval_depth")})
                if i == 0:  # one untimed pass of each: the first call's set-up is no cost per frame
                    for name in self.estimators:
                        self._run(name, pl_module.net, image)
                frames += len(image)
                for name in self.estimators:
                    start = time.perf_counter()
                    depth, spread = self._run(name, pl_module.net, image)
                    if device.type == "cuda":
                        torch.cuda.synchronize(device)
                    seconds[name] += time.perf_counter() - start
                    aligned = align_batch(depth, reference, lo, hi, alignment)
                    ranking[name].update(aligned, reference, -spread.float())
                    if "regions" in batch:
                        areas[name].update(aligned, reference, -spread.float(), batch["regions"].to(device))
        values = {}
        for metrics in (c for c in collections if any(m.update_called for m in c.values())):
            values |= {k[len(stage) + 1 :]: float(v) for k, v in metrics.compute().items() if v.ndim == 0}
        for name in self.estimators:
            values[f"{name}/ms_per_frame"] = 1000.0 * seconds[name] / max(frames, 1)
        _log(pl_module, stage, values)
        log.info("uncertainty estimators %s on %d test frames", ", ".join(self.estimators), frames)
