"""The sheared suspension as pure functions (jax-md style factory: :func:`make_simulation`).

Units (docs/physics.md "Units"): a1 = 1, eta0 = 1. The force unit is
eta0 a1^2 / T for the time unit T chosen so that the critical load is
Lc = 6 pi / Gamma_T:
- rate control: T = 1/gammadot, gammadot = 1 and Lc = 6 pi / Gamma (eq 2.12);
- stress control: T = 6 pi eta0 a1^2 / Lc, i.e. Lc = 6 pi; the imposed shear
  stress is then the reduced stress eta_S Gamma = Sigma12/Sigma_c (eq 3.3), and
  the shear rate found each step IS the reduced shear rate Gamma.
Time integration runs in T; strain = integral of gammadot dt.

This module only wires the pieces (docs/architecture.md):
scene structure -> neighbour lists (jaxsusp.neighbours) -> forces and the
velocity solve (jaxsusp.velocity) -> step bounds (jaxsusp.step_control) ->
a step function (jaxsusp.integrators) -> the chunk loop (jaxsusp.chunk), jitted
once. Scenes of equal :attr:`jaxsusp.Scene.structure` share that compilation:
their physical values enter as traced :class:`Params`.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from . import chunk as _chunk
from . import hydrodynamics as _hyd
from . import integrators as _int
from . import neighbours as _nb
from . import step_control as _sc
from . import velocity as _vel
from .state import OBSERVABLES, PER_CONTACT, ChunkStats, Evaluation, Params, SimState  # noqa: F401

__all__ = ["Params", "SimState", "Evaluation", "ChunkStats", "Simulation", "make_simulation", "OBSERVABLES"]

#: Neighbour-list skin (a1).
SKIN = 0.3


@dataclasses.dataclass(frozen=True)
class Simulation:
    """Pure functions of one scene (static). Build with :func:`make_simulation`.

    scene: the Scene (its ``structure`` is the compilation key);
    radii: (N,) numpy; box_length: L; params: default Params of the scene.
    init(u) -> SimState: state at zero strain from fractional positions.
    evaluate(state, params) -> Evaluation (jitted).
    advance(state, params, strain_end) -> (SimState, ChunkStats): jitted,
      integrates to ``strain_end`` with the scene's integrator.
    reallocate(state, growth=1.5) -> SimState: a wider neighbour buffer (outside
      jit; jaxsusp.neighbours.advance_until calls it on overflow).
    solve_settings, step_settings: the settings it was built with (static;
      jaxsusp.members builds the batched program from them).
    """

    scene: object
    radii: np.ndarray
    box_length: float
    params: Params
    init: Callable
    evaluate: Callable
    advance: Callable
    reallocate: Callable
    solve_settings: _vel.SolveSettings
    step_settings: _sc.StepSettings

    @property
    def structure(self):
        """The scene's Structure: the key of the compiled functions above."""
        return self.scene.structure


@dataclasses.dataclass(frozen=True)
class _Compiled:
    """The scene-independent part of a Simulation: one per (structure, settings)."""

    radii: np.ndarray
    box_length: float
    init: Callable
    evaluate: Callable
    advance: Callable
    reallocate: Callable


