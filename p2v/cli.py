"""The ``p2v`` command: a thin layer of argument parsing over the library.

Each subcommand parses its arguments and calls one library function (imported
lazily, so ``p2v --help`` is instant). Input that is wrong raises
:class:`encoding.errors.InputError`, printed here as one line with exit status 2.
"""
from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path


def _csv(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def _floats(text: str) -> list[float]:
    return [float(t) for t in _csv(text)]


def _add_dask(p: argparse.ArgumentParser) -> None:
    engine = p.add_mutually_exclusive_group()
    engine.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="run on the Dask cluster of this scheduler, e.g. tcp://host:8786")
    engine.add_argument("--workers", metavar="N", type=int, default=None,
                        help="run on a local Dask cluster of N worker processes")


def _add_space(p: argparse.ArgumentParser) -> None:
    p.add_argument("--space", default="sheet", choices=["sheet", "fsaverage5"],
                   help="where the voxels sit: sheet (a flat synthetic sheet, default) or fsaverage5 (vertices of "
                        "both hemispheres of the real cortex, the ROIs where they are in human cortex; needs nilearn)")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true", help="overwrite an existing output directory")


def cmd_simulate(a):
    from p2v.simulate import simulate_preset

    simulate_preset(preset=a.preset, seed=a.seed, out=a.out, weights=a.weights, device=a.device, force=a.force,
                    space=a.space)


def cmd_import(a):
    if a.surface is not None:
        from encoding.surface_import import import_surface_study

        run = partial(import_surface_study, a.surface, mesh_files=a.mesh_files)
    elif a.mesh_files:
        from encoding.errors import InputError

        raise InputError("--mesh-files goes with --surface native")
    else:
        from encoding.importing import import_study as run
    run(
        betas_train=a.betas_train,
        betas_test=a.betas_test,
        order_train=a.order_train,
        order_test=a.order_test,
        stimuli_train=a.stimuli_train,
        stimuli_test=a.stimuli_test,
        roi_masks=a.roi,
        out=a.out,
        overlap=a.overlap,
        categories=a.categories,
        name=a.name,
        subject=a.subject,
        force=a.force,
    )


def cmd_extract(a):
    from features.extract import extract_study

    extract_study(
        study=a.study,
        model=a.model,
        out=a.out,
        weights=a.weights,
        layers=a.layers,
        batch_size=a.batch_size,
        device=a.device,
        fast=a.fast,
        dtype=a.dtype,
        seed=a.seed,
        force=a.force,
        compute_dtype=a.compute_dtype,
        aspect=a.resize,
    )


def cmd_fit(a):
    from p2v.pipeline import fit_study

    fit_study(
        study=a.study,
        feature_stores=a.features,
        out=a.out,
        spaces=a.spaces,
        alphas=a.alphas,
        cv=a.cv,
        alpha_per_voxel=a.alpha_per_voxel,
        p_snr_threshold=a.p_snr,
        p_threshold=a.p,
        p_snr_from=a.p_snr_from,
        device=a.device,
        seed=a.seed,
        force=a.force,
        workers=a.workers,
        scheduler=a.scheduler,
        voxel_batch=a.voxel_batch,
        joint=a.joint,
        partition=a.partition,
        joint_iter=a.joint_iter,
        scoring=a.scoring,
        joint_scoring=a.joint_scoring,
    )


def cmd_sweep(a):
    from p2v.sweep import run_sweep

    result = run_sweep(plan=a.plan, scheduler=a.scheduler, workers=a.workers, force=a.force)
    return 1 if result.failed else 0


def cmd_report(a):
    from encoding.report import write_report

    write_report(fits=a.fit, out=a.out, labels=a.labels, n_bootstrap=a.n_bootstrap, seed=a.seed, force=a.force)


def cmd_figures(a):
    from p2v.figures import write_figures

    write_figures(fit=a.fit, out=a.out, study=a.study, force=a.force)


def cmd_page(a):
    import shlex

    from encoding.page import write_page

    write_page(fits=a.fit, out=a.out, labels=a.labels, report=a.report, figures=a.figures or (),
               tuning=a.tuning or (), study=a.study, n_best=a.n_best, force=a.force,
               command=shlex.join(["p2v", *sys.argv[1:]]) if sys.argv[1:2] == ["page"] else "")


def cmd_tuning(a):
    from p2v.tuning import run_tuning

    run_tuning(
        fit=a.fit,
        out=a.out,
        collection=a.collection,
        n_images=a.n_images,
        voxels=a.voxels,
        k=a.k,
        batch_size=a.batch_size,
        device=a.device,
        seed=a.seed,
        force=a.force,
    )


def cmd_demo(a):
    from p2v.demo import run_demo

    run_demo(out=a.out, preset=a.preset, seed=a.seed, weights=a.weights, device=a.device, force=a.force,
             space=a.space)


def cmd_info(a):
    import json

    from encoding.info import collect, format_info

    info = collect(a.device)
    print(json.dumps(info, indent=1) if a.json else format_info(info))


