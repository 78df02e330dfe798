"""encoding.reliability against scipy, closed forms and simulated ground truth."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.stats
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from encoding import reliability as rel
from encoding.errors import InputError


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


# ---------------------------------------------------------------- p_SNR


def test_p_snr_anova_matches_f_oneway_per_voxel():
    responses, _, _ = simulate([0.0, 0.3, 1.0], 15, n_images=12, n_repeats=3, seed=1)
    np.testing.assert_allclose(rel.p_snr(responses), f_oneway_per_voxel(responses), rtol=1e-9, atol=0)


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
    # rtol 1e-9: both compute the F statistic in float64 from a few exact sums; the p-values
    # differ by the F distribution's evaluation (scipy.special's betainc, ~1e-14 relative)
    # and the different order of the sums, far inside it.
    np.testing.assert_allclose(got[~constant], expected[~constant], rtol=1e-9, atol=1e-15)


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
    exact = np.mean(np.array(f_all) >= f_obs * (1 - 1e-12))
    n_perm = 20000
    p = rel.p_snr(x, method="permutation", n_permutations=n_perm, seed=3)[0]
    se = np.sqrt(exact * (1 - exact) / n_perm)
    assert abs(p - exact) < 5 * se + 1 / n_perm


def test_p_snr_permutation_agrees_with_anova_and_chunking():
    responses, _, _ = simulate([0.0, 0.2, 0.4], 10, n_images=30, n_repeats=2, seed=4)
    n_perm = 2000
    p_perm = rel.p_snr(responses, method="permutation", n_permutations=n_perm, seed=0)
    p_anova = rel.p_snr(responses)
    # Gaussian data: the permutation null approaches the F distribution; the
    # Monte-Carlo sd of p is at most 0.5 / sqrt(n_perm) = 0.011.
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
    # Signal variance is clipped at 0: about half the voxels estimate exactly 0.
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
    np.testing.assert_allclose(ev, voxelwise_tutorials_ev(responses), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(raw, voxelwise_tutorials_ev(responses, False), rtol=1e-10, atol=1e-12)
    for level in levels:
        sel = true_snr == level
        truth = level ** 2 / (1 + level ** 2)
        assert abs(ev[sel].mean() - truth) < 0.01
        # without the correction the estimate carries the (1 - ev) / R bias
        assert abs(raw[sel].mean() - (truth + (1 - truth) / n_repeats)) < 0.01


def test_noise_ceiling_r_closed_form_and_simulation():
    snr_true = np.array([0.3, 1.0, 2.0])
    f = snr_true ** 2 / (1 + snr_true ** 2)
    np.testing.assert_allclose(rel.noise_ceiling_r(f), np.sqrt(f))
    for k in (1, 2, 12):
        # corr(signal, mean of k presentations) = snr / sqrt(snr^2 + 1/k)
        np.testing.assert_allclose(rel.noise_ceiling_r(f, k), snr_true / np.sqrt(snr_true ** 2 + 1 / k))
    out = rel.noise_ceiling_r(np.array([-0.2, 0.0, np.nan]))
    assert out[0] == 0 and out[1] == 0 and np.isnan(out[2])

    # and a perfect model's r against a 12-repeat mean reaches that ceiling
    responses, true_snr, signal = simulate([1.0], 500, n_images=200, n_repeats=12, seed=8)
    mean = responses.mean(axis=0)
    r = np.array([np.corrcoef(signal[:, v], mean[:, v])[0, 1] for v in range(mean.shape[1])])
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
    np.testing.assert_allclose(result.p_snr[~bad], f_oneway_per_voxel(good), rtol=1e-9)
    np.testing.assert_allclose(result.snr[~bad], rel.snr(good), rtol=1e-12)
    np.testing.assert_allclose(result.explainable_variance[~bad], voxelwise_tutorials_ev(good), rtol=1e-10)

    perm = rel.reliability(responses, method="permutation", n_permutations=200, seed=2)
    np.testing.assert_array_equal(perm.p_snr, rel.p_snr(responses, "permutation", 200, seed=2))


def test_zero_noise_voxel_is_usable_and_maximally_reliable():
    x = np.repeat(np.arange(5.0)[None, :, None], 3, axis=0)  # identical repeats
    assert rel.usable_voxels(x)[0]
    assert rel.p_snr(x)[0] == 0 and np.isinf(rel.snr(x)[0])
    assert rel.explainable_variance(x)[0] == pytest.approx(1.0)


@pytest.mark.parametrize("shape", [(10, 4), (1, 10, 4), (3, 1, 4)])
def test_bad_shapes_raise_input_error(shape):
    with pytest.raises(InputError):
        rel.reliability(np.zeros(shape))


def test_unknown_method_raises_input_error():
    with pytest.raises(InputError):
        rel.p_snr(np.zeros((2, 3, 4)), method="bootstrap")
