"""``p2v egomotion``: pretrain | finetune | chain | table | filters | keypoints.

A digit run, end to end::

    p2v egomotion pretrain --method all --budget quick --mnist DIR --out RUN/pretrain
    p2v egomotion finetune --pretrained RUN/pretrain --mnist DIR --out RUN/finetune
    p2v egomotion table    --finetune RUN/finetune --out RUN/table

or all of it at once, resumable (:mod:`p2v.egomotion.chain`)::

    p2v egomotion chain --budget paper --protocol seed --mnist DIR --out RUN

and a natural-image one::

    p2v egomotion pretrain --data natural --budget quick --out NAT/pretrain
    p2v egomotion finetune --pretrained NAT/pretrain --out NAT/finetune
    p2v egomotion table    --finetune NAT/finetune --out NAT/table
    p2v egomotion filters  --weights NAT/pretrain/egomotion/caffenet.pt --out NAT/conv1.png
    p2v egomotion keypoints --net egomotion=NAT/pretrain/egomotion/caffenet.pt --random --out NAT/keypoints

Bad input prints ``p2v egomotion: error: ...`` and returns 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from encoding.base.errors import InputError
from features.egomotion.budgets import BUDGETS, PROTOCOLS

PROG = "p2v egomotion"


def _ints(text: str) -> list[int]:
    try:
        values = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or any(v <= 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def _pair_counts(text: str) -> list[int]:
    """``0.5M,1M,2M`` (or plain integers, K/M suffixes) -> pair counts, ascending."""
    scale = {"k": 1_000, "m": 1_000_000}
    values = []
    for token in (t.strip().lower() for t in text.split(",") if t.strip()):
        try:
            number = float(token[:-1]) * scale[token[-1]] if token[-1] in scale else float(token)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected pair counts like 0.5M,1M,2M, got {text!r}") from None
        if number <= 0 or number != int(number):
            raise argparse.ArgumentTypeError(f"expected positive whole pair counts, got {token!r}")
        values.append(int(number))
    if not values:
        raise argparse.ArgumentTypeError(f"expected pair counts like 0.5M,1M,2M, got {text!r}")
    return sorted(set(values))


def _common(p: argparse.ArgumentParser, out_help: str) -> None:
    """The training commands' options: :func:`_run_args` and the compute precision."""
    _run_args(p, out_help)
    p.add_argument("--no-fast", dest="fast", action="store_false", default=None,
                   help="plain float32, no channels_last (default: the fast path this device has natively: "
                        "bf16 autocast only where the CPU runs bf16 in hardware; see `p2v info`)")
    p.add_argument("--compute-dtype", default=None, choices=["float32", "bfloat16", "float16"],
                   help="force the compute dtype, native or not")


def _run_args(p: argparse.ArgumentParser, out_help: str) -> None:
    """Seed, device, threads, progress and the output folder, for every command that computes."""
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--out", required=True, type=Path, help=out_help)
    p.add_argument("--force", action="store_true", help="overwrite an existing output directory")


