"""The identity CV path (encoding.ridge.cv_identity): the per-fold path's scores from the refit's eigendecomposition."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.linear_model import Ridge
from sklearn.preprocessing import StandardScaler

from encoding import RidgeCV
from encoding.ridge import CV_PATHS, kfold_splits
from encoding.ridge import bases as bases_module
from encoding.ridge.bases import IDENTITY_MIN_ROWS, fitted_bases, resolve_cv_path
from encoding.ridge.cv_identity import identity_cv_scores, operator_groups
from encoding.ridge.scores import cv_scores

ALPHAS = np.logspace(0, 9, 20)


def make_data(n, p, V, seed=0, dtype=np.float64):
    """Features with shared factors (a wide spectrum), offsets and scales; every voxel carries some signal."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, 4)) @ rng.standard_normal((4, p)) + rng.standard_normal((n, p))
    X = X * rng.uniform(0.5, 3.0, p) + rng.uniform(-5, 5, p)
    signal = X[:, :15] @ rng.standard_normal((15, V))
    signal /= signal.std(0)
    Y = signal * np.linspace(2.0, 0.3, V) + rng.standard_normal((n, V)) + 20.0
    return X.astype(dtype), Y.astype(dtype)


def shuffled_splits(n, k, seed=0):
    rng = np.random.default_rng(seed)
    return [(np.setdiff1d(np.arange(n), test), np.sort(test)) for test in np.array_split(rng.permutation(n), k)]


def both_paths(X, Y, **kw):
    folds = RidgeCV(solver="dual", cv_path="folds", **kw).fit(X, Y)
    identity = RidgeCV(solver="dual", cv_path="identity", **kw).fit(X, Y)
    assert (folds.cv_path_, identity.cv_path_) == ("folds", "identity")
    return folds, identity


