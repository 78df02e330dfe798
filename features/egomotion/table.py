"""The seed's Table 2.1 layout (MNIST error by method and label budget), ours beside theirs.

``table.csv`` (contract of ``p2v egomotion table``): one row per method and
label budget, columns ``method``, ``n_labels``, ``error_mean``, ``error_sd``
(sample sd over runs; NaN for a single run), ``runs``, then ``protocol``
(``<pretraining>/<finetuning>``, ``-`` for scratch's pretraining) and
``train_error_mean`` (on the run's own labelled digits).

:data:`SEED_DIGIT_ERRORS` holds the seed's Table 2.1 (Ch. 2, "averaged across
3 runs"), printed beside ours.
"""
from __future__ import annotations

import csv
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from encoding.report.published import SEED_DIGIT_ERRORS, SEED_NOTE  # noqa: F401  (the seed's Table 2.1, re-exported)

METHOD_ORDER = ("scratch", "sfa_m10", "sfa_m100", "egomotion")
METHOD_LABELS = {
    "scratch": "Train from scratch",
    "sfa_m10": "SFA (m=10)",
    "sfa_m100": "SFA (m=100)",
    "egomotion": "Egomotion",
}
TABLE_COLUMNS = ("method", "n_labels", "error_mean", "error_sd", "runs", "protocol", "train_error_mean")


@dataclass
class TableRow:
    """Error over runs for one method and label budget."""

    method: str
    n_labels: int
    error_mean: float
    error_sd: float
    runs: int
    protocol: str = ""
    train_error_mean: float = math.nan

    def to_dict(self) -> dict:
        return asdict(self)


def _order(method: str) -> tuple[int, str]:
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER), method)


def aggregate(runs: list[dict], protocols: dict[str, str] | None = None) -> list[TableRow]:
    """Per (method, n_labels): mean and sample sd of ``error`` over runs; ``protocols[method]`` labels the rows."""
    groups: dict[tuple[str, int], list[dict]] = {}
    for r in runs:
        groups.setdefault((str(r["method"]), int(r["n_labels"])), []).append(r)
    rows = []
    for (method, n), group in sorted(groups.items(), key=lambda kv: (_order(kv[0][0]), kv[0][1])):
        e = np.asarray([float(r["error"]) for r in group])
        train = [float(r.get("train_error") or math.nan) for r in group]
        sd = float(e.std(ddof=1)) if len(e) > 1 else math.nan
        rows.append(TableRow(method, n, float(e.mean()), sd, len(e), (protocols or {}).get(method, ""),
                             float(np.mean(train))))
    return rows


def write_table_csv(rows: list[TableRow], path: str | Path) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=TABLE_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.to_dict().items()})


def _read_table_csv(path: str | Path) -> list[TableRow]:
    with open(path, newline="") as fh:
        return [
            TableRow(r["method"], int(r["n_labels"]), float(r["error_mean"]), float(r["error_sd"]), int(r["runs"]),
                     r.get("protocol", ""), float(r.get("train_error_mean") or math.nan))
            for r in csv.DictReader(fh)
        ]


def _seed_cell(method: str, n: int) -> str:
    value = SEED_DIGIT_ERRORS.get(method, {}).get(n)
    return "n/a" if value is None else f"{value:.1f}"


def format_digit_table(rows: list[TableRow], runtime: dict[str, float] | None = None, notes: list[str] = ()) -> str:
    """Table 2.1 layout: methods down, label budgets across, "ours (seed)" as % error."""
    budgets = sorted({r.n_labels for r in rows})
    methods = sorted({r.method for r in rows}, key=_order)
    cell = {(r.method, r.n_labels): r for r in rows}
    protocols = {r.method: r.protocol for r in rows if r.protocol}
    header = (["Method"] + (["protocol"] if protocols else []) + [f"{n} labels" for n in budgets]
              + (["runtime (s)"] if runtime else []))
    lines = []
    for m in methods:
        cells = [METHOD_LABELS.get(m, m)] + ([protocols.get(m, "")] if protocols else [])
        for n in budgets:
            r = cell.get((m, n))
            if r is None:
                cells.append("-")
                continue
            sd = "" if math.isnan(r.error_sd) else f" ± {100 * r.error_sd:.1f}"
            cells.append(f"{100 * r.error_mean:.1f}{sd} (seed {_seed_cell(m, n)})")
        if runtime:
            cells.append(f"{runtime.get(m, math.nan):.0f}")
        lines.append(cells)
    widths = [max(len(str(row[i])) for row in [header] + lines) for i in range(len(header))]
    fmt = lambda row: "  ".join(str(c).ljust(w) for c, w in zip(row, widths))  # noqa: E731
    out = ["MNIST test error (%) after finetuning BCNN-F500-D-Op, mean ± sd over runs (seed's value in brackets)"]
    out += [fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in lines]
    fits = [f"{METHOD_LABELS.get(r.method, r.method)} {r.n_labels}: {100 * r.train_error_mean:.1f}%"
            for r in rows if not math.isnan(r.train_error_mean)]
    if fits:
        notes = [*notes, "training error on the labelled digits (mean over runs): " + ", ".join(fits)]
    if protocols:
        notes = [*notes, "protocol = pretraining/finetuning: seed (SGD, the seed's schedule) or tuned (Adam)"]
    out += [f"note: {n}" for n in [SEED_NOTE, *notes]]
    return "\n".join(out)


def format_probe_table(rows: list[dict], notes: list[str] = ()) -> str:
    """Table 2.2 analogue: balanced accuracy by network, layer and labels per category."""
    groups: dict[tuple[str, int, str], list[float]] = {}
    for r in rows:
        groups.setdefault((r["network"], int(r["per_category"]), r["layer"]), []).append(float(r["accuracy"]))
    layers = sorted({k[2] for k in groups})
    keys = sorted({(k[0], k[1]) for k in groups}, key=lambda t: (t[1], t[0]))
    header = ["Network", "labels/category"] + layers
    lines = []
    for net, k in keys:
        vals = [groups.get((net, k, layer), []) for layer in layers]
        lines.append([net, str(k)] + [
            f"{100 * np.mean(v):.1f} ± {100 * np.std(v, ddof=1):.1f}" if len(v) > 1 else (f"{100 * v[0]:.1f}" if v else "-")
            for v in vals
        ])
    widths = [max(len(row[i]) for row in [header] + lines) for i in range(len(header))]
    fmt = lambda row: "  ".join(c.ljust(w) for c, w in zip(row, widths))  # noqa: E731
    out = ["Linear classifiers per layer: mean one-vs-rest balanced accuracy (%) over categories (chance 50)"]
    out += [fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in lines]
    out += [f"note: {n}" for n in notes]
    return "\n".join(out)


def format_transformation_table(accuracy: dict[str, float], n_bins: int, n_pairs: int) -> str:
    """Table 2.4 analogue: held-out transformation accuracy per dimension vs chance."""
    lines = [f"Transformation accuracy on {n_pairs} held-out pairs ({n_bins} classes each, chance {100 / n_bins:.1f}%)"]
    for k, v in accuracy.items():
        lines.append(f"  {k:<10} {100 * v:5.1f}%  ({v * n_bins:.1f}x chance)")
    return "\n".join(lines)
