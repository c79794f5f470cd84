"""Cluster block-Jacobi preconditioner (jaxsusp.clusters): exact cluster blocks,
cluster sizes, CG to the same solution, forward-mode derivatives."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxsusp import clusters as _cl
from jaxsusp import solve as _solve
from jaxsusp.hydrodynamics import NearField, near_field_model

N = 14
_MODEL = near_field_model(jnp.ones(N), lubrication=False)


def _system(seed=0, stiff=200.0):
    """Drag + pair blocks of a chain 0-1-...-7 of stiff pairs plus weak random pairs."""
    rng = np.random.default_rng(seed)
    drag = np.concatenate([np.full((N, 3), 6 * np.pi), np.full((N, 3), 8 * np.pi)], 1)
    pairs = [(k, k + 1, stiff) for k in range(7)]
    for _ in range(10):
        a, b = sorted(rng.choice(N, 2, replace=False))
        pairs.append((a, b, 0.2))
    pairs.append((N, N, 0.0))  # padding slot (i = j = N, zero block)
    i = np.array([p[0] for p in pairs], np.int32)
    j = np.array([p[1] for p in pairs], np.int32)
    fu = np.zeros((len(pairs), 12, 12))
    for k, (a, b, s) in enumerate(pairs):
        if a == b:
            continue
        g = rng.normal(size=(3, 12))
        g[:, 6:] = -g[:, :6]  # relative motion: the rigid pair motion is soft
        fu[k] = s * g.T @ g / 3.0
    return drag, i, j, fu


def _dense(i, j, fu):
    """The system as a dense (6N, 6N) matrix (the drag of unit spheres, as _system's)."""
    return np.asarray(_MODEL.dense(NearField(jnp.asarray(i), jnp.asarray(j), jnp.asarray(fu), None, None, None, None)))


def _diag(a):
    return np.stack([a[6 * k:6 * k + 6, 6 * k:6 * k + 6] for k in range(N)])


@pytest.mark.parametrize("rounds", [1, 2, 3])
def test_clusters_follow_strong_pairs_and_respect_the_size_cap(rounds):
    drag, i, j, fu = _system()
    a = _dense(i, j, fu)
    diag = jnp.asarray(_diag(a))
    s = _cl._pair_strength(diag, jnp.asarray(i), jnp.asarray(j), jnp.asarray(fu))
    lab = np.asarray(_cl.cluster_labels(s, jnp.asarray(i), jnp.asarray(j), N, rounds, 0.05))
    sizes = np.bincount(lab, minlength=N)
    assert sizes.max() <= 2**rounds
    # A cluster is connected through strong pairs only (the weak ones are below the threshold).
    strong = {(a_, b_) for a_, b_, w in zip(i, j, np.asarray(s)) if w > 0.05}
    assert all(w < 0.05 for a_, b_, w in zip(i, j, np.asarray(s)) if a_ != b_ and (a_, b_) not in strong)
    for c in np.unique(lab):
        members = set(np.nonzero(lab == c)[0])
        if len(members) > 1:
            assert members <= set(range(8)), "only the stiff chain 0..7 clusters"
            seen, todo = set(), [min(members)]
            while todo:
                q = todo.pop()
                seen.add(q)
                todo += [b_ for a_, b_ in strong if a_ == q and b_ in members and b_ not in seen]
                todo += [a_ for a_, b_ in strong if b_ == q and a_ in members and a_ not in seen]
            assert seen == members
        assert lab[min(members)] == min(members)  # label = smallest index
    assert sizes.max() >= 2  # the chain does cluster


@pytest.mark.parametrize("rounds", [1, 2])
def test_preconditioner_is_the_exact_inverse_of_the_cluster_blocks(rounds):
    drag, i, j, fu = _system(1)
    a = _dense(i, j, fu)
    diag = jnp.asarray(_diag(a))
    m_inv = _cl.cluster_block_jacobi(diag, jnp.asarray(i), jnp.asarray(j), jnp.asarray(fu), rounds=rounds)
    s = _cl._pair_strength(diag, jnp.asarray(i), jnp.asarray(j), jnp.asarray(fu))
    lab = np.asarray(_cl.cluster_labels(s, jnp.asarray(i), jnp.asarray(j), N, rounds, 0.05))
    # Block-diagonal part of A over the clusters, inverted densely.
    dof_lab = np.repeat(lab, 6)
    m = np.where(dof_lab[:, None] == dof_lab[None, :], a, 0.0)
    r = np.random.default_rng(2).normal(size=(N, 6))
    want = np.linalg.solve(m, r.reshape(-1)).reshape(N, 6)
    np.testing.assert_allclose(np.asarray(m_inv(jnp.asarray(r))), want, rtol=1e-10, atol=1e-12)


def test_cg_reaches_the_same_solution_in_fewer_iterations():
    drag, i, j, fu = _system(3, stiff=2000.0)
    a = jnp.asarray(_dense(i, j, fu))
    diag = jnp.asarray(_diag(np.asarray(a)))
    b = jnp.asarray(np.random.default_rng(4).normal(size=(N, 6)))
    apply = lambda v: (a @ v.reshape(-1)).reshape(N, 6)  # noqa: E731
    x_bj, info_bj = _solve.pcg(apply, b, _solve.block_jacobi(diag), tol=1e-10, maxiter=2000)
    x_cl, info_cl = _solve.pcg(apply, b, _cl.cluster_block_jacobi(diag, jnp.asarray(i), jnp.asarray(j),
                                                                   jnp.asarray(fu), rounds=3), tol=1e-10, maxiter=2000)
    assert bool(info_bj.converged) and bool(info_cl.converged)
    exact = np.linalg.solve(np.asarray(a), np.asarray(b).reshape(-1)).reshape(N, 6)
    np.testing.assert_allclose(np.asarray(x_cl), exact, rtol=1e-7, atol=1e-9)
    assert int(info_cl.iterations) < int(info_bj.iterations)


def test_forward_derivative_through_cg_with_cluster_preconditioner():
    jax.config.update("jax_enable_x64", True)
    drag, i, j, fu0 = _system(5)
    b = jnp.asarray(np.random.default_rng(6).normal(size=(N, 6)))
    ii, jj = jnp.asarray(i), jnp.asarray(j)

    def solve(scale):
        fu = jnp.asarray(fu0) * scale
        diag = jnp.asarray(np.diag(drag.reshape(-1)).reshape(N, 6, N, 6)[np.arange(N), :, np.arange(N), :])
        diag = diag.at[ii].add(fu[:, :6, :6], mode="drop").at[jj].add(fu[:, 6:, 6:], mode="drop")
        dr = jnp.asarray(drag)

        def apply(v):
            g = jnp.concatenate([v[jnp.minimum(ii, N - 1)], v[jnp.minimum(jj, N - 1)]], 1)
            fp = jnp.einsum("pkl,pl->pk", fu, g)
            return (dr * v).at[ii].add(fp[:, :6], mode="drop").at[jj].add(fp[:, 6:], mode="drop")

        x, _ = _solve.pcg(apply, b, _cl.cluster_block_jacobi(diag, ii, jj, fu, rounds=2), tol=1e-13, maxiter=500)
        return jnp.sum(x * jnp.arange(6.0))

    check_grads(solve, (jnp.asarray(1.3),), order=1, modes=["fwd"], eps=1e-5, atol=1e-6, rtol=1e-5)
