"""encoding.ridge against closed forms, scikit-learn and brute-force cross-validation."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.linear_model import Ridge
from sklearn.model_selection import KFold

from encoding import RidgeCV
from encoding.ridge import default_alphas, kfold_splits, zscore_kernel

TOL = {np.float64: 1e-8, np.float32: 1e-4}


def make_problem(n, p, V, seed=0, dtype=np.float64):
    """Features with offsets, scales and one constant column; voxels of decreasing SNR."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, p)) * rng.uniform(0.5, 3.0, p) + rng.uniform(-5, 5, p)
    X[:, 1] = 4.0  # zero variance: must drop out of the fit
    W = rng.standard_normal((p, V))
    signal = (X - X.mean(0)) @ W
    signal /= signal.std(0)
    Y = signal * np.linspace(3.0, 0.1, V) + rng.standard_normal((n, V)) + 50.0
    return X.astype(dtype), Y.astype(dtype)


def zscore_like_sklearn(X_train, X_other=None):
    mean, std = X_train.mean(0), X_train.std(0)
    std = np.where(std > 0, std, 1.0)
    return (X_train - mean) / std, None if X_other is None else (X_other - mean) / std


def rel_err(a, b):
    return np.linalg.norm(np.asarray(a, dtype=np.float64) - b) / np.linalg.norm(b)


def corr_columns(a, b):
    """Pearson r per column, via np.corrcoef (independent of encoding.ridge.pearson_r)."""
    return np.array([np.corrcoef(a[:, v], b[:, v])[0, 1] for v in range(a.shape[1])])


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("solver", ["primal", "dual"])
@pytest.mark.parametrize("chunk_size", [None, 7])
@pytest.mark.parametrize("p", [12, 70])  # p < n and p > n
@pytest.mark.parametrize("V", [5, 60])  # V > n: the refit forms the solution operator once
def test_solver_matches_closed_form_and_sklearn(dtype, solver, chunk_size, p, V):
    n, alpha = 40, 3.0
    X, Y = make_problem(n + 10, p, V, seed=p, dtype=dtype)
    X_train, Y_train, X_new = X[:n], Y[:n], X[n:]
    model = RidgeCV(alphas=[alpha], solver=solver, chunk_size=chunk_size).fit(X_train, Y_train)
    assert model.solver_ == solver

    X64, Y64 = X_train.astype(np.float64), Y_train.astype(np.float64)
    Xz, Xz_new = zscore_like_sklearn(X64, X_new.astype(np.float64))
    Xc, Yc = Xz - Xz.mean(0), Y64 - Y64.mean(0)
    w = np.linalg.solve(Xc.T @ Xc + alpha * np.eye(p), Xc.T @ Yc)
    sk = Ridge(alpha=alpha, fit_intercept=True).fit(Xz, Y64)

    tol = TOL[dtype]
    assert rel_err(model.coef_for(np.arange(V)), w) < tol
    assert rel_err(model.coef_for(np.arange(V)), sk.coef_.T) < tol
    assert rel_err(model.intercept_, sk.intercept_) < tol
    pred = model.predict(X_new)
    assert pred.dtype == dtype and pred.shape == (len(X_new), V)
    assert rel_err(pred, sk.predict(Xz_new)) < tol
    assert rel_err(model.coef_for([3, 0]), w[:, [3, 0]]) < tol
    coef = model.coef_for(np.arange(V))
    assert np.abs(coef[1]).max() <= 1e-12 * np.abs(coef).max()  # the constant feature drops out


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("solver", ["primal", "dual"])
@pytest.mark.parametrize("alpha_per_voxel", [False, True])
def test_cv_matches_bruteforce_sklearn(dtype, solver, alpha_per_voxel):
    n, V = 53, 6  # 53 rows: KFold(5) folds of 11, 11, 11, 10, 10
    p = 15 if solver == "primal" else 90
    X, Y = make_problem(n, p, V, seed=7, dtype=dtype)
    alphas = np.logspace(-1, 4, 9)
    model = RidgeCV(alphas=alphas, cv=5, alpha_per_voxel=alpha_per_voxel).fit(X, Y)
    assert model.solver_ == solver  # the automatic choice

    Xz = zscore_like_sklearn(X.astype(np.float64))[0]
    Y64 = Y.astype(np.float64)
    brute = np.zeros((len(alphas), V))
    for train, test in KFold(n_splits=5, shuffle=False).split(Xz):
        for i, alpha in enumerate(alphas):
            pred = Ridge(alpha=alpha, fit_intercept=True).fit(Xz[train], Y64[train]).predict(Xz[test])
            brute[i] += corr_columns(pred, Y64[test]) / 5

    tol = TOL[dtype]
    np.testing.assert_allclose(model.cv_scores_all_, brute, rtol=0, atol=tol)
    if alpha_per_voxel:
        best = brute.argmax(0)
        assert len(set(best)) > 1  # the problem does exercise per-voxel choice
        np.testing.assert_array_equal(model.alpha_, alphas[best])
    else:
        best = np.full(V, brute.mean(1).argmax())
        assert 0 < best[0] < len(alphas) - 1  # an interior optimum, not an edge of the grid
        assert isinstance(model.alpha_, float) and model.alpha_ == alphas[best[0]]
    np.testing.assert_allclose(model.cv_scores_, brute[best, np.arange(V)], rtol=0, atol=tol)

    # the refit on all rows at the chosen alpha(s)
    for v in range(V):
        sk = Ridge(alpha=alphas[best[v]], fit_intercept=True).fit(Xz, Y64[:, v])
        assert rel_err(model.predict(X)[:, v], sk.predict(Xz)) < tol


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_alpha_components_fewer_than_alphas_and_exact(dtype):
    """On the default 20-alpha grid (9 decades, wider than the kernel's spectrum)
    fewer than 20 components serve all alphas, and the scores still equal the
    brute-force ones."""
    n, p, V = 60, 150, 4
    X, Y = make_problem(n, p, V, seed=3, dtype=dtype)
    model = RidgeCV(cv=3).fit(X, Y)
    assert max(model.cv_components_) < len(model.alphas_)
    Xz, Y64 = zscore_like_sklearn(X.astype(np.float64))[0], Y.astype(np.float64)
    brute = np.zeros((len(model.alphas_), V))
    for train, test in KFold(n_splits=3).split(Xz):
        for i, alpha in enumerate(model.alphas_):
            pred = Ridge(alpha=alpha).fit(Xz[train], Y64[train]).predict(Xz[test])
            brute[i] += corr_columns(pred, Y64[test]) / 3
    np.testing.assert_allclose(model.cv_scores_all_, brute, rtol=0, atol=TOL[dtype])


