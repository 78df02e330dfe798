"""Benchmark: encoding.RidgeCV against himalaya and scikit-learn (issue "Performance", part 1).

All methods run in this one process on the same synthetic data (1260 train +
126 test samples, float32), the same 20 alphas (``default_alphas``) and the
same 5 contiguous folds, scored by Pearson r. The timed work is the whole way
from raw features to test scores: z-scoring, cross-validation, refit,
prediction and test r.

* shared alpha: ours vs himalaya ``KernelRidgeCV`` (``RidgeCV`` when p < n)
  with ``solver_params=dict(local_alpha=False)``, which picks the alpha that is
  best on average over targets, as ours does; and sklearn's ``RidgeCV`` with
  ``cv=KFold(5)`` and a mean-Pearson-r scorer (only while its primal ``coef_``,
  p x V, fits in 1 GiB).
* per-voxel alpha: ours vs himalaya (``local_alpha=True``); sklearn supports
  ``alpha_per_target`` only with its leave-one-out CV (``cv=None``, squared
  error), a different protocol: its line is timing only.

Targets (vs himalaya): shared alpha >= 3x faster, same alpha, test r within
1e-3; per-voxel >= 1.5x faster; peak memory never above himalaya's; at the
largest size, the fit's matmul FLOPs / time >= 40% of the fp32 matmul rate
measured in the same run.

    .venv/bin/python bench/bench_ridge.py [--size small|paper] [--only 193600x100000]
"""
from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from sklearn.model_selection import KFold

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench.common import Check, cpu_model, matmul_rate, measure, mib, summary_line  # noqa: E402
from encoding.ridge import RidgeCV, default_alphas, kfold_splits  # noqa: E402
from encoding.ridge.kernels import gram_blocks  # noqa: E402
from encoding.stats import pearson_r  # noqa: E402

N_TRAIN, N_TEST, N_FOLDS = 1260, 126, 5
SIZES = {
    "small": [(4096, 20000), (43264, 20000)],
    "paper": [(4096, 20000), (43264, 20000), (193600, 20000), (4096, 100000), (43264, 100000), (193600, 100000)],
}


@dataclass
class Data:
    X_train: np.ndarray
    X_test: np.ndarray
    Y_train: np.ndarray
    Y_test: np.ndarray


@dataclass
class Outcome:
    """What a method produced: test r per voxel, the chosen alpha's grid index
    per voxel and (ours only) the (A, V) mean CV scores and the matmul FLOPs."""

    test_r: np.ndarray
    alpha_index: np.ndarray
    cv_scores_all: np.ndarray | None = None
    flops: float = float("nan")


def make_data(p: int, V: int, seed: int = 0, n_train: int = N_TRAIN, n_test: int = N_TEST) -> Data:
    """Correlated features (64 shared factors + private noise); voxels read 8
    directions of feature space with gains from 0.05 to 1 (log-uniform) in unit noise."""
    rng = np.random.default_rng(seed)
    n = n_train + n_test
    X = rng.standard_normal((n, 64), dtype=np.float32) @ (rng.standard_normal((64, p), dtype=np.float32) / 8)
    X += rng.standard_normal((n, p), dtype=np.float32)
    S = X @ (rng.standard_normal((p, 8), dtype=np.float32) / np.sqrt(p))
    S /= S[:n_train].std(0)
    gain = np.exp(rng.uniform(np.log(0.05), 0.0, V)).astype(np.float32)
    Y = (S @ rng.standard_normal((8, V), dtype=np.float32)) * (gain / np.sqrt(8))
    Y += rng.standard_normal((n, V), dtype=np.float32)
    return Data(X[:n_train], X[n_train:], Y[:n_train], Y[n_train:])


def grid_index(alphas, grid) -> np.ndarray:
    return np.abs(np.log(np.asarray(alphas, dtype=np.float64))[:, None] - np.log(grid)[None, :]).argmin(1)


def zscore(d: Data):
    mean, std = d.X_train.mean(0), d.X_train.std(0)
    std[std == 0] = 1
    return (d.X_train - mean) / std, (d.X_test - mean) / std


