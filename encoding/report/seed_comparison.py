"""Our ROI table beside the seed's Table 9.1: the cells side by side (magnitudes) and the table's shape
(ConvNet minus Baseline explained variance per ROI, in bootstrap sds), as ``p2v demo`` prints it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from .published import AHEAD_ROIS, SEED_ROIS, SEED_TABLE_9_1  # noqa: F401  (AHEAD_ROIS re-exported)

#: "Ahead": the ConvNet's % explained variance exceeds the Baseline's by more than this many bootstrap sds of the
#: difference. One threshold for the demo's printed line, :func:`table_shape`, the tests and the README: read this
#: way the seed's own Table 9.1 is ahead in V4 and LO (3.3 and 2.4 sds), not in OFA (1.5).
AHEAD_SD = 2.0
#: "Equal": the two differ by less than this many sds (the seed's own differences elsewhere are at most 1.2).
EQUAL_SD = 2.0

_REPORT_KEYS = {"% significant": ("pct_significant", "pct_significant_sd"),
                "% explained variance": ("pct_explained", "pct_explained_sd")}

def _ours(report: Mapping, measure: str, model: str) -> tuple[np.ndarray, np.ndarray]:
    """Our row for ``measure`` and ``model`` in the seed's ROI order: (mean, sd), NaN where we have no value."""
    mean_key, sd_key = _REPORT_KEYS[measure]
    mean, sd = np.full(len(SEED_ROIS), np.nan), np.full(len(SEED_ROIS), np.nan)
    if model in report["labels"]:
        f = list(report["labels"]).index(model)
        rois = list(report["rois"])
        for r, roi in enumerate(SEED_ROIS):
            if roi in rois:
                k = rois.index(roi)
                mean[r] = np.nan if report[mean_key][f][k] is None else report[mean_key][f][k]
                sd[r] = np.nan if report[sd_key][f][k] is None else report[sd_key][f][k]
    return mean, sd


@dataclass(frozen=True)
class TableShape:
    """Table 9.1's shape in an ROI table: ConvNet minus Baseline % explained variance per ROI (seed's order).

    ``sd`` is the bootstrap sd of the difference taken as the two cells' sds added in quadrature (the cells'
    resamples are shared, so the paired sd is smaller: ``ahead`` is conservative, ``equal`` lenient).
    """

    rois: tuple[str, ...]
    difference: np.ndarray
    sd: np.ndarray
    ahead_sd: float
    equal_sd: float

    @property
    def z(self) -> np.ndarray:
        return self.difference / self.sd

    @property
    def ahead(self) -> tuple[str, ...]:
        """ROIs where the ConvNet is ahead by more than ``ahead_sd`` sds."""
        return tuple(r for r, z in zip(self.rois, self.z) if z > self.ahead_sd)

    @property
    def equal(self) -> tuple[str, ...]:
        """ROIs where the two differ by less than ``equal_sd`` sds."""
        return tuple(r for r, z in zip(self.rois, self.z) if abs(z) < self.equal_sd)

    @property
    def holds(self) -> bool:
        """Ahead in every one of :data:`AHEAD_ROIS`, equal in every other ROI."""
        return (set(AHEAD_ROIS) <= set(self.ahead)
                and set(self.rois) - set(AHEAD_ROIS) <= set(self.equal))


def table_shape(report: Mapping, ahead_sd: float = AHEAD_SD, equal_sd: float = EQUAL_SD) -> TableShape:
    """The :class:`TableShape` of ``report`` (``report.json``'s content, or ``dataclasses.asdict(ROITable)``).

    The seed itself, read this way, is ahead by 3.3 sds in V4, 2.4 in LO and 1.5 in OFA, and within 1.2 sds
    everywhere else (V3: 4.5 ± 0.3 against 4.0 ± 0.3): "within the bootstrap sd" is one sd of a cell, not
    of the difference, hence ``equal_sd`` 2 by default (:data:`EQUAL_SD`, and :data:`AHEAD_SD`).
    """
    conv, conv_sd = _ours(report, "% explained variance", "ConvNet")
    base, base_sd = _ours(report, "% explained variance", "Baseline")
    return TableShape(SEED_ROIS, conv - base, np.hypot(conv_sd, base_sd), ahead_sd, equal_sd)


def seed_shape(ahead_sd: float = AHEAD_SD, equal_sd: float = EQUAL_SD) -> TableShape:
    """The seed's own Table 9.1 as a :class:`TableShape`."""
    rows = {row.model: row for row in SEED_TABLE_9_1 if row.measure == "% explained variance"}
    conv, base = rows["ConvNet"], rows["Baseline"]
    return TableShape(SEED_ROIS, np.subtract(conv.mean, base.mean), np.hypot(conv.sd, base.sd), ahead_sd, equal_sd)


def _text(value: float) -> str:
    return "–" if not np.isfinite(value) else f"{value:.1f}"


def cell_ratios(report: Mapping) -> list[np.ndarray]:
    """Ours / the seed's bootstrap mean, per ROI (seed's order), for each row of :data:`SEED_TABLE_9_1`."""
    return [_ours(report, row.measure, row.model)[0] / np.asarray(row.mean) for row in SEED_TABLE_9_1]


def cells_within(report: Mapping, factor: float = 1.5) -> int:
    """How many of Table 9.1's cells ours matches within ``factor`` (either way)."""
    return int(sum(np.sum((r <= factor) & (r >= 1 / factor)) for r in cell_ratios(report)))


def seed_comparison(report: Mapping, factor: float = 1.5) -> str:
    """Markdown: our ROI table (``report.json``'s content) beside the seed's Table 9.1.

    Cells read ``ours (seed)``, bootstrap means, for the seed's four rows; a fifth row gives the shape:
    ConvNet minus Baseline explained variance per ROI in sds (:func:`table_shape`), ours (the seed's). A
    last line counts the cells within ``factor`` of the seed's (the magnitudes: the presets were calibrated to
    them at seed 0, so this is a fit there and a test at other seeds, ``bench/demo_seeds.py``) and names the
    ROIs where the ConvNet is ahead by more than :data:`AHEAD_SD` sds, as the seed is in V4 and LO.
    """
    lines = ["| measure | fit | " + " | ".join(SEED_ROIS) + " |", "|---|---|" + "---:|" * len(SEED_ROIS)]
    for row in SEED_TABLE_9_1:
        mean, _ = _ours(report, row.measure, row.model)
        lines.append(f"| {row.measure} | {row.model} | "
                     + " | ".join(f"{_text(a)} ({b:.1f})" for a, b in zip(mean, row.mean)) + " |")
    ours, seed = table_shape(report), seed_shape()
    lines.append("| ConvNet − Baseline, % explained variance | in sds | "
                 + " | ".join(f"{_text(a)} ({b:.1f})" for a, b in zip(ours.z, seed.z)) + " |")
    lines.append("")
    lines.append(f"Magnitudes: {cells_within(report, factor)} of {len(SEED_TABLE_9_1) * len(SEED_ROIS)} cells within "
                 f"a factor {factor:g} of the seed's (the presets are calibrated to Table 9.1 at seed 0; "
                 f"bench/demo_seeds.py gives other seeds). Shape: ConvNet ahead by > {AHEAD_SD:g} sds in "
                 f"{', '.join(ours.ahead) or 'no ROI'} (the seed: {', '.join(seed.ahead)}).")
    return "\n".join(lines) + "\n"
