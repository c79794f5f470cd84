"""Window responses of an ensemble and their forward-mode derivatives, checked by finite differences.

Every member is advanced over a short strain window at fixed step
(``scene.dt``): ``relax`` strain (not averaged; lets the stiff contact mode,
relaxation strain ~1e-2 Gamma, adjust to new parameters), then ``window``
strain whose strain-weighted averages (eta, mu_mean, ...;
:data:`jaxsusp.simulate.OBSERVABLES`) are the outputs. Their derivatives with
respect to log Lc, log delta_c (and log Sigma_12 under stress control) come
from ``jax.jvp`` through ``sim.advance``, one tangent per parameter (no
reverse-mode tape). Under stress control the carried shear rate of the start
state is rescaled by Sigma/Sigma_ref, so that the discrete window keeps the
similarity eta_S(Sigma, Lc) = eta_S(k Sigma, k Lc) of the dynamics exactly.
The ensemble mean is the simulation surrogate of the flow curve at that point,
with the standard error of the mean, std/sqrt(M), for values and Jacobian.
:func:`finite_difference_check` compares every such Jacobian with central
differences from the same member states (common random numbers).
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp import members
from jaxsusp import neighbours as nb
from jaxsusp.simulate import OBSERVABLES, Params, Simulation

from .checks import positive_finite
from .ensemble import Ensemble, SimulationFailure, strong, uniform_capacity

__all__ = [
    "FIT_WRT",
    "WRT_NAMES",
    "GradientCheck",
    "WindowResponse",
    "check_observables",
    "check_window",
    "check_wrt",
    "ensemble_stderr",
    "finite_difference_check",
    "params_at",
    "resolve_params",
    "tangent_advance",
    "window_response",
]

#: Differentiable parameters: log Lc, log delta_c (at fixed hr: = log delta_c/hr),
#: log of the imposed shear stress (stress control only).
WRT_NAMES = ("log_lc", "log_delta_c", "log_stress")
_FIELD = {"log_lc": "lc", "log_delta_c": "delta_c", "log_stress": "stress"}
#: Parameters fitted by :func:`inverse.contact_fit.fit_contact_parameters` (the stress is the experiment's).
FIT_WRT = ("log_lc", "log_delta_c")


def check_wrt(wrt, control: str, allowed: Sequence[str] = WRT_NAMES) -> tuple[str, ...]:
    """``wrt`` as a tuple of distinct names from ``allowed`` (log_stress only under stress control)."""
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


def check_observables(observables) -> tuple[str, ...]:
    """``observables`` as a non-empty tuple of distinct names of :data:`jaxsusp.simulate.OBSERVABLES`."""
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


def params_at(base: Params, wrt: Sequence[str], theta) -> Params:
    """Params with p_k = p_ref,k exp(theta_k) for the names in ``wrt`` (theta (K,) real)."""
    theta = jnp.asarray(theta, float)
    changes = {_FIELD[w]: getattr(base, _FIELD[w]) * jnp.exp(theta[k]) for k, w in enumerate(wrt)}
    return strong(dataclasses.replace(base, **changes))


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


#: Jitted tangent advances by Simulation (id, with the Simulation kept to detect reuse of an id).
_TANGENT_FNS: dict = {}


def _jvp_advance(advance):
    def fn(state, params, dstate, dparams, strain_end):
        (st, cs), (dst, dcs) = jax.jvp(
            lambda s, p: advance(s, p, strain_end), (state, params), (_float0_tangent(state, dstate), dparams))
        return st, cs, _placeholder_tangent(st, dst), dcs.mean

    return fn


def tangent_advance(sim):
    """Jitted (state, params, dstate, dparams, strain_end) -> (state, ChunkStats, dstate, dmean).

    One compilation per Simulation and pair capacity: the window length, the
    parameters and the tangent direction are traced arguments. The state
    tangent is carried between calls (relax phase, then averaging phase).
    For a :class:`jaxsusp.members.BatchedSimulation` the states, their
    tangents, the stats and strain_end carry a leading member axis; params
    and their tangent are shared.
    """
    entry = _TANGENT_FNS.get(id(sim))
    if entry is not None and entry[0] is sim:
        return entry[1]
    if isinstance(sim, members.BatchedSimulation):
        batched = members.vmap_members(_jvp_advance(sim.member_advance), in_axes=(0, None, 0, None, 0))

        def jitted(state, params, dstate, dparams, strain_end):
            return batched(state, params, dstate, dparams, members.per_member(strain_end, state))
    else:
        jitted = jax.jit(_jvp_advance(sim.advance))
    if len(_TANGENT_FNS) >= 16:
        _TANGENT_FNS.clear()
    _TANGENT_FNS[id(sim)] = (sim, jitted)
    return jitted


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


def ensemble_stderr(x: np.ndarray) -> np.ndarray:
    """Standard error of the mean over axis 0 (M >= 2 members)."""
    return np.std(x, axis=0, ddof=1) / math.sqrt(x.shape[0])


def _member_window(sim, state, params, ref, relax, window, wrt, observables, what):
    """One member, or stacked members on a :class:`jaxsusp.members.BatchedSimulation`:
    (values (O,), jacobian (O, K), end state, averaged strain, info dict with steps,
    converged, min_gap), with a leading (M,) axis on values, jacobian, strain and steps
    for stacked members. A neighbour overflow anywhere in the window reallocates the
    START state and redoes the whole window (:func:`jaxsusp.neighbours.advance_until`)."""
    protocol = _MemberWindow(sim, ref, relax, window, tuple(wrt), tuple(observables), what)
    try:
        _, st, out = nb.advance_until(protocol, state, params, np.asarray(state.strain) + relax + window, what=what)
    except nb.NeighbourOverflowError as exc:
        raise SimulationFailure(str(exc)) from exc
    return out.values, out.jacobian, st, out.window_strain, out.info


class _Overflow(Exception):
    """A chunk of the window overflowed its neighbour buffer."""


class _WindowOutcome(NamedTuple):
    overflow: bool
    values: np.ndarray | None = None
    jacobian: np.ndarray | None = None
    window_strain: float | np.ndarray = 0.0
    info: dict | None = None


@dataclasses.dataclass(frozen=True)
class _MemberWindow:
    """The window protocol of one member or of stacked members (``relax`` strain, then the
    averaged ``window``, with one tangent pass per parameter) as the ``advance``/``reallocate``
    pair that :func:`jaxsusp.neighbours.advance_until` drives."""

    sim: object
    ref: Params
    relax: float
    window: float
    wrt: tuple
    observables: tuple
    what: str

    def advance(self, state, params, strain_end):
        start = np.asarray(state.strain, float)
        mid, end = start + self.relax, start + self.relax + self.window
        try:
            values, jac, st, w, info = _member_window_once(self.sim, state, params, self.ref, mid, end,
                                                           self.relax > 0, self.wrt, self.observables, self.what)
        except _Overflow:
            return state, _WindowOutcome(True)
        return st, _WindowOutcome(False, values, jac, w, info)

    def reallocate(self, state):
        return self.sim.reallocate(state)


def _start(state, params, ref, stress_control: bool):
    """Window start state at ``params`` for a state sheared at ``ref``.

    Under stress control the first step's length is fixed_dt x (new rate)/(carried
    rate): the carried rate is rescaled by Sigma/Sigma_ref (the rate at unchanged
    viscosity), so that it transforms like the dynamics under the similarity
    (Sigma, Lc) -> (k Sigma, k Lc), which leaves eta_S exactly unchanged (eq. 3.3).
    Returns (state, d rate/d params as a function of the parameter tangent)."""
    if not stress_control:
        return state, lambda dp: jnp.zeros_like(state.rate)
    rate = state.rate * params.stress / ref.stress
    return dataclasses.replace(state, rate=rate), lambda dp: rate * dp.stress / params.stress


def _member_window_once(sim, state, params, ref, mid, end, relax, wrt, observables, what):
    """The window once (no reallocation). mid, end: () or (M,) strains."""
    state, rate_tangent = _start(state, params, ref, sim.scene.control == "stress")
    start = np.asarray(state.strain, float)

    def check(cs, a, b):
        if np.any(np.asarray(cs.overflow)):
            raise _Overflow
        if not np.all(np.asarray(cs.finite)):
            raise SimulationFailure(f"{what}: non-finite state in the window between strain "
                                    f"{float(np.min(a)):.6g} and {float(np.max(b)):.6g}"
                                    f"{members.which_failed(cs.finite)}")

    info = dict(steps=0, converged=True, min_gap=math.inf)

    def note(cs):
        info["steps"] = info["steps"] + np.asarray(cs.steps, int)
        info["converged"] &= bool(np.all(cs.all_converged))
        info["min_gap"] = min(info["min_gap"], float(np.min(cs.min_gap_over_hr)))

    def averages(mean):  # (O,) or (M, O)
        return np.stack([np.asarray(mean[o], float) for o in observables], axis=-1)

    jac = np.zeros(start.shape + (len(observables), len(wrt)))
    if not wrt:
        st = state
        if relax:
            st, cs = sim.advance(st, params, jnp.asarray(mid, float))
            check(cs, start, mid)
            note(cs)
        st_mid = st
        st, cs = sim.advance(st, params, jnp.asarray(end, float))
        check(cs, mid, end)
        note(cs)
        return averages(cs.mean), jac, st, np.asarray(st.strain - st_mid.strain, float), info
    fn = tangent_advance(sim)
    values = None
    for k, name in enumerate(wrt):
        dp = _tangent(params, name)
        st, dst = state, _zero_tangent(state)
        dst = dataclasses.replace(dst, rate=jnp.asarray(rate_tangent(dp), state.rate.dtype))
        if relax:
            st, cs, dst, _ = fn(st, params, dst, dp, jnp.asarray(mid, float))
            check(cs, start, mid)
            if k == 0:
                note(cs)
        st_mid = st
        st, cs, dst, dmean = fn(st, params, dst, dp, jnp.asarray(end, float))
        check(cs, mid, end)
        if k == 0:
            note(cs)
        v = averages(cs.mean)
        if values is None:
            values = v
        elif not np.allclose(v, values, rtol=1e-10, atol=0.0):
            # Deterministic primal: every tangent direction re-runs the same trajectory.
            raise SimulationFailure(f"{what}: the primal differs between tangent directions ({values} vs {v})")
        jac[..., k] = averages(dmean)
    return values, jac, st, np.asarray(st.strain - st_mid.strain, float), info


def resolve_params(ensemble: Ensemble, params) -> Params:
    """``params`` checked against the ensemble's Params (default: its reference), strongly typed."""
    if params is None:
        return ensemble.params
    if not isinstance(params, Params):
        raise ValueError(f"params must be a jaxsusp.simulate.Params, got {type(params).__name__}")
    if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(ensemble.params):
        raise ValueError("params: structure (friction-law kind) differs from the ensemble's Params")
    return strong(params)


