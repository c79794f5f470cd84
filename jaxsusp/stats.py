"""Statistical errors of correlated time series (viscosity, N1, N2, <mu> over strain).

The observables of a sheared suspension are strongly correlated in strain (the
paper's characteristic strain gamma_c of figure 21 is O(0.1-1)), so the naive
standard error sigma / sqrt(n) underestimates the error of a time average by
sqrt(2 tau), tau the integrated autocorrelation time in samples.

:func:`block_average` implements the blocking transformation of Flyvbjerg &
Petersen (J. Chem. Phys. 91, 461, 1989): neighbouring samples are averaged
pairwise, level after level (block size B = 2^k); at each level the standard
error of the mean of the n_k block means is

    SE_k = sqrt( var_k / n_k ),  var_k with ddof = 1,
    with its own uncertainty  SE_k / sqrt(2 (n_k - 1)).

SE_k grows with B until blocks are longer than the correlation time and then
stays on a plateau, the true error. Plateau rule (Lee, Conduit, Nemec, Lopez
Rios & Drummond, Phys. Rev. E 83, 066706, 2011, eq. 14; Wolff, Comput. Phys.
Commun. 156, 143, 2004, eq. 47; the rule of the ``pyblock`` package): the
optimal block is the smallest B with

    B^3 > 2 n (SE_B / SE_0)^4,

i.e. B^3 > 2 n n_corr^2 with the correlation length n_corr = (SE_B/SE_0)^2
estimated at B itself. It balances the bias (~ n_corr / B) against the noise
(~ 1/sqrt(2 n / B)). The chosen level must keep at least ``min_blocks`` blocks;
if none does (series too short for its correlation), the estimate is not
converged: the largest SE_k among levels with >= ``min_blocks`` blocks is
returned (conservative) and ``converged`` is False. Series of fewer than
2 ``min_blocks`` samples get the naive error, also flagged unconverged.

The start-up transient (the contact network forming from a random packing)
is cut by :func:`mser_truncation`, the MSER-5 rule (White, Simulation 69,
323, 1997; Franklin & White, Proc. Winter Simulation Conf. 2008): batch the
series into means of 5 samples, and cut the d batches that minimise

    MSER(d) = sum_{j>d} (b_j - mean_{j>d} b)^2 / (m - d)^2,

the squared standard error of the remaining mean with its naive 1/(m - d)
count, over d in the first half of the series (MSER is unstable near the end,
where few batches remain); a cut at the end of that half means the series is
still drifting there: too short to tell the transient from the steady state.

Everything here is host-side NumPy (analysis of stored series).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "BlockAverage",
    "block_average",
    "blocking_levels",
    "running_mean",
    "autocorrelation",
    "integrated_autocorrelation_time",
    "mser_truncation",
]


class BlockAverage(NamedTuple):
    """Result of :func:`block_average`.

    Attributes:
      mean: sample mean of the whole series.
      stderr: standard error of the mean, corrected for correlation.
      stderr_err: uncertainty of ``stderr`` itself, stderr / sqrt(2 (n_blocks - 1)).
      n_eff: effective number of independent samples, var_0 / stderr^2.
      block_size: samples per block at the chosen level (2^level).
      n_blocks: number of blocks at the chosen level.
      converged: True if the plateau rule was satisfied (see the module docstring).
      n: number of samples used.
      levels_block_size: (K,) block size of every blocking level.
      levels_stderr: (K,) SE_k of every level.
      levels_stderr_err: (K,) uncertainty of SE_k.
    """

    mean: float
    stderr: float
    stderr_err: float
    n_eff: float
    block_size: int
    n_blocks: int
    converged: bool
    n: int
    levels_block_size: np.ndarray
    levels_stderr: np.ndarray
    levels_stderr_err: np.ndarray


def _as_series(x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"expected a 1-D time series, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("time series contains NaN or inf")
    return x


def blocking_levels(x):
    """Blocking transformation of a 1-D series (Flyvbjerg & Petersen 1989).

    Returns (block_size (K,), n_blocks (K,), stderr (K,), stderr_err (K,)) for
    levels k = 0..K-1 with at least 2 blocks; an odd trailing sample is dropped at
    each level (the mean of the whole series is unaffected by this choice).
    """
    x = _as_series(x)
    sizes, counts, errs, err_errs = [], [], [], []
    block, size = x, 1
    while block.shape[0] >= 2:
        m = block.shape[0]
        var = np.var(block, ddof=1)
        se = math.sqrt(var / m)
        sizes.append(size)
        counts.append(m)
        errs.append(se)
        err_errs.append(se / math.sqrt(2.0 * (m - 1)))
        half = m // 2
        block = 0.5 * (block[: 2 * half : 2] + block[1 : 2 * half : 2])
        size *= 2
    return (np.asarray(sizes, dtype=np.int64), np.asarray(counts, dtype=np.int64),
            np.asarray(errs), np.asarray(err_errs))


def block_average(x, min_blocks: int = 8) -> BlockAverage:
    """Mean and statistical error of a correlated series by block averaging.

    Args:
      x: (n,) samples at equal strain intervals (transient already discarded).
      min_blocks: fewest blocks a chosen level may have (>= 2).
    Returns:
      :class:`BlockAverage`; see the module docstring for the plateau rule.
    Raises:
      ValueError: not 1-D, fewer than 2 samples, NaN/inf, or min_blocks < 2.
    """
    x = _as_series(x)
    if min_blocks < 2:
        raise ValueError(f"min_blocks = {min_blocks} must be >= 2")
    n = x.shape[0]
    if n < 2:
        raise ValueError(f"block_average needs at least 2 samples, got {n}")
    mean = float(np.mean(x))
    sizes, counts, errs, err_errs = blocking_levels(x)
    var0 = float(np.var(x, ddof=1))
    se0 = errs[0]

    if se0 == 0.0:  # constant series: no fluctuation, exact mean
        return BlockAverage(mean, 0.0, 0.0, float(n), 1, n, True, n, sizes, errs, err_errs)

    allowed = counts >= min_blocks
    rule = sizes.astype(np.float64) ** 3 > 2.0 * n * (errs / se0) ** 4
    chosen = np.flatnonzero(allowed & rule)
    if chosen.size:
        k, converged = int(chosen[0]), True
    elif allowed.any():
        candidates = np.flatnonzero(allowed)
        k, converged = int(candidates[np.argmax(errs[candidates])]), False
    else:
        k, converged = 0, False
    stderr = float(errs[k])
    n_eff = var0 / stderr**2 if stderr > 0.0 else float(n)
    return BlockAverage(mean, stderr, float(err_errs[k]), float(n_eff), int(sizes[k]),
                        int(counts[k]), converged, n, sizes, errs, err_errs)


def running_mean(x, window: int | None = None) -> np.ndarray:
    """Running mean of a 1-D series.

    window None: cumulative mean, out[i] = mean(x[:i+1]), shape (n,).
    window w: trailing moving average over w samples, out[i] = mean(x[i:i+w]),
    shape (n - w + 1,).
    """
    x = _as_series(x)
    n = x.shape[0]
    csum = np.concatenate([[0.0], np.cumsum(x)])
    if window is None:
        return csum[1:] / np.arange(1, n + 1)
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or not 1 <= window <= n:
        raise ValueError(f"window = {window!r} must be an integer in [1, {n}]")
    return (csum[window:] - csum[:-window]) / window


def autocorrelation(x, max_lag: int | None = None) -> np.ndarray:
    """Normalised autocorrelation rho(t) = C(t) / C(0), t = 0..max_lag, by FFT.

    C(t) = (1/n) sum_{i<n-t} (x_i - m)(x_{i+t} - m) (the biased estimator, which
    keeps the estimate positive definite). max_lag None = n - 1.
    """
    x = _as_series(x)
    n = x.shape[0]
    max_lag = n - 1 if max_lag is None else int(max_lag)
    if not 0 <= max_lag < n:
        raise ValueError(f"max_lag = {max_lag} must lie in [0, {n - 1}]")
    d = x - x.mean()
    size = 1 << (2 * n - 1).bit_length()  # zero padding: linear, not circular, correlation
    spectrum = np.fft.rfft(d, size)
    c = np.fft.irfft(spectrum * np.conj(spectrum), size)[: max_lag + 1] / n
    if c[0] == 0.0:
        raise ValueError("autocorrelation of a constant series is undefined")
    return c / c[0]


def integrated_autocorrelation_time(x, c: float = 5.0) -> float:
    """Integrated autocorrelation time tau = 1/2 + sum_{t>=1} rho(t), in samples.

    Sokal's automatic window: the sum stops at the smallest W with W >= c tau(W)
    (Sokal, "Monte Carlo methods in statistical mechanics", 1997; c ~ 5 for
    roughly exponential decay). stderr^2 ~ 2 tau var / n.
    """
    rho = autocorrelation(x)
    tau = 0.5 + np.cumsum(rho[1:])
    windows = np.arange(1, rho.shape[0])
    ok = windows >= c * tau
    w = int(np.argmax(ok)) if ok.any() else tau.shape[0] - 1
    return float(tau[w])


def mser_truncation(x, batch: int = 5, max_fraction: float = 0.5) -> tuple[int, bool]:
    """Samples to discard as the start-up transient by the MSER rule (module docstring).

    Args:
      x: (n,) samples in order (e.g. chunk-averaged eta against strain).
      batch: samples per batch (5: MSER-5).
      max_fraction: the cut is searched over the first ``max_fraction`` of the series.
    Returns:
      (k, settled): discard x[:k] (k a multiple of ``batch``); settled is False
      when the best cut is the last one searched (the MSER statistic still
      falls at ``max_fraction``: the series drifts through its first part, and
      the transient may not be over).
    Raises:
      ValueError: not 1-D, NaN/inf, batch < 1, max_fraction outside (0, 1).
    """
    x = _as_series(x)
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch = {batch!r} must be a positive integer")
    if not 0.0 < max_fraction < 1.0:
        raise ValueError(f"max_fraction = {max_fraction!r} must lie in (0, 1)")
    m = x.shape[0] // batch
    if m < 4:
        return 0, False
    b = x[: m * batch].reshape(m, batch).mean(axis=1)
    # Suffix sums: MSER(d) for every d at once.
    tail_sum = np.cumsum(b[::-1])[::-1]
    tail_sq = np.cumsum((b * b)[::-1])[::-1]
    count = np.arange(m, 0, -1, dtype=np.float64)
    ss = tail_sq - tail_sum**2 / count
    mser = np.maximum(ss, 0.0)[: m - 1] / count[: m - 1] ** 2  # at least two batches kept
    d_max = int(max_fraction * m)
    d = int(np.argmin(mser[: d_max + 1]))
    return d * batch, d < d_max
