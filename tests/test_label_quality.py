"""``cmde-label-quality``: per-region label statistics and the decomposition of the
variance on a tiny generated benchmark with real SGBM sidecars, each number recomputed here with
numpy from the files, under each missing-answer rule."""

from __future__ import annotations

import json
from pathlib import Path

import commands
import numpy as np
import pytest
from hydra.utils import instantiate
from omegaconf import OmegaConf

import cmde.synth
from cmde import files
from cmde.cli.label_quality import label_quality
from cmde.confidence.rule import ConfidenceRule
from cmde.config.runner import CONFIG_DIR
from cmde.core.errors import DataError
from cmde.core.geometry import disparity_to_depth
from cmde.data.sample import REGION_BITS
from cmde.data.stereokp import StereoKP
from cmde.training.derived_data import ensure_sidecars

LO, HI = 1.0, 200.0
M_EFF = 8.0 * 96 / 640  # missing_disagreement 8 px at W_ref 640, on 96 px wide frames


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("lq") / "bench"
    config = cmde.synth.SynthConfig(
        sequences=2, frames=3, width=96, height=80, seed=4, artifacts={"smoke": 0.7, "specular": 0.7}
    )
    cmde.synth.generate(root, config)
    sidecars = root.parent / "sidecars"
    reader = StereoKP(root, split="all", sidecar_root=sidecars, label="ensemble", max_depth=HI)
    ensure_sidecars(reader, instantiate(OmegaConf.load(CONFIG_DIR / "ensemble" / "sgbm.yaml")))
    return root, sidecars


def _pixels(root: Path, sidecars: Path, rule: str):
    """Per frame, straight from the files: label, P_c, true depth, mask, answered fraction, variance."""
    manifest = files.read_manifest(sidecars)
    for seq in sorted(p for p in root.iterdir() if p.name.startswith("seq_")):
        cam = files.read_camera(seq / "calibration.yaml")
        for left in sorted((seq / "left").iterdir()):
            side = files.read_sidecar(sidecars / seq.name / "left" / f"{left.stem}.png", manifest["disparity_scale"])
            label = disparity_to_depth(side["disparity_mean"], cam["fx"], cam["baseline_mm"])
            v = np.minimum(side["disparity_var"], files.VAR_MAX).astype(np.float64)
            f = side["answered"] / manifest["K"]
            two_s2 = 2 * (0.7 * 96 / 640) ** 2
            p_c = {
                "penalty": np.exp(-(f * v + (1 - f) * M_EFF**2) / two_s2),
                "answers": np.exp(-v / two_s2),
                "fraction": f * np.exp(-v / two_s2),
            }[rule].astype(np.float32)  # cmde's precision: same ties
            yield (
                label,
                p_c,
                files.read_depth(seq / "gt_depth" / f"{left.stem}.tiff"),
                files.read_mask(seq / "masks" / "left" / f"{left.stem}.png"),
                f,
                v,
            )


def _ause_abs_rel(err: np.ndarray, conf: np.ndarray) -> tuple[float, float]:
    """(AUSE, AURG) of one image: remove ⌊2i·n/100⌋ least confident (or largest-error) pixels."""
    n = err.size
    kept = n - (np.arange(50) * 2 * n) // 100

    def curve(order):
        means = np.cumsum(err[order])[kept - 1] / kept
        return np.append(means, 0.0)

    by_conf, oracle = curve(np.argsort(-conf, kind="stable")), curve(np.argsort(err, kind="stable"))
    area = np.trapezoid(by_conf, dx=0.02)
    return area - np.trapezoid(oracle, dx=0.02), err.mean() - area


def _ranks(x: np.ndarray) -> np.ndarray:
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return (ends - (counts - 1) / 2)[inverse]


def _band(mask: np.ndarray) -> np.ndarray:
    """Pixels outside the instruments within 4 px of one, by brute force over the instrument pixels."""
    instrument = (mask >= 0) & (mask & REGION_BITS["instrument"] > 0)
    rows, cols = np.nonzero(instrument)
    yy, xx = np.mgrid[: mask.shape[0], : mask.shape[1]]
    if not len(rows):
        return np.zeros_like(instrument)
    nearest = np.min((yy[..., None] - rows) ** 2 + (xx[..., None] - cols) ** 2, axis=-1)
    return (mask >= 0) & ~instrument & (nearest <= 16)


