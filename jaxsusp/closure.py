"""The viscosity closure of Lobry et al. 2019, section 3.3: differentiable.

Constant-mu simulations give (eqs. 3.1, 3.2, Table 3)

    eta_S(mu, phi) = alpha0(mu) / (1 - phi/phi_m(mu))^2                        (3.1)
    phi_m(mu)  = phi_m_inf + (phi_m0 - phi_m_inf) R(mu; x_p)                   (3.2)
    alpha0(mu) = alpha_inf + (alpha_0 - alpha_inf) R(mu; x_a)
    R(mu; X)   = (exp(-X atan mu) - exp(-pi X/2)) / (1 - exp(-pi X/2)),

R decreasing from R(0) = 1 to R(inf) = 0. With load-dependent friction the
effective friction coefficient is set by the reduced shear stress
eta_S Gamma = Sigma_12/Sigma_c through the reduced load Fn/Lc = eta_S Gamma/1.69
(eqs. 3.4, 3.5), which makes eq. 3.3 self-consistent in eta_S at given reduced
shear rate Gamma = 6 pi eta0 a1^2 gammadot / Lc (eq. 2.12):

    eta_S = alpha0(mu_eff(eta_S Gamma)) / (1 - phi/phi_m(mu_eff(eta_S Gamma)))^2   (3.3)
    mu_eff(eta_S Gamma) = mu(Fn = eta_S Gamma / 1.69, Lc = 1)                      (3.4)

(eq. 3.4 with the Brizmer law 2.11; any :class:`~jaxsusp.friction.FrictionLaw`
may be used). Everything here is a pure jax function: jit, vmap, grad (with
respect to phi, mu, stresses, rates, :class:`ClosureParams` and the law's
params) with finite values and gradients at mu = 0, mu = inf, zero and huge
stress. Concrete bad input raises ValueError at the API edge; traced input is
not checked.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .friction import FrictionLaw, brizmer_law
from .least_squares import Damping, laplace_covariance, levenberg_marquardt

__all__ = [
    "FIT_NAMES",
    "TABLE3",
    "ClosureFit",
    "ClosureParams",
    "alpha0",
    "check_below_jamming",
    "critical_load_from_stress",
    "critical_stress_from_load",
    "fit_closure",
    "inverse_phi_m",
    "mu_eff",
    "phi_m",
    "viscosity",
    "viscosity_vs_rate",
    "viscosity_vs_stress",
]

_HALF_PI = 0.5 * math.pi


@dataclasses.dataclass(frozen=True)
class ClosureParams:
    """Parameters of eqs. 3.1-3.5; every field is pytree data (differentiable).

    Defaults are the paper's Table 3 and the 1.69 of eqs. 3.4/3.5. They are
    Python floats (weakly typed), so they adopt the dtype of the computation.

    Attributes:
      phi_m0: jamming fraction at mu = 0.
      phi_m_inf: jamming fraction as mu -> inf.
      x_p: decay rate X_p of phi_m with atan(mu).
      alpha_0: prefactor alpha0 at mu = 0.
      alpha_inf: alpha0 as mu -> inf.
      x_a: decay rate X_a of alpha0 with atan(mu).
      stress_scale: Fn/Lc = eta_S Gamma / stress_scale (eq. 3.5).
    """

    phi_m0: float = 0.700
    phi_m_inf: float = 0.546
    x_p: float = 2.43
    alpha_0: float = 1.00
    alpha_inf: float = 0.640
    x_a: float = 1.85
    stress_scale: float = 1.69


jax.tree_util.register_dataclass(
    ClosureParams,
    data_fields=[f.name for f in dataclasses.fields(ClosureParams)],
    meta_fields=[],
)

TABLE3 = ClosureParams()
"""Table 3 of the paper (and stress_scale = 1.69)."""

FIT_NAMES = ("phi_m0", "phi_m_inf", "x_p", "alpha_0", "alpha_inf", "x_a")
"""Order of the fitted parameters in :attr:`ClosureFit.covariance`."""


# --------------------------------------------------------------------------- checks
def _concrete(x):
    """``np.asarray(x)`` for concrete values, None for tracers (checks skipped under jit)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _check(name, x, cond, what):
    c = _concrete(x)
    if c is not None and not np.all(cond(c)):
        raise ValueError(f"{name} must be {what}; got {c if c.size <= 8 else 'an array with bad entries'}")


