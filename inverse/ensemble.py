"""Ensembles of pre-sheared states: the common random numbers of the simulation-based fits.

M members (different packing seeds) of one scene are sheared at reference
parameters to a common strain, so that each starts in a sheared
microstructure; every later evaluation (the +/- of a finite difference, every
iterate of a fit) starts from the SAME M states. The members share one
compiled Simulation (:func:`jaxsusp.simulate.make_simulation` shares it among
scenes that differ only in traced values: drive, delta_c/hr, nu, seed,
friction-law values) and a common neighbour-buffer width (one compilation of
the window for all of them).
"""
from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp import members
from jaxsusp import neighbours as nb
from jaxsusp.least_squares import require_x64
from jaxsusp.packing import random_packing
from jaxsusp.scene import Scene
from jaxsusp.simulate import Params, Simulation, make_simulation

from .checks import positive_finite

__all__ = [
    "Ensemble",
    "SimulationFailure",
    "check_ensembles",
    "check_scene",
    "presheared_ensemble",
    "scene_params",
    "shared_simulation",
    "shear",
    "shear_members",
    "strong",
    "uniform_capacity",
]

_INTEGRATORS = ("implicit", "euler")


class SimulationFailure(RuntimeError):
    """A member produced non-finite values (the window or the pre-shear is unusable)."""


