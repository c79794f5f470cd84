"""Adaptive time integration with diffrax (the fixed-step scheme lives in simulate.py).

The state (fractional positions u, tangential springs Y, strain) is an ODE in
time between neighbour-list updates:

    du/dt = B(s)^-1 V,   dY/dt = u_t - [sliding and u_t . Y > 0] (u_t . Yhat) Yhat,
    dgamma/dt = gammadot,

V from the velocity solve, u_t the tangential relative velocity of the contact
points. The second term keeps a sliding spring on the Coulomb cone (eq 2.9)
instead of cutting it back after each step. Time averages of the observables are
integrated as extra ODE components, so they are as accurate as the solution.

The integration runs in chunks of strain short enough that the neighbour list
(skin) stays valid; between chunks the box is folded, the list updated, the
springs are carried by pair key and cut back to the Coulomb limit. A spring
that opens and recloses inside one chunk keeps its elongation until the next
chunk boundary (documented approximation; chunks are ~0.01 strain).

Tsit5 with a PID step-size controller (rtol, atol of the Scene); step counts and
rejections are reported. This is the reference for the fixed-step scheme's
error against run time (benchmarks/).
"""
from __future__ import annotations

import dataclasses

import diffrax
import jax
import jax.numpy as jnp

from . import contact_forces as _cf
from . import neighbours as _nb

__all__ = ["make_adaptive_advance"]


def make_adaptive_advance(*, evaluate, commit, accumulate, averages, zero_acc, direction, box_length, has_friction, chunk_strain, rtol, atol, max_steps):
    """Build advance(state, params, strain_end) -> (state, ChunkStats) with diffrax.

    Arguments are closures and constants of :func:`jaxsusp.simulate.make_simulation`.
    """
    from .simulate import ChunkStats  # circular at import time only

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
        if has_friction:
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
        dacc = accumulate(zero_acc(), ev, jnp.abs(ev.gammadot))
        return {"u": du, "y": dy, "strain": ev.gammadot, "acc": dacc}

    term = diffrax.ODETerm(vector_field)

    def chunk(state, p, strain_stop):
        ev0 = evaluate(state, p)
        g0 = jnp.maximum(jnp.abs(ev0.gammadot), 1e-12)
        dgam = jnp.minimum(chunk_strain, direction(p) * (strain_stop - state.strain))
        t0, t1 = state.time, state.time + dgam / g0
        z0 = {"u": state.u, "y": state.y, "strain": state.strain, "acc": zero_acc()}
        sol = diffrax.diffeqsolve(
            term,
            solver,
            t0,
            t1,
            dt0=None,
            y0=z0,
            args=(state, p),
            stepsize_controller=controller,
            saveat=diffrax.SaveAt(t1=True),
            max_steps=per_chunk_steps,
            throw=False,
        )
        z = jax.tree_util.tree_map(lambda a: a[-1], sol.ys)
        new = commit(state, z["u"], state.offset + (z["strain"] - state.strain), z["strain"], t1, z["y"], ev0.v, ev0.gammadot,
                     ev0.s_guess)
        # Cut the springs back to the Coulomb limit of the new configuration.
        ev1 = evaluate(new, p)
        if has_friction:
            y_cut = jnp.where(ev1.contacts.closed[:, None], ev1.contacts.y, 0.0)
            new = dataclasses.replace(new, y=_nb.to_slots(ev1.slots, y_cut, new.y.shape[0]))
        ok = sol.result == diffrax.RESULTS.successful
        steps = sol.stats["num_accepted_steps"].astype(jnp.int32)
        rejected = sol.stats["num_rejected_steps"].astype(jnp.int32)
        return new, z["acc"], steps, rejected, ok, ev1

    def advance(state, p, strain_end):
        sgn = direction(p)

        def cond(c):
            st, k, *_ = c
            return (sgn * (strain_end - st.strain) > 1e-12) & (k < 100_000)

        def body(c):
            st, k, acc, steps, rej, it, res, conv, gmin, fin = c
            st2, dacc, ns, nr, ok, ev = chunk(st, p, strain_end)
            acc = jax.tree_util.tree_map(jnp.add, acc, dacc)
            acc["_overflow"] = acc["_overflow"] + ev.info["range_overflow"].astype(acc["_overflow"].dtype)
            fin = fin & ok & jnp.all(jnp.isfinite(st2.u)) & jnp.isfinite(ev.obs["eta"])
            return (
                st2,
                k + 1,
                acc,
                steps + ns,
                rej + nr,
                jnp.maximum(it, ev.info["iterations"]),
                jnp.maximum(res, ev.info["residual"]),
                conv & ev.info["converged"],
                jnp.minimum(gmin, ev.info["min_gap_over_hr"]),
                fin,
            )

        zi = jnp.zeros((), jnp.int32)
        init = (state, zi, zero_acc(), zi, zi, zi, jnp.zeros(()), jnp.ones((), bool), jnp.asarray(jnp.inf), jnp.ones((), bool))
        st, k, acc, steps, rej, it, res, conv, gmin, fin = jax.lax.while_loop(cond, body, init)
        overflow = (st.nbrs.did_buffer_overflow != 0) | (acc["_overflow"] > 0)
        # Stage evaluations are integrated, not counted: 1 if any solve went direct.
        direct = (acc["_direct"] > 0).astype(jnp.int32)
        return st, ChunkStats(averages(acc), steps, rej, it, res, conv, gmin, overflow, fin, direct)

    return advance
