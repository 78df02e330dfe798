"""Selection bias of the stationarity filter: what the selected voxels score on the test set that selected them
against a fresh test session.

``p2v fit --p-snr-from all|test|pooled`` selects voxels partly on the test presentations and then scores the
selected voxels' test r on those same presentations. Noise that happens to align with a voxel's signal raises both
its F and its test r, so marginal voxels look better than they are. ``train`` (the seed's) selects on the training
presentations only, whose noise is independent of the test set's.

The study is the generator's (:func:`synthetic_fmri.generator.simulate_replicated`) at the seed's design (1260
training images x 2, 126 test images x 12): one ROI per single-trial SNR level (every voxel of it at that SNR),
voxels driven by a dense random feature space, only ``--feature-share`` of each voxel's image-locked variance
explained by it (Gamma(1) spread, as the fMRI-like presets), 10% pure-noise voxels; plus an independent second test
session (same images, same noise-free responses, new noise). One ridge (alpha by 5-fold CV, training data only)
predicts every voxel, so a prediction owes nothing to the test set. For each ``--p-snr-from`` choice and SNR level,
among the selected signal voxels (p_SNR < 0.001):

* ``r sel`` / ``r rep``: mean test r on the selecting test set / on the replicate, and the same for r²,
* ``bias``: mean of (sel - rep) per voxel in r², with its standard error over the selected voxels (the replicate's
  sampling error of a paired difference); ``z`` = bias / SE, ``BIASED`` where z > :data:`Z_BIASED`,
* ``% sig sel / rep``: share of the selected voxels significant (test r, p < 0.001) on each.

Then the calibration on the noise voxels (pass rate at p_SNR < 0.001 per choice, binomial 99% interval), as
``bench/calibration.py`` checks it at full size.

Run: ``python bench/selection_bias.py`` (about 3 CPU minutes on the AMD EPYC at the defaults).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from encoding import RidgeCV, stats  # noqa: E402
from encoding.reliability.p_snr_sources import P_SNR_SOURCES, p_snr_from  # noqa: E402
from synthetic_fmri.generator import Design, simulate_replicated  # noqa: E402
from synthetic_fmri.layout import ROIS  # noqa: E402

#: A bias more than this many standard errors above zero is beyond the replicate's sampling error
#: (one-sided; with 4 choices x 7 levels the chance of one false flag is about 4%).
Z_BIASED = 3.0
SNR_LEVELS = (0.1, 0.15, 0.2, 0.3, 0.5, 0.8, 1.2)


def simulate(args, seed: int):
    rng = np.random.default_rng(seed)
    n = args.train + args.test
    features = rng.standard_normal((n, args.features))
    rois = ROIS[:len(args.snr)]
    design = Design(n_train=args.train, n_test=args.test, repeats_train=2, repeats_test=args.repeats,
                    voxels_per_roi=args.voxels, share_noise=0.1, share_nonstationary=0.0, rois=rois,
                    snr_by_roi={roi: (s, s) for roi, s in zip(rois, args.snr)}, gabor_share={}, category_share={},
                    feature_share={roi: args.feature_share for roi in rois}, feature_share_shape=1.0)
    blank = np.zeros((n, 1, 1, 3), dtype=np.uint8)
    return simulate_replicated({"features": features}, blank[:args.train], blank[args.train:], design,
                               seed=seed), features


def score_block(args, seed: int) -> dict:
    """One simulated study and its replicate: each voxel's truth, test r on both sessions, and each choice's
    selection."""
    rep, features = simulate(args, seed)
    study = rep.study
    train, test, replicate = study.responses_train, study.responses_test, rep.responses_test_replicate
    prediction = RidgeCV().fit(features[:args.train], train.mean(axis=0)).predict(features[args.train:])
    r_sel = stats.pearson_r(prediction, test.mean(axis=0))
    r_rep = stats.pearson_r(prediction, replicate.mean(axis=0))
    return {"kind": np.asarray(study.truth["kind"]), "snr": np.asarray(study.truth["snr"], dtype=float),
            "r_sel": r_sel, "r_rep": r_rep,
            "sig_sel": stats.correlation_p_value(r_sel, args.test) < 1e-3,
            "sig_rep": stats.correlation_p_value(r_rep, args.test) < 1e-3,
            "chosen": {s: p_snr_from(train, test, s) < args.p_snr for s in P_SNR_SOURCES}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--voxels", type=int, default=2000, help="voxels per SNR level and study")
    parser.add_argument("--snr", type=float, nargs="+", default=list(SNR_LEVELS))
    parser.add_argument("--train", type=int, default=1260)
    parser.add_argument("--test", type=int, default=126)
    parser.add_argument("--repeats", type=int, default=12, help="test presentations")
    parser.add_argument("--features", type=int, default=100)
    parser.add_argument("--feature-share", type=float, default=0.35,
                        help="mean share of image-locked variance the features explain")
    parser.add_argument("--p-snr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--blocks", type=int, default=4, help="studies pooled, at seeds seed, seed + 1, ...")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    blocks = [score_block(args, args.seed + b) for b in range(args.blocks)]
    kind, snr, r_sel, r_rep, sig_sel, sig_rep = (np.concatenate([blk[k] for blk in blocks]) for k in
                                                  ("kind", "snr", "r_sel", "r_rep", "sig_sel", "sig_rep"))
    chosen_by = {s: np.concatenate([blk["chosen"][s] for blk in blocks]) for s in P_SNR_SOURCES}
    print(f"selection bias: {args.train} x 2 + {args.test} x {args.repeats} images, {args.blocks} x {args.voxels} "
          f"voxels per SNR (seeds {args.seed}-{args.seed + args.blocks - 1}), feature share {args.feature_share:g}, "
          f"p_SNR < {args.p_snr:g}\n")
    print("| p_snr_from | SNR | selected | r sel | r rep | r² sel | r² rep | bias r² ± SE | relative | z | "
          "% sig sel / rep | |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    worst = {}
    noise_lines = []
    for source in P_SNR_SOURCES:
        chosen = chosen_by[source]
        for level in args.snr:
            sel = chosen & (kind == "signal") & np.isclose(snr, level)
            n = int(sel.sum())
            if n < 2:
                print(f"| {source} | {level:g} | {n} | | | | | | | | | |")
                continue
            diff = r_sel[sel] ** 2 - r_rep[sel] ** 2
            bias, se = diff.mean(), diff.std(ddof=1) / np.sqrt(n)
            z = bias / se if se > 0 else 0.0
            rel = bias / np.mean(r_rep[sel] ** 2)
            flag = "BIASED" if z > Z_BIASED else ""
            worst[source] = max(worst.get(source, (-np.inf,)), (z, level, bias, se, rel))
            print(f"| {source} | {level:g} | {n} | {r_sel[sel].mean():.4f} | {r_rep[sel].mean():.4f} | "
                  f"{np.mean(r_sel[sel] ** 2):.4f} | {np.mean(r_rep[sel] ** 2):.4f} | {bias:+.4f} ± {se:.4f} | "
                  f"{100 * rel:+.1f}% | {z:.1f} | {100 * sig_sel[sel].mean():.1f} / {100 * sig_rep[sel].mean():.1f} "
                  f"| {flag} |")
        noise = kind == "noise"
        count, total = int((chosen & noise).sum()), int(noise.sum())
        lo, hi = scipy.stats.binom.interval(0.99, total, args.p_snr)
        noise_lines.append(f"noise voxels passing p_SNR from {source}: {count} of {total} (99% interval of an exact "
                           f"null {int(lo)}-{int(hi)}) {'PASS' if lo <= count <= hi else 'FAIL'}")
    print()
    print("\n".join(noise_lines))
    print("\nlargest bias per choice (z, SNR, bias in r², SE, relative):")
    for source, (z, level, bias, se, rel) in worst.items():
        verdict = "beyond" if z > Z_BIASED else "within"
        print(f"  {source:<7} z={z:5.1f} at SNR {level:g}: {bias:+.4f} ± {se:.4f} in r² ({100 * rel:+.1f}%), "
              f"{verdict} the replicate's sampling error")
    print(f"\n{time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
