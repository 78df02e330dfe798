"""Issue 39 item 4: test error by method and label budget from finetune.csv files, with each method's paired
difference from scratch (the same label draw and seed, run by run), beside the seed's Table 2.1.

    .venv/bin/python bench/egomotion_paired_table.py A/finetune.csv [B/finetune.csv ...]

Each file's rows (method, n_labels, run, error, iterations, train_error) are pooled, a later file's replacing an
earlier one's for the same method, budget and run (so pass scratch's file first where it also holds another net's
rows); a method's row gives mean ± sd
over runs, the iterations the runs took and their training error; its difference from scratch is per run, in
points, where both have that run.
"""
from __future__ import annotations

import csv
import sys
from collections import defaultdict

import numpy as np

#: The seed's Table 2.1 (error %, 5M pairs), by label budget.
SEED = {"egomotion": {100: 8.7, 300: 3.6, 1000: 2.0, 10000: 0.9},
        "sfa": {100: 11.2, 300: 6.4, 1000: 3.5, 10000: 2.1},
        "scratch": {100: 20.1, 300: 8.3, 1000: 4.5, 10000: 1.6}}


def read(paths: list[str]) -> dict[tuple[str, int], dict[int, dict]]:
    rows: dict[tuple[str, int], dict[int, dict]] = defaultdict(dict)
    for path in paths:
        with open(path) as f:
            for r in csv.DictReader(f):
                rows[(r["method"], int(r["n_labels"]))][int(r["run"])] = r
    return rows


def main(paths: list[str]) -> int:
    rows = read(paths)
    methods = sorted({m for m, _ in rows}, key=lambda m: (m == "scratch", m))
    budgets = sorted({n for _, n in rows})
    print("| method | " + " | ".join(f"{n} labels" for n in budgets) + " |")
    print("|---|" + "---|" * len(budgets))
    for name, seed in SEED.items():
        print(f"| the seed's {name} (5M) | " + " | ".join(f"{seed.get(n, '')}" for n in budgets) + " |")
    for m in methods:
        cells = []
        for n in budgets:
            runs = rows.get((m, n), {})
            if not runs:
                cells.append("")
                continue
            err = np.array([float(r["error"]) * 100 for r in runs.values()])
            its = sorted({int(r["iterations"]) for r in runs.values()})
            train = max(float(r["train_error"]) * 100 for r in runs.values())
            cell = f"{err.mean():.1f} ± {err.std(ddof=1) if len(err) > 1 else 0:.1f} ({'/'.join(map(str, its))} it., train ≤ {train:.1f})"
            scratch = rows.get(("scratch", n), {})
            paired = [float(runs[r]["error"]) * 100 - float(scratch[r]["error"]) * 100 for r in sorted(runs) if r in scratch]
            if m != "scratch" and paired:
                cell += " vs scratch " + " / ".join(f"{d:+.1f}" for d in paired)
            cells.append(cell)
        print(f"| {m} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
