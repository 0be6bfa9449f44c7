"""Metrics: hand-computed ARE/δ1/MAE/Acc@2mm, batch-wise accumulation equals one shot."""

from __future__ import annotations

import pytest
import torch

from cmde.metrics import DepthErrors, KeypointErrors, RegionDepthErrors, depth_errors, keypoint_errors, region_errors


def test_are_delta1_hand_computed_median_scaling():
    # image 1: prediction 2× the label except one pixel → after median scaling that pixel is 1.5× off
    y1 = torch.tensor([[[10.0, 20.0], [30.0, 40.0]]])
    p1 = y1 * 2.0
    p1[0, 0, 0] = 30.0  # 1.5 × 10 after dividing by 2
    # image 2: exact up to scale
    y2 = torch.tensor([[[50.0, 60.0], [70.0, 0.0]]])  # one invalid pixel (0)
    p2 = y2 * 0.5 + torch.tensor([[[0.0, 0.0], [0.0, 99.0]]])
    pred, target = torch.stack([p1, p2]), torch.stack([y1, y2])
    # median(y1) = 25, median(p1) = 50 (30, 40, 60, 80 → 50): scale 0.5 → 15, 20, 30, 40
    are1 = (5 / 10) / 4
    d1_1 = 3 / 4  # 15/10 = 1.5 fails
    are2, d1_2 = 0.0, 1.0
    out = depth_errors(pred, target, 1.0, 150.0)
    assert out["are"].item() == pytest.approx((are1 + are2) / 2, rel=1e-6)
    assert out["delta1"].item() == pytest.approx((d1_1 + d1_2) / 2, rel=1e-6)


def test_alignment_options_and_range():
    y = torch.tensor([[[[10.0, 20.0, 30.0, 200.0]]]])  # 200 is outside (1, 150)
    p = 2 * y + 5
    assert depth_errors(p, y, 1.0, 150.0, "scale_shift")["are"].item() == pytest.approx(0.0, abs=1e-5)
    assert depth_errors(p, y, 1.0, 150.0, "median")["are"].item() > 0.01
    none = depth_errors(p, y, 1.0, 150.0, "none")["are"].item()
    assert none == pytest.approx(((25 - 10) / 10 + (45 - 20) / 20 + (65 - 30) / 30) / 3, rel=1e-5)
    with pytest.raises(ValueError, match="alignment"):
        DepthErrors(alignment="mean")


def test_keypoints_hand_computed_bilinear():
    pred = torch.tensor([[[[10.0, 20.0], [30.0, 40.0]]]])
    kp = torch.tensor([[[0.5, 0.5, 26.0], [1.0, 0.0, 19.0], [float("nan")] * 3]])  # centre → 25; (1, 0) → 20
    out = keypoint_errors(pred, kp)
    assert out["kp_mae"].item() == pytest.approx(1.0, rel=1e-6)
    assert out["kp_acc2mm"].item() == pytest.approx(1.0)
    kp[0, 1, 2] = 23.0  # now 3 mm off
    out = keypoint_errors(pred, kp)
    assert out["kp_mae"].item() == pytest.approx(2.0, rel=1e-6)
    assert out["kp_acc2mm"].item() == pytest.approx(0.5)


def test_batchwise_accumulation_equals_one_shot():
    g = torch.Generator().manual_seed(0)
    target = 20 + 100 * torch.rand(6, 1, 8, 10, generator=g)
    target[target > 110] = 0
    pred = target * (1 + 0.3 * torch.rand(6, 1, 8, 10, generator=g)) + 1
    kp = torch.cat([torch.rand(6, 3, 2, generator=g) * 7, 20 + 100 * torch.rand(6, 3, 1, generator=g)], dim=-1)
    kp[1, 2] = float("nan")
    depth, keypoints = DepthErrors(1.0, 150.0), KeypointErrors()
    for i in range(0, 6, 2):
        depth.update(pred[i : i + 2], target[i : i + 2])
        keypoints.update(pred[i : i + 2], kp[i : i + 2])
    for k, v in depth_errors(pred, target, 1.0, 150.0).items():
        assert depth.compute()[k].item() == pytest.approx(v.item(), rel=1e-6)
    for k, v in keypoint_errors(pred, kp).items():
        assert keypoints.compute()[k].item() == pytest.approx(v.item(), rel=1e-6)


def test_prediction_is_resized_to_the_label():
    y = torch.full((1, 1, 4, 6), 50.0)
    p = torch.full((1, 1, 2, 3), 100.0)
    assert depth_errors(p, y, 1.0, 150.0)["are"].item() == pytest.approx(0.0, abs=1e-6)


