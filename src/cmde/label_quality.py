"""How good are the ensemble's labels, and does P_c know? ``python -m cmde.label_quality data=<name>``

For a dataset with ensemble sidecars and a reference depth (``eval_depth``, the synthetic true
depth; else the dataset's own depth files), every frame of ``split`` at its stored resolution:
the label is the ensemble's ``Z = fx·B / mean disparity``, P_c the run's confidence rule. On the
pixels where the reference is inside the depth range, per region (every pixel; clean pixels;
each artifact of the frame's mask, where the dataset has masks):

* ``share``: the region's fraction of those pixels; ``coverage``: the fraction of them with a
  label inside the range;
* the label's error against the reference on covered pixels, pooled over pixels (labels are
  metric, so no alignment): abs_rel mean and median, the share above ``outlier`` (10 %), mean P_c;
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
from pathlib import Path

import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from torch.utils.data import DataLoader, Dataset
from torchmetrics import MetricCollection
from tqdm import tqdm

from cmde import files
from cmde.config import hydra_main
from cmde.data.base import DepthReader
from cmde.data.sample import REGIONS
from cmde.errors import ConfigError, DataError
from cmde.metrics import ConfidenceErrorSpearman, SparsificationErrors

ALL, CLEAN = "all", "clean"
BINS = 20  # P_c bins of the plot


class LabelFrames(Dataset):
    """(label, P_c, reference, regions or None) of each frame, numpy float32 / int16, at the stored size."""

    def __init__(self, reader: DepthReader):
        self.reader = reader

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> tuple[np.ndarray, ...]:
        reader, ref = self.reader, self.reader.frames[i]
        sample = reader.load(i)
        if not sample["ensemble"]:
            raise DataError(f"image '{ref.left}': no ensemble sidecar under '{reader.sidecar_root}' (the labels to "
                            "judge); run `python -m cmde.confidence` for this dataset")
        if "eval_depth" in sample:
            reference = sample["eval_depth"][0].numpy()
        elif ref.depth is not None:
            reference = reader.depth_map(ref, ref.depth, tuple(sample["depth"].shape[-2:]))
        else:
            raise DataError(f"image '{ref.left}': no reference depth (gt_depth or a depth file) to judge the "
                            f"ensemble's label against")
        regions = sample["regions"][0].numpy() if "regions" in sample else None
        return sample["depth"][0].numpy(), sample["confidence"][0].numpy(), reference.astype(np.float32), regions


class Region:
    """What one region accumulates: pooled pixel values and the per-image ranking metrics."""

    def __init__(self, lo: float, hi: float):
        self.reference_pixels = self.covered_pixels = 0
        self.abs_rel: list[np.ndarray] = []
        self.confidence: list[np.ndarray] = []
        self.ranking = MetricCollection([SparsificationErrors(lo, hi, "none"), ConfidenceErrorSpearman(lo, hi, "none")])

    def update(self, label, confidence, reference, inside, covered) -> None:
        self.reference_pixels += int(inside.sum())
        self.covered_pixels += int(covered.sum())
        if covered.any():
            y, p = reference[covered].astype(np.float64), label[covered].astype(np.float64)
            self.abs_rel.append((np.abs(y - p) / y).astype(np.float32))
            self.confidence.append(confidence[covered])
            t = [torch.from_numpy(a)[None, None] for a in (label, reference, confidence, covered)]
            self.ranking.update(t[0], t[1], t[2], t[3])

    def summary(self, total_pixels: int, outlier: float) -> dict[str, float]:
        err = np.concatenate(self.abs_rel) if self.abs_rel else np.zeros(0, np.float32)
        conf = np.concatenate(self.confidence) if self.confidence else np.zeros(0, np.float32)
        row = {"share": self.reference_pixels / max(total_pixels, 1),
               "coverage": self.covered_pixels / max(self.reference_pixels, 1),
               "abs_rel_mean": float(err.mean()) if err.size else math.nan,
               "abs_rel_median": float(np.median(err)) if err.size else math.nan,
               "outlier_share": float((err > outlier).mean()) if err.size else math.nan,
               "confidence_mean": float(conf.mean()) if conf.size else math.nan}
        ranked = self.ranking.compute() if self.abs_rel else {}
        ause, aurg = (float(ranked[k]) if k in ranked else math.nan for k in ("ause_abs_rel", "aurg_abs_rel"))
        row |= {"ause_abs_rel": ause, "aurg_abs_rel": aurg,
                "oracle_gain_share": aurg / (aurg + ause) if aurg + ause > 0 else math.nan,
                "spearman": float(ranked["spearman"]) if "spearman" in ranked else math.nan}
        curve = np.full(BINS, math.nan)
        if err.size:
            bins = np.minimum((conf * BINS).astype(int), BINS - 1)
            counts = np.bincount(bins, minlength=BINS)
            sums = np.bincount(bins, weights=err, minlength=BINS)
            curve = np.where(counts > 0, sums / np.maximum(counts, 1), math.nan)
        row["abs_rel_by_confidence_bin"] = [None if math.isnan(v) else float(v) for v in curve]
        return row


def _as_is(frame: tuple) -> tuple:
    return frame


def label_quality(reader: DepthReader, outlier: float = 0.1, workers: int = 0) -> dict[str, dict[str, float]]:
    """Per region (``all``, ``clean``, then each artifact that occurs), the statistics of the
    module docstring for every frame of ``reader``."""
    lo, hi = reader.min_depth, reader.max_depth
    regions = {ALL: Region(lo, hi)}
    masked = False
    loader = DataLoader(LabelFrames(reader), batch_size=None, num_workers=workers, collate_fn=_as_is)
    for label, confidence, reference, mask in tqdm(loader, total=len(reader), desc="label quality", leave=False):
        inside = (reference > lo) & (reference < hi)
        covered = inside & (label > lo) & (label < hi)
        regions[ALL].update(label, confidence, reference, inside, covered)
        if mask is None:
            continue
        masked = True
        known = mask >= 0
        for i, name in enumerate((*REGIONS, CLEAN)):
            where = known & ((mask == 0) if name == CLEAN else (mask & (1 << i)) > 0)
            if where.any() or name in regions:
                regions.setdefault(name, Region(lo, hi)).update(label, confidence, reference, inside & where,
                                                                 covered & where)
    total = regions[ALL].reference_pixels
    if total == 0:
        raise DataError(f"{reader.dataset} ({reader.split}): no reference pixel inside ({lo:g}, {hi:g}) mm")
    order = [ALL, CLEAN] if masked else [ALL]
    order += [n for n in REGIONS if n in regions]
    return {name: regions.setdefault(name, Region(lo, hi)).summary(total, outlier) for name in order}


COLUMNS = [("share", "pixels %", 100), ("coverage", "coverage %", 100), ("abs_rel_mean", "abs_rel mean", 1),
           ("abs_rel_median", "abs_rel median", 1), ("outlier_share", "> {outlier:g} %", 100),
           ("confidence_mean", "mean P_c", 1), ("ause_abs_rel", "AUSE", 1), ("aurg_abs_rel", "AURG", 1),
           ("oracle_gain_share", "oracle gain %", 100), ("spearman", "Spearman ρ", 1)]


def markdown(rows: dict[str, dict], title: str, outlier: float) -> str:
    heads = [h.format(outlier=100 * outlier) for _, h, _ in COLUMNS]
    lines = [f"### {title}", "", "| region | " + " | ".join(heads) + " |", "|---|" + "---|" * len(heads)]
    for name, row in rows.items():
        cells = ["–" if math.isnan(row[k]) else (f"{row[k] * f:.1f}" if f == 100 else f"{row[k]:.4f}")
                 for k, _, f in COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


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


@hydra_main("label_quality")
def main(cfg: DictConfig) -> None:
    data = cfg.data
    if "root" not in data:
        raise ConfigError(f"data={data.get('name')}: judge one dataset's labels at a time (data=<name>)")
    if not 0 < cfg.outlier < 10:
        raise ConfigError(f"outlier={cfg.outlier}: expected an abs_rel threshold in (0, 10), e.g. 0.1")
    datamodule = instantiate(data, root=data.root, sidecar_root=data.get("sidecar_root"), confidence=cfg.confidence)
    splits = getattr(datamodule, "splits", {})
    if cfg.split != "all" and cfg.split not in splits:
        raise ConfigError(f"split={cfg.split!r}: expected all or one of {sorted(splits)}")
    datamodule.prepare_data()
    reader = datamodule.make_reader(splits.get(cfg.split, "all"), label="ensemble")
    rows = label_quality(reader, cfg.outlier, cfg.num_workers)
    title = (f"{reader.dataset} ({cfg.split}, {len(reader)} frames): ensemble labels against the reference, "
             f"σ = {cfg.confidence.sigma:g} at W_ref {cfg.confidence.w_ref:g}")
    out = Path(cfg.out)
    text = markdown(rows, title, cfg.outlier)
    files.write_text(out / "label_quality.md", text + "\n")
    files.write_json(out / "label_quality.json", {"dataset": reader.dataset, "split": cfg.split, "frames": len(reader),
                                                  "root": str(reader.root), "sidecar_root": str(reader.sidecar_root),
                                                  "sigma": cfg.confidence.sigma, "w_ref": cfg.confidence.w_ref,
                                                  "outlier": cfg.outlier, "regions": rows})
    plot(rows, f"{reader.dataset} ({cfg.split})", out / "label_error_vs_confidence.png")
    print(text)
    print(f"written to {out}")


if __name__ == "__main__":
    main()
