"""The sheared suspension: balance, conservation, stress, control modes, reversibility,
folding, determinism and compilation (paper section 2; docs/physics.md, docs/numerics.md)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import contact_forces as cfm
from jaxsusp import neighbours as nb
from jaxsusp.packing import random_packing
from jaxsusp.scene import Scene
from jaxsusp.simulate import make_simulation


def _sheared_state(sim, scene, strain):
    x, _ = random_packing(scene)
    st = sim.init(x / scene.box_length)
    st, cs = sim.advance(st, sim.params, strain)
    assert bool(cs.finite) and not bool(cs.overflow)
    return st


@pytest.fixture(scope="module")
def dense():
    """phi = 0.45, lubrication + frictional contacts, sheared until contacts exist."""
    scene = Scene(phi=0.45, n_particles=60, mu=("constant", 1.0), reduced_shear_rate=1.0)
    sim = make_simulation(scene, cg_tol=1e-10)
    st = _sheared_state(sim, scene, 0.3)
    ev = sim.evaluate(st, sim.params)
    assert int(ev.info["n_contacts"]) > 0, "the fixture needs closed contacts"
    return scene, sim, st, ev


def test_force_and_torque_balance(dense):
    """F_h + F_c = 0 and T_h + T_c = 0 on every particle (eqs 2.1, 2.2)."""
    _, _, _, ev = dense
    assert bool(ev.info["converged"])
    assert float(ev.info["balance"]) < 1e-8


def test_contact_forces_sum_to_zero(dense):
    _, sim, st, ev = dense
    f = cfm.particle_forces(ev.geom, ev.contacts, len(sim.radii))
    scale = float(jnp.max(jnp.abs(f[:, :3])))
    assert scale > 0
    assert float(jnp.max(jnp.abs(jnp.sum(f[:, :3], 0)))) < 1e-10 * scale * len(sim.radii)


def test_contact_torques_match_antisymmetric_moment(dense):
    """Sum of contact torques = sum over pairs (a_i + a_j) n x Ft; the moment's
    antisymmetric part is the same with |r| for a_i + a_j (they differ by the gap)."""
    _, sim, st, ev = dense
    g, c = ev.geom, ev.contacts
    f = cfm.particle_forces(g, c, len(sim.radii))
    total_torque = jnp.sum(f[:, 3:], 0)
    expected = jnp.sum((g.a_i + g.a_j)[:, None] * jnp.cross(g.n, c.ft), 0)
    np.testing.assert_allclose(np.asarray(total_torque), np.asarray(expected), atol=1e-9 * float(jnp.max(jnp.abs(f))))
    _, _, anti = cfm.contact_stress(g, c)
    axial = jnp.array([anti[1, 2] - anti[2, 1], anti[2, 0] - anti[0, 2], anti[0, 1] - anti[1, 0]])
    np.testing.assert_allclose(np.asarray(axial), np.asarray(jnp.sum(jnp.cross(g.r, c.ft), 0)), rtol=1e-10, atol=1e-12)


def test_coulomb_limit_holds(dense):
    _, sim, _, ev = dense
    c = ev.contacts
    ft = jnp.linalg.norm(c.ft, axis=-1)
    assert float(jnp.max(ft - 1.0 * c.fn)) <= 1e-9 * float(jnp.max(c.fn))


def test_dilute_viscosity_is_einstein():
    """No pair in range: eta_S = 1 + 2.5 phi exactly (isolated stresslets)."""
    scene = Scene(phi=0.01, n_particles=20, mu=("constant", 1.0), reduced_shear_rate=1.0, size_ratio=1.0, small_fraction=1.0)
    sim = make_simulation(scene)
    x, _ = random_packing(scene, min_gap=2.0)
    ev = sim.evaluate(sim.init(x / scene.box_length), sim.params)
    assert abs(float(ev.obs["eta"]) - (1 + 2.5 * 0.01)) < 1e-12


def test_stress_control_matches_rate_control(dense):
    """At the same configuration, imposing the shear stress that the rate-controlled
    solve gives at gammadot = 1 must return gammadot = 1 and the same velocities."""
    scene, sim, st, ev = dense
    sigma = float(ev.obs["eta"]) * 1.0
    s_scene = dataclasses.replace(scene, control="stress", reduced_shear_rate=None, reduced_stress=sigma)
    s_scene = Scene.from_dict(s_scene.to_dict())
    ssim = make_simulation(s_scene, cg_tol=1e-10)
    # Same units: rate control at Gamma = 1 has Lc = 6 pi, as stress control does.
    sev = ssim.evaluate(st, ssim.params)
    assert abs(float(sev.gammadot) - 1.0) < 1e-7
    np.testing.assert_allclose(np.asarray(sev.v), np.asarray(ev.v), atol=1e-6 * float(jnp.max(jnp.abs(ev.v))))
    assert abs(float(sev.obs["eta"]) * float(sev.gammadot) - sigma) < 1e-9 * sigma


def test_fold_continuity(dense):
    """Folding the Lees-Edwards offset changes nothing physical: the same strain
    seen from both sides of the fold gives the same stress and velocities."""
    scene, sim, st, ev = dense
    eps = 1e-9
    st_a = sim.reallocate(dataclasses.replace(st, offset=jnp.asarray(0.5 - eps)))
    off_b, u_b = nb.fold_strain(jnp.asarray(0.5 + eps), st.u)
    assert float(off_b) < 0
    st_b = sim.reallocate(dataclasses.replace(st, offset=off_b, u=u_b))
    ea = sim.evaluate(st_a, sim.params)
    eb = sim.evaluate(st_b, sim.params)
    assert int(ea.info["n_contacts"]) == int(eb.info["n_contacts"])
    assert abs(float(ea.obs["eta"]) - float(eb.obs["eta"])) < 1e-6 * abs(float(ea.obs["eta"]))
    np.testing.assert_allclose(np.asarray(ea.v), np.asarray(eb.v), atol=1e-6 * float(jnp.max(jnp.abs(ea.v))))


def _pair_scene(contact, hr=5e-3, **kw):
    L = 12.0
    phi = 2 * (4.0 / 3.0) * np.pi / L**3
    scene = Scene(phi=phi, n_particles=2, size_ratio=1.0, small_fraction=1.0, hr=hr, mu=("constant", 1.0), reduced_shear_rate=1.0, contact=contact, friction=contact, **kw)
    x = np.array([[L / 2 - 2.5, L / 2 + 0.5, L / 2], [L / 2 + 2.5, L / 2 - 0.5, L / 2]])
    return scene, x


def _there_and_back(scene, x, strain):
    """Shear by +strain then -strain; return the change of the pair separation."""
    sim = make_simulation(scene)
    st0 = sim.init(x / scene.box_length)
    st1, cs1 = sim.advance(st0, sim.params, strain)
    back = dataclasses.replace(sim.params, gammadot=-jnp.ones_like(sim.params.gammadot))
    st2, cs2 = sim.advance(st1, back, 0.0)
    assert abs(float(st2.strain)) < 1e-12
    L = scene.box_length
    d0 = np.diff(np.asarray(nb.to_cartesian(st0.u, L, st0.offset)), axis=0)[0]
    d2 = np.diff(np.asarray(nb.to_cartesian(st2.u, L, st2.offset)), axis=0)[0]
    return np.abs(d2 - d0).max(), float(cs1.min_gap_over_hr)


def test_sheared_pair_without_contact_is_reversible():
    """Stokes flow is reversible: a smooth pair sheared forward and back returns to
    its start. The fixed-step scheme is reversible to O(dt) (first-order
    convergence of the return error), and the first-order error halves with dt."""
    scene, x = _pair_scene(contact=False, integrator="euler", dt=4e-3)
    e1, gap = _there_and_back(scene, x, 5.0)
    assert gap < 20  # the pair interacts: the lubrication range is entered
    e2, _ = _there_and_back(scene.replace(dt=2e-3), x, 5.0)
    order = np.log2(e1 / e2)
    assert 0.85 < order < 1.15, (e1, e2)
    assert e2 < 0.1


def test_sheared_pair_with_rough_contact_is_irreversible():
    """Roughness breaks the symmetry of the pair trajectory (Blanc et al. 2011): the
    same pair with asperities (hr = 0.05) does not come back, by far more than the
    scheme's own return error at the same step."""
    scene, x = _pair_scene(contact=False, hr=5e-2, integrator="euler", dt=2e-3)
    smooth, _ = _there_and_back(scene, x, 5.0)
    rough, gap = _there_and_back(scene.replace(contact=True, friction=True, integrator="implicit"), x, 5.0)
    assert gap < 1.0  # the asperities touched
    assert rough > 10 * smooth


