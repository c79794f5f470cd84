"""Matrix-free preconditioned conjugate gradients with convergence information.

``jax.scipy.sparse.linalg.cg`` returns no convergence information, so a failure
would be silent (docs/numerics.md, "The velocity solve"); this solver reports iterations, the relative
residual and a converged flag, as traced values the caller checks outside jit.
The loop is a ``lax.while_loop``: forward-mode differentiation (``jax.jvp``,
``jax.jacfwd``) goes through it, which is what the inverse problem uses.
"""
from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["SolveInfo", "pcg", "fgmres", "gmres", "bicgstab", "implicit_derivative", "block_jacobi", "cholesky_solve", "lu_solve", "with_direct_fallback"]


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


def _dots(a, b, c, d):
    """(a . b, c . d) in one reduction: each reduction is a kernel of its own, and at
    N = 200 a BiCGStab iteration is ~28 us, a few of them kernels' overhead."""
    return jnp.sum(jnp.stack([(a * b).ravel(), (c * d).ravel()]), axis=1)


def _report(r, b, iterations, tol):
    """SolveInfo of residual r for right-hand side b: |r| / |b| (0 when b = 0)."""
    b_norm = jnp.sqrt(_dot(b, b))
    res = jnp.where(b_norm > 0, jnp.sqrt(_dot(r, r)) / jnp.where(b_norm > 0, b_norm, 1.0), 0.0)
    return SolveInfo(iterations, res, res <= 10 * tol)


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
    rz, rr = _dots(r, z, r, r)

    # |r|^2 for the stopping test comes with r . z, in one reduction.
    def cond(c):
        k, x, r, z, p, rz, rr = c
        return (k < maxiter) & (jnp.sqrt(rr) > tol * scale)

    def body(c):
        k, x, r, z, p, rz, rr = c
        ap = apply_a(p)
        pap = _dot(p, ap)
        alpha = rz / jnp.where(pap != 0, pap, 1.0)
        x = x + alpha * p
        r = r - alpha * ap
        z = precondition(r)
        rz_new, rr = _dots(r, z, r, r)
        beta = rz_new / jnp.where(rz != 0, rz, 1.0)
        p = z + beta * p
        return k + 1, x, r, z, p, rz_new, rr

    k, x, r, _, _, _, _ = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), x, r, z, p, rz, rr))
    if true_residual:
        # Recomputed: the recursive residual drifts in long solves.
        r = b - apply_a(x)
    return x, _report(r, b, k, tol)


def _vnorm(x):
    return jnp.sqrt(jnp.sum(x * x))


