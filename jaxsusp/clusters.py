"""Cluster block-Jacobi preconditioner of the near-field resistance (drag + lubrication + springs).

Block Jacobi (jaxsusp.solve.block_jacobi) inverts each particle's own 6 x 6
block. Once a contact network forms, the resistance is dominated by the stiff
couplings of near-touching pairs (squeeze lubrication ~ 1/gap, dt kn of the
contact springs): a particle's diagonal block is then large, but the motion of
two touching particles together costs only drag, and block Jacobi sees these
soft collective modes as eigenvalues ~ drag / (stiff coupling) of the
preconditioned operator (docs/numerics.md "Near-field preconditioner").

This preconditioner groups strongly coupled particles into clusters of at most
``2**rounds`` particles and inverts each cluster's block exactly:

1. strength of a pair: ||A_ij||_F / sqrt(tr A_ii tr A_jj) (0 for padding);
2. ``rounds`` rounds of handshake matching: every cluster proposes to its most
   strongly coupled neighbour cluster (strength above ``min_strength``, merged
   size within the cap); mutual proposals merge. Each round is a few segment
   reductions over the pairs, so the whole construction is jit-compatible with
   static shapes; the labels are integers (no derivative flows through them);
3. clusters of two or more particles get slots ``0 .. N//2 - 1`` (there are at
   most N/2 of them) and a dense (6 S, 6 S) block, S = 2**rounds, assembled
   from the particles' diagonal blocks and their intra-cluster pair blocks
   (identity on empty rows), inverted once per solve; single particles keep
   their 6 x 6 inverse.

M is block diagonal over the clusters and symmetric positive definite, so CG
stays CG. Forward-mode derivatives go through the inverses (jnp.linalg.inv).
Measured on the LF-DEM scene: benchmarks/near_field_preconditioner.py.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

__all__ = ["cluster_labels", "cluster_block_jacobi"]


def _pair_strength(diag, i, j, fu):
    """(P,) coupling strength of each listed pair (0 for padding and self pairs)."""
    off = jnp.sqrt(jnp.sum(fu[:, :6, 6:] ** 2, axis=(1, 2)))
    tr = jnp.trace(diag, axis1=1, axis2=2)
    n = diag.shape[0]
    ii, jj = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
    s = off / jnp.sqrt(tr[ii] * tr[jj])
    return jnp.where((i != j) & (i < n) & (j < n), s, 0.0)


def cluster_labels(strength, i, j, n: int, rounds: int, min_strength: float):
    """Cluster of every particle: (N,) int32 label = the smallest particle index in it.

    Args:
      strength: (P,) pair coupling strengths (0: never merged through this pair);
      i, j: (P,) particle indices; n: N (static); rounds: matching rounds
        (clusters have at most 2**rounds particles); min_strength: weaker pairs
        do not merge clusters.
    """
    i = jnp.minimum(i, n - 1)
    j = jnp.minimum(j, n - 1)
    # Both directions of every pair: cluster a proposes to cluster b.
    src = jnp.concatenate([i, j])
    dst = jnp.concatenate([j, i])
    w = jnp.concatenate([strength, strength])
    cap = 2**rounds
    label = jnp.arange(n, dtype=jnp.int32)

    def one_round(_, label):
        size = jax.ops.segment_sum(jnp.ones(n, jnp.int32), label, num_segments=n)
        a, b = label[src], label[dst]
        ok = (a != b) & (w > min_strength) & (size[a] + size[b] <= cap)
        wk = jnp.where(ok, w, -1.0)
        best_w = jax.ops.segment_max(wk, a, num_segments=n)
        # Ties: the smallest partner label.
        cand = jnp.where(ok & (wk == best_w[a]), b, n)
        partner = jax.ops.segment_min(cand, a, num_segments=n)
        roots = jnp.arange(n, dtype=jnp.int32)
        has = partner < n
        safe = jnp.minimum(partner, n - 1)
        mutual = has & (partner[safe] == roots)
        new_root = jnp.where(mutual, jnp.minimum(roots, safe), roots).astype(jnp.int32)
        return new_root[label]

    return jax.lax.fori_loop(0, rounds, one_round, label)


def cluster_block_jacobi(diag, i, j, fu, *, rounds: int = 2, min_strength: float = 0.05) -> Callable:
    """Preconditioner r -> M^-1 r, M = the exact blocks of clusters of strongly coupled particles.

    Args:
      diag: (N, 6, 6) diagonal blocks of A (drag + the pairs' own blocks);
      i, j: (P,) pair particle indices; fu: (P, 12, 12) pair blocks on (V_i, V_j)
        (zero for padding), the operator A = drag + sum of the pair blocks;
      rounds: matching rounds, clusters of at most S = 2**rounds particles (static);
      min_strength: pairs weaker than this never join clusters (static).
    Returns:
      r -> M^-1 r for r of shape (N, 6).
    """
    n = diag.shape[0]
    s_max = 2**rounds
    g_cap = max(n // 2, 1)
    strength = _pair_strength(diag, i, j, fu)
    label = cluster_labels(strength, i, j, n, rounds, min_strength)
    size = jax.ops.segment_sum(jnp.ones(n, jnp.int32), label, num_segments=n)
    multi = size[label] > 1
    # Slot of every cluster of two or more: rank of its root among such roots.
    is_multi_root = (jnp.arange(n) == label) & (size > 1)
    root_slot = jnp.cumsum(is_multi_root) - 1
    slot = jnp.where(multi, root_slot[label], g_cap).astype(jnp.int32)  # g_cap: dropped
    # Rank of a particle inside its cluster (order of particle index).
    order = jnp.lexsort((jnp.arange(n), label))
    sorted_label = label[order]
    first = jnp.searchsorted(sorted_label, sorted_label, side="left")
    rank = jnp.zeros(n, jnp.int32).at[order].set((jnp.arange(n) - first).astype(jnp.int32))

    eye = jnp.eye(6 * s_max, dtype=diag.dtype)
    blocks = jnp.broadcast_to(eye, (g_cap, 6 * s_max, 6 * s_max))
    blocks = blocks.reshape(g_cap, s_max, 6, s_max, 6)
    # Diagonal blocks replace the identity on occupied rows.
    occupied = jnp.zeros((g_cap, s_max), bool).at[slot, rank].set(True, mode="drop")
    blocks = blocks * ~(occupied[:, :, None, None, None] & occupied[:, None, None, :, None])
    blocks = blocks.at[slot, rank, :, rank, :].add(diag, mode="drop")
    ii, jj = jnp.minimum(i, n - 1), jnp.minimum(j, n - 1)
    inside = (i != j) & (i < n) & (j < n) & (label[ii] == label[jj]) & multi[ii]
    ps = jnp.where(inside, slot[ii], g_cap)
    blocks = blocks.at[ps, rank[ii], :, rank[jj], :].add(fu[:, :6, 6:], mode="drop")
    blocks = blocks.at[ps, rank[jj], :, rank[ii], :].add(fu[:, 6:, :6], mode="drop")
    inv_c = jnp.linalg.inv(blocks.reshape(g_cap, 6 * s_max, 6 * s_max))
    inv_1 = jnp.linalg.inv(diag)

    def apply(r):
        z1 = jnp.einsum("nij,nj->ni", inv_1, r)
        rc = jnp.zeros((g_cap, s_max, 6), r.dtype).at[slot, rank].set(r, mode="drop")
        zc = jnp.einsum("gij,gj->gi", inv_c, rc.reshape(g_cap, 6 * s_max)).reshape(g_cap, s_max, 6)
        zm = zc[jnp.minimum(slot, g_cap - 1), rank]
        return jnp.where(multi[:, None], zm, z1)

    return apply
