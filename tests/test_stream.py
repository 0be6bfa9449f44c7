"""Live video (:mod:`cmde.video.stream`, ``cmde-predict stream=true``): a stream of a list equals
``cmde-predict`` of the same video frame for frame; a paced HTTP MJPEG stream is read to its end
with its latencies; a budget below the model's time drops frames, counts and logs them and keeps
the rest; SIGINT leaves every frame before it written and an mp4 that plays with that many."""

from __future__ import annotations

import csv
import itertools
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from streams import mjpeg_server
from videos import read_video, rendered, write_video

from cmde.api import load
from cmde.cli.predict import PredictConfig, predict
from cmde.config.runner import configured
from cmde.core.errors import ConfigError, DataError
from cmde.video.stream import Stream


@pytest.fixture(scope="module")
def lefts(tmp_path_factory) -> list[np.ndarray]:
    """Seven rendered surgical frames of the synthetic benchmark."""
    return rendered(tmp_path_factory.mktemp("bench"))


def run_predict(**values) -> dict:
    return predict(configured("predict", PredictConfig, **values))


def rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def test_a_stream_of_frames_equals_predict_of_the_same_video_frame_for_frame(smoke_checkpoints, lefts, tmp_path):
    ckpt = smoke_checkpoints[True]
    clip = lefts[:3] + [np.zeros_like(lefts[0])] + lefts[3:6]  # a black frame: the flow loses it
    decoded = write_video(tmp_path / "clip.mp4", clip)
    run_predict(ckpt=str(ckpt), input=str(tmp_path / "clip.mp4"), out=str(tmp_path / "out"), batch_size=1)
    stream = load(ckpt).stream(decoded)  # stabilised, as cmde-predict stabilises a video by default
    outputs = list(stream)
    assert [info.index for _, _, info in outputs] == list(range(7))
    assert [info.flow is None for _, _, info in outputs] == [True] + [False] * 6  # followed from frame 1
    for i, (depth, confidence, info) in enumerate(outputs):
        assert np.array_equal(info.rgb, decoded[i])
        png = cv2.imread(str(tmp_path / "out" / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(png, np.clip(np.rint(depth * 10), 0, 65535).astype(np.uint16))
        conf = cv2.imread(str(tmp_path / "out" / "confidence" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(conf, np.rint(confidence * 255).astype(np.uint8))
        assert info.latency_ms >= info.model_ms > 0 and info.dropped == 0
    summary = stream.summary()
    assert summary["frames"] == 7 and summary["dropped"] == 0
    assert summary["latency_ms"]["p95"] >= summary["latency_ms"]["median"] >= summary["model_ms"]["median"] > 0


def test_a_paced_http_stream_is_read_to_its_end_with_its_latencies(smoke_checkpoints, lefts, tmp_path):
    frames = lefts * 2  # 14 frames at 25 frames/s
    out = tmp_path / "out"
    with mjpeg_server(frames, fps=25) as url:
        result = run_predict(ckpt=str(smoke_checkpoints[True]), input=url, out=str(out))  # a URL: a stream
    report = json.loads((out / "predict.json").read_text())
    assert report == json.loads(json.dumps(result))
    assert report["frames"] == 14 and report["stream"]["frames"] == 14 and report["stream"]["dropped"] == 0
    assert report["stream"]["stopped_by"] is None and report["temporal"] is True
    latency, model = report["stream"]["latency_ms"], report["stream"]["model_ms"]
    assert latency["p95"] >= latency["median"] >= model["median"] > 0
    table = rows(out / "frames.csv")
    assert [r["name"] for r in table] == [f"{i:06d}" for i in range(14)] and table[0]["flicker"] == ""
    assert all(float(r["latency_ms"]) >= float(r["model_ms"]) for r in table) and table[5]["flicker"] != ""
    assert sorted(p.stem for p in (out / "depth").iterdir()) == [r["name"] for r in table]
    assert len(read_video(out / "stream.mp4")) == 14


def test_a_budget_below_the_models_time_drops_frames_counts_and_logs_them(smoke_checkpoints, lefts, tmp_path, caplog):
    frames = lefts * 4  # 28 frames at 400 frames/s: far faster than the model
    out = tmp_path / "out"
    with caplog.at_level(logging.INFO, logger="cmde.video.stream"), mjpeg_server(frames, fps=400) as url:
        result = run_predict(
            ckpt=str(smoke_checkpoints[True]), input=url, out=str(out), latency_budget_ms=1, temporal=False
        )
    kept, dropped = result["stream"]["frames"], result["stream"]["dropped"]
    assert kept >= 1 and dropped >= 1 and kept + dropped == 28
    table = rows(out / "frames.csv")
    indices = [int(r["index"]) for r in table]
    assert len(table) == kept == result["frames"] and indices == sorted(set(indices))
    counts = [int(r["dropped"]) for r in table]
    assert counts == sorted(counts)
    assert [i - k for k, i in enumerate(indices)] == counts  # each frame's index: the kept and dropped before it
    assert sorted(p.stem for p in (out / "depth").iterdir()) == [r["name"] for r in table]
    logged = [r.getMessage() for r in caplog.records if r.name == "cmde.video.stream"]
    reasons = ("later than the 1 ms budget", "the buffer of 8 was full (the source outruns the model)")
    assert any(reasons[0] in m for m in logged) and all(m.endswith(reasons) for m in logged)
    assert sum(int(m.split()[1]) for m in logged) == dropped


def test_sigint_ends_a_stream_with_every_frame_written_and_a_playable_mp4(smoke_checkpoints, lefts, tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with mjpeg_server(lefts * 40, fps=25) as url:  # 280 frames: 11 s of video, stopped after a few
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cmde.cli.predict",
                f"ckpt={smoke_checkpoints[True]}",
                f"input={url}",
                f"out={out}",
                f"paths.log_dir={tmp_path / 'logs'}",
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=(tmp_path / "stderr.txt").open("w"),  # a file: a pipe nobody reads could fill and block it
            text=True,
        )
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "frames.csv").exists() and len(rows(out / "frames.csv")) >= 4:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, (tmp_path / "stderr.txt").read_text()[-3000:]
    report = json.loads((out / "predict.json").read_text())
    table = rows(out / "frames.csv")
    n = len(table)
    assert 4 <= n < 280 and report["frames"] == n and report["stream"]["stopped_by"] == "SIGINT"
    assert sorted(p.stem for p in (out / "depth").iterdir()) == [f"{i:06d}" for i in range(n)]
    assert len(read_video(out / "stream.mp4")) == n and not list(out.glob(".*tmp*"))
    assert f"{n} frame(s) at" in stdout and "stopped by SIGINT" in stdout


def test_live_input_and_budgets_are_refused_where_they_cannot_work(smoke_checkpoints, lefts, tmp_path):
    write_video(tmp_path / "clip.mp4", lefts)
    with pytest.raises(ConfigError, match=r"stream=false: input '0' is a camera or a stream URL"):
        run_predict(ckpt=str(smoke_checkpoints[True]), input="0", out=str(tmp_path / "a"), stream=False)
    with pytest.raises(ConfigError, match=r"latency_budget_ms=5: only a stream drops frames \(stream=true\)"):
        run_predict(
            ckpt=str(smoke_checkpoints[True]),
            input=str(tmp_path / "clip.mp4"),
            out=str(tmp_path / "b"),
            latency_budget_ms=5,
        )


@pytest.mark.slow  # a Rerun server process (the viz extra)
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # rerun --save's file, ended by SIGINT
def test_a_stream_goes_live_to_a_rerun_viewer_and_to_its_recording(smoke_checkpoints, lefts, tmp_path):
    chunk = pytest.importorskip("rerun.chunk")
    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.is_file():
        pytest.skip("no rerun command beside this Python (pip install 'cmde[viz]')")
    with socket.socket() as s:  # a free port for the viewer's gRPC server
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    viewer = subprocess.Popen(  # Rerun's own server, headless: what it receives goes to live.rrd
        [str(rerun), "--save", str(tmp_path / "live.rrd"), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while True:  # until it listens
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if time.monotonic() > deadline:
                pytest.fail(f"rerun --save did not listen on port {port} within 60 s")
            time.sleep(0.1)
        with mjpeg_server(lefts, fps=25) as url:
            run_predict(
                ckpt=str(smoke_checkpoints[True]),
                input=url,
                out=str(tmp_path / "out"),
                viewer="rerun",
                rerun_url=f"rerun+http://127.0.0.1:{port}/proxy",
            )
    finally:
        viewer.send_signal(signal.SIGINT)  # it finishes its file and exits
        viewer.communicate(timeout=60)

    def images(recording: Path) -> int:
        return sum(c.num_rows for c in chunk.RrdReader(recording).stream() if str(c.entity_path) == "/camera/image")

    assert images(tmp_path / "live.rrd") == images(tmp_path / "out" / "stream.rrd") == len(lefts)


def test_without_pngs_a_stream_writes_its_video_and_tables_only(smoke_checkpoints, lefts, tmp_path):
    out = tmp_path / "new" / "out"  # a folder that does not exist yet
    write_video(tmp_path / "clip.mp4", lefts)
    result = run_predict(
        ckpt=str(smoke_checkpoints[True]), input=str(tmp_path / "clip.mp4"), out=str(out), save_png=False
    )
    assert result["frames"] == 7 and sorted(p.name for p in out.iterdir()) == [
        "clip.mp4",
        "flicker.png",
        "predict.json",
    ]
    assert len(read_video(out / "clip.mp4")) == 7


FRAME = np.full((8, 10, 3), 100, np.uint8)


def flat(rgb: np.ndarray) -> tuple[np.ndarray, None]:
    """A model of the stream's own tests: 50 mm everywhere, no confidence."""
    return np.full(rgb.shape[:2], 50.0, np.float32), None


def test_an_error_of_the_source_reaches_the_consumer_after_the_frames_before_it():
    def source():
        yield from (FRAME,) * 3
        raise DataError("video 'clip.mp4': frame 3 of 9 cannot be decoded")

    seen = []
    with pytest.raises(DataError, match="frame 3 of 9"):
        for _, _, info in Stream(source(), flat):
            seen.append(info.index)
    assert seen == [0, 1, 2]


def test_close_ends_a_stream_whose_source_stalls_and_breaking_out_stops_the_reader():
    stalled = threading.Event()

    def source():
        yield FRAME
        stalled.wait(60)  # a camera that stops sending
        yield FRAME

    stream = Stream(source(), flat)
    threading.Timer(0.3, stream.close).start()
    start = time.monotonic()
    assert [info.index for _, _, info in stream] == [0] and time.monotonic() - start < 3
    stalled.set()
    for k, _ in enumerate(Stream(itertools.repeat(FRAME), flat)):
        if k == 5:
            break
    time.sleep(0.2)
    assert not [t for t in threading.enumerate() if t.name == "cmde-stream-reader" and t.is_alive()]