def make_simulation(
    scene,
    cg_tol: float = 1e-6,
    cg_maxiter: int = 400,
    dt_safety: float = 0.3,
    max_strain_step: float = 2e-3,
    gap_fraction: float = 0.5,
    compression_fraction: float | None = 0.1,
    compression_force_fraction: float = 0.2,
    direct_fallback: bool = True,
    range_fraction: float = 0.3,
    accept_fraction: float = 0.75,
    max_rejections: int = 6,
    max_steps: int = 2_000_000,
    preconditioner: str = "block_jacobi",
    cluster_rounds: int = 2,
    coarse_cells: int = 3,
    coarse_motions: int = 6,
    step_tol: float | str | None = None,
    load_coupling: bool | None = None,
    lubrication_midpoint: bool | None = None,
    nonsymmetric_solver: str = "bicgstab",
    far_field_tol: float | None = None,
    fcm_precision: str = "float64",
):
    """Build the pure functions of a scene.

    Args:
      scene: jaxsusp.Scene. Its :attr:`~jaxsusp.Scene.structure` decides the
        compiled program; scenes of equal structure and settings share it.
      cg_tol: relative residual of the near-field velocity solve (CG; the
        far field's GMRES takes far_field_tol). 1e-4 would be enough at Gamma >= 1 but biases the
        stick/slip of elastic contacts at Gamma = 0.01 (benchmarks/solver_tolerance.py,
        docs/numerics.md "The velocity solve"), so the default stays 1e-6.
        Derivatives through short runs (inverse) use 1e-9.
      far_field_tol: relative residual of the far field's GMRES; None:
        10 cg_tol (jaxsusp.velocity.FAR_FIELD_TOL_FACTOR, where the measured
        velocity errors behind it are).
      fcm_precision: the far field's fine FCM grid in "float64" (default) or
        "float32" (0.82x the time per step at N = 1000, 0.95x at 200;
        velocities within ~1e-7 of the float64 ones per FFT round trip, 2.4e-6
        in a coupled solve; jaxsusp.velocity.SolveSettings).
      cg_maxiter, direct_fallback, range_fraction, preconditioner,
        cluster_rounds, coarse_cells, coarse_motions, load_coupling, lubrication_midpoint,
        nonsymmetric_solver: the velocity solve (jaxsusp.velocity.SolveSettings).
        ``load_coupling`` and ``lubrication_midpoint`` None take the scene's
        Scene.consistent_step; a value given here overrides it.
      dt_safety, max_strain_step, gap_fraction, compression_fraction,
        compression_force_fraction, accept_fraction, max_rejections, max_steps,
        step_tol: the automatic step (jaxsusp.step_control.StepSettings, where each is
        documented with the measurements behind its default). ``step_tol`` None
        takes the scene's (Scene.step_tol); a value given here overrides it
        ("rules": the step rules without error control).
    """
    structure = scene.structure
    if step_tol is None:
        step_tol = structure.step_tol
    elif step_tol == "rules":
        step_tol = None
    elif structure.dt is not None or structure.integrator != "implicit":
        raise ValueError(f"make_simulation(step_tol={step_tol}): the error control is the implicit integrator's "
                         f"with the automatic step (this scene: integrator {structure.integrator!r}, dt {structure.dt})")
    load_coupling = structure.consistent_step if load_coupling is None else bool(load_coupling)
    lubrication_midpoint = structure.consistent_step if lubrication_midpoint is None else bool(lubrication_midpoint)
    solve = _vel.SolveSettings(cg_tol, cg_maxiter, direct_fallback, range_fraction, preconditioner, cluster_rounds,
                               load_coupling=load_coupling, lubrication_midpoint=lubrication_midpoint,
                               nonsymmetric_solver=nonsymmetric_solver, coarse_cells=coarse_cells,
                               coarse_motions=coarse_motions, far_field_tol=far_field_tol,
                               fcm_precision=fcm_precision)
    step = _sc.StepSettings(dt_safety, max_strain_step, gap_fraction, compression_fraction,
                            compression_force_fraction, accept_fraction, max_rejections, max_steps, step_tol)
    # The key holds the tolerance and the options in use (given here or by the scene;
    # the options are in ``solve``): one program for both.
    core = _compiled(dataclasses.replace(structure, step_tol=step_tol, consistent_step=False), solve, step)
    # First-step rate estimate under stress control: Einstein's viscosity.
    rate0 = scene.target_stress / (1 + 2.5 * scene.phi) if structure.control == "stress" else 1.0
    init = functools.partial(core.init, rate0=rate0)
    return Simulation(scene, core.radii, core.box_length, scene.params(), init, core.evaluate, core.advance,
                      core.reallocate, solve, step)


