"""Deforming tissue (:mod:`cmde.synth.deform`, ``benchmark=deforming``): the true forward flow
carries frame t's texture onto frame t + 1's to well under half a pixel where the tissue moves
non-rigidly; with the tissue rigid it is the rigid motion's own flow; breathing, pulse and push
have the amplitudes and rates they are given; the rigid benchmarks are not changed by it."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from cmde import files
from cmde.config.runner import compose
from cmde.files.flow import read_flow
from cmde.metrics import FlowEPE, flow_epe, temporal_alignment_error
from cmde.metrics.temporal import correspondences
from cmde.synth import SynthConfig, generate, tissue_motions
from cmde.synth.deform import PUSH_SIGMA_MM, Deformation
from cmde.synth.motion import forward_flow
from cmde.synth.render import ARTIFACTS, Renderer
from cmde.synth.scene import sample_sequence
from cmde.training.sequences import read_sequence
from cmde.video import FlowEstimator

OFF = dict.fromkeys(ARTIFACTS, False)
DEFORMING = Deformation(
    breathing_mm=(1.0, 3.0), breathing_hz=(0.2, 0.3), pulse_mm=(0.2, 0.5), pulse_hz=(1.0, 1.5), push_mm=(1.0, 3.0)
)


def grey(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)


def chained(renderer: Renderer, first: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The true flow from frame ``first`` to ``first + steps``: the forward flows composed."""
    total, valid = forward_flow(renderer, first)
    h, w = valid.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    for t in range(first + 1, first + steps):
        flow, ok = forward_flow(renderer, t)
        at_x, at_y = xs + total[..., 0], ys + total[..., 1]
        total = total + cv2.remap(flow, at_x, at_y, cv2.INTER_LINEAR)
        valid &= cv2.remap(ok.astype(np.uint8), at_x, at_y, cv2.INTER_NEAREST, borderValue=0) > 0
    return total, valid


def test_the_true_flow_carries_each_textured_patch_onto_a_later_frame_within_half_a_pixel():
    """Eight frames' flows composed (the tissue moves 2–4 px, its non-rigid part up to 1 px): the
    texture of frame t lies where the flow says in frame t + 8, found by a photometric search."""
    renderer = Renderer(sample_sequence(4, 0, 320, 256, deformation=DEFORMING), supersample=2)
    rigid = Renderer(sample_sequence(4, 0, 320, 256), supersample=2)
    first, steps = 22, 8
    flow, valid = chained(renderer, first, steps)
    rigid_flow, rigid_valid = chained(rigid, first, steps)
    both = valid & rigid_valid
    assert np.percentile(np.linalg.norm(flow - rigid_flow, axis=-1)[both], 99) > 0.5  # not the rigid motion
    a, b = grey(renderer.render(first, OFF).left), grey(renderer.render(first + steps, OFF).left)
    h, w = valid.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    texture = cv2.GaussianBlur(np.abs(cv2.Laplacian(a, cv2.CV_32F)), (0, 0), 6)
    texture[~(cv2.erode(valid.astype(np.uint8), np.ones((25, 25), np.uint8)) > 0)] = 0
    for _ in range(4):  # the four most textured 24 × 24 patches, apart
        y, x = np.unravel_index(np.argmax(texture), texture.shape)
        patch = (slice(y - 12, y + 12), slice(x - 12, x + 12))
        texture[max(0, y - 40) : y + 40, max(0, x - 40) : x + 40] = 0
        assert np.linalg.norm(flow[patch], axis=-1).min() > 1.0  # no motion would be found wrong
        to_x, to_y, errors = (xs + flow[..., 0])[patch], (ys + flow[..., 1])[patch], {}
        for ox in np.arange(-1.5, 1.51, 0.1):
            for oy in np.arange(-1.5, 1.51, 0.1):  # where in frame t + 8 the patch is seen best
                seen = cv2.remap(b, (to_x + ox).astype(np.float32), (to_y + oy).astype(np.float32), cv2.INTER_CUBIC)
                errors[(ox, oy)] = float(np.mean((seen - a[patch]) ** 2))
        best = min(errors, key=errors.get)
        assert np.hypot(*best) <= 0.5, ((y, x), best)


def test_with_the_tissue_rigid_the_true_flow_is_the_rigid_motions_flow(tmp_path):
    root = generate(tmp_path / "b", SynthConfig(sequences=1, frames=3, width=96, height=80, seed=1, gt_flow=True))
    (seq,) = sorted(root.glob("seq_*"))
    motion = tissue_motions(root, seq.name)[0]
    K = files.read_intrinsics(seq / "calibration.yaml")
    depth = files.read_depth(seq / "gt_depth" / "000000.tiff")
    flow, valid = read_flow(seq / "gt_flow" / "000000.png")
    assert sorted(p.name for p in (seq / "gt_flow").iterdir()) == ["000000.png", "000001.png"]  # none from the last
    ys, xs = np.mgrid[0:80, 0:96].astype(np.float64)
    x, y = (xs - K["cx"]) / K["fx"] * depth, (ys - K["cy"]) / K["fy"] * depth
    mx, my, mz = np.moveaxis(np.stack([x, y, depth], -1) + motion[:3, 3], -1, 0)
    expected = np.stack([K["fx"] * mx / mz + K["cx"] - xs, K["fy"] * my / mz + K["cy"] - ys], -1)
    assert valid.mean() > 0.5
    np.testing.assert_allclose(flow[valid], expected[valid], atol=1 / 64 + 1e-3)  # the PNG's 1/64 px


