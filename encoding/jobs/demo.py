"""``p2v demo``: the whole Pixels-to-Voxels analysis on a synthetic study.

The same steps a user runs by hand (see README "The core of a job"):
simulate -> extract AlexNet, Gabor, categories -> fit ConvNet and Baseline ->
ROI report -> flatmaps -> voxel tuning. Each step writes its own directory
under ``out``; the demo ends by printing where each is, the headline table,
and the headline table beside the seed's Table 9.1 (:func:`seed_comparison`).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np


@dataclass(frozen=True)
class PublishedRow:
    """One row of a published ROI table: a measure of one model, mean and sd per ROI (in %)."""

    measure: str
    model: str
    mean: tuple[float, ...]
    sd: tuple[float, ...]


#: The ROIs of the seed's Table 9.1 (ch. 9, "Pixels to Voxels"), in its order.
SEED_ROIS = ("V1", "V2", "V3", "V4", "LO", "OFA", "FFA", "EBA", "PPA")
#: The seed's Table 9.1, as printed: mean ± sd over 1000 bootstrap runs. Measures are named as our report
#: names them ("% Significant" -> "% significant", "% Variance" -> "% explained variance").
SEED_TABLE_9_1 = (
    PublishedRow("% significant", "ConvNet", (32.8, 24.6, 16.3, 17.7, 41.7, 67.3, 69.2, 60.1, 47.7),
                 (2.9, 1.9, 1.6, 1.6, 2.2, 4.3, 3.1, 3.4, 2.0)),
    PublishedRow("% significant", "Baseline", (32.6, 26.6, 13.9, 11.0, 32.4, 53.3, 65.0, 57.6, 47.7),
                 (2.9, 2.6, 1.9, 1.5, 1.9, 3.6, 3.5, 3.3, 2.6)),
    PublishedRow("% explained variance", "ConvNet", (8.1, 6.4, 4.5, 4.7, 10.8, 17.4, 19.7, 15.5, 14.8),
                 (0.6, 0.4, 0.3, 0.3, 0.8, 2.0, 2.2, 1.6, 1.3)),
    PublishedRow("% explained variance", "Baseline", (7.5, 6.4, 4.0, 3.5, 8.4, 13.8, 17.8, 14.6, 14.2),
                 (0.6, 0.5, 0.3, 0.2, 0.6, 1.3, 1.7, 1.4, 1.4)),
)
_REPORT_KEYS = {"% significant": ("pct_significant", "pct_significant_sd"),
                "% explained variance": ("pct_explained", "pct_explained_sd")}
#: Where the seed finds the ConvNet ahead of the Baseline ("intermediate visual ROIs"); about equal elsewhere.
AHEAD_ROIS = ("V4", "LO", "OFA")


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


def table_shape(report: Mapping, ahead_sd: float = 3.0, equal_sd: float = 2.0) -> TableShape:
    """The :class:`TableShape` of ``report`` (``report.json``'s content, or ``dataclasses.asdict(ROITable)``).

    The seed itself, read this way, is ahead by 3.3 sds in V4, 2.4 in LO and 1.5 in OFA, and within 1.2 sds
    everywhere else (V3: 4.5 ± 0.3 against 4.0 ± 0.3): "within the bootstrap sd" is one sd of a cell, not
    of the difference, hence ``equal_sd`` 2 by default.
    """
    conv, conv_sd = _ours(report, "% explained variance", "ConvNet")
    base, base_sd = _ours(report, "% explained variance", "Baseline")
    return TableShape(SEED_ROIS, conv - base, np.hypot(conv_sd, base_sd), ahead_sd, equal_sd)


def seed_shape(ahead_sd: float = 3.0, equal_sd: float = 2.0) -> TableShape:
    """The seed's own Table 9.1 as a :class:`TableShape`."""
    rows = {row.model: row for row in SEED_TABLE_9_1 if row.measure == "% explained variance"}
    conv, base = rows["ConvNet"], rows["Baseline"]
    return TableShape(SEED_ROIS, np.subtract(conv.mean, base.mean), np.hypot(conv.sd, base.sd), ahead_sd, equal_sd)


def _text(value: float) -> str:
    return "–" if not np.isfinite(value) else f"{value:.1f}"


def seed_comparison(report: Mapping, factor: float = 1.5) -> str:
    """Markdown: our ROI table (``report.json``'s content) beside the seed's Table 9.1.

    Cells read ``ours (seed)``, bootstrap means, for the seed's four rows; a fifth row gives the shape:
    ConvNet minus Baseline explained variance per ROI in sds (:func:`table_shape`), ours (the seed's). A
    last line counts the cells within ``factor`` of the seed's (the magnitudes) and names the ROIs where
    the ConvNet is ahead by more than two sds, as the seed is in V4 and LO.
    """
    lines = ["| measure | fit | " + " | ".join(SEED_ROIS) + " |", "|---|---|" + "---:|" * len(SEED_ROIS)]
    within, cells = 0, 0
    for row in SEED_TABLE_9_1:
        mean, _ = _ours(report, row.measure, row.model)
        ratio = mean / np.asarray(row.mean)
        within += int(np.sum((ratio <= factor) & (ratio >= 1 / factor)))
        cells += len(SEED_ROIS)
        lines.append(f"| {row.measure} | {row.model} | "
                     + " | ".join(f"{_text(a)} ({b:.1f})" for a, b in zip(mean, row.mean)) + " |")
    ours, seed = table_shape(report, ahead_sd=2.0), seed_shape(ahead_sd=2.0)
    lines.append("| ConvNet − Baseline, % explained variance | in sds | "
                 + " | ".join(f"{_text(a)} ({b:.1f})" for a, b in zip(ours.z, seed.z)) + " |")
    lines.append("")
    lines.append(f"Magnitudes: {within} of {cells} cells within a factor {factor:g} of the seed's. Shape: ConvNet "
                 f"ahead by > 2 sds in {', '.join(ours.ahead) or 'no ROI'} (the seed: {', '.join(seed.ahead)}).")
    return "\n".join(lines) + "\n"


def run_demo(out: str | Path = "demo_out", preset: str = "small", seed: int = 0, weights: str = "random",
             device: str = "cpu", force: bool = False, tuning_images: int = 2000) -> dict[str, Path]:
    """Run every step into ``out``; return the directory of each step."""
    import shutil

    from features.extract import extract_study
    from encoding.jobs.simulate import simulate_preset

    from encoding.errors import InputError
    from encoding.figures import write_figures
    from encoding.jobs.pipeline import fit_study
    from encoding.report import write_report
    from encoding.jobs.tuning import run_tuning

    out = Path(out)
    if out.exists():
        if not force:
            raise InputError("already exists; pass --force to overwrite", out)
        shutil.rmtree(out)
    out.mkdir(parents=True)
    paths = {name: out / name for name in (
        "study", "features_alexnet", "features_gabor", "features_categories",
        "fit_convnet", "fit_baseline", "report", "figures", "tuning")}
    clock, t0 = {}, time.perf_counter()

    def step(name, fn, *args, **kwargs):
        print(f"\n== {name}")
        start = time.perf_counter()
        fn(*args, **kwargs)
        clock[name] = time.perf_counter() - start

    step("simulate", simulate_preset, preset=preset, seed=seed, out=paths["study"], weights=weights, device=device)
    step("extract alexnet", extract_study, study=paths["study"], model="alexnet", out=paths["features_alexnet"],
         weights=weights, seed=seed, device=device)
    step("extract gabor", extract_study, study=paths["study"], model="gabor", out=paths["features_gabor"], device=device)
    step("extract categories", extract_study, study=paths["study"], model="categories",
         out=paths["features_categories"])
    step("fit ConvNet", fit_study, study=paths["study"], feature_stores=[paths["features_alexnet"]],
         out=paths["fit_convnet"], device=device, seed=seed)
    step("fit Baseline", fit_study, study=paths["study"],
         feature_stores=[paths["features_gabor"], paths["features_categories"]],
         out=paths["fit_baseline"], device=device, seed=seed)
    step("report", write_report, fits=[paths["fit_convnet"], paths["fit_baseline"]], out=paths["report"],
         labels=["ConvNet", "Baseline"], seed=seed)
    step("figures", write_figures, fit=paths["fit_convnet"], out=paths["figures"])
    step("tuning", run_tuning, fit=paths["fit_convnet"], out=paths["tuning"], n_images=tuning_images,
         device=device, seed=seed)

    total = time.perf_counter() - t0
    print("\n== pixels2voxels demo finished in %.1f s" % total)
    weights_note = ("seeded random AlexNet weights (ImageNet weights are not used: none are available offline)"
                    if weights == "random" else f"AlexNet weights: {weights}")
    print(f"weights used: {weights_note}")
    for name, path in paths.items():
        print(f"  {name:<20} {path}")
    table = paths["report"] / "table.md"
    if table.is_file():
        print("\nHeadline table (ROI x model):\n")
        print(table.read_text())
        print("Beside the seed's Table 9.1 (ours (seed), bootstrap means):\n")
        print(seed_comparison(json.loads((paths["report"] / "report.json").read_text())))
    for name, seconds in clock.items():
        print(f"  {name:<20} {seconds:7.1f} s")
    return paths
