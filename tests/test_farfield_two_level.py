"""The far field's two-level preconditioner and derivatives through a far-field step.

Apart from tests/test_farfield.py so that pytest-xdist (--dist loadfile) runs
these on the other worker.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import farfield, neighbours, packing, simulate
from jaxsusp import solve as _solve
from test_farfield import SCENE


def test_two_level_preconditioner_leaves_the_solution_unchanged():
    """The coarse-grid preconditioner (default) and the near-field one alone solve
    the same coupled problem: velocities and stresslets agree to the GMRES
    tolerance, with fewer fine-grid round trips; the coarse work is reported."""
    positions, _ = packing.random_packing(SCENE)
    sim = simulate.make_simulation(SCENE)
    state = sim.init(positions / SCENE.box_length)
    L = sim.box_length
    # The listed pairs masked to the lubrication range, as the scene's evaluation sees them.
    geom = neighbours.pair_geometry(state.u, sim.radii, neighbours.pairs(state.nbrs), L, state.offset, jnp.inf)
    geom = geom._replace(mask=geom.mask & (geom.gap < SCENE.resolved_lubrication_cutoff * 0.5 * (geom.a_i + geom.a_j)))
    x = neighbours.to_cartesian(state.u, L, state.offset)
    solutions = {}
    for coarse in ("auto", None):
        model = farfield.far_field_model(sim.radii, L, gap_cutoff=SCENE.resolved_lubrication_cutoff,
                                         coarse_grid=coarse)
        hydro = model.near_field

        @jax.jit  # one program per preconditioner: op by op, the GMRES loops took a minute
        def coupled(geom, x, offset):
            nf = hydro.assemble(geom)
            return model.solve(x, offset, lambda v: hydro.apply(nf, v),
                               _solve.block_jacobi(hydro.diagonal_blocks(nf)), hydro.shear_forcing(nf), 1.0)

        sol = coupled(geom, x, state.offset)
        assert bool(sol.info.converged)
        solutions[coarse] = sol
    two, one = solutions["auto"], solutions[None]
    assert float(jnp.linalg.norm(two.velocity - one.velocity) / jnp.linalg.norm(one.velocity)) < 2e-5
    assert float(jnp.linalg.norm(two.stresslets - one.stresslets) / jnp.linalg.norm(one.stresslets)) < 2e-5
    assert int(two.info.iterations) < int(one.info.iterations) // 2
    assert int(two.info.coarse_round_trips) > 0 and int(one.info.coarse_round_trips) == 0


@pytest.mark.slow  # about 60 s on 2 cores (the jvp compiles the coupled solve); keeps the default suite near 15 min
def test_forward_derivative_through_a_far_field_step_matches_finite_differences():
    """d eta / d(positions) along one direction, of the implicit step's coupled
    solve (FCM windows, correction, contact springs, two-level GMRES), by jvp
    against central differences (tight solver tolerance, so the difference
    quotient is not solver noise)."""
    sim = simulate.make_simulation(SCENE, cg_tol=1e-11)
    positions, _ = packing.random_packing(SCENE)
    state = sim.init(positions / SCENE.box_length)
    direction = jnp.asarray(np.random.default_rng(3).normal(size=state.u.shape)) * 1e-2 / SCENE.box_length

    def eta(t):
        ev = sim.evaluate(dataclasses.replace(state, u=state.u + t * direction), sim.params, dt=1e-3)
        return ev.obs["eta"]

    eta0, tangent = jax.jvp(eta, (jnp.asarray(0.0),), (jnp.asarray(1.0),))
    h = 1e-3
    fd = (eta(h) - eta(-h)) / (2 * h)
    assert np.isfinite(float(tangent)) and abs(float(tangent)) > 1e-6 * float(eta0)
    assert float(tangent) == pytest.approx(float(fd), rel=1e-4, abs=1e-7)
