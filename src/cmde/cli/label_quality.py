"""How good are the ensemble's labels, and does P_c know? ``cmde-label-quality data=<name>``

For a dataset with ensemble sidecars and a reference depth (``eval_depth``, the synthetic true
depth; else the dataset's own depth files), every frame of ``split`` (one split, ``all``, or a
list such as ``[train,val]``) at its stored resolution: the label is the ensemble's
``Z = fx·B / mean disparity``, P_c the run's confidence rule (σ and the missing-answer rule,
``label_confidence.missing``). On the pixels where the reference is inside the depth range, per region
(every pixel; clean pixels; each artifact of the frame's mask, where the dataset has masks; and
``instrument_band``, the pixels within 4 px outside the instrument masks, where a stereo matcher
fattens the instruments with labels nearer than the tissue behind them):

* ``share``: the region's fraction of those pixels; ``coverage``: the fraction of them with a
  label inside the range;
* the label's error against the reference on covered pixels, pooled over pixels (labels are
  metric, so no alignment): abs_rel mean and median, the share above ``outlier`` (10 %) and the
  share more than ``outlier`` *nearer* than the reference, mean P_c, and mean P_c on the correctly
  labelled pixels (abs_rel < ``correct``, 5 %);
* where the variance comes from, on covered pixels: the share with fewer than K answers, and
  the two terms of the ``penalty`` rule's variance, ``f·v`` from the spread of the answers and
  ``(1 − f)·m_eff²`` from the members without one (f = n / K; :mod:`cmde.confidence.rule`),
  as means in px²;
* how well P_c ranks that error, per image and averaged as in training's metrics
  (:mod:`cmde.metrics`): AUSE and AURG of abs_rel, the share of the oracle's gain P_c reaches,
  AURG / (AURG + AUSE) (1 = oracle ranking, about 0 = random), and Spearman ρ(P_c, abs_rel)
  (negative is good).

Writes ``label_quality.md`` (printed too), ``label_quality.json`` and
``label_error_vs_confidence.png`` (mean abs_rel per P_c bin, per region) into ``out`` (default:
the run folder, ``logs/label_quality/runs/<time>``). The data config's preparer runs first, so
``data=synthetic`` renders its benchmark and writes its sidecars if they are missing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import torch
from hydra.utils import instantiate
from torch.utils.data import ConcatDataset, DataLoader, Dataset
from torchmetrics import MetricCollection
from tqdm import tqdm

from cmde import files
from cmde.confidence.rule import missing_term
from cmde.config.runner import Paths, hydra_main
from cmde.config.values import Count, Range
from cmde.core.errors import ConfigError, DataError
from cmde.data.base import DepthReader
from cmde.data.sample import REGION_BITS, REGIONS
from cmde.files import tables
from cmde.metrics import ConfidenceErrorSpearman, SparsificationErrors

ALL, CLEAN = "all", "clean"
BAND, BAND_PX = "instrument_band", 4.0  # the ring of pixels at most BAND_PX outside the instruments
BINS = 20  # P_c bins of the plot
Threshold = Annotated[float, Range(0, 10, lo_open=True, hi_open=True)]  # an abs_rel


@dataclass
class LabelQualityConfig:
    """``conf/label_quality.yaml``'s own keys (their values are the YAML's)."""

    task_name: str
    paths: Paths
    data: Any
    label_confidence: Any
    out: str
    split: str | list[str]
    outlier: Threshold
    correct: Threshold
    num_workers: Count
    ensemble: Any = None  # data=synthetic: the ensemble whose sidecars are judged; ensemble=null leaves it out


POOLED = ("abs_rel", "signed", "confidence", "answered", "variance_spread", "variance_missing")  # per covered pixel


class LabelFrames(Dataset):
    """(label, P_c, reference, regions or None, variance, answered fraction, missing-answer
    variance term) of each frame, numpy float32 / int16, at the stored size."""

    def __init__(self, reader: DepthReader):
        self.reader = reader

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> tuple[np.ndarray, ...]:
        reader, ref = self.reader, self.reader.frames[i]
        sample = reader.load(i)
        if not sample["ensemble"]:
            raise DataError(
                f"image '{ref.left}': no ensemble sidecar under '{reader.sidecar_root}' (the labels to "
                "judge); run `cmde-sidecars` for this dataset"
            )
        if "eval_depth" in sample:
            reference = sample["eval_depth"][0].numpy()
        elif ref.depth is not None:
            reference = reader.depth_map(ref, ref.depth, tuple(sample["depth"].shape[-2:]))
        else:
            raise DataError(
                f"image '{ref.left}': no reference depth (gt_depth or a depth file) to judge the "
                f"ensemble's label against"
            )
        regions = sample["regions"][0].numpy() if "regions" in sample else None
        answered = sample["answered"][0].numpy()
        missing = missing_term(answered, reader.confidence.missing_disagreement_eff(answered.shape[-1]))
        return (
            sample["depth"][0].numpy(),
            sample["confidence"][0].numpy(),
            reference.astype(np.float32),
            regions,
            sample["variance"][0].numpy(),
            answered,
            missing,
        )


class Region:
    """What one region accumulates: pooled pixel values and the per-image ranking metrics."""

    def __init__(self, lo: float, hi: float):
        self.reference_pixels = self.covered_pixels = 0
        self.pooled: dict[str, list[np.ndarray]] = {k: [] for k in POOLED}
        self.ranking = MetricCollection([SparsificationErrors(lo, hi, "none"), ConfidenceErrorSpearman(lo, hi, "none")])

    def update(self, label, confidence, reference, inside, covered, variance, answered, missing) -> None:
        self.reference_pixels += int(inside.sum())
        self.covered_pixels += int(covered.sum())
        if covered.any():
            y, p = reference[covered].astype(np.float64), label[covered].astype(np.float64)
            f = answered[covered]
            for key, values in zip(
                POOLED,
                (
                    (np.abs(y - p) / y).astype(np.float32),
                    ((p - y) / y).astype(np.float32),
                    confidence[covered],
                    f,
                    f * variance[covered],
                    missing[covered],
                ),
                strict=True,
            ):
                self.pooled[key].append(values)
            t = [torch.from_numpy(a)[None, None] for a in (label, reference, confidence, covered)]
            self.ranking.update(t[0], t[1], t[2], t[3])

    def summary(self, total_pixels: int, outlier: float, correct: float) -> dict[str, float]:
        err, signed, conf, answered, spread, missing = (
            np.concatenate(v) if v else np.zeros(0, np.float32) for v in self.pooled.values()
        )

        def mean(x: np.ndarray) -> float:
            return float(x.mean(dtype=np.float64)) if x.size else math.nan

        right = err < correct
        row = {
            "share": self.reference_pixels / max(total_pixels, 1),
            "coverage": self.covered_pixels / max(self.reference_pixels, 1),
            "abs_rel_mean": mean(err),
            "abs_rel_median": float(np.median(err)) if err.size else math.nan,
            "outlier_share": mean(err > outlier),
            "nearer_share": mean(signed < -outlier),
            "confidence_mean": mean(conf),
            "confidence_correct": mean(conf[right]),
            "partial_share": mean(answered < 1.0),
            "variance_spread": mean(spread),
            "variance_missing": mean(missing),
        }
        ranked = self.ranking.compute() if err.size else {}
        ause, aurg = (float(ranked[k]) if k in ranked else math.nan for k in ("ause_abs_rel", "aurg_abs_rel"))
        row |= {
            "ause_abs_rel": ause,
            "aurg_abs_rel": aurg,
            "oracle_gain_share": aurg / (aurg + ause) if aurg + ause > 0 else math.nan,
            "spearman": float(ranked["spearman"]) if "spearman" in ranked else math.nan,
        }
        curve = np.full(BINS, math.nan)
        if err.size:
            bins = np.minimum((conf * BINS).astype(int), BINS - 1)
            counts = np.bincount(bins, minlength=BINS)
            sums = np.bincount(bins, weights=err, minlength=BINS)
            curve = np.where(counts > 0, sums / np.maximum(counts, 1), math.nan)
        row["abs_rel_by_confidence_bin"] = [None if math.isnan(v) else float(v) for v in curve]
        return row


def instrument_band(instrument: np.ndarray, width: float = BAND_PX) -> np.ndarray:
    """The pixels outside ``instrument`` (H×W bool) at most ``width`` px from it (Euclidean).

    >>> m = np.zeros((1, 9), bool); m[0, 4] = True
    >>> instrument_band(m, 2.0).astype(int).tolist()
    [[0, 0, 1, 1, 0, 1, 1, 0, 0]]
    """
    if not instrument.any():
        return np.zeros_like(instrument)
    distance = cv2.distanceTransform((~instrument).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return ~instrument & (distance <= width)


def _as_is(frame: tuple) -> tuple:
    return frame


def label_quality(
    readers: DepthReader | list[DepthReader], outlier: float = 0.1, workers: int = 0, correct: float = 0.05
) -> dict[str, dict[str, float]]:
    """Per region (``all``, ``clean``, then each artifact that occurs), the statistics of the
    module docstring for every frame of ``readers`` (one reader, or several: e.g. two splits)."""
    readers = readers if isinstance(readers, list) else [readers]
    lo, hi = readers[0].min_depth, readers[0].max_depth
    regions = {ALL: Region(lo, hi)}
    masked = False
    frames = ConcatDataset([LabelFrames(r) for r in readers])
    loader = DataLoader(frames, batch_size=None, num_workers=workers, collate_fn=_as_is)
    for label, confidence, reference, mask, *ensemble in tqdm(
        loader, total=len(frames), desc="label quality", leave=False
    ):
        inside = (reference > lo) & (reference < hi)
        covered = inside & (label > lo) & (label < hi)
        regions[ALL].update(label, confidence, reference, inside, covered, *ensemble)
        if mask is None:
            continue
        masked = True
        known = mask >= 0
        for i, name in enumerate((*REGIONS, CLEAN)):
            where = known & ((mask == 0) if name == CLEAN else (mask & (1 << i)) > 0)
            if where.any() or name in regions:
                regions.setdefault(name, Region(lo, hi)).update(
                    label, confidence, reference, inside & where, covered & where, *ensemble
                )
        band = known & instrument_band(known & ((mask & REGION_BITS["instrument"]) > 0))
        if band.any() or BAND in regions:
            regions.setdefault(BAND, Region(lo, hi)).update(
                label, confidence, reference, inside & band, covered & band, *ensemble
            )
    total = regions[ALL].reference_pixels
    if total == 0:
        splits = "+".join(r.split for r in readers)
        raise DataError(f"{readers[0].dataset} ({splits}): no reference pixel inside ({lo:g}, {hi:g}) mm")
    order = [ALL, CLEAN] if masked else [ALL]
    order += [n for n in (*REGIONS, BAND) if n in regions]
    return {name: regions.setdefault(name, Region(lo, hi)).summary(total, outlier, correct) for name in order}


COLUMNS = [
    ("share", "pixels %", 100),
    ("coverage", "coverage %", 100),
    ("abs_rel_mean", "abs_rel mean", 1),
    ("abs_rel_median", "abs_rel median", 1),
    ("outlier_share", "> {outlier:g} %", 100),
    ("nearer_share", "> {outlier:g} % nearer", 100),
    ("confidence_mean", "mean P_c", 1),
    ("confidence_correct", "P_c, abs_rel < {correct:g} %", 1),
    ("partial_share", "< K answers %", 100),
    ("variance_spread", "var spread px²", 1),
    ("variance_missing", "var missing px²", 1),
    ("ause_abs_rel", "AUSE", 1),
    ("aurg_abs_rel", "AURG", 1),
    ("oracle_gain_share", "oracle gain %", 100),
    ("spearman", "Spearman ρ", 1),
]


def markdown(rows: dict[str, dict], title: str, outlier: float, correct: float) -> str:
    heads = ["region", *(h.format(outlier=100 * outlier, correct=100 * correct) for _, h, _ in COLUMNS)]
    cells = [
        [
            name,
            *(
                "–" if math.isnan(row[k]) else (f"{row[k] * f:.1f}" if f == 100 else f"{row[k]:.4f}")
                for k, _, f in COLUMNS
            ),
        ]
        for name, row in rows.items()
    ]
    return tables.markdown(heads, cells, title=title)


def plot(rows: dict[str, dict], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    centres = (np.arange(BINS) + 0.5) / BINS
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, row in rows.items():
        values = np.array([np.nan if v is None else v for v in row["abs_rel_by_confidence_bin"]], float)
        ax.plot(centres, values, marker=".", lw=2.5 if name == ALL else 1.2, label=name)
    ax.set(xlabel="P_c", ylabel="mean abs_rel of the label", yscale="log", title=title)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    files.atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=120))
    plt.close(fig)


@hydra_main("label_quality", LabelQualityConfig)
def main(cfg: LabelQualityConfig) -> None:
    data = cfg.data
    if "root" not in data:
        raise ConfigError(f"data={data.get('name')}: judge one dataset's labels at a time (data=<name>)")
    datamodule = instantiate(
        data, root=data.root, sidecar_root=data.get("sidecar_root"), confidence=cfg.label_confidence
    )
    splits = getattr(datamodule, "splits", {})
    chosen = [cfg.split] if isinstance(cfg.split, str) else list(cfg.split)
    for split in chosen:
        if (
            not isinstance(split, str)
            or (split != "all" and split not in splits)
            or (split == "all" and len(chosen) > 1)
        ):
            given = cfg.split if isinstance(cfg.split, str) else chosen
            raise ConfigError(f"split={given!r}: expected all, one of {sorted(splits)} or a list of them")
    datamodule.prepare_data()
    readers = [datamodule.make_reader(splits.get(split, "all"), label="ensemble") for split in chosen]
    rows = label_quality(readers, cfg.outlier, cfg.num_workers, cfg.correct)
    name, frames, rule = "+".join(chosen), sum(len(r) for r in readers), cfg.label_confidence
    title = (
        f"{readers[0].dataset} ({name}, {frames} frames): ensemble labels against the reference, "
        f"σ = {rule.sigma:g} at W_ref {rule.w_ref:g}, missing answers: {rule.missing}"
    )
    out = Path(cfg.out)
    text = markdown(rows, title, cfg.outlier, cfg.correct)
    files.write_text(out / "label_quality.md", text + "\n")
    files.write_json(
        out / "label_quality.json",
        {
            "dataset": readers[0].dataset,
            "split": name,
            "frames": frames,
            "root": str(readers[0].root),
            "sidecar_root": str(readers[0].sidecar_root),
            "sigma": rule.sigma,
            "w_ref": rule.w_ref,
            "missing": rule.missing,
            "missing_disagreement": rule.missing_disagreement,
            "outlier": cfg.outlier,
            "correct": cfg.correct,
            "regions": rows,
        },
    )
    plot(rows, f"{readers[0].dataset} ({name}, missing answers: {rule.missing})", out / "label_error_vs_confidence.png")
    print(text)
    print(f"written to {out}")


if __name__ == "__main__":
    main()
