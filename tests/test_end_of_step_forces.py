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
    automatic one: the linearised forces would open and slide contacts past the law
    (counted below); what the evaluation returns and averages obeys it."""
    scene = Scene(phi=0.5, n_particles=40, mu=("brizmer",), reduced_shear_rate=0.01, seed=3)
    sim = make_simulation(scene)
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
    geom_all = jax.jit(geometry)(st)  # jitted: op by op, the solve took half a minute
    dt = 20.0 * float(jax.jit(control.implicit_step)(st, p, geom_all))
    ev = jax.jit(evaluate)(st, p, dt, geom_all)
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
    # Without the projection (the linearised forces) the law is broken on this state.
    cf0 = _cf.contact_forces(ev.geom, st.y[jnp.minimum(ev.slots, st.y.shape[0] - 1)], p)
    k = _cf.contact_stiffness(ev.geom, cf0, p)
    fn_lin = cf0.fn + dt * k.kn * _cf.normal_velocity(ev.geom, ev.v, ev.gammadot)
    ft_lin = cf0.ft - dt * k.kt[:, None] * _cf.contact_velocity(ev.geom, ev.v, ev.gammadot)
    lim_lin = p.friction_law.threshold(jnp.maximum(fn_lin, 0.0), p.lc)
    broken = np.asarray(cf0.closed & ((fn_lin < 0) | (jnp.linalg.norm(ft_lin, axis=1) > lim_lin * (1 + 1e-9))))
    assert broken.sum() > 0