def check_window(ensemble: Ensemble, window, relax) -> tuple[float, float]:
    """(window, relax) checked: window at least one step dt, relax >= 0."""
    window = positive_finite("window", window)
    relax = positive_finite("relax", relax, allow_zero=True)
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
    the average. ``wrt=()`` runs the primal only (cheapest). An ensemble made
    with ``batched=True`` runs all its members in one vmapped program
    (:mod:`jaxsusp.members`; the same numbers, for an accelerator).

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
    params = resolve_params(ensemble, params)
    window, relax = check_window(ensemble, window, relax)
    wrt = check_wrt(wrt, ensemble.scene.control)
    observables = check_observables(observables)
    sim = ensemble.simulation
    t0 = time.perf_counter()
    if ensemble.batched:
        vals, jacs, stacked, strains, info = _member_window(
            members.batched_simulation(sim), members.stack(ensemble.states), params, ensemble.params, relax,
            window, wrt, observables, f"members seeds {ensemble.seeds[0]}..{ensemble.seeds[-1]} (batched)")
        ends, steps, conv, gap = members.unstack(stacked), info["steps"], info["converged"], info["min_gap"]
    else:
        vals, jacs, ends, strains, steps, conv, gap = [], [], [], [], [], True, math.inf
        for m, state in enumerate(ensemble.states):
            v, j, st, w, info = _member_window(sim, state, params, ensemble.params, relax, window, wrt,
                                               observables, f"member seed {ensemble.seeds[m]}")
            vals.append(v)
            jacs.append(j)
            ends.append(st)
            strains.append(w)
            steps.append(info["steps"])
            conv &= info["converged"]
            gap = min(gap, info["min_gap"])
    vals, jacs = np.asarray(vals), np.asarray(jacs)
    return WindowResponse(
        observables, wrt, vals, jacs, vals.mean(0), ensemble_stderr(vals), jacs.mean(0), ensemble_stderr(jacs),
        uniform_capacity(ends, len(sim.radii)), np.asarray(strains), np.asarray(steps), conv, gap,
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
    h = positive_finite("h", h)
    params = resolve_params(ensemble, params)
    wrt = check_wrt(wrt, ensemble.scene.control)
    observables = check_observables(observables)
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
