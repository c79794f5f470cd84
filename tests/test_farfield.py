"""Tests of jaxsusp.farfield: FCM far field + lubrication/contact correction (issue 4).

References: exact two-sphere resistance (jaxsusp.lubrication.resistance_scalars,
Jeffrey & Onishi 1984); the FCM lattice result for one sphere per periodic cube
in shear, eta_S = 1 + 2.5 phi (1 - 0.858 phi + O(phi^(5/3))) (derived in
tests/test_fcm.py, C(0) = 0.3716, Nunan & Keller 1984 point-stresslet sum);
jaxsusp.fcm.mobility (rigidity by its own stresslet CG) as an independent
solution of the Schur-complement form (I + M R_corr) V = M b + V_shear.
"""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import farfield, fcm, hydrodynamics, lubrication, neighbours, packing, simulate
from jaxsusp import solve as _solve
from jaxsusp.scene import Scene

PAIR_BOX = 10.0


@pytest.fixture(scope="module")
def pair_solve():
    """Two unit spheres at gap ``gap`` along a generic direction d, box L = 10:
    forces (N, 6) and shear rate in, (V, S, info) out (one compilation)."""
    radii = jnp.ones(2)
    ff = farfield.far_field_model(np.ones(2), PAIR_BOX, fcm_tol=1e-3, gmres_tol=1e-8)
    hydro = hydrodynamics.near_field_model(radii, lubrication=True, gap_cutoff=0.5)
    d = jnp.array([0.6, 0.48, 0.64])
    d = d / jnp.linalg.norm(d)

    @jax.jit
    def run(gap, unit_force, gammadot):
        c = jnp.full(3, 0.5 * PAIR_BOX) + 0.123
        x = jnp.stack([c - 0.5 * (2 + gap) * d, c + 0.5 * (2 + gap) * d])
        geom = neighbours.pair_geometry(x / PAIR_BOX, radii, jnp.array([[0], [1]]), PAIR_BOX, 0.0, jnp.inf)
        geom = geom._replace(mask=geom.mask & (geom.gap < 0.5))
        nf = hydro.assemble(geom)
        precond = _solve.block_jacobi(hydro.diagonal_blocks(nf))
        forcing = unit_force * jnp.zeros((2, 6)).at[0, :3].set(d).at[1, :3].set(-d)
        forcing = forcing + gammadot * hydro.shear_forcing(nf)
        sol = ff.solve(x, 0.0, lambda v: hydro.apply(nf, v), precond, forcing, gammadot)
        return sol.velocity, sol.info

    return run, d


@pytest.mark.slow  # several FCM compilations: minutes on 2 cores
def test_squeeze_resistance_against_exact_two_sphere_value(pair_solve):
    """Total squeeze resistance (FCM + singular lubrication) vs exact X11A - X12A.

    The correction adds only the singular terms c1/xi + c2 ln(1/xi); FCM's own
    bounded pair resistance is not subtracted, so the total exceeds the exact
    value by an O(1) amount (measured ~ +2.6 in 6 pi eta a units at small xi):
    negligible against 1/(2 xi) near contact, 30-40 % at xi = 0.1-0.3 (the known
    limit of this route; see farfield.py), and only FCM beyond the cut-off."""
    run, d = pair_solve
    for gap in (1e-3, 1e-2, 0.1, 0.3, 0.5, 1.0):
        v, info = run(gap, 1.0, 0.0)
        assert bool(info.converged)
        # Sphere 1 pushed by +F d, sphere 2 by -F d: F = 6 pi eta a (X11A - X12A) U.
        value = 1.0 / (6 * math.pi * float(jnp.dot(v[0, :3], d)))
        ex = lubrication.resistance_scalars(jnp.asarray(gap), 1.0)
        exact = float(ex["XA11"] - ex["XA12"])
        assert float(jnp.dot(v[1, :3], d)) == pytest.approx(-float(jnp.dot(v[0, :3], d)), rel=1e-3)
        assert abs(value - exact) < 3.0, (gap, value, exact)  # the singular part is all there
        assert 0.85 < value / exact < 1.45, (gap, value, exact)
        if gap <= 1e-2 or gap >= 0.5:
            assert value / exact == pytest.approx(1.0, abs=0.1), (gap, value, exact)


@pytest.mark.slow  # several FCM compilations: minutes on 2 cores
def test_force_free_dilute_spheres_rotate_with_the_vorticity(pair_solve):
    """Force-free spheres L/2 apart in shear: Omega = -gammadot/2 e_z to O(phi)
    (V_rot = Omega - Omega_inf ~ 0); the pair is point-symmetric about its
    midpoint, so the stresslet-driven translations are opposite (they are
    O(S/(8 pi r^2)) ~ 0.03 here, physical) and the rotations equal."""
    run, _ = pair_solve
    v, info = run(0.5 * PAIR_BOX - 2.0, 0.0, 1.0)
    assert bool(info.converged)
    np.testing.assert_allclose(v[:, 3:], 0.0, atol=5e-3)
    # Symmetric to the grid error of fcm_tol = 1e-3 (the nodes are not symmetric).
    np.testing.assert_allclose(v[0, :3], -v[1, :3], atol=1e-4)
    np.testing.assert_allclose(v[0, 3:], v[1, 3:], atol=1e-4)


