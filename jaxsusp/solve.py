"""Matrix-free preconditioned conjugate gradients with convergence information.

``jax.scipy.sparse.linalg.cg`` returns no convergence information, so a failure
would be silent (docs/numerics.md, "The velocity solve"); this solver reports iterations, the relative
residual and a converged flag, as traced values the caller checks outside jit.
The loop is a ``lax.while_loop``: forward-mode differentiation (``jax.jvp``,
``jax.jacfwd``) goes through it, which is what the inverse problem uses.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["SolveInfo", "pcg", "block_jacobi", "cholesky_solve", "with_direct_fallback"]


class SolveInfo(NamedTuple):
    """Convergence report of one linear solve (traced scalars).

    iterations: number of CG iterations taken.
    residual: final relative residual |b - A x| / |b| (0 when b = 0).
    converged: residual <= tol.
    """

    iterations: jax.Array
    residual: jax.Array
    converged: jax.Array


def _dot(a, b):
    return jnp.vdot(a.ravel(), b.ravel())


def pcg(
    apply_a: Callable,
    b: jax.Array,
    precondition: Callable,
    x0: jax.Array | None = None,
    tol: float = 1e-8,
    maxiter: int = 500,
    true_residual: bool = True,
):
    """Solve A x = b for symmetric positive-definite A, matrix-free.

    Args:
      apply_a: x -> A x (same shape as b).
      b: right-hand side, any shape.
      precondition: r -> M^-1 r, M symmetric positive definite.
      x0: initial guess (warm start from the previous step is cheap and good);
        None: zero, with no product for its residual.
      tol: relative residual target.
      maxiter: iteration cap (static).
      true_residual: report |b - A x| recomputed at the end (one product more);
        False: the recursive residual, for short inner solves (a
        preconditioner) where a product is a large share of the cost.
    Returns:
      (x, SolveInfo).
    """
    x = jnp.zeros_like(b) if x0 is None else x0
    b_norm = jnp.sqrt(_dot(b, b))
    # A zero right-hand side has the zero solution; keep the ratio finite.
    scale = jnp.where(b_norm > 0, b_norm, 1.0)
    r = b if x0 is None else b - apply_a(x)
    z = precondition(r)
    p = z
    rz = _dot(r, z)

    def cond(c):
        k, x, r, z, p, rz = c
        return (k < maxiter) & (jnp.sqrt(_dot(r, r)) > tol * scale)

    def body(c):
        k, x, r, z, p, rz = c
        ap = apply_a(p)
        pap = _dot(p, ap)
        alpha = rz / jnp.where(pap != 0, pap, 1.0)
        x = x + alpha * p
        r = r - alpha * ap
        z = precondition(r)
        rz_new = _dot(r, z)
        beta = rz_new / jnp.where(rz != 0, rz, 1.0)
        p = z + beta * p
        return k + 1, x, r, z, p, rz_new

    k, x, r, _, _, _ = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), x, r, z, p, rz))
    if true_residual:
        # Recomputed: the recursive residual drifts in long solves.
        r = b - apply_a(x)
    res = jnp.sqrt(_dot(r, r)) / scale
    res = jnp.where(b_norm > 0, res, 0.0)
    return x, SolveInfo(k, res, res <= 10 * tol)


def block_jacobi(blocks: jax.Array) -> Callable:
    """Preconditioner from per-particle diagonal blocks.

    Args:
      blocks: (N, m, m) symmetric positive-definite diagonal blocks of A.
    Returns:
      r -> M^-1 r for r of shape (N, m), with M = blockdiag(blocks).
    """
    inv = jnp.linalg.inv(blocks)
    return lambda r: jnp.einsum("nij,nj->ni", inv, r)


def cholesky_solve(a: jax.Array, b: jax.Array, tol: float):
    """Direct solve of A x = b, A (n, n) symmetric positive definite, b any shape of
    n entries; SolveInfo with iterations 0 and the true relative residual."""
    x = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b.reshape(-1)).reshape(b.shape)
    b_norm = jnp.sqrt(_dot(b, b))
    r = b.reshape(-1) - a @ x.reshape(-1)
    res = jnp.where(b_norm > 0, jnp.sqrt(_dot(r, r)) / jnp.where(b_norm > 0, b_norm, 1.0), 0.0)
    # NaN (a failed factorisation) compares False: reported as not converged.
    return x, SolveInfo(jnp.zeros((), jnp.int32), res, res <= 10 * tol)


def with_direct_fallback(iterative: Callable, dense: Callable, tol: float, member_axis: str | None = None) -> Callable:
    """b, x0 -> (x, SolveInfo, used_direct): the iterative solve, and where it did
    not converge a dense Cholesky solve of the same system (small systems only:
    ``dense()`` builds the (n, n) matrix, in the untaken branch at no cost).
    The iteration count of the failed attempt is kept in the report.

    member_axis: the name of a ``jax.vmap`` axis of members (jaxsusp.members)
    or None. Under vmap a per-member predicate turns the branch into a select
    that factorises in every solve; with the axis named, the branch is taken
    when any member's solve failed and only those members keep its result, so
    each member gets what it would get alone."""

    def solve(b, x0):
        x, info = iterative(b, x0)
        failed = ~info.converged

        def direct(_):
            xd, infod = cholesky_solve(dense(), b, tol)
            out = (xd, infod._replace(iterations=info.iterations))
            if member_axis is None:
                return out
            return jax.tree_util.tree_map(lambda d, a: jnp.where(failed, d, a), out, (x, info))

        need = failed if member_axis is None else jax.lax.pmax(failed.astype(jnp.int32), member_axis) > 0
        x, info = jax.lax.cond(need, direct, lambda _: (x, info), None)
        return x, info, failed

    return solve
