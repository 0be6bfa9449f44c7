"""The stabiliser fed *perfect* depth (no model) on textured planes that OpenCV moves: whatever
it changes is its own error. Camera approach and retreat, breathing, a cut, a tool moving in depth,
i.i.d. per-frame scale noise and a flash frame, each against its target."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cmde.video import Stabiliser

H, W = 192, 256


def texture(seed: int, size: int = 640) -> np.ndarray:
    """A colour texture with detail at two scales (the flow needs it), uint8 size × size × 3."""
    rng = np.random.default_rng(seed)
    layers = [cv2.GaussianBlur(rng.random((size, size, 3)).astype(np.float32), (0, 0), s) for s in (1.5, 6.0)]
    mix = layers[0] / layers[0].std() + 2 * layers[1] / layers[1].std()
    return (255 * (mix - mix.min()) / (mix.max() - mix.min())).astype(np.uint8)


def view(tex: np.ndarray, zoom: float, shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """``tex`` seen ``zoom`` times larger than at the reference depth, its centre moved by ``shift`` px."""
    c = tex.shape[0] / 2
    m = np.float32([[zoom, 0, W / 2 - zoom * (c + shift[0])], [0, zoom, H / 2 - zoom * (c + shift[1])]])
    return cv2.warpAffine(tex, m, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def plane(depths: list[float], seed: int = 0, pan: float = 0.3) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """A fronto-parallel textured plane at ``depths`` (mm, one per frame) seen by a camera that also
    pans ``pan`` px per frame: frames and their true depth maps."""
    tex, z0 = texture(seed), depths[0]
    frames = [view(tex, z0 / z, (pan * t, 0.4 * pan * t)) for t, z in enumerate(depths)]
    return frames, [np.full((H, W), z, np.float32) for z in depths]


def run(frames, depths, **options) -> list[np.ndarray]:
    stabiliser = Stabiliser(**options)
    return [stabiliser(f, d)[0] for f, d in zip(frames, depths, strict=True)]


def relative_errors(out, truth, mask=None, q: float = 95) -> np.ndarray:
    """Per frame: the ``q``-th percentile of the pixels' relative error over ``mask`` (all if None)."""
    errors = []
    for o, t in zip(out, truth, strict=True):
        keep = np.ones_like(t, bool) if mask is None else mask
        errors.append(float(np.percentile(np.abs(o[keep] - t[keep]) / t[keep], q)))
    return np.array(errors)


@pytest.mark.parametrize("end", [60.5, 100.0], ids=["approach", "retreat"])
def test_a_camera_approaching_or_retreating_keeps_its_depth_within_3_percent(end):
    depths = list(np.geomspace(80.0, end, 40))
    frames, truth = plane(depths)
    errors = relative_errors(run(frames, truth), truth)
    assert errors.max() <= 0.03, errors.round(4)


def test_breathing_stays_within_1_percent():
    depths = [80.0 + 2.0 * np.sin(2 * np.pi * t / 20) for t in range(60)]
    frames, truth = plane(depths, pan=0.0)
    errors = relative_errors(run(frames, truth), truth)
    assert errors.max() <= 0.01, errors.round(4)


def test_after_a_cut_the_new_scene_is_right_from_its_second_frame():
    first, first_truth = plane([80.0] * 20, seed=0)
    second, second_truth = plane([50.0] * 20, seed=7, pan=-0.5)
    errors = relative_errors(run(first + second, first_truth + second_truth), first_truth + second_truth)
    assert errors[21:].max() <= 0.02, errors[20:].round(4)


def test_a_tool_moving_in_depth_is_followed_within_3_frames():
    """Tissue still at 80 mm; a textured disc (the tool) at a fixed place, 40 → 30 mm over 20 frames
    (it grows as it comes closer), then still for 10."""
    tissue, tool_tex = texture(0), texture(3, size=320)
    tool_depths = list(np.linspace(40.0, 30.0, 20)) + [30.0] * 10
    frames, truth, masks = [], [], []
    for z in tool_depths:
        frame = view(tissue, 1.0)
        radius = 30.0 * 40.0 / z
        mask = np.hypot(*np.meshgrid(np.arange(W) - 90.0, np.arange(H) - 96.0)) < radius
        tool = view(tool_tex, 40.0 / z, (160 - 90 + W / 2 - 160, 160 - 96 + H / 2 - 160))
        frame[mask] = tool[mask]
        frames.append(frame)
        depth = np.full((H, W), 80.0, np.float32)
        depth[mask] = z
        truth.append(depth)
        masks.append(mask)
    out = run(frames, truth)
    core = [cv2.erode(m.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0 for m in masks]  # its edge is mixed
    tool_errors = np.array([relative_errors([o], [t], k)[0] for o, t, k in zip(out, truth, core, strict=True)])
    assert tool_errors[3:].max() <= 0.05, tool_errors.round(4)
    tissue_errors = np.array([relative_errors([o], [t], ~m)[0] for o, t, m in zip(out, truth, masks, strict=True)])
    assert tissue_errors.max() <= 0.01, tissue_errors.round(4)  # the tool does not set the tissue's scale


def test_per_frame_scale_noise_is_damped_and_the_scale_kept():
    frames, truth = plane([80.0] * 80)
    noise = 1.0 + 0.03 * np.random.default_rng(0).standard_normal(80)
    noisy = [t * np.float32(n) for t, n in zip(truth, noise, strict=True)]
    out = run(frames, noisy)
    level = np.array([np.median(o) for o in out]) / 80.0
    assert np.std(np.diff(level)) <= 0.4 * np.std(np.diff(noise)), (np.std(np.diff(level)), np.std(np.diff(noise)))
    assert abs(level[-20:].mean() - 1.0) <= 0.01, level[-20:].mean()


def test_a_flash_frame_stays_within_2_percent():
    frames, truth = plane([80.0] * 30)
    frames[15] = np.clip(frames[15].astype(np.int16) * 3 + 60, 0, 255).astype(np.uint8)
    errors = relative_errors(run(frames, truth), truth)
    assert errors.max() <= 0.02, errors.round(4)