def test_dilute_viscosity_is_einstein_with_lattice_correction():
    """One sphere per cube L = 8 (phi = 8.2e-3): the coupled solve gives the FCM
    lattice result eta - 1 = 2.5 phi (1 - 0.858 phi), and V = 0 by symmetry."""
    box = 8.0
    ff = farfield.far_field_model(np.ones(1), box, fcm_tol=1e-4, gmres_tol=1e-10)
    drag = ff.drag
    x = jnp.array([[0.3, 0.2, 0.1]]) * box
    sol = jax.jit(lambda x: ff.solve(x, 0.0, lambda v: drag * v, lambda r: r / drag, jnp.zeros((1, 6)), 1.0))(x)
    phi = 4 * math.pi / 3 / box**3
    eta = 1.0 + float(fcm.stresslet_stress(sol.stresslets, box**3)[0, 1])
    assert (eta - 1) / (2.5 * phi) == pytest.approx(1 - 0.858 * phi, abs=2e-3)
    np.testing.assert_allclose(sol.velocity, 0.0, atol=1e-8)
    assert float(sol.info.residual) < 1e-9


SCENE = Scene(0.3, n_particles=20, mu=("constant", 0.5), reduced_shear_rate=1.0, far_field=True, seed=1)


@pytest.fixture(scope="module")
def rate_run():
    positions, _ = packing.random_packing(SCENE)
    sim = simulate.make_simulation(SCENE)
    state = sim.init(positions / SCENE.box_length)
    return sim, state, sim.evaluate(state, sim.params)


@pytest.mark.slow  # several FCM compilations: minutes on 2 cores
def test_coupled_solve_balances_forces_and_matches_fcm_mobility(rate_run):
    """Residual of the coupled solve, and an independent check: F_tot = b -
    R_corr V fed to fcm.mobility (its own stresslet CG) returns V and S."""
    sim, state, ev = rate_run
    assert bool(ev.info["converged"]) and float(ev.info["balance"]) < 1e-5
    assert int(ev.info["fft_round_trips"]) == int(ev.info["iterations"]) + 3  # one GMRES cycle
    L = sim.box_length
    radii = jnp.asarray(sim.radii)
    x = neighbours.to_cartesian(state.u, L, state.offset)
    geom = ev.geom
    hydro = hydrodynamics.near_field_model(radii, gap_cutoff=SCENE.lubrication_cutoff)
    nf = hydro.assemble(geom)
    drag = farfield.far_field_model(sim.radii, L).drag
    f_lub = -(hydro.apply(nf, ev.v) - drag * ev.v) + hydro.shear_forcing(nf)
    assert int(ev.info["n_contacts"]) == 0  # so the forcing is lubrication only
    solver = fcm.fcm_solver(L, radii_kinds=tuple(np.unique(sim.radii)), tol=1e-3, stresslet_tol=1e-9)
    res = solver.mobility(x, radii, f_lub[:, :3], f_lub[:, 3:], state.offset, fcm.simple_shear_gradient(1.0))
    v_check = jnp.concatenate([res.velocity - x @ fcm.simple_shear_gradient(1.0).T,
                               res.angular_velocity - hydrodynamics.OMEGA_HAT], axis=1)
    assert float(jnp.linalg.norm(v_check - ev.v) / jnp.linalg.norm(ev.v)) < 1e-4
    s_h = res.stresslet + hydro.stresslets(nf, ev.v, 1.0) - farfield.far_field_model(sim.radii, L).einstein
    assert 1.0 + float(jnp.sum(s_h[:, 0, 1])) / L**3 == pytest.approx(float(ev.obs["eta_hydro"]), rel=1e-4)


@pytest.mark.slow  # several FCM compilations: minutes on 2 cores
def test_far_field_raises_the_hydrodynamic_viscosity(rate_run):
    """Same configuration, phi = 0.3: far field on gives a higher eta_hydro than
    lubrication + drag alone, by a sensible amount (the far field adds the
    many-body dilute part, ~ 2.5 phi + O(phi^2) that drag alone misses in part)."""
    sim, state, ev = rate_run
    near = simulate.make_simulation(SCENE.replace(far_field=False))
    ev_near = near.evaluate(near.init(state.u), near.params)
    ratio = float(ev.obs["eta_hydro"]) / float(ev_near.obs["eta_hydro"])
    assert 1.02 < ratio < 1.6, ratio


@pytest.mark.slow  # several FCM compilations: minutes on 2 cores
def test_stress_control_reaches_the_imposed_stress_and_matches_rate_control(rate_run):
    """Stress control finds gammadot with eta gammadot = Sigma; rate control at
    that gammadot gives the same stress (linearity of the coupled solve); the
    jitted evaluate does not recompile for new params."""
    sim, state, _ = rate_run
    stress_scene = SCENE.replace(control="stress", reduced_shear_rate=None, reduced_stress=2.0)
    sim_s = simulate.make_simulation(stress_scene)
    ev = sim_s.evaluate(sim_s.init(state.u), sim_s.params)
    sigma = float(sim_s.params.stress)
    assert float(ev.obs["eta"] * ev.gammadot) == pytest.approx(sigma, rel=1e-6)
    assert float(ev.obs["reduced_stress"]) == pytest.approx(2.0, rel=1e-6)
    size = sim.evaluate._cache_size()
    p_rate = dataclasses.replace(sim.params, gammadot=ev.gammadot)
    ev_r = sim.evaluate(state, p_rate)
    assert sim.evaluate._cache_size() == size
    assert float(ev_r.obs["eta"] * ev_r.gammadot) == pytest.approx(sigma, rel=1e-4)
    np.testing.assert_allclose(ev_r.v, ev.v, rtol=0, atol=1e-4 * float(jnp.max(jnp.abs(ev.v))))


def test_bad_input_raises():
    with pytest.raises(ValueError, match="radii"):
        farfield.far_field_model(np.array([1.0, -1.0]), 10.0)
    with pytest.raises(ValueError, match="gmres_tol"):
        farfield.far_field_model(np.ones(2), 10.0, gmres_tol=0.0)
