"""The CV score that chooses the penalties (``scoring="r"|"r2"``) and the tie rule, against scikit-learn."""
from __future__ import annotations

import numpy as np
import pytest
from sklearn.linear_model import Ridge
from sklearn.metrics import r2_score
from sklearn.model_selection import KFold

from encoding.ridge import BandedRidgeCV, RidgeCV
from encoding.ridge.scores import most_regularised, select_alphas
from encoding.stats import pearson_r

# float64, condition numbers (s_max + alpha) / alpha <= 1 + n p / 1 ~ 4e3 for the grid below, sums of <= 80
# products: relative errors ~ 4e3 * 80 * 2**-53 ~ 4e-11 on either side; a factor 10 over that.
TOL = 1e-9
ALPHAS = np.logspace(0, 5, 11)


def problem(n=80, p=50, V=6, seed=0):
    """Weak signals in noise: r and R^2 pick different alphas (r cannot see the predictions' scale)."""
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, p)) * rng.uniform(0.5, 2, p) + 3.0
    Y = X @ rng.standard_normal((p, V)) * rng.uniform(0.02, 0.3, V) + rng.standard_normal((n, V)) + 1.0
    return X, Y


def brute_scores(X, Y, alphas, scoring):
    """(A, V) fold-mean held-out score of scikit-learn's Ridge on X z-scored with all training rows."""
    Xz = (X - X.mean(0)) / X.std(0)
    out = np.zeros((len(alphas), Y.shape[1]))
    for train, test in KFold(5).split(Xz):
        for a, alpha in enumerate(alphas):
            pred = Ridge(alpha=alpha).fit(Xz[train], Y[train]).predict(Xz[test])
            y = Y[test]
            if scoring == "r":
                out[a] += pearson_r(y, pred) / 5
            else:  # R^2 of the mean-corrected prediction (the definition in encoding.ridge.cv_scores)
                out[a] += r2_score(y - y.mean(0), pred - pred.mean(0), multioutput="raw_values") / 5
    return out


@pytest.mark.parametrize("solver", ["primal", "dual"])
@pytest.mark.parametrize("scoring", ["r2", "r"])
def test_ridgecv_scores_and_choice_match_sklearn(scoring, solver):
    X, Y = problem()
    model = RidgeCV(alphas=ALPHAS, alpha_per_voxel=True, scoring=scoring, solver=solver).fit(X, Y)
    brute = brute_scores(X, Y, ALPHAS, scoring)
    np.testing.assert_allclose(model.cv_scores_all_, brute, rtol=0, atol=TOL)
    np.testing.assert_array_equal(model.alpha_, ALPHAS[brute.argmax(0)])
    shared = RidgeCV(alphas=ALPHAS, scoring=scoring, solver=solver).fit(X, Y)
    assert shared.alpha_ == ALPHAS[brute.mean(1).argmax()]


def weak_voxels(seed: int, n=80, p=50, V=60, n_new=4000):
    """``problem``'s kind of data with weaker signals (weights sd 0.02-0.12 per voxel, unit noise), and the same
    model's noise-free responses on ``n_new`` new images: the population each fit is judged on."""
    rng = np.random.default_rng(seed)
    scale = rng.uniform(0.5, 2, p)
    W = rng.standard_normal((p, V)) * rng.uniform(0.02, 0.12, V)
    X = rng.standard_normal((n, p)) * scale + 3.0
    X_new = rng.standard_normal((n_new, p)) * scale + 3.0
    return X, X @ W + rng.standard_normal((n, V)) + 1.0, X_new, X_new @ W


def expected_r2(signal: np.ndarray, pred: np.ndarray, noise_var: float = 1.0) -> np.ndarray:
    """Per voxel, the held-out R^2 a fit has in expectation over new noise: responses ``signal + e``, ``e`` of the
    generator's known variance, so no test noise is drawn (mean-corrected, as the test set's R^2 is)."""
    s, q = signal - signal.mean(0), pred - pred.mean(0)
    return 1 - (((s - q) ** 2).mean(0) + noise_var) / (s.var(0) + noise_var)