def _check_mu(mu):
    _check("mu", mu, lambda m: m >= 0.0, ">= 0 (inf allowed)")


def _check_phi(phi):
    _check("phi", phi, lambda p: (p >= 0.0) & (p < 1.0), "in [0, 1)")


def _check_params(params):
    if not isinstance(params, ClosureParams):
        raise ValueError(f"params must be a ClosureParams, got {type(params).__name__}")
    for f in dataclasses.fields(ClosureParams):
        _check(f"params.{f.name}", getattr(params, f.name), lambda v: np.isfinite(v) & (v > 0), "finite and > 0")
    for f in ("phi_m0", "phi_m_inf"):
        _check(f"params.{f}", getattr(params, f), lambda v: v < 1.0, "< 1")


def _default_law(law):
    if law is None:
        return brizmer_law()
    if not isinstance(law, FrictionLaw):
        raise ValueError(f"law must be a jaxsusp.friction.FrictionLaw, got {type(law).__name__}")
    return law


# --------------------------------------------------------------------------- eq. 3.2
def _atan_and_arccot(mu):
    """(atan mu, pi/2 - atan mu) for mu in [0, inf], the second exact at mu = inf.

    pi/2 - atan(mu) cancels catastrophically for large mu; above mu = 1 both
    angles are computed from u = 1/mu (u = 0 at mu = inf, where derivatives of
    every order of u(mu) vanish, while those of atan(mu) are inf/inf). Double
    where: 1/mu is only formed where mu > 1, atan(mu) only where mu <= 1.
    """
    big = mu > 1.0
    u = 1.0 / jnp.where(big, mu, 1.0)
    atan_small = jnp.arctan(jnp.where(big, 1.0, mu))
    atan_u = jnp.arctan(u)
    atan = jnp.where(big, _HALF_PI - atan_u, atan_small)
    arccot = jnp.where(big, atan_u, _HALF_PI - atan_small)
    return atan, arccot


def _decay(mu, x):
    """R(mu; X) of eq. 3.2, rewritten without cancellation or overflow:

    R = exp(-X atan mu) (1 - exp(-X arccot mu)) / (1 - exp(-X pi/2)),
    exactly 1 at mu = 0 and exactly 0 at mu = inf, for any X > 0.
    """
    atan, arccot = _atan_and_arccot(mu)
    return jnp.exp(-x * atan) * (-jnp.expm1(-x * arccot)) / (-jnp.expm1(-x * _HALF_PI))


def _phi_m(mu, p):
    return p.phi_m_inf + (p.phi_m0 - p.phi_m_inf) * _decay(mu, p.x_p)


def _alpha0(mu, p):
    return p.alpha_inf + (p.alpha_0 - p.alpha_inf) * _decay(mu, p.x_a)


def phi_m(mu, params: ClosureParams = TABLE3):
    """Jamming volume fraction phi_m(mu), eq. 3.2 (Table 3 by default).

    mu: friction coefficient, any shape, >= 0, may be inf. phi_m(0) = phi_m0,
    phi_m(inf) = phi_m_inf exactly, phi_m(0.27) = 0.625 with Table 3.
    Finite gradients everywhere, including mu = 0 and mu = inf.
    """
    _check_mu(mu)
    _check_params(params)
    return _phi_m(jnp.asarray(mu, _float(mu)), params)


def alpha0(mu, params: ClosureParams = TABLE3):
    """Prefactor alpha0(mu) of eq. 3.1, eq. 3.2: alpha_0 at mu = 0, alpha_inf at mu = inf."""
    _check_mu(mu)
    _check_params(params)
    return _alpha0(jnp.asarray(mu, _float(mu)), params)


def _float(*xs):
    dtype = jnp.result_type(*xs)
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)