def cmd_egomotion(a):
    from p2v.egomotion.cli import main as egomotion_main

    rest = a.rest[1:] if a.rest[:1] == ["--"] else a.rest
    return egomotion_main(rest)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="p2v",
        description="pixels2voxels: which feature space, and which network layer, best explains each voxel.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("simulate", help="write a synthetic study with known ground truth")
    p.add_argument("--preset", default="small", choices=["paper", "small", "tiny"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights", default="random", help="AlexNet weights driving the voxels: random, imagenet or a state_dict file")
    p.add_argument("--device", default="cpu")
    _add_space(p)
    p.add_argument("--out", required=True, type=Path)
    _add_common(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("import", help="NIfTI betas + stimulus order + ROI masks -> study directory")
    p.add_argument("--betas-train", required=True, nargs="+", type=Path, help="one 4-D NIfTI, or one 3-D NIfTI per presentation")
    p.add_argument("--betas-test", required=True, nargs="+", type=Path)
    p.add_argument("--order-train", required=True, type=Path, help="TSV: one row per presentation, column 'image' (and optional 'repeat')")
    p.add_argument("--order-test", required=True, type=Path)
    p.add_argument("--stimuli-train", required=True, type=Path, help=".npy uint8 (N,H,W,3) or a folder of images")
    p.add_argument("--stimuli-test", required=True, type=Path)
    p.add_argument("--roi", required=True, nargs="+", metavar="NAME=MASK.nii.gz",
                   help="with --surface: NAME=FILE[,FILE...] of FreeSurfer .label, .annot:LABEL, GIFTI "
                        ".label.gii:LABEL or per-vertex masks, hemisphere from the name (lh./rh., .L./.R.)")
    p.add_argument("--surface", default=None, choices=["fsaverage5", "fsaverage6", "fsaverage", "native"],
                   help="betas on this mesh, per hemisphere (GIFTI, MGH/MGZ or .npy vertices x presentations, "
                        "hemisphere from the file name): a surface study (docs/surface.md); native: the mesh of "
                        "--mesh-files")
    p.add_argument("--mesh-files", nargs="+", type=Path, default=None, metavar="FILE",
                   help="with --surface native: per hemisphere a midthickness or pial and an inflated surface, "
                        "optionally white, flat (GIFTI at z = 0 or a FreeSurfer flat patch) and sulc; FreeSurfer "
                        "geometry or GIFTI .surf.gii, hemisphere and kind from the name (lh.pial, rh.inflated, "
                        "*.L.flat.surf.gii); copied into the study")
    p.add_argument("--overlap", default="error", choices=["error", "first", "drop"],
                   help="a voxel in several ROI masks: refuse (default), give it to the ROI listed first, or drop it")
    p.add_argument("--categories", type=Path, default=None, metavar="TSV",
                   help="category labels of the images: columns split (train/test), index, one 0/1 column per "
                        "category (the study's categories.tsv format), for the category baseline")
    p.add_argument("--name", default=None)
    p.add_argument("--subject", default="")
    p.add_argument("--out", required=True, type=Path)
    _add_common(p)
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("extract", help="images of a study -> feature store (one .npy per layer)")
    p.add_argument("--study", required=True, type=Path)
    p.add_argument("--model", required=True, help="alexnet, caffenet, gabor, categories, or a torchvision model name")
    p.add_argument("--weights", default="random", help="random (seeded), imagenet, or a state_dict file")
    p.add_argument("--layers", type=_csv, default=None, help="layer names, or node names for other torchvision models")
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
    _add_common(p)
    p.set_defaults(func=cmd_extract)

    from encoding.p_snr_sources import DEFAULT_P_SNR_FROM, P_SNR_SOURCES

    p = sub.add_parser("fit", help="per-voxel ridge over candidate feature spaces -> fit directory")
    p.add_argument("--study", required=True, type=Path)
    p.add_argument("--features", required=True, action="append", type=Path, help="feature store (repeatable)")
    p.add_argument("--spaces", type=_csv, default=None, help="restrict candidate spaces, e.g. conv1,conv3")
    p.add_argument("--alphas", type=_floats, default=None, help="comma-separated ridge penalties (default: 20 log-spaced)")
    p.add_argument("--cv", type=int, default=5)
    p.add_argument("--alpha-per-voxel", action="store_true")
    p.add_argument("--p-snr", type=float, default=1e-3, help="stationarity filter: keep voxels with p_SNR below this")
    p.add_argument("--p-snr-from", default=DEFAULT_P_SNR_FROM, choices=list(P_SNR_SOURCES),
                   help="presentations SNR and p_SNR are computed from: train (the seed's; default), all (every "
                        "presentation: Fisher's combination of the train and the test ANOVA), test, or pooled (one "
                        "ANOVA over all images, split means removed); all, test and pooled select on the test data "
                        "they are scored on, and say so (bench/selection_bias.py measures the bias)")
    p.add_argument("--p", type=float, default=1e-3, help="significance threshold for test accuracy")
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    _add_dask(p)
    p.add_argument("--voxel-batch", metavar="N", type=int, default=None,
                   help="voxels per Dask task, and per matrix product in one process (default: the voxels spread "
                        "over the workers on Dask, all at once here); fits with the same N agree to the last bit")
    p.add_argument("--joint", action="store_true",
                   help="also fit one banded ridge over all candidate spaces (after the per-space fits, in this "
                        "process also with Dask) and partition its test variance: voxels.tsv gains joint_test_r, "
                        "joint_r2, unique_r2__<space>, shared_r2")
    p.add_argument("--partition", default="product", choices=["product", "set"],
                   help="with --joint: product (default; one fit, each space's share of the joint R^2, parts sum "
                        "to it) or set (S+1 fits: R^2(all) - R^2(all but one), shared = the rest)")
    p.add_argument("--joint-iter", metavar="N", type=int, default=20,
                   help="with --joint: candidate space weightings of the random search (default 20)")
    p.add_argument("--scoring", default="r", choices=["r", "r2"],
                   help="CV score choosing each space's alpha: r (default, the seed's Pearson r) or r2 (R^2, which "
                        "also sees the predictions' scale); recorded in fit.json")
    p.add_argument("--joint-scoring", default="r2", choices=["r2", "r"],
                   help="with --joint: CV score choosing the joint model's penalties and space weights (default r2; "
                        "r cannot see scale and over-spreads predictions at low SNR); recorded in fit.json's joint")
    _add_common(p)
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("sweep", help="subjects x models x layers: extractions, fits and ROI reports from a plan (resumable)")
    p.add_argument("--plan", required=True, type=Path, help="plan file (TOML; see docs/scale_out.md)")
    _add_dask(p)
    p.add_argument("--force", action="store_true", help="redo every unit, even those already done")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("report", help="ROI table (%% significant, %% explained variance, bootstrap)")
    p.add_argument("--fit", required=True, action="append", type=Path)
    p.add_argument("--labels", type=_csv, default=None, help="one label per --fit (default: directory names)")
    p.add_argument("--n-bootstrap", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    _add_common(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("figures", help="flatmaps of accuracy and best layer (PNG, SVG, NIfTI); brain views for MNI152 studies (nilearn)")
    p.add_argument("--fit", required=True, type=Path)
    p.add_argument("--study", type=Path, default=None, help="default: the study recorded in fit.json")
    p.add_argument("--out", required=True, type=Path)
    _add_common(p)
    p.set_defaults(func=cmd_figures)

    p = sub.add_parser("page", help="one self-contained index.html for fits (and their report, figures, tuning): "
                                    "offline, every image embedded")
    p.add_argument("--fit", required=True, action="append", type=Path, help="fit directory (repeatable: side by side)")
    p.add_argument("--labels", type=_csv, default=None, help="one label per --fit (default: directory names)")
    p.add_argument("--report", type=Path, default=None,
                   help="p2v report directory of these fits (default: the ROI table is computed for the page)")
    p.add_argument("--figures", type=Path, action="append", default=None,
                   help="p2v figures directory: its brain views and partition maps (repeatable)")
    p.add_argument("--tuning", type=Path, action="append", default=None, help="p2v tuning directory (repeatable)")
    p.add_argument("--study", type=Path, default=None, help="default: the study recorded in fit.json")
    p.add_argument("--n-best", type=int, default=10, help="best voxels listed per ROI and fit")
    p.add_argument("--out", required=True, type=Path, help="directory to write index.html into")
    _add_common(p)
    p.set_defaults(func=cmd_page)

    p = sub.add_parser("tuning", help="rank a large image collection by each voxel's predicted response")
    p.add_argument("--fit", required=True, type=Path)
    p.add_argument("--collection", default="embedded", help="'embedded', a folder of images, or an .npy array")
    p.add_argument("--n-images", type=int, default=20000, help="for the embedded collection")
    p.add_argument("--voxels", type=lambda s: [int(v) for v in _csv(s)], default=None, help="default: the best voxel of each ROI")
    p.add_argument("--k", type=int, default=6)
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--device", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    _add_common(p)
    p.set_defaults(func=cmd_tuning)

    p = sub.add_parser("info", help="versions, CPU and devices, and the fast path each stage takes here (for bug reports)")
    p.add_argument("--device", default="cpu", help="the device whose fast paths to report (default: cpu)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("demo", help="the whole analysis on a synthetic study, end to end")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--preset", default="small", choices=["paper", "small", "tiny"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights", default="random")
    p.add_argument("--device", default="cpu")
    _add_space(p)
    _add_common(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "egomotion", help="learning to see by moving: pretrain | finetune | table | filters | keypoints", add_help=False
    )
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=cmd_egomotion)
    return parser


def main(argv: list[str] | None = None) -> int:
    from encoding.errors import InputError

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["egomotion"]:  # its own parser, --help included
        argv = ["egomotion", "--", *argv[1:]]
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if getattr(args, "device", None) is not None:  # a missing GPU is one line, before any work
            from encoding.hardware import resolve_device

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
