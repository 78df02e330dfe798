"""Benchmark: RidgeCV's dual form at large n, against himalaya's KernelRidgeCV (issue 40, items 2 and 5).

The ConvNet-like fit of one layer: n training images (+126 test), p = 2n features (``--p`` fixes a wide p
instead), V voxels (default 8,000), 5 contiguous folds, the default 20 alphas, CV scored by Pearson r, shared
and per-voxel alpha. For each n:

* **end to end**: ``RidgeCV.fit`` + ``score`` on raw float32 features, and himalaya's ``KernelRidgeCV``
  (torch backend, ``fit_intercept=True``, ``KFold(5)``, ``correlation_score``, ``local_alpha`` per mode) on
  the same data z-scored by numpy, + ``predict`` + r; same process, alternating, best of ``--repeats``
  (default 2): time, CPU time, peak RSS growth, the ratio, whether the alphas agree;
* **where the time goes**: ours phase by phase through the solver functions (kernel, the folds'
  eigendecompositions, CV scores of every alpha, the refit's eigendecomposition and products, prediction);
* the fitted exponent of time in n (least squares on log-log, over the sizes run).

    nice -n 5 .venv/bin/python bench/bench_scale.py --sizes 1260 3000 [6000 9000] [--voxels 8000] [--modes shared per_voxel]

Measured 2026-12-24 (``lscpu``: "AMD EPYC", 2 cores, torch 2.14, float32, V = 8,000, p = 2n), the machine
shared with 4 other developers' jobs and a training run (load average 7-15 on 2 cores): absolute times are
inflated and noisy, ratios come from the same process, alternating, best of 2.

Profile before (the per-fold path: 5 fold eighs + 1 refit eigh, float64), timers around the phases:

    n=1260 shared:    16.8 s: kernel 0.5, fold eigh 3.8, refit eigh 1.0, CV scoring 10.3 (61%), refit products
                      0.9, predict 0.2 (10 alpha components per fold)
    n=3000 shared:    110 s: kernel 2.1, fold eigh 41.6 (38%), refit eigh 10.9 (10%), CV scoring 49.3 (45%),
                      refit products 6.0, predict 0.6 (11 components)
    n=3000 per voxel: 125 s: fold eigh 51.6, refit eigh 15.4, CV scoring 49.1, refit products 6.2 (20 alphas chosen)

This script's run, the same day and load (the refit's phases as above; a Cholesky refit measured beside them
is not in the package, see below):

    n=1260 shared:    ours 8.4 s, peak 366 MiB; himalaya 29.4 s, 1263 MiB: 3.50x; same alpha
                      phases: kernel 0.2, fold eigh 1.5, CV 4.3, refit eigh 0.5 + products 0.5
    n=1260 per voxel: ours 8.3 s, 376 MiB (18 alphas chosen); himalaya 41.9 s, 1281 MiB: 5.07x
                      phases: fold eigh 1.9, CV 5.6, refit eigh 0.9 + products 1.2
    n=3000 shared:    ours 82.8 s, 717 MiB; himalaya 224.3 s, 3042 MiB: 2.71x; same alpha, test r within 9e-7;
                      phases: kernel 1.7, fold eigh 28.4, CV 33.5, refit eigh 9.1 + products 4.0
    n=3000 per voxel: ours 73.4 s, 656 MiB; himalaya 195.8 s, 3432 MiB: 2.67x; phases: fold eigh 24.6, CV 36.9,
                      refit eigh 10.5 + products 6.2
    exponent of time in n (1,260 -> 3,000): shared ours 2.64, himalaya 2.34; per voxel ours 2.52, himalaya 1.78

(The ours rows of that run took a Cholesky refit where one alpha was chosen; the refit is a few % of the fit.)
Measured and not adopted: a refit by one float64 Cholesky factor per chosen alpha instead of the full kernel's
eigendecomposition saved 3.1 s of 53 s at n = 3,000 (shared alpha), nothing at 1,260, and lost where 18-19 alphas
are chosen; it would make the single-process fit differ from `p2v fit --dask`'s (which keeps the eigenbasis) by
~1e-7. Float32 fold eigendecompositions were 2.6x faster at n = 1,260 but moved CV scores by up to 3e-6 and
changed 3 of 4,000 per-voxel choices. The K-fold residual identity is exact with the folds' centring only through
the bordered system ``P (P K P + alpha I)^-1 P`` (plain ``(K + alpha I)^-1`` is wrong), and costs an m x m solve
per alpha, fold and voxel batch: more than today's scoring by the alpha components. At larger n the fold
eigendecompositions (n^3) outgrow the CV scoring (n^2 V): they are what is left to remove (issue 40).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from sklearn.model_selection import KFold

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.bench_ridge import Data, grid_index, zscore  # noqa: E402
from bench.bench_ridge import make_data as ridge_data  # noqa: E402
from bench.common import cpu_model, measure, mib  # noqa: E402
from encoding.ridge import RidgeCV, default_alphas, kfold_splits  # noqa: E402
from encoding.ridge.bases import dual_bases  # noqa: E402
from encoding.ridge.estimator import column_means, predict_batched  # noqa: E402
from encoding.ridge.kernels import cross_kernel, zscore_kernel  # noqa: E402
from encoding.ridge.scores import cv_scores, refit, select_alphas, tie_tolerance  # noqa: E402

N_TEST, N_FOLDS = 126, 5


@dataclass
class Outcome:
    test_r: np.ndarray
    alpha_index: np.ndarray


@dataclass
class Phases:
    """Seconds per phase of our fit, through the solver functions (one run)."""

    seconds: dict = field(default_factory=dict)
    components: list = field(default_factory=list)
    n_chosen: int = 0

    def line(self) -> str:
        return ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items())


def make_data(n: int, p: int, V: int, seed: int = 0) -> Data:
    """bench_ridge's data (64 shared factors + private noise, voxels reading 8 directions) at n training rows."""
    return ridge_data(p, V, seed, n_train=n, n_test=N_TEST)