def inverse_phi_m(phi_m_value, params: ClosureParams = TABLE3):
    """Friction coefficient mu with phi_m(mu) = phi_m_value: eq. 3.2 inverted (figure 17).

    Defined for phi_m_inf < phi_m_value < phi_m0 (with phi_m0 > phi_m_inf). At
    and beyond the ends it returns the limits of eq. 3.2: mu = 0 for
    phi_m_value >= phi_m0 and mu = inf for phi_m_value <= phi_m_inf, with zero
    gradient there (mask with ``(phi_m_inf < v) & (v < phi_m0)`` where the
    inversion is meaningless, e.g. experimental phi_m below phi_m_inf).

    With r = (phi_m - phi_m_inf)/(phi_m0 - phi_m_inf) in (0, 1) and E = exp(-X pi/2):
    atan mu = -log1p((r - 1)(1 - E))/X, arccot mu = log1p(r expm1(X pi/2))/X;
    mu = tan(atan mu) below mu = 1 and 1/tan(arccot mu) above (no cancellation).
    """
    _check_params(params)
    p = params
    v = jnp.asarray(phi_m_value, _float(phi_m_value))
    r = (v - p.phi_m_inf) / (p.phi_m0 - p.phi_m_inf)
    inside = (r > 0.0) & (r < 1.0)
    r_safe = jnp.where(inside, r, 0.5)
    x = p.x_p
    a = -jnp.log1p((r_safe - 1.0) * (-jnp.expm1(-x * _HALF_PI))) / x  # atan(mu) in (0, pi/2)
    c = jnp.log1p(r_safe * jnp.expm1(x * _HALF_PI)) / x  # arccot(mu)
    small = a <= 0.25 * math.pi
    mu_small = jnp.tan(jnp.where(small, a, 0.25 * math.pi))
    mu_big = 1.0 / jnp.tan(jnp.where(small, 0.25 * math.pi, c))
    mu = jnp.where(small, mu_small, mu_big)
    return jnp.where(inside, mu, jnp.where(r >= 1.0, 0.0, jnp.inf))


# --------------------------------------------------------------------------- eq. 3.1
def _log_viscosity(phi, mu, p):
    """log eta_S of eq. 3.1; +inf at and above jamming, with zero gradient there."""
    x = 1.0 - phi / _phi_m(mu, p)
    flowing = x > 0.0
    x_safe = jnp.where(flowing, x, 1.0)
    return jnp.where(flowing, jnp.log(_alpha0(mu, p)) - 2.0 * jnp.log(x_safe), jnp.inf)


def viscosity(phi, mu, params: ClosureParams = TABLE3):
    """Relative viscosity eta_S(mu, phi) at constant friction, eq. 3.1.

    phi: volume fraction in [0, 1); mu >= 0 (inf allowed); broadcastable.
    Returns eta_S = alpha0(mu) / (1 - phi/phi_m(mu))^2 for phi < phi_m(mu) and
    +inf at and above jamming (phi >= phi_m(mu)), with zero gradient there:
    never nan. Use :func:`check_below_jamming` to reject jammed input.
    """
    _check_phi(phi)
    _check_mu(mu)
    _check_params(params)
    dtype = _float(phi, mu)
    x = 1.0 - jnp.asarray(phi, dtype) / _phi_m(jnp.asarray(mu, dtype), params)
    flowing = x > 0.0
    x_safe = jnp.where(flowing, x, 1.0)
    return jnp.where(flowing, _alpha0(jnp.asarray(mu, dtype), params) / x_safe**2, jnp.inf)


def check_below_jamming(phi, mu, params: ClosureParams = TABLE3):
    """Raise ValueError unless 0 <= phi < phi_m(mu) everywhere (concrete input only).

    Returns phi_m(mu) (broadcast with phi) for convenience.
    """
    pm = np.broadcast_to(np.asarray(phi_m(mu, params)), np.broadcast_shapes(np.shape(phi), np.shape(mu)))
    phi_b = np.broadcast_to(np.asarray(phi, float), pm.shape)
    bad = ~((phi_b >= 0.0) & (phi_b < pm))
    if np.any(bad):
        i = np.flatnonzero(bad.ravel())[0]
        raise ValueError(
            f"phi = {phi_b.ravel()[i]} is at or above the jamming fraction phi_m = {pm.ravel()[i]} "
            f"({int(bad.sum())} of {bad.size} points): eq. 3.1 has no finite viscosity there"
        )
    return pm


