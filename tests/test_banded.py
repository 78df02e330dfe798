"""encoding.ridge.banded against closed forms, scikit-learn and brute-force cross-validation."""
from __future__ import annotations

import numpy as np
import pytest
from sklearn.linear_model import Ridge
from sklearn.metrics import r2_score
from sklearn.utils.estimator_checks import parametrize_with_checks

from encoding.ridge import BandedRidgeCV, dirichlet_candidates
from encoding.ridge import kfold_splits
from encoding.stats import pearson_r

# float64 throughout. The systems solved here have condition numbers (s_max + alpha) / alpha below 1e4
# (alphas >= 1, kernels of 60 rows x 30 z-scored features: s_max <= n p = 1.8e3), and every entry is a sum of
# <= 100 products: a relative error <= 1e4 * 100 * 2**-53 ~ 1e-10 on both sides. TOL leaves a factor 10.
TOL = 1e-9


def zscore(train, *others):
    mean, sd = train.mean(0), train.std(0)
    sd = np.where(sd > 0, sd, 1.0)
    return [(a - mean) / sd for a in (train, *others)]


def make_spaces(n=60, sizes=(12, 30, 5), V=4, seed=0):
    rng = np.random.default_rng(seed)
    spaces = [rng.standard_normal((n, p)) * rng.uniform(0.5, 3, p) + rng.uniform(-2, 2, p) for p in sizes]
    Y = sum(X @ rng.standard_normal((X.shape[1], V)) * w for X, w in zip(spaces, (1.0, 0.2, 0.5)))
    return spaces, Y + rng.standard_normal((n, V)) + 5.0


def scaled_concatenation(spaces_train, spaces_new, gamma):
    """[sqrt(g_1) Z_1, ..., sqrt(g_S) Z_S]: penalty alpha on it is penalty alpha / g_i on space i."""
    parts = [zscore(tr, new) for tr, new in zip(spaces_train, spaces_new)]
    train = np.hstack([np.sqrt(g) * z for g, (z, _) in zip(gamma, parts)])
    new = [np.sqrt(g) * z for g, (_, z) in zip(gamma, parts)]
    return train, new


@pytest.mark.parametrize("gamma", [(1 / 3, 1 / 3, 1 / 3), (0.7, 0.05, 0.25), (0.0, 1.0, 0.0)])
def test_fixed_weights_equal_ridge_on_the_scaled_concatenation(gamma):
    spaces, Y = make_spaces()
    train, test = slice(0, 50), slice(50, 60)
    alpha = 30.0
    model = BandedRidgeCV(n_iter=np.array([gamma]), alphas=[alpha], cv=3, calibrate=False).fit(
        [X[train] for X in spaces], Y[train])
    Zs, Zs_new = scaled_concatenation([X[train] for X in spaces], [X[test] for X in spaces], gamma)
    Yc = Y[train] - Y[train].mean(0)
    w = np.linalg.solve(Zs.T @ Zs + alpha * np.eye(Zs.shape[1]), Zs.T @ Yc)
    edges = np.cumsum([0] + [X.shape[1] for X in spaces])
    parts = np.stack([Zs_new[i] @ w[edges[i]:edges[i + 1]] for i in range(len(spaces))])
    split = model.predict([X[test] for X in spaces], split=True)
    scale = np.abs(parts).max()
    np.testing.assert_allclose(split, parts, rtol=0, atol=TOL * scale)
    np.testing.assert_allclose(model.predict([X[test] for X in spaces]), parts.sum(0) + Y[train].mean(0),
                               rtol=0, atol=TOL * np.abs(Y).max())
    # and scikit-learn's Ridge on the same matrix
    sk = Ridge(alpha=alpha).fit(Zs, Y[train])
    np.testing.assert_allclose(model.predict([X[test] for X in spaces]), sk.predict(np.hstack(Zs_new)),
                               rtol=0, atol=TOL * np.abs(Y).max())
    with np.errstate(divide="ignore"):
        np.testing.assert_array_equal(model.deltas_, np.log(np.array(gamma))[:, None] - np.log(alpha) + 0 * Y[0])


def held_out_score(scoring, y, pred):
    """scikit-learn's metric on one fold: r, or R^2 of the prediction with its held-out mean removed (both sides
    centred over the fold's held-out rows, as the CV scores are defined); 0 for a constant column."""
    if scoring == "r":
        return np.nan_to_num(pearson_r(y, pred), nan=0.0)
    yc, pc = y - y.mean(0), pred - pred.mean(0)
    return r2_score(yc, pc, multioutput="raw_values")


