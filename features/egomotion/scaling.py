"""Few-label error against pretraining pairs: the scaling curve, from ``finetune.csv`` files.

Each source is a (protocol, pretraining pairs, finetune.csv) triple: the file's pretrained methods sit at those
pairs, its scratch rows (no pretraining) are the protocol's line. Every point is the mean ± sd over the runs of
one file, so nothing is copied by hand; the seed's Table 2.1 (:data:`encoding.report.published.SEED_DIGIT_ERRORS`, at its
5M pairs) is drawn as stars beside ours.
"""
from __future__ import annotations

import csv
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from encoding.report.published import SEED_DIGIT_ERRORS

METHODS = ("scratch", "sfa_m10", "sfa_m100", "egomotion")
LABELS = (100, 300)
SEED_PAIRS = 5_000_000
COLORS = {"scratch": "0.4", "sfa_m10": "tab:blue", "sfa_m100": "tab:green", "egomotion": "tab:red"}
PROTOCOL_ORDER = ("seed/seed", "seed/tuned", "tuned/tuned")
CSV_FIELDS = ("protocol", "method", "pairs", "n_labels", "error_mean", "error_sd", "runs", "source")


def read_points(sources, methods=METHODS, labels=LABELS, root: Path | None = None) -> list[dict]:
    """Mean and sd over runs per (protocol, method, pairs, n_labels); scratch gets pairs 0. Missing files skipped.

    ``source`` in each row is the file's path, relative to ``root`` where given.
    """
    runs = defaultdict(list)
    where = {}
    for protocol, pairs, path in sources:
        path = Path(path)
        if not path.is_file():
            continue
        with path.open() as f:
            for row in csv.DictReader(f):
                method, n = row["method"], int(row["n_labels"])
                if method not in methods or n not in labels:
                    continue
                key = (protocol, method, 0 if method == "scratch" else pairs, n)
                runs[key].append(float(row["error"]))
                where[key] = str(path.relative_to(root) if root else path)
    return [{"protocol": p, "method": m, "pairs": pairs, "n_labels": n, "error_mean": float(np.mean(e)),
             "error_sd": float(np.std(e, ddof=1)) if len(e) > 1 else float("nan"), "runs": len(e),
             "source": where[(p, m, pairs, n)]} for (p, m, pairs, n), e in sorted(runs.items())]


def write_points(points: list[dict], path: Path) -> None:
    with Path(path).open("w", newline="") as f:
        writer = csv.DictWriter(f, CSV_FIELDS)
        writer.writeheader()
        writer.writerows(points)