# --------------------------------------------------------------------------- eqs. 3.3-3.5
def _mu_eff(reduced_stress, law, p):
    return law.mu(reduced_stress / p.stress_scale, 1.0)


def mu_eff(reduced_stress, law: FrictionLaw | None = None, params: ClosureParams = TABLE3):
    """Effective friction coefficient, eq. 3.4: law.mu(eta_S Gamma / stress_scale, Lc = 1).

    reduced_stress: eta_S Gamma = Sigma_12/Sigma_c >= 0, any shape (0 and inf
    allowed). law: default the Brizmer law (eq. 2.11), so mu_eff -> 0.27 at high
    stress and ~ (eta_S Gamma/1.69)^-0.35 at low stress (capped at the
    friction module's load floor, finite with zero gradient at 0).
    """
    _check("reduced_stress", reduced_stress, lambda s: s >= 0.0, ">= 0")
    _check_params(params)
    law = _default_law(law)
    return _mu_eff(jnp.asarray(reduced_stress, _float(reduced_stress)), law, params)


def viscosity_vs_stress(phi, reduced_stress, law: FrictionLaw | None = None, params: ClosureParams = TABLE3):
    """eta_S at given reduced shear stress eta_S Gamma = Sigma_12/Sigma_c: eq. 3.3 made explicit.

    phi in [0, 1), reduced_stress >= 0, broadcastable. +inf where
    phi >= phi_m(mu_eff) (jammed at that stress).
    """
    _check_phi(phi)
    _check("reduced_stress", reduced_stress, lambda s: s >= 0.0, ">= 0")
    _check_params(params)
    law = _default_law(law)
    dtype = _float(phi, reduced_stress)
    mu = _mu_eff(jnp.asarray(reduced_stress, dtype), law, params)
    return jnp.exp(_log_viscosity(jnp.asarray(phi, dtype), mu, params))


def _residual(s, phi, log_gamma, law, p):
    """R(s) = log Gamma(s) - log Gamma_target with s = log(eta_S Gamma) (eq. 3.3).

    Gamma(s) = e^s / eta(e^s). R = -inf where e^s jams the suspension (stress
    too low to flow), so R < 0 below the solution and R > 0 above it.
    """
    return s - _log_viscosity(phi, _mu_eff(jnp.exp(s), law, p), p) - log_gamma


def _brackets(phi, log_gamma, p, dtype):
    """Rigorous bracket [s_lo, s_hi] of s = log(eta_S Gamma) from the range of eq. 3.2.

    For any mu in [0, inf]: alpha0 in [min, max](alpha_0, alpha_inf) and phi_m in
    [min, max](phi_m0, phi_m_inf), so eta_S >= eta_lo and (if phi < min phi_m)
    eta_S <= eta_hi. Above min phi_m the upper end is the largest stress
    considered, e^(s_cap). ``possible`` is False where phi >= max phi_m: no
    friction coefficient lets the suspension flow; ``bounded`` is True where
    s_hi is the rigorous upper bound (R(s_hi) >= 0 holds by construction).
    """
    a_lo, a_hi = jnp.minimum(p.alpha_0, p.alpha_inf), jnp.maximum(p.alpha_0, p.alpha_inf)
    pm_lo, pm_hi = jnp.minimum(p.phi_m0, p.phi_m_inf), jnp.maximum(p.phi_m0, p.phi_m_inf)
    possible = phi < pm_hi
    x_lo = jnp.where(possible, 1.0 - phi / pm_hi, 1.0)
    s_lo = log_gamma + jnp.log(a_lo) - 2.0 * jnp.log(x_lo)
    bounded = phi < pm_lo
    x_hi = jnp.where(bounded, 1.0 - phi / pm_lo, 1.0)
    s_cap = 0.45 * math.log(float(jnp.finfo(dtype).max))
    s_hi = jnp.where(bounded, log_gamma + jnp.log(a_hi) - 2.0 * jnp.log(x_hi), jnp.maximum(s_cap, s_lo + 1.0))
    s_lo = jnp.where(possible, s_lo, 0.0)
    s_hi = jnp.where(possible, jnp.maximum(s_hi, s_lo), 1.0)
    return s_lo, s_hi, possible, bounded


