"""Bad input in the real dataset layouts: each case gives one clear error that names the file,
through the path a user takes (reading a sample, the sidecar command, the data checker), and
leaves every file on disk as it was."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import warnings
from pathlib import Path

import commands
import cv2
import layouts
import numpy as np
import pytest
import torch
from hydra.utils import instantiate

from cmde import files
from cmde.cli.check import report
from cmde.config.runner import compose
from cmde.core.errors import DataError
from cmde.training.derived_data import StereoPairs, stereo_pairs, write_sidecars

CPU = {"accelerator": "cpu"}
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> dict[str, Path]:
    """Valid fixtures; the Hamlyn and DaVinci ones with their sidecars."""
    tmp = tmp_path_factory.mktemp("clean")
    bench = layouts.render(tmp / "bench", sequences=6)
    out = {
        "hamlyn": layouts.hamlyn(bench, tmp / "hamlyn"),
        "davinci": layouts.davinci(bench, tmp / "davinci"),
        "microct_se": layouts.microct(bench, tmp / "microct"),
        "scared": layouts.scared(bench, tmp / "scared"),
    }
    ensemble = instantiate(compose("sidecars").ensemble)
    for name in ("hamlyn", "davinci"):
        write_sidecars(datamodule(name, out[name], tmp / f"{name}-sidecars").make_reader("all"), ensemble, trainer=CPU)
        out[f"{name}-sidecars"] = tmp / f"{name}-sidecars"
    return out


def datamodule(name: str, root: Path, sidecars: Path | None = None, *overrides: str):
    sidecar = f"data.sidecar_root={sidecars}" if sidecars else "data.sidecar_root=null"
    return instantiate(compose("train", [f"data={name}", f"data.root={root}", sidecar, *overrides]).data)


def copy(clean: dict, name: str, tmp: Path) -> tuple[Path, Path | None]:
    root = Path(shutil.copytree(clean[name], tmp / name))
    sidecars = clean.get(f"{name}-sidecars")
    return root, None if sidecars is None else Path(shutil.copytree(sidecars, tmp / f"{name}-sidecars"))


def snapshot(tmp: Path) -> dict[str, bytes]:
    return {str(p.relative_to(tmp)): p.read_bytes() for p in sorted(tmp.rglob("*")) if p.is_file()}


def check(name: str, root: Path, sidecars: Path | None, *overrides: str) -> tuple[str, list[str]]:
    sidecar = f"data.sidecar_root={sidecars}" if sidecars else "data.sidecar_root=null"
    return report(compose("check", [f"data={name}", f"data.root={root}", sidecar, "num_workers=0", *overrides]))


def flagged(victim: Path | str, name: str, root: Path, sidecars: Path | None, *overrides: str) -> None:
    """The data checker reports the tree as not usable, with a problem that names ``victim``."""
    text, problems = check(name, root, sidecars, *overrides)
    assert "not usable" in text and any(str(victim) in p for p in problems), text


def fails(tmp: Path, call, *names: str) -> str:
    """``call()`` raises one DataError naming each of ``names`` and changes no file under ``tmp``."""
    before = snapshot(tmp)
    with pytest.raises(DataError) as info:
        call()
    message = str(info.value)
    for name in names:
        assert str(name) in message, message
    assert snapshot(tmp) == before
    return message


def test_a_missing_right_image(clean, tmp_path):
    root, sidecars = copy(clean, "hamlyn", tmp_path)
    victim = root / "rectified05" / "image02" / "0000000001.jpg"
    victim.unlink()
    fails(tmp_path, lambda: datamodule("hamlyn", root, sidecars).make_reader("train"), victim)
    flagged(victim, "hamlyn", root, sidecars)


def test_a_truncated_png(clean, tmp_path):
    root, _ = copy(clean, "microct_se", tmp_path)
    victim = root / "kidney" / "images" / "000001.png"
    victim.write_bytes(victim.read_bytes()[:200])
    reader = datamodule("microct_se", root).make_reader("train")
    reader[0]  # the other frames still load
    fails(tmp_path, lambda: reader[1], victim)
    flagged(victim, "microct_se", root, None)


def test_left_and_right_of_different_sizes(clean, tmp_path):
    root, sidecars = copy(clean, "davinci", tmp_path)
    victim = root / "train" / "image_1" / "000002.png"
    files.write_image(victim, np.zeros((40, 48, 3), np.uint8))
    reader = datamodule("davinci", root, sidecars).make_reader("all")
    pairs = StereoPairs(reader, stereo_pairs(reader))
    fails(tmp_path, lambda: pairs[1], victim, root / "train" / "image_0" / "000002.png")
    text, problems = check("davinci", root, sidecars)
    assert any(str(victim) in p and "48×40" in p for p in problems) and "not usable" in text


def test_depth_of_the_wrong_dtype(clean, tmp_path):
    root, _ = copy(clean, "microct_se", tmp_path)
    victim = root / "kidney" / "depth" / "000001.tiff"
    victim.unlink()
    victim = victim.with_suffix(".png")
    cv2.imwrite(str(victim), np.full((80, 96), 50, np.uint8))
    reader = datamodule("microct_se", root).make_reader("train")
    assert "expected uint16 or float" in fails(tmp_path, lambda: reader[1], victim)
    flagged(victim, "microct_se", root, None)


def test_an_all_invalid_depth_frame(clean, tmp_path):
    root, _ = copy(clean, "microct_se", tmp_path)
    victim = root / "kidney" / "depth" / "000000.tiff"
    files.write_depth(victim, np.zeros((80, 96), np.float32))
    reader = datamodule("microct_se", root).make_reader("train")
    assert "no label pixel" in fails(tmp_path, lambda: reader[0], victim)
    flagged(victim, "microct_se", root, None)


def test_an_empty_split(clean, tmp_path):
    root, sidecars = copy(clean, "davinci", tmp_path)
    dm = datamodule("davinci", root, sidecars, "data.reader.val_fraction=0")
    assert "no frames for split 'val'" in fails(tmp_path, lambda: dm.make_reader("val"), root)
    flagged(
        f"davinci root '{root}': no frames for split 'val'", "davinci", root, sidecars, "data.reader.val_fraction=0"
    )
    hamlyn, _ = copy(clean, "hamlyn", tmp_path)
    dm = datamodule("hamlyn", hamlyn, None, "data.reader.splits.test=[rectified77]")
    assert "none of which it holds" in fails(tmp_path, lambda: dm.make_reader("test"), hamlyn)


def test_a_sidecar_of_the_wrong_shape(clean, tmp_path):
    root, sidecars = copy(clean, "hamlyn", tmp_path)
    victim = sidecars / "rectified05" / "image01" / "0000000000.png"
    files.write_sidecar(victim, np.full((40, 48), 5.0), np.full((40, 48), 0.1), np.full((40, 48), 5))
    reader = datamodule("hamlyn", root, sidecars).make_reader("train")
    fails(tmp_path, lambda: reader[0], victim)
    flagged(victim, "hamlyn", root, sidecars)


def test_a_stale_manifest(clean, tmp_path):
    root, sidecars = copy(clean, "hamlyn", tmp_path)
    shutil.rmtree(root / "rectified20")  # the frames changed since the sidecars were written
    reader = datamodule("hamlyn", root, sidecars).make_reader("train")
    message = fails(tmp_path, lambda: reader[0], sidecars / files.MANIFEST_NAME)
    assert "other frames" in message and f"data.sidecar_root={sidecars} overwrite=true" in message
    flagged(sidecars / files.MANIFEST_NAME, "hamlyn", root, sidecars)
    # the command the message names replaces the root, and then the frames read
    ensemble = instantiate(compose("sidecars").ensemble)
    assert (
        write_sidecars(datamodule("hamlyn", root, sidecars).make_reader("all"), ensemble, overwrite=True, trainer=CPU)
        == 8
    )
    assert datamodule("hamlyn", root, sidecars).make_reader("train")[0]["ensemble"] is True


def test_a_changed_calibration_makes_the_sidecars_stale(clean, tmp_path):
    """SCARED's views are rectified from their calibration, so the calibration is part of what
    its sidecars were made from."""
    root, _ = copy(clean, "scared", tmp_path)
    sidecars = tmp_path / "scared-sidecars"
    write_sidecars(
        datamodule("scared", root, sidecars).make_reader("all"), instantiate(compose("sidecars").ensemble), trainer=CPU
    )
    calibration = root / "dataset_1" / "keyframe_1" / "endoscope_calibration.yaml"
    storage = cv2.FileStorage(str(calibration), cv2.FILE_STORAGE_READ)
    rig = {k: storage.getNode(k).mat() for k in ("M1", "D1", "M2", "D2", "R", "T")}
    storage.release()
    size = calibration.stat().st_size
    layouts.write_storage(calibration, rig | {"T": rig["T"] * 1.02})  # a recalibrated baseline
    assert calibration.stat().st_size == size  # (the same size: only its content tells)
    reader = datamodule("scared", root, sidecars).make_reader("train")
    assert "other frames" in fails(tmp_path, lambda: reader[0], sidecars / files.MANIFEST_NAME)


def test_broken_calibrations(clean, tmp_path):
    root, _ = copy(clean, "hamlyn", tmp_path)
    garbled = root / "calibration" / "05" / "intrinsics.txt"
    garbled.write_text("fx 0 cx\n")
    reader = datamodule("hamlyn", root, None, "label_confidence.required=false").make_reader("train")
    fails(tmp_path, lambda: reader[0], garbled)
    no_baseline = root / "calibration" / "01" / "extrinsics.txt"
    no_baseline.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    reader = datamodule("hamlyn", root, None, "label_confidence.required=false").make_reader("val")
    assert "non-zero translation" in fails(tmp_path, lambda: reader[0], no_baseline.parent)
    scared, _ = copy(clean, "scared", tmp_path)
    swapped = scared / "dataset_7" / "keyframe_1" / "endoscope_calibration.yaml"
    storage = cv2.FileStorage(str(swapped), cv2.FILE_STORAGE_READ)
    rig = {k: storage.getNode(k).mat() for k in ("M1", "D1", "M2", "D2", "R", "T")}
    storage.release()
    layouts.write_storage(swapped, rig | {"T": -rig["T"]})  # the right camera on the left: views swapped
    reader = datamodule("scared", scared, None, "label_confidence.required=false").make_reader("val")
    assert "views swapped" in fails(tmp_path, lambda: reader[0], swapped)


def test_a_missing_sidecar_names_the_command_unless_not_required(clean, tmp_path):
    root, sidecars = copy(clean, "hamlyn", tmp_path)
    victim = sidecars / "rectified05" / "image01" / "0000000001.png"
    victim.unlink()
    reader = datamodule("hamlyn", root, sidecars).make_reader("train")
    message = fails(tmp_path, lambda: reader[1], victim)
    assert f"cmde-sidecars data=hamlyn data.root={root}" in message
    lenient = datamodule("hamlyn", root, sidecars, "label_confidence.required=false").make_reader("train")
    with pytest.warns(UserWarning, match="label_confidence.required=false"):
        sample = lenient[1]
    assert sample["ensemble"] is False and (sample["confidence"] == 1).all()
    assert lenient[0]["ensemble"] is True
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once: a second missing frame and a new reader stay quiet
        lenient[1]
        datamodule("hamlyn", root, sidecars, "label_confidence.required=false").make_reader("train")[1]


@pytest.mark.parametrize("name", ["hamlyn", "davinci", "microct_se", "scared"])
def test_the_checker_passes_each_valid_fixture(clean, name):
    sidecars = clean.get(f"{name}-sidecars")
    text, problems = check(name, clean[name], sidecars, *([] if sidecars else ["label_confidence.required=false"]))
    assert problems == [] and text.endswith("usable"), text
    assert "| train |" in text and "| test |" in text


def test_the_checker_command(clean, tmp_path):
    root, sidecars = copy(clean, "hamlyn", tmp_path)
    cmd = [
        "-m",
        "cmde.cli.check",
        "data=hamlyn",
        f"data.root={root}",
        f"data.sidecar_root={sidecars}",
        f"paths.log_dir={tmp_path / 'logs'}",
    ]
    ok = commands.run(cmd, cwd=tmp_path, timeout=300)
    assert ok.returncode == 0 and "| val | 4 | 8 | 0 | 0 |" in ok.stdout and ok.stdout.strip().endswith("usable")
    victim = root / "rectified19" / "depth01" / "0000000001.png"
    victim.write_bytes(b"not a png")
    broken = commands.run(cmd, cwd=tmp_path, timeout=300)
    assert broken.returncode == 1 and str(victim) in broken.stdout and "not usable" in broken.stdout


# ---- NaN / negative depth, corrupt sidecars ----------------------------------------------------


def test_nan_and_negative_depth_are_invalid_pixels_and_an_all_nan_frame_is_refused(clean, tmp_path):
    root, _ = copy(clean, "microct_se", tmp_path)
    victim = root / "kidney" / "depth" / "000000.tiff"
    depth = files.read_depth(victim)
    depth[:20], depth[20:30] = np.nan, -5.0
    cv2.imwrite(str(victim), depth.astype(np.float32))  # raw float TIFF (write_depth would zero them)
    sample = datamodule("microct_se", root).make_reader("train")[0]
    assert not sample["valid"][0, :30].any() and sample["valid"][0, 30:].any()
    assert torch.isfinite(sample["depth"]).all()
    cv2.imwrite(str(victim), np.full(depth.shape, np.nan, np.float32))
    reader = datamodule("microct_se", root).make_reader("train")
    assert "no label pixel" in fails(tmp_path, lambda: reader[0], victim)


def test_a_sidecar_that_is_not_an_image(clean, tmp_path):
    root, sidecars = copy(clean, "hamlyn", tmp_path)
    victim = sidecars / "rectified05" / "image01" / "0000000000.png"
    victim.write_bytes(b"\x89PNG garbage")
    reader = datamodule("hamlyn", root, sidecars).make_reader("train")
    fails(tmp_path, lambda: reader[0], victim)
    flagged(victim, "hamlyn", root, sidecars)


# ---- the disk: full, read-only ------------------------------------------------------------------


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EACCES])
def test_a_full_disk_or_read_only_folder_mid_sidecar_pass_keeps_what_was_written(clean, tmp_path, monkeypatch, err):
    """Simulated: the third sidecar file fails to land. The error names it; the two written
    before are whole and decode; no temp file is left; rerunning finishes the rest."""
    root, _ = copy(clean, "davinci", tmp_path)
    sidecars = tmp_path / "sidecars"
    reader = datamodule("davinci", root, sidecars).make_reader("all")
    ensemble = instantiate(compose("sidecars").ensemble)
    real_replace, calls = os.replace, []

    def failing_replace(src, dst):
        if str(dst).endswith(".png"):
            calls.append(dst)
            if len(calls) == 3:
                raise OSError(err, os.strerror(err), str(dst))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(DataError) as info:
        write_sidecars(reader, ensemble, trainer=CPU)
    assert str(calls[2]) in str(info.value) and os.strerror(err) in str(info.value)
    assert not [p for p in sidecars.rglob("*") if ".tmp-" in p.name]
    for done in calls[:2]:
        files.read_sidecar(done)
    monkeypatch.setattr(os, "replace", real_replace)
    write_sidecars(reader, ensemble, trainer=CPU)
    assert (
        report(
            compose("check", ["data=davinci", f"data.root={root}", f"data.sidecar_root={sidecars}", "num_workers=0"])
        )[1]
        == []
    )


def test_an_unwritable_file_keeps_its_old_content(tmp_path, monkeypatch):
    target = tmp_path / "metrics.json"
    files.write_json(target, {"kept": 1})
    monkeypatch.setattr(os, "replace", lambda src, dst: (_ for _ in ()).throw(PermissionError(errno.EROFS, "ro")))
    with pytest.raises(DataError, match=r"metrics\.json': cannot write it \(Read-only file system\)"):
        files.write_json(target, {"kept": 2})
    assert files.read_json(target) == {"kept": 1} and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


# ---- configs and command-line arguments ---------------------------------------------------------


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return commands.run([*args, f"paths.log_dir={cwd / 'logs'}"], cwd=cwd, timeout=600)


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
    (line,) = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    return line


SLOW = pytest.mark.slow  # the schema's own test checks every key in-process; one value per kind runs here


@pytest.mark.parametrize(
    "override, key",
    [
        ("label_confidence.sigma=0", "label_confidence.sigma"),
        pytest.param("label_confidence.w_ref=-640", "label_confidence.w_ref", marks=SLOW),
        ("data.reader.label=stereo", "data.reader.label"),
        pytest.param("loss.silog=-1", "loss.silog=-1", marks=SLOW),
        pytest.param("model.encoder=vitx", "model.encoder", marks=SLOW),
        pytest.param("data.batch_size=64", "data.batch_size=64", marks=SLOW),  # renders the benchmark first
        pytest.param("callbacks.resume.every_n_train_steps=0", "callbacks.resume.every_n_train_steps=0", marks=SLOW),
    ],
)
def test_bad_config_values_name_their_key(tmp_path, override, key):
    line = one_error_line(
        cli(str(ROOT / "train.py"), "experiment=smoke", "trainer.enable_progress_bar=false", override, cwd=tmp_path)
    )
    assert key in line, line


def test_an_unknown_dataset_lists_the_known_ones(tmp_path):
    proc = cli(str(ROOT / "train.py"), "data=nonesuch", cwd=tmp_path)
    assert proc.returncode != 0 and "Could not find 'data/nonesuch'" in proc.stderr and "hamlyn" in proc.stderr


def test_a_missing_dataset_root(tmp_path):
    line = one_error_line(
        cli(
            str(ROOT / "train.py"), "experiment=smoke", "data=hamlyn", f"data.root={tmp_path / 'nowhere'}", cwd=tmp_path
        )
    )
    assert f"'{tmp_path / 'nowhere'}': not found" in line and "data.root" in line


# ---- checkpoints --------------------------------------------------------------------------------


class Payload:
    """Unpickling this creates ``marker``: what a checkpoint carrying code would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return Path.touch, (self.marker,)


