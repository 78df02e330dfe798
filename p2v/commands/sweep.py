"""``p2v sweep``: subjects x models x layers from a plan file, resumably (:func:`p2v.sweep.run_sweep`)."""
from __future__ import annotations

from pathlib import Path

from p2v.commands.options import add_dask


def add_parser(subparsers) -> None:
    """Add ``sweep`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser(
        "sweep", help="subjects x models x layers: extractions, fits and ROI reports from a plan (resumable)")
    p.add_argument("--plan", required=True, type=Path, help="plan file (TOML; see docs/scale_out.md)")
    add_dask(p)
    p.add_argument("--force", action="store_true", help="redo every unit, even those already done")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run the plan's units; exit status 1 when any failed."""
    from p2v.sweep import run_sweep

    result = run_sweep(plan=args.plan, scheduler=args.scheduler, workers=args.workers, force=args.force)
    return 1 if result.failed else 0
