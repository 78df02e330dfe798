"""Egomotion and SFA against pretraining pairs: the trend where the seed's 5M-pair budget is out of reach.

MNIST test error at 100 and 300 labels against the number of pretraining pairs
for egomotion and SFA (m=10), with training from scratch as a line (it sees no
pairs), one row per protocol (pretraining/finetuning), and the seed's Table 2.1
at its 5M pairs. Every point is the mean +- sd over the runs of a committed
``finetune.csv`` (one row per run), so nothing is copied by hand:

    python bench/egomotion_scaling.py [--out docs/egomotion_paper_mnist]

writes ``scaling.png`` and ``scaling.csv`` (protocol, method, pairs, n_labels,
error_mean, error_sd, runs, source) there and prints the table beside the seed's.
"""
from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"

#: (protocol, pretraining pairs, finetune.csv): each file's pretrained methods sit at its pairs; its scratch rows
#: (no pretraining) are the protocol's line. Pairs: iterations x batch of the pretraining that made the file.
SOURCES = [
    ("seed/seed", 563 * 125, DOCS / "egomotion_seed_quick_mnist" / "finetune_seed.csv"),
    ("seed/tuned", 563 * 125, DOCS / "egomotion_seed_quick_mnist" / "finetune_tuned.csv"),
    ("seed/seed", 1689 * 125, DOCS / "egomotion_paper_mnist" / "finetune_211k_seed.csv"),
    ("seed/tuned", 1689 * 125, DOCS / "egomotion_paper_mnist" / "finetune_211k_tuned.csv"),
    ("tuned/tuned", 1100 * 64, DOCS / "egomotion_quick_mnist" / "finetune.csv"),
    ("tuned/tuned", 11000 * 64, DOCS / "egomotion_mnist_11000" / "finetune.csv"),
]
METHODS = ("scratch", "sfa_m10", "egomotion")
LABELS = (100, 300)
#: The seed's Table 2.1 (% error), at its 5M pretraining pairs.
SEED_PAIRS = 5_000_000
SEED_TABLE = {"scratch": {100: 20.1, 300: 8.3}, "sfa_m10": {100: 11.2, 300: 6.4}, "egomotion": {100: 8.7, 300: 3.6}}
COLORS = {"scratch": "0.4", "sfa_m10": "tab:blue", "egomotion": "tab:red"}


def read_points(sources=SOURCES) -> list[dict]:
    """Mean and sd over runs per (protocol, method, pairs, n_labels); scratch gets pairs 0. Missing files skipped."""
    runs = defaultdict(list)
    where = {}
    for protocol, pairs, path in sources:
        if not path.is_file():
            print(f"# not yet there, skipped: {path.relative_to(ROOT)}")
            continue
        with path.open() as f:
            for row in csv.DictReader(f):
                method, n = row["method"], int(row["n_labels"])
                if method not in METHODS or n not in LABELS:
                    continue
                key = (protocol, method, 0 if method == "scratch" else pairs, n)
                runs[key].append(float(row["error"]))
                where[key] = str(path.relative_to(ROOT))
    return [{"protocol": p, "method": m, "pairs": pairs, "n_labels": n, "error_mean": float(np.mean(e)),
             "error_sd": float(np.std(e, ddof=1)) if len(e) > 1 else float("nan"), "runs": len(e),
             "source": where[(p, m, pairs, n)]} for (p, m, pairs, n), e in sorted(runs.items())]


def plot(points: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    protocols = sorted({p["protocol"] for p in points}, key=["seed/seed", "seed/tuned", "tuned/tuned"].index)
    fig, axes = plt.subplots(len(protocols), len(LABELS), figsize=(9, 2.8 * len(protocols)), squeeze=False,
                             sharex=True)
    for i, protocol in enumerate(protocols):
        for j, n in enumerate(LABELS):
            ax = axes[i, j]
            here = [p for p in points if p["protocol"] == protocol and p["n_labels"] == n]
            for method in METHODS:
                rows = sorted((p for p in here if p["method"] == method), key=lambda p: p["pairs"])
                if not rows:
                    continue
                mean = np.array([100 * p["error_mean"] for p in rows])
                sd = np.nan_to_num(np.array([100 * p["error_sd"] for p in rows]))
                if method == "scratch":
                    ax.axhline(mean[0], color=COLORS[method], lw=1.5, label="scratch (no pairs)")
                    ax.axhspan(mean[0] - sd[0], mean[0] + sd[0], color=COLORS[method], alpha=0.15, lw=0)
                else:
                    ax.errorbar([p["pairs"] for p in rows], mean, yerr=sd, color=COLORS[method], marker="o",
                                capsize=3, label=method.replace("_m10", " (m=10)"))
                ax.plot([SEED_PAIRS], [SEED_TABLE[method][n]], marker="*", ms=11, color=COLORS[method], ls="none")
            ax.set_xscale("log")
            ax.set_xlim(3e4, 1e7)
            ax.axvline(SEED_PAIRS, color="0.7", ls=":", lw=1)
            ax.set_title(f"{protocol}: {n} labels", fontsize=10)
            ax.set_ylabel("MNIST test error (%)")
            if i == len(protocols) - 1:
                ax.set_xlabel("pretraining pairs (log; stars: the seed's Table 2.1 at 5M)")
    axes[0, 0].legend(fontsize=8, frameon=False)
    fig.suptitle("Few-label error against pretraining pairs (mean ± sd over 3 runs; protocol = pretraining/finetuning)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DOCS / "egomotion_paper_mnist")
    args = parser.parse_args(argv)
    points = read_points()
    args.out.mkdir(parents=True, exist_ok=True)
    fields = ["protocol", "method", "pairs", "n_labels", "error_mean", "error_sd", "runs", "source"]
    with (args.out / "scaling.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fields)
        writer.writeheader()
        writer.writerows(points)
    plot(points, args.out / "scaling.png")
    print("| protocol | method | pairs | 100 labels | 300 labels | seed (5M pairs): 100 / 300 |")
    print("|---|---|---:|---|---|---|")
    groups = defaultdict(dict)
    for p in points:
        groups[(p["protocol"], p["method"], p["pairs"])][p["n_labels"]] = p
    for (protocol, method, pairs), cells in groups.items():
        text = [f"{100 * cells[n]['error_mean']:.1f} ± {100 * cells[n]['error_sd']:.1f}" if n in cells else "-"
                for n in LABELS]
        seed = " / ".join(f"{SEED_TABLE[method][n]:.1f}" for n in LABELS)
        print(f"| {protocol} | {method} | {pairs:,} | {text[0]} | {text[1]} | {seed} |")
    print(f"wrote {args.out / 'scaling.png'} and {args.out / 'scaling.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
