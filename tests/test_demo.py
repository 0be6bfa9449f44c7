"""``cmde-demo``: the page's functions on a smoke checkpoint, the page through ``gradio_client``
against a launched app, and (slow) the page in a real browser."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import commands
import cv2
import numpy as np
import pytest
from videos import rendered

from cmde import files
from cmde.api import load
from cmde.cli.demo import MASKED, Demo, examples, page
from cmde.cli.predict import PredictConfig
from cmde.config.runner import configured
from cmde.core.errors import DataError

gradio = pytest.importorskip("gradio")
from gradio_client import Client, handle_file  # noqa: E402
from gradio_client.exceptions import AppError  # noqa: E402
from plyfile import PlyData  # noqa: E402

H, W = 256, 320


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def frame(tmp_path_factory) -> Path:
    """One 320×256 frame of the synthetic benchmark, as a PNG."""
    folder = tmp_path_factory.mktemp("frame")
    path = folder / "frame.png"
    files.write_image(path, cv2.resize(rendered(folder, frames=1)[0], (W, H)))
    return path


def assert_matches_predict(ckpt: Path, image: Path, depth_png: Path, confidence_png: Path) -> None:
    """The page's depth and confidence are ``cmde.load(ckpt).predict``'s, at the image's size."""
    depth, confidence = load(ckpt).predict(files.read_image(image))
    stored = cv2.imread(str(depth_png), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint16 and stored.shape == (H, W)
    scale = configured("predict", PredictConfig, ckpt="", input="", out="").depth_png_scale  # 10: 0.1 mm
    np.testing.assert_allclose(stored / scale, depth, atol=0.5 / scale + 1e-3)
    shown = cv2.imread(str(confidence_png), cv2.IMREAD_UNCHANGED)
    assert shown.dtype == np.uint8 and shown.shape == (H, W)
    np.testing.assert_allclose(shown / 255, confidence, atol=0.5 / 255 + 1e-3)


def test_the_page_s_actions_give_predict_s_depth_and_confidence(smoke_checkpoints, frame, tmp_path):
    ckpt = smoke_checkpoints[True]
    demo = Demo(load(ckpt), tmp_path, 300, 70.0)
    out, names, flicker, video, note, image, scale_bar, shown, masked, interval, cloud, downloads = demo.run(
        frame, 0.5, "image"
    )
    assert names == ["frame"] and flicker is None and video is None
    assert note.startswith("1 frame(s) of frame.png: ") and note.endswith(" ms a frame on CPU")
    np.testing.assert_array_equal(files.read_image(image), files.read_image(frame))  # what the camera saw
    depth_png, interval_png, confidence_png, ply = map(Path, downloads)
    assert [p.name for p in (depth_png, interval_png, confidence_png, ply)] == [
        "frame_depth_0.1mm.png",
        "frame_interval90_0.1mm.png",
        "frame_confidence.png",
        "frame.ply",
    ]
    assert_matches_predict(ckpt, frame, depth_png, confidence_png)
    confidence = files.read_mask(confidence_png) / 255
    levels = np.unique(confidence)  # a smoke model's calibrated P̂ may be one value: then all of it is masked
    above = float(levels[len(levels) // 2]) if len(levels) > 1 else float(levels[0]) + 0.002
    colour = files.read_image(Path(out) / "depth_color" / "frame.png")
    for threshold in (0.0, above):
        _, _, _, masked, _, cloud, _ = demo.view(out, "frame", threshold, "confidence")
        below, shown_depth = confidence < threshold, files.read_image(masked)
        assert (shown_depth[below] == MASKED).all() and (shown_depth[~below] == colour[~below]).all()
        vertex = PlyData.read(cloud)["vertex"].data  # predict's PLY, its points with P̂ ≥ the threshold
        assert len(vertex) == (~below).sum() and (vertex["confidence"] >= threshold).all()
    assert len(PlyData.read(str(ply))["vertex"].data) == H * W
    assert files.read_image(scale_bar).shape[2] == 3 and files.read_image(shown).shape == (H, W, 3)
    assert files.read_image(interval).shape[2] == 3  # the ± q map with its scale bar
    model = load(ckpt)  # the readout: predict's depth ± the half-width of the pixel's confidence bin
    depth, conf = model.predict(files.read_image(frame))
    q = model.half_width(conf, 0.1, depth.shape)
    stored_depth, stored_q = (files.read_depth(p, 0.1) for p in (depth_png, interval_png))
    y, x = 30, 50
    assert stored_q[y, x] == pytest.approx(min(q[y, x], 6553.5), abs=0.051)
    assert (
        demo.readout(out, "frame", x, y)
        == f"pixel ({x}, {y}): depth {stored_depth[y, x]:.1f} mm ± "
        + ("unbounded" if stored_q[y, x] >= 6553.5 else f"{stored_q[y, x]:.1f} mm")
        + " at 90 %"
    )
    with pytest.raises(DataError, match=rf"^pixel \({W}, 0\): outside the {W}×{H} frame"):
        demo.readout(out, "frame", W, 0)


@pytest.fixture(scope="module")
def gallery(tmp_path_factory) -> tuple[list[Path], Path]:
    """The page's examples, rendered on first use into a cache of this module."""
    return examples(tmp_path_factory.mktemp("cache"))


def test_a_video_longer_than_the_page_takes_is_one_line(smoke_checkpoints, gallery, tmp_path):
    frames, clip = gallery
    assert len(frames) == 3 and cv2.VideoCapture(str(clip)).get(cv2.CAP_PROP_FRAME_COUNT) == 8
    with pytest.raises(DataError, match=r"^video 'clip.mp4': 8 frames; this page takes at most 5 \(max_video_frames"):
        Demo(load(smoke_checkpoints[True]), tmp_path, max_video_frames=5, fov=70.0).run(clip, 0.5, "image")


@pytest.fixture(scope="module")
def served(smoke_checkpoints, gallery, tmp_path_factory):
    """The page, launched on a free local port; its Gradio client."""
    folder = tmp_path_factory.mktemp("demo")
    frames, clip = gallery
    app = page(Demo(load(smoke_checkpoints[True]), folder / "runs", max_video_frames=20, fov=70.0), frames, clip)
    port = free_port()
    app.launch(server_port=port, prevent_thread_lock=True, quiet=True, allowed_paths=[str(folder), str(clip.parent)])
    yield Client(f"http://127.0.0.1:{port}", verbose=False), clip
    app.close()


def test_the_served_page_round_trips_an_image(served, smoke_checkpoints, frame):
    client, _ = served
    slider, _, _, note, image, depth, confidence, masked, interval, cloud, downloads = client.predict(
        handle_file(str(frame)), 0.5, "image", api_name="/predict"
    )
    assert slider["visible"] is False and note.startswith("1 frame(s) of frame.png")
    assert all(Path(p).is_file() for p in (image, depth, confidence, masked, interval, cloud))
    assert_matches_predict(smoke_checkpoints[True], frame, Path(downloads[0]), Path(downloads[2]))


def test_the_served_page_stabilises_a_video(served):
    client, clip = served
    slider, flicker, video, note, *_ = client.predict(handle_file(str(clip)), 0.5, "image", api_name="/predict")
    assert slider["maximum"] == 7 and slider["visible"] is True
    assert "8 frame(s) of clip.mp4" in note and ", flicker " in note
    assert Path(flicker).is_file() and Path(video).suffix == ".webm"


def test_a_bad_upload_gets_the_command_line_s_one_line(served, tmp_path):
    client, _ = served
    bad = tmp_path / "notes.png"
    bad.write_text("not an image")
    with pytest.raises(AppError) as err:
        client.predict(handle_file(str(bad)), 0.5, "image", api_name="/predict")
    message = str(err.value)
    assert message.startswith("image '") and "notes.png'" in message and "\n" not in message, message


@pytest.mark.slow
def test_the_page_in_a_real_browser(smoke_checkpoints, frame, tmp_path):
    """``cmde-demo`` as a command, Debian's headless chromium driven by selenium: upload a
    frame, run, and see the input frame, the depth image and the 3D view drawn. The screenshot is
    saved (and copied to ``$CMDE_DEMO_SCREENSHOT`` when set: docs/guide.md's picture, taken with
    ``$CMDE_DEMO_CKPT``, a checkpoint that has learnt a confidence, in place of the smoke one)."""
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    if not (shutil.which("chromium") and shutil.which("chromedriver")):
        pytest.skip("needs Debian's chromium and chromium-driver (apt install chromium chromium-driver)")
    port = free_port()
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cmde.cli.demo",
            f"ckpt={os.environ.get('CMDE_DEMO_CKPT') or smoke_checkpoints[True]}",
            f"port={port}",
            f"paths.log_dir={tmp_path / 'logs'}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    options = webdriver.ChromeOptions()
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1400,1700"):
        options.add_argument(argument)
    options.add_argument("--enable-unsafe-swiftshader")  # WebGL on the CPU, for the 3D view
    options.binary_location = shutil.which("chromium")
    driver = webdriver.Chrome(service=webdriver.ChromeService(shutil.which("chromedriver")), options=options)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert server.poll() is None, server.stdout.read()
                time.sleep(0.5)
        driver.get(f"http://127.0.0.1:{port}")
        upload = WebDriverWait(driver, 60).until(lambda d: d.find_elements(By.CSS_SELECTOR, "input[type=file]"))
        upload[0].send_keys(str(frame))
        WebDriverWait(driver, 60).until(lambda d: "frame.png" in d.page_source)
        next(b for b in driver.find_elements(By.TAG_NAME, "button") if b.text.strip() == "Run").click()
        WebDriverWait(driver, 120).until(lambda d: d.find_elements(By.CSS_SELECTOR, "#depth img, #cloud canvas"))
        WebDriverWait(driver, 120).until(lambda d: d.find_elements(By.CSS_SELECTOR, "#masked img"))
        time.sleep(5)  # the 3D view loads its PLY and draws
        for element in ("#input img", "#depth img", "#cloud canvas"):
            shot = driver.find_element(By.CSS_SELECTOR, element).screenshot_as_png
            pixels = cv2.imdecode(np.frombuffer(shot, np.uint8), cv2.IMREAD_COLOR)
            assert pixels.std() > 10, f"{element} looks blank"
        screenshot = tmp_path / "demo.png"
        driver.save_screenshot(str(screenshot))
        if os.environ.get("CMDE_DEMO_SCREENSHOT"):
            shutil.copyfile(screenshot, os.environ["CMDE_DEMO_SCREENSHOT"])
    finally:
        driver.quit()
        server.terminate()
        server.wait(timeout=60)


def test_a_checkpoint_that_cannot_be_read_stops_the_command_before_it_serves(tmp_path):
    bad = tmp_path / "model.ckpt"
    bad.write_bytes(b"not a checkpoint")
    proc = commands.run(["-m", "cmde.cli.demo", f"ckpt={bad}", f"paths.log_dir={tmp_path / 'logs'}"], cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and str(bad) in last and "Traceback" not in proc.stderr, last
    assert "Running on" not in proc.stdout
