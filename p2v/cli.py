"""The ``p2v`` command: collects the subcommands of :mod:`p2v.commands`, one module each.

Each subcommand's module adds its parser (``add_parser``) and runs it (``run``: parse, call one function of
the job, imported lazily so ``p2v --help`` is instant). Input that is wrong raises
:class:`encoding.base.errors.InputError`, printed here as one line with exit status 2.
"""
from __future__ import annotations

import argparse
import sys

from p2v.commands import (
    demo,
    egomotion,
    extract,
    figures,
    fit,
    import_study,
    info,
    page,
    report,
    simulate,
    sweep,
    tuning,
)

#: The subcommands, in the order ``p2v --help`` lists them.
COMMANDS = (simulate, import_study, extract, fit, sweep, report, figures, page, tuning, info, demo, egomotion)


def build_parser() -> argparse.ArgumentParser:
    """The ``p2v`` parser: one subparser per module of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="p2v",
        description="pixels2voxels: which feature space, and which network layer, best explains each voxel.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for command in COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``p2v``; returns the exit status."""
    from encoding.base.errors import InputError

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["egomotion"]:  # its own parser, --help included
        argv = ["egomotion", "--", *argv[1:]]
    if argv[:1] == ["import"] and argv[1:2] and argv[1] in import_study.DATASETS:  # p2v import nsd: its own parser
        args = import_study.dataset_parser(argv[1]).parse_args(argv[2:])
    else:
        args = build_parser().parse_args(argv)
    try:
        if getattr(args, "device", None) is not None:  # a missing GPU is one line, before any work
            from encoding.base.hardware import resolve_device

            resolve_device(args.device)
        result = args.func(args)
    except InputError as exc:
        print(f"p2v {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"p2v {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
