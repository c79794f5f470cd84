"""Tests of jaxsusp.stats against closed forms for iid and AR(1) series."""
import numpy as np
import pytest
from scipy.signal import lfilter

from jaxsusp.stats import (
    autocorrelation,
    block_average,
    blocking_levels,
    integrated_autocorrelation_time,
    running_mean,
)


def ar1(rho, n, seed, sigma_e=1.0):
    """Stationary AR(1): x_t = rho x_{t-1} + e_t, var x = sigma_e^2 / (1 - rho^2)."""
    rng = np.random.default_rng(seed)
    e = sigma_e * rng.normal(size=n)
    e[0] /= np.sqrt(1.0 - rho**2)  # start in the stationary distribution
    return lfilter([1.0], [1.0, -rho], e)


def test_iid_gaussian_error_is_sigma_over_sqrt_n():
    n, sigma = 4096, 2.5
    ratios = []
    for seed in range(40):
        x = 3.0 + sigma * np.random.default_rng(seed).normal(size=n)
        b = block_average(x)
        assert b.converged and b.n == n
        ratios.append(b.stderr / (sigma / np.sqrt(n)))
    # Each estimate has a relative noise ~ 1/sqrt(2 n_blocks) ~ 6%; the seed mean is tight.
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.10)
    assert np.max(np.abs(np.array(ratios) - 1.0)) < 0.3


@pytest.mark.parametrize("rho", [0.5, 0.9])
def test_ar1_error_has_the_known_inflation(rho):
    # Var of the mean of a stationary AR(1): sigma^2/n (1 + rho)/(1 - rho) for n >> tau.
    n, sigma_e = 2**15, 1.0
    sigma = sigma_e / np.sqrt(1.0 - rho**2)
    exact = sigma / np.sqrt(n) * np.sqrt((1.0 + rho) / (1.0 - rho))
    ratios, n_eff = [], []
    for seed in range(20):
        b = block_average(ar1(rho, n, seed, sigma_e))
        assert b.converged
        ratios.append(b.stderr / exact)
        n_eff.append(b.n_eff)
    assert np.mean(ratios) == pytest.approx(1.0, abs=0.20)
    # n_eff = n (1 - rho)/(1 + rho).
    assert np.mean(n_eff) == pytest.approx(n * (1 - rho) / (1 + rho), rel=0.2)


def test_naive_error_underestimates_correlated_data():
    x = ar1(0.95, 2**14, 0)
    b = block_average(x)
    assert b.levels_stderr[0] == pytest.approx(np.std(x, ddof=1) / np.sqrt(x.size), rel=1e-12)
    assert b.stderr > 4.0 * b.levels_stderr[0]  # exact inflation sqrt(39) ~ 6.2


def test_blocking_levels_conserve_the_mean_of_power_of_two_series():
    x = np.random.default_rng(1).normal(size=1024)
    sizes, counts, errs, err_errs = blocking_levels(x)
    np.testing.assert_array_equal(sizes, 2 ** np.arange(10))
    np.testing.assert_array_equal(counts, 1024 // sizes)
    np.testing.assert_allclose(err_errs, errs / np.sqrt(2 * (counts - 1)))
    # Level 1 by hand: pairwise means.
    pairs = x.reshape(-1, 2).mean(1)
    assert errs[1] == pytest.approx(np.std(pairs, ddof=1) / np.sqrt(512), rel=1e-12)


def test_short_and_degenerate_series():
    b = block_average(np.random.default_rng(0).normal(size=10))
    assert not b.converged and np.isfinite(b.stderr) and b.stderr > 0
    c = block_average(np.full(100, 2.0))
    assert c.mean == 2.0 and c.stderr == 0.0
    # Strongly correlated and short: flagged, conservative (largest allowed level).
    x = ar1(0.999, 256, 0)
    d = block_average(x)
    assert not d.converged
    assert d.stderr == pytest.approx(np.max(d.levels_stderr[d.levels_block_size <= 256 // 8]))
    for bad in (np.ones(1), np.ones((4, 4)), np.array([1.0, np.nan, 2.0])):
        with pytest.raises(ValueError):
            block_average(bad)
    with pytest.raises(ValueError, match="min_blocks"):
        block_average(np.ones(10), min_blocks=1)


def test_running_mean():
    x = np.random.default_rng(2).normal(size=50)
    np.testing.assert_allclose(running_mean(x), [x[: i + 1].mean() for i in range(50)], rtol=1e-12)
    np.testing.assert_allclose(running_mean(x, 7), np.convolve(x, np.ones(7) / 7, "valid"), rtol=1e-12)
    assert running_mean(x, 50).shape == (1,)
    with pytest.raises(ValueError, match="window"):
        running_mean(x, 0)


def test_autocorrelation_and_tau_of_ar1():
    rho = 0.8
    x = ar1(rho, 2**17, 5)
    r = autocorrelation(x, 10)
    assert r[0] == 1.0
    np.testing.assert_allclose(r[1:6], rho ** np.arange(1, 6), atol=0.02)
    # tau_int = 1/2 + sum_{t>=1} rho^t = (1 + rho) / (2 (1 - rho)) = 4.5.
    tau = integrated_autocorrelation_time(x)
    assert tau == pytest.approx((1 + rho) / (2 * (1 - rho)), rel=0.1)
    # Both error estimates agree: stderr^2 = 2 tau var / n.
    b = block_average(x)
    assert b.stderr == pytest.approx(np.sqrt(2 * tau * np.var(x) / x.size), rel=0.15)