def test_image_without_valid_pixels_is_skipped():
    y = torch.zeros(2, 1, 3, 3)
    y[1] = 40.0
    p = torch.full_like(y, 40.0)
    m = DepthErrors(1.0, 150.0)
    m.update(p, y)
    assert m.images.item() == 1
    assert m.compute()["delta1"].item() == 1.0


def test_stage_metrics_report_what_the_batches_had():
    """The module's metric collections: each reference is computed only where batches had it,
    the ensemble's P_c only for samples whose ``ensemble`` flag is set, and a reset forgets."""
    from cmde.metrics import calibration_error
    from cmde.training.stage_metrics import StageMetrics

    g = torch.Generator().manual_seed(0)
    label = torch.rand(2, 1, 12, 16, generator=g) * 100 + 20
    pred = label * (1 + 0.1 * torch.randn(2, 1, 12, 16, generator=g))
    plain = {
        "depth": label,
        "valid": label > 0,
        "confidence": torch.ones_like(label),
        "ensemble": torch.tensor([False, False]),
    }
    metrics = StageMetrics("val", 1.0, 200.0, "median")
    metrics.update({"depth": pred}, plain)
    values = metrics.compute()
    assert set(values) == {"val/are", "val/delta1"}
    assert values["val/are"].item() == pytest.approx(depth_errors(pred, label, 1.0, 200.0)["are"].item(), rel=1e-6)

    metrics.reset()
    assert metrics.compute() == {}
    truth = label * (1 + 0.05 * torch.randn(2, 1, 12, 16, generator=g))
    p_c = torch.rand(2, 1, 12, 16, generator=g)
    full = plain | {
        "eval_depth": truth,
        "keypoints": torch.tensor([[[3.0, 4.0, 50.0]], [[5.0, 6.0, 60.0]]]),
        "confidence": p_c,
        "ensemble": torch.tensor([True, False]),
    }
    metrics.update({"depth": pred, "confidence": torch.rand(2, 1, 12, 16, generator=g)}, full)
    values = metrics.compute()
    for key in (
        "val/are",
        "val/true/are",
        "val/kp_mae",
        "val/kp_acc2mm",
        "val/ch/ause_abs_rel",
        "val/ch/ece",
        "val/ch/spearman",
        "val/ensemble/aurg_rmse",
        "val/ensemble/ece",
        "val/ensemble/spearman",
    ):
        assert key in values and values[key].ndim == 0, key
    arrays = {k.split("/")[-1] for k, v in values.items() if v.ndim > 0}  # kept for curves.json, not logged
    assert {"bin_accuracy", "bin_count", "curve_abs_rel", "oracle_abs_rel", "fraction_removed"} <= arrays
    assert all(k.startswith(("bin_", "curve_", "oracle_", "fraction_")) for k in arrays)
    # the ensemble's P_c is judged on the flagged sample only
    alone = calibration_error(label[:1], truth[:1], p_c[:1], min_depth=1.0, max_depth=200.0)["ece"]
    assert values["val/ensemble/ece"].item() == pytest.approx(alone.item(), rel=1e-6)


def test_confidence_rankings_per_region_and_the_frame_s_p_c_against_the_model_s_error():
    """``<stage>/ch/<area>/…`` is the ranking of the head's logits on that area's pixels alone;
    ``<stage>/pc/…`` ranks the frame's P_c against the model's error on the flagged sample's labels."""
    from cmde.data.sample import REGION_BITS
    from cmde.training.stage_metrics import StageMetrics, confidence_ranking

    g = torch.Generator().manual_seed(2)
    truth = torch.rand(2, 1, 12, 16, generator=g) * 100 + 20
    label = truth * (1 + 0.05 * torch.randn(2, 1, 12, 16, generator=g))
    pred = truth * (1 + 0.1 * torch.randn(2, 1, 12, 16, generator=g))
    regions = torch.zeros(2, 1, 12, 16, dtype=torch.int16)
    regions[:, :, :5] = REGION_BITS["smoke"]
    regions[:, :, 5:7] = REGION_BITS["fluid"] | REGION_BITS["smoke"]
    p_c, logits = torch.rand(2, 1, 12, 16, generator=g), torch.randn(2, 1, 12, 16, generator=g)
    batch = {
        "depth": label,
        "valid": label > 0,
        "eval_depth": truth,
        "regions": regions,
        "confidence": p_c,
        "ensemble": torch.tensor([True, False]),
    }
    metrics = StageMetrics("test", 1.0, 200.0, "none")
    metrics.update({"depth": pred, "confidence": torch.sigmoid(logits), "confidence_logits": logits}, batch)
    values = metrics.compute()
    for area, inside in (
        ("smoke", regions > 0),
        ("fluid", (regions & REGION_BITS["fluid"]) > 0),
        ("clean", regions == 0),
    ):
        alone = confidence_ranking(1.0, 200.0, "none", "")
        alone.update(pred, truth, logits, inside)
        for key, value in alone.compute().items():
            if value.ndim == 0:
                assert values[f"test/ch/{area}/{key}"].item() == pytest.approx(value.item(), rel=1e-6), (area, key)
    assert "test/ch/specular/aurg_abs_rel" not in values  # an area the batch lacks
    alone = confidence_ranking(1.0, 200.0, "none", "")
    alone.update(pred[:1], truth[:1], p_c[:1])
    assert values["test/pc/aurg_abs_rel"].item() == pytest.approx(alone.compute()["aurg_abs_rel"].item(), rel=1e-6)


