"""Tests for the dataset side (cmde.data): the Sample contract as the StereoKP reader fills it
from real files (synthetic benchmark + ensemble sidecars), labels without sidecars, transforms,
bad input, collate and the DepthDataModule built from conf/data/synthetic.yaml.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

import cmde.synth
from cmde import files
from cmde.confidence.rule import ConfidenceRule, label_confidence
from cmde.config.runner import CONFIG_DIR, compose
from cmde.core.errors import DataError
from cmde.data.sample import REGION_BITS, check_sample, collate
from cmde.data.stereokp import StereoKP
from cmde.data.transforms import Resize, crop, hflip, resize
from cmde.training.derived_data import ensure_sidecars

SIGMA, W_REF = 2.0, 320.0  # σ_eff = 2 · 96 / 320 = 0.6 px at the benchmark's width
MIN_DEPTH, MAX_DEPTH = 1.0, 200.0
CAMERA_KEYS = ("fx", "fy", "cx", "cy", "baseline_mm")


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "bench"
    return cmde.synth.generate(root, cmde.synth.SynthConfig(sequences=2, frames=3, width=96, height=80, seed=0))


@pytest.fixture(scope="module")
def sidecars(bench) -> Path:
    root = bench.parent / "sidecars"
    ensemble = instantiate(OmegaConf.load(CONFIG_DIR / "ensemble" / "sgbm.yaml"))
    reader = StereoKP(bench, split="all", sidecar_root=root, label="ensemble", name="synthetic", max_depth=MAX_DEPTH)
    assert ensure_sidecars(reader, ensemble) == 6
    return root


def ensemble_reader(bench: Path, sidecars: Path, **kwargs) -> StereoKP:
    args = (
        dict(
            split="all",
            sidecar_root=sidecars,
            label="ensemble",
            name="synthetic",
            min_depth=MIN_DEPTH,
            max_depth=MAX_DEPTH,
            confidence=ConfidenceRule(SIGMA, W_REF),
        )
        | kwargs
    )
    return StereoKP(bench, **args)


@pytest.fixture()
def sample(bench, sidecars) -> dict:
    return ensemble_reader(bench, sidecars)[0]


@pytest.fixture()
def with_depth(bench, tmp_path) -> Path:
    """A hand-made StereoKP copy of seq_000 with label depth files: uint16 PNG in 0.1 mm units."""
    root = tmp_path / "stereokp"
    shutil.copytree(bench / "seq_000", root / "seq_000", ignore=shutil.ignore_patterns("masks"))
    for gt in sorted((root / "seq_000" / "gt_depth").iterdir()):
        files.write_depth(root / "seq_000" / "depth" / f"{gt.stem}.png", files.read_depth(gt) * 10.0)
    return root


# --------------------------------------------------------------------------- the Sample contract


def test_sample_fields_from_sidecars(bench, sidecars) -> None:
    reader = ensemble_reader(bench, sidecars)
    assert len(reader) == 6
    scale = files.read_manifest(sidecars)["disparity_scale"]
    sigma_eff = SIGMA * 96 / W_REF
    discriminating = False
    for i in range(len(reader)):
        s = reader[i]
        ref = reader.frames[i]
        seq, frame = ref.sequence, ref.frame
        assert s["meta"] == {"dataset": "synthetic", "sequence": seq, "frame": frame}
        assert set(s) == {
            "image",
            "depth",
            "valid",
            "variance",
            "answered",
            "confidence",
            "ensemble",
            "eval_depth",
            "regions",
            "keypoints",
            "camera",
            "meta",
        }
        assert s["regions"].dtype == torch.int16 and s["regions"].shape == (1, 80, 96)
        np.testing.assert_array_equal(
            s["regions"][0].numpy(), files.read_mask(bench / seq / "masks" / "left" / f"{frame}.png")
        )
        assert s["ensemble"] is True

        image = s["image"]
        assert image.dtype == torch.float32 and image.shape == (3, 80, 96)
        assert 0.0 <= image.min() and image.max() <= 1.0
        rgb = files.read_image(bench / seq / "left" / f"{frame}.png")
        np.testing.assert_allclose(image.permute(1, 2, 0).numpy(), rgb / 255.0, atol=1e-6)

        cal = files.read_camera(bench / seq / "calibration.yaml")
        cam = cmde.synth.sample_sequence(0, int(seq[-3:]), 96, 80).camera
        for key in CAMERA_KEYS:
            assert isinstance(s["camera"][key], float)
            assert s["camera"][key] == pytest.approx(cal[key], rel=1e-12)
            assert s["camera"][key] == pytest.approx(getattr(cam, key), rel=1e-9)

        side = files.read_sidecar(sidecars / seq / "left" / f"{frame}.png", scale)
        mean, var = side["disparity_mean"].astype(np.float64), side["disparity_var"]
        with np.errstate(divide="ignore"):
            z = np.where(mean > 0, cal["fx"] * cal["baseline_mm"] / mean, 0.0)
        expected_valid = (z > MIN_DEPTH) & (z < MAX_DEPTH)
        for key in ("depth", "valid", "variance", "answered", "confidence", "eval_depth"):
            assert s[key].shape == (1, 80, 96), key
        assert s["valid"].dtype == torch.bool
        valid = s["valid"][0].numpy()
        np.testing.assert_array_equal(valid, expected_valid)
        assert valid.mean() > 0.3

        depth = s["depth"][0].numpy()
        assert s["depth"].dtype == torch.float32
        assert (depth[~valid] == 0).all()
        np.testing.assert_allclose(depth[valid], z[valid], rtol=1e-6)
        assert 20.0 < np.median(depth[valid]) < 160.0  # millimetres, not metres or pixels

        variance = s["variance"][0].numpy()
        assert s["variance"].dtype == torch.float32
        finite = np.isfinite(var)
        assert (~finite).any()
        np.testing.assert_array_equal(variance[finite], var[finite])
        assert (variance[~finite] == files.VAR_MAX).all()  # "no confidence" is stored as VAR_MAX

        fraction = side["answered"] / 5.0  # K = 5 in the manifest
        np.testing.assert_array_equal(s["answered"][0].numpy(), fraction.astype(np.float32))
        assert (fraction < 1).any() and (fraction == 1).any()
        conf = s["confidence"][0].numpy()
        assert s["confidence"].dtype == torch.float32
        # the default rule (fraction): P_c = n/K · exp(−v / 2σ_eff²)
        expected_conf = fraction * np.exp(-np.where(finite, var, np.inf).astype(np.float64) / (2 * sigma_eff**2))
        np.testing.assert_allclose(conf, expected_conf, atol=1e-6)
        unscaled = np.exp(-np.where(finite, var, np.inf).astype(np.float64) / (2 * SIGMA**2))
        discriminating |= bool(np.abs(unscaled - conf).max() > 0.05)

        gt = files.read_depth(bench / seq / "gt_depth" / f"{frame}.tiff")
        assert s["eval_depth"].dtype == torch.float32
        expected_eval = np.where((gt > MIN_DEPTH) & (gt < MAX_DEPTH), gt, 0.0)
        np.testing.assert_array_equal(s["eval_depth"][0].numpy(), expected_eval)

        kp = s["keypoints"]
        assert kp.dtype == torch.float32 and kp.ndim == 2 and kp.shape[1] == 3
        entry = files.read_json(bench / seq / "keypoints.json")["frames"][frame]
        pairs = enumerate(zip(entry["left"], entry["right"], strict=True))
        both = [i for i, (a, b) in pairs if a is not None and b is not None]
        assert len(kp) == len(both) > 0
        for row, k in zip(kp.numpy(), both, strict=True):
            assert row[:2] == pytest.approx(entry["left"][k], abs=1e-4)
            assert abs(row[2] - entry["xyz_mm"][k][2]) <= 0.05
    assert discriminating  # the check above would notice σ used without the W/W_ref scaling


def test_depth_range_decides_validity(bench, sidecars) -> None:
    full = ensemble_reader(bench, sidecars)[0]
    narrow = ensemble_reader(bench, sidecars, min_depth=40.0, max_depth=60.0)[0]
    z = full["depth"][0].numpy()
    inside = (z > 40.0) & (z < 60.0)
    assert inside.any() and ((z > 0) & (z <= 40.0)).any() and (z >= 60.0).any()  # all three cases occur
    np.testing.assert_array_equal(narrow["valid"][0].numpy(), inside)
    np.testing.assert_array_equal(narrow["depth"][0].numpy(), np.where(inside, z, 0.0))
    ev = full["eval_depth"][0].numpy()
    np.testing.assert_array_equal(narrow["eval_depth"][0].numpy(), np.where((ev > 40.0) & (ev < 60.0), ev, 0.0))
    torch.testing.assert_close(narrow["variance"], full["variance"])  # confidence does not depend on the range


def test_labels_from_depth_files_without_sidecars(with_depth) -> None:
    for label in ("auto", "depth"):
        reader = StereoKP(with_depth, label=label, depth_scale=0.1, max_depth=MAX_DEPTH)
        assert reader.dataset == "stereokp" and len(reader) == 3
        s = reader[1]
        gt = files.read_depth(with_depth / "seq_000" / "gt_depth" / "000001.tiff")
        valid = s["valid"][0].numpy()
        assert valid.mean() > 0.99
        np.testing.assert_allclose(s["depth"][0].numpy()[valid], gt[valid], atol=0.05 + 1e-4)
        assert (s["variance"] == 0).all() and s["variance"].dtype == torch.float32
        assert (s["answered"] == 1).all() and s["answered"].dtype == torch.float32
        assert (s["confidence"] == 1).all() and s["confidence"].dtype == torch.float32
        assert s["ensemble"] is False
        assert s["meta"] == {"dataset": "stereokp", "sequence": "seq_000", "frame": "000001"}


def test_label_mask_ensemble_trains_on_exactly_the_ensembles_pixels(bench, sidecars) -> None:
    """``label=depth label_mask=ensemble`` on the synthetic benchmark: its true depth (gt_depth),
    on the pixels the ensemble labels and no others (the regime study's ceiling, arm D)."""
    ensemble = ensemble_reader(bench, sidecars)
    truth = {"label": "depth", "depth_folder": "gt_depth"}
    masked = ensemble_reader(bench, sidecars, label_mask="ensemble", **truth)
    everywhere = ensemble_reader(bench, sidecars, **truth)
    counts = {"ensemble": 0, "masked": 0, "everywhere": 0}
    for i in range(len(ensemble)):
        e, m, a = ensemble[i], masked[i], everywhere[i]
        ref = ensemble.frames[i]
        gt = files.read_depth(bench / ref.sequence / "gt_depth" / f"{ref.frame}.tiff")
        assert torch.equal(m["valid"], e["valid"])  # exactly the ensemble's pixels
        np.testing.assert_array_equal(m["depth"][0].numpy(), np.where(e["valid"][0].numpy(), gt, 0.0))
        np.testing.assert_array_equal(a["depth"][0].numpy(), np.where(a["valid"][0].numpy(), gt, 0.0))
        torch.testing.assert_close(m["confidence"], e["confidence"])
        counts["ensemble"] += int(e["valid"].sum())
        counts["masked"] += int(m["valid"].sum())
        counts["everywhere"] += int(a["valid"].sum())
    assert counts["masked"] == counts["ensemble"] < counts["everywhere"]
    no_sidecars = StereoKP(bench, split="all", label_mask="ensemble", max_depth=MAX_DEPTH, **truth)
    with pytest.raises(DataError, match="label_mask=ensemble"):
        no_sidecars[0]


def test_evaluation_splits_read_the_evaluation_labels(bench, sidecars) -> None:
    from functools import partial

    from cmde.data.datamodule import DepthDataModule

    reader = partial(StereoKP, name="synthetic", label="depth", label_mask="ensemble", depth_folder="gt_depth")
    dm = DepthDataModule(reader, str(bench), str(sidecars), (MIN_DEPTH, MAX_DEPTH), eval_label="ensemble")
    dm.splits = {"train": "all", "val": "all", "test": "all"}
    train, val = dm.dataset("train"), dm.dataset("val")
    assert (train.label, train.label_mask, train.references) == ("depth", "ensemble", False)
    assert (val.label, val.label_mask, val.references) == ("ensemble", "all", True)
    truth = dm.evaluation_reader("all")[0]
    assert "eval_depth" in truth and truth["depth"].equal(ensemble_reader(bench, sidecars)[0]["depth"])
    dm.train_references = True
    dm.datasets.clear()
    assert dm.dataset("train").references and "eval_depth" in dm.dataset("train")[0]


def test_a_benchmark_for_data_without_a_preparer_is_a_config_error(tmp_path) -> None:
    """``python train.py data=hamlyn benchmark=wild``: one line naming data.prepare, not a traceback."""
    from cmde.config.runner import compose
    from cmde.core.errors import ConfigError

    cfg = compose("train", ["data=hamlyn", "benchmark=wild", f"data.root={tmp_path}"])
    with pytest.raises(Exception, match=r"data.prepare has \['benchmark'\] but no preparer") as info:
        instantiate(cfg.data)
    assert isinstance(info.value.__cause__, ConfigError)  # what the commands print as one line


def test_label_ensemble_without_sidecars_is_a_data_error(bench, with_depth) -> None:
    with pytest.raises(DataError, match="sidecar"):
        StereoKP(bench, split="all", label="ensemble")[0]
    with pytest.raises(DataError, match="sidecar"):  # no depth files and no sidecar root
        StereoKP(bench, split="all", label="auto")[0]
    with pytest.raises(DataError, match="sidecar"):  # depth files do not make label='ensemble' work
        StereoKP(with_depth, label="ensemble")[0]
    with pytest.raises(ValueError):
        StereoKP(bench, split="all", label="stereo")


def test_missing_sidecar_names_file_and_command(bench, sidecars, tmp_path) -> None:
    root = tmp_path / "sc"
    shutil.copytree(sidecars, root)
    victim = root / "seq_001" / "left" / "000002.png"
    victim.unlink()
    reader = ensemble_reader(bench, root)
    reader[0]  # other frames still load
    with pytest.raises(DataError) as info:
        reader[len(reader) - 1]
    message = str(info.value)
    assert str(victim) in message
    assert "cmde-sidecars" in message


# --------------------------------------------------------------------------- transforms


def test_resize_scales_variance_camera_and_keypoints(sample) -> None:
    h, w = 80, 96
    for new_h, new_w in ((120, 192), (40, 48), (160, 192)):
        sx, sy = new_w / w, new_h / h
        s = dict(sample)
        s["variance"] = torch.full((1, h, w), 0.3)
        s["confidence"] = torch.from_numpy(label_confidence(s["variance"], SIGMA, w, W_REF))
        out = resize(s, new_h, new_w)
        check_sample(out)
        for key in ("image", "depth", "valid", "variance", "confidence", "eval_depth"):
            assert out[key].shape[-2:] == (new_h, new_w) and out[key].dtype == sample[key].dtype, key
        torch.testing.assert_close(out["variance"], torch.full((1, new_h, new_w), 0.3 * sx**2))
        # P_c needs no recomputation: the scaled variance with the scaled σ_eff gives the same P_c
        recomputed = torch.from_numpy(label_confidence(out["variance"], SIGMA, new_w, W_REF))
        torch.testing.assert_close(out["confidence"], recomputed, atol=1e-6, rtol=0)

        cam, cam0 = out["camera"], sample["camera"]
        assert cam["fx"] == pytest.approx(cam0["fx"] * sx) and cam["fy"] == pytest.approx(cam0["fy"] * sy)
        assert cam["cx"] == pytest.approx((cam0["cx"] + 0.5) * sx - 0.5)
        assert cam["cy"] == pytest.approx((cam0["cy"] + 0.5) * sy - 0.5)
        assert cam["baseline_mm"] == cam0["baseline_mm"]
        kp, kp0 = out["keypoints"], sample["keypoints"]
        torch.testing.assert_close(kp[:, 0], (kp0[:, 0] + 0.5) * sx - 0.5)
        torch.testing.assert_close(kp[:, 1], (kp0[:, 1] + 0.5) * sy - 0.5)
        torch.testing.assert_close(kp[:, 2], kp0[:, 2])

        # depth values are kept (never blended), the valid mask moves with them
        for key in ("depth", "eval_depth"):
            new_values = np.unique(out[key].numpy())
            assert np.isin(new_values, np.unique(sample[key].numpy())).all(), key
        np.testing.assert_array_equal(out["valid"].numpy(), out["depth"].numpy() > 0)
    assert sample["variance"].shape == (1, h, w)  # the input sample is not modified


def test_resize_by_two_is_nearest_neighbour_for_depth_and_valid(sample) -> None:
    out = resize(sample, 160, 192)
    for key in ("depth", "valid", "eval_depth"):
        for dy in (0, 1):
            for dx in (0, 1):
                torch.testing.assert_close(out[key][:, dy::2, dx::2], sample[key], rtol=0, atol=0)
    # the real variance map is interpolated (convex weights) and scaled by sx² = 4
    var0, var = sample["variance"].double(), out["variance"].double()
    assert 4 * var0.min() - 1e-6 <= var.min() and var.max() <= 4 * var0.max() * (1 + 1e-6)
    assert float(var.mean() / var0.mean()) == pytest.approx(4.0, rel=0.05)


def test_keypoint_depth_stays_consistent_after_resize(bench, sidecars) -> None:
    reader = ensemble_reader(bench, sidecars)

    def errors(s: dict) -> np.ndarray:
        kp, ev = s["keypoints"].numpy(), s["eval_depth"][0].numpy()
        u = np.clip(np.rint(kp[:, 0]).astype(int), 0, ev.shape[1] - 1)
        v = np.clip(np.rint(kp[:, 1]).astype(int), 0, ev.shape[0] - 1)
        return np.abs(ev[v, u] / kp[:, 2] - 1.0)

    for i in range(len(reader)):
        s = reader[i]
        assert errors(s).max() < 0.05
        for out in (resize(s, 140, 182), Resize(scale=1.5)(s), resize(s, 60, 72)):
            assert errors(out).max() < 0.05


def test_crop_shifts_camera_and_drops_outside_keypoints(sample) -> None:
    top, left, h, w = 5, 30, 60, 60
    out = crop(sample, top, left, h, w)
    check_sample(out)
    for key in ("image", "depth", "valid", "variance", "confidence", "eval_depth"):
        torch.testing.assert_close(out[key], sample[key][:, top : top + h, left : left + w], rtol=0, atol=0)
    assert out["camera"]["cx"] == sample["camera"]["cx"] - left
    assert out["camera"]["cy"] == sample["camera"]["cy"] - top
    assert out["camera"]["fx"] == sample["camera"]["fx"]
    kp0 = sample["keypoints"].numpy()
    shifted = kp0 - np.array([left, top, 0.0])
    inside = (shifted[:, 0] >= 0) & (shifted[:, 0] <= w - 1) & (shifted[:, 1] >= 0) & (shifted[:, 1] <= h - 1)
    assert 0 < inside.sum() < len(kp0)  # the window keeps some keypoints and drops others
    np.testing.assert_allclose(out["keypoints"].numpy(), shifted[inside], atol=1e-5)
    with pytest.raises(ValueError):
        crop(sample, 30, 0, 60, 96)  # does not fit


def test_hflip_mirrors_u_and_cx(sample) -> None:
    out = hflip(sample)
    check_sample(out)
    w = 96
    torch.testing.assert_close(out["image"], sample["image"].flip(-1))
    torch.testing.assert_close(out["depth"], sample["depth"].flip(-1))
    assert out["camera"]["cx"] == pytest.approx(w - 1 - sample["camera"]["cx"])
    assert out["camera"]["cy"] == sample["camera"]["cy"]
    torch.testing.assert_close(out["keypoints"][:, 0], (w - 1) - sample["keypoints"][:, 0])
    torch.testing.assert_close(out["keypoints"][:, 1:], sample["keypoints"][:, 1:])
    back = hflip(out)
    torch.testing.assert_close(back["keypoints"], sample["keypoints"])
    assert back["camera"]["cx"] == pytest.approx(sample["camera"]["cx"])


def test_resize_to_multiples_of_14(sample) -> None:
    for scale in (0.5, 1.0, 1.5, 2.3):
        out = Resize(scale=scale, multiple=14)(sample)
        h, w = out["image"].shape[-2:]
        assert h % 14 == 0 and w % 14 == 0
        assert abs(h - 80 * scale) <= 7 and abs(w - 96 * scale) <= 7
        check_sample(out)
    assert Resize(height=112, width=140)(sample)["image"].shape[-2:] == (112, 140)
    with pytest.raises(ValueError):
        Resize(height=100, width=140)
    with pytest.raises(ValueError):
        Resize(height=112)


# --------------------------------------------------------------------------- bad input


def test_missing_root(tmp_path) -> None:
    missing = tmp_path / "nowhere"
    with pytest.raises(DataError) as info:
        StereoKP(missing)
    assert str(missing) in str(info.value)


def test_empty_split(with_depth) -> None:
    (with_depth / "splits").mkdir()
    (with_depth / "splits" / "train.txt").write_text("\n")
    with pytest.raises(DataError) as info:
        StereoKP(with_depth, split="train")
    assert str(with_depth) in str(info.value) and "train" in str(info.value)
    with pytest.raises(DataError) as info:  # no listing for this split
        StereoKP(with_depth, split="val")
    assert str(with_depth / "splits" / "val.txt") in str(info.value)


def test_empty_sequence_folder(with_depth) -> None:
    for p in (with_depth / "seq_000" / "left").iterdir():
        p.unlink()
    with pytest.raises(DataError) as info:
        StereoKP(with_depth)
    assert str(with_depth) in str(info.value)


def test_depth_file_of_wrong_size(with_depth) -> None:
    bad = with_depth / "seq_000" / "depth" / "000001.png"
    files.write_depth(bad, np.full((40, 48), 500.0, np.float32))
    reader = StereoKP(with_depth, label="depth", depth_scale=0.1, max_depth=MAX_DEPTH)
    reader[0]
    with pytest.raises(DataError) as info:
        reader[1]
    assert str(bad) in str(info.value)


def test_corrupt_image(with_depth) -> None:
    bad = with_depth / "seq_000" / "left" / "000002.png"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 2000, dtype=np.uint8).tobytes())
    reader = StereoKP(with_depth, label="depth", depth_scale=0.1, max_depth=MAX_DEPTH)
    with pytest.raises(DataError) as info:
        reader[2]
    assert str(bad) in str(info.value)