def run_ours(d: Data, grid, per_voxel: bool) -> Outcome:
    model = RidgeCV(alphas=grid, cv=N_FOLDS, alpha_per_voxel=per_voxel).fit(d.X_train, d.Y_train)
    return Outcome(model.score(d.X_test, d.Y_test), model.alpha_index_)


def run_himalaya(d: Data, grid, per_voxel: bool) -> Outcome:
    from himalaya.kernel_ridge import KernelRidgeCV
    from himalaya.scoring import correlation_score

    Xz_train, Xz_test = zscore(d)
    est = KernelRidgeCV(alphas=grid, cv=KFold(N_FOLDS), fit_intercept=True,
                        solver_params=dict(local_alpha=per_voxel, score_func=correlation_score))
    est.fit(Xz_train, d.Y_train)
    pred = est.predict(Xz_test)
    r = correlation_score(torch.as_tensor(d.Y_test), torch.as_tensor(pred))
    return Outcome(np.asarray(r, dtype=np.float64), grid_index(np.asarray(est.best_alphas_), grid))


def phases(d: Data, grid, per_voxel: bool) -> Phases:
    """Our fit phase by phase, through the solver functions :class:`RidgeCV` composes."""
    common = dict(device="cpu", dtype=torch.float32)
    n = len(d.X_train)
    out = Phases()
    t = out.seconds

    def timed(name, fn, *args, **kw):
        start = time.perf_counter()
        result = fn(*args, **kw)
        t[name] = time.perf_counter() - start
        return result

    y_mean = column_means(d.Y_train)
    zk = timed("kernel", zscore_kernel, d.X_train, 8192, **common)
    folds = timed("fold eigh", dual_bases, zk.kernel, kfold_splits(n, N_FOLDS))
    cv = timed("CV scoring", cv_scores, folds, d.Y_train, grid, y_mean=y_mean, scoring="r", **common)
    del folds
    choice = select_alphas(cv.scores.mean(0), grid, per_voxel, tie_tolerance(torch.float32))
    out.components, out.n_chosen = cv.components, len(np.unique(choice.index))
    full = timed("refit eigh", dual_bases, zk.kernel, [(None, None)])[0]
    w = timed("refit products", refit, full, d.Y_train, grid, choice.index, shared=not per_voxel,
              y_mean=y_mean, voxel_batch=4096, **common)
    del full

    def predict():
        left = cross_kernel(d.X_test, d.X_train, zk.mean, zk.scale, 8192, bound=np.sqrt(n), **common)
        return predict_batched(left, w, 8192, **common)

    timed("predict", predict)
    return out


