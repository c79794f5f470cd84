"""Step control of the fixed-step integrators: how long the next step may be.

A step is bounded (docs/numerics.md "Step control") by
- the flow: the strain of one step is at most ``max_strain_step``;
- the gaps: the fastest closing pair uses at most ``gap_fraction`` of its room
  to the asperity wall (gap - 0.2 hr; without contacts the gap itself down to
  lubrication's floor; no bound for free spheres) — :func:`gap_bound`;
- explicit Euler: ``dt_safety`` of the stability bound 2 / lambda_max of the
  contact springs (M K);
- implicit: the overlap change of load-bearing elastic contacts, at most
  ``compression_fraction`` delta_c per step, and step rejection: a step whose
  solved velocities close a pair by more than ``accept_fraction`` of its room
  is solved again with a shorter step (at most ``max_rejections`` times).
A fixed dt (Scene.dt) skips the automatic bounds and rejection.

:class:`StepSettings` holds every setting (frozen, static);
:func:`make_step_control` returns the bounds as closures of one scene.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from . import contact as _law
from . import contact_forces as _cf

__all__ = ["StepSettings", "StepControl", "make_step_control"]


@dataclasses.dataclass(frozen=True)
class StepSettings:
    """Settings of the automatic step (static; defaults measured, see below).

    dt_safety: fraction of the explicit stability bound used by explicit Euler.
    max_strain_step: largest strain increment of one step.
    gap_fraction: largest fraction of its room to the wall (gap - 0.2 hr) that a
      closing pair may use in one step.
    compression_fraction: implicit step: largest change of the overlap of an
      elastic contact (delta < delta_c) in one step, in units of delta_c
      (None: no such bound). Without it the step resolves the gaps but not the
      elastic contacts of low Gamma (Fn/Lc << 1): they chatter open, lose their
      tangential history and slide. Measured (benchmarks/README.md,
      constant_mu_rate_dependence; mu = 1, phi = 0.45, N = 60): at Gamma = 0.01
      the sliding fraction was 0.70 and eta 13.4 without the bound, 0.30 and
      20.9 with 0.1, and 0.18 and 23.3 at a fixed dt = 5e-5 (Gamma = 1: 0.20
      and 23.4-23.7 either way, at the same steps). Plastic contacts are not
      bounded by it.
    compression_force_fraction: the elastic-contact bound applies to contacts
      whose Fn exceeds this fraction of the mean contact force. At high Gamma
      the few elastic contacts are weak ones; bounding by all of them (0) gave
      5x the steps on the LF-DEM scene (N = 200, Gamma = 1: 5232 against 1039
      without the bound, eta unchanged within its noise); 0.2 gives 1055.
    accept_fraction, max_rejections: implicit step rejection (see the module).
    max_steps: cap on steps per advance() call (reported, never silent).
    step_tol: None (the bounds above), or the error-controlled implicit step:
      the defect of each step (Evaluation.info["step_error"]: how far the
      forces the step's velocities answer to are off the contact law and the
      squeeze resistance at the end of the step, summed without signs as a
      stress relative to the shear stress) is held at step_tol. It is first
      order in dt (log-log slope 0.6-1.6, 0.9-1.0 at Gamma 1;
      benchmarks/step_defect.py). A step
      whose defect exceeds ``error_reject_factor`` step_tol is solved again
      shorter. It replaces the compression bound; the strain, gap and wall
      bounds and the gap rejection stay. Each next step is
      dt (0.9 step_tol / defect), within [``min_factor``, ``max_factor``] of the
      last. Measured (benchmarks/step_convergence.py, N = 50, phi 0.45, five
      paired packings): the bias in eta falls in proportion to step_tol; 0.01
      brings it below 1 % for the Brizmer law at Gamma 0.01, 1 and 100
      (-0.3, -0.3, -0.7 %) at 2.4-3.7x the rules' steps, constant mu = 1 at
      Gamma 0.01 needs 0.003 (-0.35 %). Not the default yet: at Gamma >= 1 it
      costs more than twice the rules' steps for 1 % (docs/numerics.md).
    """

    dt_safety: float = 0.3
    max_strain_step: float = 2e-3
    gap_fraction: float = 0.5
    compression_fraction: float | None = 0.1
    compression_force_fraction: float = 0.2
    accept_fraction: float = 0.75
    max_rejections: int = 6
    max_steps: int = 2_000_000
    step_tol: float | None = None
    error_reject_factor: float = 2.0
    min_factor: float = 0.2
    max_factor: float = 2.0


class StepControl(NamedTuple):
    """Step bounds of one scene (closures; times in simulator units T).

    gap_bound(geom, v, gammadot, p) -> () time for the fastest closing listed
      pair to use gap_fraction of its room;
    explicit_step(ev, p, geom_all) -> () step of explicit Euler after the
      evaluation ev;
    implicit_step(state, p, geom_all) -> () step of the implicit scheme, from
      the previous step's velocities and rate;
    solve_implicit(evaluate, state, p, dt, geom_all) -> (Evaluation, dt,
      rejections, dt_next): the implicit solve with step rejection, and the
      step the error control proposes next (inf without it).
    """

    gap_bound: Callable
    explicit_step: Callable
    implicit_step: Callable
    solve_implicit: Callable


def make_step_control(settings: StepSettings, *, fixed_dt, contact: bool, friction: bool, lubrication: bool):
    """Step bounds for a scene with these physics flags; ``fixed_dt``: Scene.dt (strain) or None."""
    s = settings

    def gap_bound(geom, v, gammadot, p):
        """Every listed pair counts, not only those in range: an open pair must not
        jump across the asperity layer in one step."""
        du = v[geom.j, :3] - v[geom.i, :3]
        du = du.at[:, 0].add(gammadot * geom.r[:, 1])
        closing = -jnp.sum(du * geom.n, -1)
        # The floor lets a pair resting on the wall move at all; it is kept far
        # below the wall's scale (the wall force is 1e6 Lc at 1e-4 hr from it).
        # Without contacts there is no wall: the room is the gap itself down to
        # lubrication's floor xi = 1e-4 (below it the resistance is frozen, and
        # resolving the approach further buys nothing).
        if contact:
            room = jnp.maximum(geom.gap - 0.2 * p.hr, 1e-4 * p.hr)
        elif lubrication:
            room = jnp.maximum(geom.gap, 1e-4 * 0.5 * (geom.a_i + geom.a_j))
        else:  # free spheres (drag only): no force depends on the gaps
            return jnp.asarray(jnp.inf)
        near = (geom.i != geom.j) & (closing > 0)
        return jnp.min(jnp.where(near, s.gap_fraction * room / jnp.where(near, closing, 1.0), jnp.inf))

    def fixed(rate):
        return jnp.asarray(fixed_dt, float) / jnp.maximum(jnp.abs(rate), 1e-12)

    def explicit_step(ev, p, geom_all):
        """Explicit stability bound of the contact springs, and the gaps."""
        if fixed_dt is not None:
            return fixed(ev.gammadot)
        geom, cf = ev.geom, ev.contacts
        dt = jnp.minimum(s.max_strain_step / jnp.maximum(jnp.abs(ev.gammadot), 1e-12),
                         gap_bound(geom_all, ev.v, ev.gammadot, p))
        if contact:
            closed = cf.closed
            kn = _law.normal_stiffness(jnp.where(closed, cf.delta, 0.0), p.lc, p.delta_c, p.hr, p.nu)
            # kn m and kt m bound the stiff eigenvalues of M K (Euler: dt < 2/lambda).
            m_n, m_t = _cf.pair_mobilities(geom, p.hr, lubrication)
            lam = jnp.max(jnp.where(closed, kn * m_n, 0.0))
            if friction:
                kt = _law.tangential_stiffness(cf.fn, jnp.where(closed, cf.delta, 0.0))
                lam = jnp.maximum(lam, jnp.max(jnp.where(closed, kt * m_t, 0.0)))
            dt = jnp.minimum(dt, s.dt_safety / jnp.maximum(lam, 1e-300))
        return dt

    def implicit_step(state, p, geom):
        """The flow moves by at most max_strain_step, the fastest closing pair by
        gap_fraction of its room, and no load-bearing elastic contact compresses
        or opens by more than compression_fraction delta_c (the linearised spring
        is stable at any step; this bounds its error where friction needs it)."""
        g = state.rate
        if fixed_dt is not None:
            return fixed(g)
        dt = jnp.minimum(s.max_strain_step / jnp.maximum(jnp.abs(g), 1e-12), gap_bound(geom, state.v_guess, g, p))
        if s.step_tol is not None:
            return jnp.minimum(dt, state.dt_next)
        if contact and s.compression_fraction is not None:
            delta = p.hr - geom.gap
            closed = geom.mask & (delta > 0)
            w = jnp.abs(_cf.normal_velocity(geom, state.v_guess, g))
            # Elastic contacts: there Fn ~ delta^(3/2) is most curved and the
            # linearised spring overshoots, the contact chatters open and loses its
            # tangential history (stick). Only load-bearing ones count: at high
            # Gamma the few elastic contacts are the weak ones.
            fn = jnp.where(closed, _law.normal_force(jnp.where(closed, delta, 0.0), p.lc, p.delta_c, p.hr, p.nu), 0.0)
            mean_fn = jnp.sum(fn) / jnp.maximum(jnp.sum(closed), 1)
            elastic = closed & (delta < p.delta_c) & (w > 0) & (fn > s.compression_force_fraction * mean_fn)
            allow = s.compression_fraction * p.delta_c
            dt = jnp.minimum(dt, jnp.min(jnp.where(elastic, allow / jnp.where(w > 0, w, 1.0), jnp.inf)))
        return dt

    def solve_implicit(evaluate, state, p, dt, geom_all):
        """The implicit solve, rejected while its velocities close a pair by more than
        accept_fraction of its room (a contact network forming or releasing, very
        weak walls at large Gamma) or, with step_tol, while its error estimate exceeds
        error_reject_factor step_tol: then shrunk and solved again."""
        inf = jnp.asarray(jnp.inf)
        if fixed_dt is not None:
            return evaluate(state, p, dt, geom_all), dt, jnp.zeros((), jnp.int32), inf
        factor = s.accept_fraction / s.gap_fraction
        controlled = s.step_tol is not None and contact

        def error_ratio(ev):
            return ev.info["step_error"] / s.step_tol if controlled else jnp.zeros(())

        def cond(c):
            _, _, k, ok = c
            return ~ok & (k <= s.max_rejections)

        def body(c):
            ev, dt_, k, _ = c
            # gap_bound(ev) is the step that uses gap_fraction of the room at ev's velocities.
            bound = gap_bound(geom_all, ev.v, ev.gammadot, p)
            shrunk = jnp.minimum(bound, 0.5 * dt_)
            if controlled:
                gap_ok = dt_ <= factor * bound
                by_error = dt_ * jnp.maximum(s.min_factor, 0.9 / jnp.maximum(error_ratio(ev), 1e-300))
                shrunk = jnp.where(gap_ok, by_error, jnp.minimum(shrunk, by_error))
            dt_ = jnp.where(k == 0, dt_, shrunk)
            ev = evaluate(state, p, dt_, geom_all)
            ok = dt_ <= factor * gap_bound(geom_all, ev.v, ev.gammadot, p)
            if controlled:
                ok = ok & (error_ratio(ev) <= s.error_reject_factor)
            return ev, dt_, k + 1, ok

        blank = jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(lambda: evaluate(state, p, dt, geom_all)))
        ev, dt, k, _ = jax.lax.while_loop(cond, body, (blank, dt, jnp.zeros((), jnp.int32), jnp.zeros((), bool)))
        if controlled:
            ratio = error_ratio(ev)
            grow = jnp.clip(0.9 / jnp.maximum(ratio, 1e-300), s.min_factor, s.max_factor)
            dt_next = jnp.where(ratio > 0, dt * grow, dt * s.max_factor)
        else:
            dt_next = inf
        return ev, dt, k - 1, dt_next

    return StepControl(gap_bound, explicit_step, implicit_step, solve_implicit)
