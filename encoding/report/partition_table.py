"""The variance partition per ROI (``p2v fit --joint``): the mean % of test variance the joint
model explains, uniquely per space and shared, as ``partition.csv``/``partition.md`` and
``report.json``'s ``partition``. The Table 9.1 files are the same with or without it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from encoding.fit import as_bool, as_float

from .cells import cell, csv_text, num

# ---------------------------------------------------------------- the variance partition (p2v fit --joint)


def partition_columns(table: Mapping[str, np.ndarray]) -> list[str]:
    """A voxels.tsv's partition columns, ``joint_r2``, ``unique_r2__<space>``..., ``shared_r2``; [] without them."""
    unique = [c for c in table if c.startswith("unique_r2__")]
    return ["joint_r2", *unique, "shared_r2"] if unique and {"joint_r2", "shared_r2"} <= set(table) else []


@dataclass
class PartitionTable:
    """Per ROI and fit, the mean % of test variance of the joint model: joint, unique per space, shared.

    Rows are (fit, measure) of the fits that have the columns, arrays (n_rows, n_rois): bootstrap
    mean and sd (in %) over the ROI's fitted voxels, every measure of a fit on the same resamples.
    """

    labels: list[str]  # fit of each row
    measures: list[str]  # "joint", "unique <space>" or "shared", per row
    methods: dict[str, str]  # fit -> partition method ("product" | "set")
    rois: list[str]
    mean: np.ndarray
    sd: np.ndarray
    n_bootstrap: int
    seed: int

    def to_markdown(self, digits: int = 1) -> str:
        lines = ["| % test variance | fit | " + " | ".join(self.rois) + " |", "|---|---|" + "---:|" * len(self.rois)]
        for k, (label, measure) in enumerate(zip(self.labels, self.measures)):
            mean = np.round(self.mean[k], digits) + 0.0  # rounding noise of the product's shared part: 0.0, not -0.0
            cells = [cell(mean[r], self.sd[k, r], digits) for r in range(len(self.rois))]
            lines.append(f"| {measure} | {label} | " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n\n" + self.caption() + "\n"

    def to_csv(self) -> str:
        rows = [",".join(["label", "measure"] + [f"{roi}_{m}" for roi in self.rois for m in ("mean", "sd")])]
        for k, (label, measure) in enumerate(zip(self.labels, self.measures)):
            cells = [num(v) for r in range(len(self.rois)) for v in (self.mean[k, r], self.sd[k, r])]
            rows.append(",".join([csv_text(label), measure, *cells]))
        return "\n".join(rows) + "\n"

    def caption(self) -> str:
        methods = "; ".join(f"{label}: {m}" for label, m in self.methods.items())
        return (f"Variance partition of each fit's joint model (p2v fit --joint): % of the repeat-averaged test "
                f"responses' variance, joint, unique to each space and shared, mean ± sd over {self.n_bootstrap} "
                f"bootstrap resamples (seed {self.seed}) of each ROI's fitted voxels. Partition ({methods}): product "
                f"splits the joint R² into parts that sum to it (shared variance halved between spaces, so shared "
                f"is 0 up to rounding); set is R²(all) − R²(all but the space), shared the rest. Negative estimates "
                f"are kept.")


def partition_table(fit_tables: Sequence[Mapping[str, np.ndarray]], rois: Sequence[str], labels: Sequence[str],
                    methods: Sequence[str | None] | None = None, n_bootstrap: int = 1000,
                    seed: int = 0) -> PartitionTable | None:
    """Bootstrap each ROI's mean joint, unique and shared R² (in %) of the fits that have them; None if none has."""
    from encoding.stats import bootstrap_means

    methods = list(methods) if methods is not None else [None] * len(fit_tables)
    row_labels, measures, means, sds, used = [], [], [], [], {}
    for table, label, method in zip(fit_tables, labels, methods):
        columns = partition_columns(table)
        if not columns:
            continue
        used[label] = method or "unknown"
        roi = np.asarray(table["roi"]).astype(str)
        values = 100.0 * np.column_stack([as_float(table[c]) for c in columns])
        counted = as_bool(table["stationary"]) & np.isfinite(values).all(1)
        mean = np.full((len(columns), len(rois)), np.nan)
        sd = np.full_like(mean, np.nan)
        for r, name in enumerate(rois):
            inside = counted & (roi == name)
            if inside.any():
                result = bootstrap_means(values[inside], n_bootstrap=n_bootstrap, seed=seed)
                mean[:, r], sd[:, r] = result.mean, result.sd
        row_labels += [label] * len(columns)
        measures += [{"joint_r2": "joint", "shared_r2": "shared"}.get(c, c.replace("unique_r2__", "unique ")) for c in columns]
        means.append(mean)
        sds.append(sd)
    if not used:
        return None
    return PartitionTable(row_labels, measures, used, list(rois), np.vstack(means), np.vstack(sds),
                          int(n_bootstrap), int(seed))


