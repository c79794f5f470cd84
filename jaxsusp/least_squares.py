"""Least-squares core: damped Gauss-Newton (Levenberg-Marquardt) and Laplace errors.

Every fit in jaxsusp and inverse minimises chi2(theta) = sum_i r_i(theta)^2 of
weighted residuals r (n,) over coordinates theta (p,) (usually unbounded
transforms of the physical parameters, e.g. ln Sigma_c), and reports errors
from the curvature at the optimum. This module holds the pieces they share:

* :func:`damped_step`: the Levenberg-Marquardt step
  delta = -(J^T J + lambda D)^-1 J^T r with Marquardt's scaling
  D = diag(J^T J) (floored, so that a dead direction stays invertible).
* :class:`Damping` and :func:`update_damping`: the damping schedule (lambda
  times 0.3 on an accepted step, times 10 on a rejected one).
* :func:`levenberg_marquardt`: the whole iteration (jittable, vmappable):
  accept a trial only if chi2 does not grow (and the trial is feasible),
  optional box bounds on theta, stop on a small relative chi2 change, a small
  gradient, or when lambda exceeds its maximum.
* :func:`laplace_covariance` (jittable, batched) and :func:`laplace` (with the
  rank analysis by parameter name): cov(theta) = (J^T W J)^+ in diagonally
  scaled form, directions with a relative eigenvalue below ``rcond`` reported
  as not identified.
* :func:`posterior`: chi2, dof, reduced chi2 and the Laplace covariance of a
  fit, with the data rows' errors optionally rescaled by their reduced chi2
  (errors estimated from the scatter rather than given).
* :func:`combination_identified`: whether a linear combination of theta is
  identified, by the same rule as the names :func:`laplace` reports.
* Goodness of fit (p-values, scipy imported on first use): :func:`chi2_p_value`
  (given errors), :func:`variance_ratio_p_value` (errors estimated from an
  independent scatter estimate), :func:`nested_p_value` (does the model
  explain more than a simpler one); :data:`P_REJECT` is the default threshold.

Units: whatever the caller's residuals and coordinates carry; residuals are
dimensionless (misfit over its one-sigma error), so chi2 is too.
"""
from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "P_REJECT",
    "RCOND",
    "Damping",
    "LMResult",
    "Posterior",
    "chi2_p_value",
    "combination_identified",
    "damped_step",
    "laplace",
    "laplace_covariance",
    "levenberg_marquardt",
    "limit_step",
    "nested_p_value",
    "posterior",
    "require_x64",
    "update_damping",
    "variance_ratio_p_value",
]

#: Relative eigenvalue (of the diagonally scaled J^T W J) below which a direction
#: is reported as not identified.
RCOND = 1e-9

#: Default goodness-of-fit threshold: a fit whose p-value is below it is rejected
#: (the model does not describe the data within their errors).
P_REJECT = 1e-3

#: Component (in the diagonally scaled coordinates) above which a null direction
#: makes a coordinate, or a combination of coordinates, not identified.
NULL_COMPONENT = 0.05


