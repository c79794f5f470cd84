"""Tests of jaxsusp.farfield: FCM far field + lubrication/contact correction
(docs/physics.md, "Far field (FCM)"; docs/numerics.md, "Far field: GMRES").

References: exact two-sphere resistance (jaxsusp.lubrication.resistance_scalars,
Jeffrey & Onishi 1984); the FCM lattice result for one sphere per periodic cube
in shear, eta_S = 1 + 2.5 phi (1 - 0.858 phi + O(phi^(5/3))) (derived in
tests/test_fcm.py, C(0) = 0.3716, Nunan & Keller 1984 point-stresslet sum);
jaxsusp.fcm.mobility (rigidity by its own stresslet CG) as an independent
solution of the Schur-complement form (I + M R_corr) V = M b + V_shear.
"""
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import farfield, fcm, fcm_pair, hydrodynamics, lubrication, neighbours, packing, simulate
from jaxsusp import solve as _solve
from jaxsusp.scene import Scene
from jaxsusp.hydrodynamics import E_HAT

PAIR_BOX = 10.0
PAIR_DIR = np.array([0.6, 0.48, 0.64]) / np.linalg.norm([0.6, 0.48, 0.64])


@functools.lru_cache(maxsize=None)
def _pair_run(cutoff, correction=True):
    """Two unit spheres at scaled gap ``gap`` along a generic direction d, box
    L = 10, FCM + the scene correction (far_field_model(...).near_field) with the
    lubrication cut-off ``cutoff`` (or FCM alone): forcing (2, 6) and shear
    rate in, (V, info) out (one compilation each)."""
    radii = jnp.ones(2)
    ff = farfield.far_field_model(np.ones(2), PAIR_BOX, fcm_tol=1e-3, gmres_tol=1e-8, gap_cutoff=cutoff)
    hydro = ff.near_field
    d = jnp.asarray(PAIR_DIR)

    @jax.jit
    def run(gap, forcing, gammadot):
        c = jnp.full(3, 0.5 * PAIR_BOX) + 0.123
        x = jnp.stack([c - 0.5 * (2 + gap) * d, c + 0.5 * (2 + gap) * d])
        if not correction:
            drag = ff.drag
            sol = ff.solve(x, 0.0, lambda v: drag * v, lambda r: r / drag, forcing, gammadot)
            return sol.velocity, sol.info
        geom = neighbours.pair_geometry(x / PAIR_BOX, radii, jnp.array([[0], [1]]), PAIR_BOX, 0.0, jnp.inf)
        geom = geom._replace(mask=geom.mask & (geom.gap < cutoff))
        nf = hydro.assemble(geom)
        precond = _solve.block_jacobi(hydro.diagonal_blocks(nf))
        sol = ff.solve(x, 0.0, lambda v: hydro.apply(nf, v), precond, forcing + gammadot * hydro.shear_forcing(nf),
                       gammadot)
        return sol.velocity, sol.info

    return run


@pytest.fixture(scope="module")
def pair_solve():
    run = _pair_run(0.5)
    d = jnp.asarray(PAIR_DIR)
    return (lambda gap, unit_force, gammadot: run(
        gap, unit_force * jnp.zeros((2, 6)).at[0, :3].set(d).at[1, :3].set(-d), gammadot)), d


def _squeeze_error(run, gap):
    """FCM + correction squeeze resistance over the exact X11A - X12A, minus 1."""
    d = jnp.asarray(PAIR_DIR)
    v, info = run(gap, jnp.zeros((2, 6)).at[0, :3].set(d).at[1, :3].set(-d), 0.0)
    assert bool(info.converged)
    assert float(jnp.dot(v[1, :3], d)) == pytest.approx(-float(jnp.dot(v[0, :3], d)), rel=1e-3)
    # Sphere 1 pushed by +F d, sphere 2 by -F d: F = 6 pi eta a (X11A - X12A) U.
    value = 1.0 / (6 * math.pi * float(jnp.dot(v[0, :3], d)))
    ex = lubrication.resistance_scalars(jnp.asarray(gap), 1.0)
    return value / float(ex["XA11"] - ex["XA12"]) - 1.0


