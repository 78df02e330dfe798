"""Variance partitioning recovers known shares: synthetic voxels driven by a known mixture of two spaces."""
from __future__ import annotations

import numpy as np
import pytest

from encoding.partition import product_partition, r2, set_partition
from encoding.ridge import BandedRidgeCV, RidgeCV
from synthetic_fmri.generator import Design, simulate_study

from mixture_study import N_TRAIN, mixture_study as _mixture_study  # noqa: E402  (tests/mixture_study.py)


def mixture_study(seed=1):
    m = _mixture_study(seed)
    return m.study, m.spaces["gabor"], m.spaces["conv1"]


def test_generator_records_the_mixture():
    study, _, _ = mixture_study()
    share = np.asarray(study.truth["mixture_share"], dtype=np.float64)
    assert np.all((share >= 0.1) & (share <= 0.9))
    assert set(study.truth["space"]) == {"gabor+conv1"}
    with pytest.raises(ValueError, match="mixture_spaces"):
        simulate_study({"gabor": np.zeros((10, 3)), "conv1": np.zeros((10, 3))}, np.zeros((6, 8, 8, 3), np.uint8),
                       np.zeros((4, 8, 8, 3), np.uint8), Design(n_train=6, n_test=4, mixture_share=0.5))


def test_partition_recovers_the_true_shares():
    """Tolerance. The true parts s_a, s_b are independent, but over 200 test images their sample correlation
    has sd 1/sqrt(200) = 0.07; the product measure splits the cross term 2 sqrt(w(1-w)) corr evenly, moving
    a voxel's share by sd <= 0.5 * 0.07 = 0.035 (more from the finite training set and test noise, SNR 2-3 with
    10 repeats: small). So: mean |error| <= 0.05 and every voxel within 0.15 (> 4 sd)."""
    study, A, B = mixture_study()
    w = np.asarray(study.truth["mixture_share"], dtype=np.float64)
    Y_train, Y_test = study.responses_train.mean(0), study.responses_test.mean(0)
    train = {"gabor": A[:N_TRAIN], "conv1": B[:N_TRAIN]}
    test = {"gabor": A[N_TRAIN:], "conv1": B[N_TRAIN:]}
    model = BandedRidgeCV(n_iter=10, cv=5).fit(train, Y_train)
    prod = product_partition(model.spaces_, Y_test, model.predict(test, split=True))
    share = prod.unique[0] / prod.unique.sum(0)
    assert np.abs(share - w).mean() <= 0.05 and np.abs(share - w).max() <= 0.15
    np.testing.assert_allclose(prod.unique.sum(0), prod.joint, rtol=0, atol=1e-9)

    # The set-theoretic partition: sub-models on each space alone, chosen as the joint model (per-voxel alpha, R^2)
    fits = {name: RidgeCV(alpha_per_voxel=True, scoring="r2").fit(X[:N_TRAIN], Y_train) for name, X in
            (("gabor", A), ("conv1", B))}
    r_a, r_b = (r2(Y_test, fits[k].predict(X[N_TRAIN:])) for k, X in (("gabor", A), ("conv1", B)))
    sets = set_partition(["gabor", "conv1"], {frozenset(["gabor"]): r_a, frozenset(["conv1"]): r_b,
                                              frozenset(["gabor", "conv1"]): prod.joint})
    share_set = sets.unique[0] / sets.unique.sum(0)
    assert np.abs(share_set - w).mean() <= 0.05 and np.abs(share_set - w).max() <= 0.15


def expected_ols_shared(study, p_a: int, p_b: int) -> np.ndarray:
    """E[R2(A) + R2(B) - R2(AB)] per voxel for OLS sub-models on independent Gaussian spaces of p_a and p_b features.

    A model on p features of n training rows, whose targets carry variance tau^2 it cannot explain, loses
    tau^2 p / (n - p - 2) of held-out mean squared error to estimation (Gaussian design, centred; the intercept's
    error is removed with the prediction's mean). A alone cannot explain the noise of the training mean (sigma^2) nor
    B's signal ((1 - w) var_s), and vice versa; the joint model only sigma^2. On the test set the signal terms cancel
    in expectation (2 s_a.s_b / y.y, mean 0), so E[shared] = -(pen_A + pen_B - pen_AB) / var(y_test): negative, a
    property of refitting on finite data, not of over-fitting.
    """
    R = study.responses_train
    w = np.asarray(study.truth["mixture_share"], dtype=np.float64)
    n = R.shape[1]
    noise = R.var(0, ddof=1).mean(0) / R.shape[0]  # variance of the repeat-averaged training responses' noise
    var_s = R.mean(0).var(0) - noise

    def penalty(tau2, p):
        return tau2 * p / (n - p - 2)

    loss = penalty(noise + (1 - w) * var_s, p_a) + penalty(noise + w * var_s, p_b) - penalty(noise, p_a + p_b)
    return -loss / study.responses_test.mean(0).var(0)


