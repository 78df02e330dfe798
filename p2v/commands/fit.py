"""``p2v fit``: per-voxel ridge over candidate feature spaces -> a fit directory
(:func:`p2v.fit.pipeline.fit_study`)."""
from __future__ import annotations

from pathlib import Path

from p2v.commands.options import add_dask, add_force, csv_list


def _floats(text: str) -> list[float]:
    return [float(t) for t in csv_list(text)]


def add_parser(subparsers) -> None:
    """Add ``fit`` and its options to the ``p2v`` subparsers."""
    from encoding.reliability.p_snr_sources import DEFAULT_P_SNR_FROM, P_SNR_SOURCES

    p = subparsers.add_parser("fit", help="per-voxel ridge over candidate feature spaces -> fit directory")
    p.add_argument("--study", required=True, type=Path)
    p.add_argument("--features", required=True, action="append", type=Path, help="feature store (repeatable)")
    p.add_argument("--spaces", type=csv_list, default=None, help="restrict candidate spaces, e.g. conv1,conv3")
    p.add_argument("--alphas", type=_floats, default=None,
                   help="comma-separated ridge penalties (default: 20 log-spaced)")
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
    p.add_argument("--out", type=Path, help="the fit directory to write (required unless --estimate)")
    p.add_argument("--estimate", action="store_true",
                   help="write nothing: run the stationarity filter, measure this machine (~10-40 s) and print the "
                        "fit's predicted time and peak memory per space (p2v.fit.estimate)")
    add_dask(p)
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
    p.add_argument("--no-calibrate", dest="calibrate", action="store_false",
                   help="with --joint: leave the joint model's predictions uncalibrated (BandedRidgeCV("
                        "calibrate=False), himalaya's model) instead of multiplying each voxel's by its held-out CV "
                        "slope; recorded in fit.json's joint.calibration")
    add_force(p)
    p.set_defaults(func=run)


def run(args) -> int:
    """Fit the study's voxels on the feature stores into ``args.out`` (or, with ``--estimate``, predict the fit)."""
    from encoding.base.errors import InputError
    from p2v.fit.pipeline import fit_study

    if args.estimate:
        from p2v.fit.estimate import estimate_fit, format_estimate

        est = estimate_fit(args.study, args.features, spaces=args.spaces, cv=args.cv, alphas=args.alphas,
                           p_snr_threshold=args.p_snr, p_snr_from=args.p_snr_from, device=args.device,
                           joint=args.joint, dask=bool(args.workers or args.scheduler))
        print("\n".join(format_estimate(est)))
        return 0
    if args.out is None:
        raise InputError("p2v fit needs --out (the fit directory to write), unless --estimate")

    fit_study(
        study=args.study,
        feature_stores=args.features,
        out=args.out,
        spaces=args.spaces,
        alphas=args.alphas,
        cv=args.cv,
        alpha_per_voxel=args.alpha_per_voxel,
        p_snr_threshold=args.p_snr,
        p_threshold=args.p,
        p_snr_from=args.p_snr_from,
        device=args.device,
        seed=args.seed,
        force=args.force,
        workers=args.workers,
        scheduler=args.scheduler,
        voxel_batch=args.voxel_batch,
        joint=args.joint,
        partition=args.partition,
        joint_iter=args.joint_iter,
        scoring=args.scoring,
        joint_scoring=args.joint_scoring,
        calibrate=args.calibrate,
    )
    return 0
