"""``p2v egomotion``: learning to see by moving. Its subcommands have their own parser
(:func:`p2v.egomotion.cli.build_parser`); this command hands them the rest of the command line.

:func:`p2v.cli.main` passes ``p2v egomotion ...`` on after a ``--``, so ``--help`` and every option reach
that parser untouched.
"""
from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    """Add ``egomotion``, which takes the rest of the command line, to the ``p2v`` subparsers."""
    p = subparsers.add_parser(
        "egomotion", help="learning to see by moving: pretrain | finetune | table | filters | keypoints", add_help=False
    )
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``p2v egomotion`` on the rest of the command line; its exit status."""
    from p2v.egomotion.cli import main

    rest = args.rest[1:] if args.rest[:1] == ["--"] else args.rest
    return main(rest)