def require_x64(what: str) -> None:
    """Raise RuntimeError unless float64 is enabled: the rank analysis and the
    Levenberg-Marquardt steps of the fits assume it (``what`` names the caller)."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            f"{what} needs float64: call jax.config.update('jax_enable_x64', True) first "
            "(the jaxsusp command line does)"
        )


class Damping(NamedTuple):
    """Levenberg-Marquardt damping schedule.

    Attributes:
      initial: lambda at the first step (dimensionless: D is diag(J^T J)).
      decrease: factor on an accepted step; increase: factor on a rejected one.
      minimum: floor of lambda after an accepted step.
      maximum: with ``clip`` True, the cap of lambda after a rejected step (the
        iteration never stops on lambda); with ``clip`` False, a lambda above it
        after a rejection stops :func:`levenberg_marquardt` (stalled).
      clip: see ``maximum``.
    """

    initial: float = 1e-3
    decrease: float = 0.3
    increase: float = 10.0
    minimum: float = 1e-12
    maximum: float = 1e12
    clip: bool = True


def update_damping(lam, accepted, damping: Damping = Damping()):
    """Next lambda: max(lambda decrease, minimum) if ``accepted``, else lambda increase
    (capped at ``maximum`` when ``damping.clip``). Scalars or arrays (broadcast)."""
    down = jnp.maximum(lam * damping.decrease, damping.minimum)
    up = lam * damping.increase
    if damping.clip:
        up = jnp.minimum(up, damping.maximum)
    return jnp.where(accepted, down, up)


def damped_step(jac, r, lam, *, floor: float = 1e-12, tiny: float = 1e-300):
    """Levenberg-Marquardt step delta = -(J^T J + lambda D)^-1 J^T r.

    D = diag(d), d = diag(J^T J) + floor max(diag(J^T J)) + tiny: Marquardt's
    scaling, floored so that a direction the residuals do not see stays
    invertible (``floor = tiny = 0`` gives plain diag(J^T J)).

    Args:
      jac: (..., n, p) Jacobian dr/dtheta; r: (..., n) residuals; lam: (...,)
        damping (leading batch dimensions broadcast).
    Returns:
      (..., p) step in theta (add it to theta).
    """
    jac, r = jnp.asarray(jac), jnp.asarray(r)
    a = jnp.einsum("...ni,...nj->...ij", jac, jac)
    g = jnp.einsum("...ni,...n->...i", jac, r)
    d = jnp.diagonal(a, axis1=-2, axis2=-1)
    d = d + floor * jnp.max(d, axis=-1, keepdims=True) + tiny
    lam = jnp.asarray(lam)[..., None]
    damped = a + (lam * d)[..., None] * jnp.eye(a.shape[-1], dtype=a.dtype)
    return -jnp.linalg.solve(damped, g[..., None])[..., 0]


def limit_step(step, radius: float):
    """Scale ``step`` (p,) so that max|step_k| <= ``radius`` (a trust radius in theta
    units), keeping its direction."""
    step = np.asarray(step)
    return step * min(1.0, radius / max(float(np.max(np.abs(step))), 1e-300))


class LMResult(NamedTuple):
    """Result of :func:`levenberg_marquardt` (jax arrays).

    Attributes:
      theta: (p,) the optimum; residuals: (n,) and jacobian: (n, p) there.
      chi2: sum of squared residuals at theta.
      n_iter: iterations taken (each evaluates one trial).
      converged: stopped by the chi2 or gradient tolerance, or stalled (lambda
        above its maximum) with a gradient max|J^T r| < 1e-8 max(1, chi2).
      damping: the last lambda.
    """

    theta: jax.Array
    residuals: jax.Array
    jacobian: jax.Array
    chi2: jax.Array
    n_iter: jax.Array
    converged: jax.Array
    damping: jax.Array


def levenberg_marquardt(
    residuals_and_jacobian: Callable[[jax.Array], tuple[jax.Array, jax.Array]],
    theta0,
    *,
    max_iter=100,
    rtol: float | None = 1e-10,
    step_tol: float = 1e-12,
    gtol=None,
    lower=None,
    upper=None,
    feasible: Callable[[jax.Array], jax.Array] | None = None,
    damping: Damping = Damping(),
    chi2_slack: float = 0.0,
    floor: float = 1e-12,
    tiny: float = 1e-300,
) -> LMResult:
    """Minimise chi2 = |r(theta)|^2 by Levenberg-Marquardt (jittable, vmappable).

    Each iteration proposes theta + :func:`damped_step` (clipped into
    [lower, upper] if given), evaluates the residuals there, and accepts the
    trial if chi2 is finite and does not grow beyond chi2 (1 + chi2_slack)
    (and ``feasible(trial)``);
    lambda follows ``damping`` (:func:`update_damping`). Stops:

    * ``gtol``: |J^T r| < gtol before a step (converged);
    * ``rtol``: an accepted step lowers chi2 by at most rtol max(chi2, 1e-300),
      or its largest component is below ``step_tol`` (converged; ``rtol=None``
      disables the test, e.g. for a fixed iteration count);
    * a rejection that lifts lambda above ``damping.maximum`` (only when
      ``damping.clip`` is False): converged iff max|J^T r| < 1e-8 max(1, chi2);
    * ``max_iter`` iterations (not converged).

    Args:
      residuals_and_jacobian: theta (p,) -> (r (n,), dr/dtheta (n, p)).
      theta0: (p,) start.
      max_iter: iteration cap (may be traced).
      lower, upper: (p,) box bounds on theta (or None).
      chi2_slack: relative growth of chi2 still accepted (0: none). A slack of
        the order of the round-off of chi2 (~1e-13) lets Gauss-Newton steps
        drive the gradient below ``gtol`` once chi2 no longer resolves them.
      floor, tiny: the floor of Marquardt's scaling (:func:`damped_step`).
    Returns:
      LMResult.
    """
    theta0 = jnp.asarray(theta0, float)
    r0, j0 = residuals_and_jacobian(theta0)
    chi2_0 = jnp.sum(r0 * r0)
    false = jnp.asarray(False)
    init = (theta0, r0, j0, chi2_0, jnp.asarray(damping.initial, float), jnp.asarray(0), false, false)

    def cond(carry):
        *_, k, done, _ = carry
        return (~done) & (k < max_iter)

    def body(carry):
        theta, r, jac, chi2, lam, k, _, _ = carry
        g = jac.T @ r
        flat = jnp.asarray(False) if gtol is None else jnp.sqrt(jnp.sum(g * g)) < gtol
        step = damped_step(jac, r, lam, floor=floor, tiny=tiny)
        trial = theta + step
        if lower is not None or upper is not None:
            trial = jnp.clip(trial, lower, upper)
        r_t, jac_t = residuals_and_jacobian(trial)
        chi2_t = jnp.sum(r_t * r_t)
        ok = jnp.isfinite(chi2_t) & (chi2_t <= chi2 * (1.0 + chi2_slack)) & ~flat
        if feasible is not None:
            ok = ok & feasible(trial)
        if rtol is None:
            small = false
        else:
            small = ok & ((chi2 - chi2_t <= rtol * jnp.maximum(chi2, 1e-300)) | (jnp.max(jnp.abs(step)) < step_tol))
        new_lam = update_damping(lam, ok, damping)
        stalled = ~ok & ~flat & (new_lam > damping.maximum)
        stalled_ok = stalled & (jnp.max(jnp.abs(g)) < 1e-8 * jnp.maximum(1.0, chi2))
        pick = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
        return (pick(trial, theta), pick(r_t, r), pick(jac_t, jac), pick(chi2_t, chi2),
                jnp.where(flat, lam, new_lam), k + jnp.where(flat, 0, 1),
                flat | small | stalled, flat | small | stalled_ok)

    theta, r, jac, chi2, lam, k, _, converged = jax.lax.while_loop(cond, body, init)
    return LMResult(theta, r, jac, chi2, k, converged, lam)


# --------------------------------------------------------------------------- Laplace errors
def laplace_covariance(information, rcond: float = RCOND):
    """Covariance (J^T W J)^+ in diagonally scaled form (jittable, batched).

    Scaling by s = diag(J^T W J)^(-1/2) makes the eigenvalues independent of
    the units of theta; eigenvalues below rcond x the largest are dropped from
    the pseudo-inverse (directions the data do not identify). A zero diagonal
    entry (a coordinate the residuals do not depend on) is scaled by 1.

    Args:
      information: (..., p, p) J^T W J (symmetric, positive semi-definite).
    Returns:
      (covariance (..., p, p), scaled eigenvalues (..., p) ascending,
      eigenvectors (..., p, p) as columns, kept (..., p) bool, dead (..., p)
      bool: the zero-diagonal coordinates).
    """
    info = jnp.asarray(information)
    d = jnp.diagonal(info, axis1=-2, axis2=-1)
    dead = d <= 0
    s = 1.0 / jnp.sqrt(jnp.where(dead, 1.0, d))
    scaled = info * s[..., :, None] * s[..., None, :]
    w, v = jnp.linalg.eigh(scaled)
    keep = w > rcond * jnp.max(w, axis=-1, keepdims=True)
    inv_w = jnp.where(keep, 1.0 / jnp.where(keep, w, 1.0), 0.0)
    inv_scaled = jnp.einsum("...ik,...k,...jk->...ij", v, inv_w, v)
    return inv_scaled * s[..., :, None] * s[..., None, :], w, v, keep, dead


def laplace(information, names: Sequence[str], rcond: float = RCOND) -> dict[str, Any]:
    """Laplace covariance of one fit with its rank analysis by parameter name (host side).

    Args:
      information: (p, p) J^T W J.
      names: the p coordinate names.
    Returns:
      dict: covariance (p, p) numpy; eigenvalues (p,) of the scaled matrix;
      condition_number (inf if singular); null_directions: list of
      {name: component} (components above 1e-3) of the dropped eigenvectors
      and dead coordinates; unidentified: sorted names with a component above
      0.05 in a null direction; singular: any null direction;
      null_vectors: those directions as (p,) arrays in the scaled
      coordinates, and scale (p,) the scaling s (theta = s theta_scaled), for
      :func:`combination_identified`.
    """
    cov, w, v, keep, dead = (np.asarray(a) for a in laplace_covariance(jnp.asarray(information, float), rcond))
    null = [v[:, k] for k in np.flatnonzero(~keep)]
    for j in np.flatnonzero(dead):
        e = np.zeros(len(names))
        e[j] = 1.0
        null.append(e)
    directions = [{n: float(c) for n, c in zip(names, vec) if abs(c) > 1e-3} for vec in null]
    unidentified = sorted({names[j] for vec in null for j in np.flatnonzero(np.abs(vec) > NULL_COMPONENT)})
    d = np.diagonal(np.asarray(information, float))
    return dict(
        null_vectors=[np.asarray(vec) for vec in null],
        scale=np.where(d > 0, 1.0 / np.sqrt(np.where(d > 0, d, 1.0)), 1.0),
        covariance=cov,
        eigenvalues=w,
        condition_number=float(w.max() / w.min()) if w.min() > 0 else math.inf,
        null_directions=directions,
        unidentified=unidentified,
        singular=bool(null),
    )


def combination_identified(rank: dict[str, Any], c) -> bool:
    """Whether the linear combination c^T theta (c (p,)) is identified by the fit whose
    rank analysis is ``rank`` (the dict of :func:`laplace`).

    The rule of :func:`laplace`'s ``unidentified`` names, applied to a
    direction: in the diagonally scaled coordinates (theta = S theta_s) the
    combination is u = S c / |S c|, and it is not identified when some null
    direction v has |u . v| > NULL_COMPONENT. For c a unit vector e_j this is
    exactly "names[j] is in rank['unidentified']". c = 0 (nothing fitted) is
    identified.
    """
    c = np.asarray(c, float)
    u = np.asarray(rank["scale"]) * c
    norm = float(np.linalg.norm(u))
    if norm == 0.0:
        return True
    u = u / norm
    return not any(abs(float(u @ v)) > NULL_COMPONENT for v in rank["null_vectors"])


def chi2_p_value(chi2: float, dof: int) -> float:
    """P(X >= chi2) for X ~ chi2(dof): the probability of a misfit at least this large
    if the model were right and the errors the true one-sigma ones (nan if dof <= 0)."""
    if dof <= 0 or not math.isfinite(chi2):
        return math.nan if dof <= 0 else 0.0
    from scipy import stats

    return float(stats.chi2.sf(chi2, dof))


def variance_ratio_p_value(chi2: float, dof: int, scatter_dof: float) -> float:
    """p-value of a fit whose errors are a scatter estimate made independently of the model.

    chi2 is computed with the estimated sigma; under the model, (chi2/dof) is
    the ratio of two independent variance estimates, F-distributed with
    (dof, scatter_dof) degrees of freedom: returns P(F >= chi2/dof) (nan if a
    dof is not positive).
    """
    if dof <= 0 or scatter_dof <= 0:
        return math.nan
    if not math.isfinite(chi2):
        return 0.0
    from scipy import stats

    return float(stats.f.sf(chi2 / dof, dof, scatter_dof))


def nested_p_value(chi2_null: float, dof_null: int, chi2: float, dof: int, *, errors_given: bool) -> float:
    """p-value of "the simpler (null) model explains the data as well as the fitted one".

    The null model is nested in the fitted one with dof_null - dof fewer
    parameters. With given errors, chi2_null - chi2 ~ chi2(dof_null - dof)
    under the null; with estimated errors, the F ratio
    ((chi2_null - chi2)/(dof_null - dof))/(chi2/dof). A large p-value says
    the data show nothing of what the extra parameters describe (nan when
    the model has no extra parameter or no dof).
    """
    k = dof_null - dof
    if k <= 0 or dof <= 0 or not (math.isfinite(chi2_null) and math.isfinite(chi2)):
        return math.nan
    from scipy import stats

    gain = max(chi2_null - chi2, 0.0)
    if errors_given:
        return float(stats.chi2.sf(gain, k))
    if chi2 <= 0:
        return 0.0
    return float(stats.f.sf((gain / k) / (chi2 / dof), k, dof))


class Posterior(NamedTuple):
    """Laplace posterior of a least-squares fit (numpy; see :func:`posterior`).

    Attributes:
      covariance: (p, p) covariance of theta; stderr: (p,) its one-sigma
        errors, inf for a coordinate that is not identified.
      chi2: sum of squared residuals (all rows); chi2_scaled_rows: the share
        of the rows whose errors were rescaled (all rows when none given).
      dof: rows - p; reduced_chi2: chi2/dof (nan if dof <= 0).
      error_scale: factor applied to the rescaled rows' variances (1 when
        the errors were taken as given).
      rank: the dict of :func:`laplace` (eigenvalues, null directions, ...).
    """

    covariance: np.ndarray
    stderr: np.ndarray
    chi2: float
    chi2_scaled_rows: float
    dof: int
    reduced_chi2: float
    error_scale: float
    rank: dict

    @property
    def inflation(self) -> float:
        """sqrt(max(1, chi2/dof)) (1 when dof <= 0): the factor that makes the errors honest
        where the model misses the points by more than their errors."""
        return math.sqrt(max(1.0, self.reduced_chi2)) if self.dof > 0 else 1.0


def posterior(jac, r, names: Sequence[str], *, rescale_rows: int | None = None,
              rcond: float = RCOND) -> Posterior:
    """Laplace posterior at an optimum: cov(theta) = (J^T W J)^+ (:func:`laplace`).

    With ``rescale_rows = m`` the first m rows' errors were estimated (not
    given): their variances are multiplied by (n - p)/chi2_m, chi2_m their
    share of chi2 (the reduced chi2 of the fit, when m = n), so that they
    match the scatter about the fit; the other rows (e.g. a prior's) keep their
    weight. Not applied when n <= p.

    Args:
      jac: (n, p) Jacobian of the weighted residuals; r: (n,) residuals.
      names: the p coordinate names.
      rescale_rows: number of leading rows to rescale, or None.
    Returns:
      Posterior.
    """
    jac, r = np.asarray(jac, float), np.asarray(r, float)
    n, p = jac.shape
    chi2 = float(r @ r)
    m = n if rescale_rows is None else int(rescale_rows)
    chi2_m = float(r[:m] @ r[:m])
    scale = 1.0
    if rescale_rows is not None and n > p:
        scale = (n - p) / max(chi2_m, 1e-300)
    head, tail = jac[:m], jac[m:]
    info = scale * (head.T @ head) + tail.T @ tail
    rank = laplace(info, names, rcond)
    cov = rank["covariance"]
    err = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    for name in rank["unidentified"]:
        err[list(names).index(name)] = math.inf
    dof = n - p
    return Posterior(cov, err, chi2, chi2_m, dof, chi2 / dof if dof > 0 else math.nan, 1.0 / scale, rank)
