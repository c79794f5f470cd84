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


def _coupled_solutions(variants):
    """The coupled solve of one SCENE configuration with far_field_model(**kw) for
    each (name, kw) of ``variants``: {name: CoupledSolution}."""
    positions, _ = packing.random_packing(SCENE)
    sim = simulate.make_simulation(SCENE)
    state = sim.init(positions / SCENE.box_length)
    L = sim.box_length
    # The listed pairs masked to the lubrication range, as the scene's evaluation sees them.
    geom = neighbours.pair_geometry(state.u, sim.radii, neighbours.pairs(state.nbrs), L, state.offset, jnp.inf)
    geom = geom._replace(mask=geom.mask & (geom.gap < SCENE.resolved_lubrication_cutoff * 0.5 * (geom.a_i + geom.a_j)))
    x = neighbours.to_cartesian(state.u, L, state.offset)
    solutions = {}
    for name, kw in variants:
        model = farfield.far_field_model(sim.radii, L, gap_cutoff=SCENE.resolved_lubrication_cutoff, **kw)
        hydro = model.near_field

        @jax.jit  # one program per preconditioner: op by op, the GMRES loops took a minute
        def coupled(geom, x, offset):
            nf = hydro.assemble(geom)
            return model.solve(x, offset, lambda v: hydro.apply(nf, v),
                               _solve.block_jacobi(hydro.diagonal_blocks(nf)), hydro.shear_forcing(nf), 1.0)

        sol = coupled(geom, x, state.offset)
        assert bool(sol.info.converged)
        solutions[name] = sol
    return solutions


def _rel(a, b):
    return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))


def test_two_level_preconditioner_leaves_the_solution_unchanged():
    """The coarse-grid preconditioner (default) and the near-field one alone solve
    the same coupled problem: velocities and stresslets agree to the GMRES
    tolerance, with fewer fine-grid round trips; the coarse work is reported."""
    solutions = _coupled_solutions([("auto", dict(coarse_grid="auto")), (None, dict(coarse_grid=None))])
    two, one = solutions["auto"], solutions[None]
    assert float(jnp.linalg.norm(two.velocity - one.velocity) / jnp.linalg.norm(one.velocity)) < 2e-5
    assert float(jnp.linalg.norm(two.stresslets - one.stresslets) / jnp.linalg.norm(one.stresslets)) < 2e-5
    assert int(two.info.iterations) < int(one.info.iterations) // 2
    assert int(two.info.coarse_round_trips) > 0 and int(one.info.coarse_round_trips) == 0


def test_grid_precision_leaves_the_coupled_solution_unchanged():
    """The coarse grid in float32 (the default: it only preconditions) gives the
    float64 coarse grid's solution to the GMRES tolerance in as many iterations;
    the fine grid in float32 (grid_precision) moves it by single-precision
    round-off, far below FCM's own 1e-3, and not at all-zero (it is computed)."""
    solutions = _coupled_solutions([
        ("double", dict(coarse_precision="float64")),
        ("coarse single", {}),
        ("all single", dict(grid_precision="float32")),
        ("tight", dict(coarse_precision="float64", gmres_tol=1e-11)),
    ])
    ref, tight = solutions["double"], solutions["tight"]
    for name in ("coarse single", "all single"):
        sol = solutions[name]
        assert int(sol.info.iterations) == int(ref.info.iterations), name
        # Each within the GMRES tolerance of the tightly converged solution.
        assert _rel(sol.velocity, tight.velocity) < 2e-5, name
        assert _rel(sol.stresslets, tight.stresslets) < 2e-5, name
    assert _rel(ref.velocity, tight.velocity) < 2e-5
    assert 1e-12 < _rel(solutions["all single"].velocity, ref.velocity)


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
