"""Elastic-plastic single-asperity contact law (Lobry et al. 2019, section 2.2).

Two rough spheres touch through one spherical asperity of radius ``hr`` pressed
on a smooth patch of the other sphere. With the surface gap ``s`` and the
asperity overlap ``delta = hr - s`` (contact when ``delta > 0``):

* normal force, repulsive along the line of centres (magnitude returned here)::

      Fn = Lc (delta/delta_c)^(3/2)                                 (2.3)  delta <= delta_c
      Fn = Lc (delta/delta_c)^(3/2) [1 - exp(1/(1 - (delta/delta_c)^beta))]
                                                                    (2.8)  delta >  delta_c
      beta = 0.174 + 0.08 nu,

  times the wall factor :func:`wall_factor` (exactly 1 for ``delta/hr <= 0.7``)
  that keeps ``s > 0.2 hr``;
* tangential force: a linear spring ``Ft = -kt Y`` capped by Coulomb's
  threshold ``mu |Fn|`` (2.9), with ``kt = (2/7) |Fn| / delta`` (2.10);
* ``Lc`` and ``delta_c`` from the material (E, Y0, nu) and ``hr`` (2.4)-(2.7).

Every function is pure and elementwise over leading batch axes, and works under
``jit``, ``grad`` and ``vmap`` in float32 and float64. Any consistent units
(the simulator uses a1 = 1, eta0 = 1 and passes ``lc``, ``delta_c``, ``hr``);
only :func:`critical_load` and :func:`asperity_radius` are meant for SI.

Checks of the paper's own numbers (the formulas as written in docs/physics.md,
"Contact law", are the ones followed; they need no correction):

* Table 1 (E = 3e9 Pa, Y0 = 60e6 Pa, nu = 0.4, hr = 100 nm) gives
  ``Lc = 18.87 nN`` ("~20 nN") and ``delta_c/hr = 8.54e-3`` ("~1e-2").
* Section 5: ``Lc = 46 nN`` with the same material gives ``hr = 156.1 nm``
  ("~156 nm"). Since ``Lc`` scales as ``hr^2`` and ``delta_c`` as ``hr``, these
  two checks pin where ``hr`` enters.
* (2.4)-(2.5) are the Hertz yield-inception load and overlap of a sphere of
  radius ``R* = hr`` with the two-body modulus ``E* = E / (2 (1 - nu^2))``
  (Brizmer et al. 2006, transposed as the paper says): maximum Hertz pressure
  ``C_nu Y0`` at ``delta_c``, and ``Lc = (Lcbar / dcbar^(3/2)) (4/3) E* hr^(1/2)
  delta_c^(3/2)``. ``Lcbar``, ``dcbar`` (2.6)-(2.7) are the full-stick
  corrections, about 1.03 and 1.02 at nu = 0.4; (2.6) is positive only for
  0.117 < nu < 0.759, so nu is required in (0.117, 0.5].

Smoothness facts used by the tests: (2.8) joins (2.3) C-infinity at
``delta = delta_c`` (``exp(-1/u)`` is flat at ``u = 0+``), so Fn and all its
derivatives are continuous there; the departure from (2.3) is below 1e-14
relative until ``delta/delta_c ~ 1.15`` and 0.15 % at ``delta = 2 delta_c``.

Numerical hazards handled with the double-where pattern (a safe input where the
branch is not taken, then a where on the output): ``delta -> 0`` (pow 3/2),
the branch at ``delta_c`` (``x^beta - 1`` is computed as
``expm1(beta log x)``, exact to rounding at ``x = 1 + 1 ulp`` where
``x^beta`` rounds to 1 in float32), ``exp`` overflow of (2.8) for
``delta < delta_c``, the wall at ``0.8 hr``, zero-length tangential vectors,
``delta = 0`` in (2.10) and ``mu = inf`` times ``Fn = 0`` in the threshold.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "WALL_ONSET",
    "WALL_LIMIT",
    "critical_load",
    "asperity_radius",
    "wall_factor",
    "normal_force",
    "normal_stiffness",
    "tangential_stiffness",
    "coulomb_threshold",
    "spring_slider",
    "tangential_update",
    "tangential_force",
    "tangential_rate",
]

WALL_ONSET = 0.7
"""delta/hr at which the wall factor departs from 1 (figure 2)."""
WALL_LIMIT = 0.8
"""delta/hr at which the wall factor diverges (s = 0.2 hr, section 2.2.3)."""

# Distance to the limit, in units of (WALL_LIMIT - WALL_ONSET), where the
# diverging ramp is continued by its tangent line (finite past the wall).
_WALL_SWITCH_GAP = 1.0e-3
_T_SWITCH = 1.0 - _WALL_SWITCH_GAP
_RAMP_SWITCH = math.exp(1.0 - 1.0 / _T_SWITCH) / _WALL_SWITCH_GAP**2
_W_SWITCH = 1.0 + _RAMP_SWITCH                                    # ~ 1.0e6
_DW_SWITCH = _RAMP_SWITCH * (1.0 / _T_SWITCH**2 + 2.0 / _WALL_SWITCH_GAP)  # ~ 2.0e9

# Tangential stiffness coefficient of (2.10) (Gallier et al. 2014, Peters et al. 2016).
_KT_COEFF = 2.0 / 7.0


# ----------------------------------------------------------------------------
# Input checks (API edge only: skipped for traced values inside jit/grad/vmap)
# ----------------------------------------------------------------------------
def _concrete(x):
    """``x`` as a NumPy array, or None when it is a tracer."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


