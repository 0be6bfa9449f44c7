"""Tests for cmde.synth, the synthetic surgical stereo benchmark (README: "The synthetic benchmark").

The benchmark is only useful if its geometry is exact and its artifacts are where its masks say
they are, so most tests check a physical property of rendered frames against the ground truth
the generator itself reports: the right view is a render consistent with the true disparity,
disoccluded tissue is correct, highlights move between views, keypoints triangulate, each
artifact's effect lies inside its mask, SGBM fails where the artifacts are, and files on disk
are deterministic. Images are small (160×128 / 192×160) except where the benchmark's default
320×256 is the point.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

import cmde.synth as synth
from cmde import files
from cmde.config.runner import CONFIG_DIR
from cmde.core import geometry
from cmde.stereo.sgbm import SGBM
from cmde.synth import ARTIFACT_BITS, ARTIFACTS, Renderer, SynthConfig, generate, sample_sequence
from cmde.synth.benchmark import sequence_name

OFF = {name: False for name in ARTIFACTS}
INSTRUMENT = ARTIFACT_BITS["instrument"]


def only(*names: str) -> dict[str, bool]:
    """Flags with exactly ``names`` on."""
    return {name: name in names for name in ARTIFACTS}


def true_disparity(depth: np.ndarray, camera) -> np.ndarray:
    return (camera.fx * camera.baseline_mm / depth).astype(np.float32)


def correspondence(frame: synth.Frame, camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every left pixel: the right column u − d, its row, and whether the match is valid.

    Valid = non-occluded: the right view sees the same surface there (the nearest sample of
    ``depth_right`` at u − d agrees with the left depth within 0.5 mm), u − d ≥ 0, and the pixel
    is not within 1 px of a depth discontinuity (|Laplacian(depth)| > 0.5 dilated by 3×3).
    """
    h, w = frame.depth.shape
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    u_right = uu - true_disparity(frame.depth, camera)
    cols = np.clip(np.rint(u_right).astype(int), 0, w - 1)
    rows = vv.astype(int)
    z_right = frame.depth_right[rows, cols]
    laplacian = np.abs(cv2.Laplacian(frame.depth.astype(np.float64), cv2.CV_64F))
    edge = cv2.dilate((laplacian > 0.5).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    valid = (np.abs(z_right - frame.depth) < 0.5) & (u_right >= 0) & ~edge
    return u_right.astype(np.float32), vv, valid


def bit(mask: np.ndarray, name: str) -> np.ndarray:
    return (mask & ARTIFACT_BITS[name]) > 0


def files_under(root: Path) -> list[Path]:
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


def run_python(args: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    """Run ``python args`` in its own process group; on a timeout kill that group (so render
    workers it forked cannot outlive it) and fail instead of hanging the suite."""
    env = {k: v for k, v in os.environ.items() if k != "CMDE_CONFIG_DIR"}
    proc = subprocess.Popen(
        [sys.executable, *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        pytest.fail(f"python {' '.join(args)} did not finish in {timeout:.0f} s (killed)\n{out}\n{err}")
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> tuple[Path, SynthConfig]:
    """A small generated benchmark in which every artifact is on in about half the frames."""
    cfg = SynthConfig(
        sequences=2, frames=16, width=160, height=128, seed=0, artifacts={name: 0.5 for name in ARTIFACTS}
    )
    root = generate(tmp_path_factory.mktemp("bench") / "synthetic", cfg, workers=1)
    return root, cfg


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_right_view_warps_onto_left_with_true_disparity(seed: int) -> None:
    seq = sample_sequence(seed, 0, 320, 256)
    frame = Renderer(seq).render(0, OFF)
    assert frame.left.shape == frame.right.shape == (256, 320, 3) and frame.left.dtype == np.uint8
    assert not (frame.mask & np.uint8(0x7F)).any(), "artifacts were forced off, yet a mask bit is set"
    u_right, rows, valid = correspondence(frame, seq.camera)
    warped = cv2.remap(frame.right.astype(np.float32), u_right, rows, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
    assert valid.mean() > 0.6, f"only {valid.mean():.0%} of the left pixels are non-occluded"
    mae = float(np.abs(warped - frame.left.astype(np.float32)).mean(axis=-1)[valid].mean())
    assert mae <= 2.0, f"seed {seed}: warp MAE {mae:.2f}/255 on non-occluded pixels"
    # the check has teeth: a disparity off by one pixel is clearly worse
    shifted = cv2.remap(
        frame.right.astype(np.float32), u_right + 1.0, rows, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE
    )
    mae_shifted = float(np.abs(shifted - frame.left.astype(np.float32)).mean(axis=-1)[valid].mean())
    assert mae_shifted > 1.5 * mae


@pytest.mark.parametrize("supersample", [1, 2])
def test_right_view_is_a_render_with_correct_disoccluded_tissue(supersample: int) -> None:
    checked = 0
    for seed in (0, 1):
        seq = sample_sequence(seed, 0, 192, 160)
        cam = seq.camera
        with_tools = Renderer(seq, supersample=supersample).render(0, OFF)
        without = Renderer(seq, supersample=supersample, instruments=False).render(0, OFF)
        assert not (without.mask & INSTRUMENT).any() and not (without.mask_right & INSTRUMENT).any()
        tool_right = (with_tools.mask_right & INSTRUMENT) > 0
        tool_left = (with_tools.mask & INSTRUMENT) > 0
        assert tool_right.any() and tool_left.any()
        # With one ray per pixel the instrument bit is exactly where instrument colour is; with
        # supersampling the anti-aliased rim (≤ 1 px) mixes in instrument colour as well.
        near_tool = (
            tool_right if supersample == 1 else cv2.dilate(tool_right.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        )
        keep = ~near_tool
        differs = (with_tools.right != without.right).any(axis=-1)
        assert not (differs & keep).any(), f"seed {seed}: {int((differs & keep).sum())} tissue pixels differ"
        # tissue seen by the right camera whose point projects, in the left view, onto an instrument
        h, w = with_tools.depth.shape
        vv, uu = np.mgrid[0:h, 0:w]
        z_right = with_tools.depth_right
        u_left = np.rint(uu + true_disparity(z_right, cam)).astype(int)
        inside = u_left <= w - 1
        u_left = np.clip(u_left, 0, w - 1)
        hidden_in_left = inside & tool_left[vv, u_left] & (with_tools.depth[vv, u_left] < z_right - 1.0)
        disoccluded = keep & hidden_in_left
        assert disoccluded.sum() >= 20, f"seed {seed}: only {int(disoccluded.sum())} disoccluded tissue pixels"
        # ... it really is the tissue the left camera would see without the instrument
        z_left_bare = without.depth[vv, u_left][disoccluded]
        assert np.abs(z_left_bare - z_right[disoccluded]).max() < 1.0
        np.testing.assert_array_equal(with_tools.right[disoccluded], without.right[disoccluded])
        checked += int(disoccluded.sum())
    assert checked >= 100


def test_specular_highlights_fall_on_different_surface_points() -> None:
    intersection = union = 0
    for seed in (0, 1, 2):
        seq = sample_sequence(seed, 0, 192, 160)
        renderer = Renderer(seq)
        for t in (0, 7):
            frame = renderer.render(t, only("specular"))
            left, right = bit(frame.mask, "specular"), bit(frame.mask_right, "specular")
            assert left.any() and right.any(), f"seed {seed} frame {t}: empty specular mask"
            u_right, rows, valid = correspondence(frame, seq.camera)
            cols = np.clip(np.rint(u_right).astype(int), 0, frame.depth.shape[1] - 1)
            warped = right[rows.astype(int), cols] & valid
            intersection += int((warped & left & valid).sum())
            union += int(((warped | left) & valid).sum())
    assert union > 0
    iou = intersection / union
    assert iou < 0.5, f"specular IoU between views {iou:.2f}: highlights do not move with the view"


def test_keypoints_triangulate_to_their_3d_positions(bench) -> None:
    root, cfg = bench
    checked = 0
    for seq_dir in sorted(root.glob("seq_*")):
        cal = files.read_camera(seq_dir / "calibration.yaml")
        assert (cal["width"], cal["height"]) == (cfg.width, cfg.height)
        keypoints = files.read_json(seq_dir / "keypoints.json")
        assert len(keypoints["frames"]) == cfg.frames
        for name, kp in keypoints["frames"].items():
            assert len(kp["left"]) == len(kp["right"]) == len(kp["xyz_mm"]) == len(keypoints["names"])
            pairs = enumerate(zip(kp["left"], kp["right"], strict=True))
            both = [i for i, (a, b) in pairs if a is not None and b is not None]
            if not both:
                continue
            left = np.array([kp["left"][i] for i in both])
            right = np.array([kp["right"][i] for i in both])
            xyz = np.array([kp["xyz_mm"][i] for i in both])
            np.testing.assert_allclose(left[:, 1], right[:, 1], atol=1e-6)  # rectified: same row
            points = geometry.triangulate(left, right, cal["fx"], cal["fy"], cal["cx"], cal["cy"], cal["baseline_mm"])
            err = np.abs(points - xyz).max()
            assert err <= 0.05, f"{seq_dir.name}/{name}: triangulation off by {err:.3f} mm"
            checked += len(both)
    assert checked >= 10, f"only {checked} keypoints were visible in both views"


# --------------------------------------------------------------------------- determinism


def test_same_seed_gives_identical_files_and_other_seed_differs(tmp_path: Path) -> None:
    cfg = SynthConfig(sequences=2, frames=2, width=96, height=80, seed=0)
    a = generate(tmp_path / "a", cfg, workers=1)
    b = generate(tmp_path / "b", SynthConfig(sequences=2, frames=2, width=96, height=80, seed=0), workers=1)
    listing = files_under(a)
    assert listing == files_under(b)
    assert Path("benchmark.json") in listing and len(listing) > 20
    different = [str(p) for p in listing if (a / p).read_bytes() != (b / p).read_bytes()]
    assert not different, f"same seed, different files: {different}"
    assert not list(tmp_path.glob(".*")), "a partial folder was left behind"

    c = generate(tmp_path / "c", SynthConfig(sequences=2, frames=2, width=96, height=80, seed=1), workers=1)
    assert files_under(c) == listing
    for p in listing:
        if len(p.parts) == 3 and p.parts[1] in ("left", "right"):
            assert not np.array_equal(files.read_image(a / p), files.read_image(c / p)), f"seed 0 and 1 share {p}"
    assert json.loads((c / "benchmark.json").read_text())["config"]["seed"] == 1


def test_parallel_generation_after_opencv_use_matches_serial(tmp_path: Path) -> None:
    """``generate(workers=2)`` from a process that has already used OpenCV (as a training or
    test process has) must finish, and write the same bytes as a serial run."""
    serial = generate(tmp_path / "serial", SynthConfig(sequences=2, frames=2, width=96, height=80), workers=1)
    script = textwrap.dedent(f"""
        import time
        import cmde.synth as synth
        renderer = synth.Renderer(synth.sample_sequence(0, 0, 320, 256))
        renderer.render(0, {{name: False for name in synth.ARTIFACTS}})  # OpenCV's thread pool is now up
        time.sleep(1.0)  # ... and its threads are idle, waiting
        synth.generate({str(tmp_path / "parallel")!r},
                       synth.SynthConfig(sequences=2, frames=2, width=96, height=80), workers=2)
        print("done")
    """)
    result = run_python(["-c", script], cwd=tmp_path, timeout=20)
    assert result.returncode == 0 and "done" in result.stdout, result.stderr
    parallel = tmp_path / "parallel"
    listing = files_under(serial)
    assert files_under(parallel) == listing
    different = [str(p) for p in listing if (serial / p).read_bytes() != (parallel / p).read_bytes()]
    assert not different, f"workers=2 wrote different files: {different}"


# --------------------------------------------------------------------------- artifact statistics


@pytest.mark.parametrize(
    "probabilities",
    [
        None,  # the defaults
        {
            "specular": 0.9,
            "smoke": 0.05,
            "motion_blur": 0.3,
            "defocus": 0.6,
            "smudge": 0.0,
            "exposure": 1.0,
            "noise": 0.5,
        },
    ],
)
def test_artifacts_are_drawn_at_their_probabilities(probabilities) -> None:
    n = 400
    counts = dict.fromkeys(ARTIFACTS, 0)
    for index in range(4):  # spread over sequences: the draw depends on (seed, index, frame)
        renderer = Renderer(sample_sequence(3, index, 64, 48), probabilities)
        for t in range(n // 4):
            flags = renderer.draw_flags(t)
            assert set(flags) == set(ARTIFACTS)
            assert flags == renderer.draw_flags(t)  # deterministic
            for name, on in flags.items():
                counts[name] += on
    for name in ARTIFACTS:
        p = renderer.probabilities.get(name, 0.0)
        freq = counts[name] / n
        tol = 4.0 * np.sqrt(p * (1.0 - p) / n)
        assert abs(freq - p) <= tol, f"{name}: drawn in {freq:.3f} of {n} frames, p = {p} (± {tol:.3f})"


def test_written_flags_match_written_masks(bench) -> None:
    root, cfg = bench
    seen = {name: [0, 0] for name in ARTIFACTS}  # [off, on]
    for seq_dir in sorted(root.glob("seq_*")):
        record = files.read_json(seq_dir / "artifacts.json")
        assert record["mask_bits"] == ARTIFACT_BITS
        assert record["probabilities"] == cfg.artifacts
        assert len(record["frames"]) == cfg.frames
        for name, entry in record["frames"].items():
            flags, params = entry["flags"], entry["params"]
            assert set(flags) == set(ARTIFACTS)
            masks = [files.read_mask(seq_dir / "masks" / side / f"{name}.png") for side in ("left", "right")]
            assert all(m.dtype == np.uint16 for m in masks)  # fluid (bit 8) can occur: 16-bit masks
            where = f"{seq_dir.name}/{name}"
            for artifact, on in flags.items():
                seen[artifact][on] += 1
                in_view = [bit(m, artifact) for m in masks]
                if not on:
                    assert not any(m.any() for m in in_view), f"{where}: {artifact} off but in a mask"
                elif artifact in ("motion_blur", "noise"):
                    assert all(m.all() for m in in_view), f"{where}: {artifact} mask is not the whole frame"
                elif artifact == "smudge":
                    view = params["smudge_view"]
                    assert in_view[view == "right"].any() and not in_view[view == "left"].any(), where
                elif artifact == "exposure" and not any(m.any() for m in in_view):
                    # the exposure mask holds the *clipped* pixels: under-exposure by 0.12–0.25
                    # rarely pushes any pixel to black, so an empty mask is fine there, and only there
                    assert params["exposure"] < 1.0, (
                        f"{where}: over-exposed ×{params['exposure']:.2f} but nothing clipped"
                    )
                else:
                    assert any(m.any() for m in in_view), f"{where}: {artifact} on but its mask is empty"
            if "smudge_view" in params:
                assert flags["smudge"]
    for artifact, (off, on) in seen.items():
        assert off > 0 and on > 0, f"{artifact}: the test benchmark never had it {'on' if not on else 'off'}"


# --------------------------------------------------------------------------- artifacts lie inside their masks


@pytest.mark.parametrize("artifact", ["specular", "smoke", "defocus", "smudge"])
def test_artifact_effect_lies_inside_its_mask(artifact: str) -> None:
    dilate = artifact in ("defocus", "smudge")  # blur spreads up to its radius past the mask edge
    inside_mass = total_mass = 0.0
    inside_sum = outside_sum = 0.0
    inside_n = outside_n = 0
    for seed in (0, 1):
        seq = sample_sequence(seed, 0, 192, 160)
        renderer = Renderer(seq)
        for t in (0, 5):
            clean = renderer.render(t, OFF)
            hit = renderer.render(t, only(artifact))
            for view, mask in (("left", hit.mask), ("right", hit.mask_right)):
                m = bit(mask, artifact)
                if dilate:
                    m = cv2.dilate(m.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
                diff = np.abs(getattr(hit, view).astype(np.int32) - getattr(clean, view).astype(np.int32)).sum(-1)
                if not m.any():
                    assert artifact == "smudge" and view != hit.params["smudge_view"], f"empty {artifact} mask"
                    assert not diff.any(), "smudge changed the view it is not on"
                    continue
                inside_mass += diff[m].sum()
                total_mass += diff.sum()
                inside_sum += diff[m].sum()
                inside_n += int(m.sum())
                outside_sum += diff[~m].sum()
                outside_n += int((~m).sum())
    assert total_mass > 0
    fraction = inside_mass / total_mass
    ratio = (inside_sum / inside_n) / max(outside_sum / outside_n, 1e-9)
    assert fraction >= 0.85, f"{artifact}: only {fraction:.1%} of the image change lies inside its mask"
    assert ratio >= 5.0, f"{artifact}: mean change inside / outside the mask = {ratio:.1f}"


def test_the_default_benchmark_renders_as_before_the_scene_keys_existed() -> None:
    """The scene and artifact keys added since generator version 2 (focal, palettes, textures,
    tool counts and sizes, blur length, highlight width, fluid) draw nothing new at their
    defaults: frames are byte-identical to the generator's before them (hashes recorded from it)."""
    import hashlib

    everything = {name: 1.0 for name in ARTIFACTS if name != "fluid"}
    found = []
    for index, frame, probabilities in ((0, 0, None), (1, 3, everything), (2, 5, None)):
        f = Renderer(sample_sequence(0, index, 96, 80), probabilities).render(frame)
        digest = hashlib.sha256()
        for array in (f.left, f.right, f.depth, f.mask.astype(np.uint8), f.mask_right.astype(np.uint8)):
            digest.update(np.ascontiguousarray(array).tobytes())
        found.append(digest.hexdigest()[:16])
    assert found == ["dd53f881080c050e", "cc890ab87492a884", "205e5cbed980e315"]


def test_a_fluid_film_lies_on_the_tissue_in_both_views_hides_its_texture_and_glints() -> None:
    seq = sample_sequence(0, 0, 160, 128)
    renderer = Renderer(seq)
    frame = renderer.render(0, only("fluid"))
    clean = renderer.render(0, OFF)
    np.testing.assert_array_equal(frame.depth, clean.depth)  # a thin film: the true depth stays the tissue's
    left, right = bit(frame.mask, "fluid"), bit(frame.mask_right, "fluid")
    assert 0.005 < left.mean() < 0.5 and right.any()
    u_right, rows, valid = correspondence(frame, seq.camera)
    cols = np.clip(np.rint(u_right).astype(int), 0, 159)
    inner = cv2.erode(left.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    seen = right[rows.astype(int), cols][inner & valid]
    assert seen.mean() > 0.95  # the right view sees the same pool on the same surface
    # the film hides the tissue's texture (the median local contrast; its sparse glints aside)
    grey = [cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) for img in (clean.left, frame.left)]
    contrast = [np.median(np.abs(cv2.Laplacian(g, cv2.CV_32F))[inner]) for g in grey]
    assert contrast[1] < 0.3 * contrast[0]
    assert frame.left[inner].mean(axis=0)[0] > 2 * frame.left[inner].mean(axis=0)[1]  # and it is red
    glints = (frame.left.max(-1) == 255) & inner  # a wet film glints even where highlights are off
    assert glints.any() and not bit(frame.mask, "specular").any()  # (they are marked as fluid, not specular)


# --------------------------------------------------------------------------- smoke as a medium


def _smoke_frame(seed: int = 0) -> tuple[Renderer, int, synth.Frame, synth.Frame]:
    """The sequence's frame (of the first 40) where its plume is thickest, without and with smoke."""
    renderer = Renderer(sample_sequence(seed, 0, 160, 128))
    frame = max(range(40), key=renderer.plume.strength)
    return renderer, frame, renderer.render(frame, OFF), renderer.render(frame, only("smoke"))


def test_smoke_transmittance_is_in_0_1_and_leaves_the_tissue_depth_alone() -> None:
    renderer, frame, clean, smoky = _smoke_frame()
    views = [{"depth": clean.depth}, {"depth": clean.depth_right}]
    (t_left, s_left), (t_right, s_right) = renderer.smoke_medium(frame, views)
    for t, s in ((t_left, s_left), (t_right, s_right)):
        assert t.dtype == np.float32 and t.shape == clean.depth.shape
        assert 0.0 <= t.min() and t.max() <= 1.0 and t.min() < 0.6 and t.max() == 1.0  # dense core and clear air
        assert (s >= 0).all() and s.max() > 0
        assert s[t == 1.0].max() < 1e-6  # no medium on the ray, no airlight
    np.testing.assert_array_equal(smoky.depth, clean.depth)  # gt_depth stays the tissue
    np.testing.assert_array_equal(smoky.depth_right, clean.depth_right)
    np.testing.assert_array_equal(bit(smoky.mask, "smoke"), 1.0 - t_left > synth.smoke.MASK_OPACITY)
    # the tissue's texture fades behind dense smoke: its local contrast (Laplacian) drops there
    dense = t_left < 0.3
    assert dense.sum() > 50
    contrast = [
        np.abs(cv2.Laplacian(f.left.astype(np.float32).mean(-1), cv2.CV_32F))[dense].mean() for f in (clean, smoky)
    ]
    assert contrast[1] < 0.5 * contrast[0], contrast


def test_smoke_is_deterministic_by_seed_and_evolves_over_frames() -> None:
    _, _, _, a = _smoke_frame(seed=0)
    _, _, _, b = _smoke_frame(seed=0)
    _, _, _, other = _smoke_frame(seed=1)
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.right, b.right)
    assert not np.array_equal(a.left, other.left)
    renderer = Renderer(sample_sequence(0, 0, 160, 128))
    views = [{"depth": np.full((128, 160), 100.0, np.float32)}] * 2
    t0, t1, t20 = (renderer.smoke_medium(t, views)[0][0] for t in (3, 4, 23))
    assert 0 < np.abs(t1 - t0).mean() < np.abs(t20 - t0).mean()  # one volume that moves: next frame close


def test_a_smoke_voxel_is_seen_by_each_view_at_its_own_disparity() -> None:
    renderer = Renderer(sample_sequence(0, 0, 160, 128))
    cam, plume = renderer.cam, renderer.plume
    z = plume.depths(90.0)
    assert len(z) == 8 and (np.diff(z) > 0).all()  # a volume with depth extent, not one plane
    v, u = np.mgrid[20:100, 30:130].astype(np.float32)
    for j in (0, 4, 7):  # the nearest, a middle and the farthest slab
        d = cam.fx * cam.baseline_mm / z[j]
        dx_left, dy = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
        dx_right = (u - d - cam.cx) / cam.fx  # the right pixel u − d of the same voxel
        left = plume.density(j, 5, 0.0 + dx_left * z[j], dy * z[j], float(z[j]))
        right = plume.density(j, 5, cam.baseline_mm + dx_right * z[j], dy * z[j], float(z[j]))
        assert left.std() > 0.05
        np.testing.assert_allclose(right, left, atol=1e-4)
        # and at any other disparity the views disagree: the slab has its own depth
        wrong = plume.density(j, 5, cam.baseline_mm + (u - 0.6 * d - cam.cx) / cam.fx * z[j], dy * z[j], float(z[j]))
        assert np.abs(wrong - left).mean() > 10 * np.abs(right - left).mean()


def test_exposure_mask_holds_the_newly_clipped_pixels() -> None:
    seq = sample_sequence(0, 0, 160, 128)
    renderer = Renderer(seq)
    kinds_seen = set()
    for t in range(12):
        clean = renderer.render(t, OFF)
        exposed = renderer.render(t, only("exposure"))
        factor = exposed.params["exposure"]
        kind = "over" if factor > 1 else "under"
        kinds_seen.add(kind)
        for view, mask in (("left", exposed.mask), ("right", exposed.mask_right)):
            image, before = getattr(exposed, view), getattr(clean, view)
            clipped = ((image == 255) | (image == 0)).any(-1)
            was_clipped = ((before == 255) | (before == 0)).any(-1)
            m = bit(mask, "exposure")
            missed = clipped & ~was_clipped & ~m
            assert not missed.any(), (
                f"frame {t} {view} ({kind}-exposed ×{factor:.2f}): {int(missed.sum())} newly "
                f"clipped pixels outside the exposure mask (brightest channel {np.unique(image[missed].max(-1))[:8]})"
            )
            # and the mask marks nothing but saturated or crushed pixels (brightest channel < 8/255)
            peak = image.max(-1)
            assert ((peak == 255) | (peak < 8))[m].all()
            if kind == "over":
                assert m.any()
        if kinds_seen == {"over", "under"} and t >= 3:
            break
    assert kinds_seen == {"over", "under"}


@pytest.mark.parametrize("artifact", ["motion_blur", "noise"])
def test_global_artifacts_mask_the_whole_frame(artifact: str) -> None:
    renderer = Renderer(sample_sequence(0, 0, 96, 80))
    clean = renderer.render(0, OFF)
    hit = renderer.render(0, only(artifact))
    for view, mask in (("left", hit.mask), ("right", hit.mask_right)):
        assert bit(mask, artifact).all()
        assert not bit(getattr(clean, "mask" if view == "left" else "mask_right"), artifact).any()
        assert np.abs(getattr(hit, view).astype(int) - getattr(clean, view).astype(int)).mean() > 0.5


# --------------------------------------------------------------------------- the benchmark does its job


def test_sgbm_fails_where_the_artifacts_are() -> None:
    matcher = SGBM(block_size=5)
    inside_sum = outside_sum = 0.0
    inside_n = outside_n = 0
    for seed in (0, 1, 2):
        seq = sample_sequence(seed, 0, 320, 256)
        frame = Renderer(seq).render(0, only("specular", "smoke"))
        disparity = matcher(frame.left, frame.right)
        error = np.abs(disparity - true_disparity(frame.depth, seq.camera))
        answered = np.isfinite(disparity)
        artifact = bit(frame.mask, "specular") | bit(frame.mask, "smoke")
        assert artifact.any() and (~artifact).any()
        inside_sum += float(error[answered & artifact].sum())
        inside_n += int((answered & artifact).sum())
        outside_sum += float(error[answered & ~artifact].sum())
        outside_n += int((answered & ~artifact).sum())
    assert inside_n > 1000 and outside_n > 1000
    inside, outside = inside_sum / inside_n, outside_sum / outside_n
    assert inside >= 2.0 * outside, f"SGBM error inside artifacts {inside:.2f} px vs outside {outside:.2f} px"


# --------------------------------------------------------------------------- the command line


def _cli(out: Path, *overrides: str, cwd: Path) -> subprocess.CompletedProcess:
    # run outside the repository: the entry point must find conf/ by itself; Hydra's own run
    # folder goes to tmp too, not into the repository's logs/
    return run_python(
        ["-m", "cmde.cli.synth", f"out={out}", *overrides, f"hydra.run.dir={cwd / 'hydra'}"], cwd=cwd, timeout=120
    )


def _stamps(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob("*")}


def test_cli_renders_another_benchmark_by_its_name(tmp_path: Path) -> None:
    """``cmde-synth benchmark=wild`` renders the wild benchmark (its file's values), with the
    command line's own values over them."""
    out = tmp_path / "wild"
    done = _cli(out, "benchmark=wild", "sequences=2", "frames=1", "width=64", "height=48", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    recorded = json.loads((out / "benchmark.json").read_text())["config"]
    wild = yaml.safe_load((CONFIG_DIR / "benchmark" / "wild.yaml").read_text())
    assert recorded["artifacts"] == wild["artifacts"] and recorded["motion_blur_px"] == wild["motion_blur_px"]
    assert (recorded["sequences"], recorded["frames"], recorded["width"]) == (2, 1, 64)


def test_cli_writes_the_layout_and_caches(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    small = ["sequences=2", "frames=3", "width=96", "height=80", "seed=0"]
    first = _cli(out, *small, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert "wrote" in first.stdout

    recorded = json.loads((out / "benchmark.json").read_text())
    assert recorded["config"]["sequences"] == 2 and recorded["config"]["width"] == 96
    lo, hi = recorded["config"]["depth_range"]
    seqs = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name.startswith("seq_"))
    assert seqs == ["seq_000", "seq_001"]
    split_names = set()
    for split in ("train", "val", "test"):
        names = (out / "splits" / f"{split}.txt").read_text().split()
        assert names and set(names) <= set(seqs)
        split_names |= set(names)
    assert split_names == set(seqs)
    for seq in seqs:
        d = out / seq
        for f in ("calibration.yaml", "keypoints.json", "artifacts.json"):
            assert (d / f).is_file(), f"{seq}/{f} missing"
        cal = files.read_camera(d / "calibration.yaml")
        assert (cal["width"], cal["height"]) == (96, 80) and 4.0 <= cal["baseline_mm"] <= 6.0
        for frame in ("000000", "000001", "000002"):
            left, right = files.read_image(d / "left" / f"{frame}.png"), files.read_image(d / "right" / f"{frame}.png")
            assert left.shape == right.shape == (80, 96, 3)
            raw = cv2.imread(str(d / "gt_depth" / f"{frame}.tiff"), cv2.IMREAD_UNCHANGED)
            assert raw.dtype == np.float32 and raw.shape == (80, 96)
            depth = files.read_depth(d / "gt_depth" / f"{frame}.tiff")
            np.testing.assert_array_equal(depth, raw)
            mask = files.read_mask(d / "masks" / "left" / f"{frame}.png")
            assert files.read_mask(d / "masks" / "right" / f"{frame}.png").shape == mask.shape == (80, 96)
            tissue = (mask & INSTRUMENT) == 0
            assert np.isfinite(depth).all() and (depth > 0).all()
            assert lo <= depth[tissue].min() and depth[tissue].max() <= hi, "tissue depth outside depth_range"
            assert depth.max() <= hi
        assert sorted(p.name for p in (d / "left").iterdir()) == ["000000.png", "000001.png", "000002.png"]

    before = _stamps(out)
    second = _cli(out, *small, cwd=tmp_path)
    assert second.returncode == 0, second.stderr
    assert "up to date" in second.stdout
    assert _stamps(out) == before

    other = _cli(out, *small[:-1], "seed=1", cwd=tmp_path)
    assert other.returncode != 0
    message = other.stdout + other.stderr
    assert "different benchmark" in message and "overwrite=true" in message, message
    assert _stamps(out) == before

    forced = _cli(out, *small[:-1], "seed=1", "overwrite=true", cwd=tmp_path)
    assert forced.returncode == 0, forced.stderr
    assert json.loads((out / "benchmark.json").read_text())["config"]["seed"] == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "partial/old folders left behind"


# --------------------------------------------------------------------------- bad configs


def test_bad_config_names_the_field() -> None:
    with pytest.raises(ValueError, match=r"^SynthConfig: width=8: expected an integer ≥ 32$"):
        SynthConfig(width=8)
    with pytest.raises(ValueError, match=r"^SynthConfig: height=8: expected an integer ≥ 32$"):
        SynthConfig(height=8)
    with pytest.raises(ValueError, match=r"^SynthConfig: artifacts\.specular=1\.5: expected a number in \[0, 1\]$"):
        SynthConfig(artifacts={"specular": 1.5})
    with pytest.raises(ValueError, match=r"^SynthConfig: depth_range=\(150\.0, 30\.0\): expected a list"):
        SynthConfig(depth_range=(150.0, 30.0))
    with pytest.raises(ValueError, match="glare"):
        SynthConfig(artifacts={"specular": 0.5, "glare": 0.2})
    with pytest.raises(ValueError, match="glare"):
        Renderer(sample_sequence(0, 0, 64, 48), probabilities={"glare": 0.2})
    with pytest.raises(ValueError, match="glare"):
        SynthConfig.from_dict({"width": 64, "artifacts": {"glare": 0.2}})


def test_config_without_instruments_is_rejected_or_works(tmp_path: Path) -> None:
    """``max_instruments=0`` passes the config check, so it must generate (no instrument pixels,
    no keypoints) -- or be rejected up front with a ValueError that names the field."""
    try:
        cfg = SynthConfig(sequences=1, frames=1, width=64, height=48, max_instruments=0)
    except ValueError as err:
        assert "max_instruments" in str(err)
        return
    root = generate(tmp_path / "b", cfg)
    mask = files.read_mask(root / "seq_000" / "masks" / "left" / "000000.png")
    assert not (mask & INSTRUMENT).any()
    assert files.read_json(root / "seq_000" / "keypoints.json")["frames"]["000000"]["xyz_mm"] == []


@pytest.mark.parametrize(
    ("counts", "expected"),
    [
        ((4, 1, 1), ([0, 1], [2], [3])),
        ((8, 1, 5), ([0, 1], [2], [3, 4, 5, 6, 7])),  # the default: more test sequences, same train and val
        ((3, 1, 5), ([0], [1], [2])),  # too few: one trains, validation before test
        ((2, 1, 5), ([0], [1], [1])),  # an empty test split reads the validation split
        ((1, 1, 1), ([0], [0], [0])),
    ],
)
def test_splits_count_from_the_end_and_fill_validation_first(counts, expected) -> None:
    sequences, val, test = counts
    splits = SynthConfig(sequences=sequences, val_sequences=val, test_sequences=test).splits()
    assert [splits[k] for k in ("train", "val", "test")] == [[sequence_name(i) for i in e] for e in expected]
