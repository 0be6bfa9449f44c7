"""The real dataset layouts (Hamlyn, DaVinci, MicroCT, SCARED, StereoKP splits), read from tiny
fixtures written in their real file formats (tests/layouts.py) through the DataModules the
configs build: splits, shapes, units, cameras parsed from each calibration format, sidecars."""

from __future__ import annotations

import csv
import json
import warnings
from pathlib import Path

import commands
import cv2
import layouts
import numpy as np
import pytest
import torch
from hydra.utils import instantiate

from cmde import files
from cmde.config.runner import compose
from cmde.core.geometry import Rectification
from cmde.metrics import depth_errors
from cmde.training.derived_data import write_sidecars

CPU = {"accelerator": "cpu"}


@pytest.fixture(scope="module")
def fx(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("layouts")
    bench = layouts.render(tmp / "bench", sequences=6)
    other = layouts.render(tmp / "other", sequences=1, seed=3, size=(128, 96))  # rectified20: another size
    return {
        "tmp": tmp,
        "bench": bench,
        "other": other,
        "hamlyn": layouts.hamlyn(bench, tmp / "hamlyn", other=other),
        "davinci": layouts.davinci(bench, tmp / "davinci"),
        "microct_se": layouts.microct(bench, tmp / "microct"),
        "scared": layouts.scared(bench, tmp / "scared"),
    }


def datamodule(name: str, root: Path, sidecars: Path | None = None, *overrides: str):
    sidecar = [f"data.sidecar_root={sidecars}"] if sidecars else ["data.sidecar_root=null"]
    return instantiate(
        compose("train", [f"data={name}", f"data.root={root}", *sidecar, "data.num_workers=0", *overrides]).data
    )


def frames(dm, split: str) -> list[tuple[str, str]]:
    return [(r.sequence, r.frame) for r in dm.make_reader(dm.splits[split]).frames]


def calibration(bench: Path, seq: int) -> dict:
    return files.read_camera(bench / f"seq_{seq:03d}" / "calibration.yaml")


def test_hamlyn_splits_cameras_and_both_folder_variants(fx):
    dm = datamodule("hamlyn", fx["hamlyn"])
    counts = {split: sorted({s for s, _ in frames(dm, split)}) for split in ("train", "val", "test")}
    assert counts == {
        "train": ["rectified05"],
        "val": ["rectified01", "rectified04", "rectified19", "rectified20"],
        "test": ["rectified01", "rectified04", "rectified19", "rectified20"],
    }  # 09 excluded
    reader = dm.make_reader("all")
    assert len(reader) == 10 and "rectified09" not in reader.sequences
    nested = [r for r in reader.frames if r.sequence == "rectified04"]
    assert len(nested) == 2 and all("rectified04/rectified04/image01" in str(r.left) for r in nested)
    for i, ref in enumerate(reader.frames[::2]):  # one frame per sequence: fixture sequence order 1, 4, 5, 19, 20
        cal = calibration(fx["bench"], [0, 1, 2, 4][i]) if i < 4 else calibration(fx["other"], 0)
        cam = reader.camera(ref)  # rectified05 has the 4-column intrinsics.txt
        for key in ("fx", "fy", "cx", "cy", "baseline_mm"):
            assert cam[key] == pytest.approx(cal[key], abs=1e-5), (ref.sequence, key)
    sample = reader[0]
    gt = files.read_depth(fx["bench"] / "seq_000" / "gt_depth" / "000000.tiff")
    valid = sample["valid"][0].numpy()
    assert sample["image"].shape == (3, 80, 96) and valid.mean() > 0.95
    assert reader[len(reader) - 1]["image"].shape == (3, 96, 128)  # rectified20
    assert dm.make_reader("val", dm.eval_transform)[7]["image"].shape == (3, 280, 350)  # one size for batches
    np.testing.assert_allclose(sample["depth"][0].numpy()[valid], gt[valid], atol=0.5 + 1e-4)  # uint16 mm
    assert "eval_depth" not in sample  # the depth is the label; with label=ensemble it is the reference
    ensemble_labels = datamodule("hamlyn", fx["hamlyn"], fx["tmp"] / "unused", "data.reader.label=ensemble")
    assert ensemble_labels.make_reader("all").frames[0].eval_depth == reader.frames[0].depth


def test_davinci_splits_and_metrics_that_do_not_depend_on_f_and_b(fx):
    sidecars = fx["tmp"] / "sidecars" / "davinci"
    dm = datamodule("davinci", fx["davinci"], sidecars)
    assert [len(frames(dm, s)) for s in ("train", "val", "test")] == [3, 1, 2]
    assert frames(dm, "val") == [("train", "000004")] and frames(dm, "test")[0] == ("test", "000001")
    ensemble = instantiate(compose("sidecars").ensemble)
    assert write_sidecars(dm.make_reader("all"), ensemble, trainer=CPU) == 6
    other = datamodule("davinci", fx["davinci"], sidecars, "data.reader.focal_px=512", "data.reader.baseline_mm=3.5")
    a, b = dm.make_reader("test")[0], other.make_reader("test")[0]
    torch.testing.assert_close(b["depth"], a["depth"] * (512 * 3.5) / (373.0 * 5.0), rtol=1e-5, atol=0)
    torch.testing.assert_close(a["valid"], b["valid"])  # the range is stated as disparities through f·B
    assert a["camera"]["cx"] == pytest.approx(47.5) and b["camera"]["fx"] == 512
    noise = torch.randn(1, 1, 80, 96, generator=torch.Generator().manual_seed(0))
    prediction = a["depth"][None] * torch.exp(0.2 * noise)
    first = depth_errors(prediction.clamp(min=1.0), a["depth"][None], *dm.depth_range)
    second = depth_errors(prediction.clamp(min=1.0) * 1.9, b["depth"][None], *other.depth_range)
    for key in first:
        assert first[key].item() == pytest.approx(second[key].item(), rel=1e-5), key


def test_microct_groups_depth_formats_and_mono_confidence(fx):
    dm = datamodule(
        "microct_se", fx["microct_se"], fx["tmp"] / "sidecars" / "microct", "label_confidence.required=false"
    )
    with pytest.warns(UserWarning, match="2 of 4 train frames have no right view; they get P_c = 1"):
        assert sorted({s for s, _ in frames(dm, "train")}) == ["kidney", "liver"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once per process
        assert {s for s, _ in frames(dm, "val")} == {s for s, _ in frames(dm, "test")} == {"stomach"}  # held out
        reader = dm.make_reader("all")
    for index in (0, 4):  # kidney: float32 TIFF, stomach: uint16 PNG depth, both mm
        s = reader[index]
        gt = files.read_depth(fx["bench"] / f"seq_{index // 2:03d}" / "gt_depth" / "000000.tiff")
        valid = s["valid"][0].numpy()
        np.testing.assert_allclose(s["depth"][0].numpy()[valid], gt[valid], atol=0.5 + 1e-4)
        assert s["ensemble"] is False and (s["confidence"] == 1).all() and s["camera"]["baseline_mm"] == 0.0
    assert [r.right is not None for r in reader.frames] == [False, False, True, True, False, False]  # liver: stereo
    assert reader.camera(reader.frames[2])["baseline_mm"] == pytest.approx(calibration(fx["bench"], 1)["baseline_mm"])


def test_scared_rectifies_from_the_calibration(fx):
    reader = datamodule("scared", fx["scared"], None, "data.reader.label=depth").make_reader("all")
    assert [(r.sequence, r.frame) for r in reader.frames] == [
        (f"dataset_{n}", f"keyframe_{m}") for n in (1, 7, 8) for m in (1, 2)
    ]
    cal = calibration(fx["bench"], 0)
    cam = reader.camera(reader.frames[0])
    for key in ("fx", "fy", "cx", "cy", "baseline_mm"):  # an already rectified rig: rectification keeps it
        assert cam[key] == pytest.approx(cal[key], rel=1e-6, abs=1e-6), key
    sample = reader[0]
    gt = files.read_depth(fx["bench"] / "seq_000" / "gt_depth" / "000000.tiff")
    np.testing.assert_allclose(sample["depth"][0].numpy(), np.where((gt > 1) & (gt < 150), gt, 0), rtol=1e-5)
    left = files.read_image(fx["bench"] / "seq_000" / "left" / "000000.png")
    assert np.abs(reader.left_image(reader.frames[0]).astype(int) - left).max() <= 1


def test_rectification_of_a_rotated_rig():
    """A slanted plane Z' = 60 + 0.2·X' (mm) in front of the *rectified* left camera, seen by an
    unrectified rig (rotated views, lens distortion): rectifying its points gives the plane's
    depth at every rectified pixel, and a point's rectified right pixel lies on the same row,
    f·B/Z' to the left, where the right view's rectification map fetches it from."""
    w, h = 160, 120
    K = np.array([[150.0, 0, 80.0], [0, 150.0, 60.0], [0, 0, 1]])
    D = np.array([[0.05, -0.02, 0.0, 0.0, 0.0]])
    R, T = cv2.Rodrigues(np.array([0.01, 0.03, -0.02]))[0], np.array([-5.0, 0.1, 0.2])
    rect = Rectification.of(K, D, K, D, R, T, (w, h))
    f, cx, cy, b = (rect.camera[k] for k in ("fx", "cx", "cy", "baseline_mm"))
    P1 = np.array([[f, 0, cx], [0, rect.camera["fy"], cy], [0, 0, 1]])

    def plane(rays: np.ndarray) -> np.ndarray:  # rectified rays (x/z, y/z, 1) → points on the plane
        return rays * (60.0 / (1.0 - 0.2 * rays[:, :1]))

    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pixels = np.stack([u, v], -1).reshape(-1, 1, 2)
    q = cv2.undistortPoints(pixels, K, D, R=rect.R1, P=P1).reshape(-1, 2)  # unrectified → rectified pixel
    rays = np.concatenate([(q - [cx, cy]) / [f, rect.camera["fy"]], np.ones((len(q), 1))], 1)
    points = plane(rays) @ rect.R1  # rows: R1ᵀ·X', the points in the unrectified left camera
    depth = rect.depth(points.reshape(h, w, 3).astype(np.float32))
    expected = plane(np.stack([(u - cx) / f, (v - cy) / rect.camera["fy"], np.ones_like(u)], -1).reshape(-1, 3))
    inner = (slice(12, -12), slice(12, -12))
    assert b == pytest.approx(np.linalg.norm(T), rel=1e-6)
    np.testing.assert_allclose(depth[inner], expected[:, 2].reshape(h, w)[inner], atol=0.5)
    # the right view: rectified (u − f·B/Z', v) must fetch the unrectified right pixel of the same point
    grid = np.stack([u, v], -1)[inner].reshape(-1, 2)[::37]
    X = plane(np.concatenate([(grid - [cx, cy]) / [f, rect.camera["fy"]], np.ones((len(grid), 1))], 1))
    seen, _ = cv2.projectPoints(X @ rect.R1, cv2.Rodrigues(R)[0], T, K, D)  # X_right = R·X_left + T
    ur = grid[:, 0] - f * b / X[:, 2]
    inside = (ur >= 0) & (ur <= w - 1)
    assert inside.mean() > 0.8
    grid, seen, ur = grid[inside], seen[inside], ur[inside]
    fetched = np.stack(
        [
            cv2.remap(m, ur.astype(np.float32)[None], grid[:, 1].astype(np.float32)[None], cv2.INTER_LINEAR)[0]
            for m in rect.right_maps
        ],
        -1,
    )
    np.testing.assert_allclose(fetched, seen.reshape(-1, 2), atol=0.05)


def test_scared_rotated_rig_matches_only_after_rectification(fx):
    """dataset_8's views come from rotated, distorted cameras: on the rectified views an SGBM
    member's depth f·B/d agrees with the rectified CT-style depth; on the raw views it does not."""
    from cmde.stereo.sgbm import SGBM

    reader = datamodule("scared", fx["scared"], None, "data.reader.label=depth").make_reader("all")
    ref = [r for r in reader.frames if r.sequence == "dataset_8"][0]
    depth = reader.load(reader.frames.index(ref))["depth"][0].numpy()
    cam = reader.camera(ref)

    def agreement(left: np.ndarray, right: np.ndarray) -> float:
        d = SGBM(block_size=5)(left, right)
        ok = np.isfinite(d) & (d > 1) & (depth > 0)
        return float(np.median(np.abs(cam["fx"] * cam["baseline_mm"] / d[ok] - depth[ok]) / depth[ok]))

    rectified = agreement(reader.left_image(ref), reader.right_image(ref))
    raw = agreement(files.read_image(ref.left), files.read_image(ref.right))
    assert rectified < 0.03 and raw > 2 * rectified, (rectified, raw)


def test_stereokp_paper_style_split_lists(fx, tmp_path):
    root = tmp_path / "stereokp"
    for seq in ("pre01", "pre02", "pre03", "clin01"):
        (root / seq / "left").mkdir(parents=True)
        files.write_image(root / seq / "left" / "000000.png", np.zeros((8, 8, 3), np.uint8))
    dm = datamodule("stereokp", root, None, "+data.reader.splits={val:[pre03],test:[clin01]}")
    assert [frames(dm, s) for s in ("train", "val", "test")] == [
        [("pre01", "000000"), ("pre02", "000000")],
        [("pre03", "000000")],
        [("clin01", "000000")],
    ]
    (root / "splits").mkdir()
    for split, names in (("train", "pre01\npre02\n"), ("val", "pre03\n"), ("test", "clin01\n")):
        (root / "splits" / f"{split}.txt").write_text(names)
    listed = datamodule("stereokp", root)
    assert [frames(listed, s) for s in ("train", "val", "test")] == [frames(dm, s) for s in ("train", "val", "test")]


@pytest.fixture(scope="module")
def with_sidecars(fx) -> dict[str, Path]:
    """Each stereo fixture's sidecars, written by the SGBM ensemble."""
    ensemble = instantiate(compose("sidecars").ensemble)
    out = {}
    for name in ("hamlyn", "davinci", "microct_se", "scared"):
        out[name] = fx["tmp"] / "trained-sidecars" / name
        write_sidecars(datamodule(name, fx[name], out[name]).make_reader("all"), ensemble, trainer=CPU)
    return out


def _train(tmp: Path, *overrides: str) -> dict:
    proc = commands.smoke_training(tmp, "trainer.max_epochs=1", *overrides, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    (metrics,) = tmp.glob("train/runs/*/metrics.json")
    return json.loads(metrics.read_text())


SMALLER = {
    "scared": [f"data.{t}.transforms.0.scale=1.0" for t in ("train_transform", "eval_transform")],
    "hamlyn": [
        f"data.{t}.transforms.0.{k}={v}"
        for t in ("train_transform", "eval_transform")
        for k, v in (("height", 84), ("width", 98))
    ],
}


@pytest.mark.parametrize(
    "name",
    [
        pytest.param("hamlyn", marks=pytest.mark.slow),  # both trained in the mix below
        pytest.param("davinci", marks=pytest.mark.slow),
        "microct_se",
        "scared",
    ],
)
def test_smoke_training_on_each_layout(fx, with_sidecars, tmp_path, name):
    metrics = _train(
        tmp_path,
        f"data={name}",
        f"data.root={fx[name]}",
        f"data.sidecar_root={with_sidecars[name]}",
        *SMALLER.get(name, []),
    )
    assert metrics["config"]["data"]["name"] == name
    if name == "hamlyn":  # sequences of two sizes: one manifest, the scale of the widest
        assert files.read_manifest(with_sidecars[name])["resolution"] == [[96, 80], [128, 96]]
    assert 0 < metrics["test"]["test/are"] < 1 and 0 < metrics["test"]["test/delta1"] <= 1
    # the label is the only reference here, so the ensemble's P_c is not judged (synthetic data has gt_depth)
    assert "test/true/are" not in metrics["test"] and "test/ensemble/ece" not in metrics["test"]
    assert "test/ch/ece" in metrics["test"]


def test_smoke_training_on_a_mix_with_per_dataset_validation(fx, with_sidecars, tmp_path):
    members = []
    for name in ("hamlyn", "davinci"):
        members += [
            f"+data@data.members.{name}={name}",
            f"data.members.{name}.root={fx[name]}",
            f"data.members.{name}.sidecar_root={with_sidecars[name]}",
            *(o.replace("data.", f"data.members.{name}.", 1) for o in SMALLER.get(name, [])),
        ]
    metrics = _train(
        tmp_path,
        "data=mix",
        "~data.members.synthetic",
        "~data.members.synthetic_small",
        *members,
        "+data.weights.davinci=3",
        "data.train_crop=[56,56]",
        "data.num_workers=0",
    )
    for stage in ("val", "test"):
        for key in ("are", "delta1", "hamlyn/are", "hamlyn/delta1", "davinci/are", "davinci/ch/ece"):
            assert f"{stage}/{key}" in metrics[stage], (stage, key)
    assert metrics["config"]["data"]["members"]["hamlyn"]["depth_range"] == [1.0, 150.0]


def test_evaluate_covers_every_layout(fx, with_sidecars, smoke_checkpoints, tmp_path):
    metrics = {"checkpoint": smoke_checkpoints[True]}  # the smoke model, trained on the synthetic benchmark
    names = ["hamlyn", "davinci", "microct_se", "scared"]
    roots = [
        f"+{n}.{key}={value}"
        for n in names
        for key, value in (("root", fx[n]), ("sidecar_root", with_sidecars[n]), ("num_workers", 0))
    ]
    roots += ["+hamlyn.eval_transform.transforms.0.height=84", "+hamlyn.eval_transform.transforms.0.width=98"]
    proc = commands.run(
        [
            "-m",
            "cmde.cli.evaluate",
            f"ckpt={metrics['checkpoint']}",
            f"data=[synthetic_smoke,{','.join(names)}]",
            f"paths.log_dir={tmp_path}",
            *roots,
            "+scared.eval_transform.transforms.0.scale=1.0",
            "alignment=scale_shift",
            *commands.shared_cache(),
        ],
        cwd=tmp_path,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (results,) = tmp_path.glob("evaluate/runs/*/results.json")
    rows = json.loads(results.read_text())["rows"]
    assert [r["dataset"] for r in rows] == ["synthetic_smoke", *names]  # (stereokp: tests/test_evaluate.py)
    assert all(0 < r["are"] < 1 and 0 < r["delta1"] <= 1 and r["alignment"] == "scale_shift" for r in rows)
    assert rows[1]["depth_range_mm"] == "1-150"  # Hamlyn's own range, not the training benchmark's
    assert "ensemble/ece" in rows[0] and "tae" in rows[0] and "tae" not in rows[1]  # motion: the benchmark only
    with open(results.parent / "results.csv") as f:
        assert [r["dataset"] for r in csv.DictReader(f)] == ["synthetic_smoke", *names]
    table = (results.parent / "results.md").read_text()
    assert "scale_shift alignment" in table and "| hamlyn | scale_shift | 1-150 |" in table
    assert "| synthetic_smoke |" in proc.stdout


def test_the_sidecar_command_on_a_real_layout(fx, with_sidecars, tmp_path):
    """``cmde-sidecars data=scared data.root=DIR`` matches on the rectified views and
    writes what the in-process writer wrote, frame for frame."""
    out = tmp_path / "sidecars"
    proc = commands.run(
        [
            "-m",
            "cmde.cli.sidecars",
            "data=scared",
            f"data.root={fx['scared']}",
            f"data.sidecar_root={out}",
            f"paths.log_dir={tmp_path}",
            "num_workers=0",
            "trainer.accelerator=cpu",
        ],
        cwd=tmp_path,
        timeout=300,
    )
    assert proc.returncode == 0 and "scared: 6 of 6 stereo frames have a sidecar" in proc.stdout, proc.stderr[-2000:]
    assert "(6 written now, K=5)" in proc.stdout
    written = sorted(p.relative_to(out) for p in out.rglob("*.png"))
    assert [str(p) for p in written[:2]] == [
        "dataset_1/keyframe_1/Left_Image.png",
        "dataset_1/keyframe_2/Left_Image.png",
    ]
    for rel in written:
        assert (out / rel).read_bytes() == (with_sidecars["scared"] / rel).read_bytes()