def _stage_batches():
    g = torch.Generator().manual_seed(1)
    label = torch.rand(2, 1, 10, 12, generator=g) * 100 + 20
    pred = label * (1 + 0.1 * torch.randn(2, 1, 10, 12, generator=g))
    base = {
        "depth": label,
        "valid": label > 0,
        "confidence": torch.ones_like(label),
        "ensemble": torch.tensor([False, False]),
    }
    with_keypoints = base | {"keypoints": torch.tensor([[[3.0, 4.0, 50.0]], [[5.0, 6.0, 60.0]]])}
    return [({"depth": pred}, with_keypoints), ({"depth": pred * 1.1}, base)]


def _ddp_worker(rank: int, init: str, out: str) -> None:
    import torch.distributed as dist

    from cmde.training.stage_metrics import StageMetrics

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    metrics = StageMetrics("val", 1.0, 200.0, "median")
    metrics.update(*_stage_batches()[rank])  # only rank 0's shard has keypoints
    torch.save({k: v.item() for k, v in metrics.compute().items()}, f"{out}.{rank}")
    dist.destroy_process_group()


@pytest.mark.slow  # 19 s: two processes; with the other DDP tests
@pytest.mark.timeout(180)  # a regression hangs in the reduction: fail instead
def test_stage_metrics_under_ddp_when_one_shard_lacks_a_reference(tmp_path):
    """Rank 1 never sees keypoints: it must still take part in their reduction (no hang), and
    both ranks report what one process reports on both shards."""
    import torch.multiprocessing as mp

    from cmde.training.stage_metrics import StageMetrics

    mp.start_processes(
        _ddp_worker,
        args=(f"file://{tmp_path / 'init'}", str(tmp_path / "out")),
        nprocs=2,
        start_method="spawn",
        join=True,
    )
    single = StageMetrics("val", 1.0, 200.0, "median")
    for out, batch in _stage_batches():
        single.update(out, batch)
    expected = {k: v.item() for k, v in single.compute().items()}
    assert {"val/are", "val/kp_mae"} <= set(expected)
    for rank in (0, 1):
        got = torch.load(tmp_path / f"out.{rank}")
        assert got.keys() == expected.keys()
        for key in expected:
            assert got[key] == pytest.approx(expected[key], abs=1e-6), key


# --------------------------------------------------------------------------- per-region errors
def _region_case(seed: int = 3):
    g = torch.Generator().manual_seed(seed)
    y = 20 + 100 * torch.rand(3, 1, 10, 12, generator=g)
    y[0, 0, :2] = 0.0  # invalid label pixels
    p = y * (1.4 + 0.3 * torch.randn(3, 1, 10, 12, generator=g)).clamp(0.5, 3.0)
    masks = torch.randint(0, 8, (3, 1, 10, 12), generator=g, dtype=torch.int16)  # bits 0–2 of 3 names
    masks[1] &= 0b011  # image 1 shows no region 2
    masks[2] = -1  # image 2 has no mask
    return p, y, masks


