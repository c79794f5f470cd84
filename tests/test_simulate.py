"""The sheared suspension: balance, conservation, stress, control modes, reversibility,
folding, determinism and compilation (paper section 2; DESIGN.md)."""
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
    sim = make_simulation(scene)
    st = _sheared_state(sim, scene, 0.3)
    ev = sim.evaluate(st, sim.params)
    assert int(ev.info["n_contacts"]) > 0, "the fixture needs closed contacts"
    return scene, sim, st, ev


def test_force_and_torque_balance(dense):
    """F_h + F_c = 0 and T_h + T_c = 0 on every particle (eqs 2.1, 2.2)."""
    _, _, _, ev = dense
    assert bool(ev.info["converged"])
    assert float(ev.info["balance"]) < 1e-7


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
    ssim = make_simulation(s_scene)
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
