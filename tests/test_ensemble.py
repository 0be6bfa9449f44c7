"""Tests for the stereo ensemble (cmde.stereo.ensemble, cmde.stereo.sgbm) and its sidecars
(cmde-sidecars): hand-computed combine cases, sidecars written by the Lightning predict loop
against the members run directly, reruns, refusals, interrupted writes and P_c precision.

All data is real files in tmp dirs: a tiny synthetic benchmark (2 sequences × 3 frames, 96×80)
generated once per module.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

import cmde.synth
from cmde import files
from cmde.confidence.rule import ConfidenceRule, label_confidence
from cmde.config.runner import CONFIG_DIR
from cmde.core.errors import DataError
from cmde.data.sample import image_tensor
from cmde.data.stereokp import StereoKP
from cmde.stereo.ensemble import Ensemble, combine
from cmde.stereo.sgbm import SGBM
from cmde.training.derived_data import stereo_pairs, write_sidecars

CPU = {"accelerator": "cpu"}
INF = float("inf")
NAN = float("nan")


# --------------------------------------------------------------------------- helpers / fixtures


def make_ensemble(**changes) -> Ensemble:
    """The shipped K=5 SGBM ensemble (conf/ensemble/sgbm.yaml), optionally with top-level changes."""
    cfg = OmegaConf.load(CONFIG_DIR / "ensemble" / "sgbm.yaml")
    for key, value in changes.items():
        cfg[key] = value
    return instantiate(cfg)


def make_reader(bench: Path, sidecar_root: Path) -> StereoKP:
    return StereoKP(bench, split="all", sidecar_root=sidecar_root, label="ensemble", name="synthetic", max_depth=200.0)


def sidecar_files(root: Path) -> dict[str, int]:
    """relative path → mtime_ns of every file under ``root`` (hidden files included)."""
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in sorted(root.rglob("*")) if p.is_file()}


def temp_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp-" in p.name or p.name.startswith(".")]


def reference_combine(disparities: np.ndarray, min_members: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The documented rule, written independently in float64 numpy (member axis 0)."""
    d = np.asarray(disparities, np.float64)
    answered = np.isfinite(d) & (d > 0)
    n = answered.sum(0)
    mean = np.where(answered, d, 0.0).sum(0) / np.maximum(n, 1)
    dev2 = np.where(answered, (np.where(answered, d, 0.0) - mean) ** 2, 0.0).sum(0)
    few = n < min_members
    return np.where(few, 0.0, mean), np.where(few, np.inf, dev2 / np.maximum(n, 1)), n


def members_direct(ensemble: Ensemble, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, ...]:
    """Mean, variance and answer count of the members called directly on uint8 images (no
    Lightning, no combine)."""
    stack = np.stack([m(left, right) for m in ensemble.members])
    return reference_combine(stack, ensemble.min_members)


def as_batch(image: np.ndarray) -> torch.Tensor:
    return image_tensor(image)[None]