def _check_positive(**named):
    for name, value in named.items():
        v = _concrete(value)
        if v is not None and not np.all(v > 0):
            raise ValueError(f"{name} must be positive, got min {np.min(v)!r}")


def _check_nonnegative(**named):
    for name, value in named.items():
        v = _concrete(value)
        if v is not None and not np.all(v >= 0):
            raise ValueError(f"{name} must be >= 0, got min {np.min(v)!r}")


def _check_finite(**named):
    for name, value in named.items():
        v = _concrete(value)
        if v is not None and not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite")


def _check_poisson(nu):
    v = _concrete(nu)
    if v is None:
        return
    if not np.all((v <= 0.5) & (_lc_bar(v) > 0) & (_dc_bar(v) > 0)):
        raise ValueError(
            "nu must lie in (0.117, 0.5]: the full-stick correlation Lcbar(nu) (2.6) "
            f"is not positive outside it; got {v!r}")


def _check_vectors(**named):
    for name, value in named.items():
        shape = np.shape(value)
        if len(shape) == 0 or shape[-1] != 3:
            raise ValueError(f"{name} must have shape (..., 3), got {shape}")


# ----------------------------------------------------------------------------
# Small safe helpers
# ----------------------------------------------------------------------------
def _dot(a, b):
    return jnp.sum(a * b, axis=-1)


@jax.custom_jvp
def _quotient(a, b):
    """a / b, with the derivative written as (da - (a/b) db) / b.

    The default rule for a / b forms a * b**-2, which overflows (inf, then NaN
    gradients) for tiny nonzero b in float32 although the derivative itself is
    finite (e.g. kt = (2/7) |Fn| / delta at delta ~ 1e-30 with Fn ~ delta^(3/2)).
    """
    return a / b


@_quotient.defjvp
def _quotient_jvp(primals, tangents):
    a, b = primals
    da, db = tangents
    q = a / b
    return q, (da - q * db) / b


def _safe_norm(v):
    """|v| over the last axis, with value 0 and gradient 0 at v = 0."""
    sq = _dot(v, v)
    nonzero = sq > 0
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)


def _tangent_part(v, n):
    """(I - n n) v: the part of v in the plane normal to the unit vector n."""
    return v - _dot(v, n)[..., None] * n


# ----------------------------------------------------------------------------
# Material -> (Lc, delta_c)   eqs (2.4)-(2.7)
# ----------------------------------------------------------------------------
def _c_nu(nu):
    return 1.234 + 1.256 * nu


def _lc_bar(nu):
    return 8.88 * nu - 10.13 * (nu**2 + 0.089)            # (2.6)


def _dc_bar(nu):
    return 6.82 * nu - 7.83 * (nu**2 + 0.0586)            # (2.7)