def payload_checkpoint(tmp: Path) -> tuple[Path, Path]:
    marker, path = tmp / "payload-ran", tmp / "payload.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1)}, "global_step": 3, "extra": Payload(marker)}, path)
    return path, marker


@pytest.mark.parametrize("entry", ["load_depth_anything", "load_unimatch"])
def test_a_pickle_payload_is_refused_by_the_loaders(tmp_path, entry):
    from cmde.models import load_depth_anything
    from cmde.stereo.unimatch import load_unimatch

    path, marker = payload_checkpoint(tmp_path)
    with pytest.raises(DataError, match=r"payload\.ckpt.*not a readable PyTorch file"):
        {"load_depth_anything": load_depth_anything, "load_unimatch": load_unimatch}[entry](path)
    assert not marker.exists()


@pytest.mark.parametrize("entry", ["evaluate", pytest.param("predict", marks=SLOW), pytest.param("resume", marks=SLOW)])
def test_a_pickle_payload_is_refused_by_the_commands(tmp_path, entry):
    """Every command reads checkpoints through the same reader (the loaders' test above)."""
    path, marker = payload_checkpoint(tmp_path)
    image = files.write_image(tmp_path / "frame.png", np.zeros((28, 28, 3), np.uint8))
    args = {
        "evaluate": ["-m", "cmde.cli.evaluate", f"ckpt={path}", "data=synthetic_smoke"],
        "predict": ["-m", "cmde.cli.predict", f"ckpt={path}", f"input={image}", f"out={tmp_path / 'out'}"],
        "resume": [str(ROOT / "train.py"), "experiment=smoke", f"ckpt_path={path}"],
    }[entry]
    line = one_error_line(cli(*args, cwd=tmp_path))
    assert str(path) in line and "not a readable PyTorch file" in line
    assert not marker.exists()


@pytest.mark.slow  # the reader's truncation error is tested in-process (test_file_errors)
def test_a_truncated_checkpoint_to_resume_from(tmp_path):
    path = tmp_path / "last.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1000)}, "global_step": 3}, path)
    path.write_bytes(path.read_bytes()[:300])
    line = one_error_line(cli(str(ROOT / "train.py"), "experiment=smoke", f"ckpt_path={path}", cwd=tmp_path))
    assert f"ckpt_path '{path}': not a readable PyTorch file" in line


def test_a_checkpoint_of_another_model_to_resume_from(tmp_path):
    member = tmp_path / "member.pth"
    torch.save({"model": {"w": torch.zeros(1)}, "seed": 0, "config": "scale1"}, member)
    line = one_error_line(cli(str(ROOT / "train.py"), "experiment=smoke", f"ckpt_path={member}", cwd=tmp_path))
    assert line == f"error: ckpt_path '{member}': not a Lightning training checkpoint (no global_step)"
