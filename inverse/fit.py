"""Closure fit of flow curves (section 5): Sigma_c and the friction law mu(Fn).

The least-squares problem (eqs. 3.1-3.5 in ln eta_S, all volume fractions
jointly, unbounded coordinates theta) is :class:`inverse.problem.FlowCurveProblem`.
Optimiser: optax Adam from a grid-searched start, then Levenberg-Marquardt
(the shared step and damping of :mod:`jaxsusp.least_squares`) to polish.
Uncertainties: Laplace / Gauss-Newton, cov(theta) = (J^T W J)^-1 at the optimum
(:func:`jaxsusp.least_squares.posterior`), with the data rows' variances times
the reduced chi2 when the errors were estimated. Freeing stress_scale makes
J^T W J singular (:data:`inverse.problem.IDENTIFIABILITY_NOTE`), which
:func:`fit_flow_curves` detects and reports.

Every fit judges itself (:func:`goodness_of_fit`): with given errors the chi2
p-value, with errors estimated from the scatter along each curve the ratio
of the misfit to that independent scatter estimate (F test); in both cases
also whether the model explains more than one constant viscosity. A p-value
below ``p_reject`` (default :data:`P_REJECT` = 1e-3) makes the verdict
"rejected". Parameters at the edge of what the data constrain, or
unphysical, are listed in ``FitResult.warnings``; what is identified is
decided once, per physical parameter, in ``identifiability["identified"]``.

Per-stress jamming (:func:`inverse.jamming.per_stress_jamming`) and synthetic
flow curves (:func:`inverse.synthetic.simulate_flow_curves`) are re-exported
here for the callers of this module.
"""
from __future__ import annotations

import math
from functools import partial
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxsusp.closure import TABLE3, ClosureParams, critical_load_from_stress
from jaxsusp.friction import FrictionLaw, monotone_law_from_points
from jaxsusp.least_squares import (
    P_REJECT,
    RCOND,
    Damping,
    chi2_p_value,
    combination_identified,
    damped_step,
    nested_p_value,
    posterior,
    require_x64,
    update_damping,
    variance_ratio_p_value,
)

from .errors import estimate_log_scatter, log_errors, scatter_pseudo_residuals
from .flowcurve import FlowCurves
from .jamming import JammingTable, per_stress_jamming
from .jsonio import json_array, json_number
from .prior import CLOSURE_FIELDS, ClosurePrior
from .problem import IDENTIFIABILITY_NOTE, FlowCurveProblem, build_problem
from .result import FitResult, _friction_and_jacobian
from .synthetic import simulate_flow_curves

