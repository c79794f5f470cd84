"""Time integrators as step functions of :func:`jaxsusp.chunk.advance_to`.

The state (fractional positions u, tangential springs Y, strain) moves as

    du/dt = B(s)^-1 V,   dY/dt = u_t (contact-point slip velocity),   dgamma/dt = gammadot,

V from the velocity solve (jaxsusp.velocity); docs/numerics.md "Time integration".

- :func:`euler_step`: one fixed step, explicit (step bounded by the contact
  stiffness) or implicit (contact springs linearised over the step, stable at
  any stiffness, with step rejection); jaxsusp.step_control sizes it.
- :func:`adaptive_step`: one sub-chunk of diffrax Tsit5 with a PID controller
  (rtol, atol of the Scene). The spring ODE keeps a sliding spring on the
  Coulomb cone (eq 2.9), dY/dt = u_t - [sliding and u_t . Y > 0] (u_t . Yhat) Yhat,
  and time averages are integrated as extra ODE components. Sub-chunks are short
  enough for the neighbour list's skin; between them the box is folded, the list
  updated and the springs carried by pair key and cut back to the Coulomb limit
  (a spring that opens and recloses inside one sub-chunk keeps its elongation
  until the next boundary; sub-chunks are ~0.01 strain). The reference of the
  fixed-step scheme's error against run time (benchmarks/).

Both take ``commit(state, u, offset, strain, time, y, v, rate, s_guess, dt_next=None)``, the
Lees-Edwards fold + neighbour update of jaxsusp.simulate.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import contact_forces as _cf
from . import neighbours as _nb
from .chunk import StepReport
from .observables import Accumulator

__all__ = ["euler_step", "adaptive_step"]


def _finite(state, ev, with_springs: bool = True):
    ok = jnp.all(jnp.isfinite(state.u)) & jnp.isfinite(ev.obs["eta"])
    return ok & jnp.all(jnp.isfinite(state.y)) if with_springs else ok


def _report(ev, steps, rejected, finite):
    i = ev.info
    return StepReport(steps, rejected, i["iterations"], i["residual"], i["converged"], i["min_gap_over_hr"], finite)


def euler_step(*, evaluate, geometry, control, commit, box_length: float, implicit: bool, friction: bool):
    """Build step(state, p, strain_end, acc) -> (state, acc, StepReport): one step of
    linearised backward Euler (``implicit``) or explicit Euler.

    evaluate, geometry: jaxsusp.velocity.make_evaluate; control: a
    jaxsusp.step_control.StepControl.
    """
    L = box_length

    def step(state, p, strain_end, acc):
        remaining = jnp.abs(strain_end - state.strain)
        geom_all = geometry(state)
        rejected = jnp.zeros((), jnp.int32)
        if implicit:
            g = jnp.maximum(jnp.abs(state.rate), 1e-12)
            dt = jnp.minimum(control.implicit_step(state, p, geom_all), remaining / g)
            # Warm start: the last solution extrapolated by its trend over the last
            # step, no further than the last step's length (docs/numerics.md,
            # "Warm start"). Only the solve sees it; the bounds use the last solution.
            guess = dataclasses.replace(state, v_guess=state.v_guess + jnp.minimum(dt, state.dt_last) * state.dv_dt)
            # Under stress control the rate found may differ from the estimate:
            # the last step of a chunk may then overshoot strain_end slightly.
            ev, dt, rejected, dt_next = control.solve_implicit(evaluate, guess, p, dt, geom_all)
        else:
            ev = evaluate(state, p, listed=geom_all)
            dt_next = None
            dt = control.explicit_step(ev, p, geom_all)
            g = jnp.maximum(jnp.abs(ev.gammadot), 1e-12)
            dt = jnp.minimum(dt, remaining / g)
        if friction:
            u_t = _cf.contact_velocity(ev.geom, ev.v, ev.gammadot)
            y_new = _nb.to_slots(ev.slots, jnp.where(ev.contacts.closed[:, None], ev.contacts.y + u_t * dt, 0.0),
                                 state.y.shape[0])
        else:
            y_new = state.y
        binv = jnp.linalg.inv(_nb.box_matrix(L, state.offset))
        u = state.u + dt * ev.v[:, :3] @ binv.T
        dgamma = ev.gammadot * dt
        new = commit(state, u, state.offset + dgamma, state.strain + dgamma, state.time + dt, y_new, ev.v,
                     ev.gammadot, ev.s_guess, dt_next)
        acc = acc.add(ev, jnp.abs(ev.gammadot) * dt)
        return new, acc, _report(ev, jnp.ones((), jnp.int32), rejected, _finite(new, ev))

    return step


def adaptive_step(*, evaluate, commit, box_length: float, friction: bool, chunk_strain: float, rtol: float,
                  atol: float, max_steps: int):
    """Build step(state, p, strain_end, acc) -> (state, acc, StepReport): one sub-chunk of
    at most ``chunk_strain`` with diffrax Tsit5 (module docstring)."""
    import diffrax  # only here: its import costs ~1.4 s of start-up that other integrators skip

    L = box_length
    solver = diffrax.Tsit5()
    controller = diffrax.PIDController(rtol=rtol, atol=atol)
    per_chunk_steps = max(int(max_steps // 100), 1000)

    def vector_field(t, z, args):
        state0, p = args
        offset = state0.offset + (z["strain"] - state0.strain)
        st = dataclasses.replace(state0, u=jnp.mod(z["u"], 1.0), offset=offset, y=z["y"])
        ev = evaluate(st, p)
        binv = jnp.linalg.inv(_nb.box_matrix(L, offset))
        du = ev.v[:, :3] @ binv.T
        if friction:
            cf = ev.contacts
            u_t = _cf.contact_velocity(ev.geom, ev.v, ev.gammadot)
            sq = jnp.sum(cf.y**2, -1)
            nz = sq > 0
            yhat = jnp.where(nz[:, None], cf.y / jnp.sqrt(jnp.where(nz, sq, 1.0))[:, None], 0.0)
            radial = jnp.sum(u_t * yhat, -1)
            outward = cf.sliding & (radial > 0)
            dy = u_t - jnp.where(outward, radial, 0.0)[:, None] * yhat
            dy = _nb.to_slots(ev.slots, jnp.where(cf.closed[:, None], dy, 0.0), z["y"].shape[0])
        else:
            dy = jnp.zeros_like(z["y"])
        dacc = Accumulator.zero().add(ev, jnp.abs(ev.gammadot))
        return {"u": du, "y": dy, "strain": ev.gammadot, "acc": dacc}

    term = diffrax.ODETerm(vector_field)

    def step(state, p, strain_end, acc):
        ev0 = evaluate(state, p)
        g0 = jnp.maximum(jnp.abs(ev0.gammadot), 1e-12)
        dgam = jnp.minimum(chunk_strain, jnp.abs(strain_end - state.strain))
        t0, t1 = state.time, state.time + dgam / g0
        z0 = {"u": state.u, "y": state.y, "strain": state.strain, "acc": Accumulator.zero()}
        sol = diffrax.diffeqsolve(term, solver, t0, t1, dt0=None, y0=z0, args=(state, p),
                                  stepsize_controller=controller, saveat=diffrax.SaveAt(t1=True),
                                  max_steps=per_chunk_steps, throw=False)
        z = jax.tree_util.tree_map(lambda a: a[-1], sol.ys)
        new = commit(state, z["u"], state.offset + (z["strain"] - state.strain), z["strain"], t1, z["y"], ev0.v,
                     ev0.gammadot, ev0.s_guess)
        # Cut the springs back to the Coulomb limit of the new configuration.
        ev1 = evaluate(new, p)
        if friction:
            y_cut = jnp.where(ev1.contacts.closed[:, None], ev1.contacts.y, 0.0)
            new = dataclasses.replace(new, y=_nb.to_slots(ev1.slots, y_cut, new.y.shape[0]))
        acc = jax.tree_util.tree_map(jnp.add, acc, z["acc"])
        acc = dataclasses.replace(acc, overflow=acc.overflow + ev1.info["range_overflow"].astype(acc.overflow.dtype))
        ok = sol.result == diffrax.RESULTS.successful
        finite = ok & _finite(new, ev1, with_springs=False)
        steps = sol.stats["num_accepted_steps"].astype(jnp.int32)
        rejected = sol.stats["num_rejected_steps"].astype(jnp.int32)
        return new, acc, _report(ev1, steps, rejected, finite)

    return step