def _lc_over_hr2(E, Y0, nu):
    """Lc / hr^2 from (2.4)."""
    c = _c_nu(nu)
    return _lc_bar(nu) * (jnp.pi**3 * Y0 / 6.0) * c**3 * (2.0 * (1.0 - nu**2) * Y0 / E) ** 2


def critical_load(E, Y0, nu, hr):
    """Critical load and overlap at yield inception, eqs (2.4)-(2.7).

    ``Lc = Lcbar (pi^3 Y0 / 6) C_nu^3 (2 hr (1 - nu^2) Y0 / E)^2``   (2.4)
    ``delta_c = dcbar hr (pi C_nu (1 - nu^2) Y0 / E)^2``              (2.5)
    with ``C_nu = 1.234 + 1.256 nu``, ``Lcbar`` (2.6), ``dcbar`` (2.7).

    Args:
      E: Young's modulus (Pa), shape broadcastable with the others.
      Y0: yield strength (Pa).
      nu: Poisson's ratio, in (0.117, 0.5] (where ``Lcbar > 0``).
      hr: asperity radius of curvature (m).

    Returns:
      ``(Lc, delta_c)``: critical load (N) and critical overlap (m). Table 1
      (3e9 Pa, 60e6 Pa, 0.4, 100 nm) gives (18.87 nN, 0.854 nm).

    Raises:
      ValueError: for non-positive E, Y0, hr or nu outside the range above
        (checked on concrete inputs only).
    """
    _check_positive(E=E, Y0=Y0, hr=hr)
    _check_poisson(nu)
    lc = _lc_over_hr2(E, Y0, nu) * hr**2
    delta_c = _dc_bar(nu) * hr * (jnp.pi * _c_nu(nu) * (1.0 - nu**2) * Y0 / E) ** 2
    return lc, delta_c


def asperity_radius(Lc, E, Y0, nu):
    """Asperity radius ``hr`` that gives the critical load ``Lc``: (2.4) inverted.

    ``hr = sqrt(Lc / (Lc/hr^2))`` since (2.4) is quadratic in ``hr``. Section 5:
    ``Lc = 46 nN`` with the Table 1 material gives ``hr = 156 nm``.

    Args:
      Lc: critical load (N), > 0.
      E, Y0, nu: as in :func:`critical_load`.

    Returns:
      hr (m), shape of the broadcast inputs.
    """
    _check_positive(Lc=Lc, E=E, Y0=Y0)
    _check_poisson(nu)
    return jnp.sqrt(Lc / _lc_over_hr2(E, Y0, nu))


# ----------------------------------------------------------------------------
# Normal force   eqs (2.3), (2.8) and the wall
# ----------------------------------------------------------------------------
def _wall_and_slope(xh):
    """Wall factor w(x) and dw/dx at x = delta/hr (see :func:`wall_factor`)."""
    t = (xh - WALL_ONSET) / (WALL_LIMIT - WALL_ONSET)
    ramp = (t > 0) & (t < _T_SWITCH)
    tr = jnp.where(ramp, t, 0.5)
    # exp(1 - 1/t) / (1 - t)^2 as one exp: no 0 * inf in its derivative at t -> 0+.
    core = jnp.exp(1.0 - 1.0 / tr - 2.0 * jnp.log1p(-tr))
    dcore = core * (1.0 / tr**2 + 2.0 / (1.0 - tr))
    past = t >= _T_SWITCH
    w = jnp.where(ramp, 1.0 + core, jnp.where(past, _W_SWITCH + _DW_SWITCH * (t - _T_SWITCH), 1.0))
    dw_dt = jnp.where(ramp, dcore, jnp.where(past, _DW_SWITCH, 0.0))
    return w, dw_dt / (WALL_LIMIT - WALL_ONSET)


