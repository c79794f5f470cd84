"""End-of-step contact forces obey the contact law (Fn >= 0, |Ft| <= mu(Fn) Fn)."""
import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from jaxsusp import contact_forces as _cf
from jaxsusp import hydrodynamics as _hyd
from jaxsusp import step_control as _sc
from jaxsusp import velocity as _vel
from jaxsusp.neighbours import advance_until
from jaxsusp.packing import random_packing
from jaxsusp.scene import Scene
from jaxsusp.simulate import make_simulation


def _forces(fn, ft, closed):
    p = len(fn)
    z = jnp.zeros(p)
    return _cf.ContactForces(fn=jnp.asarray(fn), ft=jnp.asarray(ft), y=jnp.zeros((p, 3)),
                             sliding=jnp.zeros(p, bool), closed=jnp.asarray(closed), delta=z, mu=z)


def _params():
    scene = Scene(phi=0.45, n_particles=40, mu=("brizmer",), reduced_shear_rate=1.0)
    return scene.params()


def test_projection_clips_tension_and_caps_at_coulomb():
    p = _params()
    fn = np.array([-1.0, 0.5, 2.0, 3.0, 0.0])
    ft = np.array([[0.3, 0, 0], [0, 5.0, 0], [0.01, 0, 0], [0, 0, 100.0], [1.0, 0, 0]])
    closed = np.array([True, True, True, True, False])
    out = _cf.project_onto_law(_forces(fn, ft, closed), p)
    fn_o, ft_o = np.asarray(out.fn), np.asarray(out.ft)
    limit = np.asarray(p.friction_law.threshold(jnp.asarray(fn_o), p.lc))
    assert np.all(fn_o >= 0) and fn_o[0] == 0 and fn_o[4] == 0
    size = np.linalg.norm(ft_o, axis=1)
    assert np.all(size <= limit * (1 + 1e-12) + 1e-300)
    # A tensile contact has no friction; a sticking one is untouched; a capped one keeps its direction.
    assert size[0] == 0
    np.testing.assert_array_equal(ft_o[2], ft[2])
    np.testing.assert_allclose(ft_o[3] / size[3], [0, 0, 1.0])
    np.testing.assert_allclose(size[3], limit[3], rtol=1e-12)
    # mu follows the clipped load: the law's mu where loaded, 0 where the contact opened.
    mu_o = np.asarray(out.mu)
    np.testing.assert_allclose(mu_o[1:4], np.asarray(p.friction_law.mu(jnp.asarray(fn_o[1:4]), p.lc)), rtol=1e-12)
    assert mu_o[0] == 0 and mu_o[4] == 0


def test_projection_has_finite_derivatives_at_its_kinks():
    p = _params()

    def f(x):
        cf = _forces(jnp.stack([x, x - 1.0, x + 1.0]), jnp.stack([jnp.array([x, 0.0, 0.0])] * 3) * 50.0,
                     jnp.array([True, True, True]))
        out = _cf.project_onto_law(cf, p)
        return jnp.sum(out.fn) + jnp.sum(out.ft)

    for x0 in (1.0, 1e-9, 0.7):
        g = jax.grad(f)(jnp.asarray(x0))
        assert np.isfinite(float(g))
    check_grads(f, (jnp.asarray(0.7),), order=1, modes=["fwd"], eps=1e-6)


