"""The closure model of a flow-curve fit as a least-squares problem (section 5).

Model (eqs. 3.1-3.5, :mod:`jaxsusp.closure`): at volume fraction phi and shear
stress Sigma_12,

  eta_S = eta/eta0 = viscosity_vs_stress(phi, Sigma_12/Sigma_c, law, closure),
  mu_eff = law.mu(Fn/Lc = Sigma_12/(Sigma_c stress_scale), 1),        (3.4, 3.5)

with weighted residuals in ln eta_S over all volume fractions jointly. The
coordinates theta are unbounded transforms, so that every iterate is
physical: ln Sigma_c, ln mu_inf, logit(exponent) (the Brizmer law needs
0 < exponent < 1), the monotone law's own unconstrained theta, and ln of every
freed closure constant; a closure prior adds whitened rows.

Identifiability: eq. 3.4 depends on Sigma_12 only through
Sigma_12/(Sigma_c stress_scale), so flow curves identify the product
Sigma_c x stress_scale; Sigma_c alone follows only with stress_scale = 1.69
taken from the simulations (:data:`IDENTIFIABILITY_NOTE`).
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.closure import TABLE3, ClosureParams, viscosity_vs_stress
from jaxsusp.friction import FrictionLaw

from .errors import log_errors
from .flowcurve import FlowCurves
from .prior import CLOSURE_FIELDS, ClosurePrior

__all__ = ["IDENTIFIABILITY_NOTE", "JAMMED_LOG_MISFIT", "LAWS", "FlowCurveProblem", "build_problem"]

#: Friction laws the closure fit knows.
LAWS = ("brizmer", "monotone")

IDENTIFIABILITY_NOTE = (
    "From rheometry alone only the product Sigma_c x stress_scale is identified: eq. 3.4 "
    "depends on the stress only through Sigma_12/(Sigma_c stress_scale), so Sigma_c and "
    "stress_scale are exactly degenerate (J^T W J is singular when both are free)."
)

#: Misfit in ln eta of a data point at which the trial closure jams (eta = inf):
#: finite and without gradient, so Levenberg-Marquardt just rejects the step.
JAMMED_LOG_MISFIT = 50.0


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
        log_model = jnp.where(flowing, jnp.log(jnp.where(flowing, eta, 1.0)), d.log_eta + JAMMED_LOG_MISFIT)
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

    sigma_log, _, _ = log_errors(curves)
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

