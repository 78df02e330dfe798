"""``p2v figures``: a fit's flatmaps, NIfTI/GIFTI maps, brain and cortex views and partition maps, into a folder
(:func:`encoding.viz.fit_figures.write_figures`)."""
from __future__ import annotations

from pathlib import Path

from p2v.commands.options import add_force


def add_parser(subparsers) -> None:
    """Add ``figures`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser("figures", help="flatmaps of accuracy and best layer (PNG, SVG, NIfTI); brain views "
                                              "for MNI152 studies (nilearn)")
    p.add_argument("--fit", required=True, type=Path)
    p.add_argument("--study", type=Path, default=None, help="default: the study recorded in fit.json")
    p.add_argument("--out", required=True, type=Path)
    add_force(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Draw the figures of ``args.fit`` into ``args.out``."""
    from encoding.viz.fit_figures import write_figures

    write_figures(fit=args.fit, out=args.out, study=args.study, force=args.force)
    return 0
