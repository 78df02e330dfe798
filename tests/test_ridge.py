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
from encoding.ridge import default_alphas, kfold_splits
from encoding.ridge.kernels import zscore_kernel

U64 = 2.0 ** -53
UNIT = {np.float64: U64, np.float32: 2.0 ** -24}  # unit roundoff


def gamma64(n: int) -> float:
    """Worst-case relative error of a float64 sum of n products, in any order (Higham, Thm 3.5)."""
    return n * U64 / (1 - n * U64)


def conditioning(X, Y, alpha, solver, splits=None) -> float:
    """kappa (1 + rho), worst split: how a ridge solve amplifies relative rounding of its inputs.

    kappa = (s_max + alpha) / (s_min + alpha) of the system the solver factors (matrix errors): the centred,
    z-scored n x n kernel (dual) or p x p Gram (primal), zero eigenvalues included (the eigenvectors of a
    zero eigenvalue are orthogonal to the data only to rounding, and alpha alone divides them);
    rho = || |Xc|^T |Yc| || / || Xc^T Yc ||, worst voxel: the right-hand side rounds against the sum of
    its terms' sizes, and a voxel the features barely explain is a small difference of large sums.
    """
    X, Y = np.asarray(X, dtype=np.float64), np.asarray(Y, dtype=np.float64).reshape(len(X), -1)
    sd = X.std(0)
    Xz = (X - X.mean(0))[:, sd > 0] / sd[sd > 0]
    worst = 0.0
    for rows in splits or [np.arange(len(X))]:
        Xc, Yc = Xz[rows] - Xz[rows].mean(0), Y[rows] - Y[rows].mean(0)
        s = np.clip(np.linalg.eigvalsh(Xc @ Xc.T if solver == "dual" else Xc.T @ Xc), 0, None)
        b = np.linalg.norm(Xc.T @ Yc, axis=0)
        rho = np.max(np.linalg.norm(np.abs(Xc).T @ np.abs(Yc), axis=0) / np.where(b > 0, b, np.inf))
        worst = max(worst, (s.max() + alpha) / (s.min() + alpha) * (1 + rho))
    return worst


def fit_rtol(X, Y, alpha, dtype, solver, splits=None) -> float:
    """Bound on the relative error of ridge weights or predictions computed in `dtype`, worst split.

    Rounding each z-score, centred target and product (a few u), the m = max(n, p) products summed per
    kernel or Gram entry (sqrt(m) u in practice, any order) and the documented sqrt(r) eps truncation of
    the alpha components (<= 2 sqrt(m) u) perturb the inputs by (3 sqrt(m) + 4) u relative, amplified by
    :func:`conditioning`.
    """
    return conditioning(X, Y, alpha, solver, splits) * (3 * np.sqrt(max(np.shape(X))) + 4) * UNIT[np.dtype(dtype).type]


