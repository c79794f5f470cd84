"""Friction laws mu(Fn): pure, differentiable, jit/vmap friendly.

A friction law is a :class:`FrictionLaw` pytree: a static ``kind`` string that
selects the formula and a tuple ``params`` of arrays (pytree data, so
``jax.grad`` with respect to a law returns a law of gradients). The simulator
evaluates ``law.mu(fn, lc)`` and ``law.threshold(fn, lc)`` on arrays of normal
load magnitudes, shape (P,), under jit; the inverse package differentiates with
respect to ``law.params``.

Laws (Lobry et al. 2019, section 2.2):

* ``constant(mu)``: the constant-mu runs of section 3.1 (mu may be 0 or inf).
* ``brizmer_law()``: eq. 2.11, mu = mu_inf coth(mu_inf (|Fn|/Lc)^p), with
  mu_inf = 0.27, p = 0.35 (Brizmer et al. 2007). It diverges as Fn -> 0 like
  (Lc/Fn)^p while the Coulomb limit mu |Fn| -> 0.
* ``monotone_law(theta, log_load_knots)``: a general non-increasing law for the
  inverse problem; every real ``theta`` gives a valid law with mu >= mu_min > 0.

Loads and Lc share one unit (any); mu is dimensionless.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "FrictionLaw",
    "brizmer",
    "brizmer_law",
    "constant",
    "load_ceiling",
    "load_floor",
    "monotone_law",
    "monotone_law_from_points",
]

# Smallest reduced load |Fn|/Lc at which eq. 2.11 is evaluated: below it mu is
# held at its value at the floor (its gradient with respect to the load is 0).
# float64: 1e-12 -> cap mu ~ (1e-12)^-0.35 = 1.58e4 for the Brizmer law.
# float32: 1e-9 -> cap ~ 1.41e3; it keeps mu and its first three load
# derivatives (~ r^-(p+3)) inside the float32 range.
_LOAD_FLOOR = {8: 1e-12, 4: 1e-9, 2: 1e-4}

_KINDS = ("constant", "brizmer", "monotone")


def load_floor(dtype) -> float:
    """Reduced-load floor |Fn|/Lc used by :func:`brizmer` for a float dtype."""
    return _LOAD_FLOOR[jnp.dtype(dtype).itemsize]


def load_ceiling(dtype) -> float:
    """Reduced-load ceiling sqrt(float max) of :func:`brizmer` (1.3e154 in float64,
    1.8e19 in float32): larger loads, inf included, are evaluated there, where
    coth = 1 to machine precision, so that r^p log r (the exponent gradient)
    never meets inf."""
    return float(np.sqrt(jnp.finfo(dtype).max))


def _concrete(x):
    """``np.asarray(x)`` for concrete values, None for tracers (checks skipped under jit)."""
    try:
        return np.asarray(x)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None


def _float_dtype(*xs):
    dtype = jnp.result_type(*xs)
    return dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.result_type(float)


def _as_float(x):
    """x as a float array; Python scalars stay weakly typed (they adopt the dtype
    of the loads they meet, float32 or float64)."""
    a = jnp.asarray(x)
    if jnp.issubdtype(a.dtype, jnp.floating):
        return a
    return jnp.asarray(float(x)) if a.ndim == 0 else a.astype(jnp.result_type(float))


def _coth_positive(z):
    """coth(z) for z > 0 (z may be +inf) without overflow.

    coth z = 1 + 2 e^{-2z} / (1 - e^{-2z}); with expm1 this is accurate both for
    z -> 0 (coth ~ 1/z) and for large z (-> 1, gradient -> 0, no inf/inf).
    """
    e = jnp.exp(-2.0 * z)
    return 1.0 + 2.0 * e / (-jnp.expm1(-2.0 * z))


def brizmer(fn, lc, mu_inf=0.27, exponent=0.35):
    """Brizmer friction coefficient, eq. 2.11: mu = mu_inf coth(mu_inf (|fn|/lc)^exponent).

    Args:
      fn: normal load magnitude, any shape (only |fn| is used), same unit as lc.
      lc: critical load Lc > 0 (eq. 2.4), broadcastable with fn.
      mu_inf: high-load (fully plastic) plateau, 0.27 in the paper.
      exponent: elastic-regime exponent p, mu ~ (Lc/Fn)^p for Fn << Lc; 0.35.

    Returns:
      mu, shape broadcast(fn, lc). Reference points (eq. 2.11 evaluated; docs/physics.md,
      "Friction laws"): fn/lc = 1 -> 1.024, fn/lc = 1000 -> 0.2713.

    The law diverges as fn -> 0. It is evaluated at max(|fn|/lc, floor) with the
    floor of :func:`load_floor` (1e-12 in float64, so mu <= ~1.58e4; 1e-9 in
    float32, mu <= ~1.41e3). The floor is applied with a where on the input, so
    mu and all its derivatives stay finite at fn = 0 (d mu/d fn = 0 there).
    Loads above :func:`load_ceiling` (inf included) are evaluated at the ceiling
    (mu = mu_inf there to machine precision), which keeps the gradients with
    respect to mu_inf and exponent finite at fn = inf.
    """
    dtype = _float_dtype(fn, lc, mu_inf, exponent)
    r = jnp.abs(jnp.asarray(fn, dtype)) / jnp.asarray(lc, dtype)
    floor, ceiling = load_floor(dtype), load_ceiling(dtype)
    r_safe = jnp.where(r < floor, floor, jnp.where(r > ceiling, ceiling, r))
    return mu_inf * _coth_positive(mu_inf * r_safe**exponent)


def _softplus(x):
    return jnp.logaddexp(x, 0.0)


def _inverse_softplus(y):
    """x with softplus(x) = y > 0, stable for small and large y."""
    return y + np.log(-np.expm1(-y))


def _monotone_knot_values(theta, mu_min):
    """mu at the knots: mu_k = mu_min + sum_{j >= k} softplus(theta_j).

    theta_{K-1} sets the high-load plateau above mu_min; theta_k (k < K-1) the
    (non-negative) rise from knot k+1 to knot k toward low load.
    """
    increments = _softplus(theta)
    return mu_min + jnp.cumsum(increments[::-1])[::-1]


def _pchip_slopes(x, y):
    """Monotone (Fritsch-Carlson / Brodlie) knot slopes, zero at both ends.

    Interior slopes are the weighted harmonic mean of the adjacent secants
    (scipy's PchipInterpolator), written as a product over a sum so that a zero
    secant gives a zero slope; 0/0 (both secants zero) is guarded by a
    double where. Zero end slopes make the constant extrapolation C1.
    """
    h = jnp.diff(x)
    delta = jnp.diff(y) / h
    w1 = 2.0 * h[1:] + h[:-1]
    w2 = h[1:] + 2.0 * h[:-1]
    num = (w1 + w2) * delta[:-1] * delta[1:]
    den = w1 * delta[1:] + w2 * delta[:-1]
    same_sign = delta[:-1] * delta[1:] > 0.0
    den_safe = jnp.where(same_sign, den, 1.0)
    interior = jnp.where(same_sign, num / den_safe, 0.0)
    zero = jnp.zeros((1,), interior.dtype)
    return jnp.concatenate([zero, interior, zero])


def _monotone_mu(fn, lc, theta, log_load_knots, mu_min):
    dtype = _float_dtype(fn, lc, theta, log_load_knots, mu_min)
    knots = jnp.asarray(log_load_knots, dtype)
    y = _monotone_knot_values(jnp.asarray(theta, dtype), jnp.asarray(mu_min, dtype))
    m = _pchip_slopes(knots, y)
    r = jnp.abs(jnp.asarray(fn, dtype)) / jnp.asarray(lc, dtype)
    positive = r > 0.0
    log_r = jnp.where(positive, jnp.log(jnp.where(positive, r, 1.0)), knots[0])
    xq = jnp.clip(log_r, knots[0], knots[-1])  # constant extrapolation
    i = jnp.clip(jnp.searchsorted(knots, xq, side="right") - 1, 0, knots.shape[0] - 2)
    h = knots[i + 1] - knots[i]
    t = (xq - knots[i]) / h
    t2, t3 = t * t, t * t * t
    h00 = 2.0 * t3 - 3.0 * t2 + 1.0
    h10 = t3 - 2.0 * t2 + t
    h01 = -2.0 * t3 + 3.0 * t2
    h11 = t3 - t2
    return h00 * y[i] + h10 * h * m[i] + h01 * y[i + 1] + h11 * h * m[i + 1]


@dataclasses.dataclass(frozen=True)
class FrictionLaw:
    """A friction law mu(Fn) as a pytree.

    Attributes:
      kind: static; one of "constant", "brizmer", "monotone".
      params: tuple of arrays (pytree data, differentiable):
        constant: (mu,), mu >= 0, may be inf;
        brizmer: (mu_inf, exponent), eq. 2.11;
        monotone: (theta (K,), log_load_knots (K,), mu_min ()), see
          :func:`monotone_law`; only theta is meant to be optimised.
    Build laws with :func:`constant`, :func:`brizmer_law`, :func:`monotone_law`.
    """

    kind: str = dataclasses.field(metadata=dict(static=True))
    params: tuple = ()

    def mu(self, fn, lc):
        """Friction coefficient at normal load magnitude fn >= 0 (same unit as lc > 0).

        fn: any shape (the simulator passes (P,)); returns mu of shape
        broadcast(fn, lc). Always finite except for ``constant(inf)``.
        """
        if self.kind == "constant":
            (mu,) = self.params
            dtype = _float_dtype(fn, lc, mu)
            shape = jnp.broadcast_shapes(jnp.shape(fn), jnp.shape(lc))
            return jnp.broadcast_to(jnp.asarray(mu, dtype), shape)
        if self.kind == "brizmer":
            mu_inf, exponent = self.params
            return brizmer(fn, lc, mu_inf, exponent)
        if self.kind == "monotone":
            theta, knots, mu_min = self.params
            return _monotone_mu(fn, lc, theta, knots, mu_min)
        raise ValueError(f"unknown friction law kind {self.kind!r}; expected one of {_KINDS}")

    def threshold(self, fn, lc):
        """Coulomb limit mu(fn) |fn| of the tangential force (eq. 2.9).

        Exactly 0 at fn = 0 with a finite (zero) gradient there, also for laws
        whose mu diverges (Brizmer) or is infinite (``constant(inf)``: no
        inf * 0 = nan; the limit is inf for fn > 0). Double where: mu is
        evaluated at a safe positive load where fn = 0.
        """
        dtype = _float_dtype(fn, lc, *self.params)
        fn_abs = jnp.abs(jnp.asarray(fn, dtype))
        lc = jnp.asarray(lc, dtype)
        loaded = fn_abs > 0.0
        fn_safe = jnp.where(loaded, fn_abs, lc)
        return jnp.where(loaded, self.mu(fn_safe, lc) * fn_safe, 0.0)


jax.tree_util.register_dataclass(FrictionLaw, data_fields=["params"], meta_fields=["kind"])


def constant(mu) -> FrictionLaw:
    """Constant friction coefficient mu >= 0 (0 = frictionless, inf = no sliding)."""
    c = _concrete(mu)
    if c is not None and (c.shape != () or not c >= 0.0):
        raise ValueError(f"constant friction: mu must be a scalar >= 0 (inf allowed), got {mu!r}")
    return FrictionLaw("constant", (_as_float(mu),))


def brizmer_law(mu_inf=0.27, exponent=0.35) -> FrictionLaw:
    """Brizmer law of eq. 2.11 as a :class:`FrictionLaw`; see :func:`brizmer`.

    Requires mu_inf > 0 and 0 < exponent < 1 (so that mu |Fn| -> 0 as Fn -> 0).
    """
    for name, value, lo, hi in (("mu_inf", mu_inf, 0.0, math.inf), ("exponent", exponent, 0.0, 1.0)):
        c = _concrete(value)
        if c is not None and (c.shape != () or not (lo < c < hi)):
            raise ValueError(f"brizmer_law: {name} must be a scalar in ({lo}, {hi}), got {value!r}")
    return FrictionLaw("brizmer", (_as_float(mu_inf), _as_float(exponent)))


def monotone_law(theta, log_load_knots, mu_min=0.01) -> FrictionLaw:
    """General non-increasing friction law for the inverse problem.

    mu is given at K knots x_k = log(Fn/Lc) (strictly increasing) by
      mu_k = mu_min + sum_{j >= k} softplus(theta_j),
    so theta_{K-1} sets the high-load plateau mu_{K-1} > mu_min and theta_k the
    rise mu_k - mu_{k+1} > 0 toward low load. Between knots mu is the monotone
    cubic (PCHIP, Fritsch-Carlson) interpolant in log load, C1, with zero end
    slopes; outside [x_0, x_{K-1}] it is constant (mu_0 at low load: the law
    stays finite at Fn = 0). Hence ANY real theta gives a C1 law, non-increasing
    in Fn, with mu_min < mu <= mu_0.

    Args:
      theta: (K,) real, the free parameters.
      log_load_knots: (K,) strictly increasing knots in log(Fn/Lc), K >= 2.
      mu_min: positive floor, a fixed hyper-parameter.
    """
    t, k, m = _concrete(theta), _concrete(log_load_knots), _concrete(mu_min)
    if k is not None:
        if k.ndim != 1 or k.shape[0] < 2 or not np.all(np.isfinite(k)) or not np.all(np.diff(k) > 0):
            raise ValueError(
                "monotone_law: log_load_knots must be a finite, strictly increasing 1-d array of length >= 2"
            )
        if t is not None and t.shape != k.shape:
            raise ValueError(f"monotone_law: theta shape {t.shape} must match log_load_knots shape {k.shape}")
    if t is not None and not np.all(np.isfinite(t)):
        raise ValueError("monotone_law: theta must be finite")
    if m is not None and (m.shape != () or not (0.0 < m < np.inf)):
        raise ValueError(f"monotone_law: mu_min must be a positive finite scalar, got {mu_min!r}")
    return FrictionLaw("monotone", (_as_float(theta), _as_float(log_load_knots), _as_float(mu_min)))


def monotone_law_from_points(load, mu, lc=1.0, mu_min=0.01, min_step=1e-9) -> FrictionLaw:
    """:func:`monotone_law` through target points (load_k, mu_k), knots at the loads.

    Args:
      load: (K,) strictly increasing positive loads (same unit as lc).
      mu: (K,) targets, non-increasing, all > mu_min.
      lc: critical load used to reduce the loads (knots at log(load/lc)).
      mu_min: floor of the law (see :func:`monotone_law`).
      min_step: equal neighbouring targets are separated by min_step * max(mu)
        (softplus never reaches 0), so the law reproduces the points to within
        K * min_step * max(mu).

    Raises ValueError for non-increasing loads, increasing mu, or mu <= mu_min.
    Example: ``monotone_law_from_points(f, brizmer(f, 1.0))`` starts an inverse
    fit from eq. 2.11.
    """
    load, mu = np.asarray(load, float), np.asarray(mu, float)
    lc, mu_min = float(lc), float(mu_min)
    if load.ndim != 1 or load.shape != mu.shape or load.shape[0] < 2:
        raise ValueError("monotone_law_from_points: load and mu must be 1-d arrays of the same length >= 2")
    if not (np.all(load > 0) and np.all(np.isfinite(load)) and np.all(np.diff(load) > 0)):
        raise ValueError("monotone_law_from_points: loads must be positive, finite and strictly increasing")
    if not np.all(np.isfinite(mu)) or np.any(np.diff(mu) > 0):
        raise ValueError("monotone_law_from_points: mu must be finite and non-increasing in load")
    if not (lc > 0 and 0 < mu_min < mu[-1]):
        raise ValueError(f"monotone_law_from_points: need lc > 0 and 0 < mu_min < min(mu) = {mu[-1]}")
    steps = np.append(mu[:-1] - mu[1:], mu[-1] - mu_min)
    steps = np.maximum(steps, min_step * mu.max())
    return monotone_law(_inverse_softplus(steps), np.log(load / lc), mu_min)