def test_kfold_splits_match_sklearn():
    for n, k in [(23, 5), (1260, 5), (10, 10), (7, 2)]:
        ours = kfold_splits(n, k)
        theirs = list(KFold(n_splits=k, shuffle=False).split(np.zeros(n)))
        assert len(ours) == len(theirs)
        for (a_tr, a_te), (b_tr, b_te) in zip(ours, theirs):
            np.testing.assert_array_equal(a_tr, b_tr)
            np.testing.assert_array_equal(a_te, b_te)


def test_explicit_folds_equal_integer_cv():
    X, Y = make_problem(40, 60, 3)
    a = RidgeCV(cv=4).fit(X, Y)
    b = RidgeCV(cv=list(KFold(4).split(X))).fit(X, Y)
    np.testing.assert_array_equal(a.cv_scores_all_, b.cv_scores_all_)


@pytest.mark.parametrize("p", [15, 90])
def test_shuffled_folds_match_bruteforce(p):
    """Folds of scattered rows (train and test in many runs) score like sklearn."""
    n, V = 50, 3
    X, Y = make_problem(n, p, V, seed=11)
    folds = list(KFold(n_splits=4, shuffle=True, random_state=0).split(X))
    alphas = np.logspace(-1, 4, 6)
    model = RidgeCV(alphas=alphas, cv=folds).fit(X, Y)
    Xz = zscore_like_sklearn(X)[0]
    brute = np.zeros((len(alphas), V))
    for train, test in folds:
        for i, alpha in enumerate(alphas):
            brute[i] += corr_columns(Ridge(alpha=alpha).fit(Xz[train], Y[train]).predict(Xz[test]), Y[test]) / 4
    np.testing.assert_allclose(model.cv_scores_all_, brute, rtol=0, atol=1e-8)