def check_scene(scene) -> None:
    """ValueError unless ``scene`` is a Scene with a fixed step and a fixed-step integrator."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a jaxsusp.scene.Scene, got {type(scene).__name__}")
    if scene.dt is None:
        raise ValueError(
            "scene.dt is None: derivatives through a window need a FIXED step (the automatic step "
            "depends on the state and makes the step count vary); set e.g. scene.replace(dt=1e-3)")
    if scene.integrator not in _INTEGRATORS:
        raise ValueError(f"scene.integrator = {scene.integrator!r}: windows are integrated with a fixed "
                         f"step, use one of {_INTEGRATORS}")


_SIMULATIONS: dict = {}


def shared_simulation(scene: Scene, cg_tol: float) -> Simulation:
    """One Simulation object per (:attr:`jaxsusp.Scene.structure`, cg_tol): scenes that
    differ only in traced values (drive, delta_c/hr, nu, seed, friction-law values)
    get the same object (its compiled functions are shared by
    :func:`jaxsusp.simulate.make_simulation` anyway; the members' Params come from
    their own scene, :func:`scene_params`)."""
    key = (scene.structure, float(cg_tol))
    sim = _SIMULATIONS.get(key)
    if sim is None:
        if len(_SIMULATIONS) >= 16:
            _SIMULATIONS.clear()
        sim = _SIMULATIONS[key] = make_simulation(scene, cg_tol=cg_tol)
    return sim


def strong(tree):
    """Strongly typed arrays (a weakly typed leaf would retrace the jitted window)."""
    return jax.tree_util.tree_map(lambda x: jnp.array(x, dtype=jnp.asarray(x).dtype), tree)


def scene_params(sim: Simulation, scene: Scene) -> Params:
    """The Params of ``scene`` (:meth:`jaxsusp.Scene.params`: its Lc, delta_c, hr, nu, law
    and stress), strongly typed, for a Simulation ``sim`` of the same structure."""
    if sim.structure is not None and sim.structure != scene.structure:
        raise ValueError("scene_params: the scene's structure differs from the simulation's")
    return strong(scene.params())


def _rounded_capacity(cap: int) -> int:
    """Round a buffer capacity up to a coarse grid (multiples of 2^(floor(log2 cap) - 1),
    at least 4: at most 50 % head-room), so that ensembles of one scene with
    different seeds, pre-sheared or not, usually share the array shapes and
    hence one compilation (a compilation costs ~20-30 s, the head-room a few %)."""
    grain = max(4, 2 ** max(int(math.floor(math.log2(max(cap, 1)))) - 1, 0))
    return int(math.ceil(cap / grain) * grain)


def uniform_capacity(states, n: int) -> tuple:
    """The states with one common neighbour-buffer width (:func:`jaxsusp.neighbours.pad_capacity`):
    the widest, rounded up (:func:`_rounded_capacity`) but not beyond the widest list
    jax-md can build: N columns (Dense) or N (N - 1)/2 pairs (sparse)."""
    need = max(nb.capacity(s.nbrs) for s in states)
    limit = n if states[0].nbrs.idx.shape[0] == n else n * (n - 1) // 2
    cap = max(need, min(_rounded_capacity(need), limit))
    return tuple(_padded(s, cap, n) for s in states)


def _padded(state, capacity: int, n: int):
    nbrs, y = nb.pad_capacity(state.nbrs, state.y, capacity, n)
    return dataclasses.replace(state, nbrs=nbrs, y=y)


def shear(sim, state, params, strain_end: float, what: str):
    """``sim.advance`` to ``strain_end`` (neighbour overflow handled by
    :func:`jaxsusp.neighbours.advance_until`), then a finiteness check.

    ``sim`` may be a :class:`jaxsusp.members.BatchedSimulation` and ``state``
    stacked members (the stats then have a leading member axis).
    Returns (end state, ChunkStats); SimulationFailure on a non-finite state or
    a buffer that keeps overflowing."""
    try:
        start, new, cs = nb.advance_until(sim, state, params, jnp.asarray(strain_end, float), what=what)
    except nb.NeighbourOverflowError as exc:
        raise SimulationFailure(str(exc)) from exc
    if not np.all(np.asarray(cs.finite)):
        raise SimulationFailure(f"{what}: non-finite state between strain {float(np.max(start.strain)):.6g} "
                                f"and {float(np.max(strain_end)):.6g}{members.which_failed(cs.finite)}")
    return new, cs


def shear_members(sim: Simulation, states, params, strain_end, what: str, batched: bool):
    """Every member state to ``strain_end`` (a strain, or one per member) by :func:`shear`:
    one by one, or stacked in one program (``batched``, :mod:`jaxsusp.members`: the
    same numbers, for an accelerator).
    Returns (tuple of end states, (M,) strain-averaged eta)."""
    ends = np.broadcast_to(np.asarray(strain_end, float), (len(states),))
    if batched:
        new, cs = shear(members.batched_simulation(sim), members.stack(states), params, ends,
                        f"{what} (batched members)")
        return members.unstack(new), np.asarray(cs.mean["eta"], float)
    out = [shear(sim, st, params, float(e), f"{what}, member {m}") for m, (st, e) in enumerate(zip(states, ends))]
    return tuple(st for st, _ in out), np.array([float(cs.mean["eta"]) for _, cs in out])


@dataclasses.dataclass(frozen=True)
class Ensemble:
    """M pre-sheared states of one scene: the common random numbers of every evaluation.

    Attributes:
      scene: the Scene (phi, control, drive and contact constants at the reference).
      simulation: the (possibly shared) Simulation that advances the states.
      params: reference Params (those of the pre-shear).
      states: tuple of M SimState, all at strain ~ ``preshear_strain``, with a
        common pair-buffer capacity (one compilation for all members).
      seeds: (M,) packing seeds of the members.
      preshear_strain: strain sheared at ``params`` from the packing.
      preshear_eta: (M, C) strain-averaged eta of each pre-shear chunk (a
        steady-state diagnostic: the last chunks should fluctuate about a level).
      preshear_wall_s: wall time of the pre-shear (s).
      batched: the members run stacked in one compiled program
        (:mod:`jaxsusp.members`, for an accelerator; the same numbers as one
        by one), in the pre-shear and in every window.
    """

    scene: Scene
    simulation: Simulation
    params: Params
    states: tuple
    seeds: tuple
    preshear_strain: float
    preshear_eta: np.ndarray
    preshear_wall_s: float
    batched: bool = False

    @property
    def n_members(self) -> int:
        return len(self.states)

    def replace_states(self, states) -> "Ensemble":
        """The same ensemble with other member states (e.g. after a window)."""
        return dataclasses.replace(self, states=uniform_capacity(tuple(states), len(self.simulation.radii)))

    def subset(self, members) -> "Ensemble":
        """The ensemble restricted to the member indices ``members``."""
        members = list(members)
        return dataclasses.replace(
            self, states=tuple(self.states[m] for m in members), seeds=tuple(self.seeds[m] for m in members),
            preshear_eta=self.preshear_eta[members])


def presheared_ensemble(
    scene: Scene,
    n_members: int,
    preshear_strain: float,
    seed0: int = 0,
    *,
    params: Params | None = None,
    chunk_strain: float = 0.05,
    preshear_step: str = "fixed",
    cg_tol: float = 1e-9,
    simulation: Simulation | None = None,
    batched: bool = False,
) -> Ensemble:
    """Shear ``n_members`` random packings (seeds seed0, seed0 + 1, ...) to ``preshear_strain``.

    Args:
      scene: a Scene with a fixed step ``dt`` (strain units) and integrator
        "implicit" or "euler"; its phi, drive (Gamma or Sigma_12/Sigma_c),
        friction law and delta_c/hr are the reference point.
      n_members: M >= 2 (the ensemble error needs two members).
      preshear_strain: strain >= 0 sheared at the reference parameters
        (0: the windows start from the packings).
      seed0: seed of the first member's packing (:func:`jaxsusp.packing.random_packing`).
      params: reference Params (default: the scene's).
      chunk_strain: strain per jitted call of the pre-shear (its eta is recorded per chunk).
      preshear_step: "fixed" (the scene's dt: one compilation for pre-shear and
        windows) or "auto" (the simulator's automatic step, bounded by the gaps
        and the contact compression, on a second Simulation with dt = None; the
        states are then moved to the fixed-step Simulation by a neighbour
        reallocation). "auto" costs one more compilation but is safer where a
        fixed step can overrun the contact wall over a long pre-shear (rare
        near-wall contact events; stiff contacts at low Gamma). The windows still
        use the fixed dt, which must then be small enough for such states.
      cg_tol: velocity-solve tolerance of the Simulation (shared between
        scenes that differ only in drive, delta_c/hr and seed).
      simulation: a prebuilt Simulation of a compatible scene (same phi, N,
        physics flags, dt, law kind); default: the shared one.
      batched: run the members stacked in one program (vmap, :mod:`jaxsusp.members`)
        here and in every window of the ensemble: for a GPU, where hundreds of
        members per point fill the device. The same numbers as one by one.
    Returns:
      Ensemble.
    """
    require_x64("inverse.presheared_ensemble")
    check_scene(scene)
    if isinstance(n_members, bool) or not isinstance(n_members, (int, np.integer)) or n_members < 2:
        raise ValueError(f"n_members = {n_members!r} must be an integer >= 2 (the ensemble error needs two)")
    preshear_strain = positive_finite("preshear_strain", preshear_strain, allow_zero=True)
    chunk_strain = positive_finite("chunk_strain", chunk_strain)
    if isinstance(seed0, bool) or not isinstance(seed0, (int, np.integer)) or seed0 < 0:
        raise ValueError(f"seed0 = {seed0!r} must be a non-negative integer")
    cg_tol = positive_finite("cg_tol", cg_tol)
    if simulation is None:
        sim = shared_simulation(scene, cg_tol)
    else:
        if not isinstance(simulation, Simulation):
            raise ValueError(f"simulation must be a jaxsusp Simulation, got {type(simulation).__name__}")
        if simulation.structure != scene.structure:
            raise ValueError("simulation was built for an incompatible scene (it may differ from `scene` only "
                             "in traced values: the drive, delta_c/hr, nu, the seed, the friction-law values)")
        sim = simulation
    if params is None:
        params = scene_params(sim, scene)
    elif not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsusp.simulate.Params, got {type(params).__name__}")
    params = strong(params)
    if preshear_step not in ("fixed", "auto"):
        raise ValueError(f"preshear_step = {preshear_step!r}: expected 'fixed' or 'auto'")
    pre_sim = sim if preshear_step == "fixed" else shared_simulation(scene.replace(dt=None), cg_tol)
    n = len(sim.radii)
    t0 = time.perf_counter()
    n_chunks = int(math.ceil(preshear_strain / chunk_strain - 1e-9)) if preshear_strain > 0 else 0
    starts = []
    for m in range(n_members):
        x, _ = random_packing(scene, seed=int(seed0) + m)
        st = pre_sim.init(np.mod(x / sim.box_length, 1.0))
        if scene.control == "stress":
            # First-step rate estimate (the shared Simulation's default is for stress 1): Einstein.
            st = dataclasses.replace(st, rate=jnp.asarray(float(params.stress) / (1 + 2.5 * scene.phi), float))
        starts.append(st)
    # Common pair capacity from the start: one compilation for every member.
    states = uniform_capacity(starts, n)
    etas = np.zeros((n_members, n_chunks))
    for c in range(n_chunks):
        end = min((c + 1) * chunk_strain, preshear_strain)
        states, etas[:, c] = shear_members(pre_sim, states, params, end, f"pre-shear (seeds from {seed0})", batched)
    if pre_sim is not sim:
        # Onto the fixed-step Simulation: its own list, allocated at the state's tilt.
        states = [sim.reallocate(st, growth=1.0) for st in states]
    return Ensemble(scene, sim, params, uniform_capacity(states, n), tuple(range(seed0, seed0 + n_members)),
                    preshear_strain, etas, time.perf_counter() - t0, bool(batched))


def check_ensembles(ensembles) -> tuple:
    """``ensembles`` as a non-empty tuple of Ensemble (ValueError otherwise)."""
    if isinstance(ensembles, Ensemble):
        raise ValueError("ensembles must be a sequence of Ensemble (wrap a single one in a list)")
    ensembles = tuple(ensembles)
    if not ensembles:
        raise ValueError("ensembles: need at least one")
    for e in ensembles:
        if not isinstance(e, Ensemble):
            raise ValueError(f"ensembles: expected Ensemble items, got {type(e).__name__}")
    return ensembles
