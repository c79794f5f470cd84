"""Closure fit of flow curves (section 5): Sigma_c and the friction law mu(Fn).

Model (eqs. 3.1-3.5, :mod:`jaxsusp.closure`): at volume fraction phi and shear
stress Sigma_12,

  eta_S = eta/eta0 = viscosity_vs_stress(phi, Sigma_12/Sigma_c, law, closure),
  mu_eff = law.mu(Fn/Lc = Sigma_12/(Sigma_c stress_scale), 1),        (3.4, 3.5)

fitted jointly over all volume fractions by weighted least squares in
ln eta_S. The fitted coordinates are unbounded transforms (theta), so every
iterate is physical: ln Sigma_c, ln mu_inf, logit(exponent) (the Brizmer law
needs 0 < exponent < 1), the monotone law's own unconstrained theta, and ln of
every freed closure constant. Optimiser: optax Adam from a grid-searched start,
then Levenberg-Marquardt (damped Gauss-Newton) to polish. Uncertainties:
Laplace / Gauss-Newton, cov(theta) = (J^T W J)^-1 at the optimum, times the
reduced chi2 when the errors were estimated.

Identifiability: eq. 3.4 depends on Sigma_12 only through
Sigma_12/(Sigma_c stress_scale), so flow curves identify the product
Sigma_c x stress_scale; Sigma_c alone follows only with stress_scale = 1.69
taken from the simulations. Freeing stress_scale makes J^T W J singular, which
:func:`fit_flow_curves` detects and reports.

Per-stress jamming (figures 12, 13, 17): :func:`per_stress_jamming` fits
eq. 3.1 over phi at each stress level and inverts eq. 3.2 for mu_eff.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from functools import partial
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxsusp.closure import (
    TABLE3,
    ClosureParams,
    critical_load_from_stress,
    inverse_phi_m,
    viscosity_vs_stress,
)
from jaxsusp.contact import asperity_radius as contact_asperity_radius
from jaxsusp.friction import FrictionLaw, monotone_law_from_points

from .flowcurve import FlowCurves, flow_curves_from_arrays
from .prior import CLOSURE_FIELDS, ClosurePrior
from .rheometry import parallel_plate_rim_stress

__all__ = [
    "CLOSURE_FIELDS",
    "IDENTIFIABILITY_NOTE",
    "FitResult",
    "FlowCurveProblem",
    "JammingTable",
    "build_problem",
    "estimate_log_scatter",
    "fit_flow_curves",
    "per_stress_jamming",
    "simulate_flow_curves",
]

LAWS = ("brizmer", "monotone")

IDENTIFIABILITY_NOTE = (
    "From rheometry alone only the product Sigma_c x stress_scale is identified: eq. 3.4 "
    "depends on the stress only through Sigma_12/(Sigma_c stress_scale), so Sigma_c and "
    "stress_scale are exactly degenerate (J^T W J is singular when both are free)."
)

# A data point at which the trial closure jams (eta = inf) gets this misfit in
# ln eta and no gradient: finite, so Levenberg-Marquardt just rejects the step.
_JAMMED_LOG_MISFIT = 50.0
# Relative eigenvalue (of the diagonally scaled J^T W J) below which a
# direction is reported as not identified.
_RCOND = 1e-9


def _require_x64(what: str) -> None:
    """The fit's rank analysis and LM steps assume float64 (DESIGN.md)."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            f"{what} needs float64: call jax.config.update('jax_enable_x64', True) first "
            "(the jaxsusp command line does)"
        )


# --------------------------------------------------------------------------- errors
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
    return math.sqrt(acc / count)


def _log_errors(curves: FlowCurves) -> tuple[np.ndarray, bool, str]:
    """(sigma of ln eta (n,), errors_given, description of the error model)."""
    if curves.viscosity_err is not None:
        return curves.log_viscosity_err, True, "given: viscosity_err_Pa_s, sigma(ln eta) = err/eta"
    s = estimate_log_scatter(curves)
    return np.full(curves.n_points, s), False, (
        f"estimated: no viscosity_err_Pa_s column; sigma(ln eta) = {s:.4g} from the point-to-point "
        "scatter along each flow curve (second differences, Gasser et al. 1986), pooled; "
        "covariances scaled by the reduced chi2"
    )


# --------------------------------------------------------------------------- problem
class _Spec(NamedTuple):
    """Static layout of theta: [ln Sigma_c]? + law params + [ln closure field]*.

    prior_fields: the free closure fields that carry a :class:`ClosurePrior`
    (each adds one residual row).
    """

    law: str
    fit_sigma_c: bool
    n_law: int
    free_closure: tuple[str, ...]
    prior_fields: tuple[str, ...] = ()


class _Data(NamedTuple):
    """(n,) arrays: volume fraction, ln Sigma_12 [ln Pa], observed ln eta_S, 1/sigma(ln eta)."""

    phi: jax.Array
    log_stress: jax.Array
    log_eta: jax.Array
    inv_sigma: jax.Array


class _Fixed(NamedTuple):
    """Values not fitted: ln Sigma_c (if fixed), the base closure, law constants,
    and the closure prior: (F,) ln c_hat and (F, F) whitening L^-1 ((0,), (0, 0) without)."""

    log_sigma_c: jax.Array
    closure: ClosureParams
    law_aux: tuple
    prior_log_mean: jax.Array
    prior_whitening: jax.Array


