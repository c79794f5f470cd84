"""Error model of the measured viscosities: one-sigma errors of ln eta.

Given (a ``viscosity_err_Pa_s`` column: sigma(ln eta) = err/eta) or, when
absent, estimated model-free from the point-to-point scatter along each flow
curve (:func:`estimate_log_scatter`), in which case the fits rescale their
covariances by the reduced chi2.
"""
from __future__ import annotations

import math

import numpy as np

from .flowcurve import FlowCurves

__all__ = ["estimate_log_scatter", "log_errors", "scatter_pseudo_residuals"]


def estimate_log_scatter(curves: FlowCurves) -> float:
    """Model-free one-sigma scatter of ln eta, pooled over all flow curves.

    Gasser, Sroka & Jennen-Steinmetz (1986) pseudo-residuals in
    (x, y) = (ln Sigma_12, ln eta) along each curve: e_i = a_i y_{i-1} +
    b_i y_{i+1} - y_i, a_i = (x_{i+1} - x_i)/(x_{i+1} - x_{i-1}), b_i = 1 - a_i,
    with E[e_i^2] = (a_i^2 + b_i^2 + 1) sigma^2 for a locally linear trend.
    Curvature of the trend biases it upwards (slightly, on smooth curves).

    Returns:
      sigma of ln eta (dimensionless).
    """
    return scatter_pseudo_residuals(curves)[0]


def scatter_pseudo_residuals(curves: FlowCurves) -> tuple[float, int]:
    """:func:`estimate_log_scatter` and the number of pseudo-residuals it pools
    (what the goodness-of-fit test of an estimated-error fit counts as the
    scatter estimate's degrees of freedom)."""
    acc, count = 0.0, 0
    for p in curves.phi_values:
        idx = curves.curve_indices(p)
        if idx.size < 3:
            continue
        x = np.log(curves.stress[idx])
        y = np.log(curves.viscosity[idx])
        a = (x[2:] - x[1:-1]) / (x[2:] - x[:-2])
        b = 1.0 - a
        e = a * y[:-2] + b * y[2:] - y[1:-1]
        acc += float(np.sum(e**2 / (a**2 + b**2 + 1.0)))
        count += e.size
    if count == 0:
        raise ValueError(f"{curves.source}: no flow curve with 3 points to estimate the scatter from")
    return math.sqrt(acc / count), count


def log_errors(curves: FlowCurves) -> tuple[np.ndarray, bool, str]:
    """The error model of ln eta used by every fit to ``curves``.

    Returns:
      (sigma of ln eta (n,) per row, errors_given (the data carried a
      viscosity_err_Pa_s column), description of the error model).
    """
    if curves.viscosity_err is not None:
        return curves.log_viscosity_err, True, "given: viscosity_err_Pa_s, sigma(ln eta) = err/eta"
    s = estimate_log_scatter(curves)
    return np.full(curves.n_points, s), False, (
        f"estimated: no viscosity_err_Pa_s column; sigma(ln eta) = {s:.4g} from the point-to-point "
        "scatter along each flow curve (second differences, Gasser et al. 1986), pooled; "
        "covariances scaled by the reduced chi2"
    )