def wall_factor(delta, hr):
    """Multiplying wall function that keeps the gap ``s = hr - delta > 0.2 hr``.

    The paper (section 2.2.3, figure 2) only says it is 1 up to ``delta/hr ~ 0.7``
    and diverges at ``delta/hr = 0.8``. The form chosen here, with
    ``t = (delta/hr - 0.7) / 0.1``::

        w = 1                                    t <= 0
        w = 1 + exp(1 - 1/t) / (1 - t)^2         0 < t < 1 - 1e-3
        w = w_s + w_s' (t - t_s)                 t >= t_s = 1 - 1e-3

    * exactly 1 for ``delta/hr <= 0.7``, so the force is the paper's law there;
    * C-infinity at 0.7 (``exp(-1/t)`` is flat at ``t = 0+``): C1 as required, and
      no kink for an adaptive integrator;
    * diverges like ``(0.1 hr / (0.8 hr - delta))^2`` at the wall (w = 2.5 at
      delta/hr = 0.75, 20 at 0.78, 1e4 at 0.799);
    * past ``delta/hr = 0.7999`` (``w_s ~ 1.0e6``, i.e. Fn ~ 5e7 Lc with
      delta_c/hr = 0.05) the ramp is continued by its tangent line (slope
      ``w_s' ~ 2e9`` per unit t): C1, increasing, and finite at and beyond 0.8,
      so an explicit step that oversteps the wall gets a huge restoring force,
      not inf or NaN.

    Args:
      delta: asperity overlap, shape (...).
      hr: asperity radius, same units, broadcastable.

    Returns:
      w >= 1, shape of the broadcast inputs.
    """
    _check_positive(hr=hr)
    return _wall_and_slope(jnp.asarray(delta) / hr)[0]


def _paper_law_and_slope(x, nu):
    """Dimensionless f(x) = Fn/Lc of (2.3)/(2.8) and df/dx at x = delta/delta_c."""
    beta = 0.174 + 0.08 * nu
    touching = x > 0
    xe = jnp.where(touching, x, 1.0)
    sqrt_xe = jnp.sqrt(xe)
    f_elastic = xe * sqrt_xe                                    # (2.3)
    df_elastic = 1.5 * sqrt_xe

    plastic = x > 1
    xp = jnp.where(plastic, x, 2.0)                 # safe: no exp overflow below delta_c
    sqrt_xp = jnp.sqrt(xp)
    u = jnp.expm1(beta * jnp.log(xp))               # x^beta - 1 > 0, accurate at x -> 1+
    one_minus_g = -jnp.expm1(-1.0 / u)              # 1 - exp(1/(1 - x^beta))
    f_plastic = xp * sqrt_xp * one_minus_g                      # (2.8)
    # d/dx exp(-1/u) = beta x^(beta-1) exp(-1/u) / u^2, with x^(beta-1) = (1+u)/x;
    # exp(-1/u)/u^2 as one exp so that it is 0, not 0*inf, at u -> 0+.
    g_over_u2 = jnp.exp(-1.0 / u - 2.0 * jnp.log(u))
    df_plastic = sqrt_xp * (1.5 * one_minus_g - beta * (1.0 + u) * g_over_u2)

    f = jnp.where(plastic, f_plastic, jnp.where(touching, f_elastic, 0.0))
    df = jnp.where(plastic, df_plastic, jnp.where(touching, df_elastic, 0.0))
    return f, df


def _normal_force_and_stiffness(delta, lc, delta_c, hr, nu):
    delta = jnp.asarray(delta)
    f, df = _paper_law_and_slope(delta / delta_c, nu)
    w, dw = _wall_and_slope(delta / hr)
    fn = lc * f * w
    kn = lc * (df * w / delta_c + f * dw / hr)
    return fn, kn


def _check_normal_args(lc, delta_c, hr, nu):
    _check_positive(lc=lc, delta_c=delta_c, hr=hr)
    _check_finite(lc=lc, delta_c=delta_c, hr=hr)
    v = _concrete(nu)
    if v is not None and not np.all((v > -1.0) & (v <= 0.5)):
        raise ValueError(f"nu must lie in (-1, 0.5], got {v!r}")


