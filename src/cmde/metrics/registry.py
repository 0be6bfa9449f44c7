"""Every metric cmde reports, one entry each.

An entry has its key, label, unit, number format and which direction is better. The run summary
(``cmde-train``), ``cmde-report``, ``cmde-evaluate`` and ``docs/metrics.md`` take their headings
and formats from here, so a metric has one name.

A key is the metric's name in ``metrics.json`` after the split (``test/true/are`` is the entry
``true/are``): ``are`` against the labels, ``true/…`` against the true depth, ``true/<region>/…``
inside an artifact region of the synthetic benchmark (``<region>/…`` against the labels there),
``aligned/…`` after the image's alignment, ``ch/…`` of the confidence head (``ch_raw/…`` before
its post-hoc calibration), ``gnll/…``, ``flip/…``, ``mc_dropout/…``, ``deep_ensemble/…`` of the
estimators of the model's own error, ``ensemble/…`` of the ensemble's P_c, ``stabilised/…``
through the video stabiliser, ``video/…`` of whole test sequences in order.
"""

from __future__ import annotations

from dataclasses import dataclass

from cmde.data.sample import REGIONS
from cmde.metrics.keypoint_bands import BANDS, band_name
from cmde.metrics.regions import CLEAN


@dataclass(frozen=True)
class Entry:
    """One reported metric.

    Args:
        key: Its name in ``metrics.json`` after the split (``true/are``).
        label: What it is (``ARE``); with ``against`` and ``unit`` it makes the heading.
        higher_is_better: Whether a larger value is the better one (bold in the report); None for a
            value with no better direction (a bias, a share).
        about: What it measures, in one sentence (``docs/metrics.md``).
        against: What it is measured against or on, where the label does not say (``true depth``).
        unit: Its unit (``mm``, ``%``), or "" for a ratio.
        format: The format spec of its value in tables (``.4f``).
    """

    key: str
    label: str
    higher_is_better: bool | None
    about: str
    against: str = ""
    unit: str = ""
    format: str = ".4f"

    @property
    def heading(self) -> str:
        """The heading of its column in every table: ``ARE (true depth)``, ``kp MAE (mm)``."""
        return self.qualified()

    def qualified(self, *more: str) -> str:
        """The heading with more words in its parentheses: ``ARE (labels, baseline)``.

        >>> entry("are").qualified("baseline"), entry("flicker").heading
        ('ARE (labels, baseline)', 'flicker (%)')
        """
        words = [w for w in (self.against, *more, self.unit) if w]
        return f"{self.label} ({', '.join(words)})" if words else self.label

    def show(self, value: float | None) -> str:
        """The value as tables print it ("–" for None).

        >>> entry("kp_mae").show(1.23456), entry("kp_mae").show(None)
        ('1.2346', '–')
        """
        return "–" if value is None else format(value, self.format)


def _depth(prefix: str, against: str, what: str) -> list[Entry]:
    return [
        Entry(f"{prefix}are", "ARE", False, f"mean |p − y| / y against {what}, after the image's alignment", against),
        Entry(f"{prefix}delta1", "δ1", True, f"share of pixels with max(p/y, y/p) < 1.25 against {what}", against),
    ]


def _video(kind: str) -> list[Entry]:
    """The video metrics of the raw output (``kind`` "") or of the stabilised one (``stabilised/``)."""
    way, on = ("stabilised", "the stabilised") if kind else ("", "the raw")
    true = f"true depth, {way}" if way else "true depth"
    return [
        Entry(f"{kind}tae", "TAE", False, f"temporal alignment error of {on} depth along the true motion", way),
        Entry(f"{kind}flicker", "flicker", False, f"relative change of {on} depth along the optical flow", way, "%"),
        Entry(f"{kind}scale_drift", "scale drift", False, f"range of {on} output's per-frame scale", way, "%"),
        Entry(f"video/{kind}true/are", "ARE frames", False, f"per-frame ARE of {on} test sequences in order", true),
        Entry(f"video/{kind}true/delta1", "δ1 frames", True, f"per-frame δ1 of {on} test sequences in order", true),
        Entry(
            f"video/{kind}true/are_sequence",
            "ARE seq.-aligned",
            False,
            f"ARE of {on} output, one scale a sequence",
            true,
        ),
        Entry(f"video/{kind}true/are_unaligned", "ARE unaligned", False, f"ARE of {on} output, not aligned", true),
        Entry(f"{kind}ch/temporal_change", "ΔP̂", False, f"change of {on} P̂ along the true motion", way),
    ]


def _uncertainty(prefix: str, label: str, what: str, cost: bool = True) -> list[Entry]:
    """The entries of an estimator of the model's own error (``prefix``: ``gnll/``, ``flip/``, …).

    Each is ranked against the true depth (:mod:`cmde.training.steps`), with its cost if ``cost``.
    """
    return [
        Entry(f"{prefix}ause_abs_rel", f"{label} AUSE", False, f"AUSE of {what} as an uncertainty of the depth"),
        Entry(f"{prefix}aurg_abs_rel", f"{label} AURG", True, f"AURG of {what}: random removal's area minus its own"),
        Entry(f"{prefix}spearman", f"{label} ρ", False, f"Spearman ρ between −({what}) and the error (good: negative)"),
        *(
            [
                Entry(
                    f"{prefix}ms_per_frame",
                    f"{label} cost",
                    False,
                    f"time of {what} per frame",
                    unit="ms",
                    format=".1f",
                )
            ]
            if cost
            else []
        ),
    ]