def _budget_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--budget", default="quick", choices=sorted(BUDGETS), help="quick (minutes on 2 cores) or paper (the seed's 40K iterations)")
    p.add_argument("--protocol", default="tuned", choices=sorted(PROTOCOLS),
                   help="tuned (Adam, tuned on MNIST; the default) or seed (the seed's SGD, lr 0.01 halved every "
                        "quarter, batch 125, finetuning at a constant 0.01)")
    p.add_argument("--checkpoint-seconds", type=float, default=120.0,
                   help="save the training state this often (default 120); the same command run again on an "
                        "unfinished --out continues from it")


def _digit_data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mnist", type=Path, default=None,
                   help="folder with the MNIST IDX files (gzipped or not); default: scikit-learn's bundled digits")
    p.add_argument("--download", action="store_true", help="let torchvision download MNIST into --mnist if it is missing")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description="Learning to see by moving: egomotion and slowness pretraining, evaluated as the seed does.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("pretrain", help="train siamese base networks on pairs with known motion")
    p.add_argument("--data", default="digits", choices=["digits", "natural"])
    p.add_argument("--method", default="egomotion", choices=["egomotion", "sfa", "all"],
                   help="all = egomotion + sfa with margins 10 and 100 (digits)")
    p.add_argument("--margin", type=float, default=None, help="contrastive margin for --method sfa")
    _budget_args(p)
    p.add_argument("--iterations", type=int, default=None, help="override the budget's pretraining iterations")
    p.add_argument("--batch-size", type=int, default=None, help="override the budget's pairs per iteration")
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--crop-size", type=int, default=None, help="natural: crop side fed to CaffeNet")
    p.add_argument("--n-images", type=int, default=None, help="natural: embedded stimuli to draw pairs from")
    p.add_argument("--image-size", type=int, default=None, help="natural: side of the stimuli")
    p.add_argument("--snapshots", type=_pair_counts, default=[],
                   help="digits: also write the weights after these many pairs of the same run, e.g. 0.5M,1M,2M "
                        "(each into OUT/<method>_snapshots/<pairs>/ with its pretrain.json; finetune takes one "
                        "like any pretrained folder); a resumed run keeps those already written")
    p.add_argument("--heldout-pairs", type=int, default=512, help="natural: pairs for the held-out transformation accuracy")
    p.add_argument("--top", default="correlation", choices=["correlation", "concat"],
                   help="natural: the top network on the two conv5 maps: correlation (the scaled variant that learns "
                        "on a CPU; the default) or concat (the seed's C256-C128-F500-D-Op)")
    _digit_data_args(p)
    _common(p, "output folder: one subfolder per method")
    p.set_defaults(func=_cmd_pretrain)

    p = sub.add_parser("finetune", help="digits: finetune on few labels (Table 2.1); natural: per-layer linear classifiers (Table 2.2)")
    p.add_argument("--pretrained", required=True, type=Path, help="output folder of 'pretrain'")
    p.add_argument("--no-scratch", dest="scratch", action="store_false", help="digits: skip training from scratch")
    p.add_argument("--labels", type=_ints, default=[100, 300, 1000, 10000], help="digits: label budgets (default 100,300,1000,10000)")
    p.add_argument("--per-category", type=_ints, default=[5, 20], help="natural: labelled images per category (default 5,20)")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--n-images", type=int, default=None, help="natural: evaluation stimuli (default 600)")
    p.add_argument("--test-limit", type=int, default=None, help="digits: use only the first N test digits (default: all)")
    _budget_args(p)
    p.add_argument("--iterations", type=int, default=None,
                   help="digits: exactly N finetuning iterations at every label budget (default: the budget's, "
                        "more for larger labelled sets: budgets.finetune_iterations)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--until-fit", action="store_true",
                   help="digits: the stopping rule, one for every method: from each label budget's count, double "
                        "the iterations while the training error on the labelled digits falls by >= 0.1 points and "
                        "is not 0, at most 6 times (64x); needs the constant schedule of --protocol seed")
    _digit_data_args(p)
    _common(p, "output folder (finetune.csv, finetune.json)")
    p.set_defaults(func=_cmd_finetune)

    p = sub.add_parser("chain", help="digits, end to end and resumable: pretrain all methods (with snapshots), "
                                     "finetune the nets and the snapshots, table, scaling figure")
    _budget_args(p)
    p.add_argument("--snapshots", type=_pair_counts, default=None,
                   help="pairs at which to snapshot every pretraining, e.g. 0.5M,1M,2M (the default at --budget "
                        "paper; none otherwise)")
    p.add_argument("--labels", type=_ints, default=[100, 300, 1000, 10000], help="label budgets of the final nets' table")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--iterations", type=int, default=None, help="override the budget's pretraining iterations")
    p.add_argument("--batch-size", type=int, default=None, help="override the budget's pairs per iteration")
    p.add_argument("--finetune-iterations", type=int, default=None,
                   help="exactly N finetuning iterations at every label budget (default: the budget's rule)")
    p.add_argument("--test-limit", type=int, default=None, help="use only the first N test digits (default: all)")
    _digit_data_args(p)
    _common(p, "output folder: pretrain/, finetune/, finetune_snapshots/, table/, scaling.png")
    p.set_defaults(func=_cmd_chain)

    p = sub.add_parser("table", help="the seed's tables from a finetune folder: printed and written (table.csv)")
    p.add_argument("--finetune", required=True, type=Path, help="output folder of 'finetune'")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=_cmd_table, threads=None)

    p = sub.add_parser("filters", help="conv1 filter grid (Fig. 2.3) as a PNG")
    p.add_argument("--weights", required=True, type=Path, help="caffenet.pt or bcnn.pt, or the folder holding one")
    p.add_argument("--out", required=True, type=Path, help="PNG file to write")
    p.add_argument("--change", action="store_true",
                   help="draw trained minus initial weights (the initialisation rebuilt from pretrain.json's seed)")
    p.add_argument("--force", action="store_true")
    p.set_defaults(func=_cmd_filters, threads=None)

    p = sub.add_parser("keypoints", help="keypoint matching with known correspondences (Fig. 2.4 analogue): "
                                         "warped photos and a stereo pair, conv3/conv4 nearest neighbours")
    p.add_argument("--net", action="append", metavar="NAME=PATH",
                   help="a CaffeNet state_dict (caffenet.pt of 'pretrain --data natural', or its folder); repeatable")
    p.add_argument("--random", action="store_true", help="add the seeded random CaffeNet trunk (the seed's AlexNet-Rand)")
    p.add_argument("--warp-sizes", default="0,0.2,0.4,0.6,0.8,1",
                   help="warp sizes, the seed's viewpoint distance (default 0,0.2,...,1; 1 = rotation 30 degrees, "
                        "scale 1.5x, shear 0.3, tilt 1.5x, shift 0.1 of the side)")
    p.add_argument("--warps-per-photo", type=int, default=2, help="random warp directions per photo and size (default 2)")
    p.add_argument("--photos", type=int, default=8, help="how many of the library's 8 photos to warp (default 8)")
    p.add_argument("--keypoints", type=int, default=40, help="keypoints per pair, strongest Harris corners (default 40)")
    p.add_argument("--side", type=int, default=227, help="smaller image side in pixels (default 227, the seed's)")
    p.add_argument("--grid-step", type=float, default=4.0,
                   help="pixels between the candidate matches in image B (default 4)")
    p.add_argument("--threshold", type=float, default=0.05,
                   help="a match is within when its error is at most this fraction of the diagonal (default 0.05)")
    _run_args(p, "output folder (keypoints.csv, .json, .png, .svg)")
    p.set_defaults(func=_cmd_keypoints)
    return parser


