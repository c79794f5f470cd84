"""Two-level preconditioner (jaxsusp.two_level): the cells' rigid motions, the
Galerkin coarse operator, symmetry, fewer iterations to the same solution,
forward-mode derivatives, and the simulation's solves unchanged."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxsusp import solve as _solve
from jaxsusp import two_level as _tl
from jaxsusp.hydrodynamics import NearField, near_field_model
from jaxsusp.neighbours import box_matrix

N = 60
L = 7.0
# Unit spheres' drag (6 pi, 8 pi); the pair blocks are the tests' own.
_model = near_field_model(jnp.ones(N), lubrication=False)


def _network(seed=0, stiff=400.0, offset=0.3):
    """Drag plus a percolating network of stiff pairs that resist only the pair's
    relative translation (as squeeze lubrication does): collective translations of
    connected groups are soft, the low modes block Jacobi leaves. Returns
    (u, box, x, the operator split as the solver uses it, its dense matrix)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, 1.0, (N, 3))
    box = np.asarray(box_matrix(L, offset))
    x = u @ box.T
    pairs = []
    for a in range(N):
        for b in range(a + 1, N):
            du = u[b] - u[a]
            du -= np.round(du)
            r = box @ du
            if np.linalg.norm(r) < 2.6:
                pairs.append((a, b, r / np.linalg.norm(r)))
    pairs.append((N, N, np.zeros(3)))                     # padding slot (i = j = N, zero block)
    i = np.array([p[0] for p in pairs], np.int32)
    j = np.array([p[1] for p in pairs], np.int32)
    fu = np.zeros((len(pairs), 12, 12))
    for k, (a, b, n) in enumerate(pairs):
        if a == b:
            continue
        kk = stiff * (np.outer(n, n) + 0.05 * np.eye(3))
        blk = np.zeros((12, 12))
        blk[0:3, 0:3] = blk[6:9, 6:9] = kk
        blk[0:3, 6:9] = blk[6:9, 0:3] = -kk
        fu[k] = blk
    nf = NearField(jnp.asarray(i), jnp.asarray(j), jnp.asarray(fu), None, None, None, None)
    return u, box, x, _model.split(nf), np.asarray(_model.dense(nf))


# The product of a SplitOperator (it reads nothing of the model but the operator).
_apply = _model.apply_split


def _dense(op):
    """(6 N, 6 N) matrix of a SplitOperator, column by column of its product."""
    eye = jnp.eye(6 * N).reshape(6 * N, N, 6)
    return np.asarray(jax.vmap(lambda e: _apply(op, e).reshape(-1))(eye)).T


