"""Benchmark: RidgeCV's two cross-validation paths, ``cv_path="folds"`` against ``"identity"`` (dual solver).

"folds" takes one float64 eigendecomposition per fold and one for the refit;
"identity" takes the refit's alone and gets every fold's fit from it (An, Liu &
Venkatesh 2007; :mod:`encoding.ridge.cv_identity`). Both run in this one process
on the same random data: ``n`` training rows, ``p = 2 n`` features (a few
latent factors plus noise), ``V`` voxels with signal on 40 features, 200 test
rows, float32, ``cv=5`` contiguous folds, the default 20 alphas, a shared alpha.
The sides alternate, each timed (the whole ``fit``) ``--repeats`` times, best
kept. Printed per ``n``: each side's time (wall clock, and the process's CPU
time: on a machine shared with other jobs the wall clock mostly measures them), the ratio, the largest difference of
``cv_scores_all_``, whether the shared and the per-voxel alpha choices agree,
the largest test-r difference, and the CPU (``lscpu``).

The default sizes (1260, 3000) take ~3 CPU-minutes on 2 cores (10-25 min of
wall clock on a machine shared with other jobs); 6000 is opt-in (``--n 1260
3000 6000``): each of its fits takes ~8x the CPU time of n = 3000 (~5 min for
the per-fold path), too long for a 10-minute run.

    .venv/bin/python bench/bench_cv_identity.py [--n 1260 3000] [--voxels 2000] [--repeats 2]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import cpu_model
from encoding.ridge import RidgeCV
from encoding.ridge.scores import select_alphas, tie_tolerance

N_TEST = 200


def make_data(n: int, p: int, V: int, seed: int = 0):
    """Features with 10 shared latent factors plus noise; voxels of decreasing SNR on 40 features."""
    rng = np.random.default_rng(seed)
    rows = n + N_TEST
    X = rng.standard_normal((rows, 10), dtype=np.float32) @ rng.standard_normal((10, p), dtype=np.float32)
    X += 2.0 * rng.standard_normal((rows, p), dtype=np.float32)
    signal = X[:, :40] @ rng.standard_normal((40, V), dtype=np.float32)
    signal /= signal.std(0)
    Y = signal * np.linspace(1.0, 0.05, V, dtype=np.float32) + rng.standard_normal((rows, V), dtype=np.float32)
    return X[:n], Y[:n], X[n:], Y[n:]


def fit(path: str, X, Y):
    start, cpu = time.perf_counter(), time.process_time()
    model = RidgeCV(cv=5, solver="dual", cv_path=path, progress=False).fit(X, Y)
    return model, time.perf_counter() - start, time.process_time() - cpu


def run(n: int, V: int, repeats: int) -> None:
    X, Y, X_test, Y_test = make_data(n, 2 * n, V)
    best, cpu, models = {"folds": np.inf, "identity": np.inf}, {"folds": np.inf, "identity": np.inf}, {}
    for _ in range(repeats):
        for path in ("folds", "identity"):
            model, seconds, cpu_seconds = fit(path, X, Y)
            best[path], cpu[path], models[path] = min(best[path], seconds), min(cpu[path], cpu_seconds), model
    a, b = models["folds"], models["identity"]
    assert a.cv_path_ == "folds" and b.cv_path_ == "identity"
    tol = tie_tolerance(a.dtype_)
    per_voxel = [select_alphas(m.cv_scores_all_, m.alphas_, True, tol).index for m in (a, b)]
    test_r = np.abs(a.score(X_test, Y_test) - b.score(X_test, Y_test)).max()
    print(f"n={n} p={2 * n} V={V}: folds {best['folds']:.1f} s, identity {best['identity']:.1f} s, "
          f"folds/identity {best['folds'] / best['identity']:.2f} (CPU time {cpu['folds']:.1f} s, "
          f"{cpu['identity']:.1f} s, {cpu['folds'] / cpu['identity']:.2f}); max|cv_scores_all_ diff| "
          f"{np.abs(a.cv_scores_all_ - b.cv_scores_all_).max():.2e}; shared alpha same: {a.alpha_ == b.alpha_} "
          f"({a.alpha_:.3g}); per-voxel alphas same: {np.mean(per_voxel[0] == per_voxel[1]):.4f} of voxels; "
          f"max|test r diff| {test_r:.2e}", flush=True)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[1260, 3000], help="training rows (p = 2 n)")
    parser.add_argument("--voxels", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=2, help="timed fits per side (best kept)")
    args = parser.parse_args(argv)
    print(f"CPU: {cpu_model()}; torch {torch.__version__}", flush=True)
    for n in args.n:
        run(n, args.voxels, args.repeats)


if __name__ == "__main__":
    main()