def _cmd_pretrain(a) -> int:
    from p2v.egomotion.run import run_pretrain

    run_pretrain(a)
    return 0


def _cmd_finetune(a) -> int:
    from p2v.egomotion.run import run_finetune
    from p2v.egomotion.settings import FinetuneSettings

    run_finetune(FinetuneSettings(
        pretrained=a.pretrained, out=a.out, labels=a.labels, per_category=a.per_category, runs=a.runs,
        scratch=a.scratch, n_images=a.n_images, test_limit=a.test_limit, budget=a.budget, protocol=a.protocol,
        iterations=a.iterations, batch_size=a.batch_size, lr=a.lr, until_fit=a.until_fit, mnist=a.mnist,
        download=a.download, seed=a.seed, device=a.device, fast=a.fast, compute_dtype=a.compute_dtype, quiet=a.quiet,
        force=a.force,
    ))
    return 0


def _cmd_chain(a) -> int:
    from p2v.egomotion.chain import run_chain

    run_chain(a, main)
    return 0


def _cmd_table(a) -> int:
    from p2v.egomotion.run import run_table

    run_table(a.finetune, a.out, force=a.force)
    return 0


def _cmd_filters(a) -> int:
    from p2v.egomotion.run import run_filters

    run_filters(a.weights, a.out, force=a.force, change=a.change)
    return 0


def _cmd_keypoints(a) -> int:
    from p2v.egomotion.keypoints import keypoints_command

    keypoints_command(a)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``p2v egomotion``; returns the exit status."""
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2), already printed
        return int(exc.code or 0)
    import torch

    threads_before = torch.get_num_threads()
    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    finally:  # called in-process (tests, notebooks): leave the caller's thread count as it was
        torch.set_num_threads(threads_before)


if __name__ == "__main__":
    sys.exit(main())
