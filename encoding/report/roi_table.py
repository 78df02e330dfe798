"""The ROI table (the seed's Table 9.1): % significant voxels and % explained variance.

For each ROI and each fit, over the ROI's voxels that passed the stationarity
filter: the percentage significantly predicted (``significant`` true in
``voxels.tsv``) and the mean percentage of explained variance
(``100 * explained_variance``), each as mean ± sd over bootstrap resamples of
the voxels (:func:`encoding.stats.bootstrap_mean`; the same seed for every ROI
and measure, so both measures see the same resamples).

Beside the seed's raw measure, when the fit has a ``noise_ceiling`` column and
records its ``repeats_test``: "% of explainable variance", the ceiling-normalised
accuracy (as Brain-Score and the NSD papers report it) ``100 * mean(r^2) /
mean(ceiling)`` over the ROI's stationary voxels, with each voxel's ceiling the
single-presentation explainable variance stepped up to the R-repeat mean the
accuracy is measured against (:func:`encoding.reliability.measures.noise_ceiling_r`
squared). A ratio of ROI means rather than a mean of per-voxel ratios: voxels
with ceilings near zero would dominate the latter. Bootstrapped on the same
resamples as the other measures.

:func:`roi_table` is pure (tables in, :class:`ROITable` out).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from encoding.base.errors import InputError
from encoding.fit import as_bool, as_float

from .cells import cell, csv_text, num, tex

DEFAULT_ROIS = ("V1", "V2", "V3", "V4", "LO", "OFA", "FFA", "EBA", "PPA")
_NO_ROI = {"", "nan", "none"}
# ---------------------------------------------------------------- the table


@dataclass
class ROITable:
    """Table 9.1: rows are fits, columns ROIs; all arrays (n_fits, n_rois).

    ``pct_significant`` and ``pct_explained`` are bootstrap means (in %),
    ``*_sd`` their bootstrap sds; ``n_significant / n_voxels`` is the observed
    share, straight from ``voxels.tsv``. Cells of ROIs without stationary
    voxels are NaN.
    """

    labels: list[str]
    rois: list[str]
    n_voxels: np.ndarray  # voxels counted: in the ROI and stationary
    n_in_roi: np.ndarray  # all voxels of the ROI
    n_significant: np.ndarray
    pct_significant: np.ndarray
    pct_significant_sd: np.ndarray
    pct_explained: np.ndarray
    pct_explained_sd: np.ndarray
    n_test: list[int | None]
    p: list[float]
    r_threshold: list[float]  # significance cutoff in r implied by n_test and p
    n_bootstrap: int
    seed: int
    notes: list[str] = field(default_factory=list)
    pct_of_ceiling: np.ndarray | None = None  # % of explainable variance; None when no fit has a noise ceiling
    pct_of_ceiling_sd: np.ndarray | None = None

    def to_markdown(self, digits: int = 1) -> str:
        """Rows = (measure, fit), columns = ROIs; cells ``mean ± sd``."""
        head = "| measure | fit | " + " | ".join(self.rois) + " |"
        rule = "|---|---|" + "---:|" * len(self.rois)
        lines = [head, rule]
        for measure, mean, sd in self._measures():
            for f, label in enumerate(self.labels):
                cells = [cell(mean[f, r], sd[f, r], digits) for r in range(len(self.rois))]
                lines.append(f"| {measure} | {label} | " + " | ".join(cells) + " |")
        for f, label in enumerate(self.labels):
            cells = [f"{self.n_voxels[f, r]} / {self.n_in_roi[f, r]}" for r in range(len(self.rois))]
            lines.append(f"| voxels (stationary / all) | {label} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n\n" + self.caption() + "\n"

    def to_latex(self, digits: int = 1) -> str:
        cols = "ll" + "r" * len(self.rois)
        lines = [
            "\\begin{table}[ht]",
            "\\centering",
            f"\\begin{{tabular}}{{{cols}}}",
            "\\toprule",
            "measure & fit & " + " & ".join(tex(r) for r in self.rois) + " \\\\",
            "\\midrule",
        ]
        for m, (measure, mean, sd) in enumerate(self._measures()):
            if m:
                lines.append("\\midrule")
            for f, label in enumerate(self.labels):
                cells = [cell(mean[f, r], sd[f, r], digits, pm="$\\pm$") for r in range(len(self.rois))]
                lines.append(f"{tex(measure) if f == 0 else ''} & {tex(label)} & " + " & ".join(cells) + " \\\\")
        lines += ["\\bottomrule", "\\end{tabular}", f"\\caption{{{tex(self.caption())}}}", "\\end{table}"]
        return "\n".join(lines) + "\n"

    def to_csv(self) -> str:
        """One row per fit; per ROI: voxels counted, observed significant count, bootstrap mean and sd."""
        header = ["label", "n_test", "p", "r_threshold"]
        for roi in self.rois:
            header += [f"{roi}_n_voxels", f"{roi}_n_significant", f"{roi}_pct_significant_mean",
                       f"{roi}_pct_significant_sd", f"{roi}_pct_explained_mean", f"{roi}_pct_explained_sd"]
        rows = [",".join(header)]
        for f, label in enumerate(self.labels):
            row = [csv_text(label), str(self.n_test[f]), repr(self.p[f]), num(self.r_threshold[f])]
            for r in range(len(self.rois)):
                row += [str(self.n_voxels[f, r]), str(self.n_significant[f, r]), num(self.pct_significant[f, r]),
                        num(self.pct_significant_sd[f, r]), num(self.pct_explained[f, r]),
                        num(self.pct_explained_sd[f, r])]
            if self.pct_of_ceiling is not None:
                for r in range(len(self.rois)):
                    row += [num(self.pct_of_ceiling[f, r]), num(self.pct_of_ceiling_sd[f, r])]
            rows.append(",".join(row))
        if self.pct_of_ceiling is not None:
            rows[0] += "," + ",".join(f"{roi}_pct_of_ceiling_{k}" for roi in self.rois for k in ("mean", "sd"))
        return "\n".join(rows) + "\n"

    def caption(self) -> str:
        cutoffs = "; ".join(
            f"{label}: p < {p:g} with {n} test images means r > {r:.3f}"
            for label, n, p, r in zip(self.labels, self.n_test, self.p, self.r_threshold)
            if n is not None
        )
        text = (
            f"Mean ± sd over {self.n_bootstrap} bootstrap resamples (seed {self.seed}) of each ROI's voxels "
            f"that passed the stationarity filter. Significance cutoff: {cutoffs}."
        )
        return " ".join([text] + self.notes)

    def _measures(self):
        measures = (
            ("% significant", self.pct_significant, self.pct_significant_sd),
            ("% explained variance", self.pct_explained, self.pct_explained_sd),
        )
        if self.pct_of_ceiling is not None:
            measures += (("% of explainable variance", self.pct_of_ceiling, self.pct_of_ceiling_sd),)
        return measures



def ordered_rois(fit_tables: Sequence[Mapping[str, np.ndarray]], rois: Sequence[str] | None) -> list[str]:
    """``rois`` (the study's order), then any other ROI found in the tables, in order of appearance."""
    order = list(rois) if rois else [r for r in DEFAULT_ROIS if any(r in set(map(str, t["roi"])) for t in fit_tables)]
    for table in fit_tables:
        for roi in map(str, table["roi"]):
            if roi not in order and roi.lower() not in _NO_ROI:
                order.append(roi)
    return order


def roi_table(
    fit_tables: Sequence[Mapping[str, np.ndarray]],
    rois: Sequence[str] | None = None,
    labels: Sequence[str] | None = None,
    n_bootstrap: int = 1000,
    seed: int = 0,
    n_test: Sequence[int | None] | None = None,
    p: Sequence[float] | float = 1e-3,
    repeats_test: Sequence[int | None] | None = None,
) -> ROITable:

    """Bootstrap the ROI measures of one or more fits.

    Parameters
    ----------
    fit_tables : sequence of mapping
        ``voxels.tsv`` of each fit as ``{column: array}`` (columns ``roi``,
        ``stationary``, ``significant``, ``explained_variance``).
    rois : sequence of str, optional
        ROI order (the study's); ROIs found only in the tables are appended.
    labels : sequence of str, optional
        One label per fit (default ``fit0``, ``fit1``...).
    n_bootstrap, seed : int
        Passed to :func:`encoding.stats.bootstrap_mean`, the same seed for each cell.
    n_test : sequence of int, optional
        Test-set size of each fit, for the significance cutoff in r.
    p : float or sequence of float
        Significance threshold of each fit.
    repeats_test : sequence of int, optional
        Test presentations averaged in each fit's accuracy; with a
        ``noise_ceiling`` column it gives the "% of explainable variance" row.

    Returns
    -------
    ROITable
    """
    from encoding.stats import bootstrap_mean, r_threshold

    n_fits = len(fit_tables)
    labels = list(labels) if labels is not None else [f"fit{f}" for f in range(n_fits)]
    if len(labels) != n_fits:
        raise InputError(f"{len(labels)} labels for {n_fits} fits")
    rois = ordered_rois(fit_tables, rois)
    ps = [float(p)] * n_fits if np.ndim(p) == 0 else [float(v) for v in p]
    n_tests = list(n_test) if n_test is not None else [None] * n_fits
    shape = (n_fits, len(rois))
    out = {name: np.full(shape, np.nan) for name in ("sig", "sig_sd", "ev", "ev_sd")}
    n_voxels = np.zeros(shape, dtype=int)
    n_in_roi = np.zeros(shape, dtype=int)
    n_significant = np.zeros(shape, dtype=int)
    notes = []
    repeats = list(repeats_test) if repeats_test is not None else [None] * n_fits
    ceiling_pct = np.full(shape, np.nan)
    ceiling_sd = np.full(shape, np.nan)
    has_ceiling = False
    for f, table in enumerate(fit_tables):
        roi = np.asarray(table["roi"]).astype(str)
        stationary = as_bool(table["stationary"])
        significant = as_bool(table["significant"]) & stationary
        explained = as_float(table["explained_variance"])
        for r, name in enumerate(rois):
            in_roi = roi == name
            counted = in_roi & stationary
            n_in_roi[f, r] = int(in_roi.sum())
            n_voxels[f, r] = int(counted.sum())
            n_significant[f, r] = int(significant[counted].sum())
            if not counted.any():
                continue
            ev = explained[counted]
            if not np.isfinite(ev).all():
                raise InputError(f"fit {labels[f]}: stationary voxels of ROI {name} lack explained_variance")
            sig = bootstrap_mean(100.0 * significant[counted], n_bootstrap=n_bootstrap, seed=seed)
            evb = bootstrap_mean(100.0 * ev, n_bootstrap=n_bootstrap, seed=seed)
            out["sig"][f, r], out["sig_sd"][f, r] = _mean_sd(sig)
            out["ev"][f, r], out["ev_sd"][f, r] = _mean_sd(evb)
            if "noise_ceiling" in table and repeats[f]:
                has_ceiling = True
                ceiling_pct[f, r], ceiling_sd[f, r] = _pct_of_ceiling(
                    ev, as_float(table["noise_ceiling"])[counted], int(repeats[f]), n_bootstrap, seed)
        empty = [name for r, name in enumerate(rois) if n_voxels[f, r] == 0]
        if empty:
            notes.append(f"{labels[f]}: no stationary voxels in {', '.join(empty)} (shown as –).")
    thresholds = [float(r_threshold(n, p=pv)) if n is not None else float("nan") for n, pv in zip(n_tests, ps)]
    return ROITable(
        labels=labels, rois=rois, n_voxels=n_voxels, n_in_roi=n_in_roi, n_significant=n_significant,
        pct_significant=out["sig"], pct_significant_sd=out["sig_sd"],
        pct_explained=out["ev"], pct_explained_sd=out["ev_sd"],
        n_test=n_tests, p=ps, r_threshold=thresholds, n_bootstrap=int(n_bootstrap), seed=int(seed), notes=notes,
        pct_of_ceiling=ceiling_pct if has_ceiling else None, pct_of_ceiling_sd=ceiling_sd if has_ceiling else None,
    )


def _pct_of_ceiling(explained: np.ndarray, noise_ceiling: np.ndarray, repeats: int, n_bootstrap: int,
                    seed: int) -> tuple[float, float]:
    """Bootstrap mean and sd of 100 * mean(r^2) / mean(ceiling of the R-repeat mean); NaN if undefined."""
    from encoding.reliability.measures import noise_ceiling_r
    from encoding.stats import bootstrap_means

    ceiling = noise_ceiling_r(noise_ceiling, repeats) ** 2
    if not np.isfinite(ceiling).all():
        return float("nan"), float("nan")
    draws = bootstrap_means(np.stack([explained, ceiling], axis=1), n_bootstrap=n_bootstrap, seed=seed).draws
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = 100.0 * draws[:, 0] / draws[:, 1]
    if not np.isfinite(ratio).all():
        return float("nan"), float("nan")
    return float(ratio.mean()), float(ratio.std(ddof=1)) if ratio.size > 1 else float("nan")


def _mean_sd(result) -> tuple[float, float]:
    """(mean, sd) from encoding.stats.bootstrap_mean's result."""
    return float(result.mean), float(result.sd)