def fgmres(matvec: Callable, b, precondition: Callable, x0, rtol: float, restart: int, max_restarts: int):
    """Flexible restarted GMRES (Saad 1993) for A x = b, flat vectors.

    Args:
      matvec: x -> A x, (n,) -> (n,).
      b: (n,) right-hand side.
      precondition: r -> (z, counts), z ~ A^-1 r (may vary between calls);
        counts: int array (any fixed shape) of the preconditioner's own work,
        summed over the calls.
      x0: (n,) initial guess, or None: zero, and then no product for the
        initial residual (it is b).
      rtol: stop when the residual estimate |b - A x| <= rtol |b| (may be traced).
      restart: Krylov dimension per cycle (static); max_restarts: cycle cap (static).
    Returns:
      (x, iterations, cycles, counts summed, estimate): estimate is the
      least-squares residual |b - A x| of the last cycle (exact in exact
      arithmetic for a flexible preconditioner too, since A Z = V H holds by
      construction). Gram-Schmidt is classical with one re-orthogonalisation
      (CGS2), vectorised over the masked basis.
    """
    n = b.shape[0]
    b_norm = _vnorm(b)
    target = rtol * jnp.where(b_norm > 0, b_norm, 1.0)
    rows = jnp.arange(restart + 1)

    from_zero = x0 is None
    if x0 is None:
        x0 = jnp.zeros_like(b)

    def residual(x, cycles):
        if not from_zero:
            return b - matvec(x)
        if max_restarts == 1:
            return b
        return jax.lax.cond(cycles == 0, lambda x_: b, lambda x_: b - matvec(x_), x)

    def cycle(carry):
        x, its, cycles, inner, _ = carry
        r = residual(x, cycles)
        beta = _vnorm(r)
        q = r / jnp.where(beta > 0, beta, 1.0)
        basis = jnp.zeros((restart + 1, n), b.dtype).at[0].set(q)
        zs = jnp.zeros((restart, n), b.dtype)
        hess = jnp.zeros((restart, restart), b.dtype)  # R factor after the Givens rotations
        cs = jnp.zeros(restart, b.dtype)
        sn = jnp.zeros(restart, b.dtype)
        g = jnp.zeros(restart + 1, b.dtype).at[0].set(beta)

        def cond(c):
            j, *_, g, _ = c
            return (j < restart) & (jnp.abs(g[j]) > target)

        def body(c):
            # q (= basis[j]) is carried rather than sliced out of the basis: a
            # dynamic slice fused into the spreading would be re-indexed at
            # every grid node (3x its cost).
            j, q, basis, zs, hess, cs, sn, g, inner = c
            z, k = precondition(q)
            w = matvec(z)
            mask = rows <= j
            coef = jnp.where(mask, basis @ w, 0.0)
            w = w - coef @ basis
            coef2 = jnp.where(mask, basis @ w, 0.0)
            w = w - coef2 @ basis
            h_next = _vnorm(w)
            col = (coef + coef2).at[j + 1].set(h_next)
            q = w / jnp.where(h_next > 0, h_next, 1.0)
            basis = basis.at[j + 1].set(q)

            def rotate(i, col):
                a, bb = col[i], col[i + 1]
                on = i < j
                col = col.at[i].set(jnp.where(on, cs[i] * a + sn[i] * bb, a))
                return col.at[i + 1].set(jnp.where(on, -sn[i] * a + cs[i] * bb, bb))

            col = jax.lax.fori_loop(0, restart, rotate, col)
            a, bb = col[j], col[j + 1]
            den = jnp.sqrt(a * a + bb * bb)
            c_j = jnp.where(den > 0, a / jnp.where(den > 0, den, 1.0), 1.0)
            s_j = jnp.where(den > 0, bb / jnp.where(den > 0, den, 1.0), 0.0)
            col = col.at[j].set(den).at[j + 1].set(0.0)
            g = g.at[j + 1].set(-s_j * g[j]).at[j].set(c_j * g[j])
            return (j + 1, q, basis, zs.at[j].set(z), hess.at[:, j].set(col[:restart]),
                    cs.at[j].set(c_j), sn.at[j].set(s_j), g, inner + k)

        j, _, _, zs, hess, _, _, g, inner = jax.lax.while_loop(
            cond, body, (jnp.zeros((), jnp.int32), q, basis, zs, hess, cs, sn, g, inner))
        active = jnp.arange(restart) < j
        tri = jnp.where(active[:, None] & active[None, :], hess, jnp.eye(restart, dtype=b.dtype))
        y = jax.scipy.linalg.solve_triangular(tri, jnp.where(active, g[:restart], 0.0), lower=False)
        return x + y @ zs, its + j, cycles + 1, inner, jnp.abs(g[j])

    def more(carry):
        _, _, cycles, _, estimate = carry
        return (cycles < max_restarts) & (estimate > target)

    zero = jnp.zeros((), jnp.int32)
    counts = jnp.zeros(jax.eval_shape(precondition, b)[1].shape, jnp.int32)
    x, its, cycles, inner, estimate = jax.lax.while_loop(
        more, cycle, (x0, zero, zero, counts, jnp.asarray(jnp.inf, b.dtype)))
    return x, its, cycles, inner, estimate