def test_squeeze_resistance_against_exact_two_sphere_value():
    """Total squeeze resistance (FCM + correction R_exact - R_FCM) vs the exact
    X11A - X12A, gaps 1e-3 to 1 (before this correction, with the singular terms
    alone: +5 % at xi = 1e-2, +30 % at 0.1, +39 % at 0.2, +35 % at 0.3).
    Full correction below the taper: exact to the FCM grid and images (< 0.6 %
    measured -0.01 % at 1e-3, -0.3 % at 0.2). In the taper and beyond the
    cut-off the pair is partly or wholly FCM's, whose own squeeze resistance is
    8.5 % low at xi = 0.5 and 1.7 % at xi = 1 (unbounded): with the scene's
    default cut-off 0.5 the error reaches -9 % at xi = 0.4-0.5, with cut-off 1
    it stays under 1 % to xi = 0.5 and 2.5 % to xi = 1 (L = 10 images included)."""
    run = _pair_run(0.5)
    for gap in (1e-3, 1e-2, 0.1, 0.2):
        assert abs(_squeeze_error(run, gap)) < 6e-3, gap
    for gap in (0.3, 0.4, 0.5, 1.0):
        assert abs(_squeeze_error(run, gap)) < 0.1, gap
    run = _pair_run(1.0)
    for gap in (1e-3, 1e-2, 0.1, 0.3, 0.5):
        assert abs(_squeeze_error(run, gap)) < 1e-2, gap
    for gap in (0.7, 1.0):
        assert abs(_squeeze_error(run, gap)) < 3e-2, gap


def _fcm_unbounded_rigid_mobility(gap):
    """FCM's own rigid pair mobility (F, T) -> (U, Omega) in unbounded fluid (12, 12)."""
    m = fcm_pair.pair_grand_mobility((2.0 + gap) * PAIR_DIR, 1.0, 1.0)
    v = np.r_[0:6, 11:17]
    e = np.r_[6:11, 17:22]
    return m[np.ix_(v, v)] - m[np.ix_(v, e)] @ np.linalg.solve(m[np.ix_(e, e)], m[np.ix_(e, v)])


