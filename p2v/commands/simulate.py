"""``p2v simulate``: write a synthetic study with known ground truth (:func:`p2v.simulate.simulate_preset`)."""
from __future__ import annotations

from pathlib import Path

from p2v.commands.options import add_force, add_preset


def add_parser(subparsers) -> None:
    """Add ``simulate`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser("simulate", help="write a synthetic study with known ground truth")
    add_preset(p, weights_help="AlexNet weights driving the voxels: random, imagenet or a state_dict file")
    p.add_argument("--out", required=True, type=Path)
    add_force(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Simulate the preset into ``args.out``."""
    from p2v.simulate import simulate_preset

    simulate_preset(preset=args.preset, seed=args.seed, out=args.out, weights=args.weights, device=args.device,
                    force=args.force, space=args.space)
    return 0
