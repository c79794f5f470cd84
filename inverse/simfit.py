"""Simulation-based fit: Lc, delta_c/hr and the closure's constants from short simulations.

The closure (eqs. 3.1-3.5, :mod:`jaxsusp.closure`) gives the *shape* of the
flow curve; what it cannot see (the critical load Lc, i.e. Sigma_c, separately
from its 1.69; the contact stiffness delta_c/hr; the 1.69 and Table 3
themselves) has to come from simulations. Long runs are chaotic: a tangent
(or adjoint) carried over many strain units grows like exp(lambda gamma) and
the derivative of a long-time average is useless. So, as DESIGN.md prescribes,
this module differentiates *short windows* in forward mode:

1. :func:`presheared_ensemble`: M members (different packing seeds) sheared at
   reference parameters to a common strain, so that each starts in a sheared
   microstructure. The members are the common random numbers of every later
   evaluation: all parameter values (the +/- of a finite difference, every
   iterate of a fit) are evaluated from the *same* M states.
2. :func:`window_response`: every member is advanced over a short strain
   window at fixed step (``scene.dt``): ``relax`` strain (not averaged; lets
   the stiff contact mode, relaxation strain ~1e-2 Gamma, adjust to new
   parameters) then ``window`` strain whose strain-weighted averages
   (eta, mu_mean, ...; :data:`jaxsusp.simulate.OBSERVABLES`) are the outputs.
   Their derivatives with respect to log Lc, log delta_c (and log Sigma_12
   under stress control) come from ``jax.jvp`` through ``sim.advance``, one
   tangent per parameter (no reverse-mode tape). Under stress control the
   carried shear rate of the start state is rescaled by Sigma/Sigma_ref, so
   that the discrete window keeps the similarity eta_S(Sigma, Lc) =
   eta_S(k Sigma, k Lc) of the dynamics exactly (tested). The ensemble mean is the
   *simulation surrogate* of the flow curve at that point, with the standard
   error of the mean, std/sqrt(M), for values and Jacobian.
3. :func:`finite_difference_check`: every such Jacobian against central
   differences with common random numbers (same member states for +h and -h).
4. :func:`calibrate_closure`: least squares of the closure (stress_scale = the
   1.69 and/or Table 3 fields, log-transformed) against surrogate points in
   (phi, reduced stress or reduced rate), weighted by the ensemble errors.
   ``ClosureCalibration.prior()`` hands the result, with its covariance, to
   the rheometer fit (:class:`inverse.ClosurePrior`): the closure fits the
   shape of the measured flow curves, the simulations supply the 1.69 that
   turns the identified Sigma_c x 1.69 into Sigma_c and Lc, with its error.
5. :func:`fit_contact_parameters`: Gauss-Newton (Levenberg-Marquardt damped)
   on ln(observable) at the surrogate points against target values, with the
   forward-mode Jacobian; errors from (J^T W J)^-1; a quantitative
   identifiability statement per parameter from the sensitivities
   d ln eta / d ln p and their ensemble errors.
6. :func:`rheometer_targets`: measured flow-curve points (SI units) as
   stress-controlled targets, the scenes to simulate them in, and the fitted
   lc_ratio back in SI: Sigma_c = lc_ratio x Sigma_c,ref [Pa], Lc [N].

What a short window measures (stated, not hidden): the window average at
parameters p from states pre-sheared at p0 is the response of a p0
microstructure to p over ``relax + window`` strain. Its derivative contains
the fast response (contact forces, friction, the stiff contact mode) but not
the slow rearrangement of the microstructure, which takes strains of order
one. Two ways of using it:

* ``reshear_strain = 0`` (sample-average approximation): the fit minimises the
  misfit of this window protocol from fixed states; it is deterministic and
  recovers parameters exactly when the target was produced by the same
  protocol (the round-trip test), and its Jacobian is checked by finite
  differences.
* ``reshear_strain > 0``: before each iteration the members are sheared on at
  the current parameters, so that at convergence the window starts from the
  steady microstructure of the fitted parameters: the fixed point is the
  steady-state match, while the short-window Jacobian (which underestimates
  the slow part of the response) only sets the step and the error bars.

The fixed step is the user's choice and is not bounded by the gaps: a step
that is fine for most states can overrun the contact wall (0.8 hr) in a rare
near-wall event, which then shows as a SimulationFailure naming the member
(measured: dt = 1e-3 failed in one of 16 N = 40 members at Gamma = 1 after a
0.5 pre-shear, 5e-4 held; the pre-shear itself can use the automatic step,
``preshear_step="auto"``).

Units: simulator units (a1 = 1, eta0 = 1; rate control Lc = 6 pi/Gamma, stress
control Lc = 6 pi with the imposed stress = Sigma_12/Sigma_c). Parameters are
fitted as theta = ln(p/p_ref) relative to each ensemble's reference Params:
``lc_ratio = exp(theta_lc)`` multiplies every point's Lc (so under stress
control Sigma_c = lc_ratio x Sigma_c,ref, under rate control every Gamma is
divided by lc_ratio), ``exp(theta_delta_c)`` multiplies delta_c/hr.
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.closure import TABLE3, ClosureParams, viscosity_vs_rate, viscosity_vs_stress
from jaxsusp.packing import random_packing
from jaxsusp import neighbours as _nb
from jaxsusp.scene import Scene
from jaxsusp.simulate import OBSERVABLES, Params, Simulation, make_simulation

from .fit import CLOSURE_FIELDS, _laplace, _log_errors, _require_x64
from .flowcurve import FlowCurves
from .prior import ClosurePrior

__all__ = [
    "WRT_NAMES",
    "ClosureCalibration",
    "ContactFit",
    "Ensemble",
    "GradientCheck",
    "RheometerTargets",
    "Surrogate",
    "WindowResponse",
    "calibrate_closure",
    "finite_difference_check",
    "fit_contact_parameters",
    "flow_curve_surrogate",
    "params_at",
    "presheared_ensemble",
    "rheometer_targets",
    "scene_params",
    "SimulationFailure",
    "window_response",
]

#: Differentiable parameters: log Lc, log delta_c (at fixed hr: = log delta_c/hr),
#: log of the imposed shear stress (stress control only).
WRT_NAMES = ("log_lc", "log_delta_c", "log_stress")
_FIELD = {"log_lc": "lc", "log_delta_c": "delta_c", "log_stress": "stress"}
#: Parameters fitted by :func:`fit_contact_parameters` (the stress is the experiment's, not a material's).
FIT_WRT = ("log_lc", "log_delta_c")
_INTEGRATORS = ("implicit", "euler")
# ln-misfit of a closure point that jams at trial constants (finite: LM rejects the step).
_JAMMED_LOG_MISFIT = 50.0
# Closure constants are fitted within exp(+-_CLOSURE_BOUND) of their start values.
_CLOSURE_BOUND = 12.0


class SimulationFailure(RuntimeError):
    """A member produced non-finite values (the window or the pre-shear is unusable)."""


# --------------------------------------------------------------------------- validation
def _positive_finite(name: str, value, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    ok = math.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ValueError(f"{name} = {value!r} must be finite and {'>= 0' if allow_zero else '> 0'}")
    return v


def _check_scene(scene) -> None:
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a jaxsusp.scene.Scene, got {type(scene).__name__}")
    if scene.dt is None:
        raise ValueError(
            "scene.dt is None: derivatives through a window need a FIXED step (the automatic step "
            "depends on the state and makes the step count vary); set e.g. scene.replace(dt=1e-3)")
    if scene.integrator not in _INTEGRATORS:
        raise ValueError(f"scene.integrator = {scene.integrator!r}: windows are integrated with a fixed "
                         f"step, use one of {_INTEGRATORS}")


def _check_wrt(wrt, control: str, allowed: Sequence[str] = WRT_NAMES) -> tuple[str, ...]:
    if isinstance(wrt, str):
        raise ValueError(f"wrt must be a sequence of names, got the string {wrt!r} (write ({wrt!r},))")
    wrt = tuple(wrt)
    bad = [w for w in wrt if w not in allowed]
    if bad:
        raise ValueError(f"wrt: unknown parameter(s) {bad}; expected names from {tuple(allowed)}")
    if len(set(wrt)) != len(wrt):
        raise ValueError(f"wrt: repeated name in {wrt}")
    if "log_stress" in wrt and control != "stress":
        raise ValueError("wrt: 'log_stress' needs a stress-controlled scene (control = 'stress')")
    return wrt


def _check_observables(observables) -> tuple[str, ...]:
    if isinstance(observables, str):
        raise ValueError(f"observables must be a sequence of names, got the string {observables!r}")
    observables = tuple(observables)
    if not observables:
        raise ValueError("observables: give at least one name")
    bad = [o for o in observables if o not in OBSERVABLES]
    if bad:
        raise ValueError(f"observables: unknown name(s) {bad}; known: {list(OBSERVABLES)}")
    if len(set(observables)) != len(observables):
        raise ValueError(f"observables: repeated name in {observables}")
    return observables


# --------------------------------------------------------------------------- simulations
_SIMULATIONS: dict = {}


def _simulation_key(scene: Scene, cg_tol: float):
    """Scenes that differ only in the drive, delta_c/hr or the seed share one Simulation:
    those enter through Params (traced), not through shapes or static flags."""
    drive = {"reduced_shear_rate": 1.0} if scene.control == "rate" else {"reduced_stress": 1.0}
    return scene.replace(seed=0, delta_c_over_hr=0.05, **drive), float(cg_tol)


def _simulation_for(scene: Scene, cg_tol: float) -> Simulation:
    key = _simulation_key(scene, cg_tol)
    sim = _SIMULATIONS.get(key)
    if sim is None:
        if len(_SIMULATIONS) >= 16:
            _SIMULATIONS.clear()
        sim = _SIMULATIONS[key] = make_simulation(key[0], cg_tol=cg_tol)
    return sim


def _strong(tree):
    """Strongly typed arrays (a weakly typed leaf would retrace the jitted window)."""
    return jax.tree_util.tree_map(lambda x: jnp.array(x, dtype=jnp.asarray(x).dtype), tree)


def scene_params(sim: Simulation, scene: Scene) -> Params:
    """The Params of ``scene`` on a (shared) Simulation: its Lc, delta_c, hr, law and stress."""
    law = scene.friction_law() if scene.mu is not None else sim.params.friction_law
    stress = scene.target_stress if scene.control == "stress" else 0.0
    return _strong(dataclasses.replace(
        sim.params, lc=scene.lc, delta_c=scene.delta_c, hr=scene.hr, nu=scene.nu,
        friction_law=law, stress=stress))


def params_at(base: Params, wrt: Sequence[str], theta) -> Params:
    """Params with p_k = p_ref,k exp(theta_k) for the names in ``wrt`` (theta (K,) real)."""
    theta = jnp.asarray(theta, float)
    changes = {_FIELD[w]: getattr(base, _FIELD[w]) * jnp.exp(theta[k]) for k, w in enumerate(wrt)}
    return _strong(dataclasses.replace(base, **changes))


def _tangent(params: Params, name: str) -> Params:
    """d params / d theta_name for params = p_ref exp(theta): the field itself, zeros elsewhere."""
    zero = jax.tree_util.tree_map(jnp.zeros_like, params)
    return dataclasses.replace(zero, **{_FIELD[name]: getattr(params, _FIELD[name])})


def _is_float(x) -> bool:
    return jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)


def _float0_tangent(state, dstate):
    """jvp tangent: float leaves from ``dstate``, float0 zeros for integer/bool leaves."""
    return jax.tree_util.tree_map(
        lambda x, d: d if _is_float(x) else np.zeros(np.shape(x), jax.dtypes.float0), state, dstate)


def _placeholder_tangent(state, dstate):
    """jvp output tangent with float0 leaves replaced by integer zeros (plain arrays)."""
    return jax.tree_util.tree_map(
        lambda x, d: d if _is_float(x) else jnp.zeros(jnp.shape(x), jnp.asarray(x).dtype), state, dstate)


def _zero_tangent(state):
    return jax.tree_util.tree_map(jnp.zeros_like, state)


_TANGENT_FNS: dict = {}


def _tangent_advance(sim: Simulation):
    """Jitted (state, params, dstate, dparams, strain_end) -> (state, ChunkStats, dstate, dmean).

    One compilation per Simulation and pair capacity: the window length, the
    parameters and the tangent direction are traced arguments. The state
    tangent is carried between calls (relax phase, then averaging phase).
    """
    entry = _TANGENT_FNS.get(id(sim))
    if entry is not None and entry[0] is sim:
        return entry[1]

    def fn(state, params, dstate, dparams, strain_end):
        (st, cs), (dst, dcs) = jax.jvp(
            lambda s, p: sim.advance(s, p, strain_end), (state, params), (_float0_tangent(state, dstate), dparams))
        return st, cs, _placeholder_tangent(st, dst), dcs.mean

    jitted = jax.jit(fn)
    if len(_TANGENT_FNS) >= 16:
        _TANGENT_FNS.clear()
    _TANGENT_FNS[id(sim)] = (sim, jitted)
    return jitted


def _normalise(state):
    """jax-md keeps ``cell_size`` (a jax Array) as static pytree metadata; comparing
    two such objects inside a trace fails (the comparison is staged). A Python
    float compares by value, everywhere."""
    nb = state.nbrs
    if nb.cell_size is not None and not isinstance(nb.cell_size, float):
        nb = dataclasses.replace(nb, cell_size=float(np.asarray(nb.cell_size)))
        state = dataclasses.replace(state, nbrs=nb)
    return state


def _reallocate(sim: Simulation, state):
    """New neighbour capacity (outside jit), never below the current one."""
    cap = _capacity(state)
    new = _normalise(sim.reallocate(state))
    return _pad_pairs(new, max(cap, _capacity(new)), len(sim.radii))


def _transplant(sim: Simulation, state):
    """A state of another Simulation of the same scene (other step control) as a state of
    ``sim``: its own neighbour list (allocated at the state's tilt), springs remapped
    by pair key."""
    try:
        new = sim.reallocate(state, growth=1.0)
    except TypeError:  # a simulator whose reallocate takes no growth factor
        new = sim.reallocate(state)
    return _normalise(new)


def _capacity(state) -> int:
    """Pair-buffer capacity: M of a Dense (N, M) list, P of a sparse (2, P) one."""
    return int(state.nbrs.idx.shape[1])


def _pad_pairs(state, capacity: int, n: int):
    """Pad the neighbour buffer to ``capacity`` (padding index N) and the springs with zeros.

    The listed pairs keep their order (padding entries are never pairs), so the
    per-pair springs y stay aligned. Members of an ensemble then share array
    shapes, hence one compilation of the window for all of them.
    """
    c0 = _capacity(state)
    if c0 == capacity:
        return state
    if c0 > capacity:
        raise ValueError(f"cannot shrink a neighbour buffer from {c0} to {capacity}")
    nb = state.nbrs
    pad = jnp.full(nb.idx.shape[:-1] + (capacity - c0,), n, nb.idx.dtype)
    nbrs = dataclasses.replace(nb, idx=jnp.concatenate([nb.idx, pad], axis=-1), max_occupancy=capacity)
    rows = int(_nb.pairs(nbrs).shape[1]) if nb.idx.shape[0] == n and hasattr(_nb, "pairs") else capacity
    y = jnp.concatenate([state.y, jnp.zeros((rows - state.y.shape[0],) + state.y.shape[1:], state.y.dtype)])
    return dataclasses.replace(state, nbrs=nbrs, y=y)


def _rounded_capacity(cap: int) -> int:
    """Round a buffer capacity up to a coarse grid (multiples of 2^(floor(log2 cap) - 1),
    at least 4: at most 50 % head-room), so that ensembles of one scene with
    different seeds, pre-sheared or not, usually share the array shapes and
    hence one compilation (a compilation costs ~20-30 s, the head-room a few %)."""
    grain = max(4, 2 ** max(int(math.floor(math.log2(max(cap, 1)))) - 1, 0))
    return int(math.ceil(cap / grain) * grain)


def _uniform(states, n: int) -> tuple:
    need = max(_capacity(s) for s in states)
    dense = states[0].nbrs.idx.shape[0] == n
    # A rebuilt list is at most as wide as jax-md's candidate list: N columns
    # (Dense, no cell list) or N (N - 1)/2 pairs (sparse).
    limit = n if dense else n * (n - 1) // 2
    cap = max(need, min(_rounded_capacity(need), limit))
    return tuple(_pad_pairs(s, cap, n) for s in states)


def _advance(sim: Simulation, state, params, strain_end: float, what: str):
    """sim.advance with neighbour-overflow handling (reallocate, redo) and a finiteness check."""
    for _ in range(8):
        new, cs = sim.advance(state, params, jnp.asarray(strain_end, float))
        if not bool(cs.overflow):
            break
        state = _reallocate(sim, state)
    else:
        raise SimulationFailure(f"{what}: neighbour buffer keeps overflowing")
    if not bool(cs.finite):
        raise SimulationFailure(f"{what}: non-finite state between strain {float(state.strain):.6g} "
                                f"and {strain_end:.6g}")
    return new, cs


# --------------------------------------------------------------------------- ensemble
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
    """

    scene: Scene
    simulation: Simulation
    params: Params
    states: tuple
    seeds: tuple
    preshear_strain: float
    preshear_eta: np.ndarray
    preshear_wall_s: float

    @property
    def n_members(self) -> int:
        return len(self.states)

    def replace_states(self, states) -> "Ensemble":
        """The same ensemble with other member states (e.g. after a window)."""
        return dataclasses.replace(self, states=_uniform(tuple(states), len(self.simulation.radii)))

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
    Returns:
      Ensemble.
    """
    _require_x64("inverse.simfit.presheared_ensemble")
    _check_scene(scene)
    if isinstance(n_members, bool) or not isinstance(n_members, (int, np.integer)) or n_members < 2:
        raise ValueError(f"n_members = {n_members!r} must be an integer >= 2 (the ensemble error needs two)")
    preshear_strain = _positive_finite("preshear_strain", preshear_strain, allow_zero=True)
    chunk_strain = _positive_finite("chunk_strain", chunk_strain)
    if isinstance(seed0, bool) or not isinstance(seed0, (int, np.integer)) or seed0 < 0:
        raise ValueError(f"seed0 = {seed0!r} must be a non-negative integer")
    cg_tol = _positive_finite("cg_tol", cg_tol)
    if simulation is None:
        sim = _simulation_for(scene, cg_tol)
    else:
        if not isinstance(simulation, Simulation):
            raise ValueError(f"simulation must be a jaxsusp Simulation, got {type(simulation).__name__}")
        if _simulation_key(simulation.scene, 0.0)[0] != _simulation_key(scene, 0.0)[0]:
            raise ValueError("simulation was built for an incompatible scene (it may differ from `scene` only "
                             "in the drive, delta_c/hr and the seed)")
        sim = simulation
    if params is None:
        params = scene_params(sim, scene)
    elif not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsusp.simulate.Params, got {type(params).__name__}")
    params = _strong(params)
    if preshear_step not in ("fixed", "auto"):
        raise ValueError(f"preshear_step = {preshear_step!r}: expected 'fixed' or 'auto'")
    pre_sim = sim if preshear_step == "fixed" else _simulation_for(
        _simulation_key(scene, cg_tol)[0].replace(dt=None), cg_tol)
    n = len(sim.radii)
    t0 = time.perf_counter()
    n_chunks = int(math.ceil(preshear_strain / chunk_strain - 1e-9)) if preshear_strain > 0 else 0
    starts = []
    for m in range(n_members):
        x, _ = random_packing(scene, seed=int(seed0) + m)
        st = _normalise(pre_sim.init(np.mod(x / sim.box_length, 1.0)))
        if scene.control == "stress":
            # First-step rate estimate (the shared Simulation's default is for stress 1): Einstein.
            st = dataclasses.replace(st, rate=jnp.asarray(float(params.stress) / (1 + 2.5 * scene.phi), float))
        starts.append(st)
    states, etas = [], []
    # Common pair capacity from the start: one compilation for every member.
    for m, st in enumerate(_uniform(starts, n)):
        seed = int(seed0) + m
        eta = []
        for c in range(n_chunks):
            end = min((c + 1) * chunk_strain, preshear_strain)
            st, cs = _advance(pre_sim, st, params, end, f"pre-shear of member seed {seed}")
            eta.append(float(cs.mean["eta"]))
        if pre_sim is not sim:
            st = _transplant(sim, st)
        states.append(st)
        etas.append(eta)
    return Ensemble(scene, sim, params, _uniform(states, n), tuple(range(seed0, seed0 + n_members)),
                    preshear_strain, np.asarray(etas, float).reshape(n_members, n_chunks),
                    time.perf_counter() - t0)


# --------------------------------------------------------------------------- windows
class WindowResponse(NamedTuple):
    """Window averages of an ensemble and their forward-mode derivatives.

    M members, O observables, K parameters (``wrt``, log-parameters).

    Attributes:
      observables, wrt: names.
      member_values: (M, O) window average of each member.
      member_jacobian: (M, O, K) d(window average)/d(log parameter) per member.
      value: (O,) ensemble mean (the simulation surrogate).
      stderr: (O,) standard error of the mean, std(ddof=1)/sqrt(M).
      jacobian: (O, K) ensemble mean of the member Jacobians.
      jacobian_stderr: (O, K) its standard error.
      states: tuple of the M member states at the end of the window.
      window_strain: (M,) strain actually averaged per member (= window under
        rate control; within a step of it under stress control).
      steps: (M,) time steps per member (relax + window).
      converged: all velocity solves converged; min_gap_over_hr: smallest
        surface gap met / hr (the contact wall keeps it above 0.2).
      wall_s: wall time (s).
    """

    observables: tuple
    wrt: tuple
    member_values: np.ndarray
    member_jacobian: np.ndarray
    value: np.ndarray
    stderr: np.ndarray
    jacobian: np.ndarray
    jacobian_stderr: np.ndarray
    states: tuple
    window_strain: np.ndarray
    steps: np.ndarray
    converged: bool
    min_gap_over_hr: float
    wall_s: float

    def get(self, name: str) -> tuple[float, float]:
        """(value, stderr) of one observable."""
        o = self.observables.index(name)
        return float(self.value[o]), float(self.stderr[o])


def _stderr(x: np.ndarray) -> np.ndarray:
    """Standard error of the mean over axis 0 (M >= 2 members)."""
    return np.std(x, axis=0, ddof=1) / math.sqrt(x.shape[0])


def _member_window(sim, state, params, ref, relax, window, wrt, observables, what):
    """One member: (values (O,), jacobian (O, K), end state, averaged strain, info dict with
    steps, converged, min_gap). A neighbour overflow reallocates the start state and redoes it."""
    start = float(state.strain)
    mid, end = start + relax, start + relax + window
    for _ in range(8):
        try:
            return _member_window_once(sim, state, params, ref, mid, end, relax > 0, wrt, observables, what)
        except _Overflow:
            state = _reallocate(sim, state)
    raise SimulationFailure(f"{what}: neighbour buffer keeps overflowing")


class _Overflow(Exception):
    pass


def _start(state, params, ref, stress_control: bool):
    """Window start state at ``params`` for a state sheared at ``ref``.

    Under stress control the first step's length is fixed_dt x (new rate)/(carried
    rate): the carried rate is rescaled by Sigma/Sigma_ref (the rate at unchanged
    viscosity), so that it transforms like the dynamics under the similarity
    (Sigma, Lc) -> (k Sigma, k Lc), which leaves eta_S exactly unchanged (eq. 3.3).
    Returns (state, d rate/d params as a function of the parameter tangent)."""
    if not stress_control:
        return state, lambda dp: 0.0
    rate = state.rate * params.stress / ref.stress
    return dataclasses.replace(state, rate=rate), lambda dp: rate * dp.stress / params.stress


def _member_window_once(sim, state, params, ref, mid, end, relax, wrt, observables, what):
    state, rate_tangent = _start(state, params, ref, sim.scene.control == "stress")

    def check(cs, a, b):
        if bool(cs.overflow):
            raise _Overflow
        if not bool(cs.finite):
            raise SimulationFailure(f"{what}: non-finite state in the window between strain {a:.6g} and {b:.6g}")

    info = dict(steps=0, converged=True, min_gap=math.inf)

    def note(cs):
        info["steps"] += int(cs.steps)
        info["converged"] &= bool(cs.all_converged)
        info["min_gap"] = min(info["min_gap"], float(cs.min_gap_over_hr))

    jac = np.zeros((len(observables), len(wrt)))
    if not wrt:
        st = state
        if relax:
            st, cs = sim.advance(st, params, jnp.asarray(mid, float))
            check(cs, float(state.strain), mid)
            note(cs)
        st_mid = st
        st, cs = sim.advance(st, params, jnp.asarray(end, float))
        check(cs, mid, end)
        note(cs)
        values = np.array([float(cs.mean[o]) for o in observables])
        return values, jac, st, float(st.strain - st_mid.strain), info
    fn = _tangent_advance(sim)
    values = None
    for k, name in enumerate(wrt):
        dp = _tangent(params, name)
        st, dst = state, _zero_tangent(state)
        dst = dataclasses.replace(dst, rate=jnp.asarray(rate_tangent(dp), state.rate.dtype))
        if relax:
            st, cs, dst, _ = fn(st, params, dst, dp, jnp.asarray(mid, float))
            check(cs, float(state.strain), mid)
            if k == 0:
                note(cs)
        st_mid = st
        st, cs, dst, dmean = fn(st, params, dst, dp, jnp.asarray(end, float))
        check(cs, mid, end)
        if k == 0:
            note(cs)
        v = np.array([float(cs.mean[o]) for o in observables])
        if values is None:
            values = v
        elif not np.allclose(v, values, rtol=1e-10, atol=0.0):
            # Deterministic primal: every tangent direction re-runs the same trajectory.
            raise SimulationFailure(f"{what}: the primal differs between tangent directions ({values} vs {v})")
        jac[:, k] = [float(dmean[o]) for o in observables]
    return values, jac, st, float(st.strain - st_mid.strain), info


def _resolve_params(ensemble: Ensemble, params) -> Params:
    if params is None:
        return ensemble.params
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsusp.simulate.Params, got {type(params).__name__}")
    if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(ensemble.params):
        raise ValueError("params: structure (friction-law kind) differs from the ensemble's Params")
    return _strong(params)


def _check_window(ensemble: Ensemble, window, relax) -> tuple[float, float]:
    window = _positive_finite("window", window)
    relax = _positive_finite("relax", relax, allow_zero=True)
    dt = ensemble.scene.dt
    if window < dt * (1 - 1e-9):
        raise ValueError(f"window = {window} is shorter than one step dt = {dt}")
    return window, relax


def window_response(
    ensemble: Ensemble,
    params: Params | None = None,
    window: float = 0.05,
    *,
    relax: float = 0.0,
    wrt: Sequence[str] = ("log_lc", "log_delta_c"),
    observables: Sequence[str] = ("eta",),
) -> WindowResponse:
    """Window averages of every member at ``params`` and their derivatives (forward mode).

    Each member starts from its ensemble state, is sheared ``relax`` strain
    (not averaged) then ``window`` strain (averaged, strain-weighted) at the
    scene's fixed step. Derivatives with respect to ln p (p = Lc, delta_c, or
    the imposed stress) are ``jax.jvp`` tangents through ``sim.advance``, one
    pass per parameter, the state tangent carried from the relax phase into
    the average. ``wrt=()`` runs the primal only (cheapest).

    Args:
      ensemble: from :func:`presheared_ensemble` (its states are not modified;
        the end states are returned).
      params: Params to evaluate at (default: the ensemble's reference).
      window: averaged strain (> 0, at least one step dt).
      relax: strain sheared at ``params`` before averaging (>= 0).
      wrt: names from :data:`WRT_NAMES`.
      observables: names from :data:`jaxsusp.simulate.OBSERVABLES`
        (dimensionless: viscosities eta_S, <mu>, Gamma, eta_S Gamma, ...).
    Returns:
      WindowResponse (values (O,), jacobian (O, K), their standard errors).
    """
    if not isinstance(ensemble, Ensemble):
        raise ValueError(f"ensemble must be an Ensemble (presheared_ensemble), got {type(ensemble).__name__}")
    params = _resolve_params(ensemble, params)
    window, relax = _check_window(ensemble, window, relax)
    wrt = _check_wrt(wrt, ensemble.scene.control)
    observables = _check_observables(observables)
    sim = ensemble.simulation
    t0 = time.perf_counter()
    vals, jacs, ends, strains, steps, conv, gap = [], [], [], [], [], True, math.inf
    for m, state in enumerate(ensemble.states):
        v, j, st, w, info = _member_window(sim, state, params, ensemble.params, relax, window, wrt, observables,
                                           f"member seed {ensemble.seeds[m]}")
        vals.append(v)
        jacs.append(j)
        ends.append(st)
        strains.append(w)
        steps.append(info["steps"])
        conv &= info["converged"]
        gap = min(gap, info["min_gap"])
    vals, jacs = np.asarray(vals), np.asarray(jacs)
    return WindowResponse(
        observables, wrt, vals, jacs, vals.mean(0), _stderr(vals), jacs.mean(0), _stderr(jacs),
        _uniform(ends, len(sim.radii)), np.asarray(strains), np.asarray(steps), conv, gap,
        time.perf_counter() - t0)


class GradientCheck(NamedTuple):
    """Forward-mode Jacobian against central finite differences, common random numbers.

    Attributes:
      wrt, observables: names; h: step in ln p.
      jacobian: (M, O, K) forward mode per member; fd: (M, O, K) central differences
        [f(theta + h) - f(theta - h)]/(2h) from the SAME member states.
      rel_error: (M, O, K) |jacobian - fd| / max(|jacobian|, |fd|, floor), floor =
        1e-6 |value| (a derivative of ln f below 1e-6 counts as zero).
      max_rel_error: max of rel_error (every member's gradient checked).
      mean_rel_error: (O, K) the same for the ensemble means.
    """

    wrt: tuple
    observables: tuple
    h: float
    jacobian: np.ndarray
    fd: np.ndarray
    rel_error: np.ndarray
    max_rel_error: float
    mean_rel_error: np.ndarray


def _rel_error(a, b, value):
    floor = 1e-6 * np.abs(value)
    return np.abs(a - b) / np.maximum(np.maximum(np.abs(a), np.abs(b)), np.maximum(floor, 1e-300))


def finite_difference_check(
    ensemble: Ensemble,
    params: Params | None = None,
    window: float = 0.05,
    *,
    relax: float = 0.0,
    wrt: Sequence[str] = ("log_lc", "log_delta_c"),
    observables: Sequence[str] = ("eta",),
    h: float = 1e-5,
    response: WindowResponse | None = None,
) -> GradientCheck:
    """Check :func:`window_response`'s Jacobian against central differences in ln p.

    Common random numbers: f(ln p + h) and f(ln p - h) are both evaluated from
    each member's own start state, so the difference sees only the parameter
    change (with independent states it would be swamped by the member spread).
    The step h (in ln p) trades truncation (h^2) against the solver tolerance
    and round-off (eps/h); 1e-5 suits cg_tol = 1e-9.

    Args:
      ensemble, params, window, relax, wrt, observables: as :func:`window_response`.
      h: step in ln p (> 0).
      response: an existing forward-mode response with the same settings (skips recomputing it).
    """
    h = _positive_finite("h", h)
    params = _resolve_params(ensemble, params)
    wrt = _check_wrt(wrt, ensemble.scene.control)
    observables = _check_observables(observables)
    if not wrt:
        raise ValueError("wrt: nothing to check")
    if response is None:
        response = window_response(ensemble, params, window, relax=relax, wrt=wrt, observables=observables)
    elif response.wrt != wrt or response.observables != observables:
        raise ValueError("response: its wrt/observables differ from those requested")
    fd = np.zeros_like(response.member_jacobian)
    for k in range(len(wrt)):
        e = np.zeros(len(wrt))
        e[k] = h
        plus = window_response(ensemble, params_at(params, wrt, e), window, relax=relax, wrt=(), observables=observables)
        minus = window_response(ensemble, params_at(params, wrt, -e), window, relax=relax, wrt=(), observables=observables)
        fd[:, :, k] = (plus.member_values - minus.member_values) / (2 * h)
    jac = response.member_jacobian
    rel = _rel_error(jac, fd, response.member_values[:, :, None])
    mean_rel = _rel_error(jac.mean(0), fd.mean(0), response.value[:, None])
    return GradientCheck(wrt, observables, h, jac, fd, rel, float(rel.max()), mean_rel)


# --------------------------------------------------------------------------- surrogate
@dataclasses.dataclass(frozen=True)
class Surrogate:
    """Simulation surrogate of the flow curve at P points (one ensemble each).

    Attributes:
      phi: (P,) volume fractions.
      control: (P,) "rate" or "stress".
      reduced_shear_rate: (P,) Gamma = 6 pi eta0 a1^2 gammadot/Lc: imposed
        (rate control) or the window average (stress control).
      reduced_stress: (P,) eta_S Gamma = Sigma_12/Sigma_c: imposed (stress
        control) or the window average (rate control).
      laws: tuple of the P friction laws (jaxsusp.friction.FrictionLaw).
      values, stderr: dict observable -> (P,) ensemble means and errors.
      jacobian, jacobian_stderr: dict observable -> (P, K) d/d ln p (``wrt``).
      wrt: parameter names; responses: the P WindowResponse.
      budget_member_strain: sum over points of M x (relax + window) x (1 + K):
        strain integrated, a tangent pass counted as one primal.
      wall_s: total wall time (s).
    """

    phi: np.ndarray
    control: tuple
    reduced_shear_rate: np.ndarray
    reduced_stress: np.ndarray
    laws: tuple
    values: dict
    stderr: dict
    jacobian: dict
    jacobian_stderr: dict
    wrt: tuple
    responses: tuple
    budget_member_strain: float
    wall_s: float

    @property
    def n_points(self) -> int:
        return int(self.phi.size)


def flow_curve_surrogate(
    ensembles: Sequence[Ensemble],
    window: float = 0.05,
    *,
    relax: float = 0.0,
    wrt: Sequence[str] = (),
    observables: Sequence[str] = ("eta", "mu_mean"),
    params: Sequence[Params] | None = None,
) -> Surrogate:
    """Window responses of several ensembles, collected as flow-curve points.

    The reduced shear rate and stress (needed by the closure) are always
    recorded: one of them is imposed, the other measured.

    Args:
      ensembles: P ensembles (one per (phi, drive) point).
      window, relax, wrt, observables: as :func:`window_response`.
      params: P Params (default: each ensemble's reference).
    """
    ensembles = _check_ensembles(ensembles)
    if params is not None and len(params) != len(ensembles):
        raise ValueError(f"params: {len(params)} given for {len(ensembles)} ensembles")
    observables = _check_observables(observables)
    obs_all = tuple(dict.fromkeys(observables + ("reduced_shear_rate", "reduced_stress")))
    responses, gam, sig, budget, wall = [], [], [], 0.0, 0.0
    for i, ens in enumerate(ensembles):
        p = _resolve_params(ens, None if params is None else params[i])
        r = window_response(ens, p, window, relax=relax, wrt=wrt, observables=obs_all)
        responses.append(r)
        if ens.scene.control == "rate":
            gam.append(6 * math.pi * float(p.gammadot) / float(p.lc))
            sig.append(r.get("reduced_stress")[0])
        else:
            gam.append(r.get("reduced_shear_rate")[0])
            sig.append(float(p.stress) * 6 * math.pi / float(p.lc))
        budget += ens.n_members * (relax + window) * (1 + len(r.wrt))
        wall += r.wall_s
    k = {o: responses[0].observables.index(o) for o in obs_all}
    return Surrogate(
        phi=np.array([e.scene.phi for e in ensembles]),
        control=tuple(e.scene.control for e in ensembles),
        reduced_shear_rate=np.asarray(gam),
        reduced_stress=np.asarray(sig),
        laws=tuple((params[i] if params is not None else e.params).friction_law for i, e in enumerate(ensembles)),
        values={o: np.array([r.value[k[o]] for r in responses]) for o in obs_all},
        stderr={o: np.array([r.stderr[k[o]] for r in responses]) for o in obs_all},
        jacobian={o: np.array([r.jacobian[k[o]] for r in responses]) for o in obs_all},
        jacobian_stderr={o: np.array([r.jacobian_stderr[k[o]] for r in responses]) for o in obs_all},
        wrt=responses[0].wrt,
        responses=tuple(responses),
        budget_member_strain=budget,
        wall_s=wall,
    )


def _check_ensembles(ensembles) -> tuple:
    if isinstance(ensembles, Ensemble):
        raise ValueError("ensembles must be a sequence of Ensemble (wrap a single one in a list)")
    ensembles = tuple(ensembles)
    if not ensembles:
        raise ValueError("ensembles: need at least one")
    for e in ensembles:
        if not isinstance(e, Ensemble):
            raise ValueError(f"ensembles: expected Ensemble items, got {type(e).__name__}")
    return ensembles


# --------------------------------------------------------------------------- rheometer targets
@dataclasses.dataclass(frozen=True)
class RheometerTargets:
    """Measured flow-curve points as targets of :func:`fit_contact_parameters` (stress control).

    A rheometer point (phi, Sigma_12 [Pa], eta [Pa s]) is simulated under stress
    control at the reduced stress Sigma_12/Sigma_c,ref (eq. 3.3, simulator
    units: Lc = 6 pi) and its target is eta_S = eta/eta0. A fitted lc_ratio
    multiplies every point's Lc, i.e. Sigma_c = lc_ratio x Sigma_c,ref, and
    Lc = 6 pi a1^2 Sigma_c [N] (eq. 3.5): the route by which simulations see
    Sigma_c without the closure's 1.69.

    Attributes (P points):
      rows: (P,) row indices into the flow curves.
      phi: (P,) volume fractions; stress: (P,) Sigma_12 [Pa] of the chosen rows.
      reduced_stress: (P,) Sigma_12/Sigma_c,ref.
      target, target_err: (P,) eta_S and its one-sigma error (the data's error
        column, or the pooled scatter estimate of :func:`inverse.estimate_log_scatter`).
      sigma_c_ref: Sigma_c,ref [Pa] (e.g. the closure fit's); a1: small radius [m].
      source: the flow curves' source.
    """

    rows: np.ndarray
    phi: np.ndarray
    stress: np.ndarray
    reduced_stress: np.ndarray
    target: np.ndarray
    target_err: np.ndarray
    sigma_c_ref: float
    a1: float
    source: str = ""

    def scenes(self, base: Scene) -> tuple:
        """One stress-controlled Scene per point: ``base`` (N, law, dt, ...) at the point's
        phi and reduced stress."""
        if not isinstance(base, Scene):
            raise ValueError(f"base must be a jaxsusp.Scene, got {type(base).__name__}")
        return tuple(base.replace(phi=float(p), control="stress", reduced_shear_rate=None, reduced_stress=float(r))
                     for p, r in zip(self.phi, self.reduced_stress))

    def sigma_c(self, fit: "ContactFit") -> tuple[float, float]:
        """Sigma_c [Pa] = lc_ratio x sigma_c_ref from a fit to these targets, and its error."""
        return fit.sigma_c(self.sigma_c_ref)

    def critical_load(self, fit: "ContactFit") -> tuple[float, float]:
        """Lc = 6 pi a1^2 Sigma_c [N] (eq. 3.5) from a fit to these targets, and its error."""
        sc, err = self.sigma_c(fit)
        k = 6.0 * math.pi * self.a1**2
        return k * sc, k * err


def rheometer_targets(curves, sigma_c_ref: float, points: Sequence[tuple[float, float]]) -> RheometerTargets:
    """Pick measured points for the simulation-based fit and reduce them (see :class:`RheometerTargets`).

    Args:
      curves: validated :class:`inverse.FlowCurves` with true (not apparent
        rim) viscosities.
      sigma_c_ref: reference critical stress [Pa] that reduces the stresses,
        e.g. ``fit_flow_curves(curves).sigma_c``.
      points: (phi, stress [Pa]) pairs: on the flow curve at that phi, the
        measured point nearest in ln stress (it must lie within a factor 1.25).
    """
    if not isinstance(curves, FlowCurves):
        raise ValueError(f"curves must be inverse.FlowCurves, got {type(curves).__name__}")
    if np.any(curves.apparent):
        raise ValueError(f"{curves.source}: apparent rim values present; apply inverse.correct_rim_values first")
    sigma_c_ref = _positive_finite("sigma_c_ref", sigma_c_ref)
    points = list(points)
    if not points:
        raise ValueError("points: give at least one (phi, stress_Pa) pair")
    sigma_log, _, _ = _log_errors(curves)
    rows = []
    for item in points:
        try:
            phi, stress = (float(v) for v in item)
        except (TypeError, ValueError):
            raise ValueError(f"points: expected (phi, stress_Pa) pairs, got {item!r}") from None
        if not (math.isfinite(stress) and stress > 0):
            raise ValueError(f"points: stress {stress!r} Pa must be positive")
        match = [p for p in curves.phi_values if abs(p - phi) < 1e-9]
        if not match:
            raise ValueError(f"points: no flow curve at phi = {phi:g}; the data have phi = {list(curves.phi_values)}")
        idx = curves.curve_indices(match[0])
        k = idx[np.argmin(np.abs(np.log(curves.stress[idx] / stress)))]
        if abs(math.log(curves.stress[k] / stress)) > math.log(1.25):
            raise ValueError(f"points: no measured stress within a factor 1.25 of {stress:g} Pa at phi = {phi:g} "
                             f"(measured {curves.stress[idx].min():.3g}..{curves.stress[idx].max():.3g} Pa)")
        if k in rows:
            raise ValueError(f"points: ({phi:g}, {stress:g} Pa) picks row {k} twice")
        rows.append(int(k))
    rows = np.asarray(rows)
    target = curves.relative_viscosity[rows]
    return RheometerTargets(rows=rows, phi=curves.phi[rows], stress=curves.stress[rows],
                            reduced_stress=curves.stress[rows] / sigma_c_ref, target=target,
                            target_err=target * sigma_log[rows], sigma_c_ref=sigma_c_ref, a1=curves.a1,
                            source=curves.source)


# --------------------------------------------------------------------------- closure calibration
@dataclasses.dataclass(frozen=True)
class ClosureCalibration:
    """Closure constants fitted to simulation surrogate points (:func:`calibrate_closure`).

    Attributes:
      closure: ClosureParams with the fitted fields.
      free: names of the fitted fields; values, stderr: (F,) fitted values and
        one-sigma errors (from the ensemble errors; inf if not identified).
      stderr_scaled: stderr x sqrt(max(1, chi2/dof)) (dof > 0), honest when
        the model misses the points by more than their errors.
      covariance: (F, F) covariance of ln(field) (theta coordinates).
      observable: "eta" (eq. 3.3) or "mu_mean" (eq. 3.4 against <mu>).
      chi2, dof: sum of squared weighted residuals, points - F.
      residuals: (P,) weighted residuals in ln(observable).
      model: (P,) model values at the optimum.
      identifiability: rank analysis of J^T W J (see inverse.fit), plus
        ``at_bound``: fields that ran to exp(+-12) of their start (the points
        do not constrain them; their error is reported as inf).
      converged: Levenberg-Marquardt converged inside the bounds.
    """

    closure: ClosureParams
    free: tuple
    values: np.ndarray
    stderr: np.ndarray
    stderr_scaled: np.ndarray
    covariance: np.ndarray
    observable: str
    chi2: float
    dof: int
    residuals: np.ndarray
    model: np.ndarray
    identifiability: dict
    converged: bool

    def prior(self, scaled: bool = True, source: str = "") -> ClosurePrior:
        """The fitted constants as a log-normal prior for :func:`inverse.fit_flow_curves`.

        Covariance of ln(field) from the calibration, times max(1, chi2/dof)
        when ``scaled`` (the default: where the closure misses the simulation
        points by more than their errors, the unscaled error would overstate
        what the simulations pin down). ValueError if a field was not
        identified or ran to its bound (no finite error to carry).

        Args:
          scaled: use the chi2-scaled covariance (stderr_scaled).
          source: description kept in the prior (default: a summary of the
            calibration: observable, points, chi2/dof).
        """
        bad = [f for f, e in zip(self.free, self.stderr) if not math.isfinite(e)]
        if bad:
            raise ValueError(f"closure calibration: {bad} not identified by the simulation points; "
                             "no prior can be made of it")
        factor = (self.stderr_scaled[0] / self.stderr[0]) ** 2 if scaled and self.stderr[0] > 0 else 1.0
        if not source:
            source = (f"closure calibrated against {self.residuals.size} simulation points ({self.observable}), "
                      f"chi2 = {self.chi2:.3g} for {self.dof} dof" + (", errors scaled by chi2/dof" if scaled else ""))
        return ClosurePrior(tuple(self.free), np.asarray(self.values), np.asarray(self.covariance) * factor, source)

    def summary(self) -> str:
        lines = [f"closure calibration against {self.residuals.size} simulation points ({self.observable})"]
        for name, v, e, es in zip(self.free, self.values, self.stderr, self.stderr_scaled):
            lines.append(f"  {name:<12} {v:.4g} +- {e:.3g} (scaled by chi2: +- {es:.3g})")
        lines.append(f"  chi2 = {self.chi2:.4g}, dof = {self.dof}")
        if self.identifiability.get("singular"):
            lines.append(f"  NOT IDENTIFIED: {', '.join(self.identifiability['unidentified'])}")
        if self.identifiability.get("at_bound"):
            lines.append(f"  RAN TO THE BOUND (not constrained): {', '.join(self.identifiability['at_bound'])}")
        return "\n".join(lines)


def _closure_model(theta, base: ClosureParams, free, phi, control, gam, sig, laws, observable):
    """(P,) model of the observable at closure constants exp(theta) for the free fields."""
    closure = dataclasses.replace(base, **{f: jnp.exp(theta[k]) for k, f in enumerate(free)})
    out = []
    for i in range(len(phi)):
        if observable == "mu_mean":
            out.append(laws[i].mu(sig[i] / closure.stress_scale, 1.0))
        elif control[i] == "rate":
            out.append(viscosity_vs_rate(phi[i], gam[i], laws[i], closure))
        else:
            out.append(viscosity_vs_stress(phi[i], sig[i], laws[i], closure))
    return jnp.stack(out)


def calibrate_closure(
    surrogate: Surrogate,
    free: Sequence[str] = ("stress_scale",),
    closure: ClosureParams = TABLE3,
    *,
    observable: str = "eta",
    max_iter: int = 100,
    tol: float = 1e-10,
) -> ClosureCalibration:
    """Fit closure constants (ln-transformed) to surrogate points, weighted by the ensemble errors.

    observable = "eta": chi2 = sum ((ln eta_sim - ln eta_closure)/(se/eta_sim))^2
    with eta_closure from eq. 3.3: ``viscosity_vs_rate(phi, Gamma)`` at
    rate-controlled points (the imposed Gamma) and ``viscosity_vs_stress(phi,
    eta_S Gamma)`` at stress-controlled ones (the imposed reduced stress), each
    with the point's own friction law (a constant law gives eq. 3.1).
    This is how the paper tuned the 1.69 ("in order the model to fit to the
    simulation", section 3.3).

    observable = "mu_mean": eq. 3.4 against the simulated mean friction
    coefficient, <mu> = law.mu(eta_S Gamma / stress_scale, 1) (figure 10: mu_eff
    is close to <mu>); only stress_scale can be free.

    Levenberg-Marquardt in theta = ln(field); covariance (J^T W J)^-1 with the
    rank analysis of :mod:`inverse.fit` (a field the points cannot see, e.g.
    stress_scale when every point is on the high-stress plateau of mu_eff, is
    reported as not identified).

    Args:
      surrogate: from :func:`flow_curve_surrogate` (with the observable recorded).
      free: closure fields to fit (:data:`inverse.CLOSURE_FIELDS`), at most P.
      closure: starting / fixed constants (Table 3 and 1.69).
      observable: "eta" or "mu_mean".
      max_iter, tol: LM iteration cap and relative chi2-change tolerance.
    """
    if not isinstance(surrogate, Surrogate):
        raise ValueError(f"surrogate must be a Surrogate (flow_curve_surrogate), got {type(surrogate).__name__}")
    if observable not in ("eta", "mu_mean"):
        raise ValueError(f"observable = {observable!r}: expected 'eta' or 'mu_mean'")
    if isinstance(free, str):
        raise ValueError(f"free must be a sequence of field names, got the string {free!r}")
    free = tuple(free)
    bad = [f for f in free if f not in CLOSURE_FIELDS]
    if bad or not free or len(set(free)) != len(free):
        raise ValueError(f"free = {free}: give distinct closure fields from {list(CLOSURE_FIELDS)}")
    if observable == "mu_mean" and free != ("stress_scale",):
        raise ValueError("observable='mu_mean' (eq. 3.4) involves only stress_scale: use free=('stress_scale',)")
    if observable not in surrogate.values:
        raise ValueError(f"the surrogate has no {observable!r} values; recorded: {list(surrogate.values)}")
    if not isinstance(closure, ClosureParams):
        raise ValueError(f"closure must be a ClosureParams, got {type(closure).__name__}")
    y, se = surrogate.values[observable], surrogate.stderr[observable]
    if not (np.all(np.isfinite(y)) and np.all(y > 0)):
        raise ValueError(f"{observable}: need finite positive simulated values, got {y}")
    if not (np.all(np.isfinite(se)) and np.all(se > 0)):
        raise ValueError(f"{observable}: need finite positive ensemble errors, got {se} (identical members?)")
    n_pts = surrogate.n_points
    if len(free) > n_pts:
        raise ValueError(f"free: {len(free)} fields cannot be fitted to {n_pts} points")
    if observable == "mu_mean" and any(law.kind == "constant" for law in surrogate.laws):
        raise ValueError("observable='mu_mean': a constant friction law does not depend on stress_scale")
    base = ClosureParams(**{f: float(getattr(closure, f)) for f in CLOSURE_FIELDS})
    data = (jnp.asarray(surrogate.phi), surrogate.control, jnp.asarray(surrogate.reduced_shear_rate),
            jnp.asarray(surrogate.reduced_stress), surrogate.laws)
    log_y, inv_s = jnp.asarray(np.log(y)), jnp.asarray(y / se)

    def residuals(theta):
        model = _closure_model(theta, base, free, *data, observable)
        ok = jnp.isfinite(model) & (model > 0)
        log_model = jnp.where(ok, jnp.log(jnp.where(ok, model, 1.0)), log_y + _JAMMED_LOG_MISFIT)
        return (log_y - log_model) * inv_s

    res_and_jac = jax.jit(lambda t: (residuals(t), jax.jacfwd(residuals)(t)))
    model_fn = jax.jit(lambda t: _closure_model(t, base, free, *data, observable))
    theta = np.log([float(getattr(base, f)) for f in free])
    # Box in ln(field): a field that runs off to 0 or inf (the points cannot see
    # it, e.g. stress_scale pushed onto the mu_eff plateau) stops at the bound.
    lo, hi = theta - _CLOSURE_BOUND, theta + _CLOSURE_BOUND
    r, jac = (np.asarray(a) for a in res_and_jac(jnp.asarray(theta)))
    chi2, lam, converged = float(r @ r), 1e-3, False
    for _ in range(max_iter):
        a = jac.T @ jac
        d = np.diag(a) + 1e-12 * max(np.diag(a).max(), 1e-300) + 1e-300
        # jac = d r/d theta (r = data - model): the Gauss-Newton step is -(J^T J)^-1 J^T r.
        step = -np.linalg.solve(a + lam * np.diag(d), jac.T @ r)
        trial = np.clip(theta + step, lo, hi)
        r_t, jac_t = (np.asarray(v) for v in res_and_jac(jnp.asarray(trial)))
        chi2_t = float(r_t @ r_t)
        if np.isfinite(chi2_t) and chi2_t <= chi2:
            small = chi2 - chi2_t <= tol * max(chi2, 1e-300) or np.max(np.abs(step)) < 1e-12
            theta, r, jac, chi2, lam = trial, r_t, jac_t, chi2_t, max(lam * 0.3, 1e-12)
            if small:
                converged = True
                break
        else:
            lam *= 10.0
            if lam > 1e12:
                converged = bool(np.max(np.abs(jac.T @ r)) < 1e-8 * max(1.0, chi2))
                break
    lap = _laplace(jac.T @ jac, free)
    cov = lap["covariance"]
    err_theta = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    at_bound = [f for k, f in enumerate(free) if min(theta[k] - lo[k], hi[k] - theta[k]) < 1e-6]
    for name in set(lap["unidentified"]) | set(at_bound):
        err_theta[free.index(name)] = math.inf
    lap["at_bound"] = at_bound
    converged = converged and not at_bound
    values = np.exp(theta)
    dof = n_pts - len(free)
    scale = math.sqrt(max(1.0, chi2 / dof)) if dof > 0 else 1.0
    fitted = dataclasses.replace(base, **{f: float(v) for f, v in zip(free, values)})
    model = np.asarray(model_fn(jnp.asarray(theta)))
    lap = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in lap.items() if k != "covariance"}
    return ClosureCalibration(fitted, free, values, values * err_theta, values * err_theta * scale, cov,
                              observable, chi2, dof, r, model, lap, converged)


# --------------------------------------------------------------------------- contact fit
@dataclasses.dataclass(frozen=True)
class ContactFit:
    """Result of :func:`fit_contact_parameters` (simulator units; one-sigma errors).

    Attributes:
      wrt: fitted names (subset of ("log_lc", "log_delta_c")).
      theta: (K,) ln(p/p_ref) at the optimum; stderr: (K,) from (J^T W J)^-1
        (inf if not identified); covariance (K, K); correlation (K, K).
      ratios: {name: exp(theta)}, ratio_err: {name: exp(theta) stderr}.
      lc_ratio, delta_c_over_hr (and their errors): the physical values;
        Lc = lc_ratio x each point's reference Lc.
      sensitivity: (P, K) d ln y / d ln p at the optimum; sensitivity_err: (P, K).
      identifiability: per-parameter dict (sigma, max |sensitivity| and its
        error, the relative change of y for a factor 2 in p, weak flag, note)
        plus the rank analysis of J^T W J.
      chi2, dof: at the optimum (weights include target and ensemble errors).
      model, model_err, target, target_err: (P,) values of y.
      n_iter, converged, history: iterations, convergence (every step below
        step_tol sigma), [(theta, chi2)] per evaluation.
      gradient_check: GradientCheck per point at the optimum (or None).
      budget_member_strain: strain integrated over all evaluations (a tangent
        pass counted as one primal: M x (relax + window) x (1 + K) per point),
        plus the re-shear and the gradient check; wall_s: wall time (s).
      observable: the fitted observable.
      ensembles: the P ensembles as last evaluated (re-sheared ones with
        ``reshear_strain > 0``; the inputs otherwise).
      messages: rejected (failed) trials and parameters left on their bound.
    """

    wrt: tuple
    theta: np.ndarray
    stderr: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    ratios: dict
    ratio_err: dict
    lc_ratio: float
    lc_ratio_err: float
    delta_c_over_hr: float
    delta_c_over_hr_err: float
    sensitivity: np.ndarray
    sensitivity_err: np.ndarray
    identifiability: dict
    chi2: float
    dof: int
    model: np.ndarray
    model_err: np.ndarray
    target: np.ndarray
    target_err: np.ndarray
    n_iter: int
    converged: bool
    history: list
    gradient_check: tuple | None
    budget_member_strain: float
    wall_s: float
    observable: str
    ensembles: tuple
    messages: tuple = ()

    def sigma_c(self, sigma_c_ref: float) -> tuple[float, float]:
        """Sigma_c = lc_ratio x sigma_c_ref (eq. 3.5: Lc = 6 pi a1^2 Sigma_c), with its error.

        sigma_c_ref: the Sigma_c (any unit, e.g. Pa) that defined the reference
        (under stress control: the one used to reduce the target stresses).
        """
        sigma_c_ref = _positive_finite("sigma_c_ref", sigma_c_ref)
        return self.lc_ratio * sigma_c_ref, self.lc_ratio_err * sigma_c_ref

    def summary(self) -> str:
        lines = [f"contact-parameter fit to {self.target.size} points ({self.observable}, "
                 f"{self.n_iter} iterations, {'converged' if self.converged else 'NOT converged'})"]
        for k, w in enumerate(self.wrt):
            lines.append(f"  {w:<12} theta = {self.theta[k]:+.4f} +- {self.stderr[k]:.3g}  "
                         f"(ratio {self.ratios[w]:.4g} +- {self.ratio_err[w]:.3g})")
        if "log_delta_c" in self.wrt:
            lines.append(f"  delta_c/hr = {self.delta_c_over_hr:.4g} +- {self.delta_c_over_hr_err:.3g}")
        lines.append(f"  chi2 = {self.chi2:.4g}, dof = {self.dof}")
        for w in self.wrt:
            lines.append(f"  {self.identifiability[w]['note']}")
        if self.gradient_check is not None:
            worst = max(c.max_rel_error for c in self.gradient_check)
            lines.append(f"  forward mode vs central differences (CRN): max relative error {worst:.2e}")
        lines += [f"  NOTE: {m}" for m in self.messages]
        return "\n".join(lines)


def _identifiability(wrt, theta_err, sens, sens_err, log_err, threshold):
    """Per-parameter statement from the sensitivities S_ik = d ln y_i / d theta_k."""
    out = {}
    for k, w in enumerate(wrt):
        i = int(np.argmax(np.abs(sens[:, k])))
        s, e = float(sens[i, k]), float(sens_err[i, k])
        change = abs(2.0 ** s - 1.0)  # relative change of y for a factor 2 in p
        weak = (not math.isfinite(theta_err[k])) or theta_err[k] > threshold
        label = {"log_lc": "Lc", "log_delta_c": "delta_c/hr"}[w]
        note = (f"{label}: max |d ln y/d ln p| = {abs(s):.3g} +- {e:.2g} (point {i}); a factor 2 in {label} "
                f"changes y by {100 * change:.3g} % against a per-point error of {100 * float(np.median(log_err)):.3g} %; "
                f"sigma(ln p) = {theta_err[k]:.3g}: "
                + ("WEAKLY IDENTIFIED (not pinned within a factor exp(%.3g))" % threshold if weak else "identified"))
        out[w] = dict(sigma_log=float(theta_err[k]), max_abs_sensitivity=abs(s), sensitivity_err=e,
                      point=i, change_for_factor_2=change, weak=bool(weak), note=note)
    return out


def fit_contact_parameters(
    ensembles: Sequence[Ensemble],
    target,
    target_err,
    *,
    wrt: Sequence[str] = ("log_lc",),
    theta0=None,
    window: float = 0.05,
    relax: float = 0.0,
    observable: str = "eta",
    max_iter: int = 10,
    step_tol: float = 0.05,
    max_step: float = 1.0,
    theta_bound: float = 3.0,
    reshear_strain: float = 0.0,
    check_gradients: bool = True,
    fd_step: float = 1e-5,
    weak_threshold: float = math.log(2.0),
) -> ContactFit:
    """Fit ln Lc and/or ln delta_c/hr so that the surrogate matches target values.

    Residuals r_i = (ln t_i - ln y_i(theta)) / s_i, with y_i the ensemble-mean
    window average of ``observable`` at point i, parameters
    p = p_ref exp(theta) (:func:`params_at`), and s_i^2 = (dt_i/t_i)^2 +
    (se_i/y_i)^2 (target error and ensemble error). Steps: Gauss-Newton with
    Levenberg-Marquardt damping, A = (d ln y/d theta)/s from the forward-mode
    Jacobian, delta = (A^T A + lambda diag A^T A)^-1 A^T r, scaled to a trust
    radius (``max_step`` in ln p, halved on each rejection) and kept inside
    |theta_k| <= ``theta_bound``; with ``reshear_strain = 0`` (sample-average
    approximation, deterministic) a step that raises chi2 is rejected and
    lambda raised. A trial whose simulation fails (non-finite state, or a
    non-positive observable) is rejected too, the states restored. Converged
    when every |delta_k| < step_tol sigma_k; a parameter left on its bound is
    reported (not converged: the data pull it beyond the window protocol's
    trusted range, typically because the noise exceeds the signal).
    Covariance (J^T W J)^-1 at the last evaluation; a parameter whose sigma
    exceeds ``weak_threshold`` (ln units) is reported as weakly identified,
    with the sensitivity behind it (see ContactFit.identifiability).

    Args:
      ensembles: P ensembles (their reference Params define p_ref; all must
        share delta_c/hr if "log_delta_c" is fitted).
      target: (P,) positive target values of ``observable`` (e.g. eta_S).
      target_err: (P,) one-sigma errors of the targets (>= 0).
      wrt: parameters, from ("log_lc", "log_delta_c").
      theta0: (K,) start (default zeros: the reference).
      window, relax: window protocol (:func:`window_response`).
      observable: a positive observable of :data:`jaxsusp.simulate.OBSERVABLES`.
      max_iter: evaluations of the surrogate (each M x P x K tangent windows).
      step_tol, max_step: convergence threshold (in sigma) and trust radius (ln units).
      theta_bound: largest |ln p/p_ref| tried (3: a factor 20).
      reshear_strain: strain sheared at the current parameters before each
        evaluation (0: fixed states; > 0: the windows start from the steady
        microstructure of the current iterate).
      check_gradients: check the final Jacobian against central differences
        (common random numbers) at every point.
      fd_step: step in ln p of that check.
      weak_threshold: sigma(ln p) above which a parameter is flagged weakly identified.
    """
    t_start = time.perf_counter()
    ensembles = _check_ensembles(ensembles)
    n_pts = len(ensembles)
    wrt = _check_wrt(wrt, "rate", allowed=FIT_WRT)
    if not wrt:
        raise ValueError("wrt: give at least one parameter to fit")
    if observable not in OBSERVABLES:
        raise ValueError(f"observable = {observable!r}: not one of {list(OBSERVABLES)}")
    target = np.asarray(target, float)
    target_err = np.asarray(target_err, float)
    if target.shape != (n_pts,) or target_err.shape != (n_pts,):
        raise ValueError(f"target and target_err must have shape ({n_pts},) (one per ensemble), "
                         f"got {target.shape} and {target_err.shape}")
    if not (np.all(np.isfinite(target)) and np.all(target > 0)):
        raise ValueError(f"target must be finite and > 0 (the fit is in ln {observable}), got {target}")
    if not (np.all(np.isfinite(target_err)) and np.all(target_err >= 0)):
        raise ValueError(f"target_err must be finite and >= 0, got {target_err}")
    theta = np.zeros(len(wrt)) if theta0 is None else np.asarray(theta0, float)
    if theta.shape != (len(wrt),) or not np.all(np.isfinite(theta)):
        raise ValueError(f"theta0 must be {len(wrt)} finite numbers (ln p/p_ref for {wrt}), got {theta0!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter = {max_iter!r} must be an integer >= 1")
    step_tol = _positive_finite("step_tol", step_tol)
    max_step = _positive_finite("max_step", max_step)
    theta_bound = _positive_finite("theta_bound", theta_bound)
    if np.any(np.abs(theta) > theta_bound):
        raise ValueError(f"theta0 = {theta0!r} lies outside |theta| <= theta_bound = {theta_bound}")
    reshear_strain = _positive_finite("reshear_strain", reshear_strain, allow_zero=True)
    weak_threshold = _positive_finite("weak_threshold", weak_threshold)
    if "log_delta_c" in wrt:
        ratios = {round(float(e.params.delta_c / e.params.hr), 12) for e in ensembles}
        if len(ratios) != 1:
            raise ValueError(f"the ensembles' reference delta_c/hr differ ({sorted(ratios)}): no common parameter")
    for e in ensembles:
        _check_window(e, window, relax)

    log_t = np.log(target)
    rel_t = target_err / target
    budget = 0.0

    def evaluate(th, ens):
        nonlocal budget
        resp = []
        for e in ens:
            resp.append(window_response(e, params_at(e.params, wrt, th), window, relax=relax, wrt=wrt,
                                        observables=(observable,)))
            budget += e.n_members * (relax + window) * (1 + len(wrt))
        y = np.array([r.value[0] for r in resp])
        if not np.all(y > 0):
            raise SimulationFailure(f"{observable} <= 0 at theta = {th}: cannot fit in ln {observable}")
        se = np.array([r.stderr[0] for r in resp])
        jac = np.array([r.jacobian[0] for r in resp])  # (P, K) dy/dtheta
        jse = np.array([r.jacobian_stderr[0] for r in resp])
        s = np.sqrt(rel_t**2 + (se / y) ** 2)
        if not np.all(s > 0):
            raise ValueError("zero error at a point (target_err = 0 and identical members): no weights")
        r = (log_t - np.log(y)) / s
        a = jac / y[:, None] / s[:, None]
        return dict(theta=th.copy(), y=y, se=se, jac=jac, jse=jse, s=s, r=r, a=a, chi2=float(r @ r), resp=resp)

    def reshear(ens, th):
        nonlocal budget
        if reshear_strain == 0:
            return ens
        out = []
        for e in ens:
            p = params_at(e.params, wrt, th)
            sts = [_advance(e.simulation, st, p, float(st.strain) + reshear_strain, f"re-shear seed {e.seeds[m]}")[0]
                   for m, st in enumerate(e.states)]
            budget += e.n_members * reshear_strain
            out.append(e.replace_states(sts))
        return out

    current = list(ensembles)
    current = reshear(current, theta)
    ev = evaluate(theta, current)
    history = [(theta.copy(), ev["chi2"])]
    lam, radius, converged, n_iter, messages = 1e-3, max_step, False, 1, []
    while n_iter < max_iter:
        a, r = ev["a"], ev["r"]
        ata = a.T @ a
        diag = np.diag(ata) + 1e-12 * max(np.diag(ata).max(), 1e-300) + 1e-300
        step = np.linalg.solve(ata + lam * np.diag(diag), a.T @ r)
        # Trust radius in ln p: scale (keeps the direction), halved on rejection.
        step = step * min(1.0, radius / max(np.max(np.abs(step)), 1e-300))
        sigma = np.sqrt(np.clip(np.diag(_laplace(ata, wrt)["covariance"]), 0.0, None))
        if np.all(np.abs(step) < step_tol * np.where(sigma > 0, sigma, np.inf)):
            converged = True
            break
        trial = np.clip(ev["theta"] + step, -theta_bound, theta_bound)
        if np.all(trial == ev["theta"]):  # pinned against the bound
            break
        before = current
        n_iter += 1
        try:
            current = reshear(current, trial)
            ev_t = evaluate(trial, current)
        except SimulationFailure as exc:
            messages.append(f"trial theta = {np.round(trial, 4).tolist()} rejected: {exc}")
            history.append((trial.copy(), math.inf))
            current = before
            lam, radius = lam * 10.0, 0.5 * min(radius, float(np.max(np.abs(trial - ev["theta"]))))
            continue
        history.append((trial.copy(), ev_t["chi2"]))
        if reshear_strain > 0 or ev_t["chi2"] <= ev["chi2"]:
            ev, lam, radius = ev_t, max(lam * 0.3, 1e-9), max_step
        else:
            lam, radius = lam * 10.0, 0.5 * min(radius, float(np.max(np.abs(trial - ev["theta"]))))
    a = ev["a"]
    lap = _laplace(a.T @ a, wrt)
    cov = lap["covariance"]
    err = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    for name in lap["unidentified"]:
        err[wrt.index(name)] = math.inf
    at_bound = [w for k, w in enumerate(wrt) if abs(ev["theta"][k]) >= theta_bound * (1 - 1e-12)]
    if at_bound:
        converged = False
        messages.append(f"{at_bound} on the bound |theta| = {theta_bound}: the targets pull beyond the "
                        "trusted range (noise larger than the signal?); errors are those at the bound")
    sd = np.where(np.isfinite(err) & (err > 0), err, 1.0)
    corr = cov / sd[:, None] / sd[None, :]
    th = ev["theta"]
    sens = ev["jac"] / ev["y"][:, None]
    sens_err = ev["jse"] / ev["y"][:, None]
    ident = _identifiability(wrt, err, sens, sens_err, np.sqrt(rel_t**2 + (ev["se"] / ev["y"]) ** 2), weak_threshold)
    ident["rank_analysis"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                              for k, v in lap.items() if k != "covariance"}
    ident["at_bound"] = at_bound
    ratios = {w: float(math.exp(th[k])) for k, w in enumerate(wrt)}
    ratio_err = {w: ratios[w] * float(err[k]) for k, w in enumerate(wrt)}
    ref_dc = float(ensembles[0].params.delta_c / ensembles[0].params.hr)
    checks = None
    if check_gradients:
        checks = tuple(
            finite_difference_check(e, params_at(e.params, wrt, th), window, relax=relax, wrt=wrt,
                                    observables=(observable,), h=fd_step, response=ev["resp"][i])
            for i, e in enumerate(current))
        budget += sum(e.n_members * (relax + window) * 2 * len(wrt) for e in current)
    return ContactFit(
        wrt=wrt, theta=th, stderr=err, covariance=cov, correlation=corr, ratios=ratios, ratio_err=ratio_err,
        lc_ratio=ratios.get("log_lc", 1.0), lc_ratio_err=ratio_err.get("log_lc", 0.0),
        delta_c_over_hr=ref_dc * ratios.get("log_delta_c", 1.0),
        delta_c_over_hr_err=ref_dc * ratio_err.get("log_delta_c", 0.0),
        sensitivity=sens, sensitivity_err=sens_err, identifiability=ident,
        chi2=ev["chi2"], dof=n_pts - len(wrt), model=ev["y"], model_err=ev["se"], target=target,
        target_err=target_err, n_iter=n_iter, converged=converged, history=history, gradient_check=checks,
        budget_member_strain=budget, wall_s=time.perf_counter() - t_start, observable=observable,
        ensembles=tuple(current), messages=tuple(messages))
