"""``p2v extract``: the images of a study -> a feature store, one ``.npy`` per layer
(:func:`features.extract.extract_study`)."""
from __future__ import annotations

from pathlib import Path

from p2v.commands.options import add_force, csv_list


def add_parser(subparsers) -> None:
    """Add ``extract`` and its options to the ``p2v`` subparsers."""
    p = subparsers.add_parser("extract", help="images of a study -> feature store (one .npy per layer)")
    p.add_argument("--study", required=True, type=Path)
    p.add_argument("--model", required=True, help="alexnet, caffenet, gabor, categories, or a torchvision model name")
    p.add_argument("--weights", default="random", help="random (seeded), imagenet, or a state_dict file")
    p.add_argument("--layers", type=csv_list, default=None,
                   help="layer names, or node names for other torchvision models")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--device", default="cpu")
    p.add_argument("--fast", action="store_true",
                   help="the device's native fast path: bf16 autocast where the CPU runs bf16 in hardware, "
                        "else channels_last float32 (agreement with fp32 is measured and recorded; see `p2v info`)")
    p.add_argument("--compute-dtype", default=None, choices=["float32", "bfloat16", "float16"],
                   help="force the fast path's compute dtype, native or not (implies --fast)")
    p.add_argument("--dtype", default="float32", choices=["float32", "float16"], help="dtype of the stored features")
    p.add_argument("--resize", default="stretch", choices=["stretch", "pad"],
                   help="ConvNets: a non-square image is stretched to the square input (default) or padded to a "
                        "square with the ImageNet mean colour first (aspect ratio kept)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    add_force(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Extract the study's features into ``args.out``."""
    from features.extract import extract_study

    extract_study(study=args.study, model=args.model, out=args.out, weights=args.weights, layers=args.layers,
                  batch_size=args.batch_size, device=args.device, fast=args.fast, dtype=args.dtype, seed=args.seed,
                  force=args.force, compute_dtype=args.compute_dtype, aspect=args.resize)
    return 0