def held_out_slope(signal: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Per voxel, the least-squares slope of the noise-free responses on the prediction."""
    s, q = signal - signal.mean(0), pred - pred.mean(0)
    return (s * q).mean(0) / (q * q).mean(0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_r2_sees_the_scale_r_does_not(seed):
    """Weak voxels: the alphas chosen by CV R^2 predict new data better than those chosen by r, which cannot see
    that its least-shrunk near-ties spread the predictions too wide. Judged on new images of the same model (its
    expected R^2 over new noise), not on the CV score that made the choice; the paired difference over 60
    independent voxels must exceed 3 of its standard errors, at each of three seeds; and the R^2 choice's
    predictions have the better scale."""
    X, Y, X_new, signal = weak_voxels(seed)
    by_r = RidgeCV(alphas=ALPHAS, alpha_per_voxel=True, scoring="r").fit(X, Y)
    by_r2 = RidgeCV(alphas=ALPHAS, alpha_per_voxel=True, scoring="r2").fit(X, Y)
    gain = expected_r2(signal, by_r2.predict(X_new)) - expected_r2(signal, by_r.predict(X_new))
    assert gain.mean() > 3 * gain.std(ddof=1) / np.sqrt(gain.size)
    # the scale itself: on the new images the slope of the signal on the prediction (1: the right spread) is
    # nearer 1, in log, for the R^2 choice (paired over voxels, 2 standard errors)
    miss = [np.abs(np.log(np.clip(held_out_slope(signal, m.predict(X_new)), 1e-3, None))) for m in (by_r, by_r2)]
    nearer = miss[0] - miss[1]
    assert nearer.mean() > 2 * nearer.std(ddof=1) / np.sqrt(nearer.size)


def test_ties_go_to_the_more_regularised_choice():
    scores = np.array([[0.5, 0.2], [0.5, 0.3], [0.4, 0.3 - 1e-9]])
    alphas = np.array([1.0, 10.0, 100.0])
    # exact ties and ties within tol go to the larger alpha; a real difference wins
    np.testing.assert_array_equal(select_alphas(scores, alphas, per_voxel=True).index, [1, 1])
    np.testing.assert_array_equal(select_alphas(scores, alphas, per_voxel=True, tol=1e-8).index, [1, 2])
    np.testing.assert_array_equal(most_regularised(scores, np.array([[3.0, 1.0], [2.0, 5.0], [1.0, 0.0]]), 0.0), [1, 1])


def test_flat_tail_of_r_takes_the_largest_alpha():
    """Alphas far above the kernel's eigenvalues (s <= n p = 4e3 here) all give predictions proportional to K y: the
    same r to within float32 rounding. The tie rule then takes the largest alpha, for every voxel."""
    X, Y = problem()
    model = RidgeCV(alphas=[1e12, 1e13, 1e14], alpha_per_voxel=True, scoring="r").fit(X.astype(np.float32),
                                                                                       Y.astype(np.float32))
    np.testing.assert_array_equal(model.alpha_, 1e14)


def test_banded_choice_is_the_best_candidate_or_a_tie_of_it():
    """A zero space adds nothing: (1, 0) and (1, 1) on (X, zeros) are the same model at every alpha, tied; (0, 1)
    predicts nothing (CV R^2 0, zero degrees of freedom): chosen exactly where X's best CV R^2 is negative. Every
    voxel's choice is within the tie tolerance of its best."""
    X, Y = problem()
    candidates = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0]])
    model = BandedRidgeCV(n_iter=candidates, alphas=ALPHAS, cv=5).fit([X, np.zeros_like(X[:, :3])], Y)
    useful = model.cv_scores_all_[1:].max(0) > 0
    assert useful.any() and not useful.all()  # the problem exercises both
    np.testing.assert_array_equal(model.best_candidate_ == 0, ~useful)
    np.testing.assert_array_equal(model.cv_scores_all_[0], 0.0)
    np.testing.assert_allclose(model.cv_scores_all_[1], model.cv_scores_all_[2], rtol=0, atol=1e-12)
    assert np.all(model.cv_scores_ >= model.cv_scores_all_.max(0) - np.finfo(np.float64).eps)
