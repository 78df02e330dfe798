"""encoding.reliability.measures against scipy, closed forms and simulated ground truth."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.stats
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from encoding.reliability import p_snr_sources as sources
from encoding.reliability import measures as rel
from encoding.base.errors import InputError


def simulate(snr_levels, n_per_level, n_images, n_repeats, seed):
    """response = snr * unit-variance signal + unit-variance noise (the generator's definition)."""
    rng = np.random.default_rng(seed)
    true_snr = np.repeat(np.asarray(snr_levels, dtype=float), n_per_level)
    signal = rng.standard_normal((n_images, true_snr.size))
    noise = rng.standard_normal((n_repeats, n_images, true_snr.size))
    return (true_snr * signal + noise).astype(np.float32), true_snr, signal


def f_oneway_per_voxel(responses):
    x = np.asarray(responses, dtype=np.float64)
    return np.array([scipy.stats.f_oneway(*[x[:, n, v] for n in range(x.shape[1])]).pvalue
                     for v in range(x.shape[2])])


def binomial_99(n, p=1e-3):
    return scipy.stats.binom.interval(0.99, n, p)


U64 = 2.0 ** -53
ULP = 2 * U64  # float64 spacing at 1
# scipy's F, t and beta functions (Boost's ibeta and friends) are documented to a few hundred ulps at worst
SPECIAL = 1000 * ULP


def gamma64(n: int) -> float:
    """Worst-case relative error of a float64 sum of n terms, any order (Higham, Thm 3.1)."""
    return n * U64 / (1 - n * U64)


def _moment_errors(x):
    """Each voxel's image-mean variance and noise variance, and bounds on their relative errors.

    Both are centred sums of squares (float64, any order): <= 2 gamma(terms + R) c + 4 ulps relative, c =
    (sum of squares) / (centred sum of squares), the centring's cancellation.
    """
    x = np.asarray(x, dtype=np.float64)
    R, N = x.shape[:2]
    means = x.mean(axis=0)
    centred = means - means.mean(axis=0)
    ss_b, ss_w = (centred ** 2).sum(0), ((x - means) ** 2).sum(axis=(0, 1))
    eps_b = 2 * gamma64(N + R) * (means ** 2).sum(0) / ss_b + 4 * ULP
    eps_w = 2 * gamma64(N * R + R) * (x ** 2).sum(axis=(0, 1)) / ss_w + 4 * ULP
    return ss_b / (N - 1), ss_w / (N * (R - 1)), eps_b, eps_w


def anova_rtol(x) -> float:
    """How far two float64 one-way ANOVA p-values of these voxels may differ: F's error (from both mean
    squares) times p's sensitivity F pdf(F) / sf(F), plus the F distribution's own error, each side."""
    R, N = np.shape(x)[:2]
    mean_var, noise_var, eps_b, eps_w = _moment_errors(x)
    f = R * mean_var / noise_var
    d1, d2 = N - 1, N * (R - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = f * np.exp(scipy.stats.f.logpdf(f, d1, d2) - scipy.stats.f.logsf(f, d1, d2))
    return float(np.max(2 * cond * (eps_b + eps_w))) + 2 * SPECIAL


def snr_atol(x) -> float:
    """How far two float64 SNRs of these voxels may differ (the worst voxel).

    signal variance = mean_var - noise_var / R errs by delta (from the moments' errors); where it is well
    above delta the SNR errs by half its relative error; within delta of 0 the clip may fall either way and
    sqrt moves by <= sqrt(2 delta / noise_var); well below 0 both are exactly 0.
    """
    R = np.shape(x)[0]
    mean_var, noise_var, eps_b, eps_w = _moment_errors(x)
    signal = mean_var - noise_var / R
    delta = eps_b * mean_var + eps_w * noise_var / R + 2 * U64 * np.abs(signal)
    with np.errstate(divide="ignore", invalid="ignore"):
        away = 0.5 * (delta / signal + eps_w) * np.sqrt(np.maximum(signal, 0) / noise_var) + 2 * ULP
    bound = np.where(np.abs(signal) <= 2 * delta, np.sqrt(2 * delta / noise_var), np.where(signal > 0, away, 0.0))
    return 2 * float(bound.max())


def ev_atol(x) -> float:
    """How far two float64 explainable variances of these voxels may differ (the worst voxel).

    z-scoring a repeat errs by <= 2 gamma(N + 2) c_r relative (c_r its centring's cancellation); the mean of
    R z-scored repeats divides that by how much they cancel, sum|z_r| / |sum z_r|; its variance adds
    gamma(N + 2); the bias correction scales the error by R / (R - 1).
    """
    x = np.asarray(x, dtype=np.float64)
    R, N = x.shape[:2]
    d = x - x.mean(axis=1, keepdims=True)
    c_r = ((x ** 2).sum(axis=1) / (d ** 2).sum(axis=1)).max(axis=0)
    z = d / np.sqrt((d ** 2).mean(axis=1, keepdims=True))
    cancel = np.sqrt((np.abs(z).sum(axis=0) ** 2).sum(0) / (z.sum(axis=0) ** 2).sum(0))
    z_mean = z.mean(axis=0)
    ev = (z_mean ** 2).sum(0) / (N - 1) / (N / (N - 1))
    eps = 2 * (2 * gamma64(N + 2) * c_r * cancel + gamma64(N + 2)) + 8 * ULP
    return 2 * float(np.max(np.abs(ev) * eps * R / (R - 1) + 4 * ULP))


# ---------------------------------------------------------------- p_SNR


def test_p_snr_anova_matches_f_oneway_per_voxel():
    responses, _, _ = simulate([0.0, 0.3, 1.0], 15, n_images=12, n_repeats=3, seed=1)
    np.testing.assert_allclose(rel.p_snr(responses), f_oneway_per_voxel(responses), rtol=anova_rtol(responses), atol=0)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays(np.float64, st.tuples(st.integers(2, 4), st.integers(2, 6), st.integers(1, 3)),
              elements=st.integers(-20, 20).map(lambda v: v / 4)))
def test_p_snr_property_matches_f_oneway(x):
    # Quarter-integers keep sums exact, so constant groups are exactly constant.
    expected = f_oneway_per_voxel(x)
    got = rel.p_snr(x)
    flat = x.reshape(-1, x.shape[2])
    constant = (flat == flat[:1]).all(axis=0)
    assert np.isnan(got[constant]).all()
    # Equal image sums (exact here) mean no between-image variance: F = 0, p = 1. scipy's
    # f_oneway rounds F to about -5e-33 there and returns NaN (found by hypothesis).
    sums = x.sum(axis=0)
    no_between = ~constant & (sums == sums[:1]).all(axis=0)
    np.testing.assert_array_equal(got[no_between], 1.0)
    expected[no_between] = 1.0
    # Both compute F in float64 (sums in different orders; means of quarter-integers need not be exact):
    # anova_rtol bounds the p-values' difference (the equal-sums voxels are exactly 1 on both sides now);
    # atol 1e-15 lets p ~ 0 pass whatever its relative rounding.
    # Identical repeats of every image (but images differ): no within-image variance, F = inf, p = 0 both sides
    # (exact: the mean of equal quarter-integers is exact); kept out of anova_rtol, whose bound divides by it.
    no_within = ~constant & ~no_between & (x == x[:1]).all(axis=(0, 1))
    np.testing.assert_array_equal(got[no_within], 0.0)
    checked = ~constant & ~no_between & ~no_within
    rtol = anova_rtol(x[:, :, checked]) if checked.any() else 0.0
    np.testing.assert_allclose(got[~constant], expected[~constant], rtol=rtol, atol=1e-15)


def test_p_snr_permutation_exact_on_enumerable_case():
    # 3 images x 2 repeats: 720 relabellings, enumerated with f_oneway.
    x = np.array([[[0.1], [1.3], [2.2]], [[0.4], [1.1], [2.9]]])
    obs = x.reshape(-1)
    labels = np.tile(np.arange(3), 2)  # observation r*N + n belongs to image n
    f_obs = scipy.stats.f_oneway(*[obs[labels == n] for n in range(3)]).statistic
    f_all = []
    for perm in itertools.permutations(range(6)):
        shuffled = obs[list(perm)]
        f_all.append(scipy.stats.f_oneway(*[shuffled[labels == n] for n in range(3)]).statistic)
    # a tie window, not an error bound: wider than F's float64 rounding (~1e-15 relative), far narrower than
    # the gaps between distinct F of 6 values
    exact = np.mean(np.array(f_all) >= f_obs * (1 - 1e-12))
    n_perm = 20000
    p = rel.p_snr(x, method="permutation", n_permutations=n_perm, seed=3)[0]
    se = np.sqrt(exact * (1 - exact) / n_perm)
    # 5 Monte-Carlo standard errors (p ~ 6e-7), plus the estimate's granularity (1 / n_perm)
    assert abs(p - exact) < 5 * se + 1 / n_perm


def test_p_snr_permutation_agrees_with_anova_and_chunking():
    responses, _, _ = simulate([0.0, 0.2, 0.4], 10, n_images=30, n_repeats=2, seed=4)
    n_perm = 2000
    p_perm = rel.p_snr(responses, method="permutation", n_permutations=n_perm, seed=0)
    p_anova = rel.p_snr(responses)
    # Gaussian data: the permutation null approaches the F distribution; the
    # Monte-Carlo sd of p is at most 0.5 / sqrt(n_perm) = 0.011: 0.06 is 5.4 sd (p ~ 7e-8 per voxel).
    assert np.max(np.abs(p_perm - p_anova)) < 0.06
    assert np.all(p_perm >= 1 / (1 + n_perm))
    chunked = rel.p_snr(responses, method="permutation", n_permutations=n_perm, seed=0, chunk_size=7)
    np.testing.assert_array_equal(chunked, p_perm)


def test_p_snr_calibrated_on_pure_noise():
    rng = np.random.default_rng(10)
    n_voxels = 20000
    noise = rng.standard_normal((2, 40, n_voxels)).astype(np.float32)
    lo, hi = binomial_99(n_voxels)
    assert lo <= np.sum(rel.p_snr(noise) < 1e-3) <= hi

    n_small = 3000
    p_perm = rel.p_snr(noise[:, :20, :n_small], method="permutation", n_permutations=1000, seed=1)
    lo, hi = binomial_99(n_small)
    assert lo <= np.sum(p_perm < 1e-3) <= hi
    # A looser level has the power to show miscalibration that 0.001 on 3000 voxels cannot.
    lo, hi = scipy.stats.binom.interval(0.99, n_small, 0.05)
    assert lo <= np.sum(p_perm < 0.05) <= hi


def _pooled_groups(splits, v):
    return [x[:, n, v].astype(np.float64) for x in splits for n in range(x.shape[1])]


def _pooled_rtol(splits, f, d1, d2):
    """Bound on the difference of two float64 p-values of the pooled ANOVA (as anova_rtol, unequal groups).

    Each mean square is a centred sum of squares of n_obs terms: <= 2 gamma(n_obs + R) c + 4 ulps relative,
    c = (sum of squares) / (centred sum of squares); p moves by F pdf(F) / sf(F) times F's relative error.
    """
    x_all = np.concatenate([x.reshape(-1, x.shape[2]) for x in splits]).astype(np.float64)
    n_obs, r_max = x_all.shape[0], max(x.shape[0] for x in splits)
    means = np.concatenate([np.repeat(x.mean(axis=0), x.shape[0], axis=0).reshape(-1, x.shape[2])
                            for x in splits])
    ss_w = ((x_all - means) ** 2).sum(0)
    ss_b = ((means - means.mean(0)) ** 2).sum(0)
    eps = 2 * gamma64(n_obs + r_max) * (x_all ** 2).sum(0) * (1 / ss_w + 1 / ss_b) + 8 * ULP
    cond = f * np.exp(scipy.stats.f.logpdf(f, d1, d2) - scipy.stats.f.logsf(f, d1, d2))
    return float(np.max(2 * cond * eps)) + 2 * SPECIAL


def test_p_snr_pooled_matches_f_oneway_with_unequal_groups():
    # 9 training images x 2 repeats and 5 test images x 6 (the seed's shape of design, smaller), some signal
    # so p spans several decades; the test split sits on another baseline.
    rng = np.random.default_rng(5)
    snr = np.array([0.0, 0.3, 0.8, 1.5])
    train = snr * rng.standard_normal((9, 4)) + rng.standard_normal((2, 9, 4))
    test = snr * rng.standard_normal((5, 4)) + rng.standard_normal((6, 5, 4)) + 2.0
    splits = [train, test]
    n_groups, df_w = 14, 9 * 1 + 5 * 5
    expected = np.array([scipy.stats.f_oneway(*_pooled_groups(splits, v)) for v in range(4)])
    got = sources.p_snr_pooled(splits, centre_splits=False)
    np.testing.assert_allclose(got, expected[:, 1], rtol=_pooled_rtol(splits, expected[:, 0], n_groups - 1, df_w))
    # Centred: f_oneway on each split minus its own grand mean has the same sums of squares, but the two
    # estimated split means cost one more between-image degree of freedom: F scales by (14 - 1) / (14 - 2).
    centred = [x - x.mean(axis=(0, 1)) for x in splits]
    f_c = np.array([scipy.stats.f_oneway(*_pooled_groups(centred, v)).statistic for v in range(4)])
    f_c *= (n_groups - 1) / (n_groups - 2)
    expected_c = scipy.stats.f.sf(f_c, n_groups - 2, df_w)
    got_c = sources.p_snr_pooled(splits)
    np.testing.assert_allclose(got_c, expected_c, rtol=_pooled_rtol(centred, f_c, n_groups - 2, df_w))
    # The offset of the test split is between-image variance only to the uncentred test.
    assert got[0] < 1e-3 < got_c[0]
    # One split is the ordinary ANOVA; chunking changes only the summation order (einsum's vector width).
    np.testing.assert_allclose(sources.p_snr_pooled([train]), rel.p_snr(train), rtol=anova_rtol(train), atol=0)
    np.testing.assert_allclose(sources.p_snr_pooled(splits, chunk_size=1), got_c,
                               rtol=_pooled_rtol(centred, f_c, n_groups - 2, df_w), atol=0)


def test_p_snr_pooled_calibrated_with_a_session_offset():
    # Pure noise, 40 x 2 and 10 x 6, each voxel's test session on its own baseline (sd 1): the centred
    # pooled ANOVA is an exact F test, so the count at p < 0.001 lies in the binomial 99% interval.
    rng = np.random.default_rng(11)
    n_voxels = 20000
    train = rng.standard_normal((2, 40, n_voxels)).astype(np.float32)
    test = (rng.standard_normal((6, 10, n_voxels)) + rng.standard_normal(n_voxels)).astype(np.float32)
    lo, hi = binomial_99(n_voxels)
    assert lo <= np.sum(sources.p_snr_pooled([train, test]) < 1e-3) <= hi
    for source in sources.P_SNR_SOURCES:
        assert lo <= np.sum(sources.p_snr_from(train, test, source) < 1e-3) <= hi, source
    # Without the centring the offsets look like image-locked responses: (80 * 60 / 140) d^2 ~ 34 d^2 of
    # between-image sum of squares on 49 df pushes p < 0.001 once |d| > ~1.2, a fifth of the voxels;
    # a hundred times alpha is far outside any sampling error of 20000 voxels.
    assert np.mean(sources.p_snr_pooled([train, test], centre_splits=False) < 1e-3) > 100 * 1e-3


def test_p_snr_combined_is_fishers_method_by_hand():
    rng = np.random.default_rng(8)
    snr = np.array([0.0, 0.2, 0.5, 1.0])
    train = snr * rng.standard_normal((30, 4)) + rng.standard_normal((2, 30, 4))
    test = snr * rng.standard_normal((8, 4)) + rng.standard_normal((10, 8, 4)) - 3.0
    p1, p2 = rel.p_snr(train), rel.p_snr(test)
    q = p1 * p2
    # chi2 with 4 df: sf(x) = exp(-x / 2) (1 + x / 2); at x = -2 log q that is q (1 - log q)
    expected = q * (1 - np.log(q))
    got = sources.p_snr_combined([train, test])
    # chdtrc (Cephes igamc, ~1e-14 relative) against the closed form (a few ulps): 1e-12 leaves room
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(sources.p_snr_from(train, test, "all"), got)
    # evidence from both splits is stronger than either alone when both carry signal
    assert got[-1] < min(p1[-1], p2[-1])
    bad = train.copy()
    bad[:, :, 0] = np.nan
    assert np.isnan(sources.p_snr_combined([bad, test])[0])


def test_p_snr_pooled_nan_for_unusable_and_bad_input():
    rng = np.random.default_rng(2)
    train, test = rng.standard_normal((2, 6, 3)), rng.standard_normal((4, 3, 3))
    train[0, 0, 1] = np.nan
    test[:, :, 2] = 1.0  # constant in one split
    p = sources.p_snr_pooled([train, test])
    assert np.isfinite(p[0]) and np.isnan(p[1:]).all()
    with pytest.raises(InputError):
        sources.p_snr_pooled([train, test[:, :, :2]])
    with pytest.raises(InputError):
        sources.p_snr_from(train, test, "both")


def test_snr_from_uses_the_presentations_p_snr_uses():
    """train / test: that split's SNR; all / pooled: both splits' variances pooled over their degrees of freedom,
    by hand with numpy's var (ddof=1) image by image."""
    rng = np.random.default_rng(9)
    snr = np.array([0.0, 0.3, 1.0])
    train = snr * rng.standard_normal((40, 3)) + rng.standard_normal((2, 40, 3))
    test = snr * rng.standard_normal((12, 3)) + rng.standard_normal((6, 12, 3)) + 2.0
    np.testing.assert_array_equal(sources.snr_from(train, test, "train"), rel.snr(train))
    np.testing.assert_array_equal(sources.snr_from(train, test, "test"), rel.snr(test))
    signal, noise = np.zeros(3), np.zeros(3)
    for x in (train, test):
        r, n = x.shape[:2]
        within = np.mean([x[:, i].var(axis=0, ddof=1) for i in range(n)], axis=0)
        signal += (n - 1) * (x.mean(axis=0).var(axis=0, ddof=1) - within / r)
        noise += n * (r - 1) * within
    expected = np.sqrt(np.maximum(signal / (40 - 1 + 12 - 1), 0) / (noise / (40 * 1 + 12 * 5)))
    for source in ("all", "pooled"):
        np.testing.assert_allclose(sources.snr_from(train, test, source), expected, rtol=1e-12, atol=0)
    with pytest.raises(InputError):
        sources.snr_from(train, test, "both")


# ---------------------------------------------------------------- SNR and noise ceiling


def test_snr_tracks_true_snr():
    levels = [0.25, 0.5, 1.0, 2.0]
    responses, true_snr, _ = simulate(levels, 400, n_images=400, n_repeats=4, seed=5)
    noise_var = rel.noise_variance(responses)
    signal_var = rel.signal_variance(responses)
    estimate = rel.snr(responses)
    # noise variance is unbiased for 1: mean within 4 standard errors
    assert abs(noise_var.mean() - 1) < 4 * noise_var.std() / np.sqrt(noise_var.size)
    for level in levels:
        sel = true_snr == level
        assert abs(signal_var[sel].mean() - level ** 2) < 4 * signal_var[sel].std() / np.sqrt(sel.sum()) + 0.01
        if level >= 0.5:
            # At 0.25 the sd of each signal-variance estimate is ~35% of its
            # value, so the square root is biased low (Jensen); above, < 3%.
            assert abs(estimate[sel].mean() / level - 1) < 0.03
    assert scipy.stats.spearmanr(estimate, true_snr).statistic > 0.9


def test_snr_of_pure_noise_is_near_zero():
    responses, _, _ = simulate([0.0], 2000, n_images=200, n_repeats=2, seed=6)
    estimate = rel.snr(responses)
    # Signal variance is clipped at 0: about half the voxels estimate exactly 0 (binomial sd over 2000
    # voxels: 0.011, so +-0.1 is 9 sd).
    assert 0.4 < np.mean(estimate == 0) < 0.6
    assert np.quantile(estimate, 0.99) < 0.5


def voxelwise_tutorials_ev(data, bias_correction=True):
    """The Gallant-lab formula written out plainly (voxelwise_tutorials.utils)."""
    data = scipy.stats.zscore(np.asarray(data, dtype=np.float64), axis=1)
    mean_var = data.var(axis=1, ddof=1).mean(axis=0)
    var_mean = data.mean(axis=0).var(axis=0, ddof=1)
    ev = var_mean / mean_var
    if bias_correction:
        ev = ev - (1 - ev) / (data.shape[0] - 1)
    return ev


def test_explainable_variance_formula_and_truth():
    levels = [0.0, 0.5, 1.0, 2.0]
    n_repeats = 4
    responses, true_snr, _ = simulate(levels, 300, n_images=300, n_repeats=n_repeats, seed=7)
    ev = rel.explainable_variance(responses)
    raw = rel.explainable_variance(responses, bias_correction=False)
    # float64 both, the z-scores and variances summed in different orders
    np.testing.assert_allclose(ev, voxelwise_tutorials_ev(responses), rtol=0, atol=ev_atol(responses))
    np.testing.assert_allclose(raw, voxelwise_tutorials_ev(responses, False), rtol=0, atol=ev_atol(responses))
    for level in levels:
        sel = true_snr == level
        truth = level ** 2 / (1 + level ** 2)
        assert abs(ev[sel].mean() - truth) < 0.01
        # without the correction the estimate carries the (1 - ev) / R bias
        assert abs(raw[sel].mean() - (truth + (1 - truth) / n_repeats)) < 0.01


def test_noise_ceiling_r_closed_form_and_simulation():
    snr_true = np.array([0.3, 1.0, 2.0])
    f = snr_true ** 2 / (1 + snr_true ** 2)
    np.testing.assert_allclose(rel.noise_ceiling_r(f), np.sqrt(f), rtol=0, atol=0)  # the same sqrt of the same f
    for k in (1, 2, 12):
        # corr(signal, mean of k presentations) = snr / sqrt(snr^2 + 1/k); float64, through f = snr^2 /
        # (1 + snr^2) and back: ~10 roundings, conditioned by 1 + snr^2 <= 5
        np.testing.assert_allclose(rel.noise_ceiling_r(f, k), snr_true / np.sqrt(snr_true ** 2 + 1 / k),
                                   rtol=5 * 10 * ULP, atol=0)
    out = rel.noise_ceiling_r(np.array([-0.2, 0.0, np.nan]))
    assert out[0] == 0 and out[1] == 0 and np.isnan(out[2])

    # and a perfect model's r against a 12-repeat mean reaches that ceiling
    responses, true_snr, signal = simulate([1.0], 500, n_images=200, n_repeats=12, seed=8)
    mean = responses.mean(axis=0)
    r = np.array([np.corrcoef(signal[:, v], mean[:, v])[0, 1] for v in range(mean.shape[1])])
    # each r has sd ~ (1 - r^2) / sqrt(200) = 0.011, the mean of 500 ~0.0005; r's own bias is ~(1 - r^2) / 400:
    # 0.01 is ~20 sd
    assert abs(r.mean() - rel.noise_ceiling_r(np.array([0.5]), 12)[0]) < 0.01


# ---------------------------------------------------------------- reliability() and usable voxels


def test_reliability_skips_unusable_voxels_and_matches_parts(tmp_path):
    responses, _, _ = simulate([0.0, 1.0], 20, n_images=25, n_repeats=3, seed=9)
    responses[:, :, 3] = 2.5  # constant
    responses[1, 4, 7] = np.nan
    responses[0, 0, 11] = np.inf
    bad = np.zeros(responses.shape[2], dtype=bool)
    bad[[3, 7, 11]] = True
    np.testing.assert_array_equal(rel.usable_voxels(responses), ~bad)

    path = tmp_path / "responses.npy"
    np.save(path, responses)
    mapped = np.load(path, mmap_mode="r")
    result = rel.reliability(mapped, chunk_size=6)
    assert isinstance(result, rel.Reliability)
    for values in (result.snr, result.p_snr, result.explainable_variance):
        assert np.isnan(values[bad]).all() and np.isfinite(values[~bad]).all()

    good = responses[:, :, ~bad]
    # float64 throughout; chunks of 6 voxels may take other (SIMD or tail) paths through the same sums
    np.testing.assert_allclose(result.p_snr[~bad], f_oneway_per_voxel(good), rtol=anova_rtol(good), atol=0)
    np.testing.assert_allclose(result.snr[~bad], rel.snr(good), rtol=0, atol=snr_atol(good))
    np.testing.assert_allclose(result.explainable_variance[~bad], voxelwise_tutorials_ev(good), rtol=0, atol=ev_atol(good))

    perm = rel.reliability(responses, method="permutation", n_permutations=200, seed=2)
    np.testing.assert_array_equal(perm.p_snr, rel.p_snr(responses, "permutation", 200, seed=2))


def test_zero_noise_voxel_is_usable_and_maximally_reliable():
    x = np.repeat(np.arange(5.0)[None, :, None], 3, axis=0)  # identical repeats
    assert rel.usable_voxels(x)[0]
    assert rel.p_snr(x)[0] == 0 and np.isinf(rel.snr(x)[0])
    # identical repeats: var(mean) / mean var = 1 up to the z-scores' and 5-term sums' roundings
    assert rel.explainable_variance(x)[0] == pytest.approx(1.0, rel=2 * gamma64(5 + 4) + 8 * ULP)


@pytest.mark.parametrize("shape", [(10, 4), (1, 10, 4), (3, 1, 4)])
def test_bad_shapes_raise_input_error(shape):
    with pytest.raises(InputError):
        rel.reliability(np.zeros(shape))


def test_unknown_method_raises_input_error():
    with pytest.raises(InputError):
        rel.p_snr(np.zeros((2, 3, 4)), method="bootstrap")