def test_estimator_contract():
    X, Y = make_problem(248, 30, 4, dtype=np.float32)
    model = RidgeCV().fit(X[:240], Y[:240])
    assert model.alpha_ < 1e3
    np.testing.assert_array_equal(model.alphas_, np.logspace(0, 9, 20))
    np.testing.assert_array_equal(default_alphas(), np.logspace(0, 9, 20))
    assert type(model.alpha_) is float and model.alpha_ in model.alphas_
    assert model.solver_ == "primal"  # p=30 < n=240
    assert model.cv_scores_.shape == (4,) and model.cv_scores_all_.shape == (20, 4)
    assert model.mean_.shape == model.scale_.shape == (30,) and model.intercept_.shape == (4,)
    assert model.scale_[1] == 1.0  # the constant feature
    pred = model.predict(X[240:])
    assert pred.shape == (8, 4) and pred.dtype == np.float32
    np.testing.assert_allclose(model.score(X[240:], Y[240:]), corr_columns(pred, Y[240:]), atol=1e-6)
    assert model.coef_for([2]).shape == (30, 1)

    per_voxel = RidgeCV(alpha_per_voxel=True, solver="dual").fit(X[:240], Y[:240])
    assert isinstance(per_voxel.alpha_, np.ndarray) and per_voxel.alpha_.shape == (4,)
    assert per_voxel.solver_ == "dual" and set(per_voxel.alpha_) <= set(per_voxel.alphas_)
    np.testing.assert_allclose(per_voxel.cv_scores_, per_voxel.cv_scores_all_.max(0))
    assert RidgeCV().fit(X[:30], Y[:30]).solver_ == "dual"  # p=30 >= n=30


def test_score_of_strongly_regularised_float32_fit():
    """At alpha = 1e9 the predictions vary by ~1e-7 of the intercept (50): below
    float32 resolution once added to it. The score must still see that variation."""
    X, Y = make_problem(48, 30, 4, dtype=np.float32)
    model = RidgeCV(alphas=[1e9]).fit(X[:40], Y[:40])
    Xz, Xz_test = zscore_like_sklearn(X[:40].astype(np.float64), X[40:].astype(np.float64))
    sk = Ridge(alpha=1e9).fit(Xz, Y[:40].astype(np.float64))
    np.testing.assert_allclose(model.score(X[40:], Y[40:]), corr_columns(sk.predict(Xz_test), Y[40:]), atol=1e-4)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(X=np.zeros(40)), "X must be 2-D"),
        (dict(Y=np.zeros(40)), "Y must be 2-D"),
        (dict(Y=np.zeros((39, 3))), "same number of rows"),
        (dict(cv=1), "cv must be between 2"),
        (dict(cv=41), "cv must be between 2"),
        (dict(alphas=[1.0, 0.0]), "alphas must be"),
        (dict(alphas=[-1.0]), "alphas must be"),
        (dict(alphas=[]), "alphas must be"),
        (dict(solver="cholesky"), "solver must be"),
        (dict(X_nan=True), "X has non-finite"),
        (dict(Y_nan=True), "Y has non-finite"),
    ],
)
def test_fit_rejects_bad_input(change, match):
    X, Y = make_problem(40, 10, 3)
    X = change.get("X", X)
    Y = change.get("Y", Y)
    if change.get("X_nan"):
        X[5, 2] = np.nan
    if change.get("Y_nan"):
        Y[3, 1] = np.inf
    params = {k: v for k, v in change.items() if k in ("cv", "alphas", "solver")}
    with pytest.raises(ValueError, match=match):
        RidgeCV(**params).fit(X, Y)


def test_predict_rejects_bad_input():
    X, Y = make_problem(40, 10, 3)
    with pytest.raises(RuntimeError, match="not fitted"):
        RidgeCV().predict(X)
    model = RidgeCV().fit(X, Y)
    with pytest.raises(ValueError, match="features"):
        model.predict(X[:, :9])
    with pytest.raises(ValueError, match="2-D"):
        model.predict(X[0])
    with pytest.raises(ValueError, match="same number of rows"):
        model.score(X, Y[:-1])