def test_frictional_viscosity_above_frictionless():
    """Friction raises the viscosity at phi = 0.45 (paper figure 6: phi_m falls from
    0.70 at mu = 0 to ~0.58 at mu = 1, so eta_S roughly doubles). Same packing,
    1.2 strain each, averaged after 0.4."""
    from jaxsusp.runner import run

    base = Scene(phi=0.45, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0, strain=1.2, output_every=0.1)
    frictional = run(base, progress=False, steady_from=0.4)
    frictionless = run(base.replace(mu=("constant", 0.0)), progress=False, steady_from=0.4)
    ef, e0 = frictional.summary["eta"], frictionless.summary["eta"]
    assert ef.mean > e0.mean + 2 * np.hypot(ef.stderr, e0.stderr)
    # The difference is the contact part (tangential forces do the work).
    assert frictional.summary["eta_contact_tangential"].mean > 0.1 * frictional.summary["eta_contact"].mean


def test_pairs_in_range_change_nothing(dense):
    """Packing the pairs in range (the CG works on those only) gives the same
    evaluation as carrying every listed slot, and the same implicit step."""
    scene, sim, st, ev = dense
    full = make_simulation(scene, cg_tol=1e-10, range_fraction=1.0)
    ev_full = full.evaluate(st, full.params)
    assert ev.geom.i.shape[0] < ev_full.geom.i.shape[0]
    for key in ("eta", "eta_contact", "N1", "contact_number", "mu_mean"):
        np.testing.assert_allclose(float(ev.obs[key]), float(ev_full.obs[key]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.asarray(ev.v), np.asarray(ev_full.v), atol=1e-9)
    a, _ = sim.advance(st, sim.params, float(st.strain) + 0.02)
    b, _ = full.advance(st, full.params, float(st.strain) + 0.02)
    np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), atol=1e-10)
    np.testing.assert_allclose(np.asarray(a.y), np.asarray(b.y), atol=1e-10)


