"""Tests for cmde.files: real files in tmp_path, round trips, precision bounds and failures."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from cmde import files
from cmde.confidence.rule import label_confidence
from cmde.core.errors import DataError


def _listing(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


# --------------------------------------------------------------------------- images and masks


def test_image_round_trip_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(17, 23, 3), dtype=np.uint8)
    path = files.write_image(tmp_path / "a" / "img.png", rgb)
    back = files.read_image(path)
    assert back.dtype == np.uint8 and back.shape == (17, 23, 3)
    np.testing.assert_array_equal(back, rgb)
    # the file really is RGB-ordered on disk (cv2 itself reads it as BGR)
    np.testing.assert_array_equal(cv2.imread(str(path))[..., ::-1], rgb)
    assert _listing(tmp_path / "a") == ["img.png"]


def test_read_image_expands_grey_to_rgb(tmp_path: Path) -> None:
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    rgb = files.read_image(tmp_path / "g.png")
    assert rgb.shape == (3, 4, 3)
    np.testing.assert_array_equal(rgb[..., 1], grey)


def test_read_image_missing_and_corrupt(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found"):
        files.read_image(tmp_path / "missing.png")
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"definitely not a jpeg")
    with pytest.raises(DataError) as info:
        files.read_image(bad)
    assert str(bad) in str(info.value)


def test_write_image_rejects_wrong_array(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="uint8 H x W x 3"):
        files.write_image(tmp_path / "x.png", np.zeros((4, 4), np.uint8))
    with pytest.raises(DataError, match="uint8 H x W x 3"):
        files.write_image(tmp_path / "x.png", np.zeros((4, 4, 3), np.float32))
    assert _listing(tmp_path) == []


def test_mask_round_trip(tmp_path: Path) -> None:
    mask = (np.arange(30).reshape(5, 6) % 3 * 100).astype(np.uint8)
    files.write_mask(tmp_path / "m.png", mask)
    back = files.read_mask(tmp_path / "m.png")
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, mask)
    wide = mask.astype(np.uint16) * 300  # bits above 255 (fluid, bit 8) need 16 bits
    files.write_mask(tmp_path / "w.png", wide)
    back = files.read_mask(tmp_path / "w.png")
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, wide)
    with pytest.raises(DataError, match="uint8 or uint16 H x W"):
        files.write_mask(tmp_path / "m2.png", mask.astype(bool))
    with pytest.raises(DataError, match="suffix"):
        files.write_mask(tmp_path / "m.jpg", mask)
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((5, 6, 3), np.uint8))
    with pytest.raises(DataError, match="single-channel"):
        files.read_mask(tmp_path / "rgb.png")


# --------------------------------------------------------------------------- depth


def test_depth_tiff_round_trip_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    depth = rng.uniform(1.0, 300.0, size=(9, 11)).astype(np.float32)
    files.write_depth(tmp_path / "d.tiff", depth)
    back = files.read_depth(tmp_path / "d.tiff")
    assert back.dtype == np.float32 and back.shape == depth.shape
    np.testing.assert_array_equal(back, depth)


def test_depth_png_round_trip_within_half_mm(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.6, 60000.0, size=(20, 20))
    files.write_depth(tmp_path / "d.png", depth)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    back = files.read_depth(tmp_path / "d.png")
    assert np.abs(back - depth).max() <= 0.5 + 1e-3
    with pytest.raises(DataError, match="65535"):
        files.write_depth(tmp_path / "far.png", np.full((2, 2), 70000.0))


@pytest.mark.parametrize("suffix", [".png", ".tif", ".npy"])
def test_depth_invalid_values_become_zero(tmp_path: Path, suffix: str) -> None:
    depth = np.array([[np.nan, -3.0, 0.0], [np.inf, 12.0, -np.inf]], dtype=np.float32)
    path = tmp_path / f"d{suffix}"
    if suffix == ".npy":
        np.save(path, depth)
    else:
        files.write_depth(path, depth)
    back = files.read_depth(path)
    np.testing.assert_array_equal(back, [[0, 0, 0], [0, 12, 0]])


def test_depth_raw_tiff_with_nan_is_cleaned(tmp_path: Path) -> None:
    depth = np.array([[np.nan, -1.0], [np.inf, 42.5]], dtype=np.float32)
    cv2.imwrite(str(tmp_path / "raw.tiff"), depth)
    np.testing.assert_array_equal(files.read_depth(tmp_path / "raw.tiff"), [[0, 0], [0, 42.5]])


def test_depth_uint16_png_scale(tmp_path: Path) -> None:
    raw = np.array([[0, 100], [65535, 7]], dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    np.testing.assert_allclose(files.read_depth(tmp_path / "d.png", scale=0.1), raw * 0.1, rtol=1e-6)
    with pytest.raises(ValueError, match="scale"):
        files.read_depth(tmp_path / "d.png", scale=0.0)


def test_depth_xyz_tiff_gives_z(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-50, 50, size=(4, 5, 3)).astype(np.float32)
    xyz[..., 2] = rng.uniform(20, 200, size=(4, 5))
    xyz[0, 0, 2] = np.nan
    path = tmp_path / "left_depth_map.tiff"
    # cv2 reverses channels on write; store uncompressed so the on-disk order can be checked
    cv2.imwrite(str(path), xyz[..., ::-1].copy(), [cv2.IMWRITE_TIFF_COMPRESSION, 1])
    assert xyz.tobytes() in path.read_bytes()  # the file holds X, Y, Z interleaved
    z = files.read_depth(path)
    expected = np.nan_to_num(xyz[..., 2], nan=0.0)
    np.testing.assert_array_equal(z, expected)


def test_depth_rejects_wrong_channels_and_dtype(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "rgb16.png"), np.ones((3, 3, 3), np.uint16))
    with pytest.raises(DataError, match="single-channel") as info:
        files.read_depth(tmp_path / "rgb16.png")
    assert "rgb16.png" in str(info.value)
    cv2.imwrite(str(tmp_path / "d8.png"), np.ones((3, 3), np.uint8))
    with pytest.raises(DataError, match="uint16 or float"):
        files.read_depth(tmp_path / "d8.png")
    np.save(tmp_path / "xyz.npy", np.ones((3, 3, 3), np.float32))
    with pytest.raises(DataError, match="single-channel"):
        files.read_depth(tmp_path / "xyz.npy")
    with pytest.raises(DataError, match="not found"):
        files.read_depth(tmp_path / "missing.npy")
    with pytest.raises(DataError, match="suffix"):
        files.read_depth(tmp_path / "d.jpg")


# --------------------------------------------------------------------------- sidecars


def test_sidecar_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    h, w, scale = 30, 40, 256.0
    mean = rng.uniform(0.01, 250.0, size=(h, w))
    var = np.geomspace(1e-5, 1e3, h * w).reshape(h, w)
    mean[0, :3] = [np.nan, -1.0, 0.0]
    var[1, :4] = [0.0, np.inf, np.nan, -1e-12]
    answered = rng.integers(0, 6, size=(h, w))
    path = files.write_sidecar(tmp_path / "s.png", mean, var, answered, disparity_scale=scale)

    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (3 * h, w)
    out = files.read_sidecar(path, disparity_scale=scale)
    d, v = out["disparity_mean"], out["disparity_var"]
    assert d.dtype == np.float32 and v.dtype == np.float32 and d.shape == v.shape == (h, w)
    np.testing.assert_array_equal(out["answered"], answered)  # counts are exact

    np.testing.assert_array_equal(d[0, :3], 0.0)
    labelled = np.isfinite(mean) & (mean > 0)
    assert np.abs(d[labelled] - mean[labelled]).max() <= 0.5 / scale + 1e-6
    assert v[1, 0] == 0.0 and v[1, 3] == 0.0
    assert np.isinf(v[1, 1]) and np.isinf(v[1, 2])
    finite = np.ones_like(var, dtype=bool)
    finite[1, :4] = False
    rel = np.abs(v[finite] / var[finite] - 1.0)
    assert rel.max() <= 2e-4


def test_sidecar_tiny_positive_disparity_keeps_label(tmp_path: Path) -> None:
    files.write_sidecar(tmp_path / "s.png", np.array([[1e-4, 5.0]]), np.ones((1, 2)), np.full((1, 2), 5))
    d = files.read_sidecar(tmp_path / "s.png", disparity_scale=256.0)["disparity_mean"]
    assert d[0, 0] == pytest.approx(1 / 256) and d[0, 1] == pytest.approx(5.0)


def test_sidecar_confidence_within_1e_3(tmp_path: Path) -> None:
    var = np.concatenate([[0.0], np.geomspace(1e-8, 1e3, 4999)])
    var2d = var.reshape(50, 100)
    files.write_sidecar(tmp_path / "s.png", np.full(var2d.shape, 10.0), var2d, np.full(var2d.shape, 5))
    decoded = files.read_sidecar(tmp_path / "s.png", disparity_scale=256.0)["disparity_var"]
    worst = 0.0
    for sigma in np.geomspace(0.05, 5, 25):
        exact = np.exp(-var2d / (2 * sigma**2))
        got = label_confidence(decoded, sigma, width=640, w_ref=640)  # σ_eff = σ
        assert got.dtype == np.float32
        worst = max(worst, float(np.abs(got - exact).max()))
    assert worst <= 1e-3


def test_sidecar_disparity_too_large(tmp_path: Path) -> None:
    mean = np.array([[10.0, 300.0]])
    with pytest.raises(DataError) as info:
        files.write_sidecar(tmp_path / "s.png", mean, np.ones((1, 2)), np.ones((1, 2)), disparity_scale=256.0)
    message = str(info.value)
    assert "s.png" in message and "255.996" in message
    assert _listing(tmp_path) == []
    scale = files.disparity_scale_for(300.0)
    assert scale == 218.0 and 300.0 * scale <= 65535
    files.write_sidecar(tmp_path / "s.png", mean, np.ones((1, 2)), np.ones((1, 2)), disparity_scale=scale)
    d = files.read_sidecar(tmp_path / "s.png", disparity_scale=scale)["disparity_mean"]
    np.testing.assert_allclose(d, mean, atol=0.5 / scale)


def test_disparity_scale_for() -> None:
    assert files.disparity_scale_for(1.0) == 256.0
    assert files.disparity_scale_for(65535 / 256) == 256.0
    for m in (256.0, 300.0, 1234.5, 65535.0):
        s = files.disparity_scale_for(m)
        assert s < 256 and s == int(s) and round(m * s) <= 65535
    with pytest.raises(ValueError, match="max_disparity"):
        files.disparity_scale_for(0.0)


def test_sidecar_shape_validation(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="equal"):
        files.write_sidecar(tmp_path / "s.png", np.ones((2, 3)), np.ones((3, 2)), np.ones((2, 3)))
    with pytest.raises(DataError, match="equal"):
        files.write_sidecar(tmp_path / "s.png", np.ones((2, 3)), np.ones((2, 3)), np.ones((3, 2)))
    with pytest.raises(DataError, match="equal"):
        files.write_sidecar(tmp_path / "s.png", np.ones(6), np.ones(6), np.ones(6))
    for counts in (np.full((2, 3), 1.5), np.full((2, 3), -1), np.full((2, 3), 70000)):
        with pytest.raises(DataError, match="answer counts must be whole numbers"):
            files.write_sidecar(tmp_path / "s.png", np.ones((2, 3)), np.ones((2, 3)), counts)
    assert _listing(tmp_path) == []


@pytest.mark.parametrize("existing", [False, True])
def test_interrupted_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, existing: bool) -> None:
    final = tmp_path / "seq" / "000001.png"
    if existing:
        files.write_sidecar(final, np.full((2, 2), 3.0), np.ones((2, 2)), np.ones((2, 2)))
        old_bytes = final.read_bytes()
    temp_names: list[str] = []

    def partial_imwrite(filename: str, img: np.ndarray, *args: object) -> bool:
        temp_names.append(Path(filename).name)
        Path(filename).write_bytes(b"\x89PNG partial")
        raise RuntimeError("disk vanished mid-write")

    monkeypatch.setattr(cv2, "imwrite", partial_imwrite)
    with pytest.raises(RuntimeError, match="mid-write"):
        files.write_sidecar(final, np.full((2, 2), 7.0), np.ones((2, 2)), np.ones((2, 2)))
    monkeypatch.undo()

    assert temp_names and temp_names[0].startswith(".000001.png.tmp")
    assert temp_names[0].endswith(".png")
    if existing:
        assert _listing(final.parent) == ["000001.png"]
        assert final.read_bytes() == old_bytes
        np.testing.assert_array_equal(files.read_sidecar(final)["disparity_mean"], 3.0)
    else:
        assert _listing(final.parent) == []


def test_atomic_write_cleans_up_on_interrupt(tmp_path: Path) -> None:
    def write(tmp: Path) -> None:
        tmp.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        files.atomic_write(tmp_path / "f.json", write)
    assert _listing(tmp_path) == []


def test_corrupt_sidecar(tmp_path: Path) -> None:
    path = tmp_path / "seq" / "000001.png"
    path.parent.mkdir()
    path.write_bytes(np.random.default_rng(5).bytes(300))
    with pytest.raises(DataError) as info:
        files.read_sidecar(path)
    assert str(path) in str(info.value)

    cv2.imwrite(str(tmp_path / "odd.png"), np.ones((4, 4), np.uint16))
    with pytest.raises(DataError, match="a multiple of 3") as info:
        files.read_sidecar(tmp_path / "odd.png")
    assert "odd.png" in str(info.value)
    cv2.imwrite(str(tmp_path / "u8.png"), np.ones((4, 4), np.uint8))
    with pytest.raises(DataError, match="16-bit"):
        files.read_sidecar(tmp_path / "u8.png")
    with pytest.raises(DataError, match="not found"):
        files.read_sidecar(tmp_path / "missing.png")


def test_read_sidecar_scale_from_parent_manifest(tmp_path: Path) -> None:
    root = tmp_path / "sidecars"
    files.write_manifest(root, {"disparity_scale": 100.0, "K": 5})
    mean = np.array([[400.0, 12.34]])  # 400 px does not fit at scale 256
    frame = files.sidecar_path(root, "seq_000/left/000001.png")
    files.write_sidecar(frame, mean, np.ones((1, 2)), np.ones((1, 2)), disparity_scale=100.0)
    np.testing.assert_allclose(files.read_sidecar(frame)["disparity_mean"], mean, atol=0.005)

    # a closer manifest wins
    files.write_manifest(root / "seq_000", {"disparity_scale": 50.0})
    np.testing.assert_allclose(files.read_sidecar(frame)["disparity_mean"], mean * 2, atol=0.01)


def test_read_sidecar_without_manifest_uses_256(tmp_path: Path) -> None:
    files.write_sidecar(tmp_path / "s.png", np.array([[12.5]]), np.array([[0.5]]), np.array([[5]]))
    assert files.read_sidecar(tmp_path / "s.png")["disparity_mean"][0, 0] == pytest.approx(12.5)


def test_sidecar_path() -> None:
    root = Path("/data/sidecars")
    assert files.sidecar_path(root, "seq_000/left/000001.jpg") == root / "seq_000/left/000001.png"
    assert files.sidecar_path(root, Path("a/0000000001.png")) == root / "a/0000000001.png"
    with pytest.raises(ValueError):
        files.sidecar_path(root, "/abs/000001.png")
    with pytest.raises(ValueError):
        files.sidecar_path(root, "../escape/000001.png")


# --------------------------------------------------------------------------- manifest and JSON


def test_manifest_round_trip(tmp_path: Path) -> None:
    content = {"K": 5, "members": [{"type": "sgbm", "seed": np.int64(3)}], "w_ref": 384}
    path = files.write_manifest(tmp_path, content)
    assert path == tmp_path / "manifest.json"
    assert "format_version" not in content  # the caller's dict is untouched
    back = files.read_manifest(tmp_path)
    assert back["format_version"] == files.SIDECAR_FORMAT_VERSION
    assert back["members"] == [{"type": "sgbm", "seed": 3}] and back["K"] == 5
    assert back["created"].endswith("+00:00")
    assert _listing(tmp_path) == ["manifest.json"]


def test_manifest_errors(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found"):
        files.read_manifest(tmp_path)
    files.write_json(tmp_path / "manifest.json", {"format_version": 99})
    with pytest.raises(DataError, match="format_version") as info:
        files.read_manifest(tmp_path)
    assert str(tmp_path / "manifest.json") in str(info.value)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(DataError, match="not valid JSON"):
        files.read_manifest(tmp_path)
    with pytest.raises(DataError, match="format_version"):
        files.write_manifest(tmp_path / "new", {"format_version": 1})
    with pytest.raises(TypeError, match="serialisable"):  # a bug, not bad input: no DataError
        files.write_json(tmp_path / "x.json", {"bad": object()})
    assert not (tmp_path / "x.json").exists()


# --------------------------------------------------------------------------- calibration

_K = np.array([[500.0, 0.0, 320.5], [0.0, 505.0, 240.25], [0.0, 0.0, 1.0]])


def _opencv_matrix(name: str, m: np.ndarray) -> str:
    data = ", ".join(repr(float(x)) for x in m.ravel())
    rows, cols = m.shape
    header = f"{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n"
    return header + f"   data: [{data}]\n"


def test_calibration_round_trip(tmp_path: Path) -> None:
    path = files.write_camera(tmp_path / "calib.yaml", _K, _K, 5.3, 640, 480)
    text = path.read_text()
    for key in ("K1", "D1", "K2", "D2", "R", "T", "P1", "P2", "Q", "baseline_mm"):
        assert f"\n{key}:" in text
    assert "!!opencv-matrix" in text
    cal = files.read_camera(path)
    assert cal == {
        "fx": 500.0,
        "fy": 505.0,
        "cx": 320.5,
        "cy": 240.25,
        "baseline_mm": pytest.approx(5.3),
        "width": 640,
        "height": 480,
    }
    assert all(type(cal[k]) is float for k in ("fx", "fy", "cx", "cy", "baseline_mm"))

    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    P2, Q, T = fs.getNode("P2").mat(), fs.getNode("Q").mat(), fs.getNode("T").mat()
    fs.release()
    assert P2[0, 3] == pytest.approx(-500.0 * 5.3)
    np.testing.assert_allclose(T.ravel(), [-5.3, 0, 0])
    # Q reprojects disparity d at pixel (u, v) to Z = fx * B / d, as OpenCV defines it
    disparity = np.full((480, 640), 20.0, np.float32)
    points = cv2.reprojectImageTo3D(disparity, Q)
    assert points[100, 200, 2] == pytest.approx(500.0 * 5.3 / 20.0, rel=1e-5)
    assert points[100, 200, 0] == pytest.approx((200 - 320.5) * 5.3 / 20.0, rel=1e-5)


def test_calibration_from_q_only(tmp_path: Path) -> None:
    Q = np.array([[1, 0, 0, -311.0], [0, 1, 0, -199.5], [0, 0, 0, 612.0], [0, 0, 1 / 4.8, 0]])
    path = tmp_path / "q.yaml"
    path.write_text("%YAML:1.0\n---\n" + _opencv_matrix("Q", Q))
    cal = files.read_camera(path)
    assert cal["fx"] == cal["fy"] == 612.0
    assert (cal["cx"], cal["cy"]) == (311.0, 199.5)
    assert cal["baseline_mm"] == pytest.approx(4.8)
    assert cal["width"] is None and cal["height"] is None


def test_calibration_from_k1_and_t(tmp_path: Path) -> None:
    path = tmp_path / "kt.yaml"
    T = np.array([[-5.0], [0.3], [0.1]])
    path.write_text(
        "%YAML:1.0\n---\nimage_width: 384\nimage_height: 192\n" + _opencv_matrix("K1", _K) + _opencv_matrix("T", T)
    )
    cal = files.read_camera(path)
    assert (cal["fx"], cal["fy"], cal["cx"], cal["cy"]) == (500.0, 505.0, 320.5, 240.25)
    assert cal["baseline_mm"] == pytest.approx(float(np.linalg.norm(T)))
    assert (cal["width"], cal["height"]) == (384, 192)


def test_calibration_errors(tmp_path: Path) -> None:
    path = tmp_path / "k_only.yaml"
    path.write_text("%YAML:1.0\n---\n" + _opencv_matrix("K1", _K))  # no baseline anywhere
    with pytest.raises(DataError) as info:
        files.read_camera(path)
    message = str(info.value)
    assert str(path) in message
    for key in ("P1", "P2", "K1", "baseline_mm", "T", "Q"):
        assert key in message

    with pytest.raises(DataError, match="not found"):
        files.read_camera(tmp_path / "missing.yaml")
    garbage = tmp_path / "garbage.yaml"
    garbage.write_bytes(b"\x00\xff: [ }")
    with pytest.raises(DataError) as info:
        files.read_camera(garbage)
    assert str(garbage) in str(info.value)

    flipped = tmp_path / "flipped.yaml"
    P2 = np.hstack([_K, [[500.0 * 5.0], [0], [0]]])  # positive P2[0,3] -> negative baseline
    flipped.write_text(
        "%YAML:1.0\n---\n" + _opencv_matrix("P1", np.hstack([_K, np.zeros((3, 1))])) + _opencv_matrix("P2", P2)
    )
    with pytest.raises(DataError, match="baseline"):
        files.read_camera(flipped)
    with pytest.raises(DataError, match="baseline_mm"):
        files.write_camera(tmp_path / "c.yaml", _K, _K, 0.0, 640, 480)
    assert not (tmp_path / "c.yaml").exists()


def test_a_killed_writes_temporary_file_is_removed_by_the_next_write(tmp_path):
    import subprocess
    import sys

    from cmde.files.atomic import HOST

    target = tmp_path / "frame.png"
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(proc.stdout)  # a process that has ended
    stale = tmp_path / f".frame.png.tmp-{HOST}-{dead}-abcd1234.png"
    alive = tmp_path / f".frame.png.tmp-{HOST}-{os.getpid()}-abcd1234.png"  # a writer still running
    other_host = tmp_path / ".frame.png.tmp-elsewhere-1-abcd1234.png"
    for f in (stale, alive, other_host):
        f.write_bytes(b"partial")
    files.write_text(target, "done")
    assert target.read_text() == "done"
    assert not stale.exists() and alive.exists() and other_host.exists()
