"""Temporal consistency: TAE and the confidence change on hand-built sequences, the
correspondences against the generator's geometry, flicker without ground truth, and the
stabiliser's causality."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmde import files
from cmde.metrics.temporal import (
    ConfidenceTemporalChange,
    TemporalAlignmentError,
    confidence_change,
    correspondences,
    temporal_alignment_error,
)
from cmde.synth import ARTIFACT_BITS, SynthConfig, generate, tissue_motions
from cmde.video import FlowEstimator, Stabiliser, flicker

H, W = 48, 64
K = torch.tensor([[80.0, 0, (W - 1) / 2], [0, 80.0, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)


def ramp(n: int = 3) -> torch.Tensor:
    """True depth: a slanted plane, 40…72 mm across the image, the same in every frame."""
    return (40 + 32 * torch.linspace(0, 1, W, dtype=torch.float64)).expand(n, H, W).clone()


def still(n: int) -> torch.Tensor:
    return torch.eye(4, dtype=torch.float64).expand(n - 1, 4, 4)


def everywhere(n: int) -> torch.Tensor:
    return torch.ones(n, H, W, dtype=torch.bool)


def test_a_static_scene_and_a_constant_prediction_give_zero():
    z = ramp()
    assert float(temporal_alignment_error(2.0 * z, z, K, still(3), everywhere(3))) == pytest.approx(0, abs=1e-9)
    assert (
        float(confidence_change(torch.full((3, H, W), 0.4, dtype=torch.float64), z, K, still(3), everywhere(3))) == 0.0
    )


def test_a_scale_jump_gives_the_hand_computed_value():
    z = ramp(2)
    pred = torch.stack([z[0], 1.5 * z[1]])  # the second frame 50 % farther
    # by hand (numpy): one least-squares scale and shift of 1/pred onto 1/z over both frames
    g, p = z.numpy().reshape(2, -1), pred.numpy().reshape(2, -1)
    a = np.stack([1 / p.ravel(), np.ones(p.size)], axis=1)
    s, b = np.linalg.lstsq(a, 1 / g.ravel(), rcond=None)[0]
    d0, d1 = 1 / (s / p[0] + b), 1 / (s / p[1] + b)
    expected = 100 * (np.mean(np.abs(d1 - d0) / d1) + np.mean(np.abs(d0 - d1) / d0)) / 2
    assert expected > 5
    assert float(temporal_alignment_error(pred, z, K, still(2), everywhere(2))) == pytest.approx(expected, rel=1e-9)


def test_a_moving_plane_predicted_exactly_gives_zero_and_masked_pixels_do_not_count():
    n = 3
    motion = torch.eye(4, dtype=torch.float64).expand(n - 1, 4, 4).clone()
    motion[:, 2, 3] = 4.0  # the tissue 4 mm farther each frame: a fronto-parallel plane
    z = torch.stack([torch.full((H, W), 50.0 + 4 * t, dtype=torch.float64) for t in range(n)])
    assert float(temporal_alignment_error(z, z, K, motion, everywhere(n))) == pytest.approx(0, abs=1e-9)
    wrong = z.clone()
    wrong[1, :, :10] = 90.0  # a wrong strip …
    masks = everywhere(n)
    masks[1, :, :12] = False  # … that the mask excludes (and what projects onto it)
    assert float(temporal_alignment_error(wrong, z, K, motion, masks)) < 0.5
    assert float(temporal_alignment_error(wrong, z, K, motion, everywhere(n))) > 1


def test_metric_classes_average_sequences():
    z = ramp(2)
    tae, change = TemporalAlignmentError(), ConfidenceTemporalChange()
    tae.update(z, z, K, still(2), everywhere(2))
    tae.update(torch.stack([z[0], 1.5 * z[1]]), z, K, still(2), everywhere(2))
    assert float(tae.compute()) == pytest.approx(
        float(temporal_alignment_error(torch.stack([z[0], 1.5 * z[1]]), z, K, still(2), everywhere(2))) / 2
    )
    confidence = torch.stack([torch.full((H, W), 0.2), torch.full((H, W), 0.5)]).double()
    change.update(confidence, z, K, still(2), everywhere(2))
    assert float(change.compute()) == pytest.approx(0.3)


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory):
    return generate(
        tmp_path_factory.mktemp("bench") / "b",
        SynthConfig(sequences=1, frames=4, width=96, height=80, seed=0, val_sequences=0, test_sequences=1),
    )


def test_correspondences_follow_the_generators_geometry(benchmark):
    """Tissue pixels moved by the recorded motion land where the next frame's true depth says
    they are (to 1e-4 at the 99th percentile, sampled at the exact sub-pixel position); ignoring
    the motion is off by 20× more."""
    seq = benchmark / "seq_000"
    motions = torch.from_numpy(tissue_motions(benchmark, "seq_000"))
    cal = files.read_camera(seq / "calibration.yaml")
    k = torch.tensor([[cal["fx"], 0, cal["cx"]], [0, cal["fy"], cal["cy"]], [0, 0, 1]], dtype=torch.float64)
    assert motions.shape == (3, 4, 4) and torch.equal(
        motions[:, :3, :3], torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
    )
    import cv2

    for t in range(3):
        z0, z1 = (files.read_depth(seq / "gt_depth" / f"{i:06d}.tiff") for i in (t, t + 1))
        tissue0, tissue1 = (
            (files.read_mask(seq / "masks" / "left" / f"{i:06d}.png") & ARTIFACT_BITS["instrument"]) == 0
            for i in (t, t + 1)
        )
        errors = []
        for motion in (motions[t], torch.eye(4, dtype=torch.float64)):
            _, rows, cols, z = correspondences(
                torch.from_numpy(z0).double(), k, motion, torch.from_numpy(tissue0 & (z0 > 0)), rounded=False
            )
            rows, cols = rows.numpy().astype(np.float32)[None], cols.numpy().astype(np.float32)[None]
            there = cv2.remap(z1, cols, rows, cv2.INTER_LINEAR)[0]
            inside = cv2.remap((tissue1 & (z1 > 0)).astype(np.float32), cols, rows, cv2.INTER_LINEAR)[0] == 1
            errors.append(np.quantile(np.abs(there - z.numpy())[inside] / there[inside], 0.99))
        assert errors[0] < 1e-4 and errors[1] > 20 * errors[0]


def textured(h: int = 96, w: int = 128, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    import cv2

    noise = cv2.GaussianBlur(rng.random((h + 40, w + 40)).astype(np.float32), (0, 0), 2.0)
    noise = (255 * (noise - noise.min()) / (noise.max() - noise.min())).astype(np.uint8)
    return np.repeat(noise[..., None], 3, axis=2)


def test_flicker_of_a_still_video_is_zero_and_of_a_followed_shift_near_zero():
    big = textured()
    frames = [big[20:116, 20:148], big[20:116, 22:150]]  # the second frame: the scene 2 px to the left
    depth = 40 + big[..., 0].astype(np.float32) / 8
    flow = FlowEstimator()(frames[0][..., 0], frames[0][..., 0])
    assert flicker(depth[20:116, 20:148], depth[20:116, 20:148], flow) == 0.0
    flow = FlowEstimator()(frames[0][..., 0], frames[1][..., 0])
    assert flow.consistent.mean() > 0.8
    followed = flicker(depth[20:116, 22:150], depth[20:116, 20:148], flow)
    unfollowed = flicker(depth[20:116, 22:150], depth[20:116, 20:148] * 1.03, flow)  # a 3 % scale jump
    assert followed < 0.2 and 2.5 < unfollowed < 3.5, (followed, unfollowed)


def test_the_stabiliser_is_causal_and_passes_the_first_frame_through():
    big = textured()
    rgb = [big[20:116, 20 + s : 148 + s] for s in (0, 1, 2, 3)]
    rng = np.random.default_rng(1)
    depth = [40 + 5 * rng.random((96, 128)).astype(np.float32) for _ in rgb]
    confidence = [rng.random((96, 128)).astype(np.float32) for _ in rgb]

    def run(frames, depths, confidences):
        stabiliser = Stabiliser()
        return [stabiliser(f, d, c)[:2] for f, d, c in zip(frames, depths, confidences, strict=True)]

    out = run(rgb, depth, confidence)
    np.testing.assert_array_equal(out[0][0], depth[0])
    np.testing.assert_array_equal(out[0][1], confidence[0])
    changed = run(rgb[:2] + rgb[2:][::-1], depth[:2] + [d + 10 for d in depth[2:]], confidence)  # frames > 1 differ
    for t in range(2):
        np.testing.assert_array_equal(changed[t][0], out[t][0])
    assert not np.array_equal(changed[2][0], out[2][0])
    assert np.abs(out[1][0] - depth[1]).max() > 0  # the second frame borrows from the first


def test_video_metrics_of_a_model_on_the_benchmark(benchmark):
    from cmde.metrics.registry import ENTRIES
    from cmde.models import DepthAnything, Predictor
    from cmde.training.sequences import stabilised_key, video_metrics

    torch.manual_seed(0)
    model = Predictor(DepthAnything("tiny", confidence_head=True).eval(), True, None, torch.device("cpu"), "tiny")
    result = video_metrics(model, benchmark, "test")
    keys = {"tae", "flicker", "scale_drift", "video/true/are", "video/true/delta1", "video/true/are_sequence"}
    keys |= {"video/true/are_unaligned", "ch/temporal_change"}
    assert set(result) == keys | {stabilised_key(k) for k in keys} | {"stabilised/scale_vs_raw"}
    assert set(result) <= set(ENTRIES)  # every one is in the registry
    assert all(np.isfinite(v) and v >= 0 for v in result.values()), result
    assert result["stabilised/flicker"] <= result["flicker"]  # fused along the flow it is measured along


def test_a_frame_the_flow_cannot_follow_does_not_shift_the_scale():
    """A flash (an unrelated frame) with a wrong prediction: it restarts the state, and the frames
    after it keep the sequence's scale."""
    big = textured()
    frames = (
        [big[20:116, 20 + s : 148 + s] for s in range(3)]
        + [textured(seed=5)[:96, :128]]
        + [big[20:116, 23 + s : 151 + s] for s in range(3)]
    )
    depth = [np.full((96, 128), 50.0, np.float32) for _ in frames]
    depth[3] = np.full((96, 128), 80.0, np.float32)
    stabiliser = Stabiliser(memory=0.9)
    out = [stabiliser(f, d, None)[0] for f, d in zip(frames, depth, strict=True)]
    for t in (4, 5, 6):
        assert abs(float(np.median(out[t])) - 50.0) < 0.5, t