@dataclasses.dataclass(frozen=True)
class FlowCurveProblem:
    """The least-squares problem of the closure fit, a pytree.

    ``residuals(theta)`` (n + F,) are (ln eta_obs - ln eta_model)/sigma(ln eta)
    for the n data points, then the F whitened closure-prior rows
    L^-1 (ln c - ln c_hat) (:mod:`inverse.prior`; F = 0 without a prior);
    ``loss(theta) = sum(residuals^2)/2``. Layout of theta (p,) in
    ``parameter_names``. Build it with :func:`build_problem`.

    Attributes:
      spec: static layout (law kind, whether Sigma_c is fitted, free closure fields).
      parameter_names: static, names of the theta coordinates.
      data: (n,) data arrays.
      fixed: values held fixed.
    """

    spec: _Spec
    parameter_names: tuple[str, ...]
    data: _Data
    fixed: _Fixed

    def unpack(self, theta: jax.Array) -> tuple[jax.Array, FrictionLaw, ClosureParams]:
        """theta (p,) -> (ln Sigma_c [ln Pa], friction law of Fn/Lc, closure params)."""
        spec = self.spec
        i = 0
        if spec.fit_sigma_c:
            log_sigma_c = theta[0]
            i = 1
        else:
            log_sigma_c = self.fixed.log_sigma_c
        lp = theta[i : i + spec.n_law]
        i += spec.n_law
        if spec.law == "brizmer":
            law = FrictionLaw("brizmer", (jnp.exp(lp[0]), jax.nn.sigmoid(lp[1])))
        else:
            law = FrictionLaw("monotone", (lp,) + tuple(self.fixed.law_aux))
        changes = {name: jnp.exp(theta[i + k]) for k, name in enumerate(spec.free_closure)}
        closure = dataclasses.replace(self.fixed.closure, **changes)
        return log_sigma_c, law, closure

    def log_model(self, theta: jax.Array, phi: jax.Array, stress: jax.Array) -> jax.Array:
        """ln eta_S of eq. 3.3 at volume fractions ``phi`` and stresses ``stress`` [Pa]."""
        log_sigma_c, law, closure = self.unpack(theta)
        return jnp.log(viscosity_vs_stress(phi, stress * jnp.exp(-log_sigma_c), law, closure))

    @property
    def n_data(self) -> int:
        return int(self.data.phi.shape[0])

    @property
    def n_residuals(self) -> int:
        return self.n_data + len(self.spec.prior_fields)

    def residuals(self, theta: jax.Array) -> jax.Array:
        """(n + F,) weighted residuals in ln eta_S, then the prior rows."""
        r = self.data_residuals(theta)
        if not self.spec.prior_fields:
            return r
        i0 = (1 if self.spec.fit_sigma_c else 0) + self.spec.n_law
        idx = [i0 + self.spec.free_closure.index(f) for f in self.spec.prior_fields]
        prior_rows = self.fixed.prior_whitening @ (theta[jnp.asarray(idx)] - self.fixed.prior_log_mean)
        return jnp.concatenate([r, prior_rows])

    def data_residuals(self, theta: jax.Array) -> jax.Array:
        """(n,) weighted residuals in ln eta_S."""
        d = self.data
        log_sigma_c, law, closure = self.unpack(theta)
        reduced = jnp.exp(d.log_stress - log_sigma_c)
        eta = viscosity_vs_stress(d.phi, reduced, law, closure)
        # Double where: a jammed point (eta = inf) gets a constant misfit, and
        # the log never sees inf.
        flowing = jnp.isfinite(eta)
        log_model = jnp.where(flowing, jnp.log(jnp.where(flowing, eta, 1.0)), d.log_eta + _JAMMED_LOG_MISFIT)
        return (d.log_eta - log_model) * d.inv_sigma

    def loss(self, theta: jax.Array) -> jax.Array:
        """chi2/2."""
        r = self.residuals(theta)
        return 0.5 * jnp.sum(r * r)


jax.tree_util.register_dataclass(
    FlowCurveProblem, data_fields=["data", "fixed"], meta_fields=["spec", "parameter_names"]
)


def _knots_for(curves: FlowCurves, sigma_c: float, stress_scale: float, n_knots: int) -> np.ndarray:
    """n_knots ln(Fn/Lc) knots spanning the data's reduced-load range (eq. 3.5)."""
    x = np.log(curves.stress / (sigma_c * stress_scale))
    return np.linspace(x.min(), x.max(), n_knots)


def build_problem(
    curves: FlowCurves,
    *,
    law: str = "brizmer",
    closure: ClosureParams = TABLE3,
    free_closure: Sequence[str] = (),
    sigma_c: float | None = None,
    n_knots: int = 6,
    mu_min: float = 0.01,
    closure_prior: ClosurePrior | None = None,
) -> FlowCurveProblem:
    """The least-squares problem for ``curves`` (validated, no apparent rows).

    Args:
      curves: flow curves (Mooney-Rabinowitsch already applied).
      law: "brizmer" (eq. 2.11: mu_inf, exponent) or "monotone" (the general
        non-increasing law of :func:`jaxsusp.friction.monotone_law`, knots in
        ln(Fn/Lc) over the data's reduced-load range).
      closure: base closure constants (Table 3 and stress_scale = 1.69).
      free_closure: closure fields to fit too (ln-transformed), e.g.
        ("stress_scale",) to exhibit the degeneracy with Sigma_c.
      sigma_c: hold Sigma_c fixed at this value [Pa] (required for
        law="monotone", whose knots are placed in Fn/Lc).
      n_knots, mu_min: monotone-law knots and floor.
      closure_prior: simulation-measured closure constants (:class:`ClosurePrior`):
        its fields are freed (added to ``free_closure``), start at the prior
        values, and add one whitened residual row each.
    """
    if law not in LAWS:
        raise ValueError(f"law = {law!r}: expected one of {LAWS}")
    if np.any(curves.apparent):
        raise ValueError(
            f"{curves.source}: {int(np.sum(curves.apparent))} row(s) are apparent rim values; apply "
            "inverse.correct_rim_values (Mooney-Rabinowitsch, eq. 4.2) before fitting"
        )
    free_closure = tuple(free_closure)
    unknown = [f for f in free_closure if f not in CLOSURE_FIELDS]
    if unknown:
        raise ValueError(f"free_closure: unknown closure field(s) {unknown}; known: {list(CLOSURE_FIELDS)}")
    if len(set(free_closure)) != len(free_closure):
        raise ValueError(f"free_closure: repeated field in {free_closure}")
    if closure_prior is not None and not isinstance(closure_prior, ClosurePrior):
        raise ValueError(f"closure_prior must be an inverse.ClosurePrior, got {type(closure_prior).__name__}")
    prior_fields = closure_prior.fields if closure_prior is not None else ()
    free_closure += tuple(f for f in prior_fields if f not in free_closure)
    if sigma_c is not None and not (math.isfinite(sigma_c) and sigma_c > 0):
        raise ValueError(f"sigma_c = {sigma_c!r} must be a positive number [Pa]")
    if law == "monotone" and sigma_c is None:
        raise ValueError("law='monotone' needs sigma_c (the knots are placed in Fn/Lc)")
    if law == "monotone" and n_knots < 2:
        raise ValueError(f"n_knots = {n_knots} must be >= 2")
    closure = ClosureParams(**{f: float(getattr(closure, f)) for f in CLOSURE_FIELDS})
    if closure_prior is not None:
        closure = closure_prior.apply_to(closure)

    sigma_log, _, _ = _log_errors(curves)
    data = _Data(
        phi=jnp.asarray(curves.phi),
        log_stress=jnp.asarray(np.log(curves.stress)),
        log_eta=jnp.asarray(np.log(curves.relative_viscosity)),
        inv_sigma=jnp.asarray(1.0 / sigma_log),
    )
    names: list[str] = []
    if sigma_c is None:
        names.append("log_sigma_c")
    if law == "brizmer":
        names += ["log_mu_inf", "logit_exponent"]
        law_aux: tuple = ()
        n_law = 2
    else:
        knots = _knots_for(curves, sigma_c, closure.stress_scale, n_knots)
        names += [f"theta_{k}" for k in range(n_knots)]
        law_aux = (jnp.asarray(knots), jnp.asarray(float(mu_min)))
        n_law = n_knots
    names += [f"log_{f}" for f in free_closure]
    fixed = _Fixed(
        log_sigma_c=jnp.asarray(math.log(sigma_c) if sigma_c is not None else 0.0),
        closure=closure,
        law_aux=law_aux,
        prior_log_mean=jnp.asarray(np.log(closure_prior.values) if prior_fields else np.zeros(0)),
        prior_whitening=jnp.asarray(closure_prior.whitening() if prior_fields else np.zeros((0, 0))),
    )
    spec = _Spec(law=law, fit_sigma_c=sigma_c is None, n_law=n_law, free_closure=free_closure,
                 prior_fields=prior_fields)
    return FlowCurveProblem(spec=spec, parameter_names=tuple(names), data=data, fixed=fixed)