@pytest.mark.parametrize("scoring", ["r", "r2"])
@pytest.mark.parametrize("per_voxel", [False, True])
@pytest.mark.parametrize("split", ["kfold", "shuffled"])
@pytest.mark.parametrize("n", [60, 200])
def test_identity_scores_equal_the_folds_float64(scoring, per_voxel, split, n):
    X, Y = make_data(n, 3 * n, 20, seed=n)
    cv = 5 if split == "kfold" else shuffled_splits(n, 5, seed=n)
    folds, identity = both_paths(X, Y, alphas=ALPHAS, cv=cv, scoring=scoring, alpha_per_voxel=per_voxel)
    # rounding of float64 solves with condition up to ~1e9 (alpha = 1): measured ~1e-13
    np.testing.assert_allclose(identity.cv_scores_all_, folds.cv_scores_all_, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(identity.alpha_index_, folds.alpha_index_)
    assert identity.cv_components_ == [len(ALPHAS)] * 5


def test_identity_handles_rows_in_neither_set():
    """Splits that leave rows out of both sets (a gap around each test block): O is the complement of train."""
    n = 120
    X, Y = make_data(n, 300, 10, seed=3)
    tests = np.array_split(np.arange(n), 4)
    splits = [(np.setdiff1d(np.arange(n), np.arange(max(0, t[0] - 5), min(n, t[-1] + 6))), t) for t in tests]
    folds, identity = both_paths(X, Y, alphas=ALPHAS, cv=splits)
    np.testing.assert_allclose(identity.cv_scores_all_, folds.cv_scores_all_, rtol=0, atol=1e-10)


@pytest.mark.parametrize("operators", [True, False])
def test_both_ways_and_groups_give_the_same_sums(operators):
    """Operators or kept inverses, all at once or in groups of a few alphas: the per-fold path's sums."""
    n = 90
    X, Y = make_data(n, 200, 12, seed=4)
    splits = shuffled_splits(n, 4, seed=4)
    y_mean = Y.mean(0)
    ref = fitted_bases(X, splits, "dual", dtype=torch.float64)
    want = cv_scores(ref.folds, Y, ALPHAS, y_mean=y_mean, dtype=torch.float64, sums=True)
    fb = fitted_bases(X, splits, "dual", dtype=torch.float64, cv_path="identity")
    assert fb.folds == [] and fb.full64.expand.dtype == torch.float64
    for cache in (None, 3 * 23 * n * 8):  # a few alphas per group: Uc^T Y recomputed per group
        got = identity_cv_scores(fb.full64, splits, Y, ALPHAS, y_mean=y_mean, dtype=torch.float64, sums=True,
                                 operators=operators, cache_bytes=cache, voxel_batch=5)
        np.testing.assert_allclose(got.scores, want.scores, rtol=0, atol=1e-10)
        scale = np.abs(want.pp).max(axis=(0, 2), keepdims=True)  # per alpha: the predictions' size
        np.testing.assert_allclose(got.pp / scale, want.pp / scale, rtol=0, atol=1e-10)
        np.testing.assert_allclose(got.cross / np.sqrt(scale), want.cross / np.sqrt(scale), rtol=0, atol=1e-8)


def test_operator_groups_cover_every_alpha_once():
    groups = operator_groups([100, 300, 100], 7, budget=700)
    assert all(sum(300 if k == 1 else 100 for k, a in g for _ in a) <= 700 for g in groups)
    pairs = sorted((k, int(i)) for g in groups for k, a in g for i in a)
    assert pairs == [(k, i) for k in range(3) for i in range(7)]
    assert operator_groups([10], 3, budget=1) == [[(0, np.array([0]))], [(0, np.array([1]))], [(0, np.array([2]))]]


def test_identity_float32_same_choice_and_test_r():
    n = 600
    X, Y = make_data(n + 100, 1200, 30, seed=5, dtype=np.float32)
    X, X_test, Y, Y_test = X[:n], X[n:], Y[:n], Y[n:]
    for per_voxel in (False, True):
        folds, identity = both_paths(X, Y, alphas=ALPHAS, cv=5, alpha_per_voxel=per_voxel)
        # float32 rounding of both paths' predictions: measured <= 6e-7
        np.testing.assert_allclose(identity.cv_scores_all_, folds.cv_scores_all_, rtol=0, atol=1e-5)
        np.testing.assert_array_equal(identity.alpha_index_, folds.alpha_index_)
        np.testing.assert_allclose(identity.score(X_test, Y_test), folds.score(X_test, Y_test), rtol=0, atol=1e-6)


def test_identity_against_sklearn_on_each_fold():
    """Brute force: sklearn Ridge (with intercept) on each fold's training rows of the same z-scored features."""
    n, alphas = 80, np.array([1.0, 30.0, 1e3, 1e5, 1e8])
    X, Y = make_data(n, 200, 6, seed=6)
    splits = shuffled_splits(n, 5, seed=6)
    Xz = StandardScaler().fit_transform(X)
    fb = fitted_bases(X, splits, "dual", dtype=torch.float64, cv_path="identity")
    got = identity_cv_scores(fb.full64, splits, Y, alphas, y_mean=Y.mean(0), dtype=torch.float64, sums=True)
    for f, (train, test) in enumerate(splits):
        y = Y[test] - Y[test].mean(0)
        for a, alpha in enumerate(alphas):
            p = Ridge(alpha=alpha, fit_intercept=True).fit(Xz[train], Y[train]).predict(Xz[test])
            p -= p.mean(0)
            size = np.abs(p * p).sum(0).max()
            np.testing.assert_allclose(got.pp[f, a], (p * p).sum(0), rtol=1e-9, atol=1e-12 * size)
            np.testing.assert_allclose(got.cross[f, a], (p * y).sum(0), rtol=1e-9,
                                       atol=1e-9 * np.sqrt(size * (y * y).sum(0).max()))


def test_identity_computes_no_fold_eigendecomposition(monkeypatch):
    calls = []
    real = torch.linalg.eigh

    def counting(M, *args, **kw):
        calls.append(M.shape[0])
        return real(M, *args, **kw)

    monkeypatch.setattr(torch.linalg, "eigh", counting)
    X, Y = make_data(50, 120, 4, seed=7)
    RidgeCV(solver="dual", cv_path="identity").fit(X, Y)
    assert calls == [50]  # the refit's only
    calls.clear()
    RidgeCV(solver="dual", cv_path="folds").fit(X, Y)
    assert sorted(calls) == [40] * 5 + [50]
    assert bases_module.CV_PATHS == CV_PATHS


def test_cv_path_choices_and_refusals():
    X, Y = make_data(40, 20, 3, seed=8)
    with pytest.raises(ValueError, match="needs the dual solver"):
        RidgeCV(solver="primal", cv_path="identity").fit(X, Y)
    with pytest.raises(ValueError, match="needs the dual solver"):
        RidgeCV(cv_path="identity").fit(X, Y)  # auto solver: p < n is primal
    assert RidgeCV(solver="primal", cv_path="auto").fit(X, Y).cv_path_ == "folds"
    with pytest.raises(ValueError, match="cv_path must be one of"):
        RidgeCV(cv_path="loo").fit(X, Y)
    overlapping = [(np.arange(30), np.arange(25, 40)), (np.arange(10, 40), np.arange(10))]
    with pytest.raises(ValueError, match="test rows outside the training rows"):
        RidgeCV(solver="dual", cv_path="identity", cv=overlapping).fit(X, Y)
    repeated = [(np.r_[np.arange(30), 0], np.arange(30, 40)), (np.arange(10, 40), np.arange(10))]
    with pytest.raises(ValueError, match="distinct training rows"):
        RidgeCV(solver="dual", cv_path="identity", cv=repeated).fit(X, Y)
    big = IDENTITY_MIN_ROWS
    assert resolve_cv_path("auto", "dual", big, 10) == "identity"
    assert resolve_cv_path("auto", "dual", big - 1, 10) == "folds"
    assert resolve_cv_path("auto", "dual", big, 100 * big) == "folds"  # many voxels per row
    assert resolve_cv_path("auto", "primal", big, 10) == "folds"
    assert resolve_cv_path("auto", "dual", big, 10, "some problem") == "folds"


def test_auto_keeps_small_fits_bit_identical():
    """Below the cross-over "auto" is the per-fold path: the same bits as an explicit "folds"."""
    X, Y = make_data(100, 300, 8, seed=9, dtype=np.float32)
    auto, folds = RidgeCV().fit(X, Y), RidgeCV(cv_path="folds").fit(X, Y)
    assert auto.cv_path_ == "folds"
    np.testing.assert_array_equal(auto.cv_scores_all_, folds.cv_scores_all_)
    np.testing.assert_array_equal(auto.dual_coef_, folds.dual_coef_)
    assert kfold_splits(100, 5)[0][1].tolist() == list(range(20))
