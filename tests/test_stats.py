"""Tests of the sweep statistics (missions/stats.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from missions.stats import mcnemar_exact, mean_std, paired_mean_difference, quantile_band, wilson_interval, z_value

# Published 95 % Wilson (score) intervals: Newcombe, Stat. Med. 17 (1998) 857, Table I, method 3
# (81/263, 15/148, 0/20, 1/29), and the textbook 0/10, 5/10, 10/10 cases.
PUBLISHED = [
    (81, 263, 0.2553, 0.3662),
    (15, 148, 0.0624, 0.1605),
    (0, 20, 0.0000, 0.1611),
    (1, 29, 0.0061, 0.1718),
    (0, 10, 0.0000, 0.2775),
    (5, 10, 0.2366, 0.7634),
    (10, 10, 0.7225, 1.0000),
]


@pytest.mark.parametrize("k,n,lo,hi", PUBLISHED)
def test_wilson_matches_published_values(k: int, n: int, lo: float, hi: float) -> None:
    low, high = wilson_interval(k, n)
    assert float(low) == pytest.approx(lo, abs=5e-5)
    assert float(high) == pytest.approx(hi, abs=5e-5)


@pytest.mark.parametrize("k,n", [(56, 70), (3, 70), (35, 70), (1, 2), (7, 9)])
def test_wilson_bounds_are_the_score_test_roots(k: int, n: int) -> None:
    """The bounds solve (k/n - p)^2 = z^2 p (1 - p) / n (the score test at its critical value)."""
    z = z_value(0.95)
    p_hat = k / n
    roots = np.sort(np.roots([1 + z * z / n, -(2 * p_hat + z * z / n), p_hat * p_hat]).real)
    low, high = wilson_interval(k, n)
    np.testing.assert_allclose([float(low), float(high)], roots, atol=1e-12)


def test_wilson_56_of_70() -> None:
    low, high = wilson_interval(56, 70)
    assert (round(float(low), 4), round(float(high), 4)) == (0.6918, 0.8770)


def test_wilson_vectorised_symmetric_and_contains_estimate() -> None:
    n = 70
    k = np.arange(n + 1)
    low, high = wilson_interval(k, n)
    assert low.shape == high.shape == (n + 1,)
    assert np.all((0 <= low) & (low <= k / n) & (k / n <= high) & (high <= 1))
    # Swapping successes and failures mirrors the interval about 1/2.
    np.testing.assert_allclose(low, 1.0 - high[::-1], atol=1e-12)
    # Wider with higher confidence, narrower with more trials.
    l99, h99 = wilson_interval(35, 70, 0.99)
    assert float(l99) < float(low[35]) and float(h99) > float(high[35])
    l2, h2 = wilson_interval(70, 140)
    assert float(h2 - l2) < float(high[35] - low[35])


@pytest.mark.parametrize("p", [0.1, 0.3, 0.5, 0.8])
def test_wilson_coverage_near_nominal(p: float) -> None:
    """Exact coverage (summed binomial pmf, no sampling) of the 95 % interval at n = 70."""
    n = 70
    k = np.arange(n + 1)
    low, high = wilson_interval(k, n)
    coverage = stats.binom.pmf(k, n, p)[(low <= p) & (p <= high)].sum()
    assert 0.92 < coverage < 0.98


def test_wilson_no_trials_and_bad_counts() -> None:
    low, high = wilson_interval(0, 0)
    assert math.isnan(float(low)) and math.isnan(float(high))
    with pytest.raises(ValueError):
        wilson_interval(5, 3)
    with pytest.raises(ValueError):
        wilson_interval(1, 3, confidence=1.0)


def test_mean_std_ignores_nan_and_uses_sample_std() -> None:
    rng = np.random.default_rng(4)
    x = rng.normal(0.55, 0.15, 200)
    with_nan = np.concatenate([x, [np.nan, np.nan]])
    m, s = mean_std(with_nan)
    assert float(m) == pytest.approx(x.mean())
    assert float(s) == pytest.approx(x.std(ddof=1))
    m2, s2 = mean_std(np.stack([x, x + 1.0]), axis=1)
    np.testing.assert_allclose(m2, [x.mean(), x.mean() + 1.0])
    np.testing.assert_allclose(s2, [x.std(ddof=1)] * 2)
    m1, s1 = mean_std([0.7])
    assert float(m1) == 0.7 and math.isnan(float(s1))


def test_quantile_band_orders_and_matches_numpy() -> None:
    rng = np.random.default_rng(5)
    series = np.cumsum(rng.exponential(1.0, (50, 30)), axis=1)
    mean, lo, hi = quantile_band(series)
    np.testing.assert_allclose(mean, series.mean(axis=0))
    np.testing.assert_allclose(lo, np.quantile(series, 0.1, axis=0))
    np.testing.assert_allclose(hi, np.quantile(series, 0.9, axis=0))
    assert np.all(lo <= mean) and np.all(mean <= hi)
    series[:, 3] = np.nan
    mean, lo, hi = quantile_band(series)
    assert math.isnan(mean[3]) and math.isnan(lo[3]) and math.isnan(hi[3]) and np.isfinite(mean[4])


def test_mcnemar_exact_against_binomial_test() -> None:
    for a, b in [(10, 2), (3, 3), (0, 7), (25, 11)]:
        expected = stats.binomtest(min(a, b), a + b, 0.5).pvalue
        assert mcnemar_exact(a, b) == pytest.approx(expected, rel=1e-12)
    assert mcnemar_exact(0, 0) == 1.0


def test_paired_mean_difference_t_interval_covers() -> None:
    """Seeded check: the 95 % interval of a paired shift covers the true shift about 95 % of the time."""
    rng = np.random.default_rng(6)
    covered = 0
    trials = 400
    for _ in range(trials):
        base = rng.uniform(0.3, 0.8, 20)  # environment effect, shared by the pair
        a = base + rng.normal(0, 0.05, 20)
        b = base + 0.3 + rng.normal(0, 0.05, 20)
        _, lo, hi = paired_mean_difference(a, b)
        covered += lo <= 0.3 <= hi
    # Binomial(400, 0.95) has sd 0.011: a 4-sd band.
    assert abs(covered / trials - 0.95) < 0.045
    mean, lo, hi = paired_mean_difference([1.0, np.nan], [2.0, 5.0])
    assert mean == 1.0 and math.isnan(lo) and math.isnan(hi)
