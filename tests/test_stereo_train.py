"""Stereo members: the official sequence loss, stereo-safe augmentation, fine-tuning from
scratch on a tiny synthetic set, starting from an official-layout checkpoint, members per seed
through the CLI, and the UniMatch ensemble writing sidecars — in one process and as a 2-process
CPU DDP run (gloo)."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
from pathlib import Path

import commands
import numpy as np
import pytest
import torch
from hydra.utils import instantiate

from cmde import files
from cmde.config.runner import compose
from cmde.data.sample import image_tensor
from cmde.data.stereokp import StereoKP
from cmde.stereo.data import StereoAugment, StereoPairsWithDisparity
from cmde.stereo.ensemble import combine
from cmde.stereo.unimatch import GMStereo, load_unimatch
from cmde.stereo.unimatch.model import normalize
from cmde.synth import SynthConfig, generate
from cmde.training.stereo_module import StereoMember, disparity_errors, sequence_loss

ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def test_sequence_loss_weights_and_mask():
    gt = torch.tensor([[[1.0, 2.0, 0.0, 500.0]]])  # 0 and ≥ max_disparity are masked out
    p1 = torch.tensor([[[1.0, 4.0, 9.0, 9.0]]])  # smooth-L1 on the valid pair: (0 + 1.5) / 2
    p2 = torch.tensor([[[1.5, 2.0, 9.0, 9.0]]])  # (0.125 + 0) / 2
    expected = 0.9 * 0.75 + 1.0 * 0.0625
    assert sequence_loss([p1, p2], gt, max_disparity=400, gamma=0.9).item() == pytest.approx(expected)
    assert sequence_loss([p1], torch.zeros_like(gt)).item() == 0.0
    errors = disparity_errors(torch.tensor([[1.0, 6.0, 3.0]]), torch.tensor([[1.0, 2.0, 0.0]]))
    assert errors["epe"].item() == pytest.approx(2.0) and errors["bad3"].item() == pytest.approx(0.5)


def test_augmentation_is_stereo_safe():
    torch.manual_seed(0)
    left, right = torch.rand(3, 40, 60), torch.rand(3, 40, 60)
    disp = torch.arange(60.0).repeat(40, 1)[None]
    aug = StereoAugment(crop=(32, 48), scale=(1.5, 1.5), jitter=0.0, asymmetric_p=0.0, vflip_p=0.0)
    out = aug({"left": left, "right": right, "disparity": disp})
    assert out["left"].shape == out["right"].shape == (3, 32, 48) and out["disparity"].shape == (1, 32, 48)
    # x-only scaling by 1.5: disparities grow by 1.5 and keep increasing to the right (no horizontal flip)
    row = out["disparity"][0, 0]
    assert (row[1:] >= row[:-1]).all() and row.max() <= 59 * 1.5 + 1e-4 and row.min() >= 0
    flipped = StereoAugment(crop=(40, 60), scale=(1.0, 1.0), jitter=0.0, vflip_p=1.0)(
        {"left": left, "right": right, "disparity": disp + torch.arange(40.0)[:, None]}
    )
    assert torch.allclose(flipped["left"], left.flip(-2), atol=1e-6)
    assert torch.allclose(flipped["right"], right.flip(-2), atol=1e-6)
    assert torch.equal(flipped["disparity"], (disp + torch.arange(40.0)[:, None]).flip(-2))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return generate(
        tmp_path_factory.mktemp("stereo") / "bench",
        SynthConfig(sequences=3, frames=3, width=96, height=64, seed=1, max_instruments=1),
    )


@pytest.mark.slow  # 20 s; the default suite fine-tunes the members per seed (below)
def test_fine_tuning_from_scratch_lowers_loss_and_epe(tiny):
    torch.manual_seed(0)
    data = StereoPairsWithDisparity(StereoKP(tiny, split="train"))
    batch = torch.utils.data.default_collate([data[i] for i in range(len(data))])
    member = StereoMember("scale1", lr=1e-3)
    opt = torch.optim.AdamW(member.parameters(), lr=1e-3, weight_decay=1e-4)
    gt = batch["disparity"][:, 0]

    def evaluate() -> tuple[float, float]:
        member.model.train()
        with torch.no_grad():
            loss = sequence_loss(member.model(normalize(batch["left"]), normalize(batch["right"])), gt)
            epe = disparity_errors(member.model.predict_disparity(batch["left"], batch["right"])[:, 0], gt)["epe"]
        return loss.item(), epe.item()

    loss0, epe0 = evaluate()
    member.model.train()
    for _ in range(30):
        loss = sequence_loss(member.model(normalize(batch["left"]), normalize(batch["right"])), gt)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(member.parameters(), 1.0)
        opt.step()
    loss1, epe1 = evaluate()
    assert loss1 < 0.7 * loss0 and epe1 < 0.8 * epe0, (loss0, loss1, epe0, epe1)


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    proc = commands.run(args, cwd=cwd, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


TINY_DATA = [
    "data.prepare.benchmark.sequences=3",
    "data.prepare.benchmark.frames=2",
    "data.prepare.benchmark.width=96",
    "data.prepare.benchmark.height=64",
    "data.root=${paths.cache_dir}/tiny",
    "data.sidecar_root=${paths.cache_dir}/sidecars/tiny",
]


def official_training_checkpoint(path: Path) -> Path:
    """A checkpoint in the layout of upstream's training output: the official model keys under
    "model", next to the optimizer state, step and epoch (random weights)."""
    model = GMStereo("scale1", seed=7)
    optimizer = torch.optim.AdamW(model.parameters())
    torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": 1000, "epoch": 3}, path)
    return path


def test_member_starts_from_an_official_checkpoint(tmp_path):
    path = official_training_checkpoint(tmp_path / "gmstereo-scale1-sceneflow.pth")
    member = StereoMember("scale1", checkpoint=str(path))
    reference = torch.load(path, weights_only=True)["model"]
    assert member.model.state_dict().keys() == reference.keys()
    assert all(torch.equal(v, reference[k]) for k, v in member.model.state_dict().items())
    assert member.model.describe()["checkpoint_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def members(tmp_path_factory):
    """Two scale1 members, one per seed, fine-tuned from one official-layout checkpoint by the
    real CLI (a Hydra multirun)."""
    tmp = tmp_path_factory.mktemp("members")
    start = official_training_checkpoint(tmp / "gmstereo-scale1.pth")
    _run(
        [
            "-m",
            "cmde.cli.train_stereo",
            "-m",
            "seed=0,1",
            f"paths.log_dir={tmp}",
            *TINY_DATA,
            "stereo_data.num_workers=0",
            f"member.checkpoint={start}",
            "stereo_data.batch_size=2",
            "stereo_data.augment.crop=[48,64]",
            "trainer.max_steps=4",
            "trainer.val_check_interval=2",
            "trainer.enable_progress_bar=false",
        ],
        tmp,
    )
    runs = sorted(tmp.glob("train_stereo/multiruns/*/*/metrics.json"))
    return tmp, [json.loads(p.read_text()) for p in runs]


def test_members_per_seed_leave_loadable_checkpoints(members):
    _, runs = members
    assert [r["seed"] for r in runs] == [0, 1]
    for r in runs:
        assert {"val/epe", "val/bad3"} <= set(r["before"]) and {"val/epe", "val/bad3"} <= set(r["after"])
        model = load_unimatch(r["member"], "scale1")
        assert model.describe()["seed"] == r["seed"] and len(model.describe()["checkpoint_sha256"]) == 64
    # both start from the same checkpoint (same validation errors before), and the seeds
    # (data order, augmentation) give different members
    assert runs[0]["before"] == runs[1]["before"] and runs[0]["after"] != runs[0]["before"]
    a, b = (load_unimatch(r["member"], "scale1").state_dict() for r in runs)
    assert any(not torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow  # 30 s: 2-process DDP, with the other DDP tests
def test_unimatch_ensemble_sidecars_one_process_and_ddp(members):
    tmp, runs = members
    checkpoints = "[" + ",".join(r["member"] for r in runs) + "]"
    common = [
        "-m",
        "cmde.cli.sidecars",
        f"paths.log_dir={tmp}",
        *TINY_DATA,
        "ensemble=unimatch",
        f"ensemble.checkpoints={checkpoints}",
        "ensemble.config=scale1",
        "num_workers=0",
        "trainer.accelerator=cpu",
    ]
    one = tmp / "cache" / "sidecars" / "one"
    two = tmp / "cache" / "sidecars" / "two"
    _run([*common, f"data.sidecar_root={one}"], tmp)
    _run([*common, f"data.sidecar_root={two}", "trainer.devices=2", "trainer.strategy=ddp"], tmp)
    manifest = files.read_manifest(one)
    assert manifest["K"] == 2 and [m["seed"] for m in manifest["members"]] == [0, 1]
    assert all(m["type"] == "unimatch" and len(m["checkpoint_sha256"]) == 64 for m in manifest["members"])
    scale = manifest["disparity_scale"]
    first = {p.relative_to(one): files.read_sidecar(p, scale) for p in sorted(one.rglob("*.png"))}
    second = {p.relative_to(two): files.read_sidecar(p, scale) for p in sorted(two.rglob("*.png"))}
    assert len(first) == 3 * 2 and first.keys() == second.keys()
    for key in first:  # the same sidecars, up to float round-off between 1 and 2 processes
        np.testing.assert_allclose(first[key]["disparity_mean"], second[key]["disparity_mean"], atol=2.0 / scale)
        np.testing.assert_allclose(first[key]["disparity_var"], second[key]["disparity_var"], rtol=1e-2, atol=1e-5)
    # the sidecars equal the members run directly on a frame
    frame = sorted((tmp / "cache" / "tiny").glob("seq_000/left/*.png"))[0]
    left = image_tensor(files.read_image(frame))[None]
    right = image_tensor(files.read_image(frame.parent.parent / "right" / frame.name))[None]
    d = torch.stack([load_unimatch(r["member"], "scale1").predict_disparity(left, right)[0, 0] for r in runs])
    side = files.read_sidecar(
        files.sidecar_path(one, frame.relative_to(tmp / "cache" / "tiny")), manifest["disparity_scale"]
    )
    # (up to the format's precision and float round-off between this process and the CLI's threads)
    np.testing.assert_allclose(side["disparity_mean"], d.mean(0).numpy(), atol=0.5 / manifest["disparity_scale"] + 1e-3)
    var = ((d - d.mean(0)) ** 2).mean(0).numpy()
    np.testing.assert_allclose(side["disparity_var"], var, rtol=2e-4, atol=3e-3)
    # a rerun writes nothing new, also with the member checkpoints moved (same sha256)
    assert "(0 written now" in _run([*common, f"data.sidecar_root={one}"], tmp).stdout
    moved = tmp / "moved"
    moved.mkdir()
    paths = [shutil.copy(r["member"], moved / f"member{i}.pth") for i, r in enumerate(runs)]
    rerun = [*common, f"ensemble.checkpoints=[{','.join(map(str, paths))}]", f"data.sidecar_root={one}"]
    assert "(0 written now" in _run(rerun, tmp).stdout
    moved_manifest = files.read_manifest(one)
    assert [m["checkpoint"] for m in moved_manifest["members"]] == [str(p) for p in paths]
    assert moved_manifest["created"] == manifest["created"]


def test_mixed_ensemble_of_gmstereo_and_sgbm_through_the_cli(members):
    tmp, runs = members
    root = tmp / "cache" / "sidecars" / "mixed"
    _run(
        [
            "-m",
            "cmde.cli.sidecars",
            f"paths.log_dir={tmp}",
            *TINY_DATA,
            "ensemble=mixed",
            f"ensemble.checkpoints=[{','.join(r['member'] for r in runs)}]",
            "ensemble.config=scale1",
            "num_workers=0",
            "trainer.accelerator=cpu",
            f"data.sidecar_root={root}",
        ],
        tmp,
    )
    manifest = files.read_manifest(root)
    assert [m["type"] for m in manifest["members"]] == ["unimatch", "unimatch", "sgbm", "sgbm"]
    assert manifest["K"] == 4 and manifest["combine"]["min_members"] == 2
    # one frame against the four members run directly and the documented combine rule
    frame = sorted((tmp / "cache" / "tiny").glob("seq_000/left/*.png"))[0]
    images = [files.read_image(f) for f in (frame, frame.parent.parent / "right" / frame.name)]
    left, right = (image_tensor(im)[None] for im in images)
    ensemble = instantiate(
        compose(
            "sidecars",
            [
                "ensemble=mixed",
                "ensemble.config=scale1",
                f"ensemble.checkpoints=[{','.join(r['member'] for r in runs)}]",
            ],
        ).ensemble
    )
    with torch.inference_mode():
        disparities = ensemble.member_disparities(left, right)[:, 0]
    mean, var, count = (t.numpy() for t in combine(disparities, manifest["combine"]["min_members"]))
    side = files.read_sidecar(
        files.sidecar_path(root, frame.relative_to(tmp / "cache" / "tiny")), manifest["disparity_scale"]
    )
    np.testing.assert_allclose(side["disparity_mean"], mean, atol=0.5 / manifest["disparity_scale"] + 1e-3)
    np.testing.assert_allclose(side["disparity_var"], var, rtol=2e-4, atol=3e-3)
    # GMStereo always answers, so every pixel has a label and at least the two GMStereo answers;
    # SGBM rejects some pixels, which the sidecar counts
    answered = (torch.isfinite(disparities) & (disparities > 0)).sum(0).numpy()
    np.testing.assert_array_equal(side["answered"], answered)
    np.testing.assert_array_equal(count, answered)
    assert (side["disparity_mean"] > 0).all() and (answered >= 2).all() and (answered < 4).mean() > 0.01
