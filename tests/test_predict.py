"""``cmde-predict`` on real checkpoints of smoke runs: a video in, one output per frame
and a side-by-side mp4 out, depth PNGs that decode to the model's millimetres, image folders of
mixed sizes, a model without confidence head, an official relative checkpoint, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import commands
import cv2
import numpy as np
import pytest
import torch
from videos import H, W, read_video, rendered, write_video

from cmde import files
from cmde.api import load
from cmde.cli.predict import PredictConfig, predict
from cmde.config.runner import configured
from cmde.core.errors import ConfigError, DataError
from cmde.data.sample import image_tensor
from cmde.files.scene3d import cloud

KEYS = Path(__file__).parent / "fixtures" / "official-keys"


@pytest.fixture(scope="module")
def lefts(tmp_path_factory) -> list[np.ndarray]:
    """Seven rendered surgical frames of the synthetic benchmark."""
    return rendered(tmp_path_factory.mktemp("bench"))


def run_predict(**values) -> dict:
    """``cmde-predict`` from Python: its config with the YAML's values for the keys not given."""
    return predict(configured("predict", PredictConfig, **values))


def model_output(ckpt: Path, rgb: np.ndarray) -> dict[str, np.ndarray]:
    model = load(ckpt).net
    with torch.no_grad():
        out = model(image_tensor(rgb)[None])
    return {k: v[0, 0].numpy() for k, v in out.items()}