@pytest.mark.parametrize("rule", ["penalty", "answers", "fraction"])
def test_every_number_matches_numpy(bench, rule):
    root, sidecars = bench
    reader = StereoKP(
        root,
        split="all",
        sidecar_root=sidecars,
        label="ensemble",
        min_depth=LO,
        max_depth=HI,
        confidence=ConfidenceRule(0.7, 640.0, rule, 8.0),
    )
    rows = label_quality(reader)
    assert list(rows)[:2] == ["all", "clean"] and {"smoke", "specular"} <= set(rows)
    assert "motion_blur" not in rows  # never rendered: absent, not zero
    frames = list(_pixels(root, sidecars, rule))
    total = sum(((y > LO) & (y < HI)).sum() for _, _, y, _, _, _ in frames)
    for name, select in [
        ("all", lambda m: np.ones_like(m, bool)),
        ("clean", lambda m: m == 0),
        ("smoke", lambda m: m & REGION_BITS["smoke"] > 0),
        ("instrument", lambda m: m & REGION_BITS["instrument"] > 0),
        ("instrument_band", _band),
    ]:
        errs, confs, fs, spread, inside_n, covered_n, ause, aurg, rho, nearer = [], [], [], [], 0, 0, [], [], [], []
        for label, p_c, y, mask, f, v in frames:
            inside = (y > LO) & (y < HI) & select(mask)
            covered = inside & (label > LO) & (label < HI)
            inside_n, covered_n = inside_n + inside.sum(), covered_n + covered.sum()
            if not covered.any():
                continue
            e = np.abs(y[covered].astype(np.float64) - label[covered]) / y[covered]
            errs.append(e)
            nearer.append(label[covered] < 0.9 * y[covered].astype(np.float64))
            confs.append(p_c[covered])
            fs.append(f[covered])
            spread.append(f[covered] * v[covered])
            a, g = _ause_abs_rel(e, p_c[covered].astype(np.float64))
            ause.append(a)
            aurg.append(g)
            rc, re = _ranks(p_c[covered].astype(np.float32)), _ranks(e.astype(np.float64))
            rc, re = rc - rc.mean(), re - re.mean()
            rho.append((rc * re).sum() / np.sqrt((rc**2).sum() * (re**2).sum()))
        err, conf, f = np.concatenate(errs), np.concatenate(confs), np.concatenate(fs)
        row = rows[name]
        expected = {
            "share": inside_n / total,
            "coverage": covered_n / inside_n,
            "abs_rel_mean": err.mean(),
            "abs_rel_median": np.median(err),
            "outlier_share": (err > 0.1).mean(),
            "nearer_share": np.concatenate(nearer).mean(),
            "confidence_mean": conf.mean(),
            "confidence_correct": conf[err < 0.05].mean(),
            "partial_share": (f < 1).mean(),
            "variance_spread": np.concatenate(spread).mean(),
            "variance_missing": ((1 - f) * M_EFF**2).mean(),
            "ause_abs_rel": np.mean(ause),
            "aurg_abs_rel": np.mean(aurg),
            "spearman": np.mean(rho),
        }
        assert 0 < expected["partial_share"] < 1, name  # the decomposition has both kinds of pixels
        expected["oracle_gain_share"] = expected["aurg_abs_rel"] / (expected["aurg_abs_rel"] + expected["ause_abs_rel"])
        for key, value in expected.items():
            assert row[key] == pytest.approx(value, rel=2e-4, abs=1e-6), (name, key)
    assert rows["smoke"]["abs_rel_mean"] > rows["clean"]["abs_rel_mean"]  # the benchmark's premise
    assert list(rows)[-1] == "instrument_band" and rows["instrument_band"]["nearer_share"] > 0


def test_the_command_writes_table_json_and_plot(tmp_path):
    proc = commands.run(
        [
            "-m",
            "cmde.cli.label_quality",
            "data=synthetic_smoke",
            f"paths.log_dir={tmp_path}",
            f"out={tmp_path / 'lq'}",
            "split=[train,val]",
            "num_workers=0",
            *commands.shared_cache(),
        ],
        cwd=tmp_path,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    record = json.loads((tmp_path / "lq" / "label_quality.json").read_text())
    assert record["split"] == "train+val" and record["frames"] == 8 and record["sigma"] == 0.7
    assert record["missing"] == "fraction"
    assert list(record["regions"])[:2] == ["all", "clean"]
    text = (tmp_path / "lq" / "label_quality.md").read_text()
    assert text.splitlines()[2].startswith("| region | pixels % | coverage % | abs_rel mean |")
    assert "| all | 100.0 |" in text and text.strip() in proc.stdout
    assert (tmp_path / "lq" / "label_error_vs_confidence.png").stat().st_size > 1000


@pytest.mark.parametrize(
    "override, message",
    [
        ("split=holdout", "split='holdout': expected all, one of ['test', 'train', 'val'] or a list of them"),
        pytest.param("split=[train,all]", "split=['train', 'all']: expected all, one of", marks=pytest.mark.slow),
        pytest.param("correct=0", "correct=0: expected a number in (0, 10)", marks=pytest.mark.slow),  # the schema's
        pytest.param(
            "outlier=0", "outlier=0: expected a number in (0, 10)", marks=pytest.mark.slow
        ),  # own test has them
        ("data=mix", "data=mix: judge one dataset's labels at a time"),
    ],
)
def test_bad_options_are_one_line(tmp_path, override, message):
    proc = commands.run(
        ["-m", "cmde.cli.label_quality", "data=synthetic_smoke", override, f"paths.log_dir={tmp_path}"],
        cwd=tmp_path,
        timeout=300,
    )
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_a_dataset_without_reference_depth_is_named(bench, tmp_path):
    import shutil

    root, sidecars = bench
    shutil.copytree(root, tmp_path / "bench")
    for gt in (tmp_path / "bench").glob("seq_*/gt_depth"):
        shutil.rmtree(gt)
    reader = StereoKP(tmp_path / "bench", split="all", sidecar_root=sidecars, label="ensemble", max_depth=HI)
    with pytest.raises(DataError, match="no reference depth"):
        label_quality(reader)
