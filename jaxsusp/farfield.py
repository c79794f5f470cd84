"""Far-field hydrodynamics: FCM coupled to the near-field correction and the contacts.

docs/numerics.md, "Far field: GMRES" (the FCM scene). Unknowns per particle: the
disturbance velocity V = (U - U_inf(x), Omega - Omega_inf), (N, 6), as in the
near-field scene (jaxsusp.hydrodynamics); units a1 = 1, eta0 = 1.

The far field is the rigid-particle FCM grand mobility of jaxsusp.fcm,
[U; Omega; -E] = M [F; T; S] (disturbance, stresslets S among the unknowns,
F, T the forces the particles exert on the fluid). Everything that FCM's
smooth Gaussian pair interaction does not contain is a resistance correction
R_corr acting on V:

* the near-field pair correction of jaxsusp.fcm_pair (Yeo & Maxey 2010,
  J. Comput. Phys. 229:2401; Dance & Maxey 2003):
  R_corr(pair) = R_exact_2body(r) - R_FCM_2body(r), all 22 scalar functions of
  the grand resistance (F, T, S from V, E), both for an isolated pair in
  unbounded fluid. R_exact_2body: jaxsusp.lubrication.resistance_scalars
  (twin multipoles, exact at every gap). R_FCM_2body: the inverse of FCM's own
  22 x 22 pair grand mobility with exactly the unknowns of (*) below (Gaussian
  monopoles sigma = a/sqrt(pi), torque and stresslet dipoles sigma_D =
  a/(6 sqrt(pi))^(1/3), rigidity imposed through the stresslets), built from
  closed-form derivatives of the Gaussian-regularised Stokeslet
  (fcm_pair.pair_grand_mobility). The smooth remainder of the difference is
  tabulated against xi = gap/abar at build time for each pair of radii kinds
  and interpolated (cubic spline in ln xi) in jit; the singular part
  c1/xi + c2 ln(1/xi) is evaluated in closed form. The correction is tapered
  (C1) to zero at the lubrication cut-off, so the step stays continuous;
  beyond it the pair is FCM's alone (FCM's own squeeze resistance is 8.5 %
  low at xi = 0.5, 1.7 % at xi = 1, unbounded: the cut-off of 1, the default
  of far-field scenes and of this module, rather than 0.5 removes most of
  that). The total squeeze resistance of a pair in the box L = 10, FCM +
  correction, is the exact X11A - X12A to < 0.6 % below the taper, the rest
  being the periodic images (tests/test_farfield.py).
  FarFieldModel.near_field is the scene's near-field operator with these
  blocks (drag + R_corr, hydrodynamics.NearFieldModel interface);
* the isolated-sphere drag in the scene's near-field operator is NOT a
  correction: FCM's sigma = a/sqrt(pi), sigma_D give exactly 6 pi eta a,
  8 pi eta a^3 and the Einstein stresslet; it is subtracted from the operator
  passed in;
* the implicit contact springs dt J^T k J of the linearised backward-Euler step
  (jaxsusp.simulate), a resistance-like term with no far-field counterpart.

With F_tot = b - R_corr V (b = F_c + gammadot R_FE^corr : E_hat + affine
spring terms: the forcing of the near-field solve without drag), the coupled
problem is V = M_VF F_tot + M_VS S and rigidity E_inf + E(F_tot, S) = 0, i.e.

    V + M_VF R_corr V - M_VS S = M_VF b,
       -M_SF R_corr V + M_SS S = E_inf - M_SF b.               (*)

Eliminating S gives the mobility form (I + M R_corr) V = M b + V_shear, M the
rigid-particle mobility (fcm.mobility, with its inner
stresslet iteration). Solving (*) for (V, S) together instead costs ONE FFT
round trip per Krylov iteration (fcm.apply) rather than one inner
conjugate-gradient solve (~10-30 round trips) per outer iteration; the
solution is the same (tested against fcm.mobility). (*) is not symmetric: flexible restarted GMRES (below; iterations and FFT
round trips reported), right-preconditioned by a two-level scheme:

* one level, the near-field preconditioner P_near (block diagonal in V, S):

    V: (D + R_corr)^-1 D  (the near-field resistance, D the drag: inner PCG
       with the near-field block-Jacobi preconditioner, BiCGStab where the
       load-coupled springs of the consistent step make R_corr non-symmetric;
       exact for the lubrication-stiff pairs since A ~ D^-1 (D + R_corr)
       when M ~ D^-1),
    S: the isolated-sphere inverse (20/3) pi eta a^3 of M_SS;

  it misses the many-body far field (M - D^-1, the V-S coupling, the periodic
  backflow): measured at N = 200, phi 0.4, the preconditioned operator has
  eigenvalues from 0.07 to 4.4 and GMRES needs 30 iterations to 1e-6;
* two levels (default): the preconditioner is a fixed number
  (coarse_iterations, 10) of GMRES iterations on the same coupled problem (*)
  on a coarse FCM grid (2/3 of the points per side, per-kind windows), each
  preconditioned by P_near. The coarse problem has the same near-field
  network and the same long-range far field, resolved less finely, so the
  outer iteration only corrects the fine grid's difference: 4-7 outer
  iterations instead of 24-46 (benchmarks/farfield_cost.py). A coarse round
  trip costs 0.15-0.27 of a fine one (n^3 and P^3 both smaller; same script).
  The coarse grid computes in float32 (coarse_precision): it only
  preconditions, so the solution is the same to the GMRES tolerance.

The inner PCG stops on a loose tolerance (0.5): the flexible variant keeps the
outer iteration exact for a preconditioner that changes between iterations.

Stress: S_h = S_FCM (the rigidity stresslets of (*), isolated-sphere Einstein
stresslet included) + the correction's pair stresslets -R_SU^corr V +
gammadot R_SE^corr : E_hat; contact stresslets are added by the caller.

Cost per solve: GMRES iterations + restarts FFT round trips (the first is the
initial residual rhs - A x0; + 1 with true_residual, + 1 for |rhs| without a
coarse level), reported in CoupledInfo.fft_round_trips, plus coarse_iterations
coarse round trips per GMRES iteration and one for |rhs|
(CoupledInfo.coarse_round_trips).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import fcm as _fcm
from . import fcm_pair as _fcm_pair
from . import hydrodynamics as _hyd
from . import solve as _solve
from .hydrodynamics import E_HAT
from .solve import _vnorm as _norm
from .solve import fgmres

__all__ = ["CoupledInfo", "CoupledSolution", "FarFieldModel", "far_field_model", "fgmres"]


class CoupledInfo(NamedTuple):
    """Convergence report of one coupled solve (traced scalars).

    iterations: GMRES iterations (one FFT round trip each).
    restarts: GMRES cycles run.
    residual: relative residual |rhs - A x| / |rhs| of (*): GMRES's
      least-squares estimate, or recomputed (far_field_model(true_residual=True)).
    converged: residual <= 10 gmres_tol.
    fft_round_trips: FFT round trips of the whole solve.
    preconditioner_iterations: inner near-field PCG (BiCGStab where not
      symmetric) iterations (no FFT).
    coarse_round_trips: FFT round trips on the coarse grid of the two-level
      preconditioner (0 without it).
    """

    iterations: jax.Array
    restarts: jax.Array
    residual: jax.Array
    converged: jax.Array
    fft_round_trips: jax.Array
    preconditioner_iterations: jax.Array
    coarse_round_trips: jax.Array


class CoupledSolution(NamedTuple):
    """velocity (N, 6): disturbance V; stresslets (N, 3, 3): FCM rigidity
    stresslets S (traceless symmetric, Einstein part included, no correction
    part); info: CoupledInfo."""

    velocity: jax.Array
    stresslets: jax.Array
    info: CoupledInfo


@dataclasses.dataclass(frozen=True)
class FarFieldModel:
    """Coupled FCM + correction solver of one scene (static; see far_field_model).

    fcm: the jaxsusp.fcm.FCMSolver.
    drag: (N, 6) isolated-sphere drag D = (6 pi a, 6 pi a, 6 pi a, 8 pi a^3, ...).
    einstein: (N, 3, 3) isolated-sphere stresslet per unit shear rate,
      (20/3) pi a^3 E_hat (the part of hydrodynamics.stresslets FCM already has).
    solve(positions, strain_offset, near_apply, near_precondition, forcing,
          gammadot, v_guess=None, s_guess=None) -> CoupledSolution, see its docstring.
    near_field: hydrodynamics.NearFieldModel whose pair blocks are the FCM
      correction R_exact_2body - R_FCM_2body (fcm_pair), tapered to zero at the
      cut-off; its assemble(geom), apply, diagonal_blocks, shear_forcing,
      stresslets are what the scene passes to solve (near_apply = D + R_corr).
      None when built with lubrication=False.
    correction: the fcm_pair.FCMCorrection tables (None without lubrication).
    coarse: the coarse-grid FCMSolver of the two-level preconditioner (None:
      one level).
    """

    fcm: _fcm.FCMSolver
    drag: jax.Array
    einstein: jax.Array
    solve: Callable
    near_field: _hyd.NearFieldModel | None = None
    correction: _fcm_pair.FCMCorrection | None = None
    coarse: _fcm.FCMSolver | None = None


# Largest relative target of the warm-started correction's GMRES (see solve):
# a derivative's solve is at least this accurate.
TANGENT_RTOL = 1e-2


def far_field_model(
    radii,
    box_length: float,
    *,
    fcm_tol: float = 1e-3,
    n_grid: int | None = None,
    gmres_tol: float = 1e-6,
    restart: int = 40,
    max_restarts: int = 10,
    precondition_tol: float = 0.5,
    precondition_maxiter: int = 200,
    lubrication: bool = True,
    gap_cutoff: float = 1.0,
    taper: float = 0.5,
    xi_floor: float = 1e-4,
    window_tol: float | None = 3e-3,
    coarse_grid: int | str | None = "auto",
    coarse_iterations: int = 10,
    coarse_window_tol: float | None = 3e-2,
    true_residual: bool = False,
    grid_precision: str = "float64",
    coarse_precision: str = "float32",
) -> FarFieldModel:
    """Build the coupled far-field solve (eta0 = 1, lengths in a1).

    Args:
      radii: (N,) particle radii (numpy or concrete).
      box_length: cubic box side L.
      fcm_tol: FCM Gaussian accuracy (grid spacing and window,
        fcm.grid_for_accuracy / support_half_width); 1e-3 gives ~0.1 % self
        mobilities (benchmarks/fcm_error_vs_runtime.py).
      n_grid: FCM grid points per side (None: from fcm_tol).
      gmres_tol: relative residual target of (*).
      restart, max_restarts: GMRES Krylov dimension and cycle cap (static).
      precondition_tol, precondition_maxiter: inner near-field PCG of P_near.
        A loose tolerance is enough (flexible GMRES). Without the coarse level
        0.1 and 1e-3 give the same outer iterations (29 at N = 200, phi 0.4;
        40 at phi 0.52 with 75 contacts) at a third fewer inner ones; with it
        0.5 is 1.5x faster than 0.1 at the same outer iterations (N = 200,
        phi 0.4). precondition_maxiter = 0: block Jacobi alone, no inner PCG:
        cheaper without contacts, 2-3x the work with implicit contact
        springs (N = 300, phi 0.5, 421 contacts: 1.1 s against 0.5 s per
        solve with the coarse level).
      window_tol: truncation target of the Gaussian windows, sized per radius
        kind (fcm.fcm_solver): 3e-3 gives P = 9 and 11 for radii 1 and 1.4
        on the default grid, a velocity error of 8.5e-4 against the converged
        FCM solution (fcm_tol 1e-8) at N = 200, phi 0.4, against 6.2e-4 for
        the windows of fcm_tol (P = 13 for both kinds) at 1.7x the cost of a
        round trip; None: fcm_tol.
      coarse_grid: grid points per side of the two-level preconditioner's
        coarse grid; "auto": 2/3 of the fine grid's, rounded up to a fast FFT
        size (one level when the box is too small for a coarser grid to hold
        the windows); None: one level (P_near alone).
      coarse_iterations: coarse GMRES iterations per preconditioner call (static).
      coarse_window_tol: window truncation of the coarse grid (None:
        window_tol). The coarse level only preconditions, so its windows can
        be narrow: 3e-2 (P = 5 and 7 at N = 200) keeps the outer iterations
        (4 at N = 200, phi 0.4; 7 at N = 300, phi 0.5 with 421 contacts) and
        makes the solve 1.5x faster than window_tol's windows without
        contacts, 1.1x with; 1e-1 triples the outer iterations.
      true_residual: CoupledInfo.residual recomputed from the solution (one
        fine round trip more per solve); False: GMRES's own least-squares
        residual, equal to it in exact arithmetic (tests/test_farfield.py
        compares the two).
      grid_precision: arithmetic of the fine grid (fcm.fcm_solver's
        precision): "float64", or "float32" (0.82x the time per step at
        N = 1000, 0.95x at 200, benchmarks/farfield_precision.py; the
        velocities move by ~1e-7 of themselves per round trip, far below
        FCM's own 1e-3; docs/numerics.md "Far field: GMRES").
      coarse_precision: arithmetic of the coarse grid, "float32" by default:
        it only preconditions (flexible GMRES), so the solution is the same to
        the GMRES tolerance, at 0.87-0.97x the time per step.
      lubrication: build the near-field correction (near_field, correction).
      gap_cutoff, taper, xi_floor: of the correction, as
        lubrication.pair_resistance (gap_cutoff in units of the pair's mean
        radius, in (0, 1]; the scene's lubrication_cutoff). The scene's pair
        mask must keep the pairs with gap < gap_cutoff (a_i + a_j)/2.
    Raises:
      ValueError: non-positive radii or box, bad tolerances, or an FCM window
        that does not fit the grid (box too small for the particles).
    """
    radii_np = np.asarray(radii, dtype=float)
    if radii_np.ndim != 1 or radii_np.size < 1 or np.any(radii_np <= 0):
        raise ValueError(f"radii must be a non-empty 1-D array of positive radii, got shape {radii_np.shape}")
    if not 0.0 < gmres_tol < 1.0 or not 0.0 < precondition_tol < 1.0:
        raise ValueError(f"gmres_tol and precondition_tol must lie in (0, 1), got {gmres_tol}, {precondition_tol}")
    if restart < 1 or max_restarts < 1:
        raise ValueError(f"restart and max_restarts must be >= 1, got {restart}, {max_restarts}")
    if coarse_iterations < 1:
        raise ValueError(f"coarse_iterations must be >= 1, got {coarse_iterations}")
    solver = _fcm.fcm_solver(float(box_length), n_grid, radii_kinds=tuple(np.unique(radii_np)), tol=fcm_tol,
                             window_tol=window_tol, particle_radii=radii_np, precision=grid_precision)
    coarse = None
    if coarse_grid is not None:
        auto = coarse_grid == "auto"
        n_coarse = _fcm.smooth_grid_size(math.ceil(2 * solver.grid.n_grid / 3)) if auto else coarse_grid
        try:
            if auto and n_coarse >= solver.grid.n_grid:
                raise ValueError("no coarser grid")
            coarse = _fcm.fcm_solver(float(box_length), n_coarse, radii_kinds=tuple(np.unique(radii_np)),
                                     tol=fcm_tol, particle_radii=radii_np, precision=coarse_precision,
                                     window_tol=window_tol if coarse_window_tol is None else coarse_window_tol)
        except ValueError:
            if not auto:
                raise
            coarse = None  # a box too small for a coarser grid: one level
    n = radii_np.size
    a = jnp.asarray(radii_np)
    drag = jnp.concatenate([jnp.repeat((6 * math.pi * a)[:, None], 3, 1),
                            jnp.repeat((8 * math.pi * a**3)[:, None], 3, 1)], axis=1)
    einstein_scale = (20.0 / 3.0) * math.pi * a**3
    einstein = einstein_scale[:, None, None] * E_HAT

    project = _fcm._traceless_symmetric

    def split(x):
        return x[: 6 * n].reshape(n, 6), x[6 * n:].reshape(n, 3, 3)

    def join(v, s):
        return jnp.concatenate([v.reshape(-1), s.reshape(-1)])

    def solve(positions, strain_offset, near_apply, near_precondition, forcing, gammadot, v_guess=None,
              s_guess=None, near_symmetric=True):
        """Coupled velocity solve (*) at one configuration.

        Args:
          positions: (N, 3) Cartesian centres (a1) on the sheared lattice of
            offset ``strain_offset``.
          near_apply: V -> (D + R_corr) V, the scene's near-field operator
            (drag + pair lubrication blocks + dt J^T k J), (N, 6) -> (N, 6).
          near_precondition: r -> approx (D + R_corr)^-1 r (block Jacobi).
          forcing: (N, 6) b = F_c + gammadot R_FE^corr : E_hat + affine spring
            terms (forces/torques on the particles; no drag part).
          gammadot: shear rate of the ambient flow u = gammadot y e_x.
          v_guess: (N, 6) warm start of V (None: zero).
          s_guess: (N, 3, 3) warm start of S (None: the isolated-sphere
            stresslets gammadot (20/3) pi a^3 E_hat, the dilute solution); the
            previous step's S saves ~15 % of the iterations (39 -> 33 at N = 200).
          near_symmetric: near_apply is symmetric (static). False (the
            load-coupled springs of the consistent step): the inner solve of
            P_near is BiCGStab; CG there breaks down on the non-symmetric
            springs of stiff contacts (NaN velocities at Gamma = 0.01, N = 60,
            phi 0.45, mu 1; tests/test_farfield.py).
        Returns:
          CoupledSolution(V, S_FCM, info).
        """
        e_inf = gammadot * E_HAT
        # The Gaussian windows are built once: every iteration is then one
        # scatter, one FFT round trip and one gather.
        windows = solver.windows(positions, a, strain_offset)

        def correction(v):
            return near_apply(v) - drag * v

        def mobility(v6, s, fcm_solver=solver, fcm_windows=windows):
            u, om, e = fcm_solver.apply_windows(fcm_windows, v6[:, :3], v6[:, 3:], s)
            return jnp.concatenate([u, om], axis=1), project(e)

        def matvec(x, fcm_solver=solver, fcm_windows=windows):
            """The operator of (*) on the fine grid, or on the coarse one."""
            v, s = split(x)
            s = project(s)
            w, e = mobility(-correction(v), s, fcm_solver, fcm_windows)
            return join(v - w, -e)

        def precondition_near(r):
            r_v, r_s = split(r)
            if precondition_maxiter == 0:
                z_v, its = near_precondition(drag * r_v), jnp.zeros((), jnp.int32)
            else:
                inner = _solve.pcg if near_symmetric else _solve.bicgstab
                z_v, info = inner(near_apply, drag * r_v, near_precondition,
                                  tol=precondition_tol, maxiter=precondition_maxiter, true_residual=False)
                its = info.iterations
                # A breakdown of the inner solve must not reach the outer iteration: block
                # Jacobi instead (computed only then).
                z_v = jax.lax.cond(jnp.all(jnp.isfinite(z_v)), lambda z: z,
                                   lambda z: near_precondition(drag * r_v), z_v)
            # counts: (near-field PCG iterations, coarse-grid FFT round trips)
            return join(z_v, einstein_scale[:, None, None] * project(r_s)), jnp.stack([its, jnp.zeros_like(its)])

        if coarse is None:
            precondition = precondition_near
        else:
            windows_c = coarse.windows(positions, a, strain_offset)

            def matvec_c(x):
                return matvec(x, coarse, windows_c)

            def precondition(r):
                # A fixed number of coarse iterations (tolerance 0): the same work every call.
                z, its, _, inner, _ = fgmres(matvec_c, r, precondition_near, None, 0.0, coarse_iterations, 1)
                return z, inner.at[1].add(its)

        v0 = jnp.zeros((n, 6), forcing.dtype) if v_guess is None else v_guess
        s0 = gammadot * einstein if s_guess is None else s_guess
        x0 = join(v0, s0)
        # r0 = rhs - A x0 in one round trip: the mobility is linear, so
        # M b + M (-R_corr v0, S0) = M (b - R_corr v0, S0).
        e_inf_s = project(e_inf[None])
        w0, e0 = mobility(forcing - correction(v0), project(s0))
        r0 = join(w0 - v0, e_inf_s + e0)
        # |rhs| only scales the tolerance and the reported residual: on the coarse
        # grid it costs a coarse round trip instead of a fine one; the two grids'
        # |rhs| agree to 4 % at N = 60 and 1 % at N >= 200 (tests/test_farfield.py).
        zeros_s = jnp.zeros((n, 3, 3), forcing.dtype)
        if coarse is None:
            w_b, e_b = mobility(forcing, zeros_s)
        else:
            w_b, e_b = mobility(forcing, zeros_s, coarse, windows_c)
        rhs_norm = jax.lax.stop_gradient(_norm(join(w_b, e_inf_s + e_b)))
        # x = x0 + A^-1 (rhs - A x0), differentiated implicitly (custom_linear_solve:
        # dx = A^-1 (d rhs - dA x)), not through the iterations, whose tangent
        # overflows where the inner BiCGStab nears a breakdown (d eta / d ln Lc
        # ~1e78 at Gamma = 100, benchmarks/stability.py "far field"). The
        # correction is solved to the absolute residual gmres_tol |rhs|; that
        # relative target is a constant of the solve, capped at TANGENT_RTOL so
        # that a derivative's solve (the same target relative to its own
        # right-hand side) stays accurate after a very good warm start.
        r0_norm = _norm(r0)
        rel = jax.lax.stop_gradient(jnp.minimum(gmres_tol * rhs_norm / jnp.where(r0_norm > 0, r0_norm, 1.0),
                                                TANGENT_RTOL))

        def correction_solve(mv, b):
            dx, its_, cycles_, inner_, estimate_ = fgmres(mv, b, precondition, None, rel, restart, max_restarts)
            return dx, (its_, cycles_, inner_, estimate_)

        dx, (its, cycles, inner, estimate) = jax.lax.custom_linear_solve(matvec, r0, correction_solve, has_aux=True)
        x = x0 + dx
        left = _norm(r0 - matvec(dx)) if true_residual else estimate  # rhs - A x = r0 - A dx
        res = jnp.where(rhs_norm > 0, left / jnp.where(rhs_norm > 0, rhs_norm, 1.0), 0.0)
        v, s = split(x)
        info = CoupledInfo(iterations=its, restarts=cycles, residual=res, converged=res <= 10 * gmres_tol,
                           fft_round_trips=its + cycles + int(coarse is None) + int(true_residual),
                           preconditioner_iterations=inner[0],
                           coarse_round_trips=inner[1] + int(coarse is not None))
        return CoupledSolution(v, project(s), info)

    near_field = correction = None
    if lubrication:
        correction = _fcm_pair.fcm_correction(np.unique(radii_np), cutoff=gap_cutoff, taper=taper,
                                              xi_floor=xi_floor)
        # The scene's near-field operator with the correction blocks in place of the
        # full lubrication (drag, Einstein stresslet and the products are hydrodynamics').
        near_field = _hyd.near_field_model(a, lubrication=True, gap_cutoff=gap_cutoff,
                                           pair_scalars=correction.pair_scalars)
    return FarFieldModel(solver, drag, einstein, solve, near_field, correction, coarse)
