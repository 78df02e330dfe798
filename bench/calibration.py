"""Calibration of p_SNR, test-correlation p-values and bootstrap intervals on known nulls.

Prints one line per figure: the share called significant at p < alpha on
voxels where the null holds, its ratio to alpha, the binomial 99% interval of
the count and PASS/FAIL (inside the interval); then the coverage of the
bootstrap 95% percentile interval of an ROI mean against its true value.

Null studies (all synthetic, seeded):

* ``noise``: every presentation is independent unit-variance noise.
* ``non-stationary``: each presentation is a *different* linear function of
  random image features plus noise, ``x_r = Z w_r + e_r``. The weights of the
  R presentations are orthonormal, so the image-locked part never repeats and
  the R responses to an image are independent: an exact null for p_SNR.

The prediction scored by the correlation tests is ridge-free: a random linear
readout of random image features unrelated to the voxel (no fit, so nothing
can leak into it), correlated with the repeat mean of the test responses.

Two INFO lines (no target) show what is *not* an exact null. With
independent random weights over few features, two presentations share tuning
by chance (overlap ~ 1/sqrt(features)); with one tuning reshuffled over images
per presentation (the synthetic generator's non-stationary voxels), the
reshuffles overlap by chance (~ 1/sqrt(images)). Both are repeatable signal
in the sample, and p_SNR finds it in more voxels than alpha as snr grows.

The stationarity filter's choices (``p2v fit --p-snr-from all|train|test``)
are checked at the seed's design (1260 training images x 2, 126 test images x
12) on pure noise whose test session sits on its own baseline (a per-voxel
offset, sd ``--session-offset``): the pass rate at p_SNR < 0.001 of each
choice, then the test-r false-positive rate of a ridge fit among the voxels
each choice *selects* (at a looser p_SNR < ``--select-alpha``, so enough noise
voxels are selected to measure a rate): selecting on repeatability must not
make chance correlations look significant. Two INFO lines give the pass rate
of the generator's non-stationary voxels and of the uncentred pooled ANOVA
(fooled by the session offset).

Run: ``python bench/calibration.py`` (about two minutes at the default size).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import scipy.stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from encoding import RidgeCV, stats
from encoding.reliability import measures as reliability, p_snr_sources  # noqa: E402


def share_line(name: str, p: np.ndarray, alpha: float) -> bool:
    n = int(np.isfinite(p).sum())
    count = int(np.sum(p < alpha))
    lo, hi = scipy.stats.binom.interval(0.99, n, alpha)
    ok = lo <= count <= hi
    print(f"{name + f' p<{alpha:g}':<64s} share={count / n:.5f} ({count}/{n})  ratio={count / n / alpha:5.2f}  "
          f"target={alpha:g} 99% interval [{lo / n:.5f}, {hi / n:.5f}]  {'PASS' if ok else 'FAIL'}")
    return ok


def noise_study(rng, n_repeats, n_images, n_voxels):
    return rng.standard_normal((n_repeats, n_images, n_voxels), dtype=np.float32)


def non_stationary_study(rng, n_repeats, n_images, n_voxels, n_features, snr, orthonormal):
    """x_r = snr * Z w_r + e_r with per-presentation weights w_r, (R, N, V) float32."""
    features = rng.standard_normal((n_images, n_features), dtype=np.float32)
    weights = rng.standard_normal((n_voxels, n_features, n_repeats), dtype=np.float32)
    if orthonormal:
        weights, _ = np.linalg.qr(weights)  # per voxel: R orthonormal weight vectors
    else:
        weights /= np.sqrt(n_features)
    signal = np.einsum("nf,vfr->rnv", features, weights, optimize=True)
    return (snr * signal + rng.standard_normal(signal.shape, dtype=np.float32)).astype(np.float32)


def random_prediction(rng, n_images, n_voxels, n_features):
    """Ridge-free prediction: random readout of random features unrelated to the voxel."""
    features = rng.standard_normal((n_images, n_features), dtype=np.float32)
    return features @ rng.standard_normal((n_features, n_voxels), dtype=np.float32)


def study_lines(label, responses, prediction, args, alpha) -> list[bool]:
    n_perm_vox = min(args.perm_voxels, responses.shape[2])
    target = responses.mean(axis=0)
    r = stats.pearson_r(prediction, target)
    p_snr_perm = reliability.p_snr(responses[:, :, :n_perm_vox], method="permutation",
                                   n_permutations=args.n_permutations, seed=args.seed)
    r_perm = stats.permutation_p_value(prediction[:, :n_perm_vox], target[:, :n_perm_vox],
                                       n_permutations=args.n_permutations, seed=args.seed)
    perm = f"permutation ({args.n_permutations})"
    return [
        share_line(f"{label}: p_SNR anova", reliability.p_snr(responses), alpha),
        share_line(f"{label}: p_SNR {perm}", p_snr_perm, alpha),
        # On fewer voxels alpha = 0.001 has little power; 0.05 shows miscalibration.
        share_line(f"{label}: p_SNR {perm}", p_snr_perm, 0.05),
        share_line(f"{label}: test r analytic", stats.correlation_p_value(r, responses.shape[1]), alpha),
        share_line(f"{label}: test r {perm}", r_perm, alpha),
        share_line(f"{label}: test r {perm}", r_perm, 0.05),
    ]


def filter_lines(rng, args, alpha) -> list[bool]:
    """p_SNR from all / train / test presentations on pure noise at the seed's design, and test r after selection."""
    sources = p_snr_sources.P_SNR_SOURCES
    block = 2000
    p = {s: [] for s in sources}
    p_uncentred, p_test_r, p_reshuffled = [], [], {s: [] for s in sources}
    features = rng.standard_normal((args.filter_train + args.filter_test, 64)).astype(np.float32)
    for start in range(0, args.filter_voxels, block):
        v = min(block, args.filter_voxels - start)
        train = rng.standard_normal((2, args.filter_train, v), dtype=np.float32)
        offset = args.session_offset * rng.standard_normal(v).astype(np.float32)
        test = rng.standard_normal((args.filter_repeats, args.filter_test, v), dtype=np.float32) + offset
        for s in sources:
            p[s].append(p_snr_sources.p_snr_from(train, test, s))
        p_uncentred.append(p_snr_sources.p_snr_pooled([train, test], centre_splits=False))
        # The pipeline's prediction: ridge (alpha by CV) from unrelated image features to the training mean.
        ridge = RidgeCV().fit(features[:args.filter_train], train.mean(axis=0))
        r = stats.pearson_r(ridge.predict(features[args.filter_train:]), test.mean(axis=0))
        p_test_r.append(stats.correlation_p_value(r, args.filter_test))
        if start == 0:
            # the generator's non-stationary voxels: one tuning (snr 1) reshuffled over images at every presentation
            for split in (train, test):
                tuning = rng.standard_normal(split.shape[1:], dtype=np.float32)
                for k in range(split.shape[0]):
                    split[k] += tuning[rng.permutation(split.shape[1])]
            for s in sources:
                p_reshuffled[s].append(p_snr_sources.p_snr_from(train, test, s))
    p = {s: np.concatenate(v) for s, v in p.items()}
    p_test_r = np.concatenate(p_test_r)
    design = f"{args.filter_train}x2 + {args.filter_test}x{args.filter_repeats}"
    lines = [share_line(f"noise ({design}, session offset): p_SNR from {s}", p[s], alpha) for s in sources]
    lines.append(share_line("noise: test r analytic, all voxels", p_test_r, 0.05))
    for s in sources:
        chosen = p[s] < args.select_alpha
        lines.append(share_line(f"noise: test r, {int(chosen.sum())} selected by {s} p_SNR<{args.select_alpha:g}",
                                p_test_r[chosen], 0.05))
    share = np.mean(np.concatenate(p_uncentred) < alpha)
    print(f"{'INFO uncentred pooled ANOVA (split means kept) on the same noise':<64s} share={share:.5f}  "
          f"ratio={share / alpha:7.2f}  (the session offset is read as image-locked signal)")
    for s in sources:
        share = np.mean(np.concatenate(p_reshuffled[s]) < alpha)
        print(f"{'INFO generator non-stationary voxels (snr 1): p_SNR from ' + s:<64s} share={share:.5f}  "
              f"ratio={share / alpha:5.2f}  ({len(p_reshuffled[s][0])} voxels)")
    return lines


