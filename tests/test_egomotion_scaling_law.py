import numpy as np
import pytest
from scipy import stats

from features.egomotion.scaling import fit_power_law


def test_power_law_matches_scipy_and_recovers_a_known_exponent():
    rng = np.random.default_rng(0)
    pairs = np.repeat([70_000, 211_000, 500_000, 1_000_000], 3)
    errors = 2.0 * pairs**-0.3 * np.exp(rng.normal(0, 0.05, pairs.size))
    law = fit_power_law(pairs, errors)
    ref = stats.linregress(np.log10(pairs), np.log10(errors))
    assert law.exponent == pytest.approx(-ref.slope, rel=1e-12)
    assert law.exponent_se == pytest.approx(ref.stderr, rel=1e-12)
    assert law.intercept == pytest.approx(ref.intercept, rel=1e-12)
    assert abs(law.exponent - 0.3) < 3 * law.exponent_se
    mean, low, high = law.at(5_000_000)
    assert low < mean < high and mean == pytest.approx(10 ** (ref.intercept + ref.slope * np.log10(5e6)))


def test_power_law_interval_covers_the_truth_at_its_nominal_rate():
    # the 95% interval of the extrapolated mean holds the true value in ~95% of noisy draws (at several seeds)
    pairs = np.repeat([250_000, 500_000, 750_000, 1_000_000], 3)
    truth = 2.0 * 5e6**-0.3
    covered = []
    for seed in range(400):
        rng = np.random.default_rng(seed)
        _, low, high = fit_power_law(pairs, 2.0 * pairs**-0.3 * np.exp(rng.normal(0, 0.1, pairs.size))).at(5e6)
        covered.append(low <= truth <= high)
    assert 0.91 <= np.mean(covered) <= 0.99


def test_power_law_refuses_one_pair_count():
    with pytest.raises(ValueError):
        fit_power_law([1e6, 1e6, 1e6], [0.1, 0.11, 0.12])