def test_breathing_pulse_and_push_have_the_amplitudes_and_rates_they_are_given():
    seq = sample_sequence(4, 0, 192, 160, deformation=DEFORMING)
    field = seq.deformation
    amp, freq, _, (cu, cv), _ = field.breathing
    assert 1.0 <= amp <= 3.0 and 0.2 <= freq <= 0.3
    frames = np.arange(0, int(round(2 * 25 / freq)))  # two breaths at 25 frames/s
    breathing = dataclasses.replace(field, pulses=[])
    rise = np.array([-breathing.displacement(int(t), np.float32([cu]), np.float32([cv]))[2][0] for t in frames])
    assert np.ptp(rise) == pytest.approx(2 * amp, rel=0.01)
    spectrum = np.abs(np.fft.rfft(rise - rise.mean()))
    assert np.fft.rfftfreq(len(frames), 1 / 25)[np.argmax(spectrum)] == pytest.approx(freq, rel=0.1)
    for a, f, *_ in field.pulses:
        assert 0.2 <= a <= 0.5 and 1.0 <= f <= 1.5
    depth, period, _ = field.push
    assert 1.0 <= depth <= 3.0 and 2.0 <= period <= 4.0
    pressing = max(range(100), key=field.contact)  # the frame it presses hardest
    state = seq.state(pressing)
    tip = state.instruments[0].tip
    u, v = state.displacement.keywords["tip"]
    pushed = state.displacement(np.float32([u]), np.float32([v]))[2][0]
    free = field.displacement(pressing, np.float32([u]), np.float32([v]))[2][0]
    assert pushed - free == pytest.approx(depth * field.contact(pressing), rel=1e-4) and field.contact(pressing) > 0.99
    surface = seq.tissue.sample(seq.tissue.height, np.float32([u]), np.float32([v]))[0] + state.shift[2] + pushed
    assert tip[2] + state.instruments[0].radius == pytest.approx(surface, abs=1e-3)  # its tip on the pressed surface
    far = (np.float32([u + 4 * PUSH_SIGMA_MM]), np.float32([v]))  # 4 σ away: the push is local
    assert field.displacement(pressing, *far, tip=(u, v))[2][0] - field.displacement(pressing, *far)[2][0] < 1e-3


def test_benchmark_deforming_composes(tmp_path):
    def benchmark(*overrides: str) -> SynthConfig:
        return SynthConfig.from_dict(OmegaConf.to_container(compose("train", list(overrides)).data.prepare.benchmark))

    deforming = benchmark("benchmark=deforming")
    assert deforming.gt_flow and deforming.deform.on and deforming.deform.breathing_mm == (1.0, 3.0)
    assert not benchmark().deform.on and not benchmark().gt_flow


def test_the_temporal_metrics_follow_deforming_tissue_point_by_point(tmp_path):
    """Each tissue point moved by its true displacement lands where the next frame's true depth
    says, to 1e-4; moved by the rigid shift alone, as if the tissue were rigid, it misses by far
    more, and TAE, which the true motion drives, scores the truth better with the true motion."""
    root = generate(tmp_path / "b", SynthConfig(sequences=1, frames=4, width=96, height=80, seed=2, deform=DEFORMING))
    motions = torch.from_numpy(tissue_motions(root, "seq_000"))
    assert motions.shape == (3, 2, 80, 96, 3) and 0.5 < float(torch.isfinite(motions[..., 0]).double().mean()) < 1
    _, depth, masks, K = read_sequence(root, "seq_000")
    truth = depth.double()
    as_rigid = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    as_rigid[:, :3, 3] = torch.from_numpy(np.nanmedian(motions[:, 0].numpy(), axis=(1, 2)))
    misses = {}
    for name, motion in (("true", motions[1, 0]), ("rigid", as_rigid[1])):
        _, rows, cols, z = correspondences(truth[1], K, motion, masks[1], rounded=False)
        seen = cv2.remap(
            truth[2].numpy().astype(np.float32),
            cols.numpy()[None].astype(np.float32),
            rows.numpy()[None].astype(np.float32),
            cv2.INTER_LINEAR,
        )[0]
        misses[name] = np.abs(seen - z.numpy()) / z.numpy()
    assert np.median(misses["true"]) < 1e-5 and np.percentile(misses["true"], 95) < 1e-4
    assert np.median(misses["rigid"]) > 20 * np.median(misses["true"])
    assert temporal_alignment_error(truth, truth, K, motions, masks) < temporal_alignment_error(
        truth, truth, K, as_rigid, masks
    )


def test_the_stabilisers_flow_is_scored_against_the_true_flow(tmp_path):
    root = generate(
        tmp_path / "b",
        SynthConfig(sequences=1, frames=3, width=160, height=128, seed=5, deform=DEFORMING, gt_flow=True),
    )
    seq = root / "seq_000"
    frames = [grey(files.read_image(seq / "left" / f"{t:06d}.png")).astype(np.uint8) for t in range(3)]
    metric, estimator = FlowEPE(), FlowEstimator()
    for t in range(2):
        true, valid = (torch.from_numpy(a) for a in read_flow(seq / "gt_flow" / f"{t:06d}.png"))
        flow = estimator(frames[t], frames[t + 1])
        found = flow_epe(torch.from_numpy(flow.map_x), torch.from_numpy(flow.map_y), true, valid)
        ys, xs = torch.meshgrid(torch.arange(128.0), torch.arange(160.0), indexing="ij")
        still = flow_epe(xs, ys, true, valid)  # no motion at all
        assert float(found["epe"]) < 0.5 * float(still["epe"]) and float(still["epe"]) > 0.2
        metric.update(torch.from_numpy(flow.map_x), torch.from_numpy(flow.map_y), true, valid)
    assert 0 < float(metric.compute()["epe"]) < 1.0 and 0 <= float(metric.compute()["outliers"]) < 0.2