def test_cell_rigid_motion():
    """W_i (U, Omega) = (U + Omega x (x_i - x_c), Omega), x_c the centre of i's cell."""
    u, box, x, _, _ = _network()
    sp = _tl.rigid_cells(jnp.asarray(u), jnp.asarray(box), 2)
    assert sp.n_cells == 8
    cell = np.asarray(sp.cell)
    ijk = np.stack([cell // 4, (cell // 2) % 2, cell % 2], 1)
    np.testing.assert_array_equal(ijk, np.floor(u * 2).astype(int))
    rng = np.random.default_rng(3)
    uu, om = rng.normal(size=3), rng.normal(size=3)
    v = np.einsum("nab,b->na", np.asarray(_tl.rigid_maps(sp)), np.r_[uu, om])
    centre = ((ijk + 0.5) / 2) @ box.T
    np.testing.assert_allclose(v[:, :3], uu + np.cross(om, x - centre), atol=1e-12)
    np.testing.assert_allclose(v[:, 3:], np.broadcast_to(om, (N, 3)), atol=1e-14)
    with pytest.raises(ValueError, match="cells_per_side"):
        _tl.rigid_cells(jnp.asarray(u), jnp.asarray(box), 0)
    with pytest.raises(ValueError, match="motions"):
        _tl.rigid_cells(jnp.asarray(u), jnp.asarray(box), 2, motions=4)


@pytest.mark.parametrize("motions", [6, 3])
@pytest.mark.parametrize("cells", [1, 2, 3])
def test_coarse_operator_is_the_galerkin_product(cells, motions):
    """W^T A W with W the rigid maps (6 motions) or their translation columns (3)."""
    u, box, _, op, a = _network(1)
    # A non-symmetric rotational coupling, so that the translation block is not all of A.
    # (Padding slots keep their zero blocks, as the solver's do.)
    real = (np.asarray(op.i) < N).astype(float)
    op = op._replace(upper_t=op.upper_t.at[0:3, 3:6].add(7.0 * real), diag=op.diag.at[:, 0:3, 3:6].add(-2.0))
    a = _dense(op)
    sp = _tl.rigid_cells(jnp.asarray(u), jnp.asarray(box), cells, motions)
    assert sp.motions == motions
    w = np.zeros((6 * N, motions * sp.n_cells))
    maps = np.asarray(_tl.rigid_maps(sp))[:, :, :motions]
    for q, c in enumerate(np.asarray(sp.cell)):
        w[6 * q:6 * q + 6, motions * c:motions * c + motions] = maps[q]
    want = w.T @ a @ w
    got = np.asarray(_tl.coarse_operator(op, sp))
    assert got.shape == (motions * sp.n_cells,) * 2
    occupied = np.repeat(np.bincount(np.asarray(sp.cell), minlength=sp.n_cells) > 0, motions)
    np.testing.assert_allclose(got[np.ix_(occupied, occupied)], want[np.ix_(occupied, occupied)],
                               rtol=1e-12, atol=1e-10 * np.abs(want).max())
    # Empty cells (3^3 cells for 60 particles leave some): identity, decoupled.
    np.testing.assert_array_equal(got[np.ix_(~occupied, ~occupied)], np.eye(int((~occupied).sum())))
    np.testing.assert_array_equal(got[np.ix_(~occupied, occupied)], 0.0)


@pytest.mark.parametrize("motions, fewer", [(6, 0.6), (3, 0.7)])
def test_preconditioner_is_symmetric_and_cuts_iterations_to_the_same_solution(motions, fewer):
    u, box, _, op, a = _network(2)
    bj = _solve.block_jacobi(op.diag)
    m = _tl.two_level_preconditioner(op, bj, _tl.rigid_cells(jnp.asarray(u), jnp.asarray(box), 3, motions))
    rng = np.random.default_rng(4)
    p, q = jnp.asarray(rng.normal(size=(N, 6))), jnp.asarray(rng.normal(size=(N, 6)))
    np.testing.assert_allclose(float(jnp.sum(p * m(q))), float(jnp.sum(q * m(p))), rtol=1e-12)
    assert float(jnp.sum(p * m(p))) > 0.0
    b = jnp.asarray(rng.normal(size=(N, 6)))
    want = np.linalg.solve(a, np.asarray(b).reshape(-1)).reshape(N, 6)
    apply = lambda v: _apply(op, v)  # noqa: E731
    x_bj, info_bj = _solve.pcg(apply, b, bj, tol=1e-10, maxiter=2000)
    x_tl, info_tl = _solve.pcg(apply, b, m, tol=1e-10, maxiter=2000)
    assert bool(info_bj.converged) and bool(info_tl.converged)
    for x in (x_bj, x_tl):
        np.testing.assert_allclose(x, want, rtol=0, atol=1e-8 * np.abs(want).max())
    # The network's collective translations are what the cells' rigid motions remove.
    assert int(info_tl.iterations) < fewer * int(info_bj.iterations), (int(info_tl.iterations), int(info_bj.iterations))
    # Non-symmetric operator (BiCGStab, right-preconditioned): the same map works.
    x_bi, info_bi = _solve.bicgstab(apply, b, m, tol=1e-10, maxiter=2000)
    assert bool(info_bi.converged)
    np.testing.assert_allclose(x_bi, want, rtol=0, atol=1e-8 * np.abs(want).max())


def test_forward_derivative_through_the_preconditioned_solve():
    """d/ds of the solution with the network's stiffness scaled by s, through the
    iterations and the coarse inverse, against finite differences."""
    u, box, _, op, _ = _network(5)
    sp = _tl.rigid_cells(jnp.asarray(u), jnp.asarray(box), 2)
    b = jnp.asarray(np.random.default_rng(6).normal(size=(N, 6)))
    drag = jax.vmap(jnp.diag)(jnp.concatenate([jnp.full((N, 3), 6 * jnp.pi), jnp.full((N, 3), 8 * jnp.pi)], 1))

    def solve(s):
        o = op._replace(diag=drag + s * (op.diag - drag), upper_t=s * op.upper_t, lower_t=s * op.lower_t)
        m = _tl.two_level_preconditioner(o, _solve.block_jacobi(o.diag), sp)
        x, _ = _solve.pcg(lambda v: _apply(o, v), b, m, tol=1e-13, maxiter=3000)
        return jnp.sum(x * x)

    check_grads(solve, (jnp.asarray(0.7),), order=1, modes=["fwd"], atol=1e-7, rtol=1e-5)


@pytest.fixture(scope="module")
def sheared_scene():
    """A 60-particle LF-DEM-like scene after 0.3 strain with block Jacobi, and the
    next 0.02 strain from there (cg_tol 1e-10, so that the preconditioners'
    trajectories agree to far below the comparison's tolerance)."""
    from jaxsusp.neighbours import advance_until
    from jaxsusp.packing import random_packing
    from jaxsusp.scene import Scene
    from jaxsusp.simulate import make_simulation

    scene = Scene(0.45, n_particles=60, mu=("constant", 1.0), reduced_shear_rate=1.0, seed=0)
    x, _ = random_packing(scene)
    bj = make_simulation(scene, cg_tol=1e-10)
    _, st, _ = advance_until(bj, bj.init(x / scene.box_length), bj.params, 0.3)
    s0 = float(st.strain)
    _, end, stats = advance_until(bj, st, bj.params, s0 + 0.02)
    return scene, st, end, stats


@pytest.mark.parametrize("motions", [6, 3])
def test_simulation_takes_the_same_steps_in_fewer_iterations(sheared_scene, motions):
    """make_simulation(preconditioner="two_level"): the same steps, positions and
    viscosity as block Jacobi to the solver tolerance, in fewer iterations."""
    from jaxsusp.neighbours import advance_until
    from jaxsusp.simulate import make_simulation

    scene, st, end_bj, stats_bj = sheared_scene
    sim = make_simulation(scene, cg_tol=1e-10, preconditioner="two_level", coarse_cells=2, coarse_motions=motions)
    _, end, stats = advance_until(sim, st, sim.params, float(st.strain) + 0.02)
    assert int(stats.steps) == int(stats_bj.steps)
    assert int(stats.direct_solves) == 0 == int(stats_bj.direct_solves)
    np.testing.assert_allclose(np.asarray(end.u), np.asarray(end_bj.u), rtol=0, atol=1e-9)
    assert float(stats.mean["eta"]) == pytest.approx(float(stats_bj.mean["eta"]), rel=1e-7)
    assert float(stats_bj.mean["contact_number"]) > 1.0                   # a contact network to precondition
    assert int(stats.total_iterations) < 0.9 * int(stats_bj.total_iterations), (
        int(stats.total_iterations), int(stats_bj.total_iterations))
