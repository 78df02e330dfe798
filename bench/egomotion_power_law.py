"""Egomotion's few-label error against pretraining pairs as a power law, and the 5M value it implies.

Reads the committed finetunes of the egomotion snapshots at 0.25M, 0.5M, 0.75M and 1M pairs (seed's protocol,
today's finetuning rule, 3 runs each, the same label draws; docs/egomotion_paper_mnist/finetune_*_rule1_egomotion*.csv),
fits ``error = a * pairs^-b`` to every run's error (features.egomotion.scaling.fit_power_law) at 100 and 300
labels, where egomotion's head fits its labelled digits (training error 0), and prints the exponent, the fit at
1M and its value at the seed's 5M with a 95% interval: an EXTRAPOLATION of a trend at a constant learning rate
(the seed's schedule halves it after 1.25M pairs), not a result.

    python bench/egomotion_power_law.py
"""
from __future__ import annotations

import csv
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from encoding.report.published import SEED_DIGIT_ERRORS  # noqa: E402
from features.egomotion.scaling import fit_power_law  # noqa: E402

DOCS = ROOT / "docs" / "egomotion_paper_mnist"
SOURCES = {250_000: DOCS / "finetune_250k_rule1_egomotion_100_300.csv",
           500_000: DOCS / "finetune_500k_rule1_egomotion_100_300.csv",
           750_000: DOCS / "finetune_750k_rule1_egomotion_100_300.csv",
           1_000_000: DOCS / "finetune_1m_rule1_egomotion.csv"}


def main() -> None:
    for n in (100, 300):
        pairs, errors = [], []
        for p, path in SOURCES.items():
            rows = [r for r in csv.DictReader(path.open()) if r["method"] == "egomotion" and int(r["n_labels"]) == n]
            pairs += [p] * len(rows)
            errors += [float(r["error"]) for r in rows]
            print(f"{n} labels, {p:,} pairs: " + " / ".join(f"{100 * float(r['error']):.2f}" for r in rows))
        law = fit_power_law(pairs, errors)
        mean, low, high = law.at(5e6)
        print(f"{n} labels: error ~ pairs^-{law.exponent:.3f} (se {law.exponent_se:.3f}, {law.runs} runs); fitted at 1M "
              f"{100 * law.at(1e6)[0]:.2f}%; EXTRAPOLATED to 5M {100 * mean:.1f}% [95%: {100 * low:.1f}, {100 * high:.1f}]"
              f" against the seed's {SEED_DIGIT_ERRORS['egomotion'][n]:.1f}%")


if __name__ == "__main__":
    main()
