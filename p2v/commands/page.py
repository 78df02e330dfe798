"""``p2v page``: one self-contained ``index.html`` for fits, their report, figures and tuning
(:func:`encoding.page.analysis_page.write_page`)."""
from __future__ import annotations

import shlex
import sys
from pathlib import Path

from p2v.commands.options import add_force, csv_list


def add_parser(subparsers) -> None:
    """Add ``page`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser("page", help="one self-contained index.html for fits (and their report, figures, "
                                           "tuning): offline, every image embedded")
    p.add_argument("--fit", required=True, action="append", type=Path, help="fit directory (repeatable: side by side)")
    p.add_argument("--labels", type=csv_list, default=None, help="one label per --fit (default: directory names)")
    p.add_argument("--report", type=Path, default=None,
                   help="p2v report directory of these fits (default: the ROI table is computed for the page)")
    p.add_argument("--figures", type=Path, action="append", default=None,
                   help="p2v figures directory: its brain views and partition maps (repeatable)")
    p.add_argument("--tuning", type=Path, action="append", default=None, help="p2v tuning directory (repeatable)")
    p.add_argument("--study", type=Path, default=None, help="default: the study recorded in fit.json")
    p.add_argument("--n-best", type=int, default=10, help="best voxels listed per ROI and fit")
    p.add_argument("--out", required=True, type=Path, help="directory to write index.html into")
    add_force(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Write the page into ``args.out``; it records the command line when run as ``p2v page``."""
    from encoding.page.analysis_page import write_page

    command = shlex.join(["p2v", *sys.argv[1:]]) if sys.argv[1:2] == ["page"] else ""
    write_page(fits=args.fit, out=args.out, labels=args.labels, report=args.report, figures=args.figures or (),
               tuning=args.tuning or (), study=args.study, n_best=args.n_best, force=args.force, command=command)
    return 0