@functools.partial(jax.custom_jvp, nondiff_argnums=(4,))
def _solve_log_stress(phi, log_gamma, law, p, n_iter):
    """s = log(eta_S Gamma) solving eq. 3.3; +inf where no flowing state exists.

    Safeguarded Newton (rtsafe): Newton steps on R(s) while they stay inside the
    current sign bracket, bisection otherwise; n_iter fixed iterations (static)
    so the solve is a plain fori_loop under jit/vmap.
    """
    dtype = phi.dtype
    lo, hi, possible, bounded = _brackets(phi, log_gamma, p, dtype)
    residual = lambda s: _residual(s, phi, log_gamma, law, p)  # noqa: E731
    # unbounded case: a flowing state exists iff the stress cap e^hi unjams the suspension
    flows = possible & (bounded | (residual(hi) >= 0.0))

    def body(_, carry):
        s, lo, hi = carry
        r, dr = jax.jvp(residual, (s,), (jnp.ones_like(s),))
        lo = jnp.where(r < 0.0, s, lo)
        hi = jnp.where(r > 0.0, s, hi)
        newton = s - r / dr
        inside = jnp.isfinite(newton) & (newton > lo) & (newton < hi)
        s = jnp.where(r == 0.0, s, jnp.where(inside, newton, 0.5 * (lo + hi)))
        return s, lo, hi

    s, _, _ = jax.lax.fori_loop(0, n_iter, body, (lo, lo, hi))
    return jnp.where(flows, s, jnp.inf)


@_solve_log_stress.defjvp
def _solve_log_stress_jvp(n_iter, primals, tangents):
    """Implicit function theorem: ds = -(dR/dtheta . dtheta) / (dR/ds) at R(s*) = 0.

    Points with no flowing state (s* = inf) get a zero tangent; they are
    evaluated at a safe primal (phi = 0, s = 0) so that neither the forward nor
    the transposed (reverse-mode) linear map meets inf or nan.
    """
    phi, log_gamma, law, p = primals
    s = _solve_log_stress(phi, log_gamma, law, p, n_iter)
    flows = jnp.isfinite(s)
    s_safe = jnp.where(flows, s, 0.0)

    def residual(phi_, log_gamma_, law_, p_):
        return _residual(s_safe, jnp.where(flows, phi_, 0.0), log_gamma_, law_, p_)

    _, dr_theta = jax.jvp(residual, primals, tangents)
    _, dr_ds = jax.jvp(
        lambda s_: _residual(s_, jnp.where(flows, phi, 0.0), log_gamma, law, p), (s_safe,), (jnp.ones_like(s),)
    )
    dr_ds = jnp.where(flows, dr_ds, 1.0)
    return s, jnp.where(flows, -dr_theta / dr_ds, 0.0)


@functools.partial(jax.jit, static_argnums=(4,))
def _viscosity_vs_rate(phi, gamma, law, p, n_iter):
    dtype = _float(phi, gamma)
    phi, gamma = jnp.broadcast_arrays(jnp.asarray(phi, dtype), jnp.asarray(gamma, dtype))
    log_gamma = jnp.log(gamma)
    s = _solve_log_stress(phi, log_gamma, law, p, n_iter)
    return jnp.exp(s - log_gamma)


