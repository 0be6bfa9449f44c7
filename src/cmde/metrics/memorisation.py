"""How much of its wrong labels a model has learnt: the memorisation rate (docs/science.md).

On training frames with a label ``y`` and the true depth ``t``, a label pixel is *wrong* where
its relative error exceeds ``outlier``: |y − t| / t > 0.1. The model *memorised* it where its
prediction ``p`` — aligned per image to the true depth on all valid pixels, as ARE is — lies
closer to the label than to the truth: |p − y| < |p − t|. The rate is memorised / wrong, pooled
over the pixels of every image, overall and inside each region of a bit mask (the synthetic
benchmark's artifact masks; bit i is region ``names[i]``, mask 0 is clean, a negative mask counts
only overall). A region without a wrong label is absent from the result, not 0.

The rate also counts a prediction that is merely accurate on the label's side of the midpoint,
so a model that never saw a wrong label scores above 0. The **slope** does not: over the wrong
pixels, the least-squares slope through the origin of the prediction's relative error on the
label's, Σ e_p·e_y / Σ e_y² with e_p = (p − t)/t and e_y = (y − t)/t — 0 when the model ignores
the wrong labels (p = t), 1 when it copies them (p = y) (``memorisation_slope``; docs/science.md
P10). :func:`image_slope_sums` gives each image's two sums, so that an interval can resample
images or sequences.
"""

from __future__ import annotations

import torch
from torchmetrics import Metric

from cmde.metrics.depth import align_image, check_batch
from cmde.metrics.regions import CLEAN

OUTLIER = 0.1  # relative label error above which a label pixel counts as wrong