@functools.lru_cache(maxsize=16)
def _compiled(structure, solve: _vel.SolveSettings, step: _sc.StepSettings) -> _Compiled:
    radii_np = np.asarray(structure.radii(), dtype=float)
    radii = jnp.asarray(radii_np)
    n = radii_np.shape[0]
    L = float(structure.box_length)
    lub = bool(structure.lubrication)
    contact = bool(structure.contact)
    friction = bool(structure.friction) and contact
    gap_cut = float(structure.lubrication_cutoff)
    a_max = float(radii_np.max())
    # Pairs matter within the lubrication range, or within the asperity range.
    r_cutoff = 2 * a_max + (gap_cut * a_max if lub else 2.0 * float(structure.hr))
    nfns = _nb.neighbour_fns(L, r_cutoff, skin=SKIN)
    hydro = _hyd.near_field_model(radii, lubrication=lub, gap_cutoff=gap_cut)
    ff = None
    if structure.far_field:
        from . import farfield as _farfield

        ff = _farfield.far_field_model(radii_np, L, gmres_tol=solve.far_field_gmres_tol, lubrication=lub,
                                       gap_cutoff=gap_cut, grid_precision=solve.fcm_precision)
        if lub:
            # Lubrication minus FCM's own pair resistance (jaxsusp.fcm_pair), same interface.
            hydro = ff.near_field
    evaluate, geometry = _vel.make_evaluate(
        radii=radii, box_length=L, contact=contact, friction=friction, lubrication=lub, gap_cutoff=gap_cut,
        hr=float(structure.hr), stress_control=structure.control == "stress", hydro=hydro, ff=ff, settings=solve,
        estimate_step_error=step.step_tol is not None)

    def commit(state, u, offset, strain, time, y, v, rate, s_guess, dt_next=None):
        """Fold the box, update the neighbour list and carry y by pair key."""
        u = jnp.mod(u, 1.0)
        offset, u = jax.lax.cond(jnp.abs(offset) >= 0.5, lambda a: _nb.fold_strain(*a), lambda a: a, (offset, u))
        nbrs_new = nfns.update(u, offset, state.nbrs, strain - state.strain_at_build)
        rebuilt = jnp.any(nbrs_new.reference_position != state.nbrs.reference_position)
        y = jax.lax.cond(rebuilt, lambda yy: _nb.remap_pair_data(_nb.pairs(state.nbrs), _nb.pairs(nbrs_new), yy, n),
                         lambda yy: yy, y)
        # The trend of the solution, once there is a previous one (dt_last is 0
        # before the first step and in checkpoints written without it).
        elapsed = time - state.time
        trend = (state.dt_last > 0) & (elapsed > 0)
        dv_dt = jnp.where(trend, (v - state.v_guess) / jnp.where(trend, elapsed, 1.0), 0.0)
        return SimState(
            u=u, offset=offset, strain=strain, time=time, y=y, nbrs=nbrs_new,
            strain_at_build=jnp.where(rebuilt, strain, state.strain_at_build), v_guess=v, dv_dt=dv_dt,
            dt_last=jax.lax.convert_element_type(elapsed, state.dt_last.dtype),
            # Strongly typed: a weak-typed carry would retrace the next call.
            rate=jax.lax.convert_element_type(rate, state.rate.dtype), s_guess=s_guess,
            dt_next=state.dt_next if dt_next is None else jax.lax.convert_element_type(dt_next, state.dt_next.dtype))

    stress_control = structure.control == "stress"

    def direction(p):
        """+1 for forward shear, -1 for reversed shear (negative rate or stress)."""
        return jnp.where((p.stress if stress_control else p.gammadot) < 0, -1.0, 1.0)

    if structure.integrator == "adaptive":
        step_fn = _int.adaptive_step(
            evaluate=evaluate, commit=commit, box_length=L, friction=friction,
            chunk_strain=0.25 * SKIN / (r_cutoff + SKIN), rtol=structure.rtol, atol=structure.atol,
            max_steps=step.max_steps)
        max_calls, direct_as_flag = 100_000, True
    else:
        control = _sc.make_step_control(step, fixed_dt=structure.dt, contact=contact, friction=friction,
                                        lubrication=lub)
        step_fn = _int.euler_step(evaluate=evaluate, geometry=geometry, control=control, commit=commit,
                                  box_length=L, implicit=structure.integrator == "implicit" and contact,
                                  friction=friction)
        max_calls, direct_as_flag = step.max_steps, False

    def advance(state, p, strain_end):
        return _chunk.advance_to(step_fn, state, p, strain_end, direction=direction(p), max_calls=max_calls,
                                 direct_as_flag=direct_as_flag)

    def init(u, rate0=1.0):
        u = jnp.asarray(u, float)
        nbrs = _nb.normalise(nfns.allocate(u, 0.0))
        p_cap = _nb.pairs(nbrs).shape[1]
        return SimState(
            u=u, offset=jnp.zeros(()), strain=jnp.zeros(()), time=jnp.zeros(()), y=jnp.zeros((p_cap, 3)),
            nbrs=nbrs, strain_at_build=jnp.zeros(()), v_guess=jnp.zeros((n, 6)), dv_dt=jnp.zeros((n, 6)),
            dt_last=jnp.zeros(()), rate=jnp.asarray(rate0, float),
            # Far field: the isolated-sphere stresslets, the dilute solution.
            s_guess=rate0 * ff.einstein if ff is not None else jnp.zeros((0, 3, 3)),
            # Strongly typed (a weak-typed carry retraces advance), and not staged from a
            # host scalar (that program would duplicate the weak one of ``rate``).
            dt_next=jnp.inf * jnp.ones(()))

    def reallocate(state, growth: float = 1.5):
        """A neighbour buffer at least ``growth`` times the old one (jaxsusp.neighbours.grow)."""
        nbrs, y = _nb.grow(nfns, state.nbrs, state.u, state.offset, state.y, n, growth)
        return dataclasses.replace(state, nbrs=nbrs, y=y, strain_at_build=state.strain)

    if solve.member_axis is not None:
        # Batched members (jaxsusp.members): the caller vmaps with this axis name, then jits.
        return _Compiled(radii_np, L, init, evaluate, advance, reallocate)
    return _Compiled(radii_np, L, init, jax.jit(evaluate), jax.jit(advance), reallocate)