def viscosity_vs_rate(
    phi, gamma, law: FrictionLaw | None = None, params: ClosureParams = TABLE3, *, n_iter: int = 64
):
    """eta_S at given reduced shear rate Gamma, eq. 3.3 solved self-consistently.

    Args:
      phi: volume fraction in [0, 1), broadcastable with gamma.
      gamma: reduced shear rate Gamma = 6 pi eta0 a1^2 gammadot / Lc > 0 (eq. 2.12).
      law: friction law of eq. 3.4 (default Brizmer, eq. 2.11).
      params: closure parameters (default Table 3).
      n_iter: fixed number of safeguarded Newton iterations (static).

    Returns:
      eta_S, shape broadcast(phi, gamma); +inf where no flowing state exists
      (phi >= phi_m at every stress up to ~e^(0.45 log(float max)), e.g.
      phi >= 0.625 with Table 3 and Brizmer's mu >= 0.27).

    The unknown is s = log(eta_S Gamma); R(s) = s - log eta_S(e^s) - log Gamma
    (eq. 3.3) is bracketed from the range of eq. 3.2 and solved by Newton in s
    (= Newton in log eta_S) with bisection fallback. Uniqueness: the solution is
    unique where Gamma(sigma) = sigma/eta_S(sigma) increases with sigma, i.e.
    d log eta_S / d log sigma < 1 (shear thinning, or weak thickening). For
    Table 3 with the Brizmer law d log Gamma/d log sigma >= 0.95 over
    phi in [0, 0.62] (tests/test_closure.py checks it on a grid), so the flow
    curve is single-valued. Derivatives with respect to phi, gamma, law.params
    and params are exact, by implicit differentiation of R(s*) = 0
    (jax.custom_jvp; forward and reverse mode, any order).
    """
    _check_phi(phi)
    _check("gamma", gamma, lambda g: (g > 0.0) & np.isfinite(g), "finite and > 0")
    _check_params(params)
    law = _default_law(law)
    if not (isinstance(n_iter, int) and n_iter > 0):
        raise ValueError(f"n_iter must be a positive int, got {n_iter!r}")
    return _viscosity_vs_rate(phi, gamma, law, params, n_iter)


# --------------------------------------------------------------------------- section 5
def critical_load_from_stress(sigma_c, a1):
    """Critical load Lc = 6 pi a1^2 Sigma_c (eq. 3.5 with eta_S Gamma = Sigma_12/Sigma_c).

    SI: sigma_c in Pa, a1 in m -> Lc in N. Paper section 5: Sigma_c = 9.53 Pa,
    a1 = 16 um -> Lc = 46 nN.
    """
    _check("sigma_c", sigma_c, lambda s: s > 0, "> 0")
    _check("a1", a1, lambda a: a > 0, "> 0")
    return 6.0 * math.pi * jnp.asarray(a1) ** 2 * jnp.asarray(sigma_c)


def critical_stress_from_load(lc, a1):
    """Inverse of :func:`critical_load_from_stress`: Sigma_c = Lc / (6 pi a1^2)."""
    _check("lc", lc, lambda s: s > 0, "> 0")
    _check("a1", a1, lambda a: a > 0, "> 0")
    return jnp.asarray(lc) / (6.0 * math.pi * jnp.asarray(a1) ** 2)


# --------------------------------------------------------------------------- fit of 3.1/3.2
@dataclasses.dataclass(frozen=True)
class ClosureFit:
    """Result of :func:`fit_closure` (a pytree).

    Attributes:
      params: fitted ClosureParams (stress_scale copied from ``init``).
      stderr: standard errors as a ClosureParams (stress_scale error 0).
      covariance: (6, 6) covariance of the fitted parameters, order FIT_NAMES.
      chi2: sum of squared weighted residuals in log eta at the optimum.
      dof: number of data points minus 6.
      n_iter: Levenberg-Marquardt iterations used.
      grad_norm: final gradient norm of chi2/2 in the unconstrained coordinates.
      converged: grad_norm below tolerance, and every data point below jamming.
    """

    params: ClosureParams
    stderr: ClosureParams
    covariance: jax.Array
    chi2: jax.Array
    dof: int
    n_iter: jax.Array
    grad_norm: jax.Array
    converged: jax.Array