class RecordingMemmap(np.memmap):
    """A memory map that records the widest column block read from it."""

    widest = 0

    def __getitem__(self, key):
        if isinstance(key, tuple) and len(key) == 2 and isinstance(key[1], slice):
            start, stop, _ = key[1].indices(self.shape[1])
            RecordingMemmap.widest = max(RecordingMemmap.widest, stop - start)
        return super().__getitem__(key)


@pytest.mark.parametrize("alpha_per_voxel", [False, True])
def test_memmap_input_matches_in_memory(tmp_path, alpha_per_voxel):
    X, Y = make_problem(50, 300, 5, dtype=np.float32)
    np.save(tmp_path / "X.npy", X)
    np.save(tmp_path / "Y.npy", Y)
    X_map = np.load(tmp_path / "X.npy", mmap_mode="r").view(RecordingMemmap)
    Y_map = np.load(tmp_path / "Y.npy", mmap_mode="r")
    RecordingMemmap.widest = 0

    on_disk = RidgeCV(chunk_size=64, alpha_per_voxel=alpha_per_voxel).fit(X_map[:40], Y_map[:40])
    assert 0 < RecordingMemmap.widest <= 64  # never read whole
    assert on_disk.solver_ == "dual" and isinstance(on_disk.X_fit_, np.memmap)
    in_memory = RidgeCV(chunk_size=None, alpha_per_voxel=alpha_per_voxel).fit(X[:40], Y[:40])

    np.testing.assert_array_equal(on_disk.alpha_, in_memory.alpha_)
    np.testing.assert_allclose(on_disk.cv_scores_all_, in_memory.cv_scores_all_, rtol=0, atol=1e-5)
    widest_fit = RecordingMemmap.widest
    pred = on_disk.predict(X_map[40:])
    assert RecordingMemmap.widest == widest_fit  # prediction reads in chunks too
    assert rel_err(pred, in_memory.predict(X[40:])) < 1e-5
    assert rel_err(on_disk.coef_for([0, 4]), in_memory.coef_for([0, 4])) < 1e-5


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(5, 30),
    p=st.integers(1, 40),
    V=st.integers(1, 3),
    log_alpha=st.floats(-2, 3),
    solver=st.sampled_from(["primal", "dual"]),
    chunk_size=st.sampled_from([None, 3]),
    seed=st.integers(0, 2**32 - 1),
)
def test_solver_matches_closed_form_property(n, p, V, log_alpha, solver, chunk_size, seed):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, p)) * rng.uniform(0.1, 10, p) + rng.uniform(-10, 10, p)
    Y = rng.standard_normal((n, V)) + rng.uniform(-10, 10, V)
    alpha = 10.0**log_alpha
    model = RidgeCV(alphas=[alpha], cv=min(3, n), solver=solver, chunk_size=chunk_size).fit(X, Y)

    Xz = zscore_like_sklearn(X)[0]
    Xc, Yc = Xz - Xz.mean(0), Y - Y.mean(0)
    w = np.linalg.solve(Xc.T @ Xc + alpha * np.eye(p), Xc.T @ Yc)
    coef = model.coef_for(np.arange(V))
    np.testing.assert_allclose(coef, w, rtol=0, atol=1e-8 * max(np.abs(w).max(), 1e-12))
    np.testing.assert_allclose(model.predict(X), Xc @ w + Y.mean(0), rtol=0, atol=1e-8 * np.abs(Y).max())


@pytest.mark.parametrize("n", [50, 900, 1300])  # one, two and three row blocks of the symmetric update
def test_zscore_kernel_is_the_full_gram_matrix(n):
    """The block upper-triangle update plus mirroring equals Xz Xz^T, exactly symmetric."""
    X, _ = make_problem(n, 30, 1, seed=3)
    Xz = zscore_like_sklearn(X)[0]
    zk = zscore_kernel(X, chunk_size=7, dtype=torch.float64)
    K = zk.kernel.numpy()
    assert np.array_equal(K, K.T)
    assert rel_err(K, Xz @ Xz.T) < 1e-12
    np.testing.assert_allclose(zk.mean, X.mean(0), rtol=1e-12)
