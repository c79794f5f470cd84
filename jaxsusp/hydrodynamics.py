"""Near-field hydrodynamics: Stokes drag plus pairwise lubrication, in resistance form.

Unknowns per particle (docs/physics.md, "Force balance"): the disturbance
velocity V_i = (U_i - U_inf(x_i), Omega_i - Omega_inf), (N, 6), with
U_inf = gammadot y e_x, Omega_inf = -gammadot/2 e_z, E_inf = gammadot E_hat,
E_hat = (e_x e_y + e_y e_x)/2. Hydrodynamic force/torque and stresslet:

    F_h = -R_FU V + gammadot R_FE : E_hat,    S_h = -R_SU V + gammadot R_SE : E_hat.

R_FU = isolated-sphere drag (6 pi eta a, 8 pi eta a^3) + the sum of pair
lubrication blocks (jaxsusp.lubrication); it is symmetric positive definite and
applied matrix-free over the neighbour pairs. The isolated sphere adds the
Einstein stresslet (20/3) pi eta a^3 E_inf and no force.

A scene without lubrication traces none of the pair terms: drag is diagonal and
the solve is a division.

Units: a1 = 1, eta0 = 1 (forces in eta0 a1^2 gammadot when gammadot = 1).
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["E_HAT", "OMEGA_HAT", "NearField", "NearFieldModel", "SplitOperator", "near_field_model"]

#: Rate of strain of unit simple shear u = y e_x.
E_HAT = jnp.array([[0.0, 0.5, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
#: Ambient rotation rate of unit simple shear (half the vorticity).
OMEGA_HAT = jnp.array([0.0, 0.0, -0.5])


class NearField(NamedTuple):
    """Pair resistance of the current configuration (P listed pairs), in the
    solve's form (jaxsusp.lubrication.SolverBlocks, for E = E_hat).

    i, j: (P,) particle indices of the pairs.
    fu: (P, 12, 12) lubrication R_FU blocks on (V_i, V_j), zero for masked pairs.
    fe: (P, 12) R_FE : E_hat of the pair, forces/torques on (i, j) per unit rate.
    se: (P, 2, 3, 3) R_SE : E_hat of the pair per unit rate.
    d: (P, 3) unit vectors i -> j.
    su: (P, 2, 6) R_SU of the pair in scaled scalars (lubrication.solver_su_apply
      gives the stresslets on (i, j) from (V_i, V_j)).
    """

    i: jax.Array
    j: jax.Array
    fu: jax.Array
    fe: jax.Array | None
    se: jax.Array | None
    d: jax.Array | None
    su: jax.Array | None


class SplitOperator(NamedTuple):
    """R_FU of one configuration laid out for repeated products (the solver's form).

    diag: (N, 6, 6) each particle's own block (drag plus every pair's self
      blocks, the block-Jacobi blocks); i, j: (P,) pair particle indices (None
      without pairs); upper_t: (6, 6, P) the (i, j) blocks, pairs last;
      lower_t: (6, 6, P) the (j, i) blocks (``upper`` and ``lower`` give them
      as (P, 6, 6)). A product is then one (N, 6, 6) batched product and two
      pair products: half the arithmetic of the pairs' (P, 12, 12) blocks,
      whose self blocks are summed into ``diag`` once per solve (measured:
      0.86-0.97x the pair form's solve time, benchmarks/split_operator.py).
      With the pairs last, the pair products are six multiply-adds that
      vectorise over the pairs (0.72-0.8x the batched (P, 6, 6) product, at
      N = 200 and 3000; docs/numerics.md "The velocity solve").
    """

    diag: jax.Array
    i: jax.Array | None
    j: jax.Array | None
    upper_t: jax.Array | None
    lower_t: jax.Array | None

    @property
    def upper(self):
        """(P, 6, 6) the (i, j) blocks."""
        return None if self.upper_t is None else jnp.moveaxis(self.upper_t, -1, 0)

    @property
    def lower(self):
        """(P, 6, 6) the (j, i) blocks."""
        return None if self.lower_t is None else jnp.moveaxis(self.lower_t, -1, 0)


def _pairs_last(blocks):
    """(P, 6, 6) -> (6, 6, P)."""
    return jnp.moveaxis(blocks, 0, -1)


@dataclasses.dataclass(frozen=True)
class NearFieldModel:
    """Resistance operator of one scene (static closures; see near_field_model)."""

    assemble: Callable
    apply: Callable
    diagonal_blocks: Callable
    split: Callable
    apply_split: Callable
    dense: Callable
    shear_forcing: Callable
    stresslets: Callable
    lubrication: bool


def near_field_model(radii, lubrication: bool = True, gap_cutoff: float = 0.5, eta: float = 1.0, pair_scalars=None):
    """Factory of the near-field resistance operator (jax-md style closures).

    Args:
      radii: (N,) particle radii (a1).
      lubrication: include pair lubrication (trace-time switch).
      gap_cutoff: lubrication cut-off on the surface gap, in units of the pair's
        mean radius (a_i + a_j)/2; forms are tapered smoothly to zero there.
      eta: suspending-fluid viscosity (1 in simulator units).
      pair_scalars: (r, a_i, a_j) -> (d, a_i, a_j, f1, f2), the pair's unit
        vector, radii and scalar functions from which its blocks are built
        (lubrication.solver_blocks; default: the full lubrication,
        lubrication.pair_scalars with this cut-off; the far field passes its
        FCM correction's, fcm_pair).
    Returns:
      NearFieldModel with
        assemble(geom) -> NearField | None
        apply(nf, V) -> R_FU V, (N, 6)
        diagonal_blocks(nf) -> (N, 6, 6) blocks for the preconditioner
        split(nf, diag=None, springs=None) -> SplitOperator (diag:
          diagonal_blocks(nf), if the caller has it); springs: None or
          jaxsusp.contact_forces.SpringBlocks on the same pairs as nf (nf may
          then be None), added block by block
        apply_split(op, V) -> R_FU V from a SplitOperator (the same product
          as apply, cheaper when repeated)
        dense(nf) -> (6N, 6N) R_FU (direct solves of small systems)
        shear_forcing(nf) -> R_FE : E_hat, (N, 6)
        stresslets(nf, V, gammadot) -> S_h, (N, 3, 3)
    """
    radii = jnp.asarray(radii)
    n = radii.shape[0]
    drag = jnp.concatenate(
        [jnp.repeat((6 * jnp.pi * eta * radii)[:, None], 3, 1), jnp.repeat((8 * jnp.pi * eta * radii**3)[:, None], 3, 1)],
        axis=1,
    )
    einstein = (20.0 / 3.0) * jnp.pi * eta * radii**3
    drag_blocks = jax.vmap(jnp.diag)(drag)  # (N, 6, 6)

    from . import lubrication as _lub

    if lubrication and pair_scalars is None:
        def pair_scalars(r, a_i, a_j):
            return _lub.pair_scalars(r, a_i, a_j, cutoff=gap_cutoff)

    def assemble(geom):
        if not lubrication:
            return None
        d, a_i, a_j, f1, f2 = pair_scalars(geom.r, geom.a_i, geom.a_j)
        pb = _lub.solver_blocks(d, a_i, a_j, f1, f2, E_HAT.astype(d.dtype), eta)
        m = geom.mask.astype(geom.r.dtype)
        return NearField(
            i=geom.i,
            j=geom.j,
            fu=pb.fu * m[:, None, None],
            fe=pb.fe * m[:, None],
            se=pb.se * m[:, None, None, None],
            d=pb.d,
            su=pb.su * m[:, None, None],
        )

    def _gather(nf, V):
        return jnp.concatenate([V[nf.i], V[nf.j]], axis=1)

    def _scatter(nf, fp):
        out = jnp.zeros((n, 6), fp.dtype)
        return out.at[nf.i].add(fp[:, :6]).at[nf.j].add(fp[:, 6:])

    def apply(nf, V):
        out = drag * V
        if nf is None:
            return out
        return out + _scatter(nf, jnp.einsum("pkl,pl->pk", nf.fu, _gather(nf, V)))

    def diagonal_blocks(nf):
        if nf is None:
            return drag_blocks
        return drag_blocks.at[nf.i].add(nf.fu[:, :6, :6]).at[nf.j].add(nf.fu[:, 6:, 6:])

    def split(nf, diag=None, springs=None):
        if springs is None:
            diag = diagonal_blocks(nf) if diag is None else diag
            if nf is None:
                return SplitOperator(diag, None, None, None, None)
            return SplitOperator(diag, nf.i, nf.j, _pairs_last(nf.fu[:, :6, 6:]), _pairs_last(nf.fu[:, 6:, :6]))
        if diag is not None:
            raise ValueError("split: diag is computed here when springs are given")
        # The four 6 x 6 blocks of every pair in one pass, (P, 2, 2, 6, 6): the
        # factored springs' H scaled by rows and columns plus the lubrication's
        # blocks, never the (P, 12, 12) sum.
        blocks = springs.blocks()
        if nf is not None:
            blocks = blocks + jnp.swapaxes(nf.fu.reshape(nf.fu.shape[0], 2, 6, 2, 6), 2, 3)
        diag = drag_blocks.at[springs.i].add(blocks[:, 0, 0]).at[springs.j].add(blocks[:, 1, 1])
        return SplitOperator(diag, springs.i, springs.j, _pairs_last(blocks[:, 0, 1]), _pairs_last(blocks[:, 1, 0]))

    def apply_split(op, V):
        out = jnp.einsum("nab,nb->na", op.diag, V)
        if op.i is None:
            return out
        v_j, v_i = V[op.j].T, V[op.i].T                                    # (6, P)
        y_i = sum(op.upper_t[:, b] * v_j[b] for b in range(6))
        y_j = sum(op.lower_t[:, b] * v_i[b] for b in range(6))
        return out.at[op.i].add(y_i.T).at[op.j].add(y_j.T)

    def dense(nf):
        """R_FU as a dense (6N, 6N) matrix (direct solves of small systems)."""
        m = jnp.diag(drag.reshape(-1))
        if nf is None:
            return m
        rows = jnp.concatenate([6 * nf.i[:, None] + jnp.arange(6), 6 * nf.j[:, None] + jnp.arange(6)], 1)  # (P, 12)
        return m.at[rows[:, :, None], rows[:, None, :]].add(nf.fu)

    def shear_forcing(nf):
        if nf is None:
            return jnp.zeros((n, 6), radii.dtype)
        return _scatter(nf, nf.fe)

    def stresslets(nf, V, gammadot):
        s = gammadot * einstein[:, None, None] * E_HAT
        if nf is None:
            return s
        sp = -_lub.solver_su_apply(nf.d, nf.su, _gather(nf, V)) + gammadot * nf.se
        return s.at[nf.i].add(sp[:, 0]).at[nf.j].add(sp[:, 1])

    return NearFieldModel(assemble, apply, diagonal_blocks, split, apply_split, dense, shear_forcing, stresslets,
                          lubrication)