def test_shear_and_rotation_modes_against_exact_two_sphere_mobility():
    """Opposite forces across and along the line of centres, equal and opposite
    torques (the Y^A, Y^B, Y^C and X^C combinations): FCM + correction against
    the exact two-sphere mobility (inverse of the exact 12 x 12 resistance,
    lubrication.resistance_scalars). The periodic images of L = 10 (1-3 % here,
    scaling as L^-3) are put into the reference as a resistance: FCM's own
    periodic rigid pair resistance (FCM alone on the grid, inverted) minus its
    unbounded one (fcm_pair), added to the exact resistance. Singular terms
    alone (before): 4-17 % (against the plain exact mobility). This checks the
    wiring (total = periodic FCM + R_exact - R_FCM_unbounded, with fcm_pair's
    FCM pair consistent with the grid); the squeeze test above is the direct
    comparison with the exact values."""
    run, fcm_only = _pair_run(1.0), _pair_run(1.0, correction=False)
    d = PAIR_DIR
    e1 = np.cross(d, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    patterns = {"squeeze": np.r_[d, 0, 0, 0, -d, 0, 0, 0], "shear": np.r_[e1, 0, 0, 0, -e1, 0, 0, 0],
                "rotate_same": np.r_[0, 0, 0, e1, 0, 0, 0, e1], "rotate_opposite": np.r_[0, 0, 0, e1, 0, 0, 0, -e1],
                "twist": np.r_[0, 0, 0, d, 0, 0, 0, -d]}
    for gap in (1e-3, 0.05, 0.3, 0.7):
        ex = lubrication.resistance_scalars(jnp.asarray([gap]), 1.0)
        r_exact = np.asarray(lubrication.assemble_blocks(jnp.asarray(d)[None], jnp.ones(1), jnp.ones(1), ex, ex).fu[0])
        # FCM alone, periodic (12 unit forcings) and unbounded: image resistance
        m_periodic = np.stack([np.asarray(fcm_only(gap, jnp.asarray(c.reshape(2, 6)), 0.0)[0]).ravel()
                               for c in np.eye(12)], axis=1)
        images = np.linalg.inv(0.5 * (m_periodic + m_periodic.T)) - np.linalg.inv(_fcm_unbounded_rigid_mobility(gap))
        for name, p in patterns.items():
            v, info = run(gap, jnp.asarray(p.reshape(2, 6)), 0.0)
            assert bool(info.converged)
            reference = np.linalg.solve(r_exact + images, p)
            err = np.linalg.norm(np.asarray(v).ravel() - reference) / np.linalg.norm(reference)
            # below the taper: identical up to solver and grid tolerances; at 0.7 the taper
            assert err < (1e-4 if gap < 0.5 else 2e-2), (gap, name, err)


def test_correction_is_exact_minus_fcm_pair_resistance():
    """Isolated pair in unbounded fluid, bidisperse (lam = 0.5, 1, 2): FCM's own
    grand resistance (fcm_pair) + the tabulated, interpolated correction blocks
    = the exact two-sphere blocks below the taper (all of fu, fe, su, se), and
    FCM + w (exact - FCM) in the taper; zero correction beyond the cut-off."""
    corr = fcm_pair.fcm_correction((1.0, 0.5), cutoff=0.5)
    d = np.array([0.36, -0.48, 0.8])
    basis = fcm_pair.BASIS5
    iv = np.r_[0:6, 11:17]
    ie = (np.r_[6:11], np.r_[17:22])
    for a_i, a_j in ((1.0, 1.0), (1.0, 0.5), (0.5, 1.0)):
        for xi in (1e-3, 0.03, 0.2, 0.37, 0.6):
            r = (a_i + a_j) * (1 + 0.5 * xi)
            res = fcm_pair.pair_grand_resistance(r * d, a_i, a_j)
            fcm_blocks = dict(
                fu=res[np.ix_(iv, iv)],
                fe=-sum(np.einsum("km,mij->kij", res[np.ix_(iv, e)], basis) for e in ie),
                su=np.stack([-np.einsum("mjk,mi->jki", basis, res[np.ix_(e, iv)]) for e in ie]),
                se=np.stack([sum(np.einsum("mij,mn,nkl->ijkl", basis, res[np.ix_(ea, eb)], basis) for eb in ie)
                             for ea in ie]))
            ex1 = lubrication.resistance_scalars(jnp.asarray([xi]), a_j / a_i)
            ex2 = lubrication.resistance_scalars(jnp.asarray([xi]), a_i / a_j)
            exact = lubrication.assemble_blocks(jnp.asarray(d)[None], jnp.asarray([a_i]), jnp.asarray([a_j]), ex1, ex2)
            got = corr.pair_resistance(jnp.asarray(r * d), a_i, a_j)
            w = float(lubrication.taper_weight(xi, 0.5, 0.5))
            for name in ("fu", "fe", "su", "se"):
                target = w * (np.asarray(getattr(exact, name))[0] - fcm_blocks[name])
                scale = np.abs(np.asarray(getattr(exact, name))).max()
                assert np.abs(np.asarray(getattr(got, name)) - target).max() < 1e-5 * scale, (a_i, a_j, xi, name)


def test_correction_is_finite_and_differentiable_at_cutoff_and_contact():
    """Values and jvp finite at the smallest gaps, overlaps, r = 0, and across the
    cut-off (continuous, zero beyond); drag + correction positive definite."""
    corr = fcm_pair.fcm_correction((1.0, 0.6), cutoff=0.5)
    d = jnp.array([0.36, -0.48, 0.8])

    def total(s, a_j):
        pr = corr.pair_resistance((1.0 + a_j + s) * d, 1.0, a_j)
        return jnp.sum(pr.fu) + jnp.sum(pr.fe) + jnp.sum(pr.su) + jnp.sum(pr.se)

    for a_j in (1.0, 0.6):
        abar = 0.5 * (1.0 + a_j)
        for s in (-0.3, -1e-6, 0.0, 1e-5 * abar, 1e-4 * abar, 1e-3 * abar, 0.2 * abar,
                  0.5 * abar - 1e-9, 0.5 * abar, 0.5 * abar + 1e-9, 2.0):
            val, tan = jax.jvp(lambda s_: total(s_, a_j), (jnp.asarray(s),), (jnp.asarray(1.0),))
            assert np.isfinite(float(val)) and np.isfinite(float(tan)), (a_j, s)
            if s >= 0.5 * abar:
                assert float(val) == 0.0 and float(tan) == 0.0
        near = jax.jvp(lambda s_: total(s_, a_j), (jnp.asarray(0.5 * abar - 1e-7),), (jnp.asarray(1.0),))
        assert abs(float(near[0])) < 1e-8 and abs(float(near[1])) < 1e-3  # C1: both -> 0
    zero = corr.pair_resistance(jnp.zeros(3), 1.0, 1.0)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in zero)
    grad = jax.grad(lambda r: jnp.sum(corr.pair_resistance(r, 1.0, 0.6).fu))(jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(grad)))
    xi = np.geomspace(1e-4, 0.5, 60)
    for a_j in (1.0, 0.6):
        fu = np.asarray(corr.pair_resistance(jnp.asarray((1.0 + a_j) * (1 + 0.5 * xi)[:, None] * np.asarray(d)),
                                             1.0, a_j).fu)
        drag = np.diag([6 * math.pi] * 3 + [8 * math.pi] * 3 + [6 * math.pi * a_j] * 3 + [8 * math.pi * a_j**3] * 3)
        assert np.linalg.eigvalsh(fu + drag).min() > 0.9 * np.diag(drag).min()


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


