"""Benchmark: encoding.ridge.banded.BandedRidgeCV against himalaya's MultipleKernelRidgeCV (issue 20).

Both run in this one process on the same synthetic data (1260 train + 126 test
samples, float32, three spaces), the same 5 contiguous folds, the same alpha
grid (``default_alphas``), the same candidate space weights (``n_iter`` rows
from :func:`encoding.ridge.banded.dirichlet_candidates`, the first equal weights,
given to himalaya as its ``n_iter`` array) and the same score, with per-voxel
alphas (``local_alpha``): each score in turn (``--scoring both``, the
default): Pearson r (``scoring="r"``, himalaya's ``correlation_score``) and
the squared loss (``scoring="r2"``, himalaya's default ``r2_score``). Ours
runs with ``calibrate=False`` (himalaya's model has no calibration; the
calibrated test score, our default, is printed beside). Ours
scores R^2 of the prediction with its held-out mean removed (the test set's
R^2 in ``encoding.model.partition``); himalaya's keeps the offset of the held-out
mean from the fold's training mean, so CV R^2 differ by that offset's share
``n_te (mean_te - mean_tr - mean(pred))^2 / y.y`` (printed, not checked).

The timed work is raw features to test predictions. Ours: ``fit`` on the three
raw spaces (z-scoring and kernels included) and ``predict``. himalaya's: numpy
z-scoring and torch ``Z @ Z.T`` kernels (its backend is torch, as in
``bench_ridge.py``; this is faster than its ``ColumnKernelizer``, so the
comparison favours it), then ``MultipleKernelRidgeCV(kernels="precomputed",
fit_intercept=True)`` fit and predict.

Checks, per score: CV scores of every candidate (ours ``cv_scores_all_``,
himalaya's ``cv_scores_``) within 1e-3 (r only, see above); the chosen
candidate the same for every voxel whose best candidate beats the runner-up by
more than 1e-3 (below that the choice is a coin toss; the share over all voxels
is printed too); mean test score (r, or R^2 of ``encoding.model.partition.r2``) at
least himalaya's (to 1e-4); time ratio >= 2x; peak memory (RSS growth).

    .venv-h/bin/python bench/bench_banded.py [--size full|small] [--n-iter 10]
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch
from sklearn.model_selection import KFold

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import Check, cpu_model, matmul_rate, measure, mib, summary_line  # noqa: E402
from encoding.ridge import BandedRidgeCV, dirichlet_candidates  # noqa: E402
from encoding.ridge.banded import calibration_factor  # noqa: E402
from encoding.ridge import default_alphas, kfold_splits  # noqa: E402
from encoding.stats import pearson_r  # noqa: E402

N_TRAIN, N_TEST, N_FOLDS = 1260, 126, 5
SIZES = {
    "full": ((4096, 43264, 10921), 20000),  # a Gabor pyramid, conv2 of AlexNet, ~ a 19-category-sized fc space
    "small": ((4096, 43264, 10921), 2000),
    "tiny": ((256, 2048, 512), 500),
}


def make_data(sizes, V, seed=0):
    """Three spaces of correlated features (32 shared factors each + private noise); each voxel
    reads 4 directions of every space, with Dirichlet shares of its signal, in unit noise."""
    rng = np.random.default_rng(seed)
    n = N_TRAIN + N_TEST
    spaces, signal = [], np.zeros((n, V), dtype=np.float32)
    shares = rng.dirichlet(np.full(len(sizes), 0.5), V).T.astype(np.float32)  # (S, V)
    gain = np.exp(rng.uniform(np.log(0.1), 0.0, V)).astype(np.float32)
    for s, p in enumerate(sizes):
        X = rng.standard_normal((n, 32), dtype=np.float32) @ (rng.standard_normal((32, p), dtype=np.float32) / 6)
        X += rng.standard_normal((n, p), dtype=np.float32)
        S = X @ (rng.standard_normal((p, 4), dtype=np.float32) / np.sqrt(p))
        S /= S[:N_TRAIN].std(0)
        part = S @ rng.standard_normal((4, V), dtype=np.float32) / 2
        signal += part * np.sqrt(shares[s])
        spaces.append(X)
    Y = signal * gain + rng.standard_normal((n, V), dtype=np.float32)
    return [X[:N_TRAIN] for X in spaces], [X[N_TRAIN:] for X in spaces], Y[:N_TRAIN], Y[N_TRAIN:]


def run_ours(train, test, Y_train, candidates, grid, scoring="r"):
    """Our fit without the calibration (himalaya has none), and the calibrated predictions beside it."""
    model = BandedRidgeCV(n_iter=candidates, alphas=grid, cv=N_FOLDS, progress=False, scoring=scoring,
                          calibrate=False).fit(train, Y_train)
    pred = model.predict(test)
    calibrated = model.intercept_ + (pred - model.intercept_) * calibration_factor(model.cv_slopes_)
    return pred, model.cv_scores_all_, model.best_candidate_, calibrated


def run_himalaya(train, test, Y_train, candidates, grid, scoring="r"):
    from himalaya.kernel_ridge import MultipleKernelRidgeCV
    from himalaya.scoring import correlation_score, r2_score

    Ks, Ks_test = [], []
    for Xtr, Xte in zip(train, test):
        mean, std = Xtr.mean(0), Xtr.std(0)
        std[std == 0] = 1
        Z, Zt = torch.from_numpy((Xtr - mean) / std), torch.from_numpy((Xte - mean) / std)
        Ks.append(Z @ Z.T)
        Ks_test.append(Zt @ Z.T)
    est = MultipleKernelRidgeCV(kernels="precomputed", solver="random_search", fit_intercept=True, cv=KFold(N_FOLDS),
                                solver_params=dict(n_iter=candidates, alphas=grid,
                                                   score_func=correlation_score if scoring == "r" else r2_score,
                                                   local_alpha=True, progress_bar=False))
    est.fit(torch.stack(Ks), torch.from_numpy(Y_train))
    pred = est.predict(torch.stack(Ks_test))
    # himalaya's chosen weights: gamma = exp(deltas) normalised (its deltas are log(gamma / alpha))
    deltas = np.asarray(est.deltas_, dtype=np.float64)
    gamma = np.exp(deltas - deltas.max(0))
    gamma /= gamma.sum(0)
    chosen = np.abs(gamma.T[:, None, :] - candidates[None, :, :]).sum(2).argmin(1)
    return np.asarray(pred), np.asarray(est.cv_scores_, dtype=np.float64), chosen


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="full")
    parser.add_argument("--n-iter", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scoring", choices=["r", "r2", "both"], default="both")
    args = parser.parse_args(argv)
    import himalaya.backend

    himalaya.backend.set_backend("torch", on_error="raise")
    sizes, V = SIZES[args.size]
    grid = default_alphas()
    candidates = dirichlet_candidates(args.n_iter, len(sizes), random_state=args.seed)
    for ours, theirs in zip(kfold_splits(N_TRAIN, N_FOLDS), KFold(N_FOLDS).split(np.zeros(N_TRAIN))):
        assert all(np.array_equal(a, b) for a, b in zip(ours, theirs)), "folds differ from sklearn KFold"
    print(f"# banded ridge benchmark, size {args.size}: {cpu_model()}; n_train={N_TRAIN}, n_test={N_TEST}, "
          f"spaces {sizes}, V={V}, {N_FOLDS}-fold CV, {len(grid)} alphas, {args.n_iter} candidates, float32, "
          f"torch {torch.__version__}", flush=True)
    warm = make_data((16, 32, 8), 16, args.seed)  # first calls pay for thread pools and imports
    for run in (run_ours, run_himalaya):
        run(*warm[:3], candidates, grid)
    train, test, Y_train, Y_test = make_data(sizes, V, args.seed)
    rate = matmul_rate()
    print(f"# fp32 matmul rate {rate / 1e9:.0f} GFLOP/s, load {os.getloadavg()[0]:.1f}", flush=True)
    for scoring in (["r", "r2"] if args.scoring == "both" else [args.scoring]):
        compare(scoring, train, test, Y_train, Y_test, candidates, grid, sizes, V, args.n_iter)
    return 0


def compare(scoring, train, test, Y_train, Y_test, candidates, grid, sizes, V, n_iter) -> None:
    from encoding.model.partition import r2

    test_score = (lambda y, p: pearson_r(y, p)) if scoring == "r" else r2
    ours = measure(run_ours, train, test, Y_train, candidates, grid, scoring)
    print(f"# ours {ours.seconds:.1f} s, {mib(ours.peak_bytes)}", flush=True)
    him = measure(run_himalaya, train, test, Y_train, candidates, grid, scoring)
    print(f"# himalaya {him.seconds:.1f} s, {mib(him.peak_bytes)}", flush=True)
    (p_ours, cv_ours, best_ours, p_calibrated), (p_him, cv_him, best_him) = ours.result, him.result
    r_ours, r_him = test_score(Y_test, p_ours), test_score(Y_test, p_him)
    top2 = np.sort(cv_ours, axis=0)[-2:]
    decisive = (top2[1] - top2[0]) > 1e-3
    cv_diff = float(np.abs(cv_ours - cv_him).max())
    checks = [Check("max |CV r ours - himalaya|", cv_diff, 1e-3, False, ".2e")] if scoring == "r" else []
    checks += [
        Check("same weights, decisive voxels", float((best_ours == best_him)[decisive].mean()), 1.0, fmt=".4f"),
        Check(f"mean test {scoring} ours - himalaya", float(r_ours.mean() - r_him.mean()), -1e-4, fmt=".2e"),
        Check(f"|mean test {scoring} diff| on decisive voxels", float(abs(r_ours[decisive].mean() - r_him[decisive].mean())),
              1e-4, False, ".2e"),
        Check("time ratio himalaya/ours", him.seconds / ours.seconds, 2.0, fmt=".2f"),
        Check("peak MiB ours/himalaya", ours.peak_bytes / max(him.peak_bytes, 1), 1.0, False, ".2f"),
    ]
    details = (f"ours {ours.seconds:.1f} s (CPU {ours.cpu_seconds:.1f} s) {mib(ours.peak_bytes)}, himalaya "
               f"{him.seconds:.1f} s (CPU {him.cpu_seconds:.1f} s) {mib(him.peak_bytes)}; same weights on all voxels "
               f"{(best_ours == best_him).mean():.4f} ({decisive.sum()} decisive of {V}); mean test {scoring} ours "
               f"{r_ours.mean():.4f} himalaya {r_him.mean():.4f}, max |diff| {np.abs(r_ours - r_him).max():.2e}; "
               f"max |CV {scoring} diff| {cv_diff:.2e}; ours calibrated (the default) mean test {scoring} "
               f"{np.nan_to_num(test_score(Y_test, p_calibrated), nan=0.0).mean():.4f} (r 0 where a prediction is constant)")
    print(summary_line(f"banded scoring={scoring} p={'/'.join(map(str, sizes))} V={V} n_iter={n_iter} vs himalaya",
                       checks, details))


if __name__ == "__main__":
    sys.exit(main())