def test_a_video_gives_every_frame_and_a_side_by_side_mp4(smoke_checkpoints, lefts, tmp_path):
    decoded = write_video(tmp_path / "clip.mp4", lefts)
    assert len(decoded) == 7
    proc = commands.run(
        [
            "-m",
            "cmde.cli.predict",
            f"ckpt={smoke_checkpoints[True]}",
            f"input={tmp_path / 'clip.mp4'}",
            f"out={tmp_path / 'out'}",
            "batch_size=3",
            "temporal=false",
            f"paths.log_dir={tmp_path / 'logs'}",
        ],
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = tmp_path / "out"
    assert "7 frame(s) at" in proc.stdout and f"(video: {out / 'clip.mp4'})" in proc.stdout
    report = json.loads((out / "predict.json").read_text())
    assert report["frames"] == 7 and report["temporal"] is False and len(report["flicker"]["per_frame"]) == 6
    assert f"flicker: {report['flicker']['mean']:.2f} %" in proc.stdout and (out / "flicker.png").stat().st_size > 0
    names = [f"{i:06d}.png" for i in range(7)]
    for folder in ("depth", "depth_color", "confidence", "overlay"):
        assert sorted(p.name for p in (out / folder).iterdir()) == names
    side_by_side = read_video(out / "clip.mp4")
    assert len(side_by_side) == 7 and side_by_side[0].shape == (H, 3 * W, 3)
    assert not list(out.glob(".*tmp*"))
    for i in (0, 6):  # batches of 3, 3, 1: first and last
        ref = model_output(smoke_checkpoints[True], decoded[i])
        depth = cv2.imread(str(out / "depth" / names[i]), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (H, W)
        np.testing.assert_allclose(depth / 10.0, ref["depth"], atol=0.05 + 1e-3)  # 0.1 mm units
        conf = cv2.imread(str(out / "confidence" / names[i]), cv2.IMREAD_UNCHANGED)
        assert conf.dtype == np.uint8
        np.testing.assert_allclose(conf / 255.0, ref["confidence"], atol=0.5 / 255 + 1e-3)


def test_a_stabilised_video_passes_its_first_frame_through_and_flickers_less(smoke_checkpoints, lefts, tmp_path):
    write_video(tmp_path / "clip.mp4", lefts)
    runs = {}
    for temporal in ("false", "true"):
        result = run_predict(
            ckpt=str(smoke_checkpoints[True]),
            input=tmp_path / "clip.mp4",
            out=tmp_path / temporal,
            batch_size=4,
            temporal=temporal == "true",
        )
        runs[temporal] = result
    assert runs["true"]["temporal"] and not runs["false"]["temporal"]
    first = [cv2.imread(str(tmp_path / t / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED) for t in ("false", "true")]
    np.testing.assert_array_equal(first[0], first[1])
    later = [cv2.imread(str(tmp_path / t / "depth" / "000005.png"), cv2.IMREAD_UNCHANGED) for t in ("false", "true")]
    assert not np.array_equal(later[0], later[1])
    assert runs["true"]["flicker"]["mean"] < runs["false"]["flicker"]["mean"]


def test_a_folder_of_two_sizes_without_confidence_head(smoke_checkpoints, lefts, tmp_path):
    frames = tmp_path / "frames"
    for i, rgb in enumerate(lefts[:3]):
        files.write_image(frames / f"f{i}.png", rgb)
    files.write_image(frames / "f3.png", cv2.resize(lefts[3], (2 * W, 2 * H)))  # its own batch, its own size
    with pytest.warns(UserWarning, match="no confidence head"):
        result = run_predict(
            ckpt=str(smoke_checkpoints[False]), input=frames, out=tmp_path / "out", batch_size=8, depth_png_scale=4
        )
    assert result == {
        "frames": 4,
        "frames_per_s": result["frames_per_s"],
        "metric": True,
        "confidence": False,
        "video": None,
        "temporal": False,
    }  # a folder: no flicker, never stabilised
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == ["depth", "depth_color", "overlay"]
    assert cv2.imread(str(out / "depth" / "f3.png"), cv2.IMREAD_UNCHANGED).shape == (2 * H, 2 * W)
    ref = model_output(smoke_checkpoints[False], lefts[1])
    assert "confidence" not in ref
    np.testing.assert_allclose(
        cv2.imread(str(out / "depth" / "f1.png"), cv2.IMREAD_UNCHANGED) / 4.0, ref["depth"], atol=0.125 + 1e-3
    )


def test_an_official_checkpoint_gives_relative_depth(lefts, tmp_path):
    layout = json.loads((KEYS / "depth_anything_v1_vits.json").read_text())["keys"]
    g = torch.Generator().manual_seed(0)
    state = {k: torch.randn(s, generator=g) * 0.02 for k, s in layout}
    state["depth_head.scratch.output_conv2.0.bias"] += 1.0  # random weights, yet above the heads' ReLUs
    state["depth_head.scratch.output_conv2.2.weight"] += 0.1
    torch.save(state, tmp_path / "depth_anything_vits14.pth")
    files.write_image(tmp_path / "frame.png", lefts[0])
    with pytest.warns(UserWarning, match="no confidence head"):
        result = run_predict(
            ckpt=str(tmp_path / "depth_anything_vits14.pth"), input=tmp_path / "frame.png", out=tmp_path / "out"
        )
    assert result["frames"] == 1 and not result["metric"]
    depth = cv2.imread(str(tmp_path / "out" / "depth" / "frame.png"), cv2.IMREAD_UNCHANGED)
    assert depth.shape == (H, W) and depth.min() == 0 and depth.max() == 65535  # normalised per frame
    with pytest.raises(ConfigError, match="pointcloud=true: .* gives relative depth"):
        run_predict(
            ckpt=str(tmp_path / "depth_anything_vits14.pth"),
            input=tmp_path / "frame.png",
            out=tmp_path / "3d",
            pointcloud=True,
        )
    assert not (tmp_path / "3d").exists()


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("missing.mp4", None, "not found"),
        ("notes.txt", b"hello", "expected an image"),
        ("broken.mp4", b"\x00not a video" * 10, "OpenCV cannot open it"),
    ],
)
def test_bad_input_is_one_clear_error(smoke_checkpoints, tmp_path, name, content, message):
    if content is not None:
        (tmp_path / name).write_bytes(content)
    with pytest.raises(DataError, match=message) as info:
        run_predict(ckpt=str(smoke_checkpoints[True]), input=tmp_path / name, out=tmp_path / "out")
    assert name in str(info.value)
    assert not (tmp_path / "out").exists()


def test_the_cli_names_a_foreign_checkpoint(tmp_path):
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pth")
    files.write_image(tmp_path / "frame.png", np.zeros((H, W, 3), np.uint8))
    proc = commands.run(
        [
            "-m",
            "cmde.cli.predict",
            f"ckpt={tmp_path / 'other.pth'}",
            f"input={tmp_path / 'frame.png'}",
            f"paths.log_dir={tmp_path / 'logs'}",
        ],
        timeout=300,
    )
    assert proc.returncode == 2 and "other.pth" in proc.stderr and "Traceback" not in proc.stderr


def test_a_point_cloud_per_frame_back_projects_the_depth_png(smoke_checkpoints, lefts, tmp_path):
    """Every pixel in the PLY (the confidence as a vertex property); one pixel's point where the
    camera file's K and the depth PNG put it; ``min_confidence`` drops the unsure points."""
    plyfile = pytest.importorskip("plyfile")
    files.write_image(tmp_path / "frames" / "f0.png", lefts[0])
    K = np.array([[90.0, 0, 60.0], [0, 88.0, 47.0], [0, 0, 1]])
    files.write_camera(tmp_path / "cam.yaml", K1=K, K2=K, baseline_mm=4.0, width=W, height=H)
    out = tmp_path / "out"
    run_predict(
        ckpt=str(smoke_checkpoints[True]),
        input=tmp_path / "frames",
        out=out,
        pointcloud=True,
        camera=str(tmp_path / "cam.yaml"),
    )
    vertex = plyfile.PlyData.read(str(out / "pointcloud" / "f0.ply"))["vertex"]
    assert vertex.count == H * W
    assert {p.name for p in vertex.properties} == {"x", "y", "z", "red", "green", "blue", "confidence"}
    depth = cv2.imread(str(out / "depth" / "f0.png"), cv2.IMREAD_UNCHANGED) / 10.0  # 0.1 mm units
    row, col = 40, 77
    i = row * W + col
    point = np.array([vertex["x"][i], vertex["y"][i], vertex["z"][i]])
    z = depth[row, col]
    np.testing.assert_allclose(point, [(col - 60.0) * z / 90.0, (row - 47.0) * z / 88.0, z], rtol=0, atol=0.06)
    assert (vertex["red"][i], vertex["green"][i], vertex["blue"][i]) == tuple(lefts[0][row, col])
    confidence = np.asarray(vertex["confidence"])
    threshold = float(np.nextafter(confidence.max(), 1.0))  # above every point (this smoke head is near constant)
    run_predict(
        ckpt=str(smoke_checkpoints[True]),
        input=tmp_path / "frames",
        out=tmp_path / "sure",
        pointcloud=True,
        min_confidence=threshold,
    )
    assert plyfile.PlyData.read(str(tmp_path / "sure" / "pointcloud" / "f0.ply"))["vertex"].count == 0


def test_the_cloud_keeps_the_finite_points_at_or_above_min_confidence():
    points = np.arange(2 * 3 * 3, dtype=np.float32).reshape(2, 3, 3)
    points[0, 1] = np.nan  # no depth there
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    confidence = np.array([[0.9, 0.9, 0.2], [0.5, 0.6, 0.4]], np.float32)
    interval = np.arange(6, dtype=np.float32).reshape(2, 3)
    kept, colours, scalars = cloud(points, rgb, confidence, min_confidence=0.5, fields={"interval_mm": interval})
    np.testing.assert_array_equal(kept, points[[0, 1, 1], [0, 0, 1]])
    np.testing.assert_array_equal(colours, rgb[[0, 1, 1], [0, 0, 1]])
    assert list(scalars) == ["confidence", "interval_mm"]  # the PLY's per-vertex fields, in this order
    np.testing.assert_array_equal(scalars["confidence"], confidence[[0, 1, 1], [0, 0, 1]])
    np.testing.assert_array_equal(scalars["interval_mm"], interval[[0, 1, 1], [0, 0, 1]])


def test_a_rerun_recording_of_a_video_opens_with_reruns_reader(smoke_checkpoints, lefts, tmp_path):
    chunk = pytest.importorskip("rerun.chunk")
    write_video(tmp_path / "clip.mp4", lefts)
    run_predict(ckpt=str(smoke_checkpoints[True]), input=tmp_path / "clip.mp4", out=tmp_path / "out", viewer="rerun")
    reader = chunk.RrdReader(tmp_path / "out" / "clip.rrd")
    assert [r.application_id for r in reader.recordings()] == ["cmde-predict"]
    rows: dict[str, int] = {}
    for c in reader.stream():
        rows[str(c.entity_path)] = rows.get(str(c.entity_path), 0) + c.num_rows
    for entity in ("/camera/image", "/camera/depth", "/camera/confidence", "/world/camera", "/world/points"):
        assert rows.get(entity) == len(lefts), (entity, rows)
    assert rows["/flicker"] == len(lefts) - 1  # from the second frame
    assert not list((tmp_path / "out").glob(".*.tmp-*"))


def test_3d_outputs_refuse_what_they_cannot_show(smoke_checkpoints, lefts, tmp_path):
    files.write_image(tmp_path / "frames" / "f0.png", lefts[0])
    with pytest.raises(ConfigError, match="min_confidence=0.5: .* has no confidence head"):
        run_predict(
            ckpt=str(smoke_checkpoints[False]), input=tmp_path / "frames", out=tmp_path / "out", min_confidence=0.5
        )