def reference_r_error(ref: Ridge, X_test: np.ndarray) -> float:
    """How far rounding moves the r of sklearn's float64 predictions (the worst voxel).

    Each prediction (a p-term dot product, then + intercept ~50) errs by <= gamma(p) |X| |w| + u |pred|;
    r moves by <= 2 (largest error) / sd(predictions), which matters where alpha shrinks them to ~constant.
    """
    pred = ref.predict(X_test).reshape(len(X_test), -1)
    err = gamma64(X_test.shape[1]) * (np.abs(X_test) @ np.abs(ref.coef_.reshape(-1, X_test.shape[1]).T)) + U64 * np.abs(pred)
    return float(np.max(2 * err.max(0) / pred.std(0))) + gamma64(4 * len(X_test))  # + np.corrcoef's sums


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

    tol = fit_rtol(X_train, Y_train, alpha, dtype, solver) + fit_rtol(X_train, Y_train, alpha, np.float64, solver)  # ours + the float64 reference
    assert rel_err(model.coef_for(np.arange(V)), w) < tol
    assert rel_err(model.coef_for(np.arange(V)), sk.coef_.T) < tol
    assert rel_err(model.intercept_, sk.intercept_) < tol
    pred = model.predict(X_new)
    assert pred.dtype == dtype and pred.shape == (len(X_new), V)
    assert rel_err(pred, sk.predict(Xz_new)) < tol
    assert rel_err(model.coef_for([3, 0]), w[:, [3, 0]]) < tol
    coef = model.coef_for(np.arange(V))
    # the constant feature drops out: its z-scores are exactly 0 (dual: its weight is exactly 0); in the
    # primal, float64 eigh's backward error (~p u64 of the Gram) leaks into it, amplified by the solve
    assert np.abs(coef[1]).max() <= 2 * p * conditioning(X_train, Y_train, alpha, solver) * U64 * np.abs(coef).max()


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
    ref_error = np.zeros(len(alphas))
    folds = list(KFold(n_splits=5, shuffle=False).split(Xz))
    for train, test in folds:
        for i, alpha in enumerate(alphas):
            ref = Ridge(alpha=alpha, fit_intercept=True).fit(Xz[train], Y64[train])
            brute[i] += corr_columns(ref.predict(Xz[test]), Y64[test]) / 5
            ref_error[i] = max(ref_error[i], reference_r_error(ref, Xz[test]))

    # r moves by <= 2x the relative error of the predictions (ours), plus the reference's own
    trains = [train for train, _ in folds]
    tol = np.array([2 * fit_rtol(X, Y, a, dtype, solver, trains) for a in alphas]) + ref_error
    for i in range(len(alphas)):
        np.testing.assert_allclose(model.cv_scores_all_[i], brute[i], rtol=0, atol=tol[i])
    if alpha_per_voxel:
        best = brute.argmax(0)
        assert len(set(best)) > 1  # the problem does exercise per-voxel choice
        np.testing.assert_array_equal(model.alpha_, alphas[best])
    else:
        best = np.full(V, brute.mean(1).argmax())
        assert 0 < best[0] < len(alphas) - 1  # an interior optimum, not an edge of the grid
        assert isinstance(model.alpha_, float) and model.alpha_ == alphas[best[0]]
    np.testing.assert_allclose(model.cv_scores_, brute[best, np.arange(V)], rtol=0, atol=tol[best].max())

    # the refit on all rows at the chosen alpha(s)
    for v in range(V):
        sk = Ridge(alpha=alphas[best[v]], fit_intercept=True).fit(Xz, Y64[:, v])
        refit_tol = fit_rtol(X, Y[:, v], alphas[best[v]], dtype, solver) + fit_rtol(X, Y[:, v], alphas[best[v]], np.float64, solver)
        assert rel_err(model.predict(X)[:, v], sk.predict(Xz)) < refit_tol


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
    ref_error = np.zeros(len(model.alphas_))
    folds = list(KFold(n_splits=3).split(Xz))
    for train, test in folds:
        for i, alpha in enumerate(model.alphas_):
            ref = Ridge(alpha=alpha).fit(Xz[train], Y64[train])
            brute[i] += corr_columns(ref.predict(Xz[test]), Y64[test]) / 3
            ref_error[i] = max(ref_error[i], reference_r_error(ref, Xz[test]))
    trains = [train for train, _ in folds]
    for i, alpha in enumerate(model.alphas_):  # as in test_cv_matches_bruteforce_sklearn
        atol = 2 * fit_rtol(X, Y, alpha, dtype, model.solver_, trains) + ref_error[i]
        np.testing.assert_allclose(model.cv_scores_all_[i], brute[i], rtol=0, atol=atol)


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
    ref_error = np.zeros(len(alphas))
    for train, test in folds:
        for i, alpha in enumerate(alphas):
            ref = Ridge(alpha=alpha).fit(Xz[train], Y[train])
            brute[i] += corr_columns(ref.predict(Xz[test]), Y[test]) / 4
            ref_error[i] = max(ref_error[i], reference_r_error(ref, Xz[test]))
    trains = [train for train, _ in folds]
    for i, alpha in enumerate(alphas):  # float64: as in test_cv_matches_bruteforce_sklearn
        atol = 2 * fit_rtol(X, Y, alpha, np.float64, model.solver_, trains) + ref_error[i]
        np.testing.assert_allclose(model.cv_scores_all_[i], brute[i], rtol=0, atol=atol)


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
    # score takes the same float32 products before the intercept is added; predict's addition rounds
    # each value (<= u |pred|), which moves r by <= 2 u rms(pred) / sd(pred)
    atol = float(np.max(2 * UNIT[np.float32] * np.sqrt((pred.astype(np.float64) ** 2).mean(0)) / pred.std(0)))
    np.testing.assert_allclose(model.score(X[240:], Y[240:]), corr_columns(pred, Y[240:]), rtol=0, atol=atol)
    assert model.coef_for([2]).shape == (30, 1)

    per_voxel = RidgeCV(alpha_per_voxel=True, solver="dual").fit(X[:240], Y[:240])
    assert isinstance(per_voxel.alpha_, np.ndarray) and per_voxel.alpha_.shape == (4,)
    assert per_voxel.solver_ == "dual" and set(per_voxel.alpha_) <= set(per_voxel.alphas_)
    np.testing.assert_allclose(per_voxel.cv_scores_, per_voxel.cv_scores_all_.max(0), rtol=0, atol=0)  # the same doubles
    assert RidgeCV().fit(X[:30], Y[:30]).solver_ == "dual"  # p=30 >= n=30


