"""Rheometry corrections of section 4: Mooney-Rabinowitsch and the Shields number.

Parallel plate of radius R (section 4.2): the shear rate grows linearly from 0
at the centre to gammadot_R = Omega R / h at the rim, and the rheometer reports
the apparent stress sigma_R = 2 M / (pi R^3) (M the torque) and the apparent
viscosity eta_mes = sigma_R / gammadot_R. With
M = 2 pi int_0^R tau(gammadot_R r/R) r^2 dr,

  sigma_R(gammadot_R) = 4 int_0^1 tau(gammadot_R s) s^2 ds,

and differentiating in gammadot_R gives the true rim viscosity (eq. 4.2)

  eta(gammadot_R) = eta_mes (1 + (1/4) dln eta_mes / dln gammadot_R).

For a power law tau = K gammadot^n: eta_mes = 4/(n + 3) K gammadot_R^(n-1).

Settling (eq. 4.1): Shields number Sh = tau / (2 a Delta_rho g) >> 1.
"""
from __future__ import annotations

from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .flowcurve import FlowCurves

__all__ = [
    "STANDARD_GRAVITY",
    "log_slope",
    "mooney_rabinowitsch",
    "correct_rim_values",
    "parallel_plate_rim_stress",
    "shields_number",
    "settling_flags",
]

STANDARD_GRAVITY = 9.80665  # m/s^2


