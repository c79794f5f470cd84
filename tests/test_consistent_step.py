"""The implicit step's two consistency options (make_simulation(load_coupling=,
lubrication_midpoint=); docs/numerics.md "Consistent implicit step"): the contacts'
load coupling and its non-symmetric solvers, and lubrication evaluated at the
predicted midpoint of the step."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from _derivatives import eta_log_lc_derivative
from jaxsusp import contact_forces as _cf
from jaxsusp import neighbours as _nb
from jaxsusp import solve as _solve
from jaxsusp import velocity as _vel
from jaxsusp.neighbours import advance_until
from jaxsusp.packing import random_packing
from jaxsusp.scene import Scene
from jaxsusp.simulate import make_simulation
from test_end_of_step_forces import _sliding_pairs


@pytest.mark.parametrize("law", [("constant", 1.0), ("brizmer",)])
@pytest.mark.parametrize("sliding", [True, False])
def test_load_coupling_makes_the_tangential_force_second_order_under_compression(law, sliding):
    """A contact compressed at d(delta)/dt = w while it slips: a sticking force -kt y
    grows with kt(Fn, delta), a sliding one -mu(Fn) Fn s with its limit (slip outward
    along s keeps it sliding). With the load coupling (ContactStiffness.c) the
    linearised force is second-order accurate (log-log slope 2); without it first order."""
    p = Scene(phi=0.45, n_particles=40, mu=law, reduced_shear_rate=1.0).params()
    geom, y = _sliding_pairs(p)
    if not sliding:
        y = 1e-5 * y
    cf = _cf.contact_forces(geom, y, p)
    assert bool(jnp.all((cf.sliding == sliding) & cf.closed))
    coupled = _cf.contact_stiffness(geom, cf, p, load_coupling=True)
    plain = _cf.contact_stiffness(geom, cf, p)
    assert bool(jnp.all(plain.c == 0)) and bool(jnp.all(jnp.linalg.norm(coupled.c, axis=1) > 0))
    w = jnp.full(geom.gap.shape, 1.0)
    u = jax.random.normal(jax.random.PRNGKey(5), y.shape)
    u = u - jnp.sum(u * geom.n, 1, keepdims=True) * geom.n
    if sliding:  # outward slip along the spring, well past the re-stick threshold
        u = u + 50.0 * coupled.s
    scale = float(jnp.max(jnp.linalg.norm(cf.y, axis=1)))
    steps = np.array([4e-3, 2e-3, 1e-3, 5e-4]) * min(float(p.hr), scale)
    err = {True: [], False: []}
    for h in steps:
        moved = geom._replace(gap=geom.gap - h * w, dist=geom.dist - h * w)
        exact = _cf.contact_forces(moved, cf.y + h * u, p).ft
        for on, k in ((True, coupled), (False, plain)):
            lin = cf.ft + h * _cf.tangential_force_rate(k, u, w)
            err[on].append(float(jnp.max(jnp.linalg.norm(exact - lin, axis=1))))
    slope = {on: np.polyfit(np.log(steps), np.log(e), 1)[0] for on, e in err.items()}
    assert abs(slope[True] - 2.0) < 0.15, (slope, err)
    assert abs(slope[False] - 1.0) < 0.1, (slope, err)
    assert err[True][-1] < 0.05 * err[False][-1]

# The rules' linearisation (the scene's default has both options).
PLAIN = dict(load_coupling=False, lubrication_midpoint=False)


def test_coupled_pair_blocks_are_the_spring_rate_and_not_symmetric():
    """The pair blocks with the coupling act on V as minus the rate of the spring
    forces (kc (s.J_t) J_n^T added), and are no longer symmetric."""
    scene = Scene(phi=0.45, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0)
    p = scene.params()
    geom, y = _sliding_pairs(p, n_pairs=3)
    cf = _cf.contact_forces(geom, y, p)
    k = _cf.contact_stiffness(geom, cf, p, load_coupling=True)
    v = jax.random.normal(jax.random.PRNGKey(3), (2, 6))
    blocks = _cf.stiffness_pair_blocks(geom, k)
    pv = jnp.einsum("pkl,pl->pk", blocks, jnp.concatenate([v[geom.i], v[geom.j]], 1))
    got = jnp.zeros_like(v).at[geom.i].add(pv[:, :6]).at[geom.j].add(pv[:, 6:])
    want = -_cf.pair_to_particles(geom, _cf.spring_force_rate(geom, k, v, 0.0), 2)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-10, atol=1e-10 * float(jnp.max(jnp.abs(want))))
    asym = float(jnp.max(jnp.abs(blocks - jnp.swapaxes(blocks, 1, 2))))
    assert asym > 1e-3 * float(jnp.max(jnp.abs(blocks)))


def _nonsymmetric_system(n=60, seed=0):
    """A diagonally dominant non-symmetric (n/6, 6) system and its block-Jacobi preconditioner."""
    key = jax.random.PRNGKey(seed)
    a = jax.random.normal(key, (n, n)) / jnp.sqrt(n) + 3.0 * jnp.eye(n)
    a = a + 0.5 * jnp.triu(jax.random.normal(jax.random.fold_in(key, 1), (n, n))) / jnp.sqrt(n)
    b = jax.random.normal(jax.random.fold_in(key, 2), (n // 6, 6))
    blocks = jnp.stack([a[6 * q:6 * q + 6, 6 * q:6 * q + 6] for q in range(n // 6)])
    apply = lambda x: (a @ x.reshape(-1)).reshape(x.shape)  # noqa: E731
    return a, b, apply, _solve.block_jacobi(blocks)


@pytest.mark.parametrize("method", [_solve.bicgstab, _solve.gmres])
def test_nonsymmetric_solvers_converge_to_the_dense_solution(method):
    a, b, apply, pre = _nonsymmetric_system()
    want = np.linalg.solve(np.asarray(a), np.asarray(b).reshape(-1)).reshape(b.shape)
    for x0 in (None, jnp.asarray(want) + 0.1):
        x, info = method(apply, b, pre, x0=x0, tol=1e-10, maxiter=300)
        assert bool(info.converged) and float(info.residual) <= 1e-9 and int(info.iterations) > 0
        np.testing.assert_allclose(np.asarray(x), want, atol=1e-8 * np.abs(want).max())
    x, info = method(apply, jnp.zeros_like(b), pre, tol=1e-10, maxiter=50)
    assert float(jnp.max(jnp.abs(x))) == 0 and bool(info.converged)
    _, capped = method(apply, b, pre, tol=1e-14, maxiter=2 if method is _solve.bicgstab else 1)
    assert not bool(capped.converged)
    if method is _solve.bicgstab:
        # Without the final product: the same iterate, the recurrence's residual
        # (equal to the true one up to round-off at this tolerance).
        x_t, info_t = method(apply, b, pre, tol=1e-10, maxiter=300)
        x_r, info_r = method(apply, b, pre, tol=1e-10, maxiter=300, true_residual=False)
        np.testing.assert_array_equal(np.asarray(x_r), np.asarray(x_t))
        assert float(info_r.residual) <= 1e-10 and abs(float(info_r.residual) - float(info_t.residual)) < 1e-11


@pytest.mark.parametrize("method", [_solve.bicgstab, _solve.gmres])
@pytest.mark.parametrize("implicit", [False, True])
def test_nonsymmetric_solvers_have_the_solutions_derivative(method, implicit):
    """Forward mode, through the loop or implicitly (solve.implicit_derivative, from a
    warm start): d x / d (scale of the diagonal) against differences."""
    a, b, _, _ = _nonsymmetric_system()

    def solution(c):
        m = a + c * jnp.eye(a.shape[0])
        apply = lambda x: (m @ x.reshape(-1)).reshape(x.shape)  # noqa: E731
        blocks = jnp.stack([m[6 * q:6 * q + 6, 6 * q:6 * q + 6] for q in range(m.shape[0] // 6)])
        if implicit:
            x, info = _solve.implicit_derivative(method, apply, b, _solve.block_jacobi(blocks), x0=0.5 * b,
                                                 tol=1e-13, maxiter=400)
            assert bool(info.converged)
        else:
            x, _ = method(apply, b, _solve.block_jacobi(blocks), tol=1e-13, maxiter=400)
        return x

    check_grads(solution, (jnp.asarray(0.3),), order=1, modes=["fwd"], eps=1e-5, atol=1e-6, rtol=1e-6)


@pytest.fixture(scope="module")
def sheared():
    """Constant mu = 1, phi 0.45, N = 40, Gamma 1: sliding contacts after 0.3 strain."""
    scene = Scene(phi=0.45, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0, seed=1002)
    x, _ = random_packing(scene)
    pre = make_simulation(scene)
    _, st, _ = advance_until(pre, pre.init(x / scene.box_length), pre.params, 0.3)
    return scene, st


def test_coupled_step_solves_the_balance_of_its_linearised_forces(sheared):
    """With the coupling, the iterative (BiCGStab, GMRES) and the dense LU solves give
    the same velocities, and those balance the coupled end-of-step forces."""
    scene, st = sheared
    dt = 2e-3
    sims = {name: make_simulation(scene, cg_tol=1e-11, cg_maxiter=2000, load_coupling=True, lubrication_midpoint=False,
                                  nonsymmetric_solver=name)
            for name in ("bicgstab", "gmres")}
    evs = {name: s.evaluate(st, s.params, dt) for name, s in sims.items()}
    plain = make_simulation(scene, cg_tol=1e-11, cg_maxiter=2000, **PLAIN)
    ev_plain = plain.evaluate(st, plain.params, dt)
    assert int(jnp.sum(ev_plain.contacts.sliding & ev_plain.contacts.closed)) > 0, "needs sliding contacts"
    for ev in evs.values():
        assert bool(ev.info["converged"]) and int(ev.info["direct_solves"]) == 0
    scale = float(jnp.max(jnp.abs(evs["bicgstab"].v)))
    np.testing.assert_allclose(np.asarray(evs["gmres"].v), np.asarray(evs["bicgstab"].v), atol=1e-8 * scale)
    capped = make_simulation(scene, cg_tol=1e-11, cg_maxiter=2, load_coupling=True, lubrication_midpoint=False)
    ev_lu = capped.evaluate(st, capped.params, dt)
    assert int(ev_lu.info["direct_solves"]) == 1 and bool(ev_lu.info["converged"])
    np.testing.assert_allclose(np.asarray(ev_lu.v), np.asarray(evs["bicgstab"].v), atol=1e-8 * scale)
    # The coupling changes the solution: sliding forces follow their loads.
    assert float(jnp.max(jnp.abs(ev_plain.v - evs["bicgstab"].v))) > 1e-6 * scale
    assert float(evs["bicgstab"].info["balance"]) < 1e-8


def test_midpoint_geometry_is_the_pair_geometry_half_a_step_on(sheared):
    """_midpoint_geometry moves every pair by dt/2 at the guess's velocities and the
    affine shear: the same as the pair geometry of positions moved by dt/2 (Lees-Edwards
    offset included), for pairs whose gap does not halve."""
    scene, st = sheared
    sim = make_simulation(scene)
    L = sim.box_length
    radii = jnp.asarray(sim.radii)
    v = 0.3 * jax.random.normal(jax.random.PRNGKey(1), st.v_guess.shape)
    dt, g = 1e-3, float(st.rate)
    geom = _nb.pair_geometry(st.u, radii, _nb.pairs(st.nbrs), L, st.offset, jnp.inf)
    mid = _vel._midpoint_geometry(geom, v, g, dt)
    # Positions moved in the box of the midpoint's offset (the fractional step of
    # the integrator, in the start's box, differs from it at second order).
    binv = jnp.linalg.inv(_nb.box_matrix(L, st.offset + 0.5 * dt * g))
    u_mid = jnp.mod(st.u + 0.5 * dt * v[:, :3] @ binv.T, 1.0)
    moved = _nb.pair_geometry(u_mid, radii, _nb.pairs(st.nbrs), L, st.offset + 0.5 * dt * g, jnp.inf)
    near = np.asarray(geom.mask & (geom.i != geom.j) & (geom.gap < 1.0) & (mid.gap > 0.5 * geom.gap + 1e-9))
    assert near.sum() > 10
    for field in ("r", "dist", "gap"):
        np.testing.assert_allclose(np.asarray(getattr(mid, field))[near], np.asarray(getattr(moved, field))[near],
                                   atol=1e-9)
    # The prediction never closes a gap by more than half.
    fast = _vel._midpoint_geometry(geom, 1e3 * v, g, dt)
    real = np.asarray(geom.mask & (geom.i != geom.j))
    assert np.all(np.asarray(fast.gap)[real] >= 0.5 * np.asarray(geom.gap)[real] - 1e-12)


def test_midpoint_lubrication_changes_only_the_implicit_step(sheared):
    """Without a step (dt None: the explicit evaluation) nothing changes; with one, the
    solve sees the lubrication at the midpoint, and its squeeze defect is the error of
    the predicted midpoint, which vanishes faster than the change over the step."""
    scene, st = sheared
    plain = make_simulation(scene, cg_tol=1e-11, step_tol=1.0, **PLAIN)
    mid = make_simulation(scene, cg_tol=1e-11, step_tol=1.0, load_coupling=False, lubrication_midpoint=True)
    np.testing.assert_array_equal(np.asarray(plain.evaluate(st, plain.params).v), np.asarray(mid.evaluate(st, mid.params).v))
    # The guess: this state's own solution at a short step, so the prediction is good.
    parts = {"plain": [], "mid": []}
    for dt in (1e-3, 5e-4, 2.5e-4):
        guess = dataclasses.replace(st, v_guess=plain.evaluate(st, plain.params, dt).v)
        for name, s in (("plain", plain), ("mid", mid)):
            ev = s.evaluate(guess, s.params, dt)
            parts[name].append(float(ev.info["step_error_squeeze"]))
    assert all(m < 0.2 * p_ for m, p_ in zip(parts["mid"], parts["plain"])), parts
    ev_p = plain.evaluate(st, plain.params, 1e-3)
    ev_m = mid.evaluate(st, mid.params, 1e-3)
    assert float(jnp.max(jnp.abs(ev_p.v - ev_m.v))) > 1e-8


@pytest.mark.parametrize("options", [pytest.param(dict(load_coupling=True, lubrication_midpoint=False),
                                                  marks=pytest.mark.slow),
                                     pytest.param(dict(load_coupling=False, lubrication_midpoint=True),
                                                  marks=pytest.mark.slow),
                                     dict(load_coupling=True, lubrication_midpoint=True)])
def test_forward_derivative_through_consistent_steps_matches_finite_differences(sheared, options):
    """d<eta>/d ln Lc over 0.005 strain of automatic steps: jax.jvp against central differences
    (each option alone: -m slow; both together in the default run)."""
    scene, st = sheared
    sim = make_simulation(scene, cg_tol=1e-11, cg_maxiter=2000, **options)
    _, st, _ = advance_until(sim, st, sim.params, float(st.strain) + 1e-4)
    tangent, fd = eta_log_lc_derivative(sim, st, float(st.strain) + 0.005)
    assert np.isfinite(tangent) and abs(fd) > 1e-2
    assert abs(tangent - fd) < 1e-4 * abs(fd) + 1e-6, (tangent, fd)