def test_score_of_strongly_regularised_float32_fit():
    """At alpha = 1e9 the predictions vary by ~1e-7 of the intercept (50): below
    float32 resolution once added to it. The score must still see that variation."""
    X, Y = make_problem(48, 30, 4, dtype=np.float32)
    model = RidgeCV(alphas=[1e9]).fit(X[:40], Y[:40])
    Xz, Xz_test = zscore_like_sklearn(X[:40].astype(np.float64), X[40:].astype(np.float64))
    sk = Ridge(alpha=1e9).fit(Xz, Y[:40].astype(np.float64))
    # r moves by <= 2x our predictions' relative error (well conditioned at this alpha), plus the reference's
    # own (its predictions are ~50 + 1e-5 variations)
    atol = 2 * fit_rtol(X[:40], Y[:40], 1e9, np.float32, model.solver_) + reference_r_error(sk, Xz_test)
    np.testing.assert_allclose(model.score(X[40:], Y[40:]), corr_columns(sk.predict(Xz_test), Y[40:]), rtol=0, atol=atol)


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
    # Both float32: the kernel summed in blocks of 64 columns or in one product, so each errs by our
    # bound and they differ by up to twice it (r: twice again), at each alpha
    folds = [train for train, _ in kfold_splits(40, 5)]
    for i, alpha in enumerate(in_memory.alphas_):
        atol = 2 * 2 * fit_rtol(X[:40], Y[:40], alpha, np.float32, "dual", folds)
        np.testing.assert_allclose(on_disk.cv_scores_all_[i], in_memory.cv_scores_all_[i], rtol=0, atol=atol)
    widest_fit = RecordingMemmap.widest
    pred = on_disk.predict(X_map[40:])
    assert RecordingMemmap.widest == widest_fit  # prediction reads in chunks too
    refit_tol = 2 * max(fit_rtol(X[:40], Y[:40], a, np.float32, "dual") for a in np.atleast_1d(in_memory.alpha_))
    assert rel_err(pred, in_memory.predict(X[40:])) < refit_tol
    assert rel_err(on_disk.coef_for([0, 4]), in_memory.coef_for([0, 4])) < refit_tol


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
    # float64, ours and np.linalg.solve's: each element errs by at most the normwise bound times ||w||;
    # a prediction by its row's norm times that, plus adding the mean (<= 2 u64 |Y|)
    tol = 2 * fit_rtol(X, Y, alpha, np.float64, solver) * np.linalg.norm(w)
    np.testing.assert_allclose(coef, w, rtol=0, atol=max(tol, 1e-300))
    np.testing.assert_allclose(model.predict(X), Xc @ w + Y.mean(0), rtol=0,
                               atol=tol * np.linalg.norm(Xc, axis=1).max() + 4 * U64 * np.abs(Y).max())


@pytest.mark.parametrize("n", [50, 900, 1300])  # one, two and three row blocks of the symmetric update
def test_zscore_kernel_is_the_full_gram_matrix(n):
    """The block upper-triangle update plus mirroring equals Xz Xz^T, exactly symmetric."""
    X, _ = make_problem(n, 30, 1, seed=3)
    Xz = zscore_like_sklearn(X)[0]
    zk = zscore_kernel(X, chunk_size=7, dtype=torch.float64)
    K = zk.kernel.numpy()
    assert np.array_equal(K, K.T)
    # float64 both ways: each entry a 30-term sum of z-score products, each z-score a few roundings
    # (<= gamma(30 + 8) |Xz| |Xz|^T, twice); the means are n-term sums (<= gamma(n) mean|x|, twice)
    abs_gram = np.abs(Xz) @ np.abs(Xz).T
    assert rel_err(K, Xz @ Xz.T) < 2 * gamma64(38) * np.linalg.norm(abs_gram) / np.linalg.norm(Xz @ Xz.T)
    np.testing.assert_allclose(zk.mean, X.mean(0), rtol=0, atol=2 * gamma64(n) * np.abs(X).mean(0).max())
