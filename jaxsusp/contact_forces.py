"""Contact forces on the pair network: the contact law of jaxsusp.contact applied to
every listed pair, assembled into per-particle forces and torques and the
contact stress (paper section 2.2; docs/physics.md, "Contact law").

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

__all__ = ["ContactForces", "contact_forces", "project_onto_law", "friction_coefficient", "pair_mobilities",
           "squeeze_resistance", "particle_forces", "contact_velocity", "contact_stress", "SpringBlocks",
           "stiffness_blocks", "stiffness_pair_blocks"]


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


def project_onto_law(cf: ContactForces, params, friction: bool = True) -> ContactForces:
    """Forces cut back onto the contact law: Fn >= 0, |Ft| <= mu(Fn) Fn (eqs 2.9-2.11).

    The implicit step's forces at the end of the step are linearised
    (Fn + dt kn d(delta)/dt, Ft - dt kt u_t): a contact that opens within the
    step gets Fn < 0, one that starts to slide |Ft| > mu Fn. Fn is clipped at 0
    and Ft scaled back along itself to the Coulomb limit of the clipped Fn; mu
    becomes mu(Fn) of the clipped load (0 where Fn = 0). The springs ``y`` and
    the ``closed`` and ``sliding`` flags are left as they are (the next step's
    contact_forces cuts the springs back from the new geometry).
    Differentiable (a where on the scale).
    """
    fn = jnp.where(cf.closed, jnp.maximum(cf.fn, 0.0), 0.0)
    if not friction:
        return cf._replace(fn=fn)
    limit = params.friction_law.threshold(fn, params.lc)
    size = _safe_norm(cf.ft)
    over = size > limit
    scale = jnp.where(over, limit / jnp.where(over, size, 1.0), 1.0)
    return cf._replace(fn=fn, ft=cf.ft * scale[:, None], mu=friction_coefficient(params, fn, fn > 0))


def friction_coefficient(params, fn, loaded):
    """mu(Fn) of the friction law where ``loaded`` (P,) bool, 0 elsewhere, (P,); mu is
    evaluated at the safe load Lc where not loaded (the Brizmer mu diverges at 0)."""
    law = params.friction_law
    return jnp.where(loaded, law.mu(jnp.where(loaded, fn, params.lc), params.lc), 0.0)


def pair_mobilities(geom, hr, lubrication: bool):
    """Relative mobilities (m_n, m_t) of each pair, (P,) each: the free spheres' sum,
    the normal one reduced by the squeeze resistance 6 pi a_red^2 / max(gap, 0.2 hr).
    A contact spring k relaxes in the time 1 / (k m); kn m_n and kt m_t bound the
    stiff eigenvalues of M K (free-sphere mobilities bound those with lubrication
    from above)."""
    r_sq = squeeze_resistance(geom, geom.gap, hr) if lubrication else 0.0
    m_free = 1 / (6 * jnp.pi * geom.a_i) + 1 / (6 * jnp.pi * geom.a_j)
    m_n = 1.0 / (r_sq + 1.0 / m_free)
    m_t = m_free + 1 / (8 * jnp.pi * geom.a_i) + 1 / (8 * jnp.pi * geom.a_j)
    return m_n, m_t


def squeeze_resistance(geom, gap, hr):
    """Leading squeeze resistance 6 pi a_red^2 / gap of each pair, (P,), with the gap
    held at the asperity wall 0.2 hr below it (a_red = a_i a_j / (a_i + a_j))."""
    a_red = geom.a_i * geom.a_j / (geom.a_i + geom.a_j)
    return 6 * jnp.pi * a_red**2 / jnp.maximum(gap, 0.2 * hr)


def particle_forces(geom, cf: ContactForces, n_particles: int):
    """Per-particle contact force and torque, (N, 6) = (F, T)."""
    return pair_to_particles(geom, -cf.fn[:, None] * geom.n + cf.ft, n_particles)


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


# ----------------------------------------------------------------------------
# Linearised contact springs (implicit step)
# ----------------------------------------------------------------------------
class ContactStiffness(NamedTuple):
    """Stiffness of each pair's springs for the linearised implicit step.

    kn: (P,) dFn/ddelta of closed contacts (0 otherwise).
    kt: (P,) tangential stiffness of sticking contacts (0 for sliding or open ones).
    ks: (P,) tangential stiffness of sliding contacts (0 otherwise): on the
      Coulomb circle Ft = -mu Fn yhat changes with the spring y only through
      its direction, dFt/dy = -(mu Fn / |y|) (I - yhat yhat) = -ks (I - s s),
      with ks = mu Fn / |y| (= kt of eq 2.10, the spring being cut back to
      |y| = mu Fn / kt).
    s: (P, 3) unit direction of a sliding contact's spring (0 otherwise): the
      direction along which slip carries no extra force.
    c: (P, 3) load coupling, dFt/d(delta) at a fixed spring (0 everywhere
      unless contact_stiffness was asked for it): a sticking force -kt y
      changes with kt(Fn, delta), c = -(d kt/d delta) y; a sliding force
      -mu(Fn) Fn s with its limit, c = -(d(mu Fn)/dFn) kn s. The tangential
      force then moves by c d(delta)/dt on top of the slip terms.
    """

    kn: jax.Array
    kt: jax.Array
    ks: jax.Array
    s: jax.Array
    c: jax.Array


def contact_stiffness(geom, cf: ContactForces, params, friction: bool = True,
                      load_coupling: bool = False) -> ContactStiffness:
    """Spring constants of eqs 2.3/2.8 (derivative) and 2.9/2.10 for the implicit step.

    Sticking contacts get the isotropic tangential stiffness kt; sliding ones
    the consistent linearisation of the Coulomb force, kt restricted to the
    directions normal to their spring (ContactStiffness.ks, .s). Both forces
    also follow the load: a sticking one through kt(Fn, delta), a sliding one
    through its limit mu(Fn) Fn. With ``load_coupling`` (trace time) that is
    kept (ContactStiffness.c; the operator is then not symmetric), otherwise
    the stiffness and the limit are those of the start of the step
    (docs/numerics.md "Consistent implicit step").
    """
    d = jnp.where(cf.closed, cf.delta, 0.0)
    kn = jnp.where(cf.closed, _law.normal_stiffness(d, params.lc, params.delta_c, params.hr, params.nu), 0.0)
    if not friction:
        z = jnp.zeros_like(kn)
        return ContactStiffness(kn, z, z, jnp.zeros_like(geom.n), jnp.zeros_like(geom.n))
    k_spring = _law.tangential_stiffness(cf.fn, d)
    kt = jnp.where(cf.closed & ~cf.sliding, k_spring, 0.0)
    size = _safe_norm(cf.y)
    on_circle = cf.closed & cf.sliding & (size > 0)
    ks = jnp.where(on_circle, k_spring, 0.0)
    s = jnp.where(on_circle[:, None], cf.y / jnp.where(on_circle, size, 1.0)[:, None], 0.0)
    c = jnp.zeros_like(geom.n)
    if load_coupling:
        # Elementwise derivatives as jvps with unit tangents: d kt/d delta along
        # the normal law, and d(mu Fn)/dFn of the friction law.
        ones = jnp.ones_like(d)
        safe_d = jnp.where(cf.closed, d, params.delta_c)

        def spring_stiffness(delta):
            fn_ = _law.normal_force(delta, params.lc, params.delta_c, params.hr, params.nu)
            return _law.tangential_stiffness(fn_, delta)

        _, dkt = jax.jvp(spring_stiffness, (safe_d,), (ones,))
        fn = jnp.where(on_circle, cf.fn, 0.0)
        _, dlim = jax.jvp(lambda f: params.friction_law.threshold(f, params.lc), (fn,), (ones,))
        sticking = cf.closed & ~cf.sliding
        c = jnp.where(sticking[:, None], -dkt[:, None] * cf.y, 0.0)
        c = jnp.where(on_circle[:, None], -(dlim * kn)[:, None] * s, c)
    return ContactStiffness(kn, kt, ks, s, c)


def normal_velocity(geom, V, gammadot):
    """Rate of asperity compression d(delta)/dt = n . (U_i - U_j), (P,)."""
    du = V[geom.i, :3] - V[geom.j, :3]
    du = du.at[:, 0].add(-gammadot * geom.r[:, 1])
    return jnp.sum(du * geom.n, -1)


def tangential_force_rate(k: ContactStiffness, u_t, w):
    """dFt/dt of every pair at tangential contact velocities u_t (P, 3) and
    compression rates w = d(delta)/dt (P,), (P, 3): -kt u_t (sticking),
    -ks (u_t - s (s . u_t)) (sliding), plus the load coupling c w."""
    along = jnp.sum(k.s * u_t, -1, keepdims=True) * k.s
    return -k.kt[:, None] * u_t - k.ks[:, None] * (u_t - along) + jnp.asarray(w)[..., None] * k.c


def spring_force_rate(geom, k: ContactStiffness, V, gammadot):
    """d(F_i)/dt of every pair's springs at velocities V, (P, 3).

    dFn/dt = kn d(delta)/dt along -n; dFt/dt of tangential_force_rate.
    Linear in (V, gammadot): the implicit step adds dt times this to the forces.
    """
    w = normal_velocity(geom, V, gammadot)
    return -(k.kn * w)[:, None] * geom.n + tangential_force_rate(k, contact_velocity(geom, V, gammadot), w)


def pair_to_particles(geom, f_i, n_particles: int):
    """Generalised forces (N, 6) of pair forces f_i on i (and -f_i on j) applied at
    the contact points: T_i = a_i n x f_i, T_j = a_j n x f_i."""
    t_i = geom.a_i[:, None] * jnp.cross(geom.n, f_i)
    t_j = geom.a_j[:, None] * jnp.cross(geom.n, f_i)
    out = jnp.zeros((n_particles, 6), f_i.dtype)
    out = out.at[geom.i].add(jnp.concatenate([f_i, t_i], 1))
    return out.at[geom.j].add(jnp.concatenate([-f_i, t_j], 1))


class SpringBlocks(NamedTuple):
    """The implicit step's spring term J^T k J in factored form (P pairs).

    Every row of the contact Jacobians and of the load coupling's generalised
    force has the form [X, a_i Y, -X, a_j Y] = (h S_i, h S_j) for a 6-vector
    h = (X, Y): J_n = [n, 0, -n, 0] (h = (n, 0)), J_t = P_t [I, -a_i [n]x, -I,
    -a_j [n]x] (rows of (P_t, -[n]x)), s . J_t (h = (s, -s x n)) and
    [c, a_i n x c, -c, a_j n x c] (h = (c, n x c)), with
    S_i = diag(1, 1, 1, a_i, a_i, a_i) and S_j = diag(-1, -1, -1, a_j, a_j, a_j).
    So the (P, 12, 12) pair block is [[S_i H S_i, S_i H S_j], [S_j H S_i, S_j H S_j]]
    for one (P, 6, 6) H: a quarter of the numbers, and each 6 x 6 block of the
    solver's split operator is H with its rows and columns scaled, with no
    12 x 12 product (jaxsusp.hydrodynamics' split; the 12 x 12 product of the
    unfactored form was the largest fixed cost of a step at N = 3000).

    i, j: (P,) particle indices; h: (P, 6, 6) H; scale_i, scale_j: (P, 6) the
    diagonals of S_i and S_j.
    """

    i: jax.Array
    j: jax.Array
    h: jax.Array
    scale_i: jax.Array
    scale_j: jax.Array

    def blocks(self):
        """(P, 2, 2, 6, 6) S_a H S_b for a, b in (i, j): the pair's four 6 x 6 blocks."""
        scale = jnp.stack([self.scale_i, self.scale_j], 1)                       # (P, 2, 6)
        return scale[:, :, None, :, None] * self.h[:, None, None] * scale[:, None, :, None, :]

    def scaled(self, factor):
        """The blocks times a scalar (dt: stiffness -> resistance over the step)."""
        return self._replace(h=factor * self.h)

    def full(self):
        """(P, 12, 12) blocks on (V_i, V_j): stiffness_pair_blocks."""
        return jnp.swapaxes(self.blocks(), 2, 3).reshape(self.h.shape[0], 12, 12)