def test_shared_variance_of_independent_spaces_is_the_finite_sample_bound():
    """Independent spaces share nothing, yet sub-models refitted without a space carry its signal as noise and
    estimate worse: the set partition's shared variance is negative by the estimation loss of
    :func:`expected_ols_shared`. OLS sub-models match it within 3 standard errors of the mean over voxels (voxels have
    independent weights: independent errors); ridge sub-models chosen by R^2, as ``p2v fit --partition set`` fits them,
    lose less to estimation, so their mean lies between that bound and 0 (measured at seeds 1-3: OLS -0.168 / -0.157
    / -0.148 against -0.147 / -0.151 / -0.145 derived, standard errors 0.009-0.012; R^2-chosen ridge -0.108 / -0.106
    / -0.106, standard errors 0.008-0.009; r-chosen ridge -0.132 / -0.130 / -0.126)."""
    study, A, B = mixture_study()
    Y_train, Y_test = study.responses_train.mean(0), study.responses_test.mean(0)

    def held_out_r2(X, **kw):
        return r2(Y_test, RidgeCV(**kw).fit(X[:N_TRAIN], Y_train).predict(X[N_TRAIN:]))

    def shared(**kw):
        return held_out_r2(A, **kw) + held_out_r2(B, **kw) - held_out_r2(np.hstack([A, B]), **kw)

    expected = expected_ols_shared(study, A.shape[1], B.shape[1])
    ols = shared(alphas=[1e-6], cv=2) - expected  # alpha 1e-6 on z-scored features: least squares
    assert abs(ols.mean()) <= 3 * ols.std(ddof=1) / np.sqrt(ols.size)
    ridge = shared(alpha_per_voxel=True, scoring="r2")
    se = ridge.std(ddof=1) / np.sqrt(ridge.size)
    assert expected.mean() - 3 * se <= ridge.mean() <= 3 * se


def _product_shares(m, Y_train, Y_test):
    """gabor's share of the unique variance per voxel, and the joint R^2: BandedRidgeCV (R^2, calibrated) + product."""
    A, B = m.spaces["gabor"], m.spaces["conv1"]
    model = BandedRidgeCV(n_iter=10, cv=5).fit({"gabor": A[:N_TRAIN], "conv1": B[:N_TRAIN]}, Y_train)
    prod = product_partition(model.spaces_, Y_test, model.predict({"gabor": A[N_TRAIN:], "conv1": B[N_TRAIN:]},
                                                                   split=True))
    with np.errstate(invalid="ignore", divide="ignore"):
        return prod.unique[0] / prod.unique.sum(0), prod.joint


@pytest.mark.parametrize("seed", [1, 2])
def test_partition_recovers_the_shares_at_fmri_like_snr(seed):
    """The mixture study at the ``small`` preset's SNR (0.15-1.2 per ROI, 2 training and 12 test repeats), on the
    voxels whose joint R^2 > 0.05. Tolerance, per voxel a share's sampling sd from both sides:

    * the test set (:func:`share_sd_of_the_test_set`): the sample correlation of the two true parts over n test images
      and the test noise of the repeat mean;
    * the training set: the two training presentations fitted alone are two independent noise draws, each with
      twice the noise variance of their mean; with the error variance proportional to the noise variance, the
      mean's share has sd ``sqrt(pi/2) |s_1 - s_2| / 2`` in expectation (shares clipped to [0, 1]).

    A voxel's error is then ~ N(bias, sd_v^2): the mean |error - bias| is at most ``sqrt(2/pi) mean(sd_v)`` plus 3
    of its standard errors. The bias itself (measured at seeds 1-5: +0.025 to +0.052, toward gabor, the space
    with fewer features) is reported in docs/joint_model.md, not excused here. And the shares beat knowing
    nothing: mean |error| below the constant guess 0.5's by 3 standard errors. (Measured at seeds 1-5: centred
    mean |error| 0.097 / 0.123 / 0.096 / 0.100 / 0.098 against 0.125 / 0.125 / 0.118 / 0.116 / 0.138; the test
    side alone would allow ~0.05.)"""
    m = _mixture_study(seed, fmri_like=True)
    study = m.study
    w = np.asarray(study.truth["mixture_share"], dtype=np.float64)
    R_train, R_test = study.responses_train, study.responses_test
    share, joint = _product_shares(m, R_train.mean(0), R_test.mean(0))
    halves = [np.clip(np.nan_to_num(_product_shares(m, R_train[i], R_test.mean(0))[0], nan=0.5), 0, 1)
              for i in range(2)]
    keep = joint > 0.05
    assert keep.sum() >= 0.75 * keep.size
    sd = np.sqrt(share_sd_of_the_test_set(study, w) ** 2 + (np.sqrt(np.pi / 2) * np.abs(halves[0] - halves[1]) / 2) ** 2)[keep]
    err = (share - w)[keep]
    centred = np.abs(err - err.mean())
    assert centred.mean() <= np.sqrt(2 / np.pi) * sd.mean() + 3 * np.sqrt((1 - 2 / np.pi) * (sd**2).mean() / sd.size)
    guess = np.abs(0.5 - w[keep])
    assert np.abs(err).mean() <= guess.mean() - 3 * guess.std(ddof=1) / np.sqrt(guess.size)


def share_sd_of_the_test_set(study, w) -> np.ndarray:
    """Per voxel, the test set's sampling sd of a share ``w``: ``sd^2 = (1 - 2w)^2 w(1 - w) / n + 4 w(1 - w)
    sigma^2 / (n var_s)`` (the sample correlation of the two true parts over the n test images, sd 1/sqrt(n), moves
    the share by (1 - 2w) sqrt(w(1 - w)) corr; the test noise sigma^2 of the repeat mean against the signal variance
    var_s, both estimated from the test repeats)."""
    R = study.responses_test
    n = R.shape[1]
    noise = R.var(0, ddof=1).mean(0) / R.shape[0]
    var_s = np.clip(R.mean(0).var(0) - noise, 1e-12, None)
    return np.sqrt((1 - 2 * w) ** 2 * w * (1 - w) / n + 4 * w * (1 - w) * noise / (n * var_s))