def gmres(apply_a: Callable, b: jax.Array, precondition: Callable, x0: jax.Array | None = None, tol: float = 1e-8,
          maxiter: int = 500, restart: int = 40):
    """Solve A x = b for a general (non-symmetric) A, matrix-free: restarted
    right-preconditioned GMRES (:func:`fgmres` with a fixed preconditioner).

    Same arguments and SolveInfo as :func:`pcg` (iterations: Krylov vectors
    built, over all cycles; the residual is recomputed at the end); restart:
    Krylov dimension per cycle (static, at most maxiter), cycles up to
    maxiter / restart.
    """
    shape = b.shape
    restart = min(restart, maxiter)
    flat = lambda f: lambda v: f(v.reshape(shape)).reshape(-1)  # noqa: E731
    zero = jnp.zeros((), jnp.int32)
    x, its, _, _, _ = fgmres(flat(apply_a), b.reshape(-1), lambda r: (flat(precondition)(r), zero),
                             None if x0 is None else x0.reshape(-1), tol, restart, max(-(-maxiter // restart), 1))
    x = x.reshape(shape)
    return x, _report(b - apply_a(x), b, its, tol)


def bicgstab(apply_a: Callable, b: jax.Array, precondition: Callable, x0: jax.Array | None = None,
             tol: float = 1e-8, maxiter: int = 500, true_residual: bool = True):
    """Solve A x = b for a general (non-symmetric) A, matrix-free: right-preconditioned
    BiCGStab (van der Vorst 1992), two products and two preconditioner calls per
    iteration, short recurrences. Same arguments and SolveInfo as :func:`pcg`
    (iterations: BiCGStab iterations; with ``true_residual`` the residual is
    recomputed at the end, one product more, else the recurrence's is reported)."""
    x = jnp.zeros_like(b) if x0 is None else x0
    b_norm = jnp.sqrt(_dot(b, b))
    scale = jnp.where(b_norm > 0, b_norm, 1.0)
    r = b if x0 is None else b - apply_a(x)
    r_hat = r
    safe = lambda d: jnp.where(d != 0, d, 1.0)  # noqa: E731
    one = jnp.ones((), b.dtype)
    rr0 = _dot(r, r)

    # r_hat . r (the next rho) and |r|^2 (the stopping test) are computed together
    # at the end of an iteration, t . s and t . t together (measured: 0.94-0.96x
    # the time per iteration at N = 200 and 1000, the same iterates).
    def cond(c):
        k, x, r, p, v, rho, alpha, omega, rho_new, rr = c
        return (k < maxiter) & (jnp.sqrt(rr) > tol * scale)

    def body(c):
        k, x, r, p, v, rho, alpha, omega, rho_new, rr = c
        beta = (rho_new / safe(rho)) * (alpha / safe(omega))
        p = r + beta * (p - omega * v)
        p_hat = precondition(p)
        v = apply_a(p_hat)
        alpha = rho_new / safe(_dot(r_hat, v))
        s = r - alpha * v
        s_hat = precondition(s)
        t = apply_a(s_hat)
        ts, tt = _dots(t, s, t, t)
        omega = ts / safe(tt)
        x = x + alpha * p_hat + omega * s_hat
        r = s - omega * t
        rho_next, rr = _dots(r_hat, r, r, r)
        return k + 1, x, r, p, v, rho_new, alpha, omega, rho_next, rr

    zero = jnp.zeros_like(b)
    k, x, r, *_ = jax.lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), x, r, zero, zero, one, one, one, rr0, rr0))
    return x, _report(b - apply_a(x) if true_residual else r, b, k, tol)


def implicit_derivative(method: Callable, apply_a: Callable, b: jax.Array, precondition: Callable,
                        x0: jax.Array | None = None, tol: float = 1e-8, maxiter: int = 500):
    """``method`` (:func:`bicgstab` or :func:`gmres`) with its derivative taken
    implicitly, dx = A^-1 (db - dA x) (``jax.lax.custom_linear_solve``), not
    through its iterations: BiCGStab's recurrences near a breakdown give a
    tangent that overflows where the solution itself is fine. The warm start
    enters as x = x0 + A^-1 (b - A x0), the correction solved from zero to the
    same absolute residual (tol |b|). Same SolveInfo as :func:`pcg`."""
    x0 = jnp.zeros_like(b) if x0 is None else x0
    r0 = b - apply_a(x0)
    b_norm, r0_norm = jnp.sqrt(_dot(b, b)), jnp.sqrt(_dot(r0, r0))
    # The correction's relative target; a constant of the solve (no derivative).
    rel = jax.lax.stop_gradient(jnp.where(r0_norm > 0, tol * b_norm / jnp.where(r0_norm > 0, r0_norm, 1.0), 1.0))

    # The correction's own residual is not reported (the report below recomputes
    # the whole solve's), so BiCGStab skips its extra product.
    inner = functools.partial(method, true_residual=False) if method is bicgstab else method

    def solve(matvec, rhs):
        x, info = inner(matvec, rhs, precondition, x0=None, tol=rel, maxiter=maxiter)
        return x, info.iterations

    dx, iterations = jax.lax.custom_linear_solve(apply_a, r0, solve, has_aux=True)
    x = x0 + dx
    return x, _report(b - apply_a(x), b, iterations, tol)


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
    # NaN (a failed factorisation) compares False: reported as not converged.
    return x, _report(b.reshape(-1) - a @ x.reshape(-1), b, jnp.zeros((), jnp.int32), tol)


def lu_solve(a: jax.Array, b: jax.Array, tol: float):
    """Direct solve of A x = b, A (n, n) general, by LU; as :func:`cholesky_solve`."""
    x = jnp.linalg.solve(a, b.reshape(-1)).reshape(b.shape)
    return x, _report(b.reshape(-1) - a @ x.reshape(-1), b, jnp.zeros((), jnp.int32), tol)


def with_direct_fallback(iterative: Callable, dense: Callable, tol: float, member_axis: str | None = None,
                         symmetric: bool = True) -> Callable:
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
            xd, infod = (cholesky_solve if symmetric else lu_solve)(dense(), b, tol)
            out = (xd, infod._replace(iterations=info.iterations))
            if member_axis is None:
                return out
            return jax.tree_util.tree_map(lambda d, a: jnp.where(failed, d, a), out, (x, info))

        need = failed if member_axis is None else jax.lax.pmax(failed.astype(jnp.int32), member_axis) > 0
        x, info = jax.lax.cond(need, direct, lambda _: (x, info), None)
        return x, info, failed

    return solve
