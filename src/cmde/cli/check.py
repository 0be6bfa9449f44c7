"""Is a dataset usable? ``cmde-check data=<name> data.root=DIR [label_confidence.required=false]``

Per split it reads every frame as training would (the left view, label and evaluation depth,
the sidecar and its manifest) plus the right view, in parallel workers with a progress bar,
and prints a table: sequences and frames, missing right views, problems, label depth
statistics (valid fraction, min / median / max mm inside the depth range) and sidecar
coverage. Then it lists each problem with the file it is about. Exit status 0 when the tree is
usable, 1 when it is not. It changes nothing in the dataset or its sidecars (Hydra keeps its
usual run folder under ``logs/check``).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from hydra.utils import instantiate
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from cmde.config.runner import Paths, hydra_main
from cmde.config.values import Count
from cmde.core.errors import ConfigError, UserError
from cmde.data.base import DepthReader
from cmde.files import tables

SPLITS = ("train", "val", "test")
LISTED = 30  # problems printed in full


@dataclass
class CheckConfig:
    """``conf/check.yaml``'s own keys (their values are the YAML's)."""

    task_name: str
    paths: Paths
    data: Any
    label_confidence: Any
    num_workers: Count
    ensemble: Any = None  # only names data=synthetic's sidecar folder; ensemble=null leaves it out


@dataclass
class Frame:
    """What checking one frame found."""

    has_right: bool = False
    has_sidecar: bool = False
    valid_fraction: float = 0.0
    depths: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    problems: list[str] = field(default_factory=list)


class FrameCheck(Dataset):
    """Checks one frame of a reader per item (so a DataLoader spreads the reading over workers)."""

    def __init__(self, reader: DepthReader):
        self.reader = reader

    def __len__(self) -> int:
        return len(self.reader)

    def __getitem__(self, i: int) -> Frame:
        reader, ref, found = self.reader, self.reader.frames[i], Frame()
        try:
            sample = reader[i]
            valid = sample["valid"][0].numpy()
            found.valid_fraction = float(valid.mean())
            found.depths = sample["depth"][0].numpy()[valid][::97]  # a subsample keeps the statistics cheap
            found.has_sidecar = bool(sample["ensemble"])
        except UserError as err:
            found.problems.append(str(err))
        found.has_right = ref.right is not None and ref.right.is_file()
        if found.has_right:
            try:
                left, right = reader.left_image(ref), reader.right_image(ref)
                if left.shape != right.shape:
                    found.problems.append(
                        f"right image '{ref.right}': {right.shape[1]}×{right.shape[0]}, expected the "
                        f"left view's {left.shape[1]}×{left.shape[0]}"
                    )
            except UserError as err:
                found.problems.append(str(err))
        return found


def _as_is(frame: Frame) -> Frame:
    return frame


def check_split(reader: DepthReader, workers: int) -> tuple[dict, list[str]]:
    """(one table row, the split's problems)."""
    loader = DataLoader(FrameCheck(reader), batch_size=None, num_workers=workers, collate_fn=_as_is)
    frames = list(tqdm(loader, total=len(reader), desc=f"{reader.dataset} {reader.split}", leave=False))
    depths = np.concatenate([f.depths for f in frames]) if frames else np.zeros(0)
    problems = [p for f in frames for p in f.problems]
    stereo = sum(f.has_right for f in frames)
    row = {
        "sequences": len(reader.sequences),
        "frames": len(frames),
        "no right view": len(frames) - stereo,
        "problems": len(problems),
        "valid %": f"{100 * np.mean([f.valid_fraction for f in frames]):.1f}",
        "depth min/median/max mm": (
            f"{depths.min():.1f} / {np.median(depths):.1f} / {depths.max():.1f}" if depths.size else "–"
        ),
        "sidecars": f"{sum(f.has_sidecar for f in frames)}/{stereo}" if reader.sidecar_root is not None else "–",
    }
    return row, problems


def table(rows: dict[str, dict]) -> str:
    columns = ["split", *next(iter(rows.values()))]
    return tables.markdown(columns, [[split, *row.values()] for split, row in rows.items()])


def report(cfg: CheckConfig) -> tuple[str, list[str]]:
    """(the report's text, its problems) for the ``check`` config."""
    data = cfg.data
    if "root" not in data:
        raise ConfigError(f"data={data.get('name')}: check one dataset at a time (data=<name>), e.g. each member")
    datamodule = instantiate(
        data, prepare=None, root=data.root, sidecar_root=data.get("sidecar_root"), confidence=cfg.label_confidence
    )
    rows, problems = {}, []
    for split in SPLITS:
        try:
            reader = datamodule.make_reader(datamodule.splits[split])
        except UserError as err:
            problems.append(f"{split}: {err}")
            continue
        rows[split], found = check_split(reader, cfg.num_workers)
        problems += [f"{split}: {p}" for p in dict.fromkeys(found)]
    lines = [
        f"{datamodule.name} under {datamodule.root}"
        + (f", sidecars under {datamodule.sidecar_root}" if datamodule.sidecar_root else "")
    ]
    lines += [table(rows)] if rows else []
    lines += [f"problem: {problem}" for problem in problems[:LISTED]]
    lines += [f"… and {len(problems) - LISTED} more problems"] if len(problems) > LISTED else []
    lines.append("usable" if not problems else f"not usable: {len(problems)} problem(s)")
    return "\n".join(lines), problems


@hydra_main("check", CheckConfig)
def main(cfg: CheckConfig) -> None:
    text, problems = report(cfg)
    print(text)
    if problems:
        sys.exit(1)


if __name__ == "__main__":
    main()