def coverage_line(rng, args) -> bool:
    """Percentile-interval coverage of the mean of an ROI's voxel values (gamma population)."""
    shape, scale = 2.0, 0.05  # skewed and positive, like per-voxel explained variance
    true_mean = shape * scale
    covered = 0
    for draw in range(args.coverage_draws):
        values = rng.gamma(shape, scale, size=args.roi_voxels)
        res = stats.bootstrap_mean(values, n_bootstrap=args.n_bootstrap, seed=draw)
        covered += res.low <= true_mean <= res.high
    n = args.coverage_draws
    lo, hi = scipy.stats.binom.interval(0.99, n, 0.95)
    ok = lo <= covered <= hi
    print(f"{'bootstrap 95% interval coverage (' + str(args.roi_voxels) + ' voxels)':<64s} "
          f"coverage={covered / n:.3f} ({covered}/{n})  ratio={covered / n / 0.95:5.3f}  "
          f"target=0.95 99% interval [{lo / n:.3f}, {hi / n:.3f}]  {'PASS' if ok else 'FAIL'}")
    return ok


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--voxels", type=int, default=20000, help="voxels per null study")
    parser.add_argument("--perm-voxels", type=int, default=2000, help="voxels for the permutation tests")
    parser.add_argument("--n-permutations", type=int, default=1000)
    parser.add_argument("--images", type=int, default=126, help="test images (the seed's 126)")
    parser.add_argument("--repeats", type=int, default=12, help="presentations per image (the seed's 12)")
    parser.add_argument("--features", type=int, default=64,
                        help="random image features of non-stationary voxels (at least --repeats)")
    parser.add_argument("--snr", type=float, default=1.0, help="sd of the non-repeating image-locked part")
    parser.add_argument("--alpha", type=float, default=1e-3)
    parser.add_argument("--coverage-draws", type=int, default=200)
    parser.add_argument("--roi-voxels", type=int, default=100)
    parser.add_argument("--n-bootstrap", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--filter-voxels", type=int, default=20000, help="noise voxels for the p_SNR source checks")
    parser.add_argument("--filter-train", type=int, default=1260, help="training images (x 2) of those checks")
    parser.add_argument("--filter-test", type=int, default=126, help="test images of those checks")
    parser.add_argument("--filter-repeats", type=int, default=12, help="test presentations of those checks")
    parser.add_argument("--session-offset", type=float, default=1.0, help="sd of the test session's baseline shift")
    parser.add_argument("--select-alpha", type=float, default=0.05,
                        help="p_SNR cutoff that selects noise voxels for the test-r check")
    args = parser.parse_args(argv)
    if args.features < args.repeats:
        parser.error("--features must be at least --repeats (one orthonormal weight vector per repeat)")
    start = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    print(f"calibration: {args.voxels} voxels per null study, {args.images} images x {args.repeats} "
          f"repeats, alpha={args.alpha:g}, permutation tests on {args.perm_voxels} voxels")

    results = []
    shape = (args.repeats, args.images, args.voxels)
    prediction = random_prediction(rng, args.images, args.voxels, args.features)
    results += study_lines("noise", noise_study(rng, *shape), prediction, args, args.alpha)
    prediction = random_prediction(rng, args.images, args.voxels, args.features)
    ns = non_stationary_study(rng, *shape, args.features, args.snr, orthonormal=True)
    results += study_lines(f"non-stationary ({args.features} features)", ns, prediction, args, args.alpha)

    shared = non_stationary_study(rng, *shape, args.features, args.snr, orthonormal=False)
    p = reliability.p_snr(shared)
    lo, hi = scipy.stats.binom.interval(0.99, p.size, args.alpha)
    print(f"{'INFO independent weights: p_SNR anova':<64s} share={np.mean(p < args.alpha):.5f}  "
          f"ratio={np.mean(p < args.alpha) / args.alpha:5.2f}  (chance tuning overlap across repeats is "
          f"repeatable signal; above {hi / p.size:.5f} is expected)")

    # The synthetic generator's scheme: one unit-variance tuning reshuffled over
    # images at every presentation. Reusing the same values makes two
    # presentations overlap by chance (~1/sqrt(images)), which grows with snr.
    tuning = rng.standard_normal((args.images, args.voxels), dtype=np.float32)
    reshuffled = noise_study(rng, *shape)
    for r in range(args.repeats):
        reshuffled[r] += 3.0 * tuning[rng.permutation(args.images)]
    p = reliability.p_snr(reshuffled)
    print(f"{'INFO reshuffled tuning (generator scheme, snr 3): p_SNR anova':<64s} "
          f"share={np.mean(p < args.alpha):.5f}  ratio={np.mean(p < args.alpha) / args.alpha:5.2f}  "
          f"(99% interval of an exact null [{lo / p.size:.5f}, {hi / p.size:.5f}])")

    results += filter_lines(rng, args, args.alpha)
    results.append(coverage_line(rng, args))
    print(f"calibration: {sum(results)}/{len(results)} PASS in {time.perf_counter() - start:.1f} s")
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
