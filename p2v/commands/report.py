"""``p2v report``: the ROI table of one or more fits, bootstrapped (:func:`encoding.report.write.write_report`)."""
from __future__ import annotations

from pathlib import Path

from p2v.commands.options import add_force, csv_list


def add_parser(subparsers) -> None:
    """Add ``report`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser("report", help="ROI table (%% significant, %% explained variance, bootstrap)")
    p.add_argument("--fit", required=True, action="append", type=Path)
    p.add_argument("--labels", type=csv_list, default=None, help="one label per --fit (default: directory names)")
    p.add_argument("--n-bootstrap", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    add_force(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Write the ROI tables of ``args.fit`` into ``args.out``."""
    from encoding.report.write import write_report

    write_report(fits=args.fit, out=args.out, labels=args.labels, n_bootstrap=args.n_bootstrap, seed=args.seed,
                 force=args.force)
    return 0
