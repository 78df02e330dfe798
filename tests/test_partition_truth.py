"""Variance partitioning recovers known shares: synthetic voxels driven by a known mixture of two spaces."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from encoding.model.partition import product_partition, r2, set_partition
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


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_shared_variance_of_independent_spaces_is_the_finite_sample_bound(seed):
    """Independent spaces share nothing, yet sub-models refitted without a space carry its signal as noise and
    estimate worse: the set partition's shared variance is negative by the estimation loss of
    :func:`expected_ols_shared`. OLS sub-models match it within 3 standard errors of the mean over voxels (voxels have
    independent weights: independent errors); ridge sub-models chosen by R^2, as ``p2v fit --partition set`` fits them,
    lose less to estimation, so their mean lies between that bound and 0. Run at seeds 1-3; ``bench/partition_truth.py``
    prints the measured and derived means (docs/joint_model/partition_truth.md)."""
    study, A, B = mixture_study(seed)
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


def expected_share_and_sd(study, w, p_a: int, p_b: int) -> tuple[np.ndarray, np.ndarray]:
    """Per voxel, the share a well-regularised ridge is expected to recover, and its sampling sd, from the
    generator's truth alone (``w``, the voxel's ``snr``, the design's sizes and repeats), not from any fit.

    In units of the unit-variance signal, the training mean carries noise ``tau^2 = 1 / (repeats_train snr^2)``.
    For independent Gaussian features, the ridge of the Bayes-optimal penalty on a space holding a share ``w_k``
    of the signal over ``p_k`` features shrinks that part by ``c_k = n w_k / (n w_k + p_k tau^2)`` and adds an
    estimation error of variance ``c_k^2 tau^2 p_k / n`` per image, which the product measure subtracts: the part's
    expected product-measure R^2 is ``c_k w_k`` (its prediction is on the right scale, slope 1, as the calibration
    makes it), so the expected share is ``c_a w / (c_a w + c_b (1 - w))``: biased toward the space of fewer
    features, by an amount the truth fixes. Its sd: the training side, ``2 delta_k . beta_k`` of each part's
    numerator with ``delta_k`` the weight error (variance ``c_k^2 tau^2 (w_k + p_k var_y / n_test) / n``), through
    the ratio; and the test side, :func:`share_sd_of_the_test_set` at the true SNR. Left out: the coarse choice of
    the penalty (10 candidate weightings, not the optimum) and the random design's effect on the shrinkage, both of
    which add error: ``bench/partition_truth.py`` prints the ratio of the errors to this sd.
    """
    design = study.metadata["design"]
    n, n_test = design["n_train"], design["n_test"]
    snr = np.asarray(study.truth["snr"], dtype=np.float64)
    tau2 = 1 / (design["repeats_train"] * snr ** 2)
    test_noise = 1 / (design["repeats_test"] * snr ** 2)
    parts = []
    for share, p in ((w, p_a), (1 - w, p_b)):
        c = n * share / (n * share + p * tau2)
        parts.append((c * share, 4 * c ** 2 * tau2 * (share + p * (1 + test_noise) / n_test) / n))
    (u_a, var_a), (u_b, var_b) = parts
    total = u_a + u_b
    train_sd = np.sqrt(u_b ** 2 * var_a + u_a ** 2 * var_b) / total ** 2
    test_sd = share_sd_of_the_test_set(n_test, w, test_noise)
    return u_a / total, np.sqrt(train_sd ** 2 + test_sd ** 2)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_partition_recovers_the_shares_at_fmri_like_snr(seed):
    """The mixture study at the ``small`` preset's SNR (0.15-1.2 per ROI, 2 training and 12 test repeats), on the
    voxels whose joint R^2 > 0.05, judged against what the generator's truth predicts
    (:func:`expected_share_and_sd`), so that neither the bias nor the spread is excused by the estimator's own
    behaviour:

    * bias: the mean error against the truth is the derived bias (toward the space of fewer features) within 3
      standard errors of a mean (the derived sds over the voxels, independent voxels);
    * spread: a voxel's error is ~ N(derived bias, sd_v^2), so the mean |error - derived bias| is at most
      ``sqrt(2/pi) mean(sd_v)`` plus 3 of its standard errors;
    * power: the mean |error| is below the constant guess 0.5's by 3 standard errors.

    Three seeds; the measured numbers are printed by ``bench/partition_truth.py`` (docs/joint_model/partition_truth.md).
    """
    r = recovered_shares(seed)
    assert r.share.size >= 0.75 * r.n_voxels
    err = r.share - r.expected
    assert abs(err.mean()) <= r.bias_bound
    assert np.abs(err).mean() <= r.tolerance
    guess = np.abs(0.5 - r.w)
    assert np.abs(r.share - r.w).mean() <= guess.mean() - 3 * guess.std(ddof=1) / np.sqrt(r.share.size)


@dataclass
class Recovery:
    """The fMRI-like mixture study's recovered shares on the voxels whose joint R^2 > 0.05, beside the truth ``w``
    and what :func:`expected_share_and_sd` derives from it."""

    share: np.ndarray
    w: np.ndarray
    expected: np.ndarray
    sd: np.ndarray
    n_voxels: int  # before the joint R^2 cut

    @property
    def bias_bound(self) -> float:
        """3 standard errors of a mean error over the voxels (independent voxels, the derived sds)."""
        return 3 * np.sqrt((self.sd ** 2).mean() / self.sd.size)

    @property
    def tolerance(self) -> float:
        """The mean |error - derived bias| allowed: ``sqrt(2/pi) mean(sd_v)``, the mean |N(0, sd_v^2)|, plus 3 of its
        standard errors."""
        n = self.sd.size
        return np.sqrt(2 / np.pi) * self.sd.mean() + 3 * np.sqrt((1 - 2 / np.pi) * (self.sd ** 2).mean() / n)


def recovered_shares(seed: int) -> Recovery:
    """BandedRidgeCV + product partition on the fMRI-like mixture study at ``seed`` (shared with the bench)."""
    m = _mixture_study(seed, fmri_like=True)
    study = m.study
    w = np.asarray(study.truth["mixture_share"], dtype=np.float64)
    share, joint = _product_shares(m, study.responses_train.mean(0), study.responses_test.mean(0))
    expected, sd = expected_share_and_sd(study, w, m.spaces["gabor"].shape[1], m.spaces["conv1"].shape[1])
    keep = joint > 0.05
    return Recovery(share[keep], w[keep], expected[keep], sd[keep], keep.size)


def share_sd_of_the_test_set(n: int, w, test_noise) -> np.ndarray:
    """Per voxel, the test set's sampling sd of a share ``w``: ``sd^2 = (1 - 2w)^2 w(1 - w) / n + 4 w(1 - w)
    sigma^2 / n`` (the sample correlation of the two true parts over the n test images, sd 1/sqrt(n), moves the
    share by (1 - 2w) sqrt(w(1 - w)) corr; the test noise ``sigma^2`` of the repeat mean, in units of the
    unit-variance signal, ``1 / (repeats_test snr^2)`` from the truth)."""
    return np.sqrt((1 - 2 * w) ** 2 * w * (1 - w) / n + 4 * w * (1 - w) * test_noise / n)
