"""Statistics of Monte Carlo sweeps (thesis Figures 16, 24, 25).

Small pure functions on numpy arrays:

* :func:`wilson_interval`: the Wilson score interval of a binomial
  proportion, the confidence interval drawn on the success rates of thesis
  Figure 16 (70 runs per point, where the normal "Wald" interval collapses
  to zero width at 0 % and 100 %);
* :func:`mean_std`: mean and sample standard deviation over runs (the
  mean and spread of the link probability, Figure 24);
* :func:`quantile_band`: mean and a quantile band of time series over runs
  (the cumulative Fisher information, Figure 25);
* :func:`mcnemar_exact`: the exact McNemar test of two objectives scored on
  the same (paired) environments;
* :func:`paired_mean_difference`: the mean of paired differences with its
  Student-t interval (comm-aware on minus off, environment by environment).
"""

from __future__ import annotations

import math
from types import ModuleType

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["z_value", "wilson_interval", "mean_std", "quantile_band", "mcnemar_exact",
           "paired_mean_difference"]

_F64 = NDArray[np.float64]


def _scipy_stats() -> ModuleType:
    """scipy.stats, imported on first use: it costs ~0.6 s, and every ``cotrack`` command
    (``--help`` included) imports this module through the sweep's subcommand."""
    from scipy import stats

    return stats


def z_value(confidence: float = 0.95) -> float:
    """Two-sided standard normal quantile ``z = Phi^-1((1 + confidence) / 2)`` (1.95996 for 95 %)."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1) (got {confidence!r})")
    return float(_scipy_stats().norm.ppf(0.5 * (1.0 + confidence)))


def wilson_interval(successes: ArrayLike, n: ArrayLike, confidence: float = 0.95) -> tuple[_F64, _F64]:
    """Wilson score interval of a binomial proportion (Wilson 1927; Newcombe 1998, method 3).

    The interval is the set of ``p`` whose score test does not reject
    ``k`` successes in ``n`` trials, i.e. the roots of ``(k/n - p)^2 = z^2
    p (1 - p) / n``::

        centre = (p_hat + z^2 / (2 n)) / (1 + z^2 / n)
        half   = z / (1 + z^2 / n) * sqrt(p_hat (1 - p_hat) / n + z^2 / (4 n^2))

    It stays inside [0, 1], has a non-zero width at 0 and n successes, and
    covers close to the nominal level for the 70 runs per case of thesis
    Figure 16.

    Parameters
    ----------
    successes, n : array_like of int
        Successes and trials (broadcast together); ``0 <= successes <= n``.
    confidence : float
        Two-sided level (0.95 for the 95 % interval).

    Returns
    -------
    low, high : ndarray
        Bounds, shape of the broadcast inputs (0-d arrays for scalars); NaN
        where ``n == 0`` (no runs, no information).
    """
    k = np.asarray(successes, dtype=float)
    m = np.asarray(n, dtype=float)
    if np.any(k < 0) or np.any(k > m):
        raise ValueError("need 0 <= successes <= n")
    z = z_value(confidence)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = k / m
        denom = 1.0 + z * z / m
        centre = (p + z * z / (2.0 * m)) / denom
        half = z / denom * np.sqrt(p * (1.0 - p) / m + z * z / (4.0 * m * m))
    low = np.where(m > 0, np.clip(centre - half, 0.0, 1.0), np.nan)
    high = np.where(m > 0, np.clip(centre + half, 0.0, 1.0), np.nan)
    # At k = 0 (k = n) the lower (upper) root is exactly 0 (1); pin it against rounding.
    low = np.where((m > 0) & (k == 0), 0.0, low)
    high = np.where((m > 0) & (k == m), 1.0, high)
    return low, high


def mean_std(values: ArrayLike, axis: int | None = None, ddof: int = 1) -> tuple[_F64, _F64]:
    """Mean and standard deviation ignoring NaN (runs without a value).

    ``ddof = 1``: the sample standard deviation over runs, an estimate of
    the spread between environments (thesis Figure 24). NaN where fewer than
    ``ddof + 1`` values exist.
    """
    v = np.asarray(values, dtype=float)
    count = np.sum(~np.isnan(v), axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        total = np.nansum(v, axis=axis)
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
        dev = v - (np.expand_dims(mean, axis) if axis is not None else mean)
        ss = np.nansum(dev * dev, axis=axis)
        std = np.where(count > ddof, np.sqrt(ss / np.maximum(count - ddof, 1)), np.nan)
    return np.asarray(mean, dtype=float), np.asarray(std, dtype=float)


def quantile_band(series: ArrayLike, low: float = 0.1, high: float = 0.9) -> tuple[_F64, _F64, _F64]:
    """Mean and the ``[low, high]`` quantile band over runs of time series on one grid.

    Parameters
    ----------
    series : array_like, shape (R, K)
        One row per run (NaN rows ignored per column).
    low, high : float
        Quantile levels (10-90 % by default, thesis Figure 25's band).

    Returns
    -------
    mean, q_low, q_high : ndarray, shape (K,)
        Linear-interpolation quantiles (numpy's default); NaN where a column
        has no value.
    """
    s = np.asarray(series, dtype=float)
    if s.ndim != 2:
        raise ValueError(f"series must be 2-D (runs, times) (got shape {s.shape})")
    if not 0.0 <= low <= high <= 1.0:
        raise ValueError("need 0 <= low <= high <= 1")
    if s.shape[0] == 0 or s.shape[1] == 0:
        nan = np.full(s.shape[1], np.nan)
        return nan, nan.copy(), nan.copy()
    mean, _ = mean_std(s, axis=0)
    with np.errstate(invalid="ignore"):
        empty = np.all(np.isnan(s), axis=0)
        filled = np.where(empty[None, :], 0.0, s)  # keep nanquantile quiet on empty columns
        q = np.nanquantile(filled, [low, high], axis=0)
    q[:, empty] = np.nan
    return mean, q[0], q[1]


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value for paired binary outcomes.

    Of the environments where exactly one of two methods succeeded,
    ``only_a`` favour A and ``only_b`` favour B; under the null hypothesis of
    equal success probabilities each discordant pair is a fair coin, so the
    p-value is ``min(1, 2 P[Binomial(only_a + only_b, 1/2) <= min(only_a, only_b)])``.
    Concordant environments carry no information about the difference.
    """
    if only_a < 0 or only_b < 0:
        raise ValueError("counts must be non-negative")
    n = int(only_a) + int(only_b)
    if n == 0:
        return 1.0
    return float(min(1.0, 2.0 * _scipy_stats().binom.cdf(min(only_a, only_b), n, 0.5)))


def paired_mean_difference(a: ArrayLike, b: ArrayLike, confidence: float = 0.95) -> tuple[float, float, float]:
    """Mean of ``b - a`` over pairs with both values, and its Student-t interval.

    Returns
    -------
    mean, low, high : float
        NaN when no pair exists; the interval is NaN with a single pair.
    """
    d = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    d = d[~np.isnan(d)]
    if d.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(d.mean())
    if d.size < 2:
        return mean, math.nan, math.nan
    sem = float(d.std(ddof=1)) / math.sqrt(d.size)
    t = float(_scipy_stats().t.ppf(0.5 * (1.0 + confidence), d.size - 1))
    return mean, mean - t * sem, mean + t * sem
