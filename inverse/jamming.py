"""Per-stress jamming: alpha0(Sigma), phi_m(Sigma) and mu_eff(Fn) from the data (figures 12, 13, 17).

At each stress level eq. 3.1, eta_S = alpha0/(1 - phi/phi_m)^2, is fitted over
the volume fractions whose flow curves span the level, and eq. 3.2 is
inverted for the effective friction coefficient (:func:`per_stress_jamming`).
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.closure import TABLE3, ClosureParams, inverse_phi_m
from jaxsusp.least_squares import laplace_covariance, levenberg_marquardt, require_x64

from .errors import log_errors
from .flowcurve import FlowCurves
from .jsonio import json_array
from .prior import CLOSURE_FIELDS
from .problem import JAMMED_LOG_MISFIT

__all__ = ["JammingTable", "per_stress_jamming"]


@dataclasses.dataclass(frozen=True)
class JammingTable:
    """Eq. 3.1 fitted over phi at each stress level (figures 12, 13, 17).

    Shapes (L,) for L stress levels. NaN where undefined.

    Attributes:
      stress: stress level Sigma_12 [Pa].
      reduced_stress: Sigma_12/Sigma_c (NaN if no Sigma_c was given).
      n_phi: number of volume fractions used at the level.
      alpha0, alpha0_err: prefactor of eq. 3.1.
      phi_m, phi_m_err: jamming fraction of eq. 3.1.
      chi2: weighted misfit of the level's fit (n_phi - 2 dof).
      invertible: phi_m_inf < phi_m < phi_m0 (eq. 3.2 invertible).
      mu_eff, mu_eff_err: eq. 3.2 inverted, linear error propagation.
      mu_eff_lo, mu_eff_hi: mu at phi_m +- phi_m_err (0 / inf at the window's ends).
      fn: Fn = 6 pi a1^2 Sigma_12/stress_scale [N] (eq. 3.5, figure 17).
      error_model: how sigma(ln eta) was obtained.
      fn_err: one-sigma error of fn from that of stress_scale (zeros when
        stress_scale is taken as exact).
      flags: (L,) per level, a comma-separated list of problems ("" if none):
        "phi_m>1" (unphysical), "phi_m at bound" (phi_m within its error, or
        1e-3, of the level's largest phi: the fit's constraint), "misfit"
        (the level's chi2 p-value below 1e-3/L: the L levels tested together),
        "not determined" (alpha0 or the error of phi_m not finite).
      warnings: the flags summarised over the levels (printed and in the JSON).
    """

    stress: np.ndarray
    reduced_stress: np.ndarray
    n_phi: np.ndarray
    alpha0: np.ndarray
    alpha0_err: np.ndarray
    phi_m: np.ndarray
    phi_m_err: np.ndarray
    chi2: np.ndarray
    invertible: np.ndarray
    mu_eff: np.ndarray
    mu_eff_err: np.ndarray
    mu_eff_lo: np.ndarray
    mu_eff_hi: np.ndarray
    fn: np.ndarray
    error_model: str
    fn_err: np.ndarray | None = None
    flags: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()

    def to_dict(self) -> dict:
        """JSON-ready dict of lists (null for NaN/inf: for mu_eff_hi it means unbounded)."""
        out = {
            "stress_Pa": json_array(self.stress),
            "reduced_stress": json_array(self.reduced_stress),
            "n_phi": [int(v) for v in self.n_phi],
            "alpha0": json_array(self.alpha0),
            "alpha0_err": json_array(self.alpha0_err),
            "phi_m": json_array(self.phi_m),
            "phi_m_err": json_array(self.phi_m_err),
            "chi2": json_array(self.chi2),
            "invertible": [bool(v) for v in self.invertible],
            "mu_eff": json_array(self.mu_eff),
            "mu_eff_err": json_array(self.mu_eff_err),
            "mu_eff_lo": json_array(self.mu_eff_lo),
            "mu_eff_hi": json_array(self.mu_eff_hi),
            "Fn_N": json_array(self.fn),
            "Fn_err_N": json_array(self.fn_err if self.fn_err is not None else np.zeros_like(self.fn)),
            "error_model": self.error_model,
            "flags": list(self.flags),
            "warnings": list(self.warnings),
        }
        return out


def _default_levels(curves: FlowCurves) -> np.ndarray:
    """The common stress grid if every curve was measured at the same stresses;
    otherwise a log-spaced grid over the union of the curves' ranges, as many
    levels as the median curve has points (levels spanned by too few curves
    are dropped later)."""
    grids = [curves.stress[curves.curve_indices(p)] for p in curves.phi_values]
    first = grids[0]
    if all(g.shape == first.shape and np.allclose(g, first, rtol=1e-9, atol=0.0) for g in grids):
        return first.copy()
    n = int(np.median([g.size for g in grids]))
    return np.logspace(np.log10(curves.stress.min()), np.log10(curves.stress.max()), n)


def _interpolate_levels(curves: FlowCurves, sigma_log: np.ndarray, levels: np.ndarray):
    """ln eta and sigma(ln eta) of every curve at every level, (L, P), and validity.

    Linear in (ln Sigma, ln eta) between the two bracketing points, no
    extrapolation; sigma^2 = w^2 s_a^2 + (1 - w)^2 s_b^2 (independent points).
    """
    phis = curves.phi_values
    L, P = levels.size, phis.size
    log_eta = np.zeros((L, P))
    sig = np.ones((L, P))
    valid = np.zeros((L, P), dtype=bool)
    x_levels = np.log(levels)
    for j, p in enumerate(phis):
        idx = curves.curve_indices(p)
        x = np.log(curves.stress[idx])
        y = np.log(curves.viscosity[idx])
        s = sigma_log[idx]
        tol = 1e-12 * max(1.0, abs(x[0]), abs(x[-1]))
        if idx.size == 1:
            # A one-point curve spans only its own stress.
            valid[:, j] = np.abs(x_levels - x[0]) <= tol
            log_eta[:, j], sig[:, j] = y[0], s[0]
            continue
        inside = (x_levels >= x[0] - tol) & (x_levels <= x[-1] + tol)
        k = np.clip(np.searchsorted(x, x_levels) - 1, 0, x.size - 2)
        w = np.clip((x[k + 1] - x_levels) / (x[k + 1] - x[k]), 0.0, 1.0)
        log_eta[:, j] = w * y[k] + (1 - w) * y[k + 1]
        sig[:, j] = np.sqrt((w * s[k]) ** 2 + ((1 - w) * s[k + 1]) ** 2)
        valid[:, j] = inside
    return log_eta, sig, valid


def _solve2(a, b):
    """Solve the 2x2 symmetric systems a (..., 2, 2) x = b (..., 2) (Cramer's rule)."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    x0 = (a[..., 1, 1] * b[..., 0] - a[..., 0, 1] * b[..., 1]) / det
    x1 = (a[..., 0, 0] * b[..., 1] - a[..., 1, 0] * b[..., 0]) / det
    return jnp.stack([x0, x1], axis=-1)


def _level_residuals(q, phi, log_eta, w):
    """Eq. 3.1 at one level: residuals (P,) r_j = (y_j - ln alpha0 + 2 ln(1 - phi_j/phi_m)) w_j
    at q = (ln alpha0, phi_m), and the analytic Jacobian (P, 2): dr/d ln alpha0 = -w,
    dr/d phi_m = -2 w phi/(phi_m (phi_m - phi)). A point at or beyond phi_m gets the
    constant misfit JAMMED_LOG_MISFIT w."""
    pm = q[1]
    x = 1.0 - phi / pm
    ok = (x > 0) | (w == 0)
    x_safe = jnp.where(x > 0, x, 1.0)
    r = jnp.where(ok, (log_eta - q[0] + 2.0 * jnp.log(x_safe)) * w, JAMMED_LOG_MISFIT * w)
    gap = jnp.where(x > 0, pm - phi, 1.0)
    jac = jnp.stack([-w, jnp.where(ok, -2.0 * w * phi / (pm * gap), 0.0)], axis=-1)
    return r, jac


def _linearised_start(phi, log_eta, w, phi_max):
    """Start q (L, 2): the weighted linear fit of eta_S^(-1/2) = alpha0^(-1/2) (1 - phi/phi_m)
    (sigma_z = z sigma/2), phi_m kept above the largest phi of the level."""
    z = jnp.exp(-0.5 * log_eta)
    wz = (2.0 * w / z) ** 2
    design = jnp.stack([jnp.ones_like(phi), phi], axis=-1)  # (P, 2)
    a_lin = jnp.einsum("lp,pi,pj->lij", wz, design, design)
    coef = _solve2(a_lin, jnp.einsum("lp,pi,lp->li", wz, design, z))
    slope_ok = coef[:, 1] < 0
    pm0 = -coef[:, 0] / jnp.where(slope_ok, coef[:, 1], -1.0)
    pm0 = jnp.where(slope_ok & (pm0 > phi_max + 1e-3), pm0, phi_max + 0.05)
    x0 = 1.0 - phi / pm0[:, None]
    la0 = jnp.sum(w**2 * (log_eta + 2.0 * jnp.log(jnp.where(x0 > 0, x0, 1.0))), axis=-1) / jnp.sum(w**2, axis=-1)
    return jnp.stack([la0, pm0], axis=-1)


@partial(jax.jit, static_argnames="n_iter")
def _fit_levels(phi, log_eta, sigma, valid, n_iter: int = 60):
    """Eq. 3.1 at every level: n_iter Levenberg-Marquardt steps in q = (ln alpha0, phi_m)
    from the linearised start (:func:`jaxsusp.least_squares.levenberg_marquardt`, plain
    Marquardt scaling, trials with phi_m at or below the level's largest phi rejected).

    Args:
      phi: (P,) volume fractions; log_eta, sigma, valid: (L, P).
    Returns:
      q (L, 2), covariance (L, 2, 2) = (J^T J)^-1, chi2 (L,).
    """
    w = jnp.where(valid, 1.0 / sigma, 0.0)
    phi_max = jnp.max(jnp.where(valid, phi, 0.0), axis=-1)  # (L,)

    def fit_level(q0, y, wl, pmax):
        return levenberg_marquardt(lambda q: _level_residuals(q, phi, y, wl), q0, max_iter=n_iter, rtol=None,
                                   feasible=lambda q: q[1] > pmax, floor=0.0, tiny=0.0)

    res = jax.vmap(fit_level)(_linearised_start(phi, log_eta, w, phi_max), log_eta, w, phi_max)
    info = jnp.einsum("lpi,lpj->lij", res.jacobian, res.jacobian)
    return res.theta, laplace_covariance(info)[0], res.chi2


@jax.jit
def _invert_jamming(pm, pm_err, closure):
    """mu_eff = eq. 3.2 inverted at pm (L,), d mu/d phi_m, and mu at pm -+ pm_err."""
    inv = lambda v: inverse_phi_m(v, closure)  # noqa: E731
    mu, dmu = jax.jvp(inv, (pm,), (jnp.ones_like(pm),))
    return mu, dmu, inv(pm + pm_err), inv(pm - pm_err)


#: Family-wise p-value of the levels' chi2 (each level tested at LEVEL_P_REJECT/L)
#: below which an eq. 3.1 fit is flagged as a misfit.
LEVEL_P_REJECT = 1e-3


def _level_flags(levels, pm, pm_err, chi2, valid, phis, alpha0) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Per-level flags of the eq. 3.1 fits and their summary as warnings."""
    from scipy import stats

    phi_max = np.max(np.where(valid, phis[None, :], 0.0), axis=1)
    n_phi = valid.sum(axis=1)
    dof = n_phi - 2
    p_level = np.where(dof > 0, stats.chi2.sf(np.asarray(chi2, float), np.maximum(dof, 1)), 1.0)
    rows = []
    for k in range(levels.size):
        f = []
        if not (np.isfinite(alpha0[k]) and np.isfinite(pm[k]) and np.isfinite(pm_err[k])):
            f.append("not determined")
        if not np.isfinite(pm[k]) or pm[k] > 1.0:
            f.append("phi_m>1")
        elif pm[k] - phi_max[k] <= max(1e-3, float(pm_err[k]) if np.isfinite(pm_err[k]) else 0.0):
            f.append("phi_m at bound")
        if not p_level[k] >= LEVEL_P_REJECT / max(levels.size, 1):
            f.append("misfit")
        rows.append(",".join(f))
    warnings = []
    for flag, text in (("not determined", "eq. 3.1 fit not determined (alpha0 or the error of phi_m not finite)"),
                       ("phi_m>1", "phi_m > 1 (unphysical: a volume fraction)"),
                       ("phi_m at bound", "phi_m at its bound, the largest phi of the level (not a measured "
                        "jamming fraction)"),
                       ("misfit", f"eq. 3.1 does not describe the data (chi2 p-value < {LEVEL_P_REJECT:g}/L, "
                        "L levels tested together)")):
        hit = [k for k, r in enumerate(rows) if flag in r.split(",")]
        if hit:
            where = ", ".join(f"{levels[k]:.3g}" for k in hit[:5]) + (", ..." if len(hit) > 5 else "")
            warnings.append(f"{text} at {len(hit)} of {levels.size} stress levels (Sigma = {where} Pa)")
    return tuple(rows), tuple(warnings)


def per_stress_jamming(
    curves: FlowCurves,
    *,
    closure: ClosureParams = TABLE3,
    stress_levels=None,
    sigma_c: float | None = None,
    min_phi: int = 3,
    stress_scale_err: float = 0.0,
) -> JammingTable:
    """alpha0(Sigma) and phi_m(Sigma) from the data, then mu_eff and Fn (figs 12, 13, 17).

    At each stress level, every flow curve that spans it contributes ln eta
    (its own point, or linear interpolation in ln-ln between its two
    neighbours); eq. 3.1, eta_S = alpha0/(1 - phi/phi_m)^2, is fitted over
    phi by weighted least squares in ln eta_S (Levenberg-Marquardt from the
    linearised fit of eta_S^(-1/2) against phi), with errors from (J^T W J)^-1.
    Where phi_m_inf < phi_m < phi_m0, eq. 3.2 is inverted
    (:func:`jaxsusp.closure.inverse_phi_m`) for mu_eff, its error propagated
    linearly, and mapped to Fn = 6 pi a1^2 Sigma_12/stress_scale (eq. 3.5).

    Args:
      curves: validated flow curves, no apparent rows.
      closure: constants of eq. 3.2 used to invert phi_m (Table 3).
      stress_levels: (L,) stresses [Pa]; default: the curves' common stress
        grid, or (when they differ, e.g. after Mooney-Rabinowitsch) a
        log-spaced grid over their range with the median curve's point count.
      sigma_c: if given [Pa], fills ``reduced_stress`` = Sigma_12/Sigma_c.
      min_phi: fewest volume fractions per level (levels with fewer dropped).
      stress_scale_err: one-sigma error of closure.stress_scale (e.g. the
        posterior of a fit with a closure prior), propagated to Fn.
    Errors: the data's errors, or the pooled scatter estimate of
    :func:`estimate_log_scatter` when absent (not rescaled per level).
    """
    require_x64("inverse.per_stress_jamming")
    if np.any(curves.apparent):
        raise ValueError(f"{curves.source}: apparent rim values present; apply correct_rim_values first")
    if not (math.isfinite(stress_scale_err) and stress_scale_err >= 0):
        raise ValueError(f"stress_scale_err = {stress_scale_err!r} must be finite and >= 0")
    if min_phi < 3:
        raise ValueError(f"min_phi = {min_phi}: eq. 3.1 has two parameters, at least 3 volume fractions are needed")
    phis = curves.phi_values
    if phis.size < min_phi:
        raise ValueError(
            f"{curves.source}: {phis.size} volume fraction(s); fitting eq. 3.1 over phi needs at least {min_phi}"
        )
    sigma_log, _, error_model = log_errors(curves)
    if stress_levels is None:
        levels = _default_levels(curves)
    else:
        levels = np.asarray(stress_levels, dtype=float).ravel()
        if not (np.all(np.isfinite(levels)) and np.all(levels > 0)):
            raise ValueError("stress_levels must be finite and positive [Pa]")
    log_eta, sig, valid = _interpolate_levels(curves, sigma_log, levels)
    keep = valid.sum(axis=1) >= min_phi
    if not np.any(keep):
        raise ValueError(f"{curves.source}: no stress level is spanned by {min_phi} or more flow curves")
    levels, log_eta, sig, valid = levels[keep], log_eta[keep], sig[keep], valid[keep]
    log_eta_rel = log_eta - math.log(curves.eta0)
    q, cov, chi2 = (np.asarray(a) for a in _fit_levels(jnp.asarray(phis), jnp.asarray(log_eta_rel),
                                                       jnp.asarray(sig), jnp.asarray(valid)))
    alpha0 = np.exp(q[:, 0])
    alpha0_err = alpha0 * np.sqrt(np.clip(cov[:, 0, 0], 0, None))
    pm = q[:, 1]
    pm_err = np.sqrt(np.clip(cov[:, 1, 1], 0, None))

    c = ClosureParams(**{f: float(getattr(closure, f)) for f in CLOSURE_FIELDS})
    invertible = (pm > c.phi_m_inf) & (pm < c.phi_m0)
    pm_safe = np.where(invertible, pm, 0.5 * (c.phi_m_inf + c.phi_m0))
    mu, dmu, mu_lo, mu_hi = (np.asarray(a) for a in _invert_jamming(jnp.asarray(pm_safe), jnp.asarray(pm_err), c))
    flags, table_warnings = _level_flags(levels, pm, pm_err, chi2, valid, phis, alpha0)
    nan = np.full(levels.shape, np.nan)
    fn = 6.0 * math.pi * curves.a1**2 * levels / c.stress_scale
    return JammingTable(
        stress=levels,
        reduced_stress=levels / sigma_c if sigma_c is not None else nan,
        n_phi=valid.sum(axis=1),
        alpha0=alpha0,
        alpha0_err=alpha0_err,
        phi_m=pm,
        phi_m_err=pm_err,
        chi2=chi2,
        invertible=invertible,
        mu_eff=np.where(invertible, mu, np.nan),
        mu_eff_err=np.where(invertible, np.abs(dmu) * pm_err, np.nan),
        mu_eff_lo=np.where(invertible, mu_lo, np.nan),
        mu_eff_hi=np.where(invertible, mu_hi, np.nan),
        fn=fn,
        error_model=error_model,
        fn_err=fn * (stress_scale_err / c.stress_scale),
        flags=flags,
        warnings=table_warnings,
    )