jax.tree_util.register_dataclass(
    ClosureFit,
    data_fields=["params", "stderr", "covariance", "chi2", "n_iter", "grad_norm", "converged"],
    meta_fields=["dof"],
)

# Below x = 1 - phi/phi_m = _X_MIN the fitted log viscosity -2 log x is continued
# by its tangent line (still increasing as phi/phi_m grows). An iterate that
# jams a data point then has a finite, smooth, growing misfit instead of inf
# with a zero gradient; at the optimum all data lie far from it.
_X_MIN = 1e-3


def _vector(p):
    return jnp.stack([jnp.asarray(getattr(p, n), float) for n in FIT_NAMES])


def _params_from_vector(v, stress_scale):
    return ClosureParams(**dict(zip(FIT_NAMES, v)), stress_scale=stress_scale)


def _constrain(z, stress_scale):
    """Unconstrained z (6,) -> ClosureParams with 0 < phi_m_inf < phi_m0 < 1 and x_p, x_a, alphas > 0."""
    phi_m_inf = jax.nn.sigmoid(z[0])
    phi_m0 = phi_m_inf + (1.0 - phi_m_inf) * jax.nn.sigmoid(z[1])
    return ClosureParams(
        phi_m0=phi_m0, phi_m_inf=phi_m_inf, x_p=jnp.exp(z[2]),
        alpha_0=jnp.exp(z[3]), alpha_inf=jnp.exp(z[4]), x_a=jnp.exp(z[5]),
        stress_scale=stress_scale,
    )


def _unconstrain(p):
    logit = lambda q: math.log(q / (1.0 - q))  # noqa: E731
    return jnp.array([
        logit(p.phi_m_inf), logit((p.phi_m0 - p.phi_m_inf) / (1.0 - p.phi_m_inf)),
        math.log(p.x_p), math.log(p.alpha_0), math.log(p.alpha_inf), math.log(p.x_a),
    ])


def _fit_residuals(p, mu, phi, log_eta, sigma_log):
    x = 1.0 - phi / _phi_m(mu, p)
    far = x > _X_MIN
    x_safe = jnp.where(far, x, _X_MIN)
    minus_2_log_x = jnp.where(far, -2.0 * jnp.log(x_safe), -2.0 * math.log(_X_MIN) - 2.0 * (x - _X_MIN) / _X_MIN)
    return (jnp.log(_alpha0(mu, p)) + minus_2_log_x - log_eta) / sigma_log


@jax.jit
def _fit_core(z0, stress_scale, mu, phi, log_eta, sigma_log, scale_by_chi2, max_iter, tol):
    def residuals(z):
        return _fit_residuals(_constrain(z, stress_scale), mu, phi, log_eta, sigma_log)

    # Shared Levenberg-Marquardt in z: stops when |J^T r| = |grad chi2/2| < tol, or
    # stalls (lambda above its maximum), or after max_iter steps. chi2 growth at its
    # round-off (1e-13) is accepted, so that the last Gauss-Newton steps still count.
    fit = levenberg_marquardt(lambda z: (residuals(z), jax.jacfwd(residuals)(z)), z0,
                              max_iter=max_iter, rtol=None, gtol=tol, damping=Damping(clip=False),
                              chi2_slack=1e-13)
    z = fit.theta
    grad_norm = jnp.sqrt(jnp.sum((fit.jacobian.T @ fit.residuals) ** 2))

    p = _constrain(z, stress_scale)
    v = _vector(p)
    def natural_residuals(w):
        return _fit_residuals(_params_from_vector(w, stress_scale), mu, phi, log_eta, sigma_log)

    r = natural_residuals(v)
    jac = jax.jacfwd(natural_residuals)(v)  # (n, 6), natural coordinates
    chi2 = jnp.sum(r**2)
    dof = r.shape[0] - v.shape[0]
    cov = laplace_covariance(jac.T @ jac)[0]
    cov = jnp.where(scale_by_chi2, cov * chi2 / dof, cov)
    jammed = jnp.any(phi >= _phi_m(mu, p))
    converged = (grad_norm < tol) & ~jammed
    return p, cov, chi2, fit.n_iter, grad_norm, converged


