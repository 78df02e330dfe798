"""``p2v demo``: the whole analysis on a synthetic study, end to end (:func:`p2v.demo.run_demo`)."""
from __future__ import annotations

from pathlib import Path

from p2v.commands.options import add_force, add_preset


def add_parser(subparsers) -> None:
    """Add ``demo`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser("demo", help="the whole analysis on a synthetic study, end to end")
    p.add_argument("--out", required=True, type=Path)
    add_preset(p)
    add_force(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Run the demo into ``args.out``."""
    from p2v.demo import run_demo

    run_demo(out=args.out, preset=args.preset, seed=args.seed, weights=args.weights, device=args.device,
             force=args.force, space=args.space)
    return 0
