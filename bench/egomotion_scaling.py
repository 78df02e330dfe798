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
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(ROOT))

from features.egomotion.scaling import format_points, plot_scaling, read_points, write_points  # noqa: E402

#: (protocol, pretraining pairs, finetune.csv): each file's pretrained methods sit at its pairs; its scratch rows
#: (no pretraining) are the protocol's line. Pairs: iterations x batch of the pretraining that made the file.
SOURCES = [
    ("seed/seed", 563 * 125, DOCS / "egomotion_seed_quick_mnist" / "finetune_seed.csv"),
    ("seed/tuned", 563 * 125, DOCS / "egomotion_seed_quick_mnist" / "finetune_tuned.csv"),
    ("seed/seed", 1689 * 125, DOCS / "egomotion_paper_mnist" / "finetune_211k_seed.csv"),
    ("seed/tuned", 1689 * 125, DOCS / "egomotion_paper_mnist" / "finetune_211k_tuned.csv"),
    # the 5M run's snapshot at 4,000 of its 40,000 iterations (its learning rate not yet halved)
    ("seed/seed", 4000 * 125, DOCS / "egomotion_paper_mnist" / "finetune_500k_seed.csv"),
    ("seed/tuned", 4000 * 125, DOCS / "egomotion_paper_mnist" / "finetune_500k_tuned.csv"),
    # ... and at 8,000 (its learning rate still 0.01: the first halving is at 10,000)
    ("seed/seed", 8000 * 125, DOCS / "egomotion_paper_mnist" / "finetune_1m_seed.csv"),
    ("seed/tuned", 8000 * 125, DOCS / "egomotion_paper_mnist" / "finetune_1m_tuned.csv"),
    ("tuned/tuned", 1100 * 64, DOCS / "egomotion_quick_mnist" / "finetune.csv"),
    ("tuned/tuned", 11000 * 64, DOCS / "egomotion_mnist_11000" / "finetune.csv"),
]
METHODS = ("scratch", "sfa_m10", "egomotion")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=DOCS / "egomotion_paper_mnist")
    args = parser.parse_args(argv)
    points = read_points(SOURCES, METHODS, root=ROOT)
    for _, _, path in SOURCES:
        if not path.is_file():
            print(f"# not yet there, skipped: {path.relative_to(ROOT)}")
    args.out.mkdir(parents=True, exist_ok=True)
    write_points(points, args.out / "scaling.csv")
    plot_scaling(points, args.out / "scaling.png")
    print(format_points(points), end="")
    print(f"wrote {args.out / 'scaling.png'} and {args.out / 'scaling.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
