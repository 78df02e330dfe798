"""Issue 39 item 3: the head-fit measurements of every method in one table, and the counts a rule must give.

Reads the outputs of ``bench/egomotion_fit.py`` in ``docs/egomotion_paper_mnist/head_fit/*.txt`` (training error
of a head on a frozen BCNN, or of scratch, after each iteration count, one label draw per run) and prints, per
method, net, label budget and draw, the training error at each count and the count it needs: the smallest count
whose doubling lowers the training error by less than 0.1 points, or where it is 0 (training error only; test
error is never read).
Where even the last doubling measured lowered it by more, the need is censored (``> N``).

    .venv/bin/python bench/egomotion_head_fit_summary.py > docs/egomotion_paper_mnist/head_fit/summary.md
"""
from __future__ import annotations

import re
import sys
from collections import defaultdict
from pathlib import Path

HEAD_FIT = Path(__file__).resolve().parents[1] / "docs" / "egomotion_paper_mnist" / "head_fit"
LINE = re.compile(r"^(?:head on \S*/(?P<net>[\w.]+)|(?P<scratch>scratch))\s+labels (?P<labels>\d+)\s+run (?P<run>\d+)"
                  r"\s+iterations (?P<iterations>\d+)\s+training error (?P<error>[\d.]+)%")
WITHIN = 0.1  # points of training error that count as no better
#: The rule of today (features.egomotion.budgets.finetune_iterations, quick budget, seed protocol).
TODAY = {100: 100, 300: 100, 1000: 206, 10000: 820}


def read_runs(folder: Path = HEAD_FIT) -> dict[tuple[str, int, int], dict[int, float]]:
    """(net, labels, run) -> {iterations: training error %}, over every output file (repeats agree or the later wins)."""
    runs: dict[tuple[str, int, int], dict[int, float]] = defaultdict(dict)
    for path in sorted(folder.glob("*.txt")):
        for line in path.read_text().splitlines():
            m = LINE.match(line.strip())
            if m:
                net = "scratch" if m["scratch"] else m["net"].replace("_1000000", "_1m").replace("_500000", "_500k")
                runs[(net, int(m["labels"]), int(m["run"]))][int(m["iterations"])] = float(m["error"])
    return dict(runs)


def needed(errors: dict[int, float]) -> tuple[int, bool]:
    """The smallest count whose doubling improves the training error by < WITHIN points, and whether it was
    reached (False: censored at the largest count measured)."""
    counts = sorted(errors)
    for c in counts:
        if errors[c] == 0 or (2 * c in errors and errors[c] - errors[2 * c] < WITHIN):
            return c, True  # nothing left to fit, or the next doubling gains less than WITHIN
    return counts[-1], False


def main() -> int:
    runs = read_runs()
    if not runs:
        print(f"no head-fit outputs in {HEAD_FIT}", file=sys.stderr)
        return 1
    print("# Finetuning iterations each method needs to fit its labelled digits (issue 39, item 3)\n")
    print("Training error (%) after each iteration count; *need*: the smallest count where it is 0 or whose doubling")
    print(f"lowers it by less than {WITHIN} points (`>`: the last count measured, not yet there). Quick budget,")
    print("seed protocol, float32, one thread (`bench/egomotion_fit.py`; scratch trains the whole BCNN, the others")
    print("a head on their frozen pretrained BCNN). Made by `bench/egomotion_head_fit_summary.py`.\n")
    print("| net | labels | draw | training error by iterations | need | today's rule |")
    print("|---|---:|---:|---|---:|---:|")
    slowest: dict[int, tuple[int, bool, str]] = {}
    for (net, labels, run), errors in sorted(runs.items(), key=lambda kv: (kv[0][1], kv[0][0], kv[0][2])):
        count, reached = needed(errors)
        cells = ", ".join(f"{c}: {e:.2f}" for c, e in sorted(errors.items()))
        print(f"| {net} | {labels} | {run} | {cells} | {'' if reached else '> '}{count} | {TODAY.get(labels, '')} |")
        best = slowest.get(labels)
        if best is None or (count, not reached) > (best[0], not best[1]):
            slowest[labels] = (count, reached, net)
    print("\nThe slowest net per label budget (the count a rule fair to every method must give):\n")
    print("| labels | need | net | today's rule | ratio |")
    print("|---:|---:|---|---:|---:|")
    for labels, (count, reached, net) in sorted(slowest.items()):
        today = TODAY.get(labels)
        ratio = f"{'> ' if not reached else ''}{count / today:.0f}x" if today else ""
        print(f"| {labels} | {'' if reached else '> '}{count} | {net} | {today or ''} | {ratio} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