@pytest.mark.parametrize("scoring", ["r2", "r"])
def test_cv_scores_match_bruteforce_sklearn(scoring):
    spaces, Y = make_spaces(seed=1)
    alphas = [1.0, 10.0, 100.0, 1000.0]
    candidates = dirichlet_candidates(5, 3, random_state=3)
    model = BandedRidgeCV(n_iter=candidates, alphas=alphas, cv=4, scoring=scoring).fit(spaces, Y)
    folds = kfold_splits(len(Y), 4)
    brute = np.zeros((len(candidates), len(alphas), Y.shape[1]))
    for c, gamma in enumerate(candidates):
        Zs = np.hstack([np.sqrt(g) * zscore(X)[0] for g, X in zip(gamma, spaces)])  # z-scored on all training rows
        for train, test in folds:
            for a, alpha in enumerate(alphas):  # sklearn centres on the fold's rows, as ours
                pred = Ridge(alpha=alpha).fit(Zs[train], Y[train]).predict(Zs[test])
                brute[c, a] += held_out_score(scoring, Y[test], pred) / len(folds)
    # r or R^2 of well-conditioned float64 fits (see TOL), relative error ~1e-10: the scores move by as much
    np.testing.assert_allclose(model.cv_scores_all_, brute.max(1), rtol=0, atol=TOL)
    best = model.best_candidate_
    V = Y.shape[1]
    assert np.all(model.cv_scores_all_[best, np.arange(V)] >= model.cv_scores_all_.max(0) - 1e-6)
    np.testing.assert_array_equal(model.cv_scores_, model.cv_scores_all_[best, np.arange(V)])
    chosen_alpha = np.asarray(alphas)[brute[best, :, np.arange(V)].argmax(1)]
    np.testing.assert_array_equal(model.best_alphas_, chosen_alpha)
    np.testing.assert_allclose(model.deltas_, np.log(candidates[best].T) - np.log(chosen_alpha), rtol=0, atol=0)
    assert model.deltas_.shape == (3, V) and model.weights_.shape == (3, V)


def test_calibration_is_the_held_out_slope_of_the_choice_made_without_the_fold():
    """cv_slopes_, by brute force with sklearn's Ridge: for each fold k, the candidate and alpha of the best mean
    R^2 over the other folds; the slope of fold k's responses on that choice's fold-k predictions, pooled over k.
    The predictions are the uncalibrated ones times that slope clipped to [0, 1]."""
    spaces, Y = make_spaces(seed=5, V=6)
    rng = np.random.default_rng(5)
    Y = Y + 8 * rng.standard_normal(Y.shape) * np.array([0, 0.5, 1, 2, 4, 8])  # from clean to pure noise
    train, test = slice(0, 48), slice(48, 60)
    alphas = [1.0, 10.0, 100.0, 1000.0]
    candidates = dirichlet_candidates(6, 3, random_state=1)
    kw = dict(n_iter=candidates, alphas=alphas, cv=4)
    model = BandedRidgeCV(**kw).fit([X[train] for X in spaces], Y[train])
    raw = BandedRidgeCV(**kw, calibrate=False).fit([X[train] for X in spaces], Y[train])
    np.testing.assert_array_equal(raw.best_candidate_, model.best_candidate_)
    V, folds, Yt = Y.shape[1], kfold_splits(48, 4), Y[train]
    score, cross, pp = (np.zeros((4, len(candidates), len(alphas), V)) for _ in range(3))
    for c, gamma in enumerate(candidates):
        Zs = np.hstack([np.sqrt(g) * zscore(X[train])[0] for g, X in zip(gamma, spaces)])
        for k, (tr, te) in enumerate(folds):
            for a, alpha in enumerate(alphas):
                pred = Ridge(alpha=alpha).fit(Zs[tr], Yt[tr]).predict(Zs[te])
                y, p = Yt[te] - Yt[te].mean(0), pred - pred.mean(0)
                score[k, c, a] = held_out_score("r2", Yt[te], pred)
                cross[k, c, a], pp[k, c, a] = (p * y).sum(0), (p * p).sum(0)
    sum_cross, sum_pp = np.zeros(V), np.zeros(V)
    for k in range(4):
        rest = np.delete(score, k, axis=0).mean(0).reshape(-1, V)  # (candidates x alphas, V)
        chosen = rest.argmax(0)
        sum_cross += cross[k].reshape(-1, V)[chosen, np.arange(V)]
        sum_pp += pp[k].reshape(-1, V)[chosen, np.arange(V)]
    np.testing.assert_allclose(model.cv_slopes_, sum_cross / sum_pp, rtol=1e-8, atol=TOL)
    assert (model.cv_slopes_[:2] > 0.5).all() and model.cv_slopes_.min() < 0.5  # the set spans the clip
    np.testing.assert_array_equal(model.calibration_, np.clip(model.cv_slopes_, 0, 1))
    np.testing.assert_array_equal(raw.calibration_, np.ones(V))
    new = [X[test] for X in spaces]
    np.testing.assert_allclose(model.predict(new, split=True), raw.predict(new, split=True) * model.calibration_,
                               rtol=0, atol=TOL * np.abs(raw.predict(new, split=True)).max())


