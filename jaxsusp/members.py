"""Members of one scene batched into one compiled program (``jax.vmap`` over members).

The M members of one point (packings of different seeds: the ensembles of
the simulation-based fits, the members of a campaign point) run one
structure with one set of Params. Here their states are stacked along a
leading member axis and advanced by one vmapped program: for an
accelerator, where one N = 200 member leaves most of the device idle. On a
CPU it gives the numbers the members give one by one (tests/test_members.py)
and no speed (benchmarks/batched_members.py).

What batching changes, and how each member keeps its own values:
- one pair capacity: every member's neighbour buffer is padded to the widest
  (:func:`jaxsusp.neighbours.pad_capacity`) and its cell list given the
  largest capacity; an overflow in any member reallocates every member (one
  capacity again) and the batch is redone from its start;
- the loops (the chunk loop, CG, step rejections) run until the last member
  is done, finished members held by vmap's select: a batch costs the slowest
  member's steps and iterations for every member;
- the dense Cholesky fallback runs when any member needs it and only those
  members keep its result (:func:`jaxsusp.solve.with_direct_fallback` with
  the axis name :data:`MEMBER_AXIS`), instead of a factorisation in every
  solve.
Batched and one-by-one programs differ in the order of some floating-point
sums, so they agree to rounding; a trajectory's sensitivity to its initial
state then amplifies that with strain, as it does any perturbation.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbours as _nb
from .simulate import Simulation, _compiled

__all__ = ["MEMBER_AXIS", "BatchedSimulation", "batched_simulation", "vmap_members", "stack", "unstack",
           "n_members", "per_member", "which_failed"]

#: Name of the vmapped member axis (the dense fallback's collective runs over it).
MEMBER_AXIS = "members"


def vmap_members(fn: Callable, in_axes, out_axes=0) -> Callable:
    """``jax.jit(jax.vmap(fn, in_axes, out_axes, axis_name=MEMBER_AXIS))``.

    ``fn`` may call a :attr:`BatchedSimulation.member_advance` (which needs the
    axis name) or anything built on it, e.g. its ``jax.jvp``."""
    return jax.jit(jax.vmap(fn, in_axes=in_axes, out_axes=out_axes, axis_name=MEMBER_AXIS))


@dataclasses.dataclass(frozen=True)
class BatchedSimulation:
    """A Simulation's members in one program. Build with :func:`batched_simulation`.

    simulation: the one-member Simulation it batches (scene, radii, init,
      reallocate and settings are its).
    member_advance(state, params, strain_end) -> (SimState, ChunkStats): ONE
      member's advance, valid only under ``vmap(..., axis_name=MEMBER_AXIS)``
      (:func:`vmap_members`).
    advance(states, params, strain_end) -> (SimState, ChunkStats): states and
      stats carry a leading (M,) member axis, params are shared, strain_end is
      shared () or per member (M,).
    """

    simulation: Simulation
    member_advance: Callable
    batched_advance: Callable

    def advance(self, states, params, strain_end):
        return self.batched_advance(states, params, per_member(strain_end, states))

    @property
    def scene(self):
        return self.simulation.scene

    @property
    def structure(self):
        return self.simulation.structure

    def reallocate(self, states, growth: float = 1.5):
        """Every member's neighbour buffer widened (:meth:`Simulation.reallocate`), then one
        capacity again (:func:`stack`). Outside jit."""
        return stack([self.simulation.reallocate(s, growth) for s in unstack(states)])


#: BatchedSimulation by Simulation (id, with the Simulation kept to detect reuse of an id).
_BATCHED: dict = {}


def batched_simulation(sim: Simulation) -> BatchedSimulation:
    """The members of ``sim`` batched: the same structure and settings, one vmapped program.

    The same object for the same ``sim`` (functions built on it, e.g. a jitted
    jvp, are then compiled once)."""
    if not isinstance(sim, Simulation):
        raise ValueError(f"batched_simulation needs a jaxsusp Simulation, got {type(sim).__name__}")
    entry = _BATCHED.get(id(sim))
    if entry is not None and entry[0] is sim:
        return entry[1]
    member_advance = _member_advance(sim.structure, sim.solve_settings, sim.step_settings)
    batched = BatchedSimulation(sim, member_advance, _batched_advance(member_advance))
    if len(_BATCHED) >= 16:
        _BATCHED.clear()
    _BATCHED[id(sim)] = (sim, batched)
    return batched


@functools.lru_cache(maxsize=16)
def _member_advance(structure, solve, step) -> Callable:
    return _compiled(structure, dataclasses.replace(solve, member_axis=MEMBER_AXIS), step).advance


@functools.lru_cache(maxsize=16)
def _batched_advance(member_advance: Callable) -> Callable:
    return vmap_members(member_advance, in_axes=(0, None, 0))


def stack(states: Sequence) -> object:
    """M SimState of one scene as one SimState with a leading (M,) axis on every array.

    The neighbour buffers are padded to the widest; the cell lists (static
    capacity and function: equal boxes give equal functions) take the largest
    capacity and the first member's function, so that the states share one
    pytree structure."""
    states = tuple(states)
    if not states:
        raise ValueError("stack: need at least one member state")
    if any(s.u.ndim != 2 for s in states):
        raise ValueError("stack: expected one-member states (u of shape (N, 3)); unstack a batch first")
    n = states[0].u.shape[0]
    width = max(_nb.capacity(s.nbrs) for s in states)
    cells = [s.nbrs.cell_list_capacity for s in states]
    cell_capacity = None if cells[0] is None else max(cells)
    first = states[0].nbrs
    padded = []
    for s in states:
        nbrs, y = _nb.pad_capacity(s.nbrs, s.y, width, n)
        nbrs = dataclasses.replace(nbrs, cell_list_capacity=cell_capacity, cell_list_fn=first.cell_list_fn)
        padded.append(dataclasses.replace(s, nbrs=nbrs, y=y))
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *padded)


def n_members(states) -> int:
    """M of a stacked state."""
    return int(states.u.shape[0])


def unstack(states) -> tuple:
    """The M one-member SimState of a stacked state (each keeps the common capacity)."""
    return tuple(jax.tree_util.tree_map(lambda x, m=m: x[m], states) for m in range(n_members(states)))


def per_member(value, states) -> jax.Array:
    """A () or (M,) value (a strain target) as (M,), one per member of ``states``."""
    return jnp.broadcast_to(jnp.asarray(value, float), (n_members(states),))


def which_failed(flags) -> str:
    """For an error message: "" for one member's () flag, else " (members [i, ...])" naming
    the members whose (M,) flag is False."""
    flags = np.asarray(flags)
    return "" if flags.ndim == 0 else f" (members {np.flatnonzero(~flags).tolist()})"
