"""Per-sequence sums of per-image quantities: what an interval that resamples a split's sequences
needs (docs/science.md P4, :mod:`cmde.studies.bootstrap`).

Each image adds one row of named columns (its ARE, its keypoints' summed error and count, …)
under its sequence's key; the result is, per sequence, the sum of each column. Every metric of
the split that is a ratio of sums over images (ARE = Σ ARE_image / #images, keypoint MAE =
Σ |error| / #keypoints) is then exact for any draw of sequences: sum the drawn sequences' columns,
then divide. The keys travel as fixed-width UTF-8 rows, so the states are tensors that DDP
concatenates.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

KEY_BYTES = 128  # the longest sequence key, in UTF-8 bytes


def sequence_keys(meta: dict[str, Sequence[str]]) -> list[str]:
    """Each image's sequence key, ``<dataset>/<sequence>``, from a collated batch's ``meta``.

    >>> sequence_keys({"dataset": ["synthetic", "synthetic"], "sequence": ["seq_049", "seq_050"]})
    ['synthetic/seq_049', 'synthetic/seq_050']
    """
    return [f"{d}/{q}" for d, q in zip(meta["dataset"], meta["sequence"], strict=True)]


def encode_keys(keys: Sequence[str]) -> torch.Tensor:
    """``keys`` as a len(keys)×KEY_BYTES uint8 tensor, zero-padded.

    Raises:
        ValueError: A key longer than :data:`KEY_BYTES` bytes.
    """
    rows = torch.zeros(len(keys), KEY_BYTES, dtype=torch.uint8)
    for i, key in enumerate(keys):
        raw = key.encode()
        if len(raw) > KEY_BYTES:
            raise ValueError(f"sequence key {key!r}: {len(raw)} bytes; expected at most {KEY_BYTES}")
        rows[i, : len(raw)] = torch.frombuffer(bytearray(raw), dtype=torch.uint8)
    return rows


def decode_keys(rows: torch.Tensor) -> list[str]:
    """The keys :func:`encode_keys` wrote."""
    return [bytes(row.tolist()).rstrip(b"\0").decode() for row in rows.cpu()]


def _per_sequence_update(keys: Sequence[str], columns: Sequence[str], values: dict[str, torch.Tensor]):
    """A batch's (encoded keys, B×C float64 rows) from one value per image for each column."""
    missing = set(columns) ^ set(values)
    if missing:
        raise ValueError(f"per-sequence columns {sorted(missing)}: expected exactly {list(columns)}")
    rows = torch.stack([values[c].detach().double().reshape(-1) for c in columns], dim=1)
    if len(rows) != len(keys):
        raise ValueError(f"{len(keys)} sequence keys for {len(rows)} images")
    return encode_keys(keys).to(rows.device), rows


def _per_sequence_compute(
    keys: torch.Tensor, rows: torch.Tensor, columns: Sequence[str]
) -> dict[str, dict[str, float]]:
    """Sequence key → column → the sum of its images' values, keys in order."""
    names = decode_keys(keys)
    out: dict[str, dict[str, float]] = {}
    for name in sorted(set(names)):
        mine = rows[torch.tensor([n == name for n in names], device=rows.device)].sum(0)
        out[name] = {c: float(v) for c, v in zip(columns, mine.tolist(), strict=True)}
    return out


def per_sequence(
    keys: Sequence[str], columns: Sequence[str], values: dict[str, torch.Tensor]
) -> dict[str, dict[str, float]]:
    """Functional per-sequence sums (module docstring).

    Args:
        keys: One sequence key per image.
        columns: The columns' names.
        values: Each column's B values, one per image.

    Returns:
        Sequence key → column → sum, the keys sorted.

    Raises:
        ValueError: Columns other than ``columns``, or as many keys as images.

    Examples:
        >>> are, images = torch.tensor([0.25, 0.5, 0.125]), torch.ones(3)
        >>> per_sequence(["s1", "s0", "s1"], ["are", "images"], {"are": are, "images": images})
        {'s0': {'are': 0.5, 'images': 1.0}, 's1': {'are': 0.375, 'images': 2.0}}
    """
    return _per_sequence_compute(*_per_sequence_update(keys, columns, values), columns)


class PerSequence(Metric):
    """Per-sequence sums of per-image columns (module docstring).

    Args:
        columns: The columns' names, each given one value per image to :meth:`update`.
        **kwargs: Passed on to torchmetrics' ``Metric``.
    """

    is_differentiable = False
    higher_is_better = None
    full_state_update = False

    def __init__(self, columns: Sequence[str], **kwargs):
        super().__init__(**kwargs)
        self.columns = tuple(columns)
        self.add_state("keys", default=[], dist_reduce_fx="cat")
        self.add_state("rows", default=[], dist_reduce_fx="cat")

    def update(self, keys: Sequence[str], **values: torch.Tensor) -> None:
        """Add one row per image.

        Args:
            keys: The images' sequence keys.
            **values: Each column's values, one per image.

        Raises:
            ValueError: Columns other than the metric's, or as many keys as images.
        """
        encoded, rows = _per_sequence_update(keys, self.columns, values)
        self.keys.append(encoded)
        self.rows.append(rows)

    def compute(self) -> dict[str, dict[str, float]]:
        """Sequence key → column → the sum over its images ({} before any update)."""
        if isinstance(self.keys, list) and not self.keys:
            return {}
        return _per_sequence_compute(dim_zero_cat(self.keys), dim_zero_cat(self.rows), self.columns)