def test_end_of_step_forces_obey_the_law_on_a_contact_rich_state():
    """Brizmer law, phi = 0.5, Gamma = 0.01 (elastic contacts, high mu), a step 20x the
    automatic one at a state where the linearised forces would open or slide contacts
    past the law (the first such state from 0.2 strain on, in 0.02-strain strides:
    whether one state has such a contact depends on the trajectory, i.e. on
    round-off); what the evaluation returns and averages obeys it."""
    scene = Scene(phi=0.5, n_particles=40, mu=("brizmer",), reduced_shear_rate=0.01, seed=3)
    # The state of the rules' step (the scene's default step is the consistent one).
    sim = make_simulation(scene, step_tol="rules", load_coupling=False, lubrication_midpoint=False)
    x, _ = random_packing(scene)
    _, st, _ = advance_until(sim, sim.init(x / scene.box_length), sim.params, 0.2)
    p = sim.params
    radii = jnp.asarray(sim.radii)
    gc = float(scene.structure.lubrication_cutoff)
    hydro = _hyd.near_field_model(radii, lubrication=True, gap_cutoff=gc)
    evaluate, geometry = _vel.make_evaluate(
        radii=radii, box_length=sim.box_length, contact=True, friction=True, lubrication=True, gap_cutoff=gc,
        hr=float(scene.hr), stress_control=False, hydro=hydro, ff=None, settings=_vel.SolveSettings())
    control = _sc.make_step_control(_sc.StepSettings(), fixed_dt=None, contact=True, friction=True, lubrication=True)
    geometry_jit = jax.jit(geometry)  # jitted: op by op, the solve took half a minute
    step_jit = jax.jit(control.implicit_step)
    evaluate_jit = jax.jit(evaluate)

    def linearised(st, geom_all, dt):
        """The evaluation at step dt and which contacts its linearised forces break."""
        ev = evaluate_jit(st, p, dt, geom_all)
        cf0 = _cf.contact_forces(ev.geom, st.y[jnp.minimum(ev.slots, st.y.shape[0] - 1)], p)
        k = _cf.contact_stiffness(ev.geom, cf0, p)
        w = _cf.normal_velocity(ev.geom, ev.v, ev.gammadot)
        fn_lin = cf0.fn + dt * k.kn * w
        ft_lin = cf0.ft + dt * _cf.tangential_force_rate(k, _cf.contact_velocity(ev.geom, ev.v, ev.gammadot), w)
        lim_lin = p.friction_law.threshold(jnp.maximum(fn_lin, 0.0), p.lc)
        broken = np.asarray(cf0.closed & ((fn_lin < 0) | (jnp.linalg.norm(ft_lin, axis=1) > lim_lin * (1 + 1e-9))))
        return ev, cf0, broken

    for _ in range(12):
        geom_all = geometry_jit(st)
        dt = 20.0 * float(step_jit(st, p, geom_all))
        ev, cf0, broken = linearised(st, geom_all, dt)
        if broken.sum() > 0:
            break
        _, st, _ = advance_until(sim, st, p, float(st.strain) + 0.02)
    # Without the projection (the linearised forces) the law is broken on this state.
    assert broken.sum() > 0
    cf = ev.contacts
    assert int(jnp.sum(cf.closed)) >= 20
    fn, size = np.asarray(cf.fn), np.linalg.norm(np.asarray(cf.ft), axis=1)
    limit = np.asarray(p.friction_law.threshold(cf.fn, p.lc))
    closed = np.asarray(cf.closed)
    assert np.all(fn[closed] >= 0)
    assert np.all(size[closed] <= limit[closed] * (1 + 1e-12))
    # The projection did something here: some contacts sit exactly on the cone or at Fn = 0.
    on_cone = closed & (size > 0) & np.isclose(size, limit, rtol=1e-12)
    opened = closed & (fn == 0)
    assert on_cone.sum() + opened.sum() > 0
    # <mu> of the step is the trapezoid rule: the contacts at its start and those at
    # its end configuration (the law's loads there; pairs that close within the step
    # count, those that open do not), pooled. Here the two ends differ.
    from jaxsusp import contact as _law
    c0 = np.asarray(cf0.closed)
    delta_end = np.asarray(cf0.delta + dt * _cf.normal_velocity(ev.geom, ev.v, ev.gammadot))
    touching = np.asarray(ev.geom.mask) & (delta_end > 0)
    fn_end = np.asarray(_law.normal_force(jnp.asarray(delta_end[touching]), p.lc, p.delta_c, p.hr, p.nu))
    mu_start, mu_end = np.asarray(cf0.mu)[c0], np.asarray(p.friction_law.mu(jnp.asarray(fn_end), p.lc))
    assert (touching & ~c0).sum() > 0  # pairs that close within the step
    assert abs(mu_start.mean() - mu_end.mean()) > 1e-3 * mu_start.mean()
    np.testing.assert_allclose(float(ev.obs["mu_mean"]), np.concatenate([mu_start, mu_end]).mean(), rtol=1e-12)