def test_region_errors_equal_an_independent_numpy_computation():
    import numpy as np

    p, y, masks = _region_case()
    out = region_errors(p, y, masks, ("smoke", "glare", "blur"), 1.0, 150.0)
    expected = {}
    for name, select in [
        ("smoke", lambda m: m & 1 > 0),
        ("glare", lambda m: m & 2 > 0),
        ("blur", lambda m: m & 4 > 0),
        ("clean", lambda m: m == 0),
    ]:
        ares, d1s = [], []
        for i in range(2):  # image 2 has no mask
            yi, pi, mi = y[i, 0].numpy().astype(np.float64), p[i, 0].numpy().astype(np.float64), masks[i, 0].numpy()
            valid = (yi > 1) & (yi < 150)
            scaled = np.clip(pi * np.median(yi[valid]) / np.median(pi[valid]), 1, 150)
            inside = valid & select(mi)
            if inside.any():
                ares.append(np.mean(np.abs(yi[inside] - scaled[inside]) / yi[inside]))
                d1s.append(np.mean(np.maximum(yi[inside] / scaled[inside], scaled[inside] / yi[inside]) < 1.25))
        expected |= {f"{name}/are": np.mean(ares), f"{name}/delta1": np.mean(d1s)}
    assert set(out) == set(expected)
    for key, value in expected.items():
        assert out[key].item() == pytest.approx(value, rel=1e-5), key


def test_region_errors_cover_the_plain_metric_and_leave_out_unseen_regions():
    p, y, _ = _region_case()
    plain = depth_errors(p, y, 1.0, 150.0)
    everywhere = torch.ones_like(y, dtype=torch.int16)  # region 0 covers every pixel
    out = region_errors(p, y, everywhere, ("smoke", "glare"), 1.0, 150.0)
    assert set(out) == {"smoke/are", "smoke/delta1"}  # glare and clean never shown: absent, not 0
    assert out["smoke/are"].item() == pytest.approx(plain["are"].item(), rel=1e-6)
    assert out["smoke/delta1"].item() == pytest.approx(plain["delta1"].item(), rel=1e-6)
    clean = region_errors(p, y, torch.zeros_like(everywhere), ("smoke",), 1.0, 150.0)
    assert clean["clean/are"].item() == pytest.approx(plain["are"].item(), rel=1e-6)
    assert region_errors(p, y, torch.full_like(everywhere, -1), ("smoke",), 1.0, 150.0) == {}


def test_region_metric_accumulates_batches_like_one_shot():
    p, y, masks = _region_case()
    metric = RegionDepthErrors(("smoke", "glare", "blur"), 1.0, 150.0)
    for i in range(3):
        metric.update(p[i : i + 1], y[i : i + 1], masks[i : i + 1])
    once = region_errors(p, y, masks, ("smoke", "glare", "blur"), 1.0, 150.0)
    got = metric.compute()
    assert set(got) == set(once)
    for key in once:
        assert got[key].item() == pytest.approx(once[key].item(), rel=1e-6)


def test_stage_metrics_report_the_regions_a_split_shows_against_the_truth_and_the_labels():
    from cmde.data.sample import REGIONS
    from cmde.training.stage_metrics import StageMetrics

    p, y, masks = _region_case()
    masks[masks >= 0] &= 0b010  # smoke (bit 1 of REGIONS) or clean only
    truth = y * (1 + 0.05 * torch.randn(y.shape, generator=torch.Generator().manual_seed(4)))
    batch = {
        "depth": y,
        "eval_depth": truth,
        "regions": masks,
        "valid": y > 0,
        "confidence": torch.ones_like(y),
        "ensemble": torch.tensor([False] * 3),
    }
    metrics = StageMetrics("test", 1.0, 150.0, "median")
    metrics.update({"depth": p}, batch)
    values = metrics.compute()
    assert {"test/true/smoke/are", "test/true/clean/delta1", "test/smoke/are", "test/clean/delta1"} <= set(values)
    assert not any(k.startswith(("test/true/specular", "test/true/instrument", "test/specular")) for k in values)
    assert values["test/true/smoke/are"] == region_errors(p, truth, masks, REGIONS, 1.0, 150.0)["smoke/are"]
    assert values["test/smoke/are"] == region_errors(p, y, masks, REGIONS, 1.0, 150.0)["smoke/are"]  # the label's
    assert values["test/smoke/are"] != values["test/true/smoke/are"]