SCENE = Scene(0.3, n_particles=20, mu=("constant", 0.5), reduced_shear_rate=1.0, far_field=True, seed=1,
              lubrication_cutoff=0.5)  # the box (L = 7.4) is too small for the far-field default 1.0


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
    # One GMRES cycle: the initial residual (the right-hand side's norm comes from
    # the coarse grid where there is one) and one trip per iteration.
    one_level = farfield.far_field_model(sim.radii, sim.box_length, lubrication=False).coarse is None
    assert int(ev.info["fft_round_trips"]) == int(ev.info["iterations"]) + 1 + int(one_level)
    L = sim.box_length
    radii = jnp.asarray(sim.radii)
    x = neighbours.to_cartesian(state.u, L, state.offset)
    geom = ev.geom
    model = farfield.far_field_model(sim.radii, L, gap_cutoff=SCENE.resolved_lubrication_cutoff)
    hydro = model.near_field  # the correction blocks the scene's solve used
    nf = hydro.assemble(geom)
    drag = model.drag
    f_lub = -(hydro.apply(nf, ev.v) - drag * ev.v) + hydro.shear_forcing(nf)
    assert int(ev.info["n_contacts"]) == 0  # so the forcing is lubrication only
    # The same discretisation as the scene's far field: grid of fcm_tol 1e-3,
    # windows per radius kind at window_tol 3e-3 (far_field_model's defaults).
    solver = fcm.fcm_solver(L, radii_kinds=tuple(np.unique(sim.radii)), tol=1e-3, stresslet_tol=1e-9,
                            window_tol=3e-3, particle_radii=sim.radii)
    res = solver.mobility(x, radii, f_lub[:, :3], f_lub[:, 3:], state.offset, fcm.simple_shear_gradient(1.0))
    v_check = jnp.concatenate([res.velocity - x @ fcm.simple_shear_gradient(1.0).T,
                               res.angular_velocity - hydrodynamics.OMEGA_HAT], axis=1)
    assert float(jnp.linalg.norm(v_check - ev.v) / jnp.linalg.norm(ev.v)) < 1e-4
    s_h = res.stresslet + hydro.stresslets(nf, ev.v, 1.0) - model.einstein
    assert 1.0 + float(jnp.sum(s_h[:, 0, 1])) / L**3 == pytest.approx(float(ev.obs["eta_hydro"]), rel=1e-4)


@pytest.mark.slow  # several FCM compilations: minutes on 2 cores
def test_far_field_viscosity_is_near_the_pairwise_model_and_above_einstein(rate_run):
    """Same configuration, phi = 0.3: the far-field scene's eta_hydro lies above
    the dilute Einstein value 1 + 2.5 phi (pair interactions only add
    dissipation) and within 15 % of the near-field scene's (drag + singular
    lubrication): below the cut-off both have the same singular pair terms, the
    far field adds the exact regular remainder and the many-body interactions.
    Measured: ratio 0.97 here (N = 20); 0.98 and 1.03 for two N = 60 packings
    with the default cut-off 0.5 (0.87 and 0.90 with cut-off 1, where the near
    field's singular forms are used further out)."""
    sim, state, ev = rate_run
    near = simulate.make_simulation(SCENE.replace(far_field=False))
    ev_near = near.evaluate(near.init(state.u), near.params)
    eta_far = float(ev.obs["eta_hydro"])
    assert eta_far > 1 + 2.5 * SCENE.phi
    ratio = eta_far / float(ev_near.obs["eta_hydro"])
    assert 0.85 < ratio < 1.15, ratio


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