def plot_scaling(points: list[dict], path: Path, labels=LABELS) -> None:
    """One row per protocol, one column per label budget: error against pairs (log), scratch a band, seed stars."""
    from matplotlib.figure import Figure

    protocols = sorted({p["protocol"] for p in points},
                       key=lambda p: PROTOCOL_ORDER.index(p) if p in PROTOCOL_ORDER else len(PROTOCOL_ORDER))
    rows = max(len(protocols), 1)
    fig = Figure(figsize=(4.5 * len(labels), 2.8 * rows))
    axes = fig.subplots(rows, len(labels), squeeze=False, sharex=True)
    for i, protocol in enumerate(protocols):
        for j, n in enumerate(labels):
            ax = axes[i, j]
            here = [p for p in points if p["protocol"] == protocol and p["n_labels"] == n]
            for method in METHODS:
                line = sorted((p for p in here if p["method"] == method), key=lambda p: p["pairs"])
                if not line:
                    continue
                mean = np.array([100 * p["error_mean"] for p in line])
                sd = np.nan_to_num(np.array([100 * p["error_sd"] for p in line]))
                if method == "scratch":
                    ax.axhline(mean[0], color=COLORS[method], lw=1.5, label="scratch (no pairs)")
                    ax.axhspan(mean[0] - sd[0], mean[0] + sd[0], color=COLORS[method], alpha=0.15, lw=0)
                else:
                    ax.errorbar([p["pairs"] for p in line], mean, yerr=sd, color=COLORS[method], marker="o",
                                capsize=3, label=method.replace("_m", " (m=") + (")" if "_m" in method else ""))
                if n in SEED_DIGIT_ERRORS.get(method, {}):
                    ax.plot([SEED_PAIRS], [SEED_DIGIT_ERRORS[method][n]], marker="*", ms=11, color=COLORS[method],
                            ls="none")
            ax.set_xscale("log")
            ax.set_xlim(3e4, 1e7)
            ax.axvline(SEED_PAIRS, color="0.7", ls=":", lw=1)
            ax.set_title(f"{protocol}: {n} labels", fontsize=10)
            ax.set_ylabel("MNIST test error (%)")
            if i == rows - 1:
                ax.set_xlabel("pretraining pairs (log; stars: the seed's Table 2.1 at 5M)")
    axes[0, 0].legend(fontsize=8, frameon=False)
    fig.suptitle("Few-label error against pretraining pairs (mean ± sd over runs; protocol = pretraining/finetuning)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def format_points(points: list[dict], labels=LABELS) -> str:
    """Markdown: one row per (protocol, method, pairs), ours per label budget, the seed's at 5M beside."""
    lines = ["| protocol | method | pairs | " + " | ".join(f"{n} labels" for n in labels)
             + " | seed (5M pairs): " + " / ".join(map(str, labels)) + " |",
             "|---|---|---:|" + "---|" * len(labels) + "---|"]
    groups = defaultdict(dict)
    for p in points:
        groups[(p["protocol"], p["method"], p["pairs"])][p["n_labels"]] = p
    for (protocol, method, pairs), cells in groups.items():
        text = [f"{100 * cells[n]['error_mean']:.1f} ± {100 * cells[n]['error_sd']:.1f}" if n in cells else "-"
                for n in labels]
        seed = " / ".join(f"{SEED_DIGIT_ERRORS[method][n]:.1f}" for n in labels) if method in SEED_DIGIT_ERRORS else "-"
        lines.append(f"| {protocol} | {method} | {pairs:,} | " + " | ".join(text) + f" | {seed} |")
    return "\n".join(lines) + "\n"


@dataclass
class PowerLaw:
    """``error = 10**intercept * pairs**(-exponent)``, fitted by least squares in log10-log10 to every run's error.

    ``at(pairs)`` is the fitted mean error there with its 95% confidence interval (Student's t, ``n - 2`` degrees
    of freedom); beyond the pairs the fit saw it is an extrapolation of the trend, not a measurement.
    """

    exponent: float
    exponent_se: float
    intercept: float
    residual_sd: float
    pairs: tuple[int, ...]
    runs: int
    _x_mean: float
    _sxx: float

    def at(self, pairs: float) -> tuple[float, float, float]:
        from scipy.stats import t

        x = np.log10(pairs)
        y = self.intercept - self.exponent * x
        se = self.residual_sd * np.sqrt(1 / self.runs + (x - self._x_mean) ** 2 / self._sxx)
        half = t.ppf(0.975, self.runs - 2) * se
        return float(10**y), float(10 ** (y - half)), float(10 ** (y + half))


def fit_power_law(pairs, errors) -> PowerLaw:
    """The :class:`PowerLaw` through runs at ``pairs`` (one entry per run) with test errors ``errors`` (> 0);
    needs at least two distinct pair counts and three runs."""
    x, y = np.log10(np.asarray(pairs, dtype=float)), np.log10(np.asarray(errors, dtype=float))
    if len(np.unique(x)) < 2 or len(x) < 3:
        raise ValueError("a power law needs runs at two or more pair counts, three runs or more")
    x_mean, sxx = x.mean(), float(((x - x.mean()) ** 2).sum())
    slope = float(((x - x_mean) * (y - y.mean())).sum() / sxx)
    intercept = float(y.mean() - slope * x_mean)
    residual_sd = float(np.sqrt(((y - intercept - slope * x) ** 2).sum() / (len(x) - 2)))
    return PowerLaw(-slope, residual_sd / np.sqrt(sxx), intercept, residual_sd,
                    tuple(sorted({int(p) for p in pairs})), len(x), float(x_mean), sxx)