# --------------------------------------------------------------------------- optimiser
def _start_points(problem: FlowCurveProblem, init_law: FrictionLaw | None) -> jax.Array:
    """Candidate start points (G, p): the law's start values on a ln Sigma_c grid.

    Brizmer default start: mu_inf = 0.3, exponent = 0.5 (not the paper's values);
    monotone: the given law (or eq. 2.11) sampled at the knots. With Sigma_c
    fixed there is one candidate.
    """
    spec = problem.spec
    closure = problem.fixed.closure
    tail = [math.log(float(getattr(closure, f))) for f in spec.free_closure]
    if spec.law == "brizmer":
        mu_inf, exponent = (0.3, 0.5) if init_law is None else (float(p) for p in init_law.params)
        law_start = [math.log(mu_inf), math.log(exponent / (1.0 - exponent))]
    else:
        knots, mu_min = (np.asarray(a) for a in problem.fixed.law_aux)
        loads = np.exp(knots)
        law = FrictionLaw("brizmer", (0.27, 0.35)) if init_law is None else init_law
        mu_start = np.asarray(law.mu(loads, 1.0))
        law_start = list(np.asarray(monotone_law_from_points(loads, mu_start, 1.0, float(mu_min)).params[0]))
    if not spec.fit_sigma_c:
        return jnp.asarray([law_start + tail], dtype=float)
    log_s = np.asarray(problem.data.log_stress)
    grid = np.linspace(log_s.min() - 4.0, log_s.max() + 2.0, 61)
    return jnp.asarray([[g] + law_start + tail for g in grid], dtype=float)


@partial(jax.jit, static_argnames=("n_adam", "n_lm"))
def _optimise(problem: FlowCurveProblem, starts, learning_rate, n_adam: int, n_lm: int):
    """Best start, Adam warm start, Levenberg-Marquardt polish, curvature at the end.

    One scan of n_adam + n_lm + 1 steps whose body evaluates the residuals
    and their Jacobian once (so the derivative code is compiled once): Adam
    steps with the gradient J^T r while k < n_adam, then LM steps (Marquardt
    scaling, accept only if chi2 does not grow), and a last step that only
    evaluates. Returns (theta (p,), residuals (n,), Jacobian (n, p)).
    """
    losses = jax.vmap(problem.loss)(starts)
    losses = jnp.where(jnp.isfinite(losses), losses, jnp.inf)
    theta0 = starts[jnp.argmin(losses)]
    opt = optax.adam(learning_rate)
    n_total = n_adam + n_lm

    def body(carry, k):
        theta, state, lam, best, best_value, _, _ = carry
        jac = jax.jacfwd(problem.residuals)(theta)
        r = problem.residuals(theta)
        value = 0.5 * jnp.sum(r * r)
        value = jnp.where(jnp.isfinite(value), value, jnp.inf)
        better = value < best_value
        best = jnp.where(better, theta, best)
        best_value = jnp.minimum(value, best_value)
        g = jac.T @ r
        # Adam proposal.
        updates, new_state = opt.update(g, state, theta)
        theta_adam = optax.apply_updates(theta, updates)
        # LM proposal; diag(J^T J) floored so a dead direction stays invertible.
        a = jac.T @ jac
        d = jnp.diag(a)
        d = d + 1e-12 * jnp.max(d) + 1e-300
        trial = theta - jnp.linalg.solve(a + lam * jnp.diag(d), g)
        trial_value = problem.loss(trial)
        accept = jnp.isfinite(trial_value) & (trial_value <= value)
        theta_lm = jnp.where(accept, trial, theta)
        # Entering LM from an Adam iterate worse than the best one: restart there.
        theta_lm = jnp.where(value > best_value, best, theta_lm)
        in_adam = k < n_adam
        in_lm = (k >= n_adam) & (k < n_total)
        theta_next = jnp.where(in_adam, theta_adam, jnp.where(in_lm, theta_lm, theta))
        state = jax.tree_util.tree_map(lambda n, o: jnp.where(in_adam, n, o), new_state, state)
        lam = jnp.where(in_lm, jnp.clip(jnp.where(accept, lam * 0.3, lam * 10.0), 1e-12, 1e12), lam)
        return (theta_next, state, lam, best, best_value, r, jac), None

    n, p = problem.n_residuals, starts.shape[1]
    init = (theta0, opt.init(theta0), jnp.asarray(1e-3), theta0, jnp.asarray(jnp.inf),
            jnp.zeros(n), jnp.zeros((n, p)))
    (theta, _, _, _, _, r, jac), _ = jax.lax.scan(body, init, jnp.arange(n_total + 1))
    return theta, r, jac