def _stiff_nonsymmetric_pair(k=1e4, slip=3.0):
    """Two unit spheres at gap 0.01 in the pair box, and a near-field operator
    drag + k (v_i - v_j) A with A = n n^T + slip t n^T: a stiff spring whose
    tangential force follows the normal compression, the non-symmetric pair
    block of the consistent step's load-coupled sliding contacts."""
    c = np.full(3, 0.5 * PAIR_BOX) + 0.123
    x = jnp.asarray(np.stack([c - 0.5 * 2.01 * PAIR_DIR, c + 0.5 * 2.01 * PAIR_DIR]))
    n_hat = PAIR_DIR
    t_hat = np.cross(n_hat, [0.0, 0.0, 1.0])
    t_hat /= np.linalg.norm(t_hat)
    a = k * (np.outer(n_hat, n_hat) + slip * np.outer(t_hat, n_hat))
    block = np.zeros((12, 12))
    block[:3, :3], block[:3, 6:9], block[6:9, :3], block[6:9, 6:9] = a, -a, -a, a
    return x, jnp.asarray(block)


def test_nonsymmetric_near_field_operator_is_solved_without_breakdown():
    """Load-coupled springs make the near-field operator non-symmetric; the
    preconditioner's inner solve is then BiCGStab (near_symmetric=False). CG
    there broke down at Gamma = 0.01 (NaN velocities, benchmarks/stability.py
    "far field"). The coupled solution equals the one reached without any inner
    Krylov solve (one level, block Jacobi only), its recomputed residual meets
    the tolerance, and the inner solve converges in a few iterations per call
    (CG on this operator runs to its cap of 200 at most calls: 14020 inner
    iterations for 90 calls, 9 outer iterations instead of 6)."""
    x, block = _stiff_nonsymmetric_pair()
    forcing = jnp.asarray(np.random.default_rng(3).normal(size=(2, 6)))

    def solution(near_symmetric=False, **model):
        ff = farfield.far_field_model(np.ones(2), PAIR_BOX, fcm_tol=1e-3, gmres_tol=1e-9, lubrication=False,
                                      **model)
        drag = ff.drag

        def near_apply(v):
            return drag * v + (block @ v.reshape(-1)).reshape(2, 6)

        diag = jnp.stack([jnp.diag(drag[0]) + block[:6, :6], jnp.diag(drag[1]) + block[6:, 6:]])
        precond = _solve.block_jacobi(diag)
        return jax.jit(lambda x, f: ff.solve(x, 0.0, near_apply, precond, f, 1.0,
                                             near_symmetric=near_symmetric))(x, forcing)

    two_level = solution(coarse_grid="auto")
    reference = solution(coarse_grid=None, precondition_maxiter=0, max_restarts=40)
    for sol in (two_level, reference):
        assert bool(jnp.all(jnp.isfinite(sol.velocity))) and bool(sol.info.converged)
        assert float(sol.info.residual) < 1e-8
    # One P_near call per coarse iteration.
    assert int(two_level.info.preconditioner_iterations) <= 5 * int(two_level.info.coarse_round_trips)
    np.testing.assert_allclose(two_level.velocity, reference.velocity, rtol=1e-6,
                               atol=1e-6 * float(jnp.max(jnp.abs(reference.velocity))))
    np.testing.assert_allclose(two_level.stresslets, reference.stresslets, rtol=1e-6,
                               atol=1e-6 * float(jnp.max(jnp.abs(reference.stresslets))))


def test_gmres_residual_estimate_equals_the_recomputed_residual():
    """CoupledInfo.residual is GMRES's least-squares estimate by default (one fine
    round trip fewer per solve); with a flexible two-level preconditioner it is
    still the true residual of (*): the recomputed one (true_residual=True)
    agrees to 1e-3 at tolerances 1e-4 and 1e-6 (measured: 3e-10 and 9e-8)."""
    x, block = _stiff_nonsymmetric_pair()
    forcing = jnp.asarray(np.random.default_rng(5).normal(size=(2, 6)))
    for tol in (1e-4, 1e-6):
        res = []
        for true_residual in (False, True):
            ff = farfield.far_field_model(np.ones(2), PAIR_BOX, fcm_tol=1e-3, gmres_tol=tol, lubrication=False,
                                          true_residual=true_residual)
            drag = ff.drag

            def near_apply(v, drag=drag):
                return drag * v + (block @ v.reshape(-1)).reshape(2, 6)

            diag = jnp.stack([jnp.diag(drag[0]) + block[:6, :6], jnp.diag(drag[1]) + block[6:, 6:]])
            precond = _solve.block_jacobi(diag)
            sol = jax.jit(lambda x, f: ff.solve(x, 0.0, near_apply, precond, f, 1.0, near_symmetric=False))(x, forcing)
            res.append((float(sol.info.residual), int(sol.info.fft_round_trips)))
        (estimate, trips), (recomputed, trips_true) = res
        assert 0 < recomputed <= tol and trips_true == trips + 1
        assert estimate == pytest.approx(recomputed, rel=1e-3)


