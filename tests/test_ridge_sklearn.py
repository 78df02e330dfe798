"""RidgeCV is a scikit-learn estimator: the estimator checks, clone, Pipeline, cross_val_predict."""
from __future__ import annotations

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.model_selection import GridSearchCV, KFold, cross_val_predict
from sklearn.pipeline import Pipeline
from sklearn.utils.estimator_checks import parametrize_with_checks

from encoding import RidgeCV
from encoding.ridge import NotFittedError


# Every check applies: RidgeCV is multi-target only (tags: single_output=False), so the checks
# give it 2-D targets; none is skipped by us (pandas-only checks skip themselves without pandas).
@parametrize_with_checks([RidgeCV(alphas=[0.1, 1.0, 10.0], cv=3)])
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


def make(n=60, p=8, V=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, p))
    Y = X @ rng.standard_normal((p, V)) + 0.5 * rng.standard_normal((n, V))
    return X, Y


def test_pipeline_clone_and_cross_val_predict():
    X, Y = make()
    pipe = Pipeline([("ridge", RidgeCV(alphas=[1.0, 10.0, 100.0], cv=3))])
    copy = clone(pipe)
    assert copy.get_params()["ridge__cv"] == 3 and not hasattr(copy.named_steps["ridge"], "alpha_")
    copy.set_params(ridge__alpha_per_voxel=True)
    assert copy.named_steps["ridge"].alpha_per_voxel is True and pipe.named_steps["ridge"].alpha_per_voxel is False

    folds = list(KFold(4).split(X))
    pred = cross_val_predict(pipe, X, Y, cv=folds)
    assert pred.shape == Y.shape
    for train, test in folds:  # each held-out block is the prediction of a fresh fit on the rest, exactly
        own = RidgeCV(alphas=[1.0, 10.0, 100.0], cv=3).fit(X[train], Y[train]).predict(X[test])
        np.testing.assert_array_equal(pred[test], own)


def test_grid_search_with_a_scoring():
    """score keeps the package's per-voxel r (V,); a search over RidgeCV's parameters names its scoring."""
    X, Y = make()
    search = GridSearchCV(RidgeCV(cv=3), {"alpha_per_voxel": [False, True]}, scoring="r2", cv=3).fit(X, Y)
    assert search.best_params_["alpha_per_voxel"] in (False, True)
    assert RidgeCV(cv=3).fit(X, Y).score(X, Y).shape == (3,)


def test_not_fitted_error_is_both_kinds():
    X, _ = make()
    with pytest.raises(NotFittedError):
        RidgeCV().predict(X)
    assert issubclass(NotFittedError, RuntimeError) and issubclass(NotFittedError, ValueError)


def test_n_features_in_and_parameters_untouched_by_fit():
    X, Y = make()
    model = RidgeCV(alphas=[1.0, 10.0], cv=3)
    before = model.get_params()
    model.fit(X, Y)
    assert model.n_features_in_ == 8
    assert model.get_params() == before
    with pytest.raises(ValueError, match="X has 7 features, but RidgeCV is expecting 8"):
        model.predict(X[:, :7])
