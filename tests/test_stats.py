"""encoding.stats against scipy, direct loops and closed forms."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from encoding import stats
from encoding.base.errors import InputError

ULP = 2.0 ** -52  # float64 spacing at 1 (2 u)
# scipy's special functions (Boost's ibeta, students_t and their inverses) are documented to a few hundred
# ulps at worst; each evaluation here is allowed 1000
SPECIAL = 1000 * ULP


def gamma64(n: int) -> float:
    """Worst-case relative error of a float64 sum of n terms, any order (Higham, Thm 3.1)."""
    return n * ULP / 2 / (1 - n * ULP / 2)


def r_atol(a: np.ndarray, b: np.ndarray) -> float:
    """Bound on |r - r'| for two float64 Pearson r of these columns, in any summation order.

    Centring and scaling a column errs by <= gamma(n + 4) c relative to its norm, c = || |x| + |mean| ||
    / || x - mean || (a small spread against a large offset is ill-conditioned); r = za . zb adds gamma(n).
    """
    def c(x):
        x = np.asarray(x, dtype=np.float64)
        return np.linalg.norm(np.abs(x) + np.abs(x.mean(0)), axis=0) / np.linalg.norm(x - x.mean(0), axis=0)

    n = len(a)
    return float(np.max(2 * (gamma64(n) + gamma64(n + 4) * (c(a) + c(b)))))


def pearsonr_columns(a, b, alternative="two-sided"):
    out = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy warns on constant input and returns NaN
        for v in range(a.shape[1]):
            res = scipy.stats.pearsonr(np.asarray(a[:, v], float), np.asarray(b[:, v], float),
                                       alternative=alternative)
            out.append((res.statistic, res.pvalue))
    return np.array(out).T


# ---------------------------------------------------------------- pearson_r


def test_pearson_r_matches_scipy_and_flags_constant_columns():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((60, 40)).astype(np.float32)
    b = (0.5 * a + rng.standard_normal((60, 40))).astype(np.float32)
    a[:, 5] = 0.1  # constant (and not exactly representable in binary)
    b[:, 9] = -3.0
    r = stats.pearson_r(a, b)
    expected, _ = pearsonr_columns(a, b)
    assert np.isnan(r[[5, 9]]).all()
    keep = np.setdiff1d(np.arange(40), [5, 9])
    # float64 both (from float32 values): differently ordered sums
    np.testing.assert_allclose(r[keep], expected[keep], rtol=0, atol=r_atol(a[:, keep], b[:, keep]))
    assert stats.pearson_r(a[:, 0], b[:, 0]) == pytest.approx(expected[0], rel=0, abs=r_atol(a[:, :1], b[:, :1]))


@settings(max_examples=80, deadline=None)
@given(st.integers(3, 20).flatmap(lambda n: st.tuples(
    arrays(np.float64, (n, 3), elements=st.floats(-100, 100, allow_subnormal=False)),
    arrays(np.float64, (n, 3), elements=st.integers(-5, 5).map(float)))))
def test_pearson_r_property_matches_scipy(pair):
    a, b = pair
    r = stats.pearson_r(a, b)
    expected, _ = pearsonr_columns(a, b)
    constant = (a == a[:1]).all(axis=0) | (b == b[:1]).all(axis=0)
    assert np.isnan(r[constant]).all()
    # columns whose spread is at rounding level are ill-conditioned for any implementation
    spread = np.ptp(a, axis=0) > 1e-6 * (1 + np.abs(a).max(axis=0))
    keep = ~constant & spread
    if keep.any():  # r_atol grows with that conditioning
        np.testing.assert_allclose(r[keep], expected[keep], rtol=0, atol=r_atol(a[:, keep], b[:, keep]))


# ---------------------------------------------------------------- p-values


@pytest.mark.parametrize("alternative", ["greater", "less", "two-sided"])
def test_correlation_p_value_matches_pearsonr(alternative):
    rng = np.random.default_rng(1)
    n = 30
    a = rng.standard_normal((n, 50))
    b = rng.uniform(-1, 1, 50) * a + rng.standard_normal((n, 50))
    r, p = pearsonr_columns(a, b, alternative)
    # the same r, two float64 formulas: ours rounds t = r sqrt(df / ((1 - r)(1 + r))) by <= 8 ulps, which
    # sf amplifies by <= t^2 + 1; then the t and beta special functions' own errors
    t = r * np.sqrt((n - 2) / ((1 - r) * (1 + r)))
    rtol = float(np.max((t * t + 1) * 8 * ULP)) + 2 * SPECIAL
    np.testing.assert_allclose(stats.correlation_p_value(r, n, alternative), p, rtol=rtol, atol=1e-300)


@pytest.mark.parametrize("alternative", ["greater", "less", "two-sided"])
@pytest.mark.parametrize("n", [10, 126])
def test_r_threshold_inverts_p_value(n, alternative):
    r = stats.r_threshold(n, 1e-3, alternative)
    # float64 round trip t -> r -> t (~12 ulps; 1 - r^2 keeps its bits), amplified by sf's t^2 + 1 (t < 5.1
    # here), plus stdtrit and stdtr's own errors
    assert stats.correlation_p_value(r, n, alternative) == pytest.approx(1e-3, rel=(5.1**2 + 1) * 12 * ULP + 2 * SPECIAL)
    # closed form: under the null r ~ Beta(n/2 - 1, n/2 - 1) on [-1, 1]
    null = scipy.stats.beta(n / 2 - 1, n / 2 - 1, loc=-1, scale=2)
    tail = 5e-4 if alternative == "two-sided" else 1e-3
    expected = null.isf(tail)
    # r = t / sqrt(df + t^2) is no more sensitive to t than t itself (d ln r / d ln t <= 1), plus 4 roundings;
    # then stdtrit's and the beta quantile's own errors
    assert r == pytest.approx(-expected if alternative == "less" else expected, rel=4 * ULP + 2 * SPECIAL)


def test_permutation_p_value_matches_direct_loop():
    rng = np.random.default_rng(2)
    n, n_perm, seed = 20, 300, 5
    a = rng.standard_normal((n, 4))
    b = 0.4 * a + rng.standard_normal((n, 4))
    a[:, 3], b[:, 3] = a[:, 3] > 0, b[:, 3] > 0  # binary: many shuffles tie the observed r
    got = stats.permutation_p_value(a, b, n_permutations=n_perm, seed=seed)
    generator = np.random.default_rng(seed)  # the documented shuffles
    perms = [generator.permutation(n) for _ in range(n_perm)]
    for v in range(4):
        r = np.corrcoef(a[:, v], b[:, v])[0, 1]
        # a tie window, not an error bound: wider than rounding of r (r_atol ~ 1e-14, the library's is
        # 100 eps) and far narrower than the gaps between distinct r of 20 pairs
        count = sum(np.corrcoef(a[perm, v], b[:, v])[0, 1] >= r - 1e-12 for perm in perms)
        assert got[v] == (1 + count) / (1 + n_perm)
    two = stats.permutation_p_value(a, b, n_perm, seed, alternative="two-sided")
    assert np.all(two >= got)  # (1 + count) / 301 with more counts (every observed r > 0 here): exact


def test_p_values_calibrated_on_random_predictions():
    rng = np.random.default_rng(3)
    n_voxels, n = 20000, 126
    prediction = rng.standard_normal((n, n_voxels)).astype(np.float32)
    target = rng.standard_normal((n, n_voxels)).astype(np.float32)
    p = stats.correlation_p_value(stats.pearson_r(prediction, target), n)
    lo, hi = scipy.stats.binom.interval(0.99, n_voxels, 1e-3)
    assert lo <= np.sum(p < 1e-3) <= hi
    assert np.sum(p < 1e-3) == np.sum(stats.pearson_r(prediction, target) >= stats.r_threshold(n))

    n_small = 2000
    p_perm = stats.permutation_p_value(prediction[:50, :n_small], target[:50, :n_small], 1000, seed=1)
    lo, hi = scipy.stats.binom.interval(0.99, n_small, 1e-3)
    assert lo <= np.sum(p_perm < 1e-3) <= hi
    lo, hi = scipy.stats.binom.interval(0.99, n_small, 0.05)
    assert lo <= np.sum(p_perm < 0.05) <= hi
    # and the permutation p approaches the analytic one: Monte-Carlo sd <= sqrt(0.25 / 1000) = 0.016,
    # 0.08 = 5 sd (p ~ 6e-7 per voxel, ~1e-3 over 2000); the data are normal, so the t-test p is exact
    p_exact = stats.correlation_p_value(stats.pearson_r(prediction[:50, :n_small], target[:50, :n_small]), 50)
    assert np.max(np.abs(p_perm - p_exact)) < 0.08


def test_explained_variance():
    r = np.array([-0.5, 0.0, 0.3, 1.0, np.nan])
    ev = stats.explained_variance(r)
    # 0.3 and 0.09 each round (u), squaring doubles 0.3's error, the square rounds: <= 4u
    np.testing.assert_allclose(ev[:4], [0.0, 0.0, 0.09, 1.0], rtol=2 * ULP, atol=0)
    assert np.isnan(ev[4])


# ---------------------------------------------------------------- bootstrap


def test_bootstrap_mean_matches_direct_loop():
    rng = np.random.default_rng(4)
    values = rng.gamma(2.0, size=137)
    n_boot, seed = 500, 11
    result = stats.bootstrap_mean(values, n_bootstrap=n_boot, seed=seed)
    generator = np.random.default_rng(seed)
    index = generator.integers(0, values.size, size=(n_boot, values.size))
    draws = np.array([values[index[b]].mean() for b in range(n_boot)])
    # float64 means of n = 137 positive values, whatever the summation order: <= gamma(n + 1) relative
    # each side; the mean of the draws adds gamma(n_boot + 1); the sd sees the draws' errors (<= gamma(n + 1)
    # max(draws), draw and mean) against its own size; a percentile interpolates two draws (+ 4 roundings).
    draw_tol = 2 * gamma64(values.size + 1)
    sd_tol = 2 * (2.01 * gamma64(values.size + 1) * draws.max() / draws.std(ddof=1) + gamma64(n_boot + 3) / 2 + ULP)
    np.testing.assert_allclose(result.draws, draws, rtol=draw_tol, atol=0)
    assert result.estimate == pytest.approx(values.mean(), rel=draw_tol)
    assert result.mean == pytest.approx(draws.mean(), rel=draw_tol + 2 * gamma64(n_boot + 1))
    assert result.sd == pytest.approx(draws.std(ddof=1), rel=sd_tol)
    assert result.low == pytest.approx(np.percentile(draws, 2.5), rel=draw_tol + 4 * ULP)
    assert result.high == pytest.approx(np.percentile(draws, 97.5), rel=draw_tol + 4 * ULP)
    # the bootstrap sd estimates the standard error of the mean: an sd from 500 draws errs by
    # 1 / sqrt(2 x 499) = 3.2% (1 s.e.); 0.1 is ~3 s.e.
    assert result.sd == pytest.approx(values.std() / np.sqrt(values.size), rel=0.1)


def test_bootstrap_means_shares_resamples_across_statistics():
    rng = np.random.default_rng(5)
    ev = rng.uniform(0, 0.3, 80)
    significant = ev > 0.1
    both = stats.bootstrap_means(np.column_stack([ev, significant]), n_bootstrap=300, seed=2)
    for k, column in enumerate([ev, significant]):
        single = stats.bootstrap_mean(column, n_bootstrap=300, seed=2)
        np.testing.assert_array_equal(both.draws[:, k], single.draws)
        assert both.sd[k] == single.sd and both.low[k] == single.low
    assert both.estimate[1] == pytest.approx(significant.mean(), rel=0, abs=0)  # a count over 80, one division


def test_bootstrap_edge_cases():
    empty = stats.bootstrap_mean(np.array([]), n_bootstrap=10)
    assert np.isnan(empty.mean) and np.isnan(empty.draws).all() and empty.draws.shape == (10,)
    with pytest.raises(InputError):
        stats.bootstrap_mean(np.array([1.0, np.nan]))


# ---------------------------------------------------------------- FDR


def test_fdr_bh_matches_scipy():
    rng = np.random.default_rng(6)
    p = np.concatenate([rng.uniform(0, 1e-3, 200), rng.uniform(size=1800)])
    for q in (0.01, 0.05, 0.2):
        expected = scipy.stats.false_discovery_control(p) <= q
        np.testing.assert_array_equal(stats.fdr_bh(p, q), expected)
    grid = p.reshape(40, 50)
    np.testing.assert_array_equal(stats.fdr_bh(grid), (scipy.stats.false_discovery_control(p) <= 0.05).reshape(40, 50))


@settings(max_examples=80, deadline=None)
@given(arrays(np.float64, st.integers(1, 60), elements=st.floats(0, 1)), st.sampled_from([0.01, 0.05, 0.1]))
def test_fdr_bh_property(p, q):
    np.testing.assert_array_equal(stats.fdr_bh(p, q), scipy.stats.false_discovery_control(p) <= q)


def test_fdr_bh_rejects_at_the_boundary():
    # p_(k) == k q / m exactly is rejected, as scipy's adjusted p <= q is
    for p in ([0.05], [0.03, 0.05], [0.0125, 0.5, 0.5, 0.5]):
        p = np.array(p)
        expected = scipy.stats.false_discovery_control(p) <= 0.05
        assert expected.any()
        np.testing.assert_array_equal(stats.fdr_bh(p), expected)


def test_fdr_bh_ignores_untested_voxels():
    p = np.array([1e-4, np.nan, 0.02, 0.5, np.nan])
    finite = ~np.isnan(p)
    expected = np.zeros(5, dtype=bool)
    expected[finite] = scipy.stats.false_discovery_control(p[finite]) <= 0.05
    np.testing.assert_array_equal(stats.fdr_bh(p), expected)


def test_bad_input_raises_input_error():
    with pytest.raises(InputError):
        stats.pearson_r(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(InputError):
        stats.correlation_p_value(0.5, 10, alternative="bigger")
    with pytest.raises(InputError):
        stats.fdr_bh(np.array([0.5, 1.5]))
