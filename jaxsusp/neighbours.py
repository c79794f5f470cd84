"""Lees-Edwards sheared periodic box and jax-md neighbour lists of particle pairs.

Positions are stored in *fractional* coordinates u in [0, 1)^3 of the sheared
lattice with box matrix (jax-md's upper-triangular convention, x = B u)

    B(s) = [[L, s L, 0],
            [0,   L, 0],
            [0,   0, L]],

s the Lees-Edwards offset (strain of the box, folded to [-1/2, 1/2)). With
x = B u and dB/dt = gammadot L e_x e_y, dx/dt = B du/dt + gammadot y e_x, so
fractional coordinates advance with the *disturbance* velocity V = U - U_inf
only: du/dt = B^-1 V. The affine shear flow is carried by the box.

Folding (s -> s - k, u_x -> u_x + k u_y mod 1, k = round(s)) maps the lattice
onto itself; Cartesian positions are unchanged. Without it jax-md loses pairs
beyond s ~ 2 (docs/numerics.md "Lees-Edwards box").

Traps handled here (jax-md 0.2.29; docs/numerics.md "Neighbour lists"):
- the list is allocated with the most tilted box (s = 1/2), so that cells are
  large enough for every tilt; a list allocated at s = 0 silently loses pairs at
  s >= 0.5 (sets ``cell_size_too_small``, not ``did_buffer_overflow``);
- the malformed-box error bit is inverted in 0.2.29, so only the overflow and
  cell-size bits are checked (:func:`list_errors`);
- jax-md rebuilds only on fractional displacement, but the tilt moves pairs
  relative to each other too: a rebuild is forced when the strain since the last
  build could have moved a pair by more than the skin (:func:`update`).

Pairs: jax-md's ``Dense`` list (N, M) is converted to ordered pairs
(:func:`pairs`): ``idx`` (2, P), P = ceil(N M / 2), with ``idx[0] < idx[1]``
and padding entries equal to N. jax-md 0.2.29's ``Sparse`` and
``OrderedSparse`` formats are wrong under x64 (an int64 -> int32 scatter in
their pruning scrambles the pairs: most listed pairs are far apart and most
close pairs are missing; tests/test_neighbours.py checks it), so they are not
used.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import partition, space

__all__ = [
    "pairs",
    "box_matrix",
    "fold_strain",
    "to_cartesian",
    "PairGeometry",
    "pair_geometry",
    "NeighbourFns",
    "neighbour_fns",
    "list_errors",
    "remap_pair_data",
    "pairs_in_range",
    "to_slots",
    "NeighbourOverflowError",
    "capacity",
    "normalise",
    "pad_capacity",
    "grow",
    "to_arrays",
    "from_arrays",
    "advance_until",
]


def pairs(nbrs):
    """Ordered pairs (2, P) int32 of a Dense jax-md neighbour list (N, M).

    Each pair (i < j) appears once; P = ceil(N M / 2) bounds their number (every
    pair is listed from both ends). Padding entries are N. Deterministic: the
    same dense list gives the same pair order, so per-pair data stay aligned
    between rebuilds.
    """
    idx = nbrs.idx.astype(jnp.int32)
    n, m = idx.shape
    cap = (n * m + 1) // 2
    i = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], (n, m)).reshape(-1)
    j = idx.reshape(-1)
    keep = (j < n) & (j > i)
    slot = jnp.where(keep, jnp.cumsum(keep.astype(jnp.int32)) - 1, cap)
    out_i = jnp.full((cap + 1,), n, jnp.int32).at[slot].set(jnp.where(keep, i, n))
    out_j = jnp.full((cap + 1,), n, jnp.int32).at[slot].set(jnp.where(keep, j, n))
    return jnp.stack([out_i[:cap], out_j[:cap]])


def fold_strain(offset, u):
    """Fold a Lees-Edwards offset into [-1/2, 1/2) and remap fractional positions.

    Args:
      offset: scalar box offset s (strain of the box).
      u: (N, 3) fractional positions.
    Returns:
      (s_folded, u_folded): the same Cartesian configuration on the same lattice.
    """
    k = jnp.floor(offset + 0.5)  # not round(): half-to-even would leave s = 1/2
    s = offset - k
    ux = jnp.mod(u[:, 0] + k * u[:, 1], 1.0)
    return s, u.at[:, 0].set(ux)


def box_matrix(box_length, offset):
    """(3, 3) sheared box matrix B(s) (x = B u), upper triangular."""
    L = box_length
    z = jnp.zeros_like(jnp.asarray(offset, dtype=float))
    return jnp.array([[L + z, offset * L, z], [z, L + z, z], [z, z, L + z]])


def to_cartesian(u, box_length, offset):
    """Cartesian positions (N, 3), a1 units, of fractional positions u (N, 3)."""
    return u @ box_matrix(box_length, offset).T


class PairGeometry(NamedTuple):
    """Geometry of the listed pairs (P pairs, padding included).

    Attributes:
      i, j: (P,) particle indices (i < j; padding pairs point at particle 0 and
        carry ``mask = False``).
      r: (P, 3) minimum-image vector x_j - x_i (a1).
      dist: (P,) |r|.
      n: (P, 3) unit vector from i to j.
      gap: (P,) surface gap s = |r| - a_i - a_j (a1).
      a_i, a_j: (P,) radii.
      mask: (P,) True for real pairs within the lubrication/contact range.
    """

    i: jax.Array
    j: jax.Array
    r: jax.Array
    dist: jax.Array
    n: jax.Array
    gap: jax.Array
    a_i: jax.Array
    a_j: jax.Array
    mask: jax.Array


def pair_geometry(u, radii, idx, box_length, offset, gap_cutoff):
    """Minimum-image pair geometry for the listed pairs.

    Args:
      u: (N, 3) fractional positions; radii: (N,).
      idx: (2, P) OrderedSparse pair indices (padding = N).
      box_length, offset: the sheared box.
      gap_cutoff: pairs with gap >= gap_cutoff (a1, per pair: may be an array
        of shape (P,)) are masked out.
    """
    n_part = u.shape[0]
    real = idx[0] < n_part
    i = jnp.where(real, idx[0], 0)
    j = jnp.where(real, idx[1], 0)
    du = u[j] - u[i]
    du = du - jnp.round(du)
    # Minimum image on the sheared lattice: the fractional wrap to [-1/2, 1/2)
    # then one x-image correction, exact for |s| <= 1/2 and pairs closer than L/2.
    r = du @ box_matrix(box_length, offset).T
    r = r.at[:, 0].add(-box_length * jnp.round(r[:, 0] / box_length))
    # Padding pairs (i = j = 0) get a dummy unit separation so that norms and
    # their gradients stay finite (double-where: mask the input, then the output).
    r_safe = jnp.where(real[:, None], r, jnp.array([4.0 * box_length, 0.0, 0.0]))
    dist = jnp.sqrt(jnp.sum(r_safe**2, axis=-1))
    n = r_safe / dist[:, None]
    a_i, a_j = radii[i], radii[j]
    gap = dist - a_i - a_j
    mask = real & (gap < gap_cutoff)
    return PairGeometry(i, j, r_safe, dist, n, gap, a_i, a_j, mask)


@dataclasses.dataclass(frozen=True)
class NeighbourFns:
    """Neighbour-list functions for one box (static: closures and sizes).

    allocate(u, offset) -> NeighborList      (outside jit; allocates capacity)
    update(u, offset, nbrs, strain_since_build) -> NeighborList  (jit-safe)
    (jax-md Dense format; ordered pairs from :func:`pairs`)
    """

    allocate: Callable
    update: Callable
    r_cutoff: float
    skin: float
    box_length: float


def neighbour_fns(box_length, r_cutoff, skin=0.4, capacity_multiplier=1.5):
    """jax-md neighbour lists (Dense format) on the Lees-Edwards box.

    Args:
      box_length: L (a1).
      r_cutoff: centre-to-centre interaction range (a1): a_max_pair + gap cutoff.
      skin: extra shell (a1); the list is rebuilt once particles may have moved
        by skin/2 (fractional motion plus the relative motion due to the tilt).
      capacity_multiplier: jax-md's head-room on the pair buffer.
    """
    tilted = box_matrix(box_length, 0.5)
    displacement, _ = space.periodic_general(tilted, fractional_coordinates=True)
    neighbor_fn = partition.neighbor_list(
        displacement,
        tilted,
        r_cutoff,
        dr_threshold=skin,
        capacity_multiplier=capacity_multiplier,
        fractional_coordinates=True,
        format=partition.Dense,
    )

    def _update(u, offset, nbrs, force):
        # jax-md rebuilds when a particle moved by more than skin/2 from the
        # reference positions: moving the reference forces a rebuild.
        ref = jnp.where(force, jnp.mod(nbrs.reference_position + 0.5, 1.0), nbrs.reference_position)
        nbrs = dataclasses.replace(nbrs, reference_position=ref)
        return neighbor_fn.update(u, nbrs, box=box_matrix(box_length, offset))

    def allocate(u, offset, extra_capacity=0):
        # Allocate with the most tilted box (the cell size then fits every tilt),
        # then rebuild the pairs at the actual tilt.
        nbrs = neighbor_fn.allocate(u, box=tilted, extra_capacity=extra_capacity)
        if nbrs.idx.shape[1] == 0:  # no pair yet (dilute): keep room for some
            nbrs = neighbor_fn.allocate(u, box=tilted, extra_capacity=2)
        return _update(u, offset, nbrs, True)

    def update(u, offset, nbrs, strain_since_build):
        # A pair can close by twice the largest particle displacement plus the
        # relative displacement ds (r_cutoff + skin) that a tilt change ds gives
        # two particles r_cutoff + skin apart: rebuild before that eats the skin
        # (jax-md alone watches only the displacements).
        du = u - nbrs.reference_position
        du = du - jnp.round(du)
        disp = jnp.sqrt(jnp.max(jnp.sum((du @ box_matrix(box_length, offset).T) ** 2, -1)))
        tilt = jnp.abs(strain_since_build) * (r_cutoff + skin)
        return _update(u, offset, nbrs, 2.0 * disp + tilt > skin)

    return NeighbourFns(allocate, update, float(r_cutoff), float(skin), float(box_length))


def list_errors(nbrs) -> dict:
    """Host-side check of the traced error bits that matter (call outside jit).

    Returns a dict of booleans: ``overflow`` (pair or cell buffer too small:
    reallocate) and ``cell_size_too_small``. The malformed-box bit is ignored:
    it is inverted in jax-md 0.2.29.
    """
    code = int(np.asarray(nbrs.error.code))
    pec = partition.PartitionErrorCode
    return {
        "overflow": bool(code & (pec.NEIGHBOR_LIST_OVERFLOW | pec.CELL_LIST_OVERFLOW)),
        "cell_size_too_small": bool(code & pec.CELL_SIZE_TOO_SMALL),
    }


def remap_pair_data(old_idx, new_idx, data, n_particles):
    """Carry per-pair data across a neighbour-list rebuild, keyed by the pair.

    Tangential contact history must follow the particle pair, not the slot in
    the list. Keys are i * N + j; a pair not present before gets zeros.

    Args:
      old_idx, new_idx: (2, P_old), (2, P_new) OrderedSparse pair indices.
      data: (P_old, ...) per-pair values aligned with old_idx.
    Returns:
      (P_new, ...) values aligned with new_idx.
    """
    n = n_particles
    big = n * n + 1

    def keys(idx):
        real = idx[0] < n
        return jnp.where(real, idx[0].astype(jnp.int64 if jax.config.jax_enable_x64 else jnp.int32) * n + idx[1], big)

    k_old, k_new = keys(old_idx), keys(new_idx)
    order = jnp.argsort(k_old)
    sorted_keys = k_old[order]
    pos = jnp.clip(jnp.searchsorted(sorted_keys, k_new), 0, k_old.shape[0] - 1)
    found = (sorted_keys[pos] == k_new) & (k_new < big)
    picked = data[order[pos]]
    shape = (-1,) + (1,) * (data.ndim - 1)
    return jnp.where(found.reshape(shape), picked, jnp.zeros_like(picked))


def pairs_in_range(geom: PairGeometry, capacity: int):
    """Pack the pairs within range (``geom.mask``) into ``capacity`` slots.

    Most listed pairs are beyond the lubrication/contact range (the list carries
    the skin and the tilt allowance: ~20 % are in range at phi = 0.45); every
    per-pair resistance block, contact force and CG matrix-vector product works
    on the packed pairs only. ``capacity`` is static; more pairs in range than
    that is reported as overflow (the caller reallocates, as for the list).

    Args:
      geom: (P,) pair geometry of the listed pairs.
      capacity: K, number of packed slots (static).
    Returns:
      (packed, slots, overflow): the (K,) geometry (padding: mask False),
      slots (K,) int32 indices of the packed pairs in the list (padding = P),
      overflow () bool.
    """
    p_cap = geom.mask.shape[0]
    count = jnp.sum(geom.mask)
    slots = jnp.nonzero(geom.mask, size=capacity, fill_value=p_cap)[0].astype(jnp.int32)
    valid = slots < p_cap
    safe = jnp.minimum(slots, p_cap - 1)
    packed = jax.tree_util.tree_map(lambda a: a[safe], geom)
    return packed._replace(mask=packed.mask & valid), slots, count > capacity


def to_slots(slots, data, p_cap: int):
    """Scatter packed per-pair data (K, ...) back onto the P list slots (zeros elsewhere)."""
    out = jnp.zeros((p_cap,) + data.shape[1:], data.dtype)
    return out.at[slots].set(data, mode="drop")


# --------------------------------------------------------------------------- capacity
# Everything that edits jax-md's NeighborList fields lives below: callers use
# these functions and never touch ``idx``, ``max_occupancy``, ``cell_size`` or
# ``error`` themselves.


class NeighbourOverflowError(RuntimeError):
    """The neighbour buffer kept overflowing after the allowed reallocations."""


def capacity(nbrs) -> int:
    """Pair-buffer width M of a Dense (N, M) list (static: part of the array shapes)."""
    return int(nbrs.idx.shape[1])


def normalise(nbrs):
    """The same list with ``cell_size`` as a Python float.

    jax-md keeps ``cell_size`` (possibly a jax Array) as static pytree metadata;
    two such lists cannot be compared inside a trace (the comparison is staged),
    so states of equal shapes would not share a compilation. A float compares by
    value everywhere."""
    if nbrs.cell_size is not None and not isinstance(nbrs.cell_size, float):
        nbrs = dataclasses.replace(nbrs, cell_size=float(np.asarray(nbrs.cell_size)))
    return nbrs


def pad_capacity(nbrs, pair_data, new_capacity: int, n_particles: int):
    """Widen the buffer to ``new_capacity`` columns (padding index N) and pad the per-pair
    data (P, ...) aligned with :func:`pairs` with zeros.

    The listed pairs keep their order (padding entries are never pairs), so
    per-pair data stay aligned. States of one scene padded to a common width
    share array shapes, hence one compilation.
    Returns (nbrs, pair_data)."""
    c0 = capacity(nbrs)
    if c0 == new_capacity:
        return nbrs, pair_data
    if c0 > new_capacity:
        raise ValueError(f"cannot shrink a neighbour buffer from {c0} to {new_capacity}")
    pad = jnp.full(nbrs.idx.shape[:-1] + (new_capacity - c0,), n_particles, nbrs.idx.dtype)
    nbrs = dataclasses.replace(nbrs, idx=jnp.concatenate([nbrs.idx, pad], axis=-1), max_occupancy=new_capacity)
    rows = int(pairs(nbrs).shape[1])
    extra = jnp.zeros((rows - pair_data.shape[0],) + pair_data.shape[1:], pair_data.dtype)
    return nbrs, jnp.concatenate([pair_data, extra])


def grow(fns: NeighbourFns, nbrs, u, offset, pair_data, n_particles: int, growth: float = 1.5):
    """A new buffer (outside jit) at least ``growth`` times the old one, never narrower,
    with the per-pair data carried by pair key.

    An overflow in the middle of a chunk needs more room than the pairs at the
    chunk's start, so reallocating at the same size would overflow again
    (``growth = 1`` re-allocates at the current positions without growing:
    a list of the same width or wider).
    Returns (nbrs, pair_data)."""
    old_cap = capacity(nbrs)
    new = fns.allocate(u, offset, extra_capacity=0)
    short = int(np.ceil(growth * old_cap)) - capacity(new)
    if short > 0:
        new = fns.allocate(u, offset, extra_capacity=short)
    new = normalise(new)
    data = remap_pair_data(pairs(nbrs), pairs(new), pair_data, n_particles)
    if capacity(new) < old_cap:
        new, data = pad_capacity(new, data, old_cap, n_particles)
    return new, data


def to_arrays(nbrs) -> tuple[dict, dict]:
    """(arrays, attrs) that restore the exact list with :func:`from_arrays` (checkpoints)."""
    arrays = dict(nbr_idx=np.asarray(nbrs.idx), nbr_reference=np.asarray(nbrs.reference_position))
    attrs = dict(
        nbr_max_occupancy=int(nbrs.max_occupancy),
        nbr_cell_capacity=-1 if nbrs.cell_list_capacity is None else int(nbrs.cell_list_capacity),
    )
    return arrays, attrs


def from_arrays(template, arrays, attrs):
    """The list saved by :func:`to_arrays`, on the static structure of ``template``
    (a freshly allocated list of the same box); error bits cleared."""
    cap = int(attrs["nbr_cell_capacity"])
    return dataclasses.replace(
        template,
        idx=jnp.asarray(arrays["nbr_idx"]),
        reference_position=jnp.asarray(arrays["nbr_reference"]),
        max_occupancy=int(attrs["nbr_max_occupancy"]),
        cell_list_capacity=None if cap < 0 else cap,
        error=dataclasses.replace(template.error, code=jnp.zeros_like(template.error.code)),
    )


def advance_until(simulation, state, params, strain_end, *, max_reallocations: int = 8, what: str = "advance"):
    """``simulation.advance`` to ``strain_end`` with neighbour overflow handled (outside jit).

    On overflow (``stats.overflow``, a traced flag) the START state is
    reallocated (``simulation.reallocate``: a wider buffer, the next call
    compiles again) and the advance redone from it, so nothing is lost.
    Finiteness is the caller's to check (``stats.finite``).

    Returns (start, end, stats): ``start`` is ``state`` or its reallocation
    (reuse it for further calls that must begin from the same configuration).
    Raises NeighbourOverflowError after ``max_reallocations`` reallocations.
    """
    for _ in range(max_reallocations + 1):
        end, stats = simulation.advance(state, params, strain_end)
        if not np.any(np.asarray(stats.overflow)):  # (M,) for batched members (jaxsusp.members)
            return state, end, stats
        state = simulation.reallocate(state)
    raise NeighbourOverflowError(
        f"{what}: neighbour buffer still overflows after {max_reallocations} reallocations "
        f"(advance to strain {float(strain_end):.6g})")
