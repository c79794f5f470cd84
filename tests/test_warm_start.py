"""The implicit step's warm start: the last velocity solution extrapolated by its
trend over the last step (SimState.dv_dt, SimState.dt_last)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import runner as _runner
from jaxsusp.neighbours import advance_until
from jaxsusp.packing import random_packing
from jaxsusp.scene import Scene
from jaxsusp.simulate import make_simulation


@pytest.fixture(scope="module")
def sheared():
    """Constant mu = 0.5, phi 0.45, N = 30, Gamma 1, after 0.1 strain (rules' step, with
    the consistent step's options: the error control would resolve the overlaps that
    sim.init(st.u) below makes across the box's boundary, offset reset, in thousands
    of steps)."""
    scene = Scene(phi=0.45, n_particles=30, mu=("constant", 0.5), reduced_shear_rate=1.0, seed=1002,
                  step_tol="rules")
    x, _ = random_packing(scene)
    sim = make_simulation(scene, cg_tol=1e-10)
    _, st, _ = advance_until(sim, sim.init(x / scene.box_length), sim.params, 0.1)
    return sim, st


def test_fresh_state_has_no_trend(sheared):
    sim, st = sheared
    fresh = sim.init(st.u)
    assert float(fresh.dt_last) == 0 and not np.any(np.asarray(fresh.dv_dt))
    # After the first solve there is one solution, still no trend.
    one, stats = sim.advance(fresh, sim.params, 1e-7)
    assert int(stats.steps) == 1
    assert not np.any(np.asarray(one.dv_dt)) and float(one.dt_last) > 0


def test_trend_is_the_change_over_the_last_step(sheared):
    sim, st = sheared
    nxt, stats = sim.advance(st, sim.params, float(st.strain) + 1e-4)  # shorter than one step
    assert int(stats.steps) == 1
    dt = float(nxt.time - st.time)
    assert float(nxt.dt_last) == pytest.approx(dt, rel=1e-12)
    np.testing.assert_allclose(np.asarray(nxt.dv_dt), np.asarray((nxt.v_guess - st.v_guess) / dt), rtol=1e-10,
                               atol=1e-12 * float(jnp.max(jnp.abs(nxt.dv_dt))))


def test_extrapolated_guess_is_closer_to_the_solution():
    """Where the velocities change smoothly from step to step (no friction, contacts
    persisting: docs/numerics.md "Successive steps alternated at the step cap") the
    extrapolation is a first-order better guess than the last solution. (With friction
    in a box this small, contacts opening and sliding make it worse in some steps.)"""
    scene = Scene(phi=0.45, n_particles=30, mu=("constant", 0.0), reduced_shear_rate=1.0, seed=1002)
    x, _ = random_packing(scene)
    sim = make_simulation(scene, cg_tol=1e-10)
    _, st, _ = advance_until(sim, sim.init(x / scene.box_length), sim.params, 0.1)
    errors = []
    for _ in range(6):
        nxt, _ = sim.advance(st, sim.params, float(st.strain) + 2e-3)
        dt = float(nxt.time - st.time)
        guess = st.v_guess + min(dt, float(st.dt_last)) * st.dv_dt
        scale = float(jnp.linalg.norm(nxt.v_guess))
        errors.append((float(jnp.linalg.norm(guess - nxt.v_guess)) / scale,
                       float(jnp.linalg.norm(st.v_guess - nxt.v_guess)) / scale))
        st = nxt
    extrapolated, previous = np.median(np.array(errors), axis=0)
    assert extrapolated < 0.3 * previous, errors


def test_trend_survives_a_checkpoint(sheared):
    sim, st = sheared
    arrays, attrs = _runner.state_to_arrays(st)
    back = _runner.state_from_arrays(sim, arrays, attrs)
    np.testing.assert_array_equal(np.asarray(back.dv_dt), np.asarray(st.dv_dt))
    assert float(back.dt_last) == float(st.dt_last) > 0
    # A checkpoint written before the fields existed resumes without a trend.
    for name in ("dv_dt", "dt_last"):
        arrays.pop(name)
    old = _runner.state_from_arrays(sim, arrays, attrs)
    assert float(old.dt_last) == 0 and not np.any(np.asarray(old.dv_dt))
    again, _ = sim.advance(old, sim.params, float(st.strain) + 1e-3)
    assert bool(jnp.all(jnp.isfinite(again.u)))
