"""Natural-image evaluation pieces: the closed-form linear probe."""
import numpy as np
import pytest


def test_ridge_probe_matches_scikit_learn():
    from sklearn.linear_model import RidgeClassifier
    from sklearn.metrics import balanced_accuracy_score

    from features.egomotion.natural_evaluate import balanced_accuracy, ridge_classifier

    rng = np.random.default_rng(2)
    x = rng.normal(size=(40, 300))
    y = (x[:, :5].sum(1) + rng.normal(size=40)) > 0
    xt = rng.normal(size=(200, 300))
    yt = (xt[:, :5].sum(1)) > 0
    ours = ridge_classifier(x, y, alpha=3.0)(xt)
    ref = RidgeClassifier(alpha=3.0).fit(x, y).predict(xt)
    np.testing.assert_array_equal(ours, ref)
    # the mean of two recalls k / n, both in float64: three roundings each way (<= 6 ulps apart)
    assert balanced_accuracy(yt, ours) == pytest.approx(balanced_accuracy_score(yt, ours), rel=8 * 2.0 ** -52)