def test_pairs_in_range_overflow_is_reported(dense):
    """Fewer packed slots than pairs in range: the chunk reports overflow (the
    caller reallocates), never drops pairs silently."""
    scene, sim, st, ev = dense
    in_range = int(jnp.sum(ev.geom.mask))
    small = make_simulation(scene, range_fraction=0.5 * in_range / st.y.shape[0])
    _, cs = small.advance(st, small.params, float(st.strain) + 0.002)
    assert bool(cs.overflow)
    grown = small.reallocate(small.reallocate(st))
    assert not bool(small.evaluate(grown, small.params).info["range_overflow"])


def test_spring_pair_blocks_are_the_spring_rate(dense):
    """The implicit step's pair blocks J^T k J act on V as minus the rate of change
    of the spring forces (both as generalised forces on the particles)."""
    scene, sim, st, ev = dense
    g = ev.geom
    k = cfm.contact_stiffness(g, ev.contacts, sim.params)
    # Sticking and sliding contacts both: the blocks hold kt I and ks (I - s s).
    assert float(jnp.max(k.kt)) > 0 and float(jnp.max(k.kn)) > 0 and float(jnp.max(k.ks)) > 0
    v = jax.random.normal(jax.random.PRNGKey(3), (len(sim.radii), 6))
    blocks = cfm.stiffness_pair_blocks(g, k)
    pv = jnp.einsum("pkl,pl->pk", blocks, jnp.concatenate([v[g.i], v[g.j]], 1))
    got = jnp.zeros_like(v).at[g.i].add(pv[:, :6]).at[g.j].add(pv[:, 6:])
    want = -cfm.pair_to_particles(g, cfm.spring_force_rate(g, k, v, 0.0), len(sim.radii))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-10, atol=1e-10 * float(jnp.max(jnp.abs(want))))
    np.testing.assert_allclose(np.asarray(blocks), np.asarray(jnp.swapaxes(blocks, 1, 2)), atol=1e-12 * float(jnp.max(blocks)))


