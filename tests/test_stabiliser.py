"""The stabiliser fed *perfect* depth (no model) on textured planes that OpenCV moves: whatever
it changes is its own error. Camera approach and retreat, breathing, a cut (to another depth and
to the same one), a tool moving in depth, i.i.d. per-frame scale noise, a flash frame and partial
flashes the flow mostly loses, each against its target; and the depth change that ``zoom="depth"``
fits to the flow."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from cmde.video import FlowEstimator, Stabiliser, grey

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


def test_a_cut_to_a_scene_at_the_same_depth_is_detected_without_an_offset():
    """The new scene's median depth is the old one's, so its offset does not jump: the flow's
    global motion alone (module docstring of cmde.video.stabiliser, step 5) tells the cut."""
    first, first_truth = plane([80.0] * 20, seed=0)
    second, _ = plane([80.0] * 20, seed=7, pan=0.0)
    ramp = np.tile(np.linspace(60.0, 100.0, W, dtype=np.float32), (H, 1))  # median 80 mm
    truth = first_truth + [ramp.copy() for _ in second]
    errors = relative_errors(run(first + second, truth), truth)
    assert errors[21:].max() <= 0.02, errors[20:].round(4)


def test_frames_the_flow_mostly_loses_are_fused_through():
    """Every other frame of 30–39 is over-exposed on its left 80 % (a specular flood): the flow
    follows under 5 % of those pairs' pixels, but what it follows moves with the camera, so they
    are fused (with 3 % per-frame scale noise: damped), not passed through as a cut's would be —
    all but the two pairs in which it follows no pixel at all."""
    frames, truth = plane([80.0] * 60)
    for t in range(30, 40, 2):
        frames[t][:, : int(0.8 * W)] = np.clip(frames[t][:, : int(0.8 * W)].astype(np.int16) * 3 + 60, 0, 255)
    noise = 1.0 + 0.03 * np.random.default_rng(0).standard_normal(60)
    noisy = [t * np.float32(n) for t, n in zip(truth, noise, strict=True)]
    out = run(frames, noisy)
    passed = [t for t in range(30, 41) if np.allclose(out[t], noisy[t])]
    assert len(passed) <= 2, passed
    level = np.array([np.median(o) for o in out]) / 80.0
    assert np.std(np.diff(level[29:42])) <= 0.4 * np.std(np.diff(noise[29:42]))
    errors = relative_errors(run(frames, truth), truth)
    assert errors.max() <= 0.02, errors.round(4)


@pytest.mark.parametrize("end", [79.2, 80.8], ids=["closer", "farther"])
def test_the_depth_change_from_the_flow_and_the_previous_depth_is_the_cameras(end):
    """A plane at 80 mm that the camera approaches or leaves by 1 % (and pans across): the depth
    change fitted to the flow and the previous depth (``zoom="depth"``) is the true ratio on every
    pixel to 0.1 % (the flow's own error at a 1 % zoom: 0.07 %)."""
    frames, _ = plane([80.0, end])
    flow = FlowEstimator()(grey(frames[0]), grey(frames[1]))
    previous = np.full((H, W), np.log(80.0), np.float32)
    change = flow.depth_change(previous, flow.consistent & flow.similarity[1])
    inside = change[20:-20, 20:-20]
    assert np.abs(inside - np.log(end / 80.0)).max() <= 0.001, (inside.min(), inside.max(), np.log(end / 80.0))