def normal_force(delta, lc, delta_c, hr, nu=0.4):
    """Magnitude of the normal contact force, eqs (2.3), (2.8) times the wall.

    ``Fn = Lc f(delta/delta_c) w(delta/hr)`` with ``f`` = (2.3) for
    ``0 < delta <= delta_c``, (2.8) for ``delta > delta_c`` (beta = 0.174 + 0.08 nu),
    0 for ``delta <= 0`` (open contact), and ``w`` = :func:`wall_factor`.
    Repulsive along the line of centres; the caller applies the direction.
    Continuous with all derivatives at ``delta_c``; C-infinity at 0.7 hr; finite
    (and increasing) for every finite ``delta``.

    Args:
      delta: asperity overlap ``hr - s`` (s the surface gap), shape (...).
      lc: critical load Lc (force units), broadcastable, > 0.
      delta_c: critical overlap (length units), broadcastable, > 0.
      hr: asperity radius (length units), broadcastable, > 0.
      nu: Poisson's ratio entering beta (2.8).

    Returns:
      Fn >= 0, shape of the broadcast inputs, dtype of ``delta``.
    """
    _check_normal_args(lc, delta_c, hr, nu)
    return _normal_force_and_stiffness(delta, lc, delta_c, hr, nu)[0]


def normal_stiffness(delta, lc, delta_c, hr, nu=0.4):
    """Normal contact stiffness ``kn = dFn/ddelta`` (force / length), closed form.

    Derivative of :func:`normal_force` (same arguments): ``1.5 Lc/delta_c
    (delta/delta_c)^(1/2)`` in the elastic range, the derivative of (2.8) above
    ``delta_c`` and the product rule with the wall. 0 for ``delta <= 0``; finite
    for every finite ``delta`` (a constant, huge slope past 0.7999 hr). Meant for
    a stable explicit time-step bound (``dt < 2 * drag / kn`` type).

    Returns:
      kn >= 0, shape of the broadcast inputs.
    """
    _check_normal_args(lc, delta_c, hr, nu)
    return _normal_force_and_stiffness(delta, lc, delta_c, hr, nu)[1]


# ----------------------------------------------------------------------------
# Tangential spring with Coulomb threshold   eqs (2.9), (2.10)
# ----------------------------------------------------------------------------
def tangential_stiffness(fn, delta):
    """Tangential spring stiffness ``kt = (2/7) |Fn| / delta``, eq (2.10).

    0 for ``delta <= 0`` (open contact; with (2.3) ``kt ~ delta^(1/2) -> 0``
    anyway), with finite value and gradient at ``delta = 0`` and ``fn = 0``.

    Args:
      fn: normal force, shape (...).
      delta: asperity overlap, broadcastable.

    Returns:
      kt >= 0 (force / length), shape of the broadcast inputs.
    """
    delta = jnp.asarray(delta)
    touching = delta > 0
    safe_delta = jnp.where(touching, delta, 1.0)
    return jnp.where(touching, _KT_COEFF * _quotient(jnp.abs(fn), safe_delta), 0.0)


def coulomb_threshold(mu, fn):
    """Sliding threshold ``mu |Fn|`` of eq (2.9).

    Exactly 0 where ``fn = 0``, even for ``mu = inf`` ("no sliding") or huge mu;
    ``inf`` where ``mu = inf`` and ``fn != 0``. Gradients are finite everywhere:
    with respect to fn it is ``mu sign(fn)`` for finite mu, 0 where ``mu = inf``
    (the threshold is constant, infinite) and 0 at ``fn = 0``.

    Args:
      mu: friction coefficient >= 0 (may be inf), shape broadcastable with fn.
      fn: normal force, shape (...).

    Returns:
      threshold >= 0, shape of the broadcast inputs.
    """
    _check_nonnegative(mu=mu)
    mu = jnp.asarray(mu)
    load = jnp.abs(fn)
    finite_mu = jnp.isfinite(mu)
    safe_mu = jnp.where(finite_mu, mu, 0.0)
    threshold = jnp.where(finite_mu, safe_mu * load, jnp.inf)
    return jnp.where(load > 0, threshold, 0.0)