def shifted_pair(height: int, width: int, disparity: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured rectified pair in which every left pixel x matches right pixel x − disparity."""
    rng = np.random.default_rng(seed)
    texture = rng.integers(0, 256, size=(height, width + disparity, 3), dtype=np.uint8)
    texture = cv2.GaussianBlur(texture, (3, 3), 0.7)
    return np.ascontiguousarray(texture[:, :width]), np.ascontiguousarray(texture[:, disparity:])


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ensemble") / "bench"
    return cmde.synth.generate(root, cmde.synth.SynthConfig(sequences=2, frames=3, width=96, height=80, seed=0))


@pytest.fixture(scope="module")
def ensemble() -> Ensemble:
    return make_ensemble()


@pytest.fixture(scope="module")
def written(bench, ensemble, tmp_path_factory) -> tuple[StereoKP, Path, int]:
    """Sidecars of the whole benchmark written once by the predict loop (read-only for tests)."""
    root = tmp_path_factory.mktemp("sidecars") / "synthetic"
    reader = make_reader(bench, root)
    count = write_sidecars(reader, ensemble, trainer=CPU)
    return reader, root, count


# --------------------------------------------------------------------------- combine


def test_combine_all_members_answer_is_population_variance() -> None:
    d = torch.tensor([[[1.0, 10.0]], [[2.0, 10.0]], [[3.0, 13.0]]])  # K=3, 1×2 pixels
    mean, var, answered = combine(d, min_members=2)
    assert mean.shape == var.shape == answered.shape == (1, 2)
    torch.testing.assert_close(mean, torch.tensor([[2.0, 11.0]]))
    # population (÷K) variance, not the sample (÷(K−1)) one
    torch.testing.assert_close(var, torch.tensor([[2.0 / 3.0, 2.0]]))
    assert answered.tolist() == [[3, 3]]


def test_combine_variance_is_over_the_answers_and_counts_them() -> None:
    # pixel 0: one NaN; pixel 1: a zero and a +inf count as "no answer" as well
    d = torch.tensor([[[1.0, 5.0]], [[3.0, 0.0]], [[NAN, INF]], [[5.0, 7.0]]])  # K=4
    mean, var, answered = combine(d, min_members=2)
    torch.testing.assert_close(mean, torch.tensor([[3.0, 6.0]]))
    # pixel 0: answers 1, 3, 5 (mean 3): (4 + 0 + 4) / 3; pixel 1: answers 5, 7 (mean 6): (1 + 1) / 2
    torch.testing.assert_close(var, torch.tensor([[8.0 / 3.0, 1.0]]))
    assert answered.tolist() == [[3, 2]]


def test_one_rejection_among_four_agreeing_members_under_each_rule() -> None:
    """K = 5: four members agree exactly (7 px), one rejects. By hand, at σ_eff = 0.35 px
    (σ = 0.7 at W_ref 640, a 320 px frame) and m_eff = 4 px (8 px at W_ref):
    penalty var = 0.8·0 + 0.2·16 = 3.2 px² → exp(−3.2 / 0.245) ≈ 2.1e-6;
    answers: exp(0) = 1; fraction: 0.8 · exp(0) = 0.8. Pixel 2: all five answer (6, 7, 7, 7, 8):
    var = 0.4 px² → every rule gives exp(−0.4 / 0.245) ≈ 0.1955."""
    d = torch.tensor([[[7.0, 6.0]], [[7.0, 7.0]], [[7.0, 7.0]], [[7.0, 7.0]], [[NAN, 8.0]]])
    mean, var, answered = combine(d, min_members=3)
    assert mean.tolist() == [[7.0, 7.0]] and answered.tolist() == [[4, 5]]
    torch.testing.assert_close(var, torch.tensor([[0.0, 0.4]]))
    f = answered.numpy() / 5.0
    expected = {
        "penalty": [math.exp(-3.2 / 0.245), math.exp(-0.4 / 0.245)],
        "answers": [1.0, math.exp(-0.4 / 0.245)],
        "fraction": [0.8, math.exp(-0.4 / 0.245)],
    }
    for rule, want in expected.items():
        got = ConfidenceRule(0.7, 640.0, missing=rule, missing_disagreement=8.0)(
            np.tile(var.numpy(), (1, 160)), np.tile(f, (1, 160))
        )
        np.testing.assert_allclose(got[0, :2], want, rtol=1e-5, atol=1e-9)


def test_combine_too_few_members_gives_no_label_and_no_confidence() -> None:
    d = torch.tensor([[[1.0, 2.0, NAN]], [[NAN, 2.5, NAN]], [[NAN, NAN, NAN]]])
    mean, var, answered = combine(d, min_members=2)
    assert mean[0, 0] == 0 and math.isinf(var[0, 0]) and var[0, 0] > 0  # one answer < 2
    assert mean[0, 2] == 0 and math.isinf(var[0, 2]) and var[0, 2] > 0  # no answer at all
    assert answered.tolist() == [[1, 2, 0]]  # counted even where too few
    assert mean[0, 1] == pytest.approx(2.25)  # two answers: enough
    assert var[0, 1] == pytest.approx(0.0625)
    # with min_members=1 a single answer is a label, with no spread
    mean1, var1, _ = combine(d, min_members=1)
    assert mean1[0, 0] == 1.0 and var1[0, 0] == 0.0


def test_combine_on_k_b_h_w_matches_reference() -> None:
    gen = torch.Generator().manual_seed(0)
    d = 5.0 + 20.0 * torch.rand(5, 3, 7, 9, generator=gen)
    d[torch.rand(d.shape, generator=gen) < 0.3] = NAN
    d[0, 0, 0, 0] = -1.0  # negative: no answer
    mean, var, answered = combine(d, min_members=3)
    assert mean.shape == var.shape == answered.shape == (3, 7, 9) and mean.dtype == var.dtype == torch.float32
    ref_mean, ref_var, ref_n = reference_combine(d.numpy(), 3)
    np.testing.assert_allclose(mean.numpy(), ref_mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(answered.numpy(), ref_n)
    finite = np.isfinite(ref_var)
    assert (~finite).any() and finite.any()  # both regimes are exercised
    np.testing.assert_allclose(var.numpy()[finite], ref_var[finite], rtol=1e-4, atol=1e-5)
    assert np.isposinf(var.numpy()[~finite]).all()


def test_ensemble_rejects_bad_configuration() -> None:
    with pytest.raises(ValueError):
        Ensemble([])
    with pytest.raises(ValueError):
        Ensemble([SGBM(), SGBM()], min_members=3)
    with pytest.raises(ValueError):
        Ensemble([SGBM()], min_members=0)
    assert Ensemble([SGBM()] * 5).min_members == 3
    assert Ensemble([SGBM()] * 4).min_members == 2


# --------------------------------------------------------------------------- sidecars via the predict loop


def test_sidecars_equal_members_run_directly(written, ensemble, bench) -> None:
    reader, root, count = written
    assert count == len(reader) == 6
    manifest = files.read_manifest(root)
    scale = manifest["disparity_scale"]
    assert scale == 256.0
    n_inf = n_checked = 0
    for ref, sidecar in stereo_pairs(reader):
        assert sidecar.is_file(), sidecar
        l_img, r_img = files.read_image(ref.left), files.read_image(ref.right)
        ref_mean, ref_var, ref_n = members_direct(ensemble, l_img, r_img)
        side = files.read_sidecar(sidecar)  # scale from the manifest
        mean, var = side["disparity_mean"], side["disparity_var"]
        assert mean.shape == var.shape == l_img.shape[:2]
        np.testing.assert_array_equal(side["answered"], ref_n)

        labelled = ref_mean > 0
        assert labelled.mean() > 0.3, "the ensemble should label a good part of a synthetic frame"
        np.testing.assert_allclose(mean[labelled], ref_mean[labelled], rtol=0, atol=0.5 / scale + 1e-6)
        assert (mean[~labelled] == 0).all()

        no_conf = ~np.isfinite(ref_var) | (ref_var >= files.VAR_MAX)
        tiny = ref_var < files.VAR_MIN
        normal = ~no_conf & ~tiny
        assert np.isposinf(var[no_conf]).all()
        assert (var[tiny] == 0).all()
        rel = np.abs(var[normal] / ref_var[normal] - 1.0)
        assert rel.max() <= 2e-4, rel.max()
        n_inf += int(no_conf.sum())
        n_checked += int(normal.sum())

        # and the LightningModule's own forward agrees with the direct call
        f_mean, f_var, f_n = (t[0].numpy() for t in ensemble(as_batch(l_img), as_batch(r_img)))
        np.testing.assert_array_equal(f_n, ref_n)
        np.testing.assert_allclose(f_mean, ref_mean, rtol=1e-6, atol=1e-5)
        np.testing.assert_array_equal(np.isinf(f_var), np.isinf(ref_var))
        np.testing.assert_allclose(f_var[normal], ref_var[normal], rtol=1e-4, atol=1e-6)
    assert n_inf > 0 and n_checked > 1000  # both the "no confidence" and the normal case occur


def test_members_run_side_by_side_answer_as_each_alone(written, ensemble) -> None:
    """The SGBM members run in threads at once (as many as cores); each answers bit for bit
    what it answers called alone."""
    reader, _, _ = written
    ref = stereo_pairs(reader)[0][0]
    left, right = (as_batch(files.read_image(p)) for p in (ref.left, ref.right))
    together = ensemble.member_disparities(left, right)
    alone = torch.stack([m.predict_disparity(left, right)[:, 0].float() for m in ensemble.members])
    torch.testing.assert_close(together, alone, rtol=0, atol=0, equal_nan=True)


def test_manifest_records_the_ensemble(written, ensemble, bench) -> None:
    reader, root, _ = written
    manifest = files.read_manifest(root)
    assert manifest["format_version"] == files.SIDECAR_FORMAT_VERSION
    assert "created" in manifest
    assert manifest["K"] == 5
    assert manifest["members"] == files.json_round_trip([m.describe() for m in ensemble.members])
    assert [m["block_size"] for m in manifest["members"]] == [3, 5, 7, 9, 11]
    assert manifest["combine"] == {"min_members": 3}
    assert manifest["disparity_scale"] == 256.0
    assert manifest["resolution"] == [96, 80]
    assert manifest["dataset"]["name"] == "synthetic"
    # exactly one sidecar per frame, mirroring the frame's path, plus the manifest; no temp files
    expected = {f"{seq}/left/{frame:06d}.png" for seq in ("seq_000", "seq_001") for frame in range(3)}
    assert set(sidecar_files(root)) == expected | {files.MANIFEST_NAME}
    assert temp_files(root) == []
    # a sidecar is one 16-bit PNG of 3H × W
    raw = cv2.imread(str(root / "seq_000/left/000000.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (240, 96)


def test_rerun_writes_nothing_and_a_deleted_sidecar_is_rewritten(bench, ensemble, tmp_path) -> None:
    root = tmp_path / "sc"
    reader = make_reader(bench, root)
    assert write_sidecars(reader, ensemble, trainer=CPU) == 6
    before = sidecar_files(root)
    assert write_sidecars(reader, ensemble, trainer=CPU) == 0
    assert sidecar_files(root) == before  # no file touched, manifest included

    victim = root / "seq_001" / "left" / "000001.png"
    victim_content = files.read_sidecar(victim)
    victim.unlink()
    assert write_sidecars(reader, ensemble, trainer=CPU) == 1
    after = sidecar_files(root)
    assert set(after) == set(before)
    changed = {k for k in after if after[k] != before[k]}
    assert changed == {"seq_001/left/000001.png"}
    again = files.read_sidecar(victim)
    np.testing.assert_array_equal(again["disparity_mean"], victim_content["disparity_mean"])
    np.testing.assert_array_equal(again["disparity_var"], victim_content["disparity_var"])


def test_sidecars_of_another_ensemble_are_refused_unless_overwrite(bench, ensemble, tmp_path) -> None:
    root = tmp_path / "sc"
    reader = make_reader(bench, root)
    assert write_sidecars(reader, ensemble, trainer=CPU) == 6
    before = sidecar_files(root)

    other_members = [SGBM(block_size=b) for b in (3, 5, 7, 9, 13)]
    other = Ensemble(other_members, min_members=3)
    with pytest.raises(DataError) as info:
        write_sidecars(reader, other, trainer=CPU)
    message = str(info.value)
    assert str(root) in message and "overwrite" in message
    assert "['members']" in message  # only the members differ (K, combine, scale, resolution agree)

    with pytest.raises(DataError) as info:
        write_sidecars(reader, make_ensemble(min_members=4), trainer=CPU)
    assert "['combine']" in str(info.value)
    assert sidecar_files(root) == before  # a refusal touches nothing

    assert write_sidecars(reader, other, overwrite=True, trainer=CPU) == 6
    after = sidecar_files(root)
    assert set(after) == set(before)
    assert all(after[k] > before[k] for k in before)  # every file rewritten
    assert files.read_manifest(root)["members"] == files.json_round_trip([m.describe() for m in other_members])
    ref, sidecar = stereo_pairs(reader)[0]
    ref_mean, _, _ = members_direct(other, files.read_image(ref.left), files.read_image(ref.right))
    np.testing.assert_allclose(files.read_sidecar(sidecar)["disparity_mean"], ref_mean, atol=0.5 / 256 + 1e-6)
    # and the new root is now the accepted one
    assert write_sidecars(reader, other, trainer=CPU) == 0


def test_interrupted_sidecar_write_leaves_no_partial_file(bench, ensemble, written, tmp_path, monkeypatch) -> None:
    root = tmp_path / "sc"
    reader = make_reader(bench, root)
    real_imwrite = cv2.imwrite
    calls: list[str] = []

    def failing_imwrite(path, data, *args):
        calls.append(path)
        if len(calls) == 3:  # the third frame: write half a file, then die
            Path(path).write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
            raise RuntimeError("simulated crash during a sidecar write")
        return real_imwrite(path, data, *args)

    monkeypatch.setattr(cv2, "imwrite", failing_imwrite)
    with pytest.raises(RuntimeError, match="simulated crash"):
        write_sidecars(reader, ensemble, trainer=CPU)
    monkeypatch.undo()

    assert len(calls) == 3
    assert all(".tmp-" in Path(p).name for p in calls)  # writes went to temp names, not final ones
    pairs = stereo_pairs(reader)
    done, failed = [p[1] for p in pairs[:2]], pairs[2][1]
    for path in done:  # earlier frames: complete, decodable files
        assert files.read_sidecar(path)["disparity_mean"].shape == (80, 96)
    assert not failed.exists()
    assert not any(p[1].exists() for p in pairs[3:])
    assert temp_files(root) == []
    mtimes = {p: p.stat().st_mtime_ns for p in done}

    assert write_sidecars(reader, ensemble, trainer=CPU) == 4  # a rerun completes the rest
    assert {p: p.stat().st_mtime_ns for p in done} == mtimes
    _, complete_root, _ = written
    for _, path in pairs:  # identical to an uninterrupted run
        ref = files.read_sidecar(complete_root / path.relative_to(root))
        got = files.read_sidecar(path)
        np.testing.assert_array_equal(got["disparity_mean"], ref["disparity_mean"])
        np.testing.assert_array_equal(got["disparity_var"], ref["disparity_var"])
        np.testing.assert_array_equal(got["answered"], ref["answered"])
    assert temp_files(root) == []


class _FailsOnSecondBatch:
    """A member that raises on its second batch (describes itself as the wrapped member)."""

    def __init__(self, inner: SGBM):
        self.inner, self.batches = inner, 0

    def describe(self) -> dict:
        return self.inner.describe()

    def predict_disparity(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        self.batches += 1
        if self.batches == 2:
            raise RuntimeError("member failed on batch 2")
        return self.inner.predict_disparity(left, right)


def test_ensemble_failing_mid_run_resumes(bench, tmp_path) -> None:
    root = tmp_path / "sc"
    reader = make_reader(bench, root)
    members = [SGBM(block_size=3), SGBM(block_size=7)]
    flaky = Ensemble([members[0], _FailsOnSecondBatch(members[1])], min_members=1)
    with pytest.raises(RuntimeError, match="batch 2"):
        write_sidecars(reader, flaky, batch_size=2, trainer=CPU)
    pairs = stereo_pairs(reader)
    assert all(p[1].is_file() for p in pairs[:2])  # batch 1 (two frames) was written
    assert not any(p[1].exists() for p in pairs[2:])
    assert temp_files(root) == []
    assert write_sidecars(reader, Ensemble(members, min_members=1), batch_size=2, trainer=CPU) == 4
    assert all(p[1].is_file() for p in pairs)


def test_confidence_from_sidecar_matches_in_memory(written, ensemble) -> None:
    reader, root, _ = written
    sigmas = np.geomspace(0.05, 5.0, 21)
    worst = 0.0
    informative = False
    for ref, sidecar in stereo_pairs(reader):
        _, var_mem, _ = ensemble(as_batch(files.read_image(ref.left)), as_batch(files.read_image(ref.right)))
        var_mem = var_mem[0].numpy()
        var_read = files.read_sidecar(sidecar)["disparity_var"]
        for sigma in sigmas:
            p_mem = label_confidence(var_mem, sigma, width=640, w_ref=640)  # σ_eff = σ
            p_read = label_confidence(var_read, sigma, width=640, w_ref=640)
            worst = max(worst, float(np.abs(p_mem - p_read).max()))
            informative |= bool(((p_mem > 0.05) & (p_mem < 0.95)).any())
    assert informative  # P_c is not trivially 0/1 for these σ
    assert worst <= 1e-3, worst


# --------------------------------------------------------------------------- the SGBM member


def test_sgbm_finds_known_disparity_and_fills_left_border() -> None:
    h, w, d = 64, 96, 6
    left, right = shifted_pair(h, w, d)
    member = SGBM(block_size=5)
    n = member.num_disparities(w)
    assert n == 32  # 0.3 × 96 rounded up to a multiple of 16
    disp = member(left, right)
    assert disp.dtype == np.float32 and disp.shape == (h, w)
    finite = np.isfinite(disp)
    assert (disp[finite] > 0).all()
    assert not np.isinf(disp).any()
    assert np.median(disp[finite]) == pytest.approx(d, abs=0.1)
    # columns [d, n): OpenCV alone leaves them empty; their match lies inside the right image
    border = disp[8:-8, d:n]
    assert np.isfinite(border).mean() > 0.95
    assert np.abs(border[np.isfinite(border)] - d).max() <= 1.0


def test_sgbm_rejects_with_nan() -> None:
    flat = np.full((48, 64, 3), 128, np.uint8)
    disp = SGBM()(flat, flat)
    assert np.isnan(disp).all()  # textureless: no unique match, NaN not 0
    left, right = shifted_pair(48, 64, 6)
    swapped = SGBM()(right, left)  # negative disparity: outside the search range
    assert np.isnan(swapped).mean() > 0.8
    assert (swapped[np.isfinite(swapped)] > 0).all()


def test_sgbm_nan_and_positive_on_a_synthetic_frame(bench) -> None:
    left = files.read_image(bench / "seq_000/left/000000.png")
    right = files.read_image(bench / "seq_000/right/000000.png")
    for member in make_ensemble().members:
        disp = member(left, right)
        finite = np.isfinite(disp)
        assert np.isnan(disp[~finite]).all()
        assert 0.2 < finite.mean() < 1.0
        assert (disp[finite] > 0).all()


def test_sgbm_batched_interface() -> None:
    pairs = [shifted_pair(40, 64, d, seed=d) for d in (4, 9)]
    left = torch.stack([as_batch(p[0])[0] for p in pairs])
    right = torch.stack([as_batch(p[1])[0] for p in pairs])
    member = SGBM(block_size=5)
    out = member.predict_disparity(left, right)
    assert isinstance(out, torch.Tensor) and out.shape == (2, 1, 40, 64) and out.dtype == torch.float32
    for b, (l_img, r_img) in enumerate(pairs):
        np.testing.assert_array_equal(out[b, 0].numpy(), member(l_img, r_img))  # NaN-aware equality
    assert np.nanmedian(out[0, 0].numpy()) == pytest.approx(4, abs=0.1)
    assert np.nanmedian(out[1, 0].numpy()) == pytest.approx(9, abs=0.1)


def test_sgbm_bad_inputs_raise_value_error() -> None:
    img = np.zeros((32, 48, 3), np.uint8)
    member = SGBM()
    with pytest.raises(ValueError):
        member(img, np.zeros((32, 40, 3), np.uint8))  # sizes differ
    with pytest.raises(ValueError):
        member(img[..., 0], img[..., 0])  # grey
    with pytest.raises(ValueError):
        member(img.astype(np.float32), img.astype(np.float32))  # not uint8
    with pytest.raises(ValueError):
        member(np.zeros((32, 48, 4), np.uint8), np.zeros((32, 48, 4), np.uint8))  # RGBA
    with pytest.raises(ValueError):
        SGBM(block_size=4)
    with pytest.raises(ValueError):
        SGBM(mode="bm")
    with pytest.raises(ValueError):
        SGBM(max_disparity=0)
    assert SGBM(max_disparity=20).num_disparities(1000) == 32


def test_confidence_is_lower_inside_specular_and_smoke_masks() -> None:
    flags = {name: False for name in cmde.synth.ARTIFACTS} | {"specular": True, "smoke": True}
    bits = cmde.synth.ARTIFACT_BITS["specular"] | cmde.synth.ARTIFACT_BITS["smoke"]
    ensemble = make_ensemble()
    for seed in (0, 1):
        renderer = cmde.synth.Renderer(cmde.synth.sample_sequence(seed, 0, 320, 256))
        frame = renderer.render(0, flags)
        assert frame.flags["specular"] and frame.flags["smoke"] and not frame.flags["noise"]
        inside = (frame.mask & bits) > 0
        assert 0.01 < inside.mean() < 0.9
        _, var, answered = ensemble(as_batch(frame.left), as_batch(frame.right))
        p_c = ConfidenceRule()(var[0].numpy(), answered[0].numpy() / len(ensemble.members))  # the default rule
        assert p_c[inside].mean() < p_c[~inside].mean(), (seed, p_c[inside].mean(), p_c[~inside].mean())