def _laplace(jtj: np.ndarray, names: Sequence[str]) -> dict[str, Any]:
    """Covariance (J^T W J)^+ with a rank analysis in diagonally scaled form.

    Scaling by diag(J^T W J)^(-1/2) makes the eigenvalues independent of the
    units of theta; those below _RCOND x the largest are null directions (not
    identified by the data), reported with their components.
    """
    d = np.diag(jtj).copy()
    dead = d <= 0
    d[dead] = 1.0
    s = 1.0 / np.sqrt(d)
    scaled = jtj * s[:, None] * s[None, :]
    w, v = np.linalg.eigh(scaled)
    keep = w > _RCOND * w.max()
    inv_scaled = (v[:, keep] / w[keep]) @ v[:, keep].T
    cov = inv_scaled * s[:, None] * s[None, :]
    null = [v[:, k] for k in np.flatnonzero(~keep)]
    for j in np.flatnonzero(dead):
        e = np.zeros(len(names))
        e[j] = 1.0
        null.append(e)
    directions = [
        {n: float(c) for n, c in zip(names, vec) if abs(c) > 1e-3} for vec in null
    ]
    unidentified = sorted({names[j] for vec in null for j in np.flatnonzero(np.abs(vec) > 0.05)})
    return dict(
        covariance=cov,
        eigenvalues=w,
        condition_number=float(w.max() / w.min()) if w.min() > 0 else math.inf,
        null_directions=directions,
        unidentified=unidentified,
        singular=bool(null),
    )


# --------------------------------------------------------------------------- result
def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _json_array(a):
    a = np.asarray(a, dtype=float)
    return [_finite_or_none(v) for v in a.ravel()] if a.ndim <= 1 else [_json_array(r) for r in a]