def _image_pixels(
    p_img: torch.Tensor, y_img: torch.Tensor, t_img: torch.Tensor, min_depth, max_depth, alignment, outlier
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None:
    """One image's (wrong label pixels, the aligned prediction, the truth), or None without a known pixel."""
    known = (t_img > min_depth) & (t_img < max_depth) & torch.isfinite(p_img)
    if not known.any():
        return None
    p = torch.zeros_like(t_img)
    p[known] = align_image(p_img[known], t_img[known], alignment).clamp(min_depth, max_depth)
    labelled = known & (y_img > min_depth) & (y_img < max_depth)
    return labelled & ((y_img - t_img).abs() > outlier * t_img), p, t_img


def _slope_terms(
    bad: torch.Tensor, p: torch.Tensor, y: torch.Tensor, t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The prediction's and the label's relative errors e_p, e_y on the wrong pixels (0 elsewhere)."""
    return torch.where(bad, (p - t) / t, 0.0).double(), torch.where(bad, (y - t) / t, 0.0).double()


def _memorisation_update(
    pred: torch.Tensor,
    label: torch.Tensor,
    truth: torch.Tensor,
    regions: torch.Tensor | None,
    bits: int,
    min_depth: float,
    max_depth: float,
    alignment: str = "median",
    outlier: float = OUTLIER,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-batch (wrong, memorised, Σ e_p·e_y, Σ e_y²), one entry per bit, then clean, then every pixel."""
    check_batch(pred=pred, target=label)
    check_batch(pred=pred, target=truth)
    wrong = torch.zeros(bits + 2, dtype=torch.long, device=pred.device)
    memorised = torch.zeros_like(wrong)
    products = torch.zeros(bits + 2, dtype=torch.float64, device=pred.device)
    squares = torch.zeros_like(products)
    powers = 2 ** torch.arange(bits, device=pred.device)
    for i, (p_img, y_img, t_img) in enumerate(zip(pred.float(), label.float(), truth.float(), strict=True)):
        pixels = _image_pixels(p_img, y_img, t_img, min_depth, max_depth, alignment, outlier)
        if pixels is None:
            continue
        bad, p, t = pixels
        kept = bad & ((p - y_img).abs() < (p - t).abs())
        e_p, e_y = _slope_terms(bad, p, y_img, t)
        member = [bad.new_ones(bad.shape)]
        if regions is not None and (regions[i] >= 0).all():
            m = regions[i].long()
            member = [(m & b) > 0 for b in powers] + [m == 0] + member
        else:
            member = [bad.new_zeros(bad.shape)] * (bits + 1) + member
        inside = torch.stack(member).flatten(1)
        wrong += (inside & bad.flatten()).sum(1)
        memorised += (inside & kept.flatten()).sum(1)
        products += (inside * (e_p * e_y).flatten()).sum(1)
        squares += (inside * (e_y * e_y).flatten()).sum(1)
    return wrong, memorised, products, squares


def image_slope_sums(
    pred: torch.Tensor,
    label: torch.Tensor,
    truth: torch.Tensor,
    min_depth: float = 1e-3,
    max_depth: float = float("inf"),
    alignment: str = "median",
    outlier: float = OUTLIER,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each image's Σ e_p·e_y and Σ e_y² over its wrong label pixels (module docstring).

    Args:
        pred: B×1×H×W predicted depth (mm).
        label: B×1×H×W training label (mm).
        truth: B×1×H×W true depth (mm).
        min_depth: Lower end of the valid depth range (mm, exclusive).
        max_depth: Upper end of the valid depth range (mm, exclusive).
        alignment: How each image's prediction is aligned to the truth.
        outlier: The relative label error above which a label pixel is wrong.

    Returns:
        Two float64 tensors of B values; the slope of any set of images is Σ of the first over Σ
        of the second.
    """
    check_batch(pred=pred, target=label)
    check_batch(pred=pred, target=truth)
    products = torch.zeros(len(pred), dtype=torch.float64, device=pred.device)
    squares = torch.zeros_like(products)
    for i, (p_img, y_img, t_img) in enumerate(zip(pred.float(), label.float(), truth.float(), strict=True)):
        pixels = _image_pixels(p_img, y_img, t_img, min_depth, max_depth, alignment, outlier)
        if pixels is not None:
            bad, p, t = pixels
            e_p, e_y = _slope_terms(bad, p, y_img, t)
            products[i], squares[i] = (e_p * e_y).sum(), (e_y * e_y).sum()
    return products, squares


def _memorisation_compute(
    wrong: torch.Tensor, memorised: torch.Tensor, products: torch.Tensor, squares: torch.Tensor, names: tuple[str, ...]
) -> dict:
    """The rates and slopes from :func:`_memorisation_update`'s sums; regions without a wrong label left out."""
    prefixes = [f"{n}/" for n in (*names, CLEAN)] + [""]
    rate = memorised.double() / wrong.clamp(min=1).double()
    slope = products / squares.clamp(min=1e-300)
    out = {}
    for i, prefix in enumerate(prefixes):
        if wrong[i] > 0:
            out[f"{prefix}memorisation"] = rate[i].float()
            out[f"{prefix}memorisation_slope"] = slope[i].float()
    return out


def memorisation(
    pred: torch.Tensor,
    label: torch.Tensor,
    truth: torch.Tensor,
    regions: torch.Tensor | None = None,
    names: tuple[str, ...] = (),
    min_depth: float = 1e-3,
    max_depth: float = float("inf"),
    alignment: str = "median",
    outlier: float = OUTLIER,
) -> dict[str, torch.Tensor]:
    """Functional memorisation rate (module docstring).

    Args:
        pred: B×1×H×W predicted depth (mm).
        label: B×1×H×W training label (mm), the one that may be wrong.
        truth: B×1×H×W true depth (mm); pixels outside (``min_depth``, ``max_depth``) are unknown.
        regions: Optional B×1×H×W bit mask of regions (bit i: ``names[i]``; 0 clean; a negative
            mask counts only overall).
        names: The regions' names, one per bit.
        min_depth: Lower end of the valid depth range (mm, exclusive).
        max_depth: Upper end of the valid depth range (mm, exclusive).
        alignment: How each image's prediction is aligned to the truth: ``"median"``,
            ``"scale_shift"`` or ``"none"``.
        outlier: The relative label error above which a label pixel is wrong.

    Returns:
        ``memorisation`` and ``memorisation_slope`` overall, and ``<name>/memorisation`` and
        ``<name>/memorisation_slope`` per region and for ``clean``; a region without a wrong label
        is absent.

    Raises:
        ValueError: ``pred``, ``label`` and ``truth`` have different batch sizes.

    Examples:
        Truth 50 mm everywhere; two labels are wrong (60 and 40 mm, 20 % off), the prediction
        follows the first (58 mm after the median alignment) and not the second; the slope is
        (0.16·0.2 + 0.02·0.2) / (0.2² + 0.2²):

        >>> truth = torch.full((1, 1, 1, 5), 50.0)
        >>> label = torch.tensor([[[[50.0, 60.0, 40.0, 50.0, 50.0]]]])
        >>> pred = torch.tensor([[[[50.0, 58.0, 49.0, 50.0, 50.0]]]])
        >>> {k: round(v.item(), 3) for k, v in memorisation(pred, label, truth).items()}
        {'memorisation': 0.5, 'memorisation_slope': 0.45}
    """
    bits = len(names)
    counts = _memorisation_update(pred, label, truth, regions, bits, min_depth, max_depth, alignment, outlier)
    return _memorisation_compute(*counts, names)


class Memorisation(Metric):
    """The share of wrongly labelled pixels a model fits closer to the label than to the truth.

    Overall and per region (``update(pred, label, truth, regions=None)``).

    Args:
        names: The regions' names, one per bit of the region masks.
        min_depth: Lower end of the valid depth range (mm, exclusive).
        max_depth: Upper end of the valid depth range (mm, exclusive).
        alignment: How each image's prediction is aligned to the truth: ``"median"``,
            ``"scale_shift"`` or ``"none"``.
        outlier: The relative label error above which a label pixel is wrong.
        **kwargs: Passed on to torchmetrics' ``Metric`` (e.g. ``dist_sync_on_step``).
    """

    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(
        self,
        names: tuple[str, ...] = (),
        min_depth: float = 1e-3,
        max_depth: float = float("inf"),
        alignment: str = "median",
        outlier: float = OUTLIER,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.names, self.range, self.alignment, self.outlier = tuple(names), (min_depth, max_depth), alignment, outlier
        self.add_state("wrong", torch.zeros(len(self.names) + 2, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("memorised", torch.zeros(len(self.names) + 2, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("products", torch.zeros(len(self.names) + 2, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("squares", torch.zeros(len(self.names) + 2, dtype=torch.float64), dist_reduce_fx="sum")

    def update(
        self, pred: torch.Tensor, label: torch.Tensor, truth: torch.Tensor, regions: torch.Tensor | None = None
    ) -> None:
        """Add a batch's wrong and memorised label pixels.

        Args:
            pred: B×1×H×W predicted depth (mm).
            label: B×1×H×W training label (mm).
            truth: B×1×H×W true depth (mm).
            regions: Optional B×1×H×W region bit mask (a negative mask counts only overall).

        Raises:
            ValueError: The tensors have different batch sizes.
        """
        wrong, memorised, products, squares = _memorisation_update(
            pred, label, truth, regions, len(self.names), *self.range, self.alignment, self.outlier
        )
        self.wrong += wrong
        self.memorised += memorised
        self.products += products
        self.squares += squares

    def compute(self) -> dict[str, torch.Tensor]:
        """The memorisation rates over every pixel seen.

        Returns:
            The rates and slopes, overall and per region and ``clean``, as
            :func:`memorisation`; a region without a wrong label is absent.
        """
        return _memorisation_compute(self.wrong, self.memorised, self.products, self.squares, self.names)