def test_direct_fallback_solves_what_cg_does_not(dense):
    """CG capped far below convergence: the dense Cholesky fallback gives the
    converged velocities and is counted."""
    scene, sim, st, ev = dense
    capped = make_simulation(scene, cg_tol=1e-10, cg_maxiter=2)
    ev_c = capped.evaluate(st, capped.params, 1e-3)
    ev_ref = sim.evaluate(st, sim.params, 1e-3)
    assert int(ev_c.info["direct_solves"]) == 1 and int(ev_ref.info["direct_solves"]) == 0
    assert bool(ev_c.info["converged"]) and float(ev_c.info["residual"]) < 1e-10
    np.testing.assert_allclose(np.asarray(ev_c.v), np.asarray(ev_ref.v), atol=1e-8 * float(jnp.max(jnp.abs(ev_ref.v))))
    off = make_simulation(scene, cg_tol=1e-10, cg_maxiter=2, direct_fallback=False)
    assert not bool(off.evaluate(st, off.params, 1e-3).info["converged"])


def test_weak_wall_at_high_rate_holds_by_step_rejection():
    """Gamma = 1e3: Lc = 6 pi / Gamma is so small that every contact is pressed
    onto the 0.8 hr wall. Steps sized from the previous velocities would drive
    pairs through it; rejecting steps whose solved velocities use more than 3/4
    of a pair's room keeps every gap above 0.2 hr."""
    scene = Scene(phi=0.45, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1e3)
    sim = make_simulation(scene)
    x, _ = random_packing(scene)
    st = sim.init(x / scene.box_length)
    rejected, gmin = 0, np.inf
    for target in np.arange(0.05, 0.301, 0.05):
        while True:
            new, cs = sim.advance(st, sim.params, float(target))
            if not bool(cs.overflow):
                break
            st = sim.reallocate(st)
        st = new
        assert bool(cs.finite) and bool(cs.all_converged)
        rejected += int(cs.rejected)
        gmin = min(gmin, float(cs.min_gap_over_hr))
    assert rejected > 0, "the case no longer exercises step rejection"
    assert 0.2 <= gmin < 0.21, gmin


def test_gap_bound_follows_the_physics_present():
    """The automatic step's gap bound: free spheres (no lubrication, no contact)
    have none, so only max_strain_step (2e-3) sets the step; with lubrication but
    no contact the room is the gap itself (no 0.2 hr wall), so the step stays
    near max_strain_step and no gap closes."""
    base = dict(phi=0.45, n_particles=40, reduced_shear_rate=1.0, contact=False, friction=False, mu=None)
    free = Scene(**base, lubrication=False)
    sim = make_simulation(free)
    x, _ = random_packing(free)
    _, cs = sim.advance(sim.init(x / free.box_length), sim.params, 0.02)
    assert int(cs.steps) == 10
    lub = Scene(**base)
    sim = make_simulation(lub)
    st = sim.init(x / lub.box_length)
    _, cs = sim.advance(st, sim.params, 0.1)
    assert bool(cs.finite) and float(cs.min_gap_over_hr) > 0
    assert int(cs.steps) < 150, int(cs.steps)


def _sliding_fraction(sim, scene, gamma, preshear, window):
    p = dataclasses.replace(sim.params, lc=jnp.asarray(6 * np.pi / gamma))
    x, _ = random_packing(scene)
    st = sim.init(x / scene.box_length)
    for end in (preshear, preshear + window):
        while True:
            new, cs = sim.advance(st, p, end)
            if not bool(cs.overflow):
                break
            st = sim.reallocate(st)
        st = new
    assert bool(cs.finite)
    return float(cs.mean["sliding_fraction"]), int(cs.steps)