def stiffness_blocks(geom, k: ContactStiffness, friction: bool = True) -> SpringBlocks:
    """J^T k J of every pair in factored form (SpringBlocks): the implicit step's
    spring term as a resistance on (V_i, V_j), symmetric positive semi-definite;
    with the load coupling (ContactStiffness.c) a non-symmetric term -g J_n is
    added, g = [c, a_i n x c, -c, a_j n x c] the coupling's generalised force.

    J_n = [n, 0, -n, 0] (d delta/dt); J_t = P_t [I, -a_i [n]x, -I, -a_j [n]x]
    (tangential velocity of the contact points, contact_velocity); the
    tangential stiffness is kt I for sticking and ks (I - s s) for sliding
    contacts (contact_stiffness). ``friction`` False (trace time): the normal
    springs only. In H's coordinates (X, Y): J_n -> (n, 0), and the rows of
    J_t -> the rows of T = (P_t, -[n]x).
    """
    n = geom.n
    zero = jnp.zeros_like(n)
    hn = jnp.concatenate([n, zero], -1)

    def outer(u, v):
        return u[:, :, None] * v[:, None, :]

    # Sums of outer products of 6-vectors: one elementwise pass, no 6 x 6 concatenation.
    h = k.kn[:, None, None] * outer(hn, hn)
    if friction:
        # The rows of T = (P_t, -[n]x): e_m - n_m n and -(e_m x n) = n x e_m.
        eye = jnp.eye(3, dtype=n.dtype)
        for m in range(3):
            t = jnp.concatenate([eye[m] - n[:, m:m + 1] * n, jnp.cross(n, eye[m])], -1)
            h = h + (k.kt + k.ks)[:, None, None] * outer(t, t)
        # s . J_t, slip along the spring: s . [n]x w = w . (s x n), and P_t s = s.
        hs = jnp.concatenate([k.s, -jnp.cross(k.s, n)], -1)
        # The load coupling: the force c (J_n V) at the contact point enters with a minus sign.
        hc = jnp.concatenate([k.c, jnp.cross(n, k.c)], -1)
        h = h - k.ks[:, None, None] * outer(hs, hs) - outer(hc, hn)
    ones = jnp.ones((n.shape[0], 3), n.dtype)
    scale_i = jnp.concatenate([ones, geom.a_i[:, None] * ones], 1)
    scale_j = jnp.concatenate([-ones, geom.a_j[:, None] * ones], 1)
    return SpringBlocks(geom.i, geom.j, h, scale_i, scale_j)


def stiffness_pair_blocks(geom, k: ContactStiffness, friction: bool = True):
    """Pair blocks of J^T k J on (V_i, V_j), (P, 12, 12): stiffness_blocks unfolded
    (the form a dense matrix or a cluster's block is assembled from)."""
    return stiffness_blocks(geom, k, friction).full()