def test_depth_scale_leaving_no_valid_pixel(with_depth) -> None:
    reader = StereoKP(with_depth, label="depth", depth_scale=1e-4, max_depth=MAX_DEPTH, name="hand")
    with pytest.raises(DataError) as info:
        reader[0]
    message = str(info.value)
    assert "hand" in message and "seq_000" in message and "000000" in message
    assert "depth_scale" in message


# --------------------------------------------------------------------------- collate and the datamodule


def test_collate_pads_keypoints_with_nan(sample, with_depth) -> None:
    assert len(sample["keypoints"]) == 3
    fewer = dict(sample, keypoints=sample["keypoints"][:1])
    plain = StereoKP(with_depth, label="depth", depth_scale=0.1, max_depth=MAX_DEPTH)[0]
    plain.pop("keypoints")
    plain.pop("eval_depth")
    batch = collate([sample, fewer, plain])
    assert batch["keypoints"].shape == (3, 3, 3)
    torch.testing.assert_close(batch["keypoints"][0], sample["keypoints"])
    torch.testing.assert_close(batch["keypoints"][1, 0], sample["keypoints"][0])
    assert torch.isnan(batch["keypoints"][1, 1:]).all()
    assert torch.isnan(batch["keypoints"][2]).all()
    assert batch["eval_depth"].shape == (3, 1, 80, 96)
    assert (batch["eval_depth"][2] == 0).all() and (batch["eval_depth"][0] > 0).any()
    assert "regions" not in plain and batch["regions"].dtype == torch.int16
    assert (batch["regions"][2] == -1).all() and torch.equal(batch["regions"][0], sample["regions"])  # −1: no mask
    assert batch["image"].shape == (3, 3, 80, 96) and batch["valid"].dtype == torch.bool
    assert batch["camera"]["fx"].shape == (3,)
    assert batch["meta"]["dataset"] == ["synthetic", "synthetic", "stereokp"]
    # without keypoints anywhere, none appear
    assert "keypoints" not in collate([plain, plain])