def spring_slider(y, kt, threshold):
    """Linear tangential spring with a Coulomb cap, eq (2.9).

    Trial force ``-kt y``. Stick where ``kt |y| < threshold``: ``Ft = -kt y``,
    ``y`` unchanged. Slip otherwise: ``Ft = -threshold y/|y|`` (antiparallel to
    y, ``|Ft| = threshold``) and ``y`` is cut back along itself to
    ``|y| = threshold / kt``, so that ``Ft = -kt y_new`` still holds. Where
    ``kt |y| = 0`` and ``threshold = 0`` (mu = 0, an open contact, or y = 0 with
    no load) the contact is flagged sliding, ``Ft = 0`` and ``y_new = 0``.

    Args:
      y: tangential spring elongation, shape (..., 3).
      kt: spring stiffness >= 0, shape (...) (broadcastable).
      threshold: Coulomb threshold ``mu |Fn|`` >= 0 (may be inf), shape (...).

    Returns:
      ``(ft, y_new, sliding)``: force (..., 3) on the particle whose relative
      displacement is ``y``, updated elongation (..., 3), bool (...).
    """
    _check_vectors(y=y)
    y = jnp.asarray(y)
    kt = jnp.asarray(kt)
    trial = kt * _safe_norm(y)                   # |kt y|
    sliding = ~(trial < threshold)
    cut = sliding & (trial > 0)
    safe_trial = jnp.where(cut, trial, 1.0)
    safe_threshold = jnp.where(cut, threshold, 1.0)   # never inf in the stick branch
    scale = jnp.where(cut, _quotient(safe_threshold, safe_trial), jnp.where(sliding, 0.0, 1.0))
    y_new = scale[..., None] * y
    ft = -kt[..., None] * y_new
    return ft, y_new, sliding


def _rotate_into_plane(y, n):
    """Carry y into the tangent plane of the unit normal n, keeping |y|.

    Projection then rescaling to the old length: equal in length to the rigid
    rotation of the contact frame from the old normal to n and equal to it in
    direction up to O(theta^2) for a rotation by theta (the projection only
    shortens the component along the rotation by cos theta). 0 if y is along n.
    """
    y_t = _tangent_part(y, n)
    length_t = _safe_norm(y_t)
    ok = length_t > 0
    scale = jnp.where(ok, _quotient(_safe_norm(y), jnp.where(ok, length_t, 1.0)), 0.0)
    return scale[..., None] * y_t


def tangential_update(y, fn, delta, u_t, dt, mu, n):
    """One explicit step of the tangential spring, eqs (2.9)-(2.10).

    1. ``y`` (from the previous step, in the previous tangent plane) is carried
       into the tangent plane of the current normal ``n`` keeping its length
       (the stored elastic energy ``kt |y|^2 / 2`` is not lost to the rotation);
    2. ``y_trial = y_rot + (I - n n) u_t dt``;
    3. :func:`spring_slider` with ``kt = (2/7)|Fn|/delta`` and threshold
       ``mu |Fn|``: stick, or slip with ``|Ft| = mu |Fn|`` and ``y`` cut back;
    4. reset: ``y_new = 0``, ``Ft = 0``, not sliding, where ``delta <= 0``.

    Args:
      y: spring elongation, shape (..., 3).
      fn: normal force magnitude, shape (...).
      delta: asperity overlap, shape (...).
      u_t: relative velocity of the contact points ``U_i - U_j + (a_i Omega_i
        + a_j Omega_j) x n``, shape (..., 3); its normal part is removed here.
      dt: time step (scalar or (...)), >= 0.
      mu: friction coefficient >= 0 (may be inf), shape (...) or scalar.
      n: unit vector from centre i to centre j, shape (..., 3).

    Returns:
      ``(ft, y_new, sliding)``: tangential force on i (..., 3), new elongation
      (..., 3) in the tangent plane of n, bool (...).
    """
    _check_vectors(y=y, u_t=u_t, n=n)
    _check_nonnegative(dt=dt)
    y = jnp.asarray(y)
    n = jnp.asarray(n)
    dt = jnp.asarray(dt)
    touching = jnp.asarray(delta) > 0
    y_trial = _rotate_into_plane(y, n) + _tangent_part(jnp.asarray(u_t), n) * dt[..., None]
    kt = tangential_stiffness(fn, delta)
    ft, y_new, sliding = spring_slider(y_trial, kt, coulomb_threshold(mu, fn))
    t3 = touching[..., None]
    return jnp.where(t3, ft, 0.0), jnp.where(t3, y_new, 0.0), sliding & touching


