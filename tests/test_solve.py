"""The near-field solve's building blocks (docs/numerics.md "The velocity solve"):
the split form of R_FU that CG multiplies by (jaxsusp.hydrodynamics.SplitOperator)
is the same operator as the pair form and the dense matrix, with the same
derivatives; the lean PCG of short inner solves (no product for a zero start,
no recomputed residual) returns the solution of the full one."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import hydrodynamics, neighbours
from jaxsusp import solve as _solve
from jaxsusp.packing import random_packing
from jaxsusp.scene import Scene

N = 40


@pytest.fixture(scope="module")
def lubricated():
    """Near-field operator of a random packing at phi = 0.45 (bidisperse, lubrication
    cut-off 0.5): a packed pair list with padding slots, as the solve sees it."""
    scene = Scene(phi=0.45, n_particles=N, mu=("constant", 1.0), reduced_shear_rate=1.0)
    x, radii = random_packing(scene)
    radii = jnp.asarray(radii)
    L = scene.box_length
    ii, jj = np.triu_indices(N, 1)
    idx = jnp.asarray(np.stack([np.r_[ii, N, N], np.r_[jj, N, N]]).astype(np.int32))
    hydro = hydrodynamics.near_field_model(radii, lubrication=True, gap_cutoff=0.5)

    def operator(u):
        geom = neighbours.pair_geometry(u, radii, idx, L, 0.1, jnp.inf)
        geom = geom._replace(mask=geom.mask & (geom.gap < 0.25 * (geom.a_i + geom.a_j)))
        packed, _, overflow = neighbours.pairs_in_range(geom, 160)
        assert not bool(overflow)
        return hydro.assemble(packed)

    u = jnp.asarray(x / L)
    nf = operator(u)
    assert int(jnp.sum(nf.fu[:, 0, 0] != 0)) > 10, "the fixture needs pairs in range"
    return hydro, operator, u, nf


def test_split_operator_is_the_pair_operator_and_the_dense_matrix(lubricated):
    hydro, _, _, nf = lubricated
    v = jnp.asarray(np.random.default_rng(0).normal(size=(N, 6)))
    split = hydro.split(nf)
    y_split = hydro.apply_split(split, v)
    np.testing.assert_allclose(y_split, hydro.apply(nf, v), rtol=1e-12, atol=1e-12 * float(jnp.abs(y_split).max()))
    y_dense = (hydro.dense(nf) @ v.reshape(-1)).reshape(N, 6)
    np.testing.assert_allclose(y_split, y_dense, rtol=1e-12, atol=1e-12 * float(jnp.abs(y_split).max()))
    # Its diagonal is the block-Jacobi blocks; without pairs it is the drag.
    np.testing.assert_array_equal(split.diag, hydro.diagonal_blocks(nf))
    drag_only = hydro.split(None)
    np.testing.assert_allclose(hydro.apply_split(drag_only, v), hydro.apply(None, v), rtol=1e-15)


def test_split_operator_with_factored_springs_is_the_unfolded_sum(lubricated):
    """Springs in factored form (contact_forces.SpringBlocks, a non-symmetric H as the
    load coupling makes it) added block by block give the split operator of the
    lubrication plus the unfolded (P, 12, 12) springs; without lubrication too."""
    from jaxsusp.contact_forces import SpringBlocks
    hydro, _, _, nf = lubricated
    rng = np.random.default_rng(4)
    p = nf.fu.shape[0]
    springs = SpringBlocks(nf.i, nf.j, jnp.asarray(rng.normal(size=(p, 6, 6))),
                           jnp.asarray(np.c_[np.ones((p, 3)), rng.uniform(1, 1.4, (p, 1)).repeat(3, 1)]),
                           jnp.asarray(np.c_[-np.ones((p, 3)), rng.uniform(1, 1.4, (p, 1)).repeat(3, 1)])).scaled(0.3)
    full = springs.full()
    assert float(jnp.abs(full - jnp.swapaxes(full, 1, 2)).max()) > 0.1    # not symmetric
    for lub in (nf, None):
        want = hydro.split(nf._replace(fu=nf.fu + full) if lub is not None
                           else hydrodynamics.NearField(nf.i, nf.j, full, None, None, None, None))
        got = hydro.split(lub, springs=springs)
        for name in ("diag", "upper", "lower"):
            np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-13,
                                       atol=1e-13 * float(jnp.abs(getattr(want, name)).max()))
        np.testing.assert_array_equal(got.i, want.i)
    with pytest.raises(ValueError, match="diag"):
        hydro.split(nf, diag=want.diag, springs=springs)


def test_split_operator_has_the_pair_operators_derivative(lubricated):
    """Forward mode through the assembly in the positions: both forms give the same tangent."""
    hydro, operator, u, _ = lubricated
    v = jnp.asarray(np.random.default_rng(1).normal(size=(N, 6)))
    du = jnp.asarray(np.random.default_rng(2).normal(size=u.shape)) * 1e-3
    _, t_split = jax.jvp(lambda u_: hydro.apply_split(hydro.split(operator(u_)), v), (u,), (du,))
    _, t_pair = jax.jvp(lambda u_: hydro.apply(operator(u_), v), (u,), (du,))
    assert float(jnp.abs(t_pair).max()) > 0
    np.testing.assert_allclose(t_split, t_pair, rtol=1e-10, atol=1e-10 * float(jnp.abs(t_pair).max()))


def test_lean_pcg_matches_the_full_one(lubricated):
    """x0 = None (no product for the start) and true_residual=False (the recursive
    residual reported) give the iterates of a zero start with the true residual."""
    hydro, _, _, nf = lubricated
    split = hydro.split(nf)
    apply = jax.jit(lambda v: hydro.apply_split(split, v))
    precond = _solve.block_jacobi(split.diag)
    b = jnp.asarray(np.random.default_rng(3).normal(size=(N, 6)))
    products = []

    def counted(v):
        products.append(1)
        return apply(v)

    for tol in (0.5, 1e-10):
        x_full, info_full = _solve.pcg(apply, b, precond, x0=jnp.zeros_like(b), tol=tol, maxiter=300)
        x_lean, info_lean = _solve.pcg(apply, b, precond, tol=tol, maxiter=300, true_residual=False)
        assert int(info_lean.iterations) == int(info_full.iterations)
        np.testing.assert_allclose(x_lean, x_full, rtol=1e-12, atol=1e-14 * float(jnp.abs(x_full).max()))
        assert bool(info_lean.converged)
        # The recursive residual is the true one up to its drift (rounding, ~kappa eps).
        true = float(jnp.linalg.norm(b - apply(x_lean)) / jnp.linalg.norm(b))
        assert abs(float(info_lean.residual) - true) <= 1e-2 * true + 1e-13
    # Traced once each: the lean solve traces the product only inside the loop.
    products.clear()
    _solve.pcg(counted, b, precond, tol=0.5, maxiter=5, true_residual=False)
    lean = len(products)
    products.clear()
    _solve.pcg(counted, b, precond, x0=jnp.zeros_like(b), tol=0.5, maxiter=5)
    assert lean == len(products) - 2


def test_pcg_of_a_zero_right_hand_side_is_zero(lubricated):
    hydro, _, _, nf = lubricated
    split = hydro.split(nf)
    x, info = _solve.pcg(lambda v: hydro.apply_split(split, v), jnp.zeros((N, 6)), _solve.block_jacobi(split.diag),
                         tol=1e-6, maxiter=10, true_residual=False)
    assert float(jnp.abs(x).max()) == 0.0
    assert int(info.iterations) == 0 and float(info.residual) == 0.0 and bool(info.converged)