def test_split_sums_to_joint_and_input_forms_agree(tmp_path):
    spaces, Y = make_spaces(seed=2)
    train, test = slice(0, 48), slice(48, 60)
    kw = dict(n_iter=6, alphas=[1.0, 10.0, 100.0], cv=3)
    as_list = BandedRidgeCV(**kw).fit([X[train] for X in spaces], Y[train])
    split = as_list.predict([X[test] for X in spaces], split=True)
    joint = as_list.predict([X[test] for X in spaces])
    assert split.shape == (3, 12, 4)
    np.testing.assert_allclose(split.sum(0) + as_list.intercept_, joint, rtol=0, atol=TOL * np.abs(joint).max())

    names = ["gabor", "conv4", "categories"]
    maps = {}
    for name, X in zip(names, spaces):
        np.save(tmp_path / f"{name}.npy", X)
        maps[name] = np.load(tmp_path / f"{name}.npy", mmap_mode="r")
    as_store = BandedRidgeCV(**kw, chunk_size=7).fit({k: m[train] for k, m in maps.items()}, Y[train])
    assert as_store.spaces_ == names
    np.testing.assert_array_equal(as_store.best_candidate_, as_list.best_candidate_)
    np.testing.assert_allclose(as_store.predict({k: m[test] for k, m in maps.items()}), joint, rtol=0,
                               atol=TOL * np.abs(joint).max())

    groups = np.repeat(["a", "b", "c"], [X.shape[1] for X in spaces])
    as_groups = BandedRidgeCV(**kw, groups=groups).fit(np.hstack(spaces)[train], Y[train])
    assert as_groups.spaces_ == ["a", "b", "c"] and as_groups.n_features_in_ == 47
    np.testing.assert_allclose(as_groups.predict(np.hstack(spaces)[test]), joint, rtol=0, atol=TOL * np.abs(joint).max())
    with pytest.raises(ValueError, match="spaces"):
        as_store.predict({"gabor": maps["gabor"][test]})


def test_weights_go_to_the_space_that_drives_the_voxel():
    rng = np.random.default_rng(4)
    n = 120
    A, B = rng.standard_normal((n, 10)), rng.standard_normal((n, 40))
    Y = np.column_stack([A @ rng.standard_normal(10), B @ rng.standard_normal(40)]) + 0.3 * rng.standard_normal((n, 2))
    candidates = np.array([[0.5, 0.5], [0.98, 0.02], [0.02, 0.98]])
    model = BandedRidgeCV(n_iter=candidates, cv=5).fit({"A": A, "B": B}, Y)
    np.testing.assert_array_equal(model.best_candidate_, [1, 2])


def test_bad_input():
    spaces, Y = make_spaces()
    with pytest.raises(ValueError, match="n_iter must be"):
        BandedRidgeCV(n_iter=np.ones((2, 2))).fit(spaces, Y)
    with pytest.raises(ValueError, match="candidate weights"):
        BandedRidgeCV(n_iter=np.array([[1.0, -1.0, 1.0]])).fit(spaces, Y)
    with pytest.raises(ValueError, match="same number of rows"):
        BandedRidgeCV().fit([spaces[0], spaces[1][:-1]], Y)
    with pytest.raises(ValueError, match="groups"):
        BandedRidgeCV(groups=[0, 1]).fit(spaces[0], Y)


@parametrize_with_checks([BandedRidgeCV(n_iter=3, alphas=[0.1, 1.0, 10.0], cv=3)])
def test_sklearn_estimator_checks(estimator, check):
    # every check applies (multi-target only, as RidgeCV: the checks give 2-D targets)
    check(estimator)