def tangential_force(y, fn, delta, mu):
    """Capped tangential force of the state ``y`` (continuous-time use), eq (2.9).

    ``Ft = -kt y`` if ``kt |y| < mu |Fn|``, else ``-mu |Fn| y/|y|``; 0 where
    ``delta <= 0``. Unlike :func:`tangential_update`, ``y`` is not modified: an
    ODE state slightly outside the Coulomb cone still gives ``|Ft| = mu |Fn|``.

    Returns:
      ``(ft, sliding)``: (..., 3) and bool (...).
    """
    _check_vectors(y=y)
    touching = jnp.asarray(delta) > 0
    ft, _, sliding = spring_slider(y, tangential_stiffness(fn, delta), coulomb_threshold(mu, fn))
    return jnp.where(touching[..., None], ft, 0.0), sliding & touching


def tangential_rate(y, fn, delta, u_t, mu, n, n_dot=None):
    """Time derivative of the spring elongation Y, for an adaptive ODE integrator.

    With ``P = I - n n``, ``u = P u_t`` and ``Yhat = Y/|Y|``::

        dY/dt = u - (Y . n_dot) n                         stick (kt|Y| < mu|Fn|)
        dY/dt = u - (Yhat . u) Yhat - (Y . n_dot) n       sliding and Yhat . u > 0
        dY/dt = 0                                         delta <= 0 (open)

    * ``-(Y . n_dot) n`` is the rotation of Y with the contact: it keeps
      ``d(Y . n)/dt = 0`` (Y stays in the tangent plane) and, for ``Y . n = 0``,
      does not change ``|Y|``. Omitted when ``n_dot`` is None.
    * Sliding is ``kt |Y| >= mu |Fn|`` (the complement of :func:`spring_slider`'s
      stick test). While sliding and ``u`` pushes ``|Y|`` outward, the outward
      radial part of the rate is removed, so ``d|Y|/dt = 0``: Y slides along the
      Coulomb circle ``|Y| = mu |Fn| / kt``; inward motion (unloading of the
      spring) is kept. At ``Y = 0`` with a zero threshold (mu = 0) every
      direction is outward and the tangential rate is 0.
    * Not handled here (document it in the driver): if the cone shrinks
      (``mu |Fn| / kt = 3.5 mu delta`` for constant mu, so when delta
      decreases), Y can end up outside it; :func:`tangential_force` still caps
      the force at ``mu |Fn|``, and the driver may cut Y back with
      :func:`spring_slider` after each accepted step. Y must be reset to 0 by
      the driver when a contact opens (a jump, not a rate).

    Args:
      y: spring elongation Y, shape (..., 3).
      fn, delta, mu: as in :func:`tangential_update`.
      u_t: contact point relative velocity, shape (..., 3).
      n: unit normal, shape (..., 3).
      n_dot: dn/dt, shape (..., 3), or None for no rotation term.

    Returns:
      dY/dt, shape (..., 3).
    """
    _check_vectors(y=y, u_t=u_t, n=n)
    y = jnp.asarray(y)
    n = jnp.asarray(n)
    touching = jnp.asarray(delta) > 0
    u = _tangent_part(jnp.asarray(u_t), n)
    trial = tangential_stiffness(fn, delta) * _safe_norm(y)
    sliding = ~(trial < coulomb_threshold(mu, fn))
    length = _safe_norm(y)
    nonzero = length > 0
    y_hat = _quotient(y, jnp.where(nonzero, length, 1.0)[..., None])
    radial = _dot(y_hat, u)
    outward = sliding & (~nonzero | (radial > 0))
    on_cone = jnp.where(nonzero[..., None], u - radial[..., None] * y_hat, 0.0)
    rate = jnp.where(outward[..., None], on_cone, u)
    if n_dot is not None:
        _check_vectors(n_dot=n_dot)
        rate = rate - _dot(y, jnp.asarray(n_dot))[..., None] * n
    return jnp.where(touching[..., None], rate, 0.0)