__all__ = [
    "CLOSURE_FIELDS",
    "P_REJECT",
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
    steps with the gradient J^T r while k < n_adam, then LM steps (:func:`jaxsusp.least_squares.damped_step`
    and :func:`~jaxsusp.least_squares.update_damping`, accept only if chi2 does not grow), and a last step that only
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
        # LM proposal (jaxsusp.least_squares: Marquardt scaling, floored).
        trial = theta + damped_step(jac, r, lam)
        trial_value = problem.loss(trial)
        accept = jnp.isfinite(trial_value) & (trial_value <= value)
        theta_lm = jnp.where(accept, trial, theta)
        # Entering LM from an Adam iterate worse than the best one: restart there.
        theta_lm = jnp.where(value > best_value, best, theta_lm)
        in_adam = k < n_adam
        in_lm = (k >= n_adam) & (k < n_total)
        theta_next = jnp.where(in_adam, theta_adam, jnp.where(in_lm, theta_lm, theta))
        state = jax.tree_util.tree_map(lambda n, o: jnp.where(in_adam, n, o), new_state, state)
        lam = jnp.where(in_lm, update_damping(lam, accept), lam)
        return (theta_next, state, lam, best, best_value, r, jac), None

    n, p = problem.n_residuals, starts.shape[1]
    init = (theta0, opt.init(theta0), jnp.asarray(Damping().initial), theta0, jnp.asarray(jnp.inf),
            jnp.zeros(n), jnp.zeros((n, p)))
    (theta, _, _, _, _, r, jac), _ = jax.lax.scan(body, init, jnp.arange(n_total + 1))
    return theta, r, jac



def _correlation(cov: np.ndarray, names, unidentified) -> np.ndarray:
    """(p, p) correlation matrix of ``cov``; rows and columns of not identified names are nan."""
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    sd = np.where(sd > 0, sd, 1.0)
    corr = cov / sd[:, None] / sd[None, :]
    for name in unidentified:
        j = names.index(name)
        corr[j, :] = corr[:, j] = np.nan
    return corr


def _error_of(names, err_theta, name: str, transform_derivative: float) -> float:
    """One-sigma error of a physical parameter p(theta_name): |dp/dtheta| sigma(theta)
    (0 when ``name`` is not fitted)."""
    if name not in names:
        return 0.0
    e = float(err_theta[names.index(name)])
    return math.inf if math.isinf(e) else float(transform_derivative * e)


def _identified_product(names, cov, sc: float, sc_err: float, stress_scale: float) -> tuple[float, float]:
    """Sigma_c x stress_scale [Pa] and its error: the variance of ln(Sigma_c stress_scale)
    is c^T cov c, finite even when each term alone is not identified."""
    c = np.zeros(len(names))
    if "log_sigma_c" in names:
        c[names.index("log_sigma_c")] = 1.0
    if "log_stress_scale" in names:
        c[names.index("log_stress_scale")] = 1.0
    prod = sc * stress_scale
    prod_err = prod * math.sqrt(max(float(c @ cov @ c), 0.0)) if c.any() else prod * (sc_err / sc)
    return prod, prod_err


def _brizmer_law_dict(law: FrictionLaw, names, err_theta) -> dict:
    """The fitted Brizmer law (eq. 2.11) with the errors of mu_inf and the exponent."""
    mu_inf, exponent = (float(x) for x in law.params)
    return {
        "kind": "brizmer",
        "formula": "mu = mu_inf coth(mu_inf (Fn/Lc)^exponent) (eq. 2.11)",
        "mu_inf": json_number(mu_inf),
        "mu_inf_err": json_number(_error_of(names, err_theta, "log_mu_inf", mu_inf)),
        "exponent": json_number(exponent),
        "exponent_err": json_number(_error_of(names, err_theta, "logit_exponent", exponent * (1.0 - exponent))),
    }


def _identifiability_note(problem: FlowCurveProblem, closure_prior, closure_used, closure_err: dict,
                          chi2_prior: float, lap: dict, fixed_sigma_c: float | None, from_brizmer: bool,
                          identified: dict | None = None) -> str:
    """The identifiability statement of a fit: what Sigma_c and Lc rest on, what is not
    identified, and the closure prior's share (``fixed_sigma_c`` [Pa] when held)."""
    law, p = problem.spec.law, len(problem.parameter_names)
    n_prior = len(problem.spec.prior_fields)
    ss = float(closure_used.stress_scale)
    sc_fixed, sc = fixed_sigma_c is not None, fixed_sigma_c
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
        not_id = [k for k, v in (identified or {}).items() if v == "not identified"]
        note += (" In this fit J^T W J is singular (rank {} of {}): not identified: {}{}.".format(
            int(np.sum(lap["eigenvalues"] > RCOND * lap["eigenvalues"].max())), p,
            ", ".join(not_id) if not_id else "", f" (coordinates {', '.join(lap['unidentified'])})"))
        if (identified or {}).get("sigma_c_times_stress_scale") == "not identified":
            note += " Here not even the product Sigma_c x stress_scale is identified by these data."
    if sc_fixed and law == "monotone":
        note += (" Here Sigma_c was held fixed at {:.4g} Pa{}: a general law absorbs the load scale, "
                 "so only mu versus Fn [N] = 6 pi a1^2 Sigma_12/stress_scale is identified (the "
                 "knots' loads in N follow from the fixed Sigma_c).".format(
                     sc, " (from a Brizmer fit)" if from_brizmer else ""))
    elif sc_fixed:
        note += f" Here Sigma_c was held fixed at the given {sc:.4g} Pa."
    return note + prior_note



#: ln Sigma_c is kept within this many e-folds of the data's stress range: beyond
#: it Sigma_c has run away (the data do not bound it) and is reported at the bound.
LOG_SIGMA_C_MARGIN = 25.0
#: Sigma_c further than this factor outside the data's stress range is flagged:
#: the data do not show the transition it sets.
SIGMA_C_RANGE_FACTOR = 100.0


def _exp_text(x: float) -> str:
    """exp(x) as text, without overflow."""
    return f"{math.exp(x):.3g}" if x < 700 else f"e^{x:.3g}"


def _clip_log_sigma_c(problem: FlowCurveProblem, theta: np.ndarray) -> tuple[np.ndarray, str | None]:
    """theta with ln Sigma_c clipped to the data's stress range +- LOG_SIGMA_C_MARGIN,
    and which bound was hit ("lower", "upper" or None)."""
    if not problem.spec.fit_sigma_c:
        return theta, None
    log_s = np.asarray(problem.data.log_stress)
    lo, hi = log_s.min() - LOG_SIGMA_C_MARGIN, log_s.max() + LOG_SIGMA_C_MARGIN
    x = float(theta[0])
    if math.isfinite(x) and lo <= x <= hi:
        return theta, None
    theta = theta.copy()
    theta[0] = lo if not x > lo else hi
    return theta, "lower" if theta[0] == lo else "upper"


def goodness_of_fit(problem: FlowCurveProblem, curves: FlowCurves, r: np.ndarray, n_parameters: int,
                    errors_given: bool, error_scale: float, p_reject: float = P_REJECT) -> dict:
    """Does the closure model describe the flow curves? (JSON-ready dict.)

    Two tests, each with its p-value; the verdict is "rejected" when either is
    below ``p_reject``:

    * misfit: with given errors, chi2 against chi2(dof)
      (:func:`jaxsusp.least_squares.chi2_p_value`); with errors estimated
      from the point-to-point scatter along each curve (model-free,
      :func:`inverse.errors.estimate_log_scatter`), chi2/dof is the ratio of
      the misfit variance to that independent estimate, tested with F(dof, m/2)
      (:func:`~jaxsusp.least_squares.variance_ratio_p_value`; m pseudo-residuals,
      counted half because neighbouring ones share points). A model that
      misses the points by far more than they scatter along their own curve
      is rejected.
    * signal: the fit against one constant viscosity for every point
      (:func:`~jaxsusp.least_squares.nested_p_value`): if the model explains
      no more than that, the data show none of the dependence on phi and
      stress the fitted parameters describe (pure noise passes the misfit
      test when its own scatter is taken as the error).

    ``error_scale``: the factor applied to the data rows' variances
    (1 with given errors, the reduced chi2 otherwise); stated in
    ``error_rescaling``.
    """
    n = problem.n_data
    n_rows = r.size
    dof = n_rows - n_parameters
    chi2 = float(r @ r)
    red = chi2 / dof if dof > 0 else math.nan
    y = np.asarray(problem.data.log_eta)
    w = np.asarray(problem.data.inv_sigma)
    ybar = float(np.sum(w**2 * y) / np.sum(w**2))
    chi2_null = float(np.sum(((y - ybar) * w) ** 2)) + float(r[n:] @ r[n:])
    dof_null = n_rows - 1
    out: dict = {"errors": "given" if errors_given else "estimated", "threshold": p_reject}
    if errors_given:
        p_fit = chi2_p_value(chi2, dof)
        out["test"] = "chi2: P(chi2(dof) >= chi2) with the given errors (scipy.stats.chi2.sf)"
    else:
        sigma, m = scatter_pseudo_residuals(curves)
        scatter_dof = 0.5 * m
        p_fit = variance_ratio_p_value(chi2, dof, scatter_dof)
        out["test"] = ("variance ratio: chi2/dof = misfit variance / scatter variance estimated "
                       "independently along each curve, P(F(dof, scatter_dof) >= chi2/dof) (scipy.stats.f.sf)")
        out["scatter_sigma_ln_eta"] = sigma
        out["scatter_pseudo_residuals"] = m
        out["scatter_dof"] = scatter_dof
    p_null = nested_p_value(chi2_null, dof_null, chi2, dof, errors_given=errors_given)
    out.update(chi2=json_number(chi2), dof=dof, reduced_chi2=json_number(red), p_value=json_number(p_fit))
    out["null_model"] = {
        "description": "one constant viscosity for every point (no dependence on phi or stress)",
        "chi2": json_number(chi2_null), "dof": dof_null, "p_value": json_number(p_null),
        "meaning": "p_value: probability that the fitted model's gain over the constant is chance",
    }
    factor = math.sqrt(error_scale) if math.isfinite(error_scale) and error_scale > 0 else math.nan
    if errors_given:
        out["error_rescaling"] = {"applied": False, "note": "given errors used as they are"}
    else:
        out["error_rescaling"] = {
            "applied": True, "variance_factor": json_number(error_scale), "error_factor": json_number(factor),
            "note": (f"sigma(ln eta) estimated from the scatter, so the parameter errors were multiplied by "
                     f"sqrt(chi2/dof) = {factor:.3g}; the verdict is judged before that rescaling, against "
                     "the scatter along each curve"),
        }
    reasons = []
    if not (p_fit >= p_reject):
        reasons.append(f"the model does not describe the data (chi2/dof = {red:.3g}, p = {p_fit:.3g})"
                       + ("" if errors_given else
                          f": it misses the points by {math.sqrt(max(red, 0.0)):.3g} x their scatter along "
                          f"each curve (sigma(ln eta) = {out['scatter_sigma_ln_eta']:.3g})"))
    if math.isfinite(p_null) and not (p_null < p_reject):
        reasons.append(f"the model explains the data no better than one constant viscosity (chi2 {chi2:.4g} vs "
                       f"{chi2_null:.4g} for the constant, p = {p_null:.3g}): the data show no significant "
                       "dependence on phi or stress")
    out["verdict"] = "rejected" if reasons else "accepted"
    out["reasons"] = reasons
    if reasons:
        out["message"] = "REJECTED: " + "; ".join(reasons)
    else:
        out["message"] = (f"accepted: chi2/dof = {red:.3g}, p = {p_fit:.3g} >= {p_reject:g}"
                          + (" (errors given)" if errors_given else
                             " (against the scatter along each curve)"))
    return out


def _identified_status(problem: FlowCurveProblem, lap: dict) -> dict:
    """Per physical parameter: "identified", "not identified" or "fixed" (the one source
    of truth for every line of the summary and the JSON)."""
    names = list(problem.parameter_names)

    def status(c: dict) -> str:
        vec = np.zeros(len(names))
        for k, v in c.items():
            if k in names:
                vec[names.index(k)] = v
        if not vec.any():
            return "fixed"
        return "identified" if combination_identified(lap, vec) else "not identified"

    out = {"sigma_c": status({"log_sigma_c": 1.0})}
    out["Lc"] = out["sigma_c"]
    out["sigma_c_times_stress_scale"] = status({"log_sigma_c": 1.0, "log_stress_scale": 1.0})
    if problem.spec.law == "brizmer":
        out["mu_inf"] = status({"log_mu_inf": 1.0})
        out["exponent"] = status({"logit_exponent": 1.0})
    for f in problem.spec.free_closure:
        out[f] = status({f"log_{f}": 1.0})
    return out


def _parameter_warnings(curves: FlowCurves, result_values: dict, bound_hit: str | None,
                        identified: dict) -> list[str]:
    """Warnings about fitted values at the edge of what the data constrain, or unphysical."""
    out = []
    smin, smax = float(curves.stress.min()), float(curves.stress.max())
    sc, sc_err, fitted = result_values["sigma_c"], result_values["sigma_c_err"], result_values["sigma_c_fitted"]
    if fitted and bound_hit is not None:
        out.append(f"Sigma_c ran away to the {bound_hit} bound of the fit ({sc:.3g} Pa, e^{LOG_SIGMA_C_MARGIN:g} "
                   f"outside the data's stresses {smin:.3g}-{smax:.3g} Pa): it is not a measured value")
    elif fitted and not (smin / SIGMA_C_RANGE_FACTOR <= sc <= smax * SIGMA_C_RANGE_FACTOR):
        out.append(f"Sigma_c = {sc:.3g} Pa is more than a factor {SIGMA_C_RANGE_FACTOR:g} outside the data's "
                   f"stresses ({smin:.3g}-{smax:.3g} Pa): at the edge of what the data can show, not a "
                   "confident value")
    if fitted and identified.get("sigma_c") == "identified" and sc > 0 and sc_err / sc > math.log(10.0):
        out.append(f"Sigma_c is barely constrained: one sigma is a factor {_exp_text(sc_err / sc)}")
    mu_inf, exponent = result_values.get("mu_inf"), result_values.get("exponent")
    if mu_inf is not None:
        if not math.isfinite(mu_inf):
            out.append(f"mu_inf = {mu_inf}: ran away (not a measured value)")
        elif mu_inf > 1.0:
            out.append(f"mu_inf = {mu_inf:.3g} > 1: implausible for a sliding friction coefficient")
        elif mu_inf < 1e-3:
            out.append(f"mu_inf = {mu_inf:.3g}: at the bound 0 of its range")
    if exponent is not None and not 0.02 <= exponent <= 0.98:
        out.append(f"exponent = {exponent:.3g}: at the bound of its range (0, 1) (eq. 2.11)")
    for name, v in (("mu_inf", mu_inf), ("exponent", exponent)):
        e = result_values.get(f"{name}_err")
        if v is not None and e is not None and identified.get(name) == "identified" and math.isfinite(e) and e > v:
            out.append(f"{name} = {v:.3g} +- {e:.3g}: not constrained by the data (one sigma exceeds the value)")
    closure = result_values["closure"]
    phi_max = float(curves.phi.max())
    for f in result_values["free_closure"]:
        v = float(getattr(closure, f))
        if f.startswith("phi_m") and v > 1.0:
            out.append(f"{f} = {v:.4g} > 1: unphysical (a volume fraction)")
        elif f.startswith("phi_m") and v <= phi_max:
            out.append(f"{f} = {v:.4g} is not above the largest phi of the data ({phi_max:g}): those "
                       "suspensions could not flow")
    return out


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
    p_reject: float = P_REJECT,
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
      p_reject: goodness-of-fit threshold: a p-value below it makes
        ``result.goodness_of_fit["verdict"]`` "rejected" (:func:`goodness_of_fit`).
    Returns:
      FitResult (judged: ``goodness_of_fit``, ``warnings``, and
      ``identifiability["identified"]`` per physical parameter).
    """
    require_x64("inverse.fit_flow_curves")
    if init_law is not None and not isinstance(init_law, FrictionLaw):
        raise ValueError(f"init_law must be a jaxsusp.friction.FrictionLaw, got {type(init_law).__name__}")
    if law == "brizmer" and init_law is not None and init_law.kind != "brizmer":
        raise ValueError(f"init_law of kind {init_law.kind!r} cannot start a Brizmer fit (use brizmer_law(...))")
    if n_adam < 0 or n_lm < 1:
        raise ValueError(f"need n_adam >= 0 and n_lm >= 1, got {n_adam}, {n_lm}")
    if not (a1_err >= 0 and math.isfinite(a1_err)):
        raise ValueError(f"a1_err = {a1_err!r} must be >= 0 [m]")
    if not 0.0 < p_reject < 1.0:
        raise ValueError(f"p_reject = {p_reject!r} must lie in (0, 1)")
    sigma_c_prior = None
    if law == "monotone" and sigma_c is None:
        prior = fit_flow_curves(curves, law="brizmer", closure=closure, a1_err=a1_err,
                                n_adam=n_adam, learning_rate=learning_rate, n_lm=n_lm,
                                closure_prior=closure_prior, p_reject=p_reject)
        sigma_c = prior.sigma_c
        sigma_c_prior = prior
        if init_law is None:
            init_law = prior.law
    problem = build_problem(curves, law=law, closure=closure, free_closure=free_closure,
                            sigma_c=sigma_c, n_knots=n_knots, mu_min=mu_min, closure_prior=closure_prior)
    starts = _start_points(problem, init_law)
    theta, r, jac = (np.asarray(a) for a in _optimise(problem, starts, jnp.asarray(learning_rate),
                                                      n_adam=n_adam, n_lm=n_lm))
    theta, bound_hit = _clip_log_sigma_c(problem, theta)
    if bound_hit is not None:
        r = np.asarray(problem.residuals(jnp.asarray(theta)))
        jac = np.asarray(jax.jacfwd(problem.residuals)(jnp.asarray(theta)))
    bad_rows = ~np.all(np.isfinite(jac), axis=1)
    if bad_rows.any():
        # Derivatives at or next to jamming can be non-finite: those rows carry no
        # usable curvature (warned about below), the rest still give the errors.
        jac = np.where(np.isfinite(jac), jac, 0.0)
    grad = jac.T @ r
    names = problem.parameter_names
    n, p = problem.n_data, theta.size
    _, errors_given, error_model = log_errors(curves)
    # Estimated data errors are rescaled by the data's own reduced chi2; the
    # prior rows keep their simulation-measured weight.
    post = posterior(jac, r, names, rescale_rows=None if errors_given else n)
    chi2, chi2_prior = post.chi2, float(r[n:] @ r[n:])
    cov, err_theta, lap = post.covariance, post.stderr, post.rank
    corr = _correlation(cov, names, lap["unidentified"])
    decrement = float(grad @ np.linalg.pinv(jac.T @ jac, rcond=RCOND) @ grad)
    converged = bool(np.isfinite(chi2) and decrement < 1e-6 * max(1.0, chi2))

    log_sigma_c, law_obj, closure_used = problem.unpack(jnp.asarray(theta))
    sc_fixed = not problem.spec.fit_sigma_c
    if sc_fixed:
        sc = float(sigma_c)
        sc_err = sigma_c_prior.sigma_c_err if sigma_c_prior is not None else 0.0
    else:
        sc = float(np.exp(log_sigma_c))
        sc_err = _error_of(names, err_theta, "log_sigma_c", sc)
    prod, prod_err = _identified_product(names, cov, sc, sc_err, float(closure_used.stress_scale))
    lc = float(critical_load_from_stress(sc, curves.a1))
    lc_rel = math.hypot(sc_err / sc, 2.0 * a1_err / curves.a1)
    lc_err = lc * lc_rel if math.isfinite(lc_rel) else math.inf
    if law == "brizmer":
        mu_law = _brizmer_law_dict(law_obj, names, err_theta)
    else:
        knots, mu_min_used = (np.asarray(a) for a in problem.fixed.law_aux)
        fn_knots = np.exp(knots) * lc
        mu_law = {"kind": "monotone", "fn_N": json_array(fn_knots)}
    closure_err = {f: float(getattr(closure_used, f)) * err_theta[names.index(f"log_{f}")]
                   for f in problem.spec.free_closure}

    identified = _identified_status(problem, lap)
    note = _identifiability_note(problem, closure_prior, closure_used, closure_err, chi2_prior, lap,
                                 sc if sc_fixed else None, sigma_c_prior is not None, identified)
    gof = goodness_of_fit(problem, curves, r, p, errors_given, post.error_scale, p_reject)
    warn = _parameter_warnings(
        curves,
        dict(sigma_c=sc, sigma_c_err=sc_err, sigma_c_fitted=not sc_fixed, closure=closure_used,
             free_closure=problem.spec.free_closure,
             mu_inf=float(law_obj.params[0]) if law == "brizmer" else None,
             exponent=float(law_obj.params[1]) if law == "brizmer" else None,
             mu_inf_err=mu_law.get("mu_inf_err") if law == "brizmer" else None,
             exponent_err=mu_law.get("exponent_err") if law == "brizmer" else None),
        bound_hit, identified)
    if sigma_c_prior is not None:
        warn = [f"(Brizmer fit that set Sigma_c) {w}" for w in sigma_c_prior.warnings] + warn
    if bad_rows.any():
        warn.append(f"non-finite derivatives at {int(bad_rows.sum())} of {bad_rows.size} residual rows (points at "
                    "or next to jamming): left out of the error estimate")
    if not np.all(np.isfinite(r)):
        warn.append("non-finite residuals at the optimum: chi2 and the errors are not meaningful")
    if not converged:
        warn.append("the optimiser did not converge")
    identifiability = {
        "note": note,
        "identified": identified,
        "identified_combination": "sigma_c_Pa * stress_scale",
        "singular": lap["singular"],
        "unidentified": lap["unidentified"],
        "null_directions": lap["null_directions"],
        "scaled_hessian_eigenvalues": json_array(lap["eigenvalues"]),
        "condition_number": json_number(lap["condition_number"]),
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
        goodness_of_fit=gof,
        warnings=tuple(warn),
    )
    if law == "monotone":
        mu, mu_err = result.friction(fn_knots)
        _, mu_jac = _friction_and_jacobian(problem, jnp.asarray(theta), jnp.asarray(fn_knots),
                                           6.0 * math.pi * curves.a1**2)
        identified["mu_knots"] = [
            "fixed" if not np.any(row) else
            ("identified" if combination_identified(lap, row) and math.isfinite(e) else "not identified")
            for row, e in zip(np.asarray(mu_jac), mu_err)]
        identified["mu_inf"] = identified["mu_knots"][-1]
        mu_err = np.where([st == "not identified" for st in identified["mu_knots"]], np.inf, mu_err)
        mu_law.update(
            formula="monotone PCHIP in ln(Fn/Lc) through the knots (jaxsusp.friction.monotone_law)",
            mu=json_array(mu), mu_err=json_array(mu_err),
            log_load_knots=json_array(knots), mu_min=float(mu_min_used),
            mu_inf=float(mu[-1]), mu_inf_err=json_number(mu_err[-1]),
            exponent=None, exponent_err=None,
            note="mu_inf is the law's high-load value (last knot); a general law has no exponent",
        )
    return result

