"""``p2v tuning``: rank a large image collection by each voxel's predicted response (:func:`p2v.tuning.run_tuning`)."""
from __future__ import annotations

from pathlib import Path

from p2v.commands.options import add_force, csv_list


def add_parser(subparsers) -> None:
    """Add ``tuning`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser("tuning", help="rank a large image collection by each voxel's predicted response")
    p.add_argument("--fit", required=True, type=Path)
    p.add_argument("--collection", default="embedded", help="'embedded', a folder of images, or an .npy array")
    p.add_argument("--n-images", type=int, default=20000, help="for the embedded collection")
    p.add_argument("--voxels", type=lambda s: [int(v) for v in csv_list(s)], default=None,
                   help="default: the best voxel of each ROI")
    p.add_argument("--k", type=int, default=6)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    add_force(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Rank the collection for the fit's voxels into ``args.out``."""
    from p2v.tuning import run_tuning

    run_tuning(fit=args.fit, out=args.out, collection=args.collection, n_images=args.n_images, voxels=args.voxels,
               k=args.k, batch_size=args.batch_size, device=args.device, seed=args.seed, force=args.force)
    return 0