@pytest.mark.slow  # about 35 s of low-Gamma steps; benchmarks/step_convergence.py measures the same at scale; keeps the default suite under 15 min
def test_elastic_contacts_keep_their_stick_at_low_gamma():
    """At constant mu the stick/slip statistics do not depend on Gamma between 0.01
    (every contact elastic: Fn/Lc ~ 1e-2, delta << delta_c, Hertz force ~ delta^(3/2))
    and 1 (plastic): converged at a fixed step 5e-5, the sliding fraction is 0.18 and
    0.19 (N = 60, benchmarks/results/constant_mu_rate_dependence*.md). The default
    step (error-controlled, step_tol 0.01) reproduces that: 0.197 at Gamma 0.01
    against 0.210 at 1 (N = 40, mu = 1, phi = 0.45, one packing, 0.5 strain after a
    0.5 pre-shear). The step rules alone (step_tol = "rules") need the bound on the
    overlap change of elastic contacts (compression_fraction = 0.1 of delta_c):
    0.268 with it; without it the elastic contacts chatter open, lose their
    tangential history and slide, 0.572 (0.70 at N = 60, eta 43 % low). The error
    control does not use that bound (the same steps with and without it)."""
    scene = Scene(phi=0.45, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0, seed=1000)
    low, _ = _sliding_fraction(make_simulation(scene), scene, 0.01, 0.5, 0.5)
    plastic, _ = _sliding_fraction(make_simulation(scene), scene, 1.0, 0.5, 0.5)
    rules, _ = _sliding_fraction(make_simulation(scene, step_tol="rules"), scene, 0.01, 0.5, 0.5)
    unbounded, _ = _sliding_fraction(make_simulation(scene, step_tol="rules", compression_fraction=None), scene, 0.01, 0.5, 0.5)
    assert abs(low - plastic) < 0.1, (low, plastic)
    assert abs(rules - plastic) < 0.1, (rules, plastic)
    assert unbounded > plastic + 0.3, (unbounded, plastic)  # the defect the bound removes


@pytest.mark.slow  # about 50 s (diffrax compilation and 200 fine steps); keeps the default suite under 15 min
def test_adaptive_integrator_agrees_with_fine_fixed_steps():
    """diffrax Tsit5 (adaptive, PID) against explicit Euler at a 10x finer fixed step over
    the same short strain from the same packing: the strain-averaged stresses agree to
    the adaptive tolerance's order, the springs stay on the Coulomb cone."""
    base = dict(phi=0.40, n_particles=30, mu=("constant", 0.5), reduced_shear_rate=1.0)
    strain = 0.004
    out = {}
    for name, kw in (("adaptive", dict(integrator="adaptive", rtol=1e-5, atol=1e-9)),
                     ("fine", dict(integrator="euler", dt=2e-5))):
        scene = Scene(**base, **kw)
        sim = make_simulation(scene)
        x, _ = random_packing(scene)
        _, st, cs = nb.advance_until(sim, sim.init(x / scene.box_length), sim.params, strain)
        assert bool(cs.finite) and bool(cs.all_converged)
        assert abs(float(st.strain) - strain) < 1e-9
        out[name] = (cs, sim.evaluate(st, sim.params))
    ad, fine = out["adaptive"][0], out["fine"][0]
    assert 0 < int(ad.steps) < int(fine.steps)
    for key in ("eta", "eta_hydro", "N1"):
        np.testing.assert_allclose(float(ad.mean[key]), float(fine.mean[key]), rtol=2e-3, atol=2e-3, err_msg=key)
    ev = out["adaptive"][1]
    c = ev.contacts
    limit = c.mu * c.fn
    assert bool(jnp.all(jnp.where(c.closed, jnp.linalg.norm(c.ft, axis=-1) <= limit * (1 + 1e-9) + 1e-12, True)))


def test_scenes_of_one_structure_share_one_compilation():
    """The Scene's structure is the compilation key: scenes that differ only in traced
    values (Gamma, delta_c/hr, nu, friction coefficient, seed, protocol) share the
    jitted functions and do not retrace; another N or another flag does not share."""
    a = Scene(phi=0.45, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0)
    b = a.replace(reduced_shear_rate=0.1, delta_c_over_hr=0.1, nu=0.3, mu=("constant", 0.4), seed=3, strain=5.0)
    assert a.structure == b.structure and hash(a.structure) == hash(b.structure)
    sa, sb = make_simulation(a), make_simulation(b)
    assert sa.advance is sb.advance and sa.evaluate is sb.evaluate
    assert float(sb.params.lc) == pytest.approx(6 * np.pi / 0.1)
    assert float(sb.params.delta_c) == pytest.approx(0.1 * b.hr)
    x, _ = random_packing(a)
    st = sa.init(x / a.box_length)
    _, st1, _ = nb.advance_until(sa, st, sa.params, 1e-3)
    size = sa.advance._cache_size()
    _, st2, cs = nb.advance_until(sb, st1, sb.params, 2e-3)
    assert bool(cs.finite) and sa.advance._cache_size() == size
    for other in (a.replace(n_particles=41), a.replace(friction=False, mu=None), a.replace(integrator="euler"),
                  a.replace(mu=("brizmer", 0.27, 0.35))):
        assert other.structure != a.structure
    assert make_simulation(a.replace(n_particles=41)).advance is not sa.advance