def run_ours(d: Data, grid, per_voxel: bool) -> Outcome:
    model = RidgeCV(alphas=grid, cv=N_FOLDS, alpha_per_voxel=per_voxel).fit(d.X_train, d.Y_train)
    flops = matmul_flops(d.X_train.shape[1], d.Y_train.shape[1], model.cv_components_, per_voxel)
    return Outcome(model.score(d.X_test, d.Y_test), model.alpha_index_, model.cv_scores_all_, flops)


def run_himalaya(d: Data, grid, per_voxel: bool) -> Outcome:
    from himalaya.kernel_ridge import KernelRidgeCV
    from himalaya.ridge import RidgeCV as HimalayaRidgeCV
    from himalaya.scoring import correlation_score

    Xz_train, Xz_test = zscore(d)
    params = dict(solver_params=dict(local_alpha=per_voxel, score_func=correlation_score),
                  alphas=grid, cv=KFold(N_FOLDS), fit_intercept=True)
    dual = Xz_train.shape[1] >= Xz_train.shape[0]
    est = KernelRidgeCV(**params) if dual else HimalayaRidgeCV(**params)
    est.fit(Xz_train, d.Y_train)
    pred = est.predict(Xz_test)
    r = correlation_score(torch.as_tensor(d.Y_test), torch.as_tensor(pred))
    return Outcome(np.asarray(r, dtype=np.float64), grid_index(np.asarray(est.best_alphas_), grid))


def run_sklearn(d: Data, grid, per_voxel: bool) -> Outcome:
    from sklearn.linear_model import RidgeCV as SkRidgeCV

    def mean_pearson(estimator, X, Y):
        return float(pearson_r(Y, estimator.predict(X)).mean())

    Xz_train, Xz_test = zscore(d)
    if per_voxel:  # sklearn: alpha_per_target needs its leave-one-out CV
        est = SkRidgeCV(alphas=grid, cv=None, alpha_per_target=True)
    else:
        est = SkRidgeCV(alphas=grid, cv=KFold(N_FOLDS), scoring=mean_pearson)
    est.fit(Xz_train, d.Y_train)
    alphas = np.broadcast_to(np.asarray(est.alpha_, dtype=np.float64), (d.Y_train.shape[1],))
    return Outcome(pearson_r(d.Y_test, est.predict(Xz_test)), grid_index(alphas, grid))


def matmul_flops(p: int, V: int, components: list[int], per_voxel: bool) -> float:
    """Matmul FLOPs of our dual-form fit + test scoring (eigendecompositions not
    counted); fold f computes ``components[f]`` (K) alpha components."""
    n = N_TRAIN
    # the kernel's block upper triangle (encoding.ridge._add_gram), not the full n x n product
    kernel = sum(2.0 * (b - a) * (n - a) * p for a, b in gram_blocks(n))
    folds = 0.0
    for (train, test), K in zip(kfold_splits(n, N_FOLDS), components):
        n_tr, m = len(train), len(test)
        basis = 2.0 * m * n_tr * n_tr + 2.0 * K * m * n_tr * n_tr
        folds += basis + 2.0 * V * n_tr * K * m + 2.0 * V * K * K * m + 2.0 * V * K * m
    # per voxel: U (d * (U^T Y)); one alpha: the operator U diag(d) U^T once, then one product
    refit = 2 * 2.0 * n * n * V if per_voxel else 2.0 * n**3 + 2.0 * n * n * V
    predict = 2.0 * N_TEST * n * p + 2.0 * N_TEST * n * V
    return kernel + folds + refit + predict


def sklearn_flops(p: int, V: int, A: int, per_voxel: bool) -> float:
    """Rough matmul FLOPs of sklearn: GridSearchCV fits A x folds Ridge models plus a
    refit, each forming K, solving and forming coef_ = X^T dual (p x V); its LOO
    (per-target) mode solves every alpha on the n x n kernel."""
    n = N_TRAIN
    if per_voxel:
        return 2.0 * n * n * p + A * 2.0 * n * n * V + 2.0 * p * n * V
    n_tr = n - n // N_FOLDS
    return (A * N_FOLDS + 1) * (2.0 * n_tr * n_tr * p + 2.0 * n_tr * n_tr * V + 2.0 * p * n_tr * V)


