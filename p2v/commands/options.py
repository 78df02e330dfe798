"""Options and argument types that several ``p2v`` subcommands share."""
from __future__ import annotations

import argparse


def csv_list(text: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``: a comma-separated option's values, blanks dropped."""
    return [t.strip() for t in text.split(",") if t.strip()]


def add_dask(parser: argparse.ArgumentParser) -> None:
    """``--scheduler ADDRESS`` or ``--workers N``: where the Dask work runs (one of them, or neither)."""
    engine = parser.add_mutually_exclusive_group()
    engine.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="run on the Dask cluster of this scheduler, e.g. tcp://host:8786")
    engine.add_argument("--workers", metavar="N", type=int, default=None,
                        help="run on a local Dask cluster of N worker processes")


def _add_space(parser: argparse.ArgumentParser) -> None:
    """``--space sheet|fsaverage5``: where a synthetic study's voxels sit."""
    parser.add_argument("--space", default="sheet", choices=["sheet", "fsaverage5"],
                        help="where the voxels sit: sheet (a flat synthetic sheet, default) or fsaverage5 (vertices "
                             "of both hemispheres of the real cortex, the ROIs where they are in human cortex; needs "
                             "nilearn)")


def add_preset(parser: argparse.ArgumentParser, weights_help: str | None = None) -> None:
    """``--preset``, ``--seed``, ``--weights``, ``--device`` and ``--space``: a synthetic study's preset, as
    ``p2v simulate`` and ``p2v demo`` take it."""
    parser.add_argument("--preset", default="small", choices=["paper", "small", "tiny", "nsd"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--weights", default="random", help=weights_help)
    parser.add_argument("--device", default="cpu")
    _add_space(parser)


def add_force(parser: argparse.ArgumentParser) -> None:
    """``--force``: overwrite an existing output directory."""
    parser.add_argument("--force", action="store_true", help="overwrite an existing output directory")
