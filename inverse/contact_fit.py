"""Contact-parameter fit: ln Lc and ln delta_c/hr from short-window simulations against targets.

Gauss-Newton (Levenberg-Marquardt damped, :mod:`jaxsusp.least_squares`) on
ln(observable) at the surrogate points against target values, with the
forward-mode Jacobian of the windows (:mod:`inverse.window`); errors from
(J^T W J)^-1; a quantitative identifiability statement per parameter from the
sensitivities d ln eta / d ln p and their ensemble errors.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import Sequence

import numpy as np

from jaxsusp.least_squares import Damping, damped_step, laplace, limit_step, posterior, update_damping
from jaxsusp.simulate import OBSERVABLES

from .checks import positive_finite
from .ensemble import Ensemble, SimulationFailure, check_ensembles, shear_members
from .window import FIT_WRT, check_window, check_wrt, finite_difference_check, params_at, window_response

__all__ = ["ContactFit", "fit_contact_parameters"]

# Damping of the contact fit: lambda >= 1e-9 after an accepted step, never capped.
_DAMPING = Damping(minimum=1e-9, clip=False)


def _damp(lam: float, accepted: bool) -> float:
    return float(update_damping(lam, accepted, _DAMPING))


@dataclasses.dataclass(frozen=True)
class ContactFit:
    """Result of :func:`fit_contact_parameters` (simulator units; one-sigma errors).

    Attributes:
      wrt: fitted names (subset of ("log_lc", "log_delta_c")).
      theta: (K,) ln(p/p_ref) at the optimum; stderr: (K,) from (J^T W J)^-1
        (inf if not identified); covariance (K, K); correlation (K, K).
      ratios: {name: exp(theta)}, ratio_err: {name: exp(theta) stderr}.
      lc_ratio, delta_c_over_hr (and their errors): the physical values;
        Lc = lc_ratio x each point's reference Lc.
      sensitivity: (P, K) d ln y / d ln p at the optimum; sensitivity_err: (P, K).
      identifiability: per-parameter dict (sigma, max |sensitivity| and its
        error, the relative change of y for a factor 2 in p, weak flag, note)
        plus the rank analysis of J^T W J.
      chi2, dof: at the optimum (weights include target and ensemble errors).
      model, model_err, target, target_err: (P,) values of y.
      n_iter, converged, history: iterations, convergence (every step below
        step_tol sigma), [(theta, chi2)] per evaluation.
      gradient_check: GradientCheck per point at the optimum (or None).
      budget_member_strain: strain integrated over all evaluations (a tangent
        pass counted as one primal: M x (relax + window) x (1 + K) per point),
        plus the re-shear and the gradient check; wall_s: wall time (s).
      observable: the fitted observable.
      ensembles: the P ensembles as last evaluated (re-sheared ones with
        ``reshear_strain > 0``; the inputs otherwise).
      messages: rejected (failed) trials and parameters left on their bound.
    """

    wrt: tuple
    theta: np.ndarray
    stderr: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    ratios: dict
    ratio_err: dict
    lc_ratio: float
    lc_ratio_err: float
    delta_c_over_hr: float
    delta_c_over_hr_err: float
    sensitivity: np.ndarray
    sensitivity_err: np.ndarray
    identifiability: dict
    chi2: float
    dof: int
    model: np.ndarray
    model_err: np.ndarray
    target: np.ndarray
    target_err: np.ndarray
    n_iter: int
    converged: bool
    history: list
    gradient_check: tuple | None
    budget_member_strain: float
    wall_s: float
    observable: str
    ensembles: tuple
    messages: tuple = ()

    def sigma_c(self, sigma_c_ref: float) -> tuple[float, float]:
        """Sigma_c = lc_ratio x sigma_c_ref (eq. 3.5: Lc = 6 pi a1^2 Sigma_c), with its error.

        sigma_c_ref: the Sigma_c (any unit, e.g. Pa) that defined the reference
        (under stress control: the one used to reduce the target stresses).
        """
        sigma_c_ref = positive_finite("sigma_c_ref", sigma_c_ref)
        return self.lc_ratio * sigma_c_ref, self.lc_ratio_err * sigma_c_ref

    def summary(self) -> str:
        lines = [f"contact-parameter fit to {self.target.size} points ({self.observable}, "
                 f"{self.n_iter} iterations, {'converged' if self.converged else 'NOT converged'})"]
        for k, w in enumerate(self.wrt):
            lines.append(f"  {w:<12} theta = {self.theta[k]:+.4f} +- {self.stderr[k]:.3g}  "
                         f"(ratio {self.ratios[w]:.4g} +- {self.ratio_err[w]:.3g})")
        if "log_delta_c" in self.wrt:
            lines.append(f"  delta_c/hr = {self.delta_c_over_hr:.4g} +- {self.delta_c_over_hr_err:.3g}")
        lines.append(f"  chi2 = {self.chi2:.4g}, dof = {self.dof}")
        for w in self.wrt:
            lines.append(f"  {self.identifiability[w]['note']}")
        if self.gradient_check is not None:
            worst = max(c.max_rel_error for c in self.gradient_check)
            lines.append(f"  forward mode vs central differences (CRN): max relative error {worst:.2e}")
        lines += [f"  NOTE: {m}" for m in self.messages]
        return "\n".join(lines)


def _identifiability(wrt, theta_err, sens, sens_err, log_err, threshold):
    """Per-parameter statement from the sensitivities S_ik = d ln y_i / d theta_k."""
    out = {}
    for k, w in enumerate(wrt):
        i = int(np.argmax(np.abs(sens[:, k])))
        s, e = float(sens[i, k]), float(sens_err[i, k])
        change = abs(2.0 ** s - 1.0)  # relative change of y for a factor 2 in p
        weak = (not math.isfinite(theta_err[k])) or theta_err[k] > threshold
        label = {"log_lc": "Lc", "log_delta_c": "delta_c/hr"}[w]
        note = (f"{label}: max |d ln y/d ln p| = {abs(s):.3g} +- {e:.2g} (point {i}); a factor 2 in {label} "
                f"changes y by {100 * change:.3g} % against a per-point error of {100 * float(np.median(log_err)):.3g} %; "
                f"sigma(ln p) = {theta_err[k]:.3g}: "
                + ("WEAKLY IDENTIFIED (not pinned within a factor exp(%.3g))" % threshold if weak else "identified"))
        out[w] = dict(sigma_log=float(theta_err[k]), max_abs_sensitivity=abs(s), sensitivity_err=e,
                      point=i, change_for_factor_2=change, weak=bool(weak), note=note)
    return out


def fit_contact_parameters(
    ensembles: Sequence[Ensemble],
    target,
    target_err,
    *,
    wrt: Sequence[str] = ("log_lc",),
    theta0=None,
    window: float = 0.05,
    relax: float = 0.0,
    observable: str = "eta",
    max_iter: int = 10,
    step_tol: float = 0.05,
    max_step: float = 1.0,
    theta_bound: float = 3.0,
    reshear_strain: float = 0.0,
    check_gradients: bool = True,
    fd_step: float = 1e-5,
    weak_threshold: float = math.log(2.0),
) -> ContactFit:
    """Fit ln Lc and/or ln delta_c/hr so that the surrogate matches target values.

    Residuals r_i = (ln t_i - ln y_i(theta)) / s_i, with y_i the ensemble-mean
    window average of ``observable`` at point i, parameters
    p = p_ref exp(theta) (:func:`params_at`), and s_i^2 = (dt_i/t_i)^2 +
    (se_i/y_i)^2 (target error and ensemble error). Steps: Gauss-Newton with
    Levenberg-Marquardt damping, A = (d ln y/d theta)/s from the forward-mode
    Jacobian, delta = (A^T A + lambda diag A^T A)^-1 A^T r
    (:func:`jaxsusp.least_squares.damped_step`), scaled to a trust
    radius (``max_step`` in ln p, halved on each rejection) and kept inside
    |theta_k| <= ``theta_bound``; with ``reshear_strain = 0`` (sample-average
    approximation, deterministic) a step that raises chi2 is rejected and
    lambda raised. A trial whose simulation fails (non-finite state, or a
    non-positive observable) is rejected too, the states restored. Converged
    when every |delta_k| < step_tol sigma_k; a parameter left on its bound is
    reported (not converged: the data pull it beyond the window protocol's
    trusted range, typically because the noise exceeds the signal).
    Covariance (J^T W J)^-1 at the last evaluation; a parameter whose sigma
    exceeds ``weak_threshold`` (ln units) is reported as weakly identified,
    with the sensitivity behind it (see ContactFit.identifiability).

    Args:
      ensembles: P ensembles (their reference Params define p_ref; all must
        share delta_c/hr if "log_delta_c" is fitted).
      target: (P,) positive target values of ``observable`` (e.g. eta_S).
      target_err: (P,) one-sigma errors of the targets (>= 0).
      wrt: parameters, from ("log_lc", "log_delta_c").
      theta0: (K,) start (default zeros: the reference).
      window, relax: window protocol (:func:`window_response`).
      observable: a positive observable of :data:`jaxsusp.simulate.OBSERVABLES`.
      max_iter: evaluations of the surrogate (each M x P x K tangent windows).
      step_tol, max_step: convergence threshold (in sigma) and trust radius (ln units).
      theta_bound: largest |ln p/p_ref| tried (3: a factor 20).
      reshear_strain: strain sheared at the current parameters before each
        evaluation (0: fixed states; > 0: the windows start from the steady
        microstructure of the current iterate).
      check_gradients: check the final Jacobian against central differences
        (common random numbers) at every point.
      fd_step: step in ln p of that check.
      weak_threshold: sigma(ln p) above which a parameter is flagged weakly identified.
    """
    t_start = time.perf_counter()
    ensembles = check_ensembles(ensembles)
    n_pts = len(ensembles)
    wrt = check_wrt(wrt, "rate", allowed=FIT_WRT)
    if not wrt:
        raise ValueError("wrt: give at least one parameter to fit")
    if observable not in OBSERVABLES:
        raise ValueError(f"observable = {observable!r}: not one of {list(OBSERVABLES)}")
    target = np.asarray(target, float)
    target_err = np.asarray(target_err, float)
    if target.shape != (n_pts,) or target_err.shape != (n_pts,):
        raise ValueError(f"target and target_err must have shape ({n_pts},) (one per ensemble), "
                         f"got {target.shape} and {target_err.shape}")
    if not (np.all(np.isfinite(target)) and np.all(target > 0)):
        raise ValueError(f"target must be finite and > 0 (the fit is in ln {observable}), got {target}")
    if not (np.all(np.isfinite(target_err)) and np.all(target_err >= 0)):
        raise ValueError(f"target_err must be finite and >= 0, got {target_err}")
    theta = np.zeros(len(wrt)) if theta0 is None else np.asarray(theta0, float)
    if theta.shape != (len(wrt),) or not np.all(np.isfinite(theta)):
        raise ValueError(f"theta0 must be {len(wrt)} finite numbers (ln p/p_ref for {wrt}), got {theta0!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter = {max_iter!r} must be an integer >= 1")
    step_tol = positive_finite("step_tol", step_tol)
    max_step = positive_finite("max_step", max_step)
    theta_bound = positive_finite("theta_bound", theta_bound)
    if np.any(np.abs(theta) > theta_bound):
        raise ValueError(f"theta0 = {theta0!r} lies outside |theta| <= theta_bound = {theta_bound}")
    reshear_strain = positive_finite("reshear_strain", reshear_strain, allow_zero=True)
    weak_threshold = positive_finite("weak_threshold", weak_threshold)
    if "log_delta_c" in wrt:
        ratios = {round(float(e.params.delta_c / e.params.hr), 12) for e in ensembles}
        if len(ratios) != 1:
            raise ValueError(f"the ensembles' reference delta_c/hr differ ({sorted(ratios)}): no common parameter")
    for e in ensembles:
        check_window(e, window, relax)

    log_t = np.log(target)
    rel_t = target_err / target
    budget = 0.0

    def evaluate(th, ens):
        nonlocal budget
        resp = []
        for e in ens:
            resp.append(window_response(e, params_at(e.params, wrt, th), window, relax=relax, wrt=wrt,
                                        observables=(observable,)))
            budget += e.n_members * (relax + window) * (1 + len(wrt))
        y = np.array([r.value[0] for r in resp])
        if not np.all(y > 0):
            raise SimulationFailure(f"{observable} <= 0 at theta = {th}: cannot fit in ln {observable}")
        se = np.array([r.stderr[0] for r in resp])
        jac = np.array([r.jacobian[0] for r in resp])  # (P, K) dy/dtheta
        jse = np.array([r.jacobian_stderr[0] for r in resp])
        s = np.sqrt(rel_t**2 + (se / y) ** 2)
        if not np.all(s > 0):
            raise ValueError("zero error at a point (target_err = 0 and identical members): no weights")
        r = (log_t - np.log(y)) / s
        a = jac / y[:, None] / s[:, None]
        return dict(theta=th.copy(), y=y, se=se, jac=jac, jse=jse, s=s, r=r, a=a, chi2=float(r @ r), resp=resp)

    def reshear(ens, th):
        nonlocal budget
        if reshear_strain == 0:
            return ens
        out = []
        for e in ens:
            p = params_at(e.params, wrt, th)
            sts, _ = shear_members(e.simulation, e.states, p, [float(st.strain) + reshear_strain for st in e.states],
                                   f"re-shear (seeds {e.seeds[0]}..{e.seeds[-1]})", e.batched)
            budget += e.n_members * reshear_strain
            out.append(e.replace_states(sts))
        return out

    current = list(ensembles)
    current = reshear(current, theta)
    ev = evaluate(theta, current)
    history = [(theta.copy(), ev["chi2"])]
    lam, radius, converged, n_iter, messages = 1e-3, max_step, False, 1, []
    while n_iter < max_iter:
        a, r = ev["a"], ev["r"]
        # a = d ln y/d theta / s = -dr/dtheta: the shared Levenberg-Marquardt step.
        step = np.asarray(damped_step(-a, r, lam))
        # Trust radius in ln p: scale (keeps the direction), halved on rejection.
        step = limit_step(step, radius)
        sigma = np.sqrt(np.clip(np.diag(laplace(a.T @ a, wrt)["covariance"]), 0.0, None))
        if np.all(np.abs(step) < step_tol * np.where(sigma > 0, sigma, np.inf)):
            converged = True
            break
        trial = np.clip(ev["theta"] + step, -theta_bound, theta_bound)
        if np.all(trial == ev["theta"]):  # pinned against the bound
            break
        before = current
        n_iter += 1
        try:
            current = reshear(current, trial)
            ev_t = evaluate(trial, current)
        except SimulationFailure as exc:
            messages.append(f"trial theta = {np.round(trial, 4).tolist()} rejected: {exc}")
            history.append((trial.copy(), math.inf))
            current = before
            lam, radius = _damp(lam, False), 0.5 * min(radius, float(np.max(np.abs(trial - ev["theta"]))))
            continue
        history.append((trial.copy(), ev_t["chi2"]))
        if reshear_strain > 0 or ev_t["chi2"] <= ev["chi2"]:
            ev, lam, radius = ev_t, _damp(lam, True), max_step
        else:
            lam, radius = _damp(lam, False), 0.5 * min(radius, float(np.max(np.abs(trial - ev["theta"]))))
    post = posterior(-ev["a"], ev["r"], wrt)
    lap, cov, err = post.rank, post.covariance, post.stderr.copy()
    at_bound = [w for k, w in enumerate(wrt) if abs(ev["theta"][k]) >= theta_bound * (1 - 1e-12)]
    if at_bound:
        converged = False
        messages.append(f"{at_bound} on the bound |theta| = {theta_bound}: the targets pull beyond the "
                        "trusted range (noise larger than the signal?); errors are those at the bound")
    sd = np.where(np.isfinite(err) & (err > 0), err, 1.0)
    corr = cov / sd[:, None] / sd[None, :]
    th = ev["theta"]
    sens = ev["jac"] / ev["y"][:, None]
    sens_err = ev["jse"] / ev["y"][:, None]
    ident = _identifiability(wrt, err, sens, sens_err, np.sqrt(rel_t**2 + (ev["se"] / ev["y"]) ** 2), weak_threshold)
    ident["rank_analysis"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                              for k, v in lap.items() if k != "covariance"}
    ident["at_bound"] = at_bound
    ratios = {w: float(math.exp(th[k])) for k, w in enumerate(wrt)}
    ratio_err = {w: ratios[w] * float(err[k]) for k, w in enumerate(wrt)}
    ref_dc = float(ensembles[0].params.delta_c / ensembles[0].params.hr)
    checks = None
    if check_gradients:
        checks = tuple(
            finite_difference_check(e, params_at(e.params, wrt, th), window, relax=relax, wrt=wrt,
                                    observables=(observable,), h=fd_step, response=ev["resp"][i])
            for i, e in enumerate(current))
        budget += sum(e.n_members * (relax + window) * 2 * len(wrt) for e in current)
    return ContactFit(
        wrt=wrt, theta=th, stderr=err, covariance=cov, correlation=corr, ratios=ratios, ratio_err=ratio_err,
        lc_ratio=ratios.get("log_lc", 1.0), lc_ratio_err=ratio_err.get("log_lc", 0.0),
        delta_c_over_hr=ref_dc * ratios.get("log_delta_c", 1.0),
        delta_c_over_hr_err=ref_dc * ratio_err.get("log_delta_c", 0.0),
        sensitivity=sens, sensitivity_err=sens_err, identifiability=ident,
        chi2=ev["chi2"], dof=n_pts - len(wrt), model=ev["y"], model_err=ev["se"], target=target,
        target_err=target_err, n_iter=n_iter, converged=converged, history=history, gradient_check=checks,
        budget_member_strain=budget, wall_s=time.perf_counter() - t_start, observable=observable,
        ensembles=tuple(current), messages=tuple(messages))