def exponent(sizes, seconds) -> float:
    if len(sizes) < 2:
        return float("nan")
    return float(np.polyfit(np.log(sizes), np.log(seconds), 1)[0])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1260, 3000])
    parser.add_argument("--p", type=int, default=None, help="a fixed feature count (default 2n)")
    parser.add_argument("--voxels", type=int, default=8000)
    parser.add_argument("--modes", nargs="+", choices=("shared", "per_voxel"), default=["shared", "per_voxel"])
    parser.add_argument("--repeats", type=int, default=2, help="best of this many, alternating")
    parser.add_argument("--no-himalaya", action="store_true")
    parser.add_argument("--no-phases", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    peer = not args.no_himalaya
    if peer:
        try:
            import himalaya.backend
        except ImportError:
            print("himalaya is not installed (.venv/bin/pip install himalaya): run with --no-himalaya")
            return 1
        himalaya.backend.set_backend("torch", on_error="raise")
    grid = default_alphas()
    print(f"# ridge at scale: {cpu_model()}; torch {torch.__version__}; V={args.voxels}, {N_FOLDS}-fold CV, "
          f"{len(grid)} alphas, float32, p={'2n' if args.p is None else args.p}; load {os.getloadavg()[0]:.1f}",
          flush=True)
    warm = make_data(64, 128, 16, args.seed)  # thread pools, BLAS buffers, imports
    for per_voxel in (False, True):
        run_ours(warm, grid, per_voxel)
        if peer:
            run_himalaya(warm, grid, per_voxel)
    times = {mode: ([], [], []) for mode in args.modes}  # sizes, ours, himalaya
    for n in args.sizes:
        p = args.p or 2 * n
        d = make_data(n, p, args.voxels, args.seed)
        for folds_ours, folds_km in zip(kfold_splits(n, N_FOLDS), KFold(N_FOLDS).split(np.zeros(n))):
            assert all(np.array_equal(a, b) for a, b in zip(folds_ours, folds_km)), "folds differ from KFold"
        for mode in args.modes:
            per_voxel = mode == "per_voxel"
            ours, him = [], []
            for _ in range(args.repeats):
                ours.append(measure(run_ours, d, grid, per_voxel))
                if peer:
                    him.append(measure(run_himalaya, d, grid, per_voxel))
            best = min(ours, key=lambda m: m.seconds)
            line = (f"n={n} p={p} {mode}: ours {best.seconds:.1f} s (CPU {best.cpu_seconds:.1f} s, peak "
                    f"{mib(max(m.peak_bytes for m in ours))})")
            times[mode][0].append(n)
            times[mode][1].append(best.seconds)
            if peer:
                hb = min(him, key=lambda m: m.seconds)
                same = float(np.mean(best.result.alpha_index == hb.result.alpha_index))
                dr = float(np.abs(best.result.test_r - hb.result.test_r).max())
                line += (f"; himalaya {hb.seconds:.1f} s (CPU {hb.cpu_seconds:.1f} s, peak "
                         f"{mib(max(m.peak_bytes for m in him))}); ratio {hb.seconds / best.seconds:.2f}x; "
                         f"same alpha {same:.4f}; max|test r diff| {dr:.1e}")
                times[mode][2].append(hb.seconds)
            print(line + f"; load {os.getloadavg()[0]:.1f}", flush=True)
            if not args.no_phases:
                ph = phases(d, grid, per_voxel)
                print(f"  phases n={n} {mode}: {ph.line()}; total {sum(ph.seconds.values()):.1f} s; "
                      f"components {ph.components}, {ph.n_chosen} distinct alphas chosen", flush=True)
        del d
    for mode, (sizes, ours, him) in times.items():
        if len(sizes) > 1:
            print(f"# exponent of time in n, {mode}: ours {exponent(sizes, ours):.2f}"
                  + (f", himalaya {exponent(sizes, him):.2f}" if him else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