def test_coarse_grid_norm_of_the_right_hand_side_matches_the_fine_one():
    """The coupled solve scales its tolerance and residual by |rhs| = |(M_VF b,
    E_inf - M_SF b)| computed on the coarse grid (a coarse round trip instead of a
    fine one): it agrees with the fine grid's to 4 % for random and pair forcings
    from 0.1 to 100 times the unit shear's (measured: 3.3 % at N = 60, phi 0.45,
    the smallest two-level box; 1 % at N = 200 and 1000)."""
    scene = Scene(0.45, n_particles=60, mu=("constant", 1.0), reduced_shear_rate=1.0, far_field=True, seed=2)
    positions, _ = packing.random_packing(scene)
    radii = scene.radii()
    model = farfield.far_field_model(radii, scene.box_length, lubrication=False)
    assert model.coarse is not None
    x, a, n = jnp.asarray(positions), jnp.asarray(radii), radii.size

    def rhs_norm(solver, b):
        u, om, e = solver.apply(x, a, b[:, :3], b[:, 3:], jnp.zeros((n, 3, 3)), 0.1)
        e = fcm._traceless_symmetric(e)
        return float(jnp.sqrt(jnp.sum(u**2) + jnp.sum(om**2) + jnp.sum((E_HAT[None] + e) ** 2)))

    rng = np.random.default_rng(1)
    forcings = [rng.normal(size=(n, 6)) * scale for scale in (0.1, 1.0, 10.0, 100.0)]
    i = rng.integers(0, n, 3 * n)
    j = (i + 1 + rng.integers(0, n - 1, 3 * n)) % n
    f = rng.normal(size=(3 * n, 3)) * 50
    pair = np.zeros((n, 6))
    np.add.at(pair[:, :3], i, f)
    np.add.at(pair[:, :3], j, -f)
    ratios = [rhs_norm(model.coarse, jnp.asarray(b)) / rhs_norm(model.fcm, jnp.asarray(b)) for b in forcings + [pair]]
    assert max(abs(r - 1.0) for r in ratios) < 0.04
    assert max(abs(r - 1.0) for r in ratios) > 1e-4  # the grids differ: not the same computation twice


def test_bad_input_raises():
    with pytest.raises(ValueError, match="radii"):
        farfield.far_field_model(np.array([1.0, -1.0]), 10.0)
    with pytest.raises(ValueError, match="gmres_tol"):
        farfield.far_field_model(np.ones(2), 10.0, gmres_tol=0.0)


@pytest.mark.slow  # about 40 s (compiles the far-field advance); keeps the default suite under 15 min
def test_previous_step_stresslets_warm_start_the_solve_without_changing_it():
    """The state carries the last FCM stresslets (checkpointed with it); starting
    GMRES from them gives the same solution as the dilute start, in fewer
    iterations. Scenes without the far field carry none."""
    scene = SCENE
    positions, _ = packing.random_packing(scene)
    # GMRES at 1e-6, so that two starts must agree to 1e-5 (the default, 10 cg_tol =
    # 1e-5, leaves velocity differences of that order).
    sim = simulate.make_simulation(scene, far_field_tol=1e-6)
    state = sim.init(positions / scene.box_length)
    # The first start: isolated-sphere stresslets (20/3) pi a^3 E_hat at unit rate.
    np.testing.assert_allclose(state.s_guess[:, 0, 1], (20.0 / 3.0) * math.pi * sim.radii**3 * 0.5, rtol=1e-12)
    end, stats = sim.advance(state, sim.params, 0.004)
    assert int(stats.steps) >= 2 and bool(stats.all_converged)
    assert end.s_guess.shape == (scene.n_particles, 3, 3)
    warm = sim.evaluate(end, sim.params)
    cold = sim.evaluate(dataclasses.replace(end, s_guess=sim.init(end.u).s_guess), sim.params)
    assert int(warm.info["iterations"]) < int(cold.info["iterations"])
    assert float(jnp.linalg.norm(warm.v - cold.v) / jnp.linalg.norm(cold.v)) < 1e-5
    assert float(warm.obs["eta"]) == pytest.approx(float(cold.obs["eta"]), rel=1e-5)
    plain = simulate.make_simulation(scene.replace(far_field=False))
    assert plain.init(end.u).s_guess.shape == (0, 3, 3)