def _sliding_pairs(p, n_pairs=6, seed=0):
    """Closed pairs (a_i = a_j = 1, random n, delta = hr/2) whose springs sit past
    the Coulomb limit: contact_forces cuts them onto the circle (sliding)."""
    from jaxsusp.neighbours import PairGeometry

    key_n, key_y = jax.random.split(jax.random.PRNGKey(seed))
    n = jax.random.normal(key_n, (n_pairs, 3))
    n = n / jnp.linalg.norm(n, axis=1, keepdims=True)
    gap = jnp.full(n_pairs, 0.5 * p.hr)
    dist = 2.0 + gap
    one = jnp.ones(n_pairs)
    geom = PairGeometry(i=jnp.zeros(n_pairs, int), j=jnp.ones(n_pairs, int), r=n * dist[:, None], dist=dist, n=n,
                        gap=gap, a_i=one, a_j=one, mask=jnp.ones(n_pairs, bool))
    y = 10.0 * jax.random.normal(key_y, (n_pairs, 3))
    y = y - jnp.sum(y * n, 1, keepdims=True) * n
    return geom, y


def test_sliding_contacts_are_linearised_on_the_coulomb_circle():
    """A sliding contact's force -mu Fn y/|y| turns with its spring: the implicit step's
    rate dFt/dt = -ks (I - s s) u_t (contact_stiffness) is its derivative, so the
    linearised force at y + dt u_t is second-order accurate (log-log slope 2, where
    the force pinned at the start of the step is first order), and slip along the
    spring costs no force."""
    p = _params()
    geom, y = _sliding_pairs(p)
    cf = _cf.contact_forces(geom, y, p)
    assert bool(jnp.all(cf.sliding & cf.closed))
    k = _cf.contact_stiffness(geom, cf, p)
    assert bool(jnp.all(k.kt == 0)) and bool(jnp.all(k.ks > 0))
    np.testing.assert_allclose(np.asarray(k.ks), np.asarray(p.friction_law.threshold(cf.fn, p.lc))
                               / np.linalg.norm(np.asarray(cf.y), axis=1), rtol=1e-12)
    u = jax.random.normal(jax.random.PRNGKey(5), y.shape)
    u = u - jnp.sum(u * geom.n, 1, keepdims=True) * geom.n
    # Only the part normal to the spring, so that every contact slides on (no re-stick).
    u = u - jnp.sum(u * k.s, 1, keepdims=True) * k.s
    steps = np.array([1e-2, 5e-3, 2.5e-3, 1.25e-3]) * float(jnp.max(jnp.linalg.norm(cf.y, axis=1)))
    lin, pinned = [], []
    for h in steps:
        exact = _cf.contact_forces(geom, cf.y + h * u, p).ft
        lin.append(float(jnp.max(jnp.linalg.norm(exact - (cf.ft + h * _cf.tangential_force_rate(k, u, 0.0)), axis=1))))
        pinned.append(float(jnp.max(jnp.linalg.norm(exact - cf.ft, axis=1))))
    slope_lin = np.polyfit(np.log(steps), np.log(lin), 1)[0]
    slope_pinned = np.polyfit(np.log(steps), np.log(pinned), 1)[0]
    assert abs(slope_lin - 2.0) < 0.1, (slope_lin, lin)
    assert abs(slope_pinned - 1.0) < 0.1, (slope_pinned, pinned)
    assert lin[-1] < 0.02 * pinned[-1]
    # Slip along the spring: no change of force, and none in the linearisation.
    np.testing.assert_allclose(np.asarray(_cf.tangential_force_rate(k, k.s, 0.0)), 0.0, atol=1e-12 * float(jnp.max(k.ks)))


def test_sliding_stiffness_has_finite_derivatives_where_the_spring_vanishes():
    """s = y/|y| is guarded: at y = 0 (a closed contact with mu = 0 sits at the limit)
    the stiffness and its derivatives are finite."""
    frictionless = Scene(phi=0.45, n_particles=40, mu=("constant", 0.0), reduced_shear_rate=1.0).params()
    for p, s0 in ((_params(), 1.0), (frictionless, 0.0), (frictionless, 1.0)):
        geom, y = _sliding_pairs(p, n_pairs=2)

        def f(scale):
            k = _cf.contact_stiffness(geom, _cf.contact_forces(geom, scale * y, p), p)
            return jnp.sum(k.ks) + jnp.sum(k.s) + jnp.sum(k.kt)

        assert bool(jnp.all(_cf.contact_forces(geom, s0 * y, p).sliding))
        value, g = f(jnp.asarray(s0)), jax.jacfwd(f)(jnp.asarray(s0))
        assert np.isfinite(float(value)) and np.isfinite(float(g))
        check_grads(f, (jnp.asarray(s0 + 0.5),), order=1, modes=["fwd"], eps=1e-6)
    assert float(_cf.contact_stiffness(geom, _cf.contact_forces(geom, 0.0 * y, frictionless), frictionless).ks[0]) == 0