def float64_reference(d: Data, grid, voxels, alpha_index) -> np.ndarray:
    """Test r of sklearn Ridge in float64 for ``voxels`` at their alphas: the arbiter
    where ours and a peer disagree."""
    from sklearn.linear_model import Ridge

    Xz, Xz_test = zscore(Data(d.X_train.astype(np.float64), d.X_test.astype(np.float64), d.Y_train, d.Y_test))
    r = np.zeros(len(voxels))
    for a in np.unique(alpha_index[voxels]):
        sel = alpha_index[voxels] == a
        Y = d.Y_train[:, voxels[sel]].astype(np.float64)
        pred = Ridge(alpha=grid[a]).fit(Xz, Y).predict(Xz_test).reshape(len(Xz_test), -1)  # one voxel: 1-d
        r[sel] = pearson_r(d.Y_test[:, voxels[sel]], pred)
    return r


def compare(title, ours, peer, peer_name, speed_target, rate, per_voxel=False, timing_only=False, d=None, grid=None):
    """One summary line. Per voxel, near-ties flip with rounding: alpha agreement
    is reported, and test r is compared on the voxels given the same alpha (the
    others' test r difference is reported too)."""
    ratio = peer.seconds / ours.seconds
    checks = [Check("speedup", ratio, speed_target, fmt=".2f")]
    same_mask = ours.result.alpha_index == peer.result.alpha_index
    same = float(np.mean(same_mask))
    dr_all = np.abs(ours.result.test_r - peer.result.test_r)
    dr = float(dr_all[same_mask].max()) if same_mask.any() else float("nan")
    if not timing_only:
        checks.append(Check("peak MiB ours/peer", ours.peak_bytes / max(peer.peak_bytes, 1), 1.0, False, ".2f"))
        if not per_voxel:
            checks.append(Check("same alpha (fraction of voxels)", same, 1.0, fmt=".4f"))
        checks.append(Check("max|test r diff| (same alpha)", dr, 1e-3, False, ".1e"))
    differ = np.flatnonzero(~same_mask)
    gap = ""
    if 0 < len(differ) and not timing_only:
        # how close to a tie those voxels are, by our CV scores
        cv = ours.result.cv_scores_all
        gaps = cv[ours.result.alpha_index[differ], differ] - cv[peer.result.alpha_index[differ], differ]
        gap = (f" ({len(differ)} differing voxels: our CV r at our alpha minus at theirs <= {gaps.max():.1e}, "
               f"their test r diff <= {dr_all[differ].max():.1e})")
    arbiter = ""
    if not timing_only and d is not None and dr > 1e-4:
        # who is off? the 20 worst same-alpha voxels against float64
        idx = np.flatnonzero(same_mask)
        worst = idx[np.argsort(dr_all[idx])[-20:]]
        ref = float64_reference(d, grid, worst, ours.result.alpha_index)
        ours_off = float(np.abs(ours.result.test_r[worst] - ref).max())
        peer_off = float(np.abs(peer.result.test_r[worst] - ref).max())
        checks.append(Check("ours vs float64 reference (20 worst voxels)", ours_off, 1e-4, False, ".1e"))
        arbiter = f"; on those voxels {peer_name} is off the float64 reference by {peer_off:.1e}"
        if per_voxel and peer_off > ours_off:
            # the 1e-3 agreement target is the shared alpha's; per voxel, where the
            # float64 reference shows the peer is the one off, the difference is reported, not judged
            checks = [c for c in checks if not c.label.startswith("max|test r diff|")]
            arbiter += f" (max|test r diff| with {peer_name}, same alpha: {dr:.1e}, reported, not a target)"
    details = (f"ours {ours.seconds:.1f} s (CPU {ours.cpu_seconds:.1f} s) {mib(ours.peak_bytes)}, "
               f"{peer_name} {peer.seconds:.1f} s (CPU {peer.cpu_seconds:.1f} s) {mib(peer.peak_bytes)}; "
               f"CPU-time speedup {peer.cpu_seconds / ours.cpu_seconds:.2f}; same alpha {same:.4f}{gap}; "
               f"ours at {ours.result.flops / ours.seconds / rate:.0%} of fp32 matmul rate "
               f"({ours.result.flops / 1e12:.2f} TFLOP); load {os.getloadavg()[0]:.1f}{arbiter}")
    return summary_line(title, checks, details)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="small")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sklearn", choices=("auto", "always", "never"), default="auto",
                        help="run scikit-learn (auto: where its estimated work is under 2 TFLOP)")
    parser.add_argument("--only", metavar="PxV", action="append", default=None,
                        help="run only this size of the chosen --size list, e.g. 193600x100000 (repeatable)")
    args = parser.parse_args(argv)
    sizes = SIZES[args.size]
    if args.only:
        wanted = {tuple(int(v) for v in s.lower().split("x")) for s in args.only}
        sizes = [pv for pv in sizes if pv in wanted]
        if not sizes:
            parser.error(f"--only {args.only}: none of {SIZES[args.size]}")
    try:
        import himalaya.backend
    except ImportError:
        print("himalaya is not installed (.venv/bin/pip install himalaya): cannot benchmark against it")
        return 1
    himalaya.backend.set_backend("torch", on_error="raise")
    grid = default_alphas()
    for ours, theirs in zip(kfold_splits(N_TRAIN, N_FOLDS), KFold(N_FOLDS).split(np.zeros(N_TRAIN))):
        assert all(np.array_equal(a, b) for a, b in zip(ours, theirs)), "folds differ from sklearn KFold"
    print(f"# ridge benchmark, size {args.size}: {cpu_model()}; n_train={N_TRAIN}, n_test={N_TEST}, "
          f"{N_FOLDS}-fold CV, {len(grid)} alphas, float32, torch {torch.__version__}")
    # Warm-up on tiny data: first calls pay for thread pools, BLAS buffers, imports
    warm = make_data(64, 16, args.seed)
    for run in (run_ours, run_himalaya, run_sklearn):
        for per_voxel in (False, True):
            run(warm, grid, per_voxel)
    lines, ours_share = [], None
    for p, V in sizes:
        d = make_data(p, V, args.seed)
        rate = matmul_rate()
        print(f"# p={p} V={V}: fp32 matmul rate {rate / 1e9:.0f} GFLOP/s, load {os.getloadavg()[0]:.1f}", flush=True)
        for per_voxel in (False, True):
            mode = "per-voxel alpha" if per_voxel else "shared alpha"
            ours = measure(run_ours, d, grid, per_voxel)
            him = measure(run_himalaya, d, grid, per_voxel)
            rate = (rate + matmul_rate()) / 2
            lines.append(compare(f"{mode} p={p} V={V} vs himalaya", ours, him, "himalaya",
                                 1.5 if per_voxel else 3.0, rate, per_voxel=per_voxel, d=d, grid=grid))
            print(lines[-1], flush=True)
            ours_share = ours.result.flops / ours.seconds / rate
            sk_flops = sklearn_flops(p, V, len(grid), per_voxel)
            if args.sklearn == "never" or (args.sklearn == "auto" and sk_flops > 2e12):
                print(f"SKIP {mode} p={p} V={V} vs sklearn: estimated {sk_flops / 1e12:.1f} TFLOP "
                      f"(--sklearn always to run it)", flush=True)
                continue
            sk = measure(run_sklearn, d, grid, per_voxel)
            title = f"{mode} p={p} V={V} vs sklearn" + (" (LOO CV, timing only)" if per_voxel else "")
            lines.append(compare(title, ours, sk, "sklearn", 1.0, rate, per_voxel=per_voxel, timing_only=per_voxel))
            print(lines[-1], flush=True)
        del d
    share = Check("fp32 matmul share at the largest size", ours_share, 0.4, fmt=".2f")
    print(summary_line(f"matmul rate p={p} V={V}", [share]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