def fit_closure(mu, phi, eta, eta_err=None, init: ClosureParams = TABLE3, *, max_iter=500, tol=1e-9) -> ClosureFit:
    """Fit eqs. 3.1/3.2 (six parameters) to constant-mu viscosities eta(mu, phi).

    Least squares in log eta: chi2 = sum ((log eta_model - log eta) / s)^2 with
    s = eta_err/eta (relative error = error of log eta), or s = 1 if eta_err is
    None. Minimised by Levenberg-Marquardt (:mod:`jaxsusp.least_squares`) in unconstrained
    coordinates, phi_m_inf = sigmoid(z0), phi_m0 = phi_m_inf + (1 - phi_m_inf)
    sigmoid(z1), x_p, alpha_0, alpha_inf, x_a = exp(z2..z5), so that
    0 < phi_m_inf < phi_m0 < 1 and x_p, x_a, alpha_0, alpha_inf > 0 hold at
    every iterate. stress_scale is not fitted (copied from init).

    Errors: Gauss-Newton (Laplace) covariance (J^T J)^-1 of the weighted
    residuals' Jacobian J with respect to the six natural parameters, times
    chi2/dof when eta_err is None (errors then estimated from the scatter).

    Args:
      mu, phi, eta: data, 1-d arrays of equal length n > 6 (mu >= 0 may be inf,
        0 <= phi < 1, eta > 0 finite); e.g. the paper's mu in
        {0, 0.27, 0.5, 1, 2, 5, 10} x phi in {0.3, 0.4, 0.45, 0.47, 0.5}.
      eta_err: absolute standard errors of eta (scalar or (n,)), or None.
      init: starting point (valid: phi_m_inf < phi_m0 < 1, all positive).
      max_iter, tol: Levenberg-Marquardt iteration cap and tolerance on the
        gradient norm |J^T r| of chi2/2 in the unconstrained coordinates.
    """
    mu, phi, eta = (np.asarray(a, float) for a in (mu, phi, eta))
    if not (mu.ndim == phi.ndim == eta.ndim == 1 and mu.shape == phi.shape == eta.shape):
        raise ValueError(
            f"fit_closure: mu, phi, eta must be 1-d of equal length, got {mu.shape}, {phi.shape}, {eta.shape}"
        )
    n = mu.shape[0]
    if n <= len(FIT_NAMES):
        raise ValueError(f"fit_closure: need more than {len(FIT_NAMES)} data points, got {n}")
    if not (np.all(mu >= 0) and np.all((phi >= 0) & (phi < 1)) and np.all((eta > 0) & np.isfinite(eta))):
        raise ValueError("fit_closure: need mu >= 0, 0 <= phi < 1 and finite eta > 0")
    if eta_err is None:
        sigma_log, scale = np.ones(n), True
    else:
        err = np.broadcast_to(np.asarray(eta_err, float), (n,))
        if not np.all((err > 0) & np.isfinite(err)):
            raise ValueError("fit_closure: eta_err must be finite and > 0")
        sigma_log, scale = err / eta, False
    _check_params(init)
    vals = {f: float(getattr(init, f)) for f in FIT_NAMES}
    if not vals["phi_m_inf"] < vals["phi_m0"]:
        raise ValueError(f"fit_closure: init needs phi_m_inf < phi_m0, got {vals['phi_m_inf']} >= {vals['phi_m0']}")
    p, cov, chi2, n_iter, grad_norm, converged = _fit_core(
        _unconstrain(ClosureParams(**vals)), jnp.asarray(init.stress_scale, float),
        jnp.asarray(mu), jnp.asarray(phi), jnp.asarray(np.log(eta)), jnp.asarray(sigma_log),
        scale, max_iter, tol,
    )
    se = jnp.sqrt(jnp.diag(cov))
    stderr = ClosureParams(**dict(zip(FIT_NAMES, se)), stress_scale=jnp.zeros(()))
    return ClosureFit(p, stderr, cov, chi2, n - len(FIT_NAMES), n_iter, grad_norm, converged)