@pytest.mark.parametrize("alignment", ["median", "scale_shift", "none"])
def test_one_shared_alignment_gives_the_metrics_of_self_aligning_ones_bit_for_bit(alignment):
    """align_batch (what StageMetrics applies once per reference) + alignment="none" equals
    each metric aligning on its own: out-of-range and non-finite pixels, a mask, a smaller
    prediction that is resized, and an image with no valid pixel."""
    from cmde.metrics import CalibrationError, ConfidenceErrorSpearman, SparsificationErrors, align_batch

    g = torch.Generator().manual_seed(3)
    y = 5 + 160 * torch.rand(3, 1, 24, 32, generator=g)  # part of it above max_depth 150
    y[2] = 0.0
    p = (y[:, :, ::2, ::2] * (1.7 + 0.3 * torch.randn(3, 1, 12, 16, generator=g))).abs()
    p[0, 0, 0, :3] = float("nan")
    c = torch.rand(3, 1, 24, 32, generator=g)
    mask = torch.rand(3, 1, 24, 32, generator=g) > 0.3
    for make, extra in (
        (lambda a: DepthErrors(1.0, 150.0, a), ()),
        (lambda a: SparsificationErrors(1.0, 150.0, a, return_curves=True), (c, mask)),
        (lambda a: ConfidenceErrorSpearman(1.0, 150.0, a), (c, mask)),
        (lambda a: CalibrationError(min_depth=1.0, max_depth=150.0, alignment=a), (c, mask)),
    ):
        own, shared = make(alignment), make("none")
        own.update(p, y, *extra)
        shared.update(align_batch(p, y, 1.0, 150.0, alignment, extra[1] if extra else None), y, *extra)
        a, b = own.compute(), shared.compute()
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), (type(own).__name__, key)


def test_rank_key_sorts_like_the_floats_with_ties_negatives_and_signed_zeros():
    from cmde.metrics.sparsification import rank_key

    g = torch.Generator().manual_seed(0)
    for dtype in (torch.float32, torch.float64):
        x = torch.randn(5000, generator=g, dtype=dtype)
        x[::7], x[::11], x[::13], x[::17] = 0.0, -0.0, 1.5, -2.25  # ties, both zeros
        for descending in (False, True):
            by_float = torch.sort(x, descending=descending, stable=True).indices
            key = rank_key(x)
            assert torch.equal(torch.sort(~key if descending else key, stable=True).indices, by_float)


@pytest.mark.parametrize(
    "metric, args",
    [
        ("depth", lambda: (torch.ones(3, 1, 4, 4), torch.ones(2, 1, 4, 4))),
        (
            "regions",
            lambda: (torch.ones(2, 1, 4, 4), torch.ones(2, 1, 4, 4), torch.zeros(3, 1, 4, 4, dtype=torch.long)),
        ),
        ("keypoints", lambda: (torch.ones(2, 1, 4, 4), torch.zeros(1, 2, 3))),
        ("calibration", lambda: (torch.ones(2, 1, 4, 4), torch.ones(3, 1, 4, 4), torch.ones(2, 1, 4, 4))),
    ],
)
def test_a_batch_size_mismatch_names_both_shapes(metric, args):
    from cmde.metrics import CalibrationError, DepthErrors, KeypointErrors, RegionDepthErrors

    make = {
        "depth": DepthErrors,
        "regions": lambda: RegionDepthErrors(("smoke",)),
        "keypoints": KeypointErrors,
        "calibration": CalibrationError,
    }[metric]
    with pytest.raises(ValueError, match=r"\(\d, 1, 4, 4\).*\(\d, [\d, ]+\).*(batch sizes|must match)"):
        make().update(*args())


def test_a_variance_heads_sigma_is_scored_as_an_uncertainty_against_the_truth():
    """``<stage>/gnll/*`` ranks pixels by −log σ², the same values as the sparsification metric
    given that confidence against the true depth directly; without the head there is none."""
    from cmde.metrics import sparsification_errors
    from cmde.metrics.depth import align_batch
    from cmde.training.stage_metrics import StageMetrics

    g = torch.Generator().manual_seed(3)
    truth = torch.rand(2, 1, 12, 16, generator=g) * 100 + 20
    noise = 0.1 * torch.randn(2, 1, 12, 16, generator=g)
    pred = truth * (1 + noise)
    log_variance = torch.log(noise**2 + 0.01 * torch.rand(2, 1, 12, 16, generator=g))  # knows its error, roughly
    batch = {
        "depth": truth,
        "eval_depth": truth,
        "valid": truth > 0,
        "confidence": torch.ones_like(truth),
        "ensemble": torch.tensor([False, False]),
    }
    metrics = StageMetrics("test", 1.0, 200.0, "median")
    metrics.update({"depth": pred, "log_variance": log_variance}, batch)
    values = metrics.compute()
    aligned = align_batch(pred, truth, 1.0, 200.0, "median")
    direct = sparsification_errors(aligned, truth, -log_variance, min_depth=1.0, max_depth=200.0, alignment="none")
    assert values["test/gnll/aurg_abs_rel"].item() == pytest.approx(direct["aurg_abs_rel"].item(), rel=1e-6)
    assert values["test/gnll/aurg_abs_rel"].item() > 0 and values["test/gnll/spearman"].item() < -0.5
    metrics.reset()
    metrics.update({"depth": pred}, batch)
    assert not any("/gnll/" in k for k in metrics.compute())
