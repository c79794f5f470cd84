"""Contact forces on the pair network: the contact law of jaxsusp.contact applied to
every listed pair, assembled into per-particle forces and torques and the
contact stress (paper section 2.2, DESIGN.md "Contact law").

Conventions, for a pair (i, j) with r = x_j - x_i, n = r/|r|, gap s:
- asperity overlap delta = hr - s; contact when delta > 0;
- force on i: F_i = -Fn n + Ft (Fn >= 0 repulsive), on j: -F_i;
- Ft = -kt Y (stick) or the Coulomb limit along -Y (slip), eq 2.9;
- torques: T_i = a_i n x Ft, T_j = a_j n x Ft;
- relative velocity of the contact points (i minus j):
  U_i - U_j + (a_i Omega_i + a_j Omega_j) x n, with the affine part
  U_inf(x_i) - U_inf(x_j) = -gammadot r_y e_x (valid across the Lees-Edwards
  boundary because r is the minimum image);
- contact stress: (1/V) sum_pairs sym(r (x) F_i) (negative-definite for
  repulsion: compressive).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import contact as _law
from .hydrodynamics import OMEGA_HAT

__all__ = ["ContactForces", "contact_forces", "particle_forces", "contact_velocity", "contact_stress"]


class ContactForces(NamedTuple):
    """Contact state of the listed pairs (P pairs).

    fn: (P,) normal force magnitude (0 for open pairs).
    ft: (P, 3) tangential force on particle i.
    y: (P, 3) tangential spring displacement after the Coulomb cut.
    sliding: (P,) bool, pair at the Coulomb limit.
    closed: (P,) bool, asperity overlap delta > 0.
    delta: (P,) asperity overlap hr - s.
    mu: (P,) friction coefficient mu(Fn) of the pair (0 where friction is off).
    """

    fn: jax.Array
    ft: jax.Array
    y: jax.Array
    sliding: jax.Array
    closed: jax.Array
    delta: jax.Array
    mu: jax.Array


def _safe_norm(v):
    sq = jnp.sum(v * v, -1)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def _rotate_into_plane(y, n):
    """Project y on the plane normal to n and restore its length, (P, 3)."""
    y_p = y - jnp.sum(y * n, -1, keepdims=True) * n
    len_y, len_p = _safe_norm(y), _safe_norm(y_p)
    ok = len_p > 0
    return jnp.where(ok[:, None], y_p * (len_y / jnp.where(ok, len_p, 1.0))[:, None], 0.0)


def contact_forces(geom, y, params, friction: bool = True) -> ContactForces:
    """Normal (eqs 2.3, 2.8 + wall) and tangential (2.9, 2.10) forces of every pair.

    Args:
      geom: jaxsusp.neighbours.PairGeometry.
      y: (P, 3) stored tangential displacements (a1).
      params: jaxsusp.simulate.Params (lc, delta_c, hr, nu, friction_law).
      friction: trace-time switch; without it Ft = 0 and y is not used.
    """
    delta = params.hr - geom.gap
    closed = geom.mask & (delta > 0)
    fn = jnp.where(closed, _law.normal_force(delta, params.lc, params.delta_c, params.hr, params.nu), 0.0)
    if not friction:
        z = jnp.zeros_like(geom.r)
        return ContactForces(fn, z, z, jnp.zeros_like(closed), closed, delta, jnp.zeros_like(fn))
    law = params.friction_law
    kt = _law.tangential_stiffness(fn, jnp.where(closed, delta, 0.0))
    threshold = law.threshold(fn, params.lc)
    # The spring lives in the current tangent plane (n turns between steps):
    # rotate it there, keeping its length (the stored elastic load).
    y_t = _rotate_into_plane(y, geom.n)
    ft, y_cut, sliding = _law.spring_slider(y_t, kt, threshold)
    ft = jnp.where(closed[:, None], ft, 0.0)
    y_cut = jnp.where(closed[:, None], y_cut, 0.0)
    mu = jnp.where(closed, law.mu(fn, params.lc), 0.0)
    return ContactForces(fn, ft, y_cut, sliding & closed, closed, delta, mu)


def particle_forces(geom, cf: ContactForces, n_particles: int):
    """Per-particle contact force and torque, (N, 6) = (F, T)."""
    f_i = -cf.fn[:, None] * geom.n + cf.ft
    t_i = geom.a_i[:, None] * jnp.cross(geom.n, cf.ft)
    t_j = geom.a_j[:, None] * jnp.cross(geom.n, cf.ft)
    out = jnp.zeros((n_particles, 6), f_i.dtype)
    out = out.at[geom.i].add(jnp.concatenate([f_i, t_i], 1))
    return out.at[geom.j].add(jnp.concatenate([-f_i, t_j], 1))


def contact_velocity(geom, V, gammadot):
    """Tangential relative velocity of the contact points (i minus j), (P, 3).

    Args:
      V: (N, 6) disturbance velocities (U - U_inf, Omega - Omega_inf).
      gammadot: shear rate (strain per time unit).
    """
    du = V[geom.i, :3] - V[geom.j, :3]
    du = du.at[:, 0].add(-gammadot * geom.r[:, 1])
    w_i = V[geom.i, 3:] + gammadot * OMEGA_HAT
    w_j = V[geom.j, 3:] + gammadot * OMEGA_HAT
    u_c = du + jnp.cross(geom.a_i[:, None] * w_i + geom.a_j[:, None] * w_j, geom.n)
    return u_c - jnp.sum(u_c * geom.n, -1, keepdims=True) * geom.n


def contact_stress(geom, cf: ContactForces):
    """Contact force moments summed over pairs (not yet divided by the volume).

    Returns (normal, tangential, antisymmetric): the symmetric moment of the
    normal and of the tangential forces, (3, 3) each, and the antisymmetric part
    of the tangential moment (balanced by the hydrodynamic torques).
    """
    fnv = -cf.fn[:, None] * geom.n
    normal = jnp.einsum("pa,pb->ab", geom.r, fnv)
    tang = jnp.einsum("pa,pb->ab", geom.r, cf.ft)
    return 0.5 * (normal + normal.T), 0.5 * (tang + tang.T), 0.5 * (tang - tang.T)
