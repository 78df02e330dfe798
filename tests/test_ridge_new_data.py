"""New data is z-scored with training statistics and clipped to +-sqrt(n) (ridge module docstring)."""
import numpy as np
from sklearn.linear_model import Ridge
from sklearn.preprocessing import StandardScaler

from encoding import RidgeCV
from test_ridge import U64, fit_rtol, gamma64  # the float64 rounding bounds of the ridge tests


def _data(seed=0, n=60, p=30, v=3):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, p))
    Y = X[:, :5] @ rng.standard_normal((5, v)) + 0.5 * rng.standard_normal((n, v))
    return X, Y


def test_in_range_predictions_equal_sklearn():
    X, Y = _data()
    X_new = _data(seed=1)[0][:10]
    ours = RidgeCV(alphas=[10.0], cv=3).fit(X, Y)
    scaler = StandardScaler().fit(X)
    ref = Ridge(alpha=10.0).fit(scaler.transform(X), Y)
    # float64: the weights (ours and sklearn's) err by fit_rtol relative, a prediction by that times its
    # z-scores' norm, plus adding the intercept (u |pred|, each side)
    Z_new, pred = scaler.transform(X_new), ref.predict(scaler.transform(X_new))
    tol = 2 * fit_rtol(X, Y, 10.0, np.float64, ours.solver_)
    atol = tol * np.linalg.norm(Z_new, axis=1).max() * np.linalg.norm(ref.coef_) + 2 * U64 * np.abs(pred).max()
    np.testing.assert_allclose(ours.predict(X_new), pred, rtol=0, atol=atol)


def test_a_unit_nearly_dead_in_training_cannot_swamp_a_prediction():
    X, Y = _data()
    X[:, 7] = 0.0
    X[3, 7] = 1e-6  # fires once, faintly, in training: tiny scale_
    X_new = _data(seed=1)[0][:4]
    X_new[:, 7] = [0.0, 1.0, 0.0, 1.0]  # fires normally on new images
    model = RidgeCV(alphas=[10.0], cv=3, solver="dual").fit(X, Y)
    n = X.shape[0]
    z = (X_new - model.mean_) / model.scale_
    assert np.abs(z[1, 7]) > 1e4  # unclipped, this would dominate
    clipped = np.clip(z, -np.sqrt(n), np.sqrt(n))
    expected = clipped @ model.coef_for(np.arange(Y.shape[1])) + model.intercept_
    # float64, the same clip and weights, products in another order: (z Z_fit^T) d against z (Z_fit^T d),
    # each <= gamma(n + p) |z| |Z_fit|^T |d|, plus the intercept's addition
    Z_fit = (X - model.mean_) / model.scale_
    size = np.abs(clipped) @ np.abs(Z_fit).T @ np.abs(model.dual_coef_)
    atol = 2 * gamma64(n + X.shape[1] + 1) * size.max() + 2 * U64 * np.abs(expected).max()
    np.testing.assert_allclose(model.predict(X_new), expected, rtol=0, atol=atol)
    primal = RidgeCV(alphas=[10.0], cv=3, solver="primal").fit(X, Y)
    # the primal solve's weights: both solutions err by fit_rtol relative; then as above
    weights = np.linalg.norm(model.coef_for(np.arange(Y.shape[1])))
    tol = fit_rtol(X, Y, 10.0, np.float64, "dual") + fit_rtol(X, Y, 10.0, np.float64, "primal")
    atol += tol * np.linalg.norm(clipped, axis=1).max() * weights
    np.testing.assert_allclose(primal.predict(X_new), expected, rtol=0, atol=atol)
    # Bounded: no further from the training predictions' range than a training row could be.
    train_pred = model.predict(X)
    assert np.abs(model.predict(X_new)).max() < 10 * np.abs(train_pred).max()