def _keypoint_band(lo: float, hi: float) -> list[Entry]:
    """The entries of one band of :mod:`~cmde.metrics.keypoint_bands` (keypoints aligned to the true depth)."""
    name, span = band_name(lo, hi), f"{lo:g}–{hi:g} px" if hi < float("inf") else f"> {lo:g} px"
    where = f"keypoints {span} inside the silhouette"
    return [
        Entry(f"true/kp_mae/{name}", f"kp MAE {span}", False, f"kp MAE aligned to the true depth, {where}", unit="mm"),
        Entry(
            f"true/kp_bias/{name}",
            f"kp bias {span}",
            None,
            f"mean signed error p − Z (< 0: nearer), {where}",
            unit="mm",
        ),
        Entry(f"true/kp_nearer/{name}", f"kp nearer {span}", None, f"share predicted nearer than the truth, {where}"),
    ]


_ALL = [
    *_depth("", "labels", "the labels (the paper's protocol)"),
    *_depth("true/", "true depth", "the true depth"),
    *[e for r in (CLEAN, *REGIONS) for e in _depth(f"true/{r}/", f"true depth, {r}", f"the true depth in {r} pixels")],
    *[e for r in (CLEAN, *REGIONS) for e in _depth(f"{r}/", f"labels, {r}", f"the labels in {r} pixels")],
    Entry("kp_mae", "kp MAE", False, "mean |depth error| at the instrument keypoints (metric output)", unit="mm"),
    Entry("kp_acc2mm", "Acc@2mm", True, "share of keypoints within 2 mm (metric output)"),
    Entry("aligned/kp_mae", "kp MAE aligned", False, "kp MAE after the image's alignment to its label", unit="mm"),
    Entry("aligned/kp_acc2mm", "Acc@2mm aligned", True, "Acc@2mm after the image's alignment to its label"),
    Entry(
        "true/kp_mae", "kp MAE aligned true", False, "kp MAE after the image's alignment to the true depth", unit="mm"
    ),
    Entry("true/kp_acc2mm", "Acc@2mm aligned true", True, "Acc@2mm after the image's alignment to the true depth"),
    *[e for lo, hi in BANDS for e in _keypoint_band(lo, hi)],
    Entry("memorisation", "memorisation", False, "share of the training frames' wrong labels the model learnt"),
    Entry(
        "memorisation_slope",
        "memorisation slope",
        False,
        "slope of the prediction's relative error on the label's over the wrong training labels: 0 ignores, 1 copies",
    ),
    Entry("ch/ece", "CH ECE", False, "expected calibration error of the confidence head's P̂ (δ1 events)"),
    Entry("ch_raw/ece", "CH ECE raw", False, "the head's ECE before its post-hoc calibration"),
    Entry("ch/ause_abs_rel", "CH AUSE", False, "area between the head's sparsification curve and the oracle's"),
    Entry("ch/aurg_abs_rel", "CH AURG", True, "area between random removal's curve and the head's"),
    Entry("ch/spearman", "CH ρ", False, "Spearman ρ between the head's confidence and its error (good: negative)"),
    *_uncertainty("gnll/", "σ", "a variance head's σ (Gaussian NLL)", cost=False),
    *_uncertainty("pc/", "frame P_c", "the test frame's stereo 1 − P_c", cost=False),
    *_uncertainty("flip/", "flip", "the flip test-time augmentation's disagreement"),
    *_uncertainty("mc_dropout/", "MC", "MC dropout's std of log depth"),
    *_uncertainty("deep_ensemble/", "ens.", "a deep ensemble's std of log depth"),
    Entry("pi90/coverage", "90 % cover", None, "share of true depths inside depth ± q (α = 0.1; goal 0.9)"),
    Entry("pi90/width_mm", "90 % q", False, "mean half-width q of the α = 0.1 depth interval", unit="mm", format=".2f"),
    Entry(
        "pi90/constant_width_mm",
        "90 % q const.",
        False,
        "the one half-width that covers as many true depths as the binned intervals",
        unit="mm",
        format=".2f",
    ),
    Entry("pi90/narrower", "90 % narrower", True, "1 − mean q / the constant q of the same coverage"),
    Entry("ensemble/ause_abs_rel", "P_c AUSE", False, "AUSE of the ensemble's P_c as a confidence of its labels"),
    Entry("ensemble/ece", "P_c ECE", False, "ECE of the ensemble's P_c as a confidence of its labels"),
    *_video(""),
    *_video("stabilised/"),
    Entry(
        "stabilised/scale_vs_raw", "scale vs raw", False, "largest per-frame scale change the stabiliser made", unit="%"
    ),
]
ENTRIES: dict[str, Entry] = {e.key: e for e in _ALL}


def entry(key: str) -> Entry:
    """The registry's entry of ``key``.

    Args:
        key: A metric's name after the split (``true/are``).

    Returns:
        Its entry.

    Raises:
        KeyError: ``key`` has no entry (a table asked for a metric the registry lacks: a bug).
    """
    return ENTRIES[key]


def document() -> str:
    """``docs/metrics.md``: every entry as a table (a test keeps the file equal to it)."""
    from cmde.files.tables import markdown

    better = {True: "higher", False: "lower", None: "–"}
    rows = [[f"`{e.key}`", e.heading, better[e.higher_is_better], e.about] for e in _ALL]
    return (
        "# Metrics\n\nEvery metric cmde reports (`cmde.metrics.registry`): its key in `metrics.json` after the "
        "split (`test/true/are` is `true/are`), its heading in every table, which direction is better, and what "
        'it measures. Regenerate with `python -c "from cmde.metrics.registry import document; '
        "print(document(), end='')\" > docs/metrics.md`.\n\n"
        + markdown(["key", "heading", "better", "what"], rows)
        + "\n"
    )