@partial(jax.jit, static_argnames="window")
def log_slope(x: jax.Array, y: jax.Array, window: int = 7) -> jax.Array:
    """dy/dx at every x by a local quadratic least-squares fit.

    Each point uses the ``window`` consecutive points centred on it (shifted
    inwards at the ends), a quadratic in (x - x_i), and returns its linear
    coefficient: exact for quadratics, O(h^2) otherwise, and much less
    sensitive to noise than finite differences.

    Args:
      x: (n,) strictly increasing abscissae (e.g. ln gammadot).
      y: (n,) ordinates (e.g. ln eta), n >= window.
      window: static, odd, >= 3.
    Returns:
      (n,) slopes.
    """
    n = x.shape[0]
    start = jnp.clip(jnp.arange(n) - window // 2, 0, n - window)
    idx = start[:, None] + jnp.arange(window)[None, :]
    xs, ys = x[idx], y[idx]
    # Scale the offsets by the window width so the 3x3 normal equations are
    # well conditioned whatever the spacing.
    width = xs[:, -1] - xs[:, 0]
    t = (xs - x[:, None]) / width[:, None]
    basis = jnp.stack([jnp.ones_like(t), t, t * t], axis=-1)  # (n, window, 3)
    normal = jnp.einsum("nki,nkj->nij", basis, basis)
    rhs = jnp.einsum("nki,nk->ni", basis, ys)
    coef = jnp.linalg.solve(normal, rhs[..., None])[..., 0]
    return coef[:, 1] / width


def _check_window(n: int, window: int, what: str) -> int:
    if window < 3 or window % 2 == 0:
        raise ValueError(f"window = {window} must be an odd integer >= 3")
    if n < 3:
        raise ValueError(f"{what}: {n} point(s); the Mooney-Rabinowitsch slope needs at least 3")
    return min(window, n if n % 2 else n - 1)


def mooney_rabinowitsch(shear_rate_R, eta_mes, window: int = 7) -> np.ndarray:
    """True rim viscosity of a parallel plate from the apparent one (eq. 4.2).

    eta(gammadot_R) = eta_mes (1 + (1/4) dln eta_mes/dln gammadot_R), the log
    slope from :func:`log_slope` (local quadratic fit in log-log).

    Args:
      shear_rate_R: (n,) rim shear rates gammadot_R [1/s], strictly increasing.
      eta_mes: (n,) apparent viscosities sigma_R/gammadot_R [Pa s].
      window: points per local fit (odd, clipped to n).
    Returns:
      (n,) true viscosity at gammadot_R [Pa s].
    """
    gd = np.asarray(shear_rate_R, dtype=np.float64)
    eta = np.asarray(eta_mes, dtype=np.float64)
    if gd.ndim != 1 or gd.shape != eta.shape:
        raise ValueError(f"shear_rate_R {gd.shape} and eta_mes {eta.shape} must be equal (n,) arrays")
    if not (np.all(np.isfinite(gd)) and np.all(gd > 0) and np.all(np.isfinite(eta)) and np.all(eta > 0)):
        raise ValueError("shear_rate_R and eta_mes must be finite and positive")
    if np.any(np.diff(gd) <= 0):
        k = int(np.flatnonzero(np.diff(gd) <= 0)[0]) + 1
        raise ValueError(
            f"point {k + 1}: the rim shear rate must be strictly increasing (got {gd[k]:g} after "
            f"{gd[k - 1]:g} 1/s); a flow curve whose shear rate falls as the stress rises is "
            "not monotone and eq. 4.2 does not apply"
        )
    w = _check_window(gd.size, window, "mooney_rabinowitsch")
    slope = log_slope(jnp.log(gd), jnp.log(eta), window=w)
    return np.asarray(eta * (1.0 + 0.25 * slope))


def correct_rim_values(curves: FlowCurves, window: int = 7) -> FlowCurves:
    """Apply Mooney-Rabinowitsch (eq. 4.2) to the rows marked ``apparent``.

    Per volume fraction, the slope is taken over that curve's apparent rows
    only. The corrected row keeps its rim shear rate gammadot_R; its viscosity
    becomes eta(gammadot_R) and its stress the true rim stress
    tau_R = eta gammadot_R. Errors are scaled by the same factor (the slope's
    own noise, a second-order effect, is not added). Rows not marked apparent
    are returned unchanged.

    Returns:
      FlowCurves with ``apparent`` all false.
    """
    viscosity = curves.viscosity.copy()
    err = None if curves.viscosity_err is None else curves.viscosity_err.copy()
    for p in curves.phi_values:
        idx = np.flatnonzero((curves.phi == p) & curves.apparent)
        if idx.size == 0:
            continue
        gd = curves.shear_rate[idx]
        if idx.size >= 2 and np.any(np.diff(gd) <= 0):
            k = idx[int(np.flatnonzero(np.diff(gd) <= 0)[0]) + 1]
            line = "" if curves.lines is None else f" (line {int(curves.lines[k])})"
            raise ValueError(
                f"{curves.source}: row {k + 1}{line}: apparent rim shear rate {curves.shear_rate[k]:g} "
                f"1/s does not increase along the flow curve at phi = {p:g}; Mooney-Rabinowitsch "
                "needs a monotone flow curve"
            )
        if idx.size < 3:
            raise ValueError(
                f"{curves.source}: only {idx.size} apparent point(s) at phi = {p:g}; the "
                "Mooney-Rabinowitsch slope needs at least 3"
            )
        corrected = mooney_rabinowitsch(gd, curves.viscosity[idx], window=window)
        factor = corrected / curves.viscosity[idx]
        if np.any(factor <= 0):
            raise ValueError(
                f"{curves.source}: at phi = {p:g} the Mooney-Rabinowitsch factor is not positive "
                "(dln eta_mes/dln gammadot < -4): the apparent flow curve is not monotone"
            )
        viscosity[idx] = corrected
        if err is not None:
            err[idx] = err[idx] * factor
    stress = np.where(curves.apparent, viscosity * curves.shear_rate, curves.stress)
    return curves.replace(
        stress=stress,
        viscosity=viscosity,
        viscosity_err=err,
        apparent=np.zeros(curves.n_points, dtype=bool),
    )


def parallel_plate_rim_stress(
    shear_rate_R: jax.Array,
    stress_of_rate: Callable[[jax.Array], jax.Array],
    n_nodes: int = 64,
) -> jax.Array:
    """Apparent rim stress of a parallel plate for a given true flow curve.

    sigma_R = 2 M/(pi R^3) = 4 int_0^1 tau(gammadot_R s) s^2 ds, by
    Gauss-Legendre quadrature on [0, 1] (the forward model that eq. 4.2
    inverts; R and the gap drop out).

    Args:
      shear_rate_R: (...,) rim shear rates [1/s].
      stress_of_rate: true flow curve gammadot [1/s] -> tau [Pa], elementwise.
      n_nodes: quadrature nodes.
    Returns:
      (...,) apparent stress sigma_R [Pa]; eta_mes = sigma_R / gammadot_R.
    """
    nodes, weights = np.polynomial.legendre.leggauss(n_nodes)
    s = jnp.asarray(0.5 * (nodes + 1.0))
    w = jnp.asarray(0.5 * weights)
    gd = jnp.asarray(shear_rate_R)[..., None] * s
    return 4.0 * jnp.sum(w * s**2 * stress_of_rate(gd), axis=-1)


def shields_number(stress, particle_radius, delta_rho, g: float = STANDARD_GRAVITY):
    """Shields number Sh = tau / (2 a Delta_rho g), eq. (4.1).

    Ratio of the viscous force on a particle to its buoyant weight; settling
    is negligible only where Sh >> 1.

    Args:
      stress: shear stress tau [Pa], any shape.
      particle_radius: a [m].
      delta_rho: particle - fluid density difference [kg/m^3] (its sign
        does not matter: the absolute value is used).
      g: gravity [m/s^2].
    Returns:
      Sh, same shape as ``stress``.
    """
    return jnp.asarray(stress) / (2.0 * particle_radius * jnp.abs(delta_rho) * g)


def settling_flags(curves: FlowCurves, sh_min: float = 10.0, g: float = STANDARD_GRAVITY) -> np.ndarray:
    """Rows where settling may matter: Sh < ``sh_min`` (Sh not >> 1, eq. 4.1).

    Uses ``curves.particle_radius`` (falls back on ``curves.a1``) and
    ``curves.delta_rho``.

    Returns:
      (n,) bool, True where Sh < sh_min.
    Raises:
      ValueError if the density difference is unknown.
    """
    if curves.delta_rho is None:
        raise ValueError(
            f"{curves.source}: the density difference is unknown (delta_rho_kg_m3 in the metadata); "
            "the Shields number (eq. 4.1) cannot be computed"
        )
    radius = curves.particle_radius if curves.particle_radius is not None else curves.a1
    return np.asarray(shields_number(curves.stress, radius, curves.delta_rho, g)) < sh_min
