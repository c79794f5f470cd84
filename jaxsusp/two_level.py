"""Two-level preconditioner of the near-field velocity solve: block Jacobi plus the
rigid motions of geometric cells as a coarse space.

Block Jacobi (jaxsusp.solve.block_jacobi) leaves the soft collective motions of
the near-contact network untouched: groups of particles moving together cost
only drag, while each particle's own block is stiff (squeeze lubrication
~ 1/gap, dt kn of the springs). These modes are smooth and extended
(docs/numerics.md "Near-field preconditioner"), so a coarse space of smooth
motions removes them: here the six rigid motions (U_c, Omega_c) of each of
C = n^3 cells of the (sheared) box, in fractional coordinates. Particle i in
cell c moves with

    V_i = W_i (U_c, Omega_c),   W_i = [[I, -[r_i]x], [0, I]]   (6 x 6),

r_i = x_i - x_c from the cell's centre x_c (a1; [r]x the cross-product
matrix, [r]x w = r x w). The coarse operator is the Galerkin product
A_c = W^T A W, (6 C, 6 C), assembled from the split operator's blocks (one
W_i^T B W_j per particle and two per packed pair, as cross products,
scattered into cell blocks) and inverted once per solve. The preconditioner is additive,

    M^-1 r = B^-1 r + W A_c^-1 W^T r    (B: the particles' diagonal blocks),

one coarse solve per application and no extra product. It is symmetric
positive definite where A is (CG stays CG) and a fixed linear map otherwise
(BiCGStab, GMRES). The cells are integers of the positions: no derivative
flows through them; forward-mode derivatives go through the inverse.

With motions = 3 the coarse space is the cells' translations only,
W_i = [I, 0]^T (6 x 3): the soft modes are 80-98 % translational, and
A_c = W^T A W is then the sum of the force-velocity 3 x 3 blocks, (3 C, 3 C),
with no cross products and an inverse 8x smaller.

Units: a1 = 1; shapes N particles, P packed pairs, C cells.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["CoarseSpace", "rigid_cells", "rigid_maps", "coarse_operator", "two_level_preconditioner"]


class CoarseSpace(NamedTuple):
    """Rigid motions of geometric cells.

    cell: (N,) int32 cell of each particle, in 0 .. n_cells - 1.
    r: (N, 3) r_i = x_i - x_c, the particle's position from its cell's centre (a1).
    n_cells: number of cells C (static).
    motions: 6 (the cells' rigid motions) or 3 (their translations only; static).
    """

    cell: jax.Array
    r: jax.Array
    n_cells: int
    motions: int = 6


def _cross_matrix(r):
    """(..., 3, 3) [r]x with [r]x w = r x w."""
    z = jnp.zeros_like(r[..., 0])
    x, y, w = r[..., 0], r[..., 1], r[..., 2]
    return jnp.stack([jnp.stack([z, -w, y], -1), jnp.stack([w, z, -x], -1), jnp.stack([-y, x, z], -1)], -2)


def rigid_maps(space: CoarseSpace):
    """(N, 6, 6) W_i = [[I, -[r_i]x], [0, I]], each particle's velocity (U_i, Omega_i)
    per unit rigid motion (U_c, Omega_c) of its cell (the module docstring's W)."""
    r = space.r
    eye = jnp.broadcast_to(jnp.eye(3, dtype=r.dtype), r.shape[:-1] + (3, 3))
    zero = jnp.zeros_like(eye)
    return jnp.concatenate([jnp.concatenate([eye, -_cross_matrix(r)], -1), jnp.concatenate([zero, eye], -1)], -2)


def rigid_cells(u, box, cells_per_side: int, motions: int = 6) -> CoarseSpace:
    """Coarse space of the rigid motions of cells_per_side^3 cells.

    Args:
      u: (N, 3) fractional positions (wrapped into [0, 1) here).
      box: (3, 3) box matrix, x = box @ u (jaxsusp.neighbours.box_matrix).
      cells_per_side: static number n of cells along each fractional axis.
      motions: 6, the cells' rigid motions, or 3, their translations only.
    Returns:
      CoarseSpace with C = n^3 cells (empty cells give zero rows of W^T A W:
      the preconditioner replaces them by identity).
    """
    n = int(cells_per_side)
    if n < 1:
        raise ValueError(f"rigid_cells: cells_per_side = {cells_per_side} must be >= 1")
    if motions not in (3, 6):
        raise ValueError(f"rigid_cells: motions = {motions!r} must be 6 (rigid motions) or 3 (translations)")
    u = jnp.mod(u, 1.0)
    ijk = jnp.clip(jnp.floor(u * n).astype(jnp.int32), 0, n - 1)
    cell = (ijk[:, 0] * n + ijk[:, 1]) * n + ijk[:, 2]
    return CoarseSpace(cell, (u - (ijk + 0.5) / n) @ box.T, n**3, motions)


def _galerkin_block(b, r_i, r_j):
    """W_i^T B W_j for (..., 6, 6) blocks B and (..., 3) r_i, r_j, without forming W:
    with R = [r]x (R^T = -R), W_i^T B W_j = [[B11, M12], [B21 + R_i B11, B22 - B21 R_j + R_i M12]],
    M12 = B12 - B11 R_j; products with R are cross products of rows and columns
    (7x cheaper than the batched 6 x 6 triple product on the CPU, measured)."""
    def times_r(m, r):                  # M [r]x: row m_a -> m_a x r
        return jnp.cross(m, r[..., None, :])

    def r_times(r, m):                  # [r]x M: column m_k -> r x m_k
        return jnp.swapaxes(jnp.cross(r[..., None, :], jnp.swapaxes(m, -1, -2)), -1, -2)

    b11, b12, b21, b22 = b[..., :3, :3], b[..., :3, 3:], b[..., 3:, :3], b[..., 3:, 3:]
    m12 = b12 - times_r(b11, r_j)
    top = jnp.concatenate([b11, m12], -1)
    bottom = jnp.concatenate([b21 + r_times(r_i, b11), b22 - times_r(b21, r_j) + r_times(r_i, m12)], -1)
    return jnp.concatenate([top, bottom], -2)


def coarse_operator(op, space: CoarseSpace):
    """W^T A W, (m C, m C) with m = space.motions, of a jaxsusp.hydrodynamics.SplitOperator.

    With translations only, W_i = [I, 0]^T and W_i^T B W_j is B's force-velocity
    3 x 3 block."""
    c, r = space.cell, space.r
    nc, m = space.n_cells, space.motions
    # W_i^T B W_j: the Galerkin block, or with translations only B's 3 x 3 corner.
    block = _galerkin_block if m == 6 else (lambda b, r_i, r_j: b[..., :3, :3])
    a_c = jnp.zeros((nc, nc, m, m), r.dtype)
    a_c = a_c.at[c, c].add(block(op.diag, r, r))
    if op.i is not None:
        # Padding pairs point outside 0..N-1 or carry zero blocks: either adds nothing.
        n = r.shape[0]
        i, j = jnp.minimum(op.i, n - 1), jnp.minimum(op.j, n - 1)
        a_c = a_c.at[c[i], c[j]].add(block(op.upper, r[i], r[j]))
        a_c = a_c.at[c[j], c[i]].add(block(op.lower, r[j], r[i]))
    a_c = jnp.transpose(a_c, (0, 2, 1, 3)).reshape(m * nc, m * nc)
    # Empty cells: identity rows, decoupled from the rest (their W^T r is zero).
    empty = jnp.repeat(jnp.zeros(nc, bool).at[c].set(True), m) == 0
    return jnp.where(empty[:, None] | empty[None, :], jnp.diag(empty.astype(r.dtype)), a_c)


def two_level_preconditioner(op, smoother: Callable, space: CoarseSpace) -> Callable:
    """r -> B^-1 r + W A_c^-1 W^T r (module docstring), r and the result (N, 6).

    Args:
      op: jaxsusp.hydrodynamics.SplitOperator of A.
      smoother: r -> B^-1 r (block Jacobi of op's diagonal blocks).
      space: the coarse space (rigid_cells).
    """
    nc = space.n_cells
    # An explicit inverse: one (m C)^2 product per application, where two
    # triangular solves of an LU cost several times more on the CPU.
    inv = jnp.linalg.inv(coarse_operator(op, space))
    m = space.motions
    w = rigid_maps(space) if m == 6 else None

    def restrict(r):
        """W_i^T r_i, (N, m); with translations only (W_i = [I, 0]^T) the force part."""
        return r[:, :3] if w is None else jnp.einsum("nba,nb->na", w, r)

    def prolong(y):
        """W_i y, (N, 6)."""
        return jnp.pad(y, ((0, 0), (0, 3))) if w is None else jnp.einsum("nab,nb->na", w, y)

    def apply(r):
        r_c = jax.ops.segment_sum(restrict(r), space.cell, nc)
        y_c = (inv @ r_c.reshape(-1)).reshape(nc, m)
        return smoother(r) + prolong(y_c[space.cell])

    return apply