@jax.jit
def _friction_and_jacobian(problem: FlowCurveProblem, theta, fn, lc_factor):
    """mu(Fn) = law.mu(Fn, Lc = lc_factor Sigma_c) at loads fn [N] and d mu/d theta."""
    def mu_of(t):
        log_sigma_c, law, _ = problem.unpack(t)
        return law.mu(fn, lc_factor * jnp.exp(log_sigma_c))

    return mu_of(theta), jax.jacfwd(mu_of)(theta)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Result of :func:`fit_flow_curves` (SI units; errors are one sigma).

    Attributes:
      law_kind: "brizmer" or "monotone".
      sigma_c, sigma_c_err: critical stress Sigma_c [Pa] (err inf when not
        identified; 0 when held fixed).
      sigma_c_fixed: Sigma_c was held fixed (law="monotone" or a given value).
      critical_load, critical_load_err: Lc = 6 pi a1^2 Sigma_c [N] (eq. 3.5).
      sigma_c_times_stress_scale, ..._err: the identified product [Pa].
      mu_law: dict describing the fitted law with errors (see :meth:`to_dict`).
      closure: closure constants used (fitted ones included).
      closure_err: {field: error} of the freed closure fields.
      parameter_names: names of the fitted coordinates theta.
      theta, covariance: optimum (p,) and its covariance (p, p) in theta.
      correlation: (p, p) correlation matrix (the same for the physical
        parameters to first order: each is a monotone map of one theta).
      chi2, n_points, n_parameters: chi2 = sum of squared weighted residuals
        (data rows and, with a closure prior, its rows; dof counts both).
      closure_prior: the :class:`ClosurePrior` used (None without); chi2_prior
        its rows' share of chi2 (a value well above F says the data pull the
        constants away from the simulations' values).
      error_model: how sigma(ln eta) was obtained.
      errors_given: True if the data carried errors.
      identifiability: dict: note, singular flag, eigenvalues, null directions.
      converged: optimiser converged (Newton decrement and gradient small).
      problem: the FlowCurveProblem (for predictions).
      eta0, a1: metadata used [Pa s], [m].
    """

    law_kind: str
    sigma_c: float
    sigma_c_err: float
    sigma_c_fixed: bool
    critical_load: float
    critical_load_err: float
    sigma_c_times_stress_scale: float
    sigma_c_times_stress_scale_err: float
    mu_law: dict
    closure: ClosureParams
    closure_err: dict
    parameter_names: tuple[str, ...]
    theta: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    chi2: float
    n_points: int
    n_parameters: int
    error_model: str
    errors_given: bool
    identifiability: dict
    converged: bool
    gradient_norm: float
    problem: FlowCurveProblem
    eta0: float
    a1: float
    source: str = ""
    closure_prior: ClosurePrior | None = None
    chi2_prior: float = 0.0

    @property
    def n_prior(self) -> int:
        """Residual rows of the closure prior (one per field)."""
        return 0 if self.closure_prior is None else len(self.closure_prior.fields)

    @property
    def dof(self) -> int:
        return self.n_points + self.n_prior - self.n_parameters

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else math.nan

    @property
    def law(self) -> FrictionLaw:
        """The fitted law of Fn/Lc."""
        return self.problem.unpack(jnp.asarray(self.theta))[1]

    def predict(self, phi, stress) -> np.ndarray:
        """Model relative viscosity eta_S at ``phi`` and shear stress ``stress`` [Pa] (eq. 3.3)."""
        phi, stress = np.broadcast_arrays(np.asarray(phi, float), np.asarray(stress, float))
        return np.exp(np.asarray(self.problem.log_model(jnp.asarray(self.theta), phi, stress)))

    def friction(self, fn) -> tuple[np.ndarray, np.ndarray]:
        """Fitted mu at normal loads ``fn`` [N] and its propagated one-sigma error.

        mu(Fn) = law.mu(Fn, Lc) with Lc = 6 pi a1^2 Sigma_c; errors from
        cov(theta) by linearisation (inf where a direction is not identified).
        """
        fn = jnp.asarray(np.asarray(fn, float))
        mu, jac = (np.asarray(a) for a in _friction_and_jacobian(
            self.problem, jnp.asarray(self.theta), fn, 6.0 * math.pi * self.a1**2))
        var = np.einsum("ni,ij,nj->n", jac, self.covariance, jac)
        if self.identifiability.get("singular"):
            touched = [self.parameter_names.index(n) for n in self.identifiability["unidentified"]]
            if touched and np.any(np.abs(jac[:, touched]) > 0):
                var = np.where(np.any(np.abs(jac[:, touched]) > 0, axis=1), np.inf, var)
        return mu, np.sqrt(var)

    def asperity_radius(self, E: float, Y0: float, nu: float) -> tuple[float, float]:
        """Asperity radius hr [m] that gives the fitted Lc, and its one-sigma error.

        Eq. 2.4 inverted (:func:`jaxsusp.contact.asperity_radius`; section 5:
        Lc = 46 nN with E = 3 GPa, Y0 = 60 MPa, nu = 0.4 gives 156 nm). Since
        Lc is proportional to hr^2, sigma_hr/hr = sigma_Lc/(2 Lc).

        Args:
          E: Young modulus [Pa]; Y0: yield stress [Pa]; nu: Poisson ratio.
        """
        hr = float(contact_asperity_radius(self.critical_load, E, Y0, nu))
        return hr, hr * 0.5 * self.critical_load_err / self.critical_load

    def to_dict(self, per_stress: "JammingTable | None" = None, extra: dict | None = None) -> dict:
        """JSON-ready dict; inf/nan become null."""
        names = list(self.parameter_names)
        out = {
            "source": self.source,
            "law": self.law_kind,
            "sigma_c_Pa": _finite_or_none(self.sigma_c),
            "sigma_c_err_Pa": _finite_or_none(self.sigma_c_err),
            "sigma_c_fixed": self.sigma_c_fixed,
            "Lc_N": _finite_or_none(self.critical_load),
            "Lc_err_N": _finite_or_none(self.critical_load_err),
            "sigma_c_log_err": _finite_or_none(self.sigma_c_err / self.sigma_c),
            "Lc_log_err": _finite_or_none(self.critical_load_err / self.critical_load),
            "a1_m": self.a1,
            "eta0_Pa_s": self.eta0,
            "sigma_c_times_stress_scale_Pa": _finite_or_none(self.sigma_c_times_stress_scale),
            "sigma_c_times_stress_scale_err_Pa": _finite_or_none(self.sigma_c_times_stress_scale_err),
            "mu_law": self.mu_law,
            "closure": {f: float(getattr(self.closure, f)) for f in CLOSURE_FIELDS},
            "closure_free": {k: {"value": float(getattr(self.closure, k)), "err": _finite_or_none(v)}
                             for k, v in self.closure_err.items()},
            "parameters": names,
            "theta": _json_array(self.theta),
            "correlations": {"names": names, "matrix": _json_array(self.correlation)},
            "chi2": _finite_or_none(self.chi2),
            "n_points": self.n_points,
            "n_parameters": self.n_parameters,
            "dof": self.dof,
            "reduced_chi2": _finite_or_none(self.reduced_chi2),
            "error_model": self.error_model,
            "identifiability": self.identifiability,
            "converged": self.converged,
            "gradient_norm": _finite_or_none(self.gradient_norm),
        }
        if self.closure_prior is not None:
            out["closure_prior"] = self.closure_prior.to_dict()
            out["closure_prior"]["chi2"] = _finite_or_none(self.chi2_prior)
        if per_stress is not None:
            out["per_stress"] = per_stress.to_dict()
        if extra:
            out.update(extra)
        return out

    def to_json(self, path: str | os.PathLike | None = None, per_stress: "JammingTable | None" = None,
                extra: dict | None = None) -> str:
        """The result as JSON text (also written to ``path`` if given)."""
        text = json.dumps(self.to_dict(per_stress, extra), indent=2, allow_nan=False)
        if path is not None:
            with open(os.fspath(path), "w") as fh:
                fh.write(text + "\n")
        return text

    def summary(self) -> str:
        """A short human-readable table."""
        def pm(v, e, fmt="{:.4g}"):
            if e is None or not math.isfinite(e):
                return f"{fmt.format(v)} +- (not identified)"
            return f"{fmt.format(v)} +- {fmt.format(e)}"

        def factor(v, e):
            w = e / v if v > 0 else math.nan
            return f" (a factor {math.exp(w):.3g} at one sigma)" if math.isfinite(w) and w > 0.2 else ""

        lines = [f"closure fit ({self.law_kind} law) of {self.source or 'flow curves'}"]
        fixed = " (held fixed)" if self.sigma_c_fixed else ""
        lines.append(f"  Sigma_c          {pm(self.sigma_c, self.sigma_c_err)} Pa{fixed}"
                     f"{factor(self.sigma_c, self.sigma_c_err)}")
        lines.append(f"  Lc = 6pi a1^2 Sc {pm(self.critical_load * 1e9, self.critical_load_err * 1e9)} nN"
                     f"  (a1 = {self.a1 * 1e6:g} um){factor(self.critical_load, self.critical_load_err)}")
        if self.law_kind == "brizmer":
            m = self.mu_law
            lines.append(f"  mu_inf           {pm(m['mu_inf'], m['mu_inf_err'] if m['mu_inf_err'] is not None else math.inf)}")
            lines.append(f"  exponent         {pm(m['exponent'], m['exponent_err'] if m['exponent_err'] is not None else math.inf)}")
        else:
            m = self.mu_law
            for f, mu, e in zip(m["fn_N"], m["mu"], m["mu_err"]):
                lines.append(f"  mu(Fn = {f:.3g} N) {pm(mu, e if e is not None else math.inf)}")
        for k, v in self.closure_err.items():
            lines.append(f"  {k:<16} {pm(float(getattr(self.closure, k)), v)}")
        if self.closure_prior is not None:
            lines.append(f"  {self.closure_prior.summary()}; its chi2 share {self.chi2_prior:.3g}")
        lines.append(f"  Sigma_c x stress_scale = {pm(self.sigma_c_times_stress_scale, self.sigma_c_times_stress_scale_err)} Pa (identified)")
        lines.append(f"  chi2 = {self.chi2:.4g} for {self.n_points} points, {self.n_parameters} parameters "
                     f"(reduced {self.reduced_chi2:.3g}); errors {self.error_model.split(':')[0]}")
        if self.identifiability.get("singular"):
            lines.append(f"  NOT IDENTIFIED: {', '.join(self.identifiability['unidentified'])} "
                         "(J^T W J singular; see identifiability)")
        if not self.converged:
            lines.append("  WARNING: the optimiser did not converge")
        return "\n".join(lines)


def fit_flow_curves(
    curves: FlowCurves,
    *,
    law: str = "brizmer",
    closure: ClosureParams = TABLE3,
    free_closure: Sequence[str] = (),
    sigma_c: float | None = None,
    init_law: FrictionLaw | None = None,
    n_knots: int = 6,
    mu_min: float = 0.01,
    a1_err: float = 0.0,
    n_adam: int = 300,
    learning_rate: float = 0.05,
    n_lm: int = 40,
    closure_prior: ClosurePrior | None = None,
) -> FitResult:
    """Fit Sigma_c and mu(Fn) to flow curves, all volume fractions jointly.

    Args:
      curves: validated flow curves without apparent rows
        (see :func:`inverse.correct_rim_values`).
      law: "brizmer" (default; fits mu_inf, exponent of eq. 2.11) or
        "monotone" (general non-increasing law, K = ``n_knots`` values).
      closure: closure constants (Table 3, stress_scale = 1.69).
      free_closure: closure fields also fitted (ln-transformed). Including
        "stress_scale" demonstrates the Sigma_c degeneracy: the result then
        reports J^T W J singular and Sigma_c as not identified.
      sigma_c: hold Sigma_c at this value [Pa]. For law="monotone" with
        sigma_c None, a Brizmer fit is run first and its Sigma_c is held (a
        general law absorbs the load scale, so Sigma_c is not separately
        identified; only mu versus Fn in newtons is).
      init_law: starting law (Brizmer: its mu_inf, exponent; monotone: its
        values at the knots).
      n_knots, mu_min: monotone law.
      a1_err: one-sigma error of a1 [m], added to the error of Lc.
      n_adam, learning_rate, n_lm: optimiser steps (Adam, then LM).
      closure_prior: closure constants measured by simulations, with their
        covariance (:class:`inverse.ClosurePrior`, e.g.
        ``ClosureCalibration.prior()``): those fields are fitted with the
        prior as extra residual rows, so that the reported errors are the
        posterior ones. A prior on stress_scale lifts the Sigma_c degeneracy:
        Sigma_c and Lc then carry the simulations' error of the 1.69
        (var ln Sigma_c = var ln(Sigma_c stress_scale) + var ln stress_scale).
    Returns:
      FitResult.
    """
    _require_x64("inverse.fit_flow_curves")
    if init_law is not None and not isinstance(init_law, FrictionLaw):
        raise ValueError(f"init_law must be a jaxsusp.friction.FrictionLaw, got {type(init_law).__name__}")
    if law == "brizmer" and init_law is not None and init_law.kind != "brizmer":
        raise ValueError(f"init_law of kind {init_law.kind!r} cannot start a Brizmer fit (use brizmer_law(...))")
    if n_adam < 0 or n_lm < 1:
        raise ValueError(f"need n_adam >= 0 and n_lm >= 1, got {n_adam}, {n_lm}")
    if not (a1_err >= 0 and math.isfinite(a1_err)):
        raise ValueError(f"a1_err = {a1_err!r} must be >= 0 [m]")
    sigma_c_prior = None
    if law == "monotone" and sigma_c is None:
        prior = fit_flow_curves(curves, law="brizmer", closure=closure, a1_err=a1_err,
                                n_adam=n_adam, learning_rate=learning_rate, n_lm=n_lm,
                                closure_prior=closure_prior)
        sigma_c = prior.sigma_c
        sigma_c_prior = prior
        if init_law is None:
            init_law = prior.law
    problem = build_problem(curves, law=law, closure=closure, free_closure=free_closure,
                            sigma_c=sigma_c, n_knots=n_knots, mu_min=mu_min, closure_prior=closure_prior)
    starts = _start_points(problem, init_law)
    theta, r, jac = (np.asarray(a) for a in _optimise(problem, starts, jnp.asarray(learning_rate),
                                                      n_adam=n_adam, n_lm=n_lm))
    grad = jac.T @ r
    names = problem.parameter_names
    n, n_prior, p = problem.n_data, len(problem.spec.prior_fields), theta.size
    chi2 = float(r @ r)
    chi2_prior = float(r[n:] @ r[n:])
    sigma_log, errors_given, error_model = _log_errors(curves)
    jac_data, jac_prior = jac[:n], jac[n:]
    if not errors_given and n + n_prior > p:
        # Estimated data errors are rescaled by the data's own reduced chi2;
        # the prior rows keep their simulation-measured weight.
        scale = (n + n_prior - p) / max(chi2 - chi2_prior, 1e-300)
    else:
        scale = 1.0
    jtj = scale * (jac_data.T @ jac_data) + jac_prior.T @ jac_prior
    lap = _laplace(jtj, names)
    cov = lap["covariance"]
    err_theta = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    for name in lap["unidentified"]:
        err_theta[names.index(name)] = math.inf
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    sd = np.where(sd > 0, sd, 1.0)
    corr = cov / sd[:, None] / sd[None, :]
    for name in lap["unidentified"]:
        j = names.index(name)
        corr[j, :] = corr[:, j] = np.nan
    decrement = float(grad @ np.linalg.pinv(jac.T @ jac, rcond=_RCOND) @ grad)
    converged = bool(np.isfinite(chi2) and decrement < 1e-6 * max(1.0, chi2))

    log_sigma_c, law_obj, closure_used = problem.unpack(jnp.asarray(theta))
    sc = float(np.exp(log_sigma_c)) if problem.spec.fit_sigma_c else float(sigma_c)
    ss = float(closure_used.stress_scale)

    def err_of(name, transform_derivative):
        if name not in names:
            return 0.0
        return float(transform_derivative * err_theta[names.index(name)])

    if problem.spec.fit_sigma_c:
        sc_err = err_of("log_sigma_c", sc)
        sc_fixed = False
    else:
        sc_err = sigma_c_prior.sigma_c_err if sigma_c_prior is not None else 0.0
        sc_fixed = True
    # The identified combination ln(Sigma_c stress_scale): its variance is
    # c^T cov c, finite even when each term alone is not identified.
    c = np.zeros(p)
    if "log_sigma_c" in names:
        c[names.index("log_sigma_c")] = 1.0
    if "log_stress_scale" in names:
        c[names.index("log_stress_scale")] = 1.0
    prod = sc * ss
    prod_err = prod * math.sqrt(max(float(c @ cov @ c), 0.0)) if c.any() else prod * (sc_err / sc)
    lc = float(critical_load_from_stress(sc, curves.a1))
    lc_rel = math.hypot(sc_err / sc, 2.0 * a1_err / curves.a1)
    lc_err = lc * lc_rel if math.isfinite(lc_rel) else math.inf

    if law == "brizmer":
        mu_inf, exponent = (float(x) for x in law_obj.params)
        mu_law = {
            "kind": "brizmer",
            "formula": "mu = mu_inf coth(mu_inf (Fn/Lc)^exponent) (eq. 2.11)",
            "mu_inf": mu_inf,
            "mu_inf_err": _finite_or_none(err_of("log_mu_inf", mu_inf)),
            "exponent": exponent,
            "exponent_err": _finite_or_none(err_of("logit_exponent", exponent * (1.0 - exponent))),
        }
    else:
        knots, mu_min_used = (np.asarray(a) for a in problem.fixed.law_aux)
        fn_knots = np.exp(knots) * lc
        mu_law = {"kind": "monotone", "fn_N": _json_array(fn_knots)}
    closure_err = {f: float(getattr(closure_used, f)) * err_theta[names.index(f"log_{f}")]
                   for f in problem.spec.free_closure}

    note = IDENTIFIABILITY_NOTE
    prior_note = ""
    if closure_prior is not None:
        post = ", ".join(f"{f} = {float(getattr(closure_used, f)):.4g} +- {closure_err[f]:.3g}"
                         for f in closure_prior.fields)
        prior_note = (f" Prior: {closure_prior.values_text()} (source: {closure_prior.source or 'not given'}); "
                      f"posterior: {post}; the prior rows' chi2 share is {chi2_prior:.3g} for {n_prior} rows.")
    if closure_prior is not None and "stress_scale" in closure_prior.fields:
        note += (" Here stress_scale carries a prior (below), so Sigma_c and Lc = 6 pi a1^2 Sigma_c are "
                 "identified through it and their errors include its uncertainty "
                 "(var ln Sigma_c = var ln(Sigma_c stress_scale) + var ln stress_scale).")
    elif "stress_scale" in problem.spec.free_closure:
        note += " In this fit stress_scale was freed together with the other parameters."
    else:
        note += (f" Sigma_c and Lc = 6 pi a1^2 Sigma_c are quoted with stress_scale = {ss:g} held "
                 "fixed (a simulation result, like Table 3); their errors exclude any uncertainty "
                 "of stress_scale.")
    if lap["singular"]:
        note += (" In this fit J^T W J is singular (rank {} of {}): not identified: {}.".format(
            int(np.sum(lap["eigenvalues"] > _RCOND * lap["eigenvalues"].max())), p,
            ", ".join(lap["unidentified"])))
    if sc_fixed and law == "monotone":
        note += (" Here Sigma_c was held fixed at {:.4g} Pa{}: a general law absorbs the load scale, "
                 "so only mu versus Fn [N] = 6 pi a1^2 Sigma_12/stress_scale is identified (the "
                 "knots' loads in N follow from the fixed Sigma_c).".format(
                     sc, " (from a Brizmer fit)" if sigma_c_prior is not None else ""))
    elif sc_fixed:
        note += f" Here Sigma_c was held fixed at the given {sc:.4g} Pa."
    note += prior_note
    identifiability = {
        "note": note,
        "identified_combination": "sigma_c_Pa * stress_scale",
        "singular": lap["singular"],
        "unidentified": lap["unidentified"],
        "null_directions": lap["null_directions"],
        "scaled_hessian_eigenvalues": _json_array(lap["eigenvalues"]),
        "condition_number": _finite_or_none(lap["condition_number"]),
    }
    result = FitResult(
        law_kind=law,
        sigma_c=sc,
        sigma_c_err=sc_err,
        sigma_c_fixed=sc_fixed,
        critical_load=lc,
        critical_load_err=lc_err,
        sigma_c_times_stress_scale=prod,
        sigma_c_times_stress_scale_err=prod_err,
        mu_law=mu_law,
        closure=ClosureParams(**{f: float(getattr(closure_used, f)) for f in CLOSURE_FIELDS}),
        closure_err=closure_err,
        parameter_names=names,
        theta=theta,
        covariance=cov,
        correlation=corr,
        chi2=chi2,
        n_points=n,
        n_parameters=p,
        closure_prior=closure_prior,
        chi2_prior=chi2_prior,
        error_model=error_model,
        errors_given=errors_given,
        identifiability=identifiability,
        converged=converged,
        gradient_norm=float(np.linalg.norm(grad)),
        problem=problem,
        eta0=curves.eta0,
        a1=curves.a1,
        source=curves.source,
    )
    if law == "monotone":
        mu, mu_err = result.friction(fn_knots)
        mu_law.update(
            formula="monotone PCHIP in ln(Fn/Lc) through the knots (jaxsusp.friction.monotone_law)",
            mu=_json_array(mu), mu_err=_json_array(mu_err),
            log_load_knots=_json_array(knots), mu_min=float(mu_min_used),
            mu_inf=float(mu[-1]), mu_inf_err=_finite_or_none(mu_err[-1]),
            exponent=None, exponent_err=None,
            note="mu_inf is the law's high-load value (last knot); a general law has no exponent",
        )
    return result


# --------------------------------------------------------------------------- per stress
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

    def to_dict(self) -> dict:
        """JSON-ready dict of lists (null for NaN/inf: for mu_eff_hi it means unbounded)."""
        out = {
            "stress_Pa": _json_array(self.stress),
            "reduced_stress": _json_array(self.reduced_stress),
            "n_phi": [int(v) for v in self.n_phi],
            "alpha0": _json_array(self.alpha0),
            "alpha0_err": _json_array(self.alpha0_err),
            "phi_m": _json_array(self.phi_m),
            "phi_m_err": _json_array(self.phi_m_err),
            "chi2": _json_array(self.chi2),
            "invertible": [bool(v) for v in self.invertible],
            "mu_eff": _json_array(self.mu_eff),
            "mu_eff_err": _json_array(self.mu_eff_err),
            "mu_eff_lo": _json_array(self.mu_eff_lo),
            "mu_eff_hi": _json_array(self.mu_eff_hi),
            "Fn_N": _json_array(self.fn),
            "Fn_err_N": _json_array(self.fn_err if self.fn_err is not None else np.zeros_like(self.fn)),
            "error_model": self.error_model,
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


@partial(jax.jit, static_argnames="n_iter")
def _fit_levels(phi, log_eta, sigma, valid, n_iter: int = 60):
    """Eq. 3.1 at every level by Levenberg-Marquardt in q = (ln alpha0, phi_m).

    Residuals r_j = (y_j - ln alpha0 + 2 ln(1 - phi_j/phi_m)) w_j, with the
    analytic Jacobian dr/d ln alpha0 = -w, dr/d phi_m = -2 w phi/(phi_m (phi_m - phi)).
    Start: the weighted linear fit of eta_S^(-1/2) = alpha0^(-1/2) (1 - phi/phi_m).

    Args:
      phi: (P,) volume fractions; log_eta, sigma, valid: (L, P).
    Returns:
      q (L, 2), covariance (L, 2, 2) = (J^T J)^-1, chi2 (L,).
    """
    w = jnp.where(valid, 1.0 / sigma, 0.0)
    phi_max = jnp.max(jnp.where(valid, phi, 0.0), axis=-1)  # (L,)

    def residuals_and_jacobian(q):
        pm = q[:, 1:2]
        x = 1.0 - phi / pm
        ok = (x > 0) | (w == 0)
        x_safe = jnp.where(x > 0, x, 1.0)
        r = jnp.where(ok, (log_eta - q[:, 0:1] + 2.0 * jnp.log(x_safe)) * w, _JAMMED_LOG_MISFIT * w)
        gap = jnp.where(x > 0, pm - phi, 1.0)
        jac = jnp.stack([-w, jnp.where(ok, -2.0 * w * phi / (pm * gap), 0.0)], axis=-1)  # (L, P, 2)
        return r, jac

    # Linearised start: z = eta^-1/2 = A + B phi, sigma_z = z sigma / 2.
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
    q = jnp.stack([la0, pm0], axis=-1)

    def step(carry, _):
        q, lam = carry
        r, jac = residuals_and_jacobian(q)
        value = jnp.sum(r * r, axis=-1)
        a = jnp.einsum("lpi,lpj->lij", jac, jac)
        g = jnp.einsum("lpi,lp->li", jac, r)
        damped = a + lam[:, None, None] * jnp.einsum("li,ij->lij", jnp.diagonal(a, axis1=1, axis2=2), jnp.eye(2))
        trial = q - _solve2(damped, g)
        r_trial, _ = residuals_and_jacobian(trial)
        trial_value = jnp.sum(r_trial * r_trial, axis=-1)
        accept = jnp.isfinite(trial_value) & (trial_value <= value) & (trial[:, 1] > phi_max)
        q = jnp.where(accept[:, None], trial, q)
        lam = jnp.clip(jnp.where(accept, lam * 0.3, lam * 10.0), 1e-12, 1e12)
        return (q, lam), None

    (q, _), _ = jax.lax.scan(step, (q, jnp.full(q.shape[0], 1e-3)), None, length=n_iter)
    r, jac = residuals_and_jacobian(q)
    a = jnp.einsum("lpi,lpj->lij", jac, jac)
    det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] ** 2
    cov = jnp.stack([jnp.stack([a[:, 1, 1], -a[:, 0, 1]], -1), jnp.stack([-a[:, 1, 0], a[:, 0, 0]], -1)], -2)
    return q, cov / det[:, None, None], jnp.sum(r * r, axis=-1)


@jax.jit
def _invert_jamming(pm, pm_err, closure):
    """mu_eff = eq. 3.2 inverted at pm (L,), d mu/d phi_m, and mu at pm -+ pm_err."""
    inv = lambda v: inverse_phi_m(v, closure)  # noqa: E731
    mu, dmu = jax.jvp(inv, (pm,), (jnp.ones_like(pm),))
    return mu, dmu, inv(pm + pm_err), inv(pm - pm_err)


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
    _require_x64("inverse.per_stress_jamming")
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
    sigma_log, _, error_model = _log_errors(curves)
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
    )


# --------------------------------------------------------------------------- synthetic data
def _model_flow_curve(phi, stress, sigma_c, law, closure):
    """eta_S of eq. 3.3 at (phi, stress [Pa])."""
    return np.asarray(viscosity_vs_stress(jnp.asarray(phi), jnp.asarray(stress) / sigma_c, law, closure))


def simulate_flow_curves(
    *,
    sigma_c: float,
    law: FrictionLaw,
    phi: Sequence[float],
    stress: Sequence[float],
    eta0: float,
    a1: float,
    closure: ClosureParams = TABLE3,
    noise: float = 0.03,
    seed: int = 0,
    apparent: bool = False,
    with_errors: bool = True,
    particle_radius: float | None = None,
    delta_rho: float | None = None,
    plate_radius: float | None = None,
    gap: float | None = None,
    description: str = "",
) -> FlowCurves:
    """Synthetic flow curves drawn from the closure model (eq. 3.3).

    eta = eta0 eta_S(phi, Sigma_12/Sigma_c) exp(noise N(0, 1)) (multiplicative
    lognormal), at the given stresses for every phi (numpy Generator
    ``default_rng(seed)``, draws in row order).

    With ``apparent=True`` the rows are what a parallel plate would report at
    the given apparent rim stresses sigma_R: gammadot_R solves
    sigma_R(gammadot_R) = 4 int_0^1 tau(gammadot_R s) s^2 ds for the model's
    true flow curve tau(gammadot) (inverse of eq. 4.2), eta_mes =
    sigma_R/gammadot_R, then the same noise.

    Returns:
      FlowCurves (errors = noise x eta when ``with_errors``).
    """
    phi_arr = np.asarray(phi, dtype=float)
    stress_arr = np.asarray(stress, dtype=float)
    rng = np.random.default_rng(seed)
    rows_phi, rows_stress, rows_eta = [], [], []
    for p in phi_arr:
        if not apparent:
            eta = eta0 * _model_flow_curve(p, stress_arr, sigma_c, law, closure)
        else:
            # True flow curve on a dense log grid: (gammadot, tau) parametrised by tau.
            tau = np.logspace(np.log10(stress_arr.min()) - 7, np.log10(stress_arr.max()) + 1, 3000)
            eta_true = eta0 * _model_flow_curve(p, tau, sigma_c, law, closure)
            log_gd, log_tau = np.log(tau / eta_true), np.log(tau)
            if np.any(np.diff(log_gd) <= 0):
                raise ValueError(f"model flow curve at phi = {p} is not monotone; no parallel-plate inverse")
            lo_gd, lo_tau = log_gd[0], log_tau[0]

            def stress_of_rate(g):
                lg = jnp.log(g)
                # Below the table: Newtonian low-stress plateau (tau proportional to gammadot).
                inside = jnp.interp(lg, jnp.asarray(log_gd), jnp.asarray(log_tau))
                return jnp.exp(jnp.where(lg < lo_gd, lo_tau + (lg - lo_gd), inside))

            gd_grid = np.exp(np.linspace(log_gd[0] + 8, log_gd[-1] - 0.5, 1500))
            sigma_r = np.asarray(parallel_plate_rim_stress(jnp.asarray(gd_grid), stress_of_rate, 96))
            if np.any(np.diff(sigma_r) <= 0) or sigma_r[0] > stress_arr.min() or sigma_r[-1] < stress_arr.max():
                raise ValueError("apparent-stress table does not cover the requested stresses monotonically")
            gd_r = np.exp(np.interp(np.log(stress_arr), np.log(sigma_r), np.log(gd_grid)))
            eta = stress_arr / gd_r
        eta = eta * np.exp(noise * rng.standard_normal(stress_arr.size))
        rows_phi.append(np.full(stress_arr.size, p))
        rows_stress.append(stress_arr)
        rows_eta.append(eta)
    phi_rows = np.concatenate(rows_phi)
    stress_rows = np.concatenate(rows_stress)
    eta_rows = np.concatenate(rows_eta)
    return flow_curves_from_arrays(
        phi_rows, stress_rows, eta_rows, eta0=eta0, a1=a1,
        viscosity_err=noise * eta_rows if (with_errors and noise > 0) else None,
        apparent=np.full(phi_rows.size, apparent),
        particle_radius=particle_radius, delta_rho=delta_rho,
        plate_radius=plate_radius, gap=gap,
        source="<simulated>", description=description,
        min_points_per_phi=1,
    )