def _tree(root: Path) -> dict[str, int]:
    """relative path → mtime_ns of every data file (the build lock file is reopened on each call)."""
    return {
        str(p.relative_to(root)): p.stat().st_mtime_ns
        for p in sorted(root.rglob("*"))
        if p.is_file() and not p.name.endswith(".lock")
    }


def test_datamodule_from_config(tmp_path) -> None:
    cfg = compose(
        "sidecars",
        overrides=[
            f"paths.cache_dir={tmp_path}",
            "data.prepare.benchmark.sequences=3",
            "data.prepare.benchmark.frames=2",
            "data.prepare.benchmark.width=96",
            "data.prepare.benchmark.height=80",
            "data.num_workers=0",
            "data.batch_size=2",
        ],
    )
    dm = instantiate(cfg.data)
    assert dm.prepare.ensemble is not None and len(dm.prepare.ensemble.members) == 5
    dm.prepare_data()
    bench, sidecars = Path(dm.root), Path(dm.sidecar_root)
    assert bench.parent == tmp_path / "synthetic" and sidecars.parent == tmp_path / "sidecars" / "synthetic"
    frames = sorted(str(p.relative_to(bench)) for p in bench.glob("seq_*/left/*.png"))
    assert len(frames) == 6
    written = _tree(sidecars)
    assert set(written) == {files.MANIFEST_NAME} | set(frames)
    assert files.read_manifest(sidecars)["resolution"] == [96, 80]
    before = _tree(tmp_path)

    dm2 = instantiate(cfg.data)
    dm2.prepare_data()  # cached: nothing is rendered or written again
    dm.prepare_data()
    assert _tree(tmp_path) == before

    dm.setup("fit")
    dm.setup("test")
    expected_seq = {"train": "seq_000", "val": "seq_001", "test": "seq_002"}
    for stage, loader in (
        ("train", dm.train_dataloader()),
        ("val", dm.val_dataloader()),
        ("test", dm.test_dataloader()),
    ):
        batches = list(loader)
        assert len(batches) == 1, stage
        batch = batches[0]
        reader = dm.dataset(stage)
        # the stored 96×80, or what the configured transform makes of it (e.g. multiples of 14)
        size = (80, 96) if reader.transform is None else tuple(reader.transform(reader.load(0))["image"].shape[-2:])
        assert batch["image"].shape == (2, 3, *size) and batch["image"].dtype == torch.float32
        references = ("eval_depth", "regions", "keypoints")  # what only evaluation reads
        assert all((key in batch) == (stage != "train") for key in references), (stage, list(batch))
        for key in ("depth", "variance", "confidence", *(("eval_depth",) if stage != "train" else ())):
            assert batch[key].shape == (2, 1, *size) and batch[key].dtype == torch.float32, key
        assert batch["valid"].dtype == torch.bool and batch["valid"].any()
        if stage != "train":
            assert batch["keypoints"].ndim == 3 and batch["keypoints"].shape[0] == 2
            assert batch["keypoints"].shape[2] == 3
        assert set(batch["camera"]) == set(CAMERA_KEYS)
        assert batch["meta"]["dataset"] == ["synthetic", "synthetic"]
        assert batch["meta"]["sequence"] == [expected_seq[stage]] * 2
        assert ((batch["confidence"] > 0) & (batch["confidence"] < 1)).any()  # P_c from the sidecars
        assert (batch["depth"][~batch["valid"]] == 0).all()
        assert math.isclose(float(batch["camera"]["fx"][0]), 0.8 * 96, rel_tol=0.25)


def test_region_masks_follow_transforms_and_their_bits_are_checked(bench, sidecars, tmp_path) -> None:
    assert cmde.synth.ARTIFACT_BITS == REGION_BITS  # the generator writes the contract's bits
    s = ensemble_reader(bench, sidecars)[0]
    values = set(s["regions"].unique().tolist())
    for out in (resize(s, 40, 48), resize(s, 160, 192), crop(s, 10, 20, 30, 40), hflip(s)):
        assert out["regions"].dtype == torch.int16 and set(out["regions"].unique().tolist()) <= values
        check_sample(out)
    torch.testing.assert_close(resize(s, 160, 192)["regions"][:, ::2, ::2], s["regions"])  # nearest
    copy = tmp_path / "bench"
    shutil.copytree(bench, copy)
    record = files.read_json(copy / "seq_001" / "artifacts.json")
    files.write_json(copy / "seq_001" / "artifacts.json", record | {"mask_bits": {"smoke": 1}})
    with pytest.raises(DataError, match=r"seq_001/artifacts.json': mask_bits \{'smoke': 1\}, expected"):
        StereoKP(copy, split="all")
