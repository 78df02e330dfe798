"""``p2v info``: versions, CPU and devices, and each stage's fast path here (:func:`encoding.base.sys_info.collect`),
printed as text or JSON."""
from __future__ import annotations


def add_parser(subparsers) -> None:
    """Add ``info`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser(
        "info", help="versions, CPU and devices, and the fast path each stage takes here (for bug reports)")
    p.add_argument("--device", default="cpu", help="the device whose fast paths to report (default: cpu)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)


def run(args) -> int:
    """Print the report for ``args.device``."""
    import json

    from encoding.base.sys_info import collect, format_info

    info = collect(args.device)
    print(json.dumps(info, indent=1) if args.json else format_info(info))
    return 0
