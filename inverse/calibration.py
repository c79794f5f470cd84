"""Closure calibration: the closure's own constants (the 1.69, Table 3) fitted to simulation points.

Least squares of the closure (stress_scale = the 1.69 and/or Table 3 fields,
log-transformed) against surrogate points in (phi, reduced stress or reduced
rate), weighted by the ensemble errors. ``ClosureCalibration.prior()`` hands
the result, with its covariance, to the rheometer fit
(:class:`inverse.ClosurePrior`): the closure fits the shape of the measured flow
curves, the simulations supply the 1.69 that turns the identified
Sigma_c x 1.69 into Sigma_c and Lc, with its error.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.closure import TABLE3, ClosureParams, viscosity_vs_rate, viscosity_vs_stress
from jaxsusp.least_squares import Damping, levenberg_marquardt, posterior

from .prior import CLOSURE_FIELDS, ClosurePrior
from .problem import JAMMED_LOG_MISFIT
from .surrogate import Surrogate

__all__ = ["CLOSURE_BOUND", "ClosureCalibration", "calibrate_closure"]

#: Closure constants are fitted within exp(+-CLOSURE_BOUND) of their start values.
CLOSURE_BOUND = 12.0


@dataclasses.dataclass(frozen=True)
class ClosureCalibration:
    """Closure constants fitted to simulation surrogate points (:func:`calibrate_closure`).

    Attributes:
      closure: ClosureParams with the fitted fields.
      free: names of the fitted fields; values, stderr: (F,) fitted values and
        one-sigma errors (from the ensemble errors; inf if not identified).
      stderr_scaled: stderr x sqrt(max(1, chi2/dof)) (dof > 0), honest when
        the model misses the points by more than their errors.
      covariance: (F, F) covariance of ln(field) (theta coordinates).
      observable: "eta" (eq. 3.3) or "mu_mean" (eq. 3.4 against <mu>).
      chi2, dof: sum of squared weighted residuals, points - F.
      residuals: (P,) weighted residuals in ln(observable).
      model: (P,) model values at the optimum.
      identifiability: rank analysis of J^T W J (:func:`jaxsusp.least_squares.laplace`), plus
        ``at_bound``: fields that ran to exp(+-12) of their start (the points
        do not constrain them; their error is reported as inf).
      converged: Levenberg-Marquardt converged inside the bounds.
    """

    closure: ClosureParams
    free: tuple
    values: np.ndarray
    stderr: np.ndarray
    stderr_scaled: np.ndarray
    covariance: np.ndarray
    observable: str
    chi2: float
    dof: int
    residuals: np.ndarray
    model: np.ndarray
    identifiability: dict
    converged: bool

    def prior(self, scaled: bool = True, source: str = "") -> ClosurePrior:
        """The fitted constants as a log-normal prior for :func:`inverse.fit_flow_curves`.

        Covariance of ln(field) from the calibration, times max(1, chi2/dof)
        when ``scaled`` (the default: where the closure misses the simulation
        points by more than their errors, the unscaled error would overstate
        what the simulations pin down). ValueError if a field was not
        identified or ran to its bound (no finite error to carry).

        Args:
          scaled: use the chi2-scaled covariance (stderr_scaled).
          source: description kept in the prior (default: a summary of the
            calibration: observable, points, chi2/dof).
        """
        bad = [f for f, e in zip(self.free, self.stderr) if not math.isfinite(e)]
        if bad:
            raise ValueError(f"closure calibration: {bad} not identified by the simulation points; "
                             "no prior can be made of it")
        factor = (self.stderr_scaled[0] / self.stderr[0]) ** 2 if scaled and self.stderr[0] > 0 else 1.0
        if not source:
            source = (f"closure calibrated against {self.residuals.size} simulation points ({self.observable}), "
                      f"chi2 = {self.chi2:.3g} for {self.dof} dof" + (", errors scaled by chi2/dof" if scaled else ""))
        return ClosurePrior(tuple(self.free), np.asarray(self.values), np.asarray(self.covariance) * factor, source)

    def summary(self) -> str:
        lines = [f"closure calibration against {self.residuals.size} simulation points ({self.observable})"]
        for name, v, e, es in zip(self.free, self.values, self.stderr, self.stderr_scaled):
            lines.append(f"  {name:<12} {v:.4g} +- {e:.3g} (scaled by chi2: +- {es:.3g})")
        lines.append(f"  chi2 = {self.chi2:.4g}, dof = {self.dof}")
        if self.identifiability.get("singular"):
            lines.append(f"  NOT IDENTIFIED: {', '.join(self.identifiability['unidentified'])}")
        if self.identifiability.get("at_bound"):
            lines.append(f"  RAN TO THE BOUND (not constrained): {', '.join(self.identifiability['at_bound'])}")
        return "\n".join(lines)


def _closure_model(theta, base: ClosureParams, free, phi, control, gam, sig, laws, observable):
    """(P,) model of the observable at closure constants exp(theta) for the free fields."""
    closure = dataclasses.replace(base, **{f: jnp.exp(theta[k]) for k, f in enumerate(free)})
    out = []
    for i in range(len(phi)):
        if observable == "mu_mean":
            out.append(laws[i].mu(sig[i] / closure.stress_scale, 1.0))
        elif control[i] == "rate":
            out.append(viscosity_vs_rate(phi[i], gam[i], laws[i], closure))
        else:
            out.append(viscosity_vs_stress(phi[i], sig[i], laws[i], closure))
    return jnp.stack(out)


def calibrate_closure(
    surrogate: Surrogate,
    free: Sequence[str] = ("stress_scale",),
    closure: ClosureParams = TABLE3,
    *,
    observable: str = "eta",
    max_iter: int = 100,
    tol: float = 1e-10,
) -> ClosureCalibration:
    """Fit closure constants (ln-transformed) to surrogate points, weighted by the ensemble errors.

    observable = "eta": chi2 = sum ((ln eta_sim - ln eta_closure)/(se/eta_sim))^2
    with eta_closure from eq. 3.3: ``viscosity_vs_rate(phi, Gamma)`` at
    rate-controlled points (the imposed Gamma) and ``viscosity_vs_stress(phi,
    eta_S Gamma)`` at stress-controlled ones (the imposed reduced stress), each
    with the point's own friction law (a constant law gives eq. 3.1).
    This is how the paper tuned the 1.69 ("in order the model to fit to the
    simulation", section 3.3).

    observable = "mu_mean": eq. 3.4 against the simulated mean friction
    coefficient, <mu> = law.mu(eta_S Gamma / stress_scale, 1) (figure 10: mu_eff
    is close to <mu>); only stress_scale can be free.

    Levenberg-Marquardt in theta = ln(field), boxed within exp(+-CLOSURE_BOUND) of
    the start (:func:`jaxsusp.least_squares.levenberg_marquardt`); covariance
    (J^T W J)^-1 with the rank analysis of :func:`jaxsusp.least_squares.posterior` (a field the points cannot see, e.g.
    stress_scale when every point is on the high-stress plateau of mu_eff, is
    reported as not identified).

    Args:
      surrogate: from :func:`flow_curve_surrogate` (with the observable recorded).
      free: closure fields to fit (:data:`inverse.CLOSURE_FIELDS`), at most P.
      closure: starting / fixed constants (Table 3 and 1.69).
      observable: "eta" or "mu_mean".
      max_iter, tol: LM iteration cap and relative chi2-change tolerance.
    """
    if not isinstance(surrogate, Surrogate):
        raise ValueError(f"surrogate must be a Surrogate (flow_curve_surrogate), got {type(surrogate).__name__}")
    if observable not in ("eta", "mu_mean"):
        raise ValueError(f"observable = {observable!r}: expected 'eta' or 'mu_mean'")
    if isinstance(free, str):
        raise ValueError(f"free must be a sequence of field names, got the string {free!r}")
    free = tuple(free)
    bad = [f for f in free if f not in CLOSURE_FIELDS]
    if bad or not free or len(set(free)) != len(free):
        raise ValueError(f"free = {free}: give distinct closure fields from {list(CLOSURE_FIELDS)}")
    if observable == "mu_mean" and free != ("stress_scale",):
        raise ValueError("observable='mu_mean' (eq. 3.4) involves only stress_scale: use free=('stress_scale',)")
    if observable not in surrogate.values:
        raise ValueError(f"the surrogate has no {observable!r} values; recorded: {list(surrogate.values)}")
    if not isinstance(closure, ClosureParams):
        raise ValueError(f"closure must be a ClosureParams, got {type(closure).__name__}")
    y, se = surrogate.values[observable], surrogate.stderr[observable]
    if not (np.all(np.isfinite(y)) and np.all(y > 0)):
        raise ValueError(f"{observable}: need finite positive simulated values, got {y}")
    if not (np.all(np.isfinite(se)) and np.all(se > 0)):
        raise ValueError(f"{observable}: need finite positive ensemble errors, got {se} (identical members?)")
    n_pts = surrogate.n_points
    if len(free) > n_pts:
        raise ValueError(f"free: {len(free)} fields cannot be fitted to {n_pts} points")
    if observable == "mu_mean" and any(law.kind == "constant" for law in surrogate.laws):
        raise ValueError("observable='mu_mean': a constant friction law does not depend on stress_scale")
    base = ClosureParams(**{f: float(getattr(closure, f)) for f in CLOSURE_FIELDS})
    data = (jnp.asarray(surrogate.phi), surrogate.control, jnp.asarray(surrogate.reduced_shear_rate),
            jnp.asarray(surrogate.reduced_stress), surrogate.laws)
    log_y, inv_s = jnp.asarray(np.log(y)), jnp.asarray(y / se)

    def residuals(theta):
        model = _closure_model(theta, base, free, *data, observable)
        ok = jnp.isfinite(model) & (model > 0)
        log_model = jnp.where(ok, jnp.log(jnp.where(ok, model, 1.0)), log_y + JAMMED_LOG_MISFIT)
        return (log_y - log_model) * inv_s

    def res_and_jac(t):
        return residuals(t), jax.jacfwd(residuals)(t)

    model_fn = jax.jit(lambda t: _closure_model(t, base, free, *data, observable))
    theta = np.log([float(getattr(base, f)) for f in free])
    # Box in ln(field): a field that runs off to 0 or inf (the points cannot see
    # it, e.g. stress_scale pushed onto the mu_eff plateau) stops at the bound.
    lo, hi = theta - CLOSURE_BOUND, theta + CLOSURE_BOUND
    fit = jax.jit(lambda t: levenberg_marquardt(res_and_jac, t, max_iter=max_iter, rtol=tol, lower=lo, upper=hi,
                                                damping=Damping(clip=False)))(jnp.asarray(theta))
    theta, r, jac = (np.asarray(a) for a in (fit.theta, fit.residuals, fit.jacobian))
    post = posterior(jac, r, free)
    chi2, err_theta, lap = post.chi2, post.stderr.copy(), dict(post.rank)
    at_bound = [f for k, f in enumerate(free) if min(theta[k] - lo[k], hi[k] - theta[k]) < 1e-6]
    for name in at_bound:
        err_theta[free.index(name)] = math.inf
    lap["at_bound"] = at_bound
    converged = bool(fit.converged) and not at_bound
    values = np.exp(theta)
    dof, scale = post.dof, post.inflation
    fitted = dataclasses.replace(base, **{f: float(v) for f, v in zip(free, values)})
    model = np.asarray(model_fn(jnp.asarray(theta)))
    lap = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in lap.items() if k != "covariance"}
    return ClosureCalibration(fitted, free, values, values * err_theta, values * err_theta * scale, post.covariance,
                              observable, chi2, dof, r, model, lap, converged)
