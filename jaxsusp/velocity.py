"""The velocity solve of one configuration: forces, the mobility problem, stresses.

Inertia-free balance of every particle (F_h + F_c = 0, T_h + T_c = 0; paper
eqs 2.1-2.2, docs/physics.md "Force balance"):

    R_FU V = gammadot R_FE : E_hat + F_c(x, Y)

with R_FU the near-field resistance (drag + lubrication, jaxsusp.hydrodynamics)
solved by preconditioned CG (jaxsusp.solve), or with the far field the coupled
FCM + correction problem (jaxsusp.farfield) solved by GMRES. Both sit behind one
interface, :class:`FlowSolver`, so rate and stress control are written once
(:func:`solve_flow`): under stress control the solve is split,
V = gammadot V_1 + V_c (R V_1 = R_FE : E_hat, R V_c = F_c), and gammadot is the
rate at which the shear stress equals the imposed one.

With a step ``dt`` (implicit integrator) the contact springs are linearised
(backward Euler): the balance holds for the forces at the END of the step,
F_c + dt dF_c/dt(V), so the stiffness dt J^T k J joins the resistance
(docs/numerics.md "Implicit contact springs").

What a scene does not use is not traced: without lubrication no pair resistance,
without contact no contact law, without friction no tangential spring.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from . import clusters as _clusters
from . import contact as _law
from . import contact_forces as _cf
from . import hydrodynamics as _hyd
from . import neighbours as _nb
from . import observables as _obs
from . import solve as _solve
from . import two_level as _two_level
from .state import Evaluation

__all__ = ["SolveSettings", "FlowSolution", "FlowSolver", "near_field_solver", "far_field_solver", "solve_flow",
           "make_evaluate"]


# The far field's GMRES tolerance per unit cg_tol. Its two-level preconditioned
# operator is well conditioned, so its residual maps onto the velocity error
# about as the near field's CG does (benchmarks/solver_tolerance.py --far-field,
# N = 200, phi 0.45, mu 1, worst of 6 states against 1e-10: velocity error
# 4.0e-5 at 1e-6, 4.2e-4 at 1e-5, 1.9e-3 at 1e-4; eta 1e-6, 2.2e-5, 1.2e-4).
# 10 keeps the velocity error under the 1e-3 of the FCM discretisation itself
# (8.5e-4) at 3.7 GMRES iterations per step instead of 5.
FAR_FIELD_TOL_FACTOR = 10.0


@dataclasses.dataclass(frozen=True)
class SolveSettings:
    """Settings of the velocity solve (static).

    cg_tol, cg_maxiter: CG (near field) or GMRES (far field) relative residual
      and cap (jaxsusp.simulate.make_simulation documents the default).
    fcm_precision: arithmetic of the far field's fine FCM grid, "float64" or
      "float32" (farfield.far_field_model's grid_precision; its coarse grid
      is float32 either way).
    far_field_tol: relative residual of the far field's GMRES; None:
      FAR_FIELD_TOL_FACTOR cg_tol (``far_field_gmres_tol``).
    direct_fallback: where CG does not converge within cg_maxiter (a stiff,
      jammed contact network), solve the same system by dense Cholesky
      (N <= 500, near field only; counted in ChunkStats.direct_solves).
    range_fraction: capacity of the pairs within range (lubrication cut-off or
      asperity range) as a fraction of the neighbour list's pair slots (0.20
      are in range at phi = 0.40, 0.21 at 0.45, at most 0.245 at 0.50 and
      0.53 over the campaigns' snapshots); more is reported as overflow and the
      caller reallocates (jaxsusp.neighbours.advance_until). Every pair
      product runs over all K slots: 0.3 rather than 0.4 took 0.79x the time
      per step at phi 0.45 and 0.85x at 0.53 (docs/numerics.md "Pairs in range").
    preconditioner: of the near-field CG, "block_jacobi" (each particle's
      6 x 6 block), "cluster" (exact blocks of clusters of up to
      2**cluster_rounds strongly coupled particles, jaxsusp.clusters) or
      "two_level" (block Jacobi plus the rigid motions of coarse_cells^3
      cells of the box, jaxsusp.two_level; coarse_motions 3: their
      translations only). The far field's inner
      near-field solve always uses block Jacobi.
    member_axis: None, or the vmap axis name of batched members
      (jaxsusp.members sets it; jaxsusp.solve.with_direct_fallback uses it).
    load_coupling: the implicit step's tangential contact forces follow the
      load over the step (ContactStiffness.c: a sticking spring's stiffness
      and a sliding contact's limit mu(Fn) Fn change with delta). The
      operator is then not symmetric: solved by ``nonsymmetric_solver``
      ("bicgstab" or "gmres", jaxsusp.solve) with cg_tol and cg_maxiter, the
      dense fallback by LU. The far field's GMRES takes it as it is; the inner
      near-field solve of its preconditioner is then BiCGStab too.
    lubrication_midpoint: the implicit step's lubrication (and its
      stresslets) at the midpoint of the step as the warm start predicts it
      (pairs moved by dt/2 at the guess's velocities, no gap closed by more
      than half), instead of the start geometry. With the far field, the
      near-field correction is taken there and FCM at the start positions
      (FCM's own pair is smooth in the gap; the correction carries the
      singular squeeze).
    Both are off here; make_simulation sets them from Scene.consistent_step
    (on by default). docs/numerics.md "Consistent implicit step" has what
    they change (benchmarks/step_convergence.py --midpoint).
    """

    cg_tol: float = 1e-6
    cg_maxiter: int = 400
    direct_fallback: bool = True
    range_fraction: float = 0.3
    preconditioner: str = "block_jacobi"
    cluster_rounds: int = 2
    member_axis: str | None = None
    coarse_cells: int = 3
    coarse_motions: int = 6
    load_coupling: bool = False
    lubrication_midpoint: bool = False
    nonsymmetric_solver: str = "bicgstab"
    far_field_tol: float | None = None
    fcm_precision: str = "float64"

    def __post_init__(self):
        if not 0.0 < self.far_field_gmres_tol < 1.0:
            raise ValueError(f"SolveSettings: the far field's GMRES tolerance {self.far_field_gmres_tol!r} "
                             f"(far_field_tol, or {FAR_FIELD_TOL_FACTOR:g} cg_tol) must lie in (0, 1)")
        if self.preconditioner not in ("block_jacobi", "cluster", "two_level"):
            raise ValueError(f"SolveSettings: preconditioner = {self.preconditioner!r} is not one of "
                             "'block_jacobi', 'cluster', 'two_level'")
        if not (isinstance(self.coarse_cells, int) and 1 <= self.coarse_cells <= 8):
            raise ValueError(f"SolveSettings: coarse_cells = {self.coarse_cells!r} must be an integer in 1..8")
        if self.coarse_motions not in (3, 6):
            raise ValueError(f"SolveSettings: coarse_motions = {self.coarse_motions!r} must be 6 (the cells' rigid "
                             "motions) or 3 (their translations)")
        if self.fcm_precision not in ("float64", "float32"):
            raise ValueError(f"SolveSettings: fcm_precision = {self.fcm_precision!r} is not one of "
                             "'float64', 'float32'")
        if self.nonsymmetric_solver not in ("bicgstab", "gmres"):
            raise ValueError(f"SolveSettings: nonsymmetric_solver = {self.nonsymmetric_solver!r} is not one of "
                             "'bicgstab', 'gmres'")
        if not (isinstance(self.cluster_rounds, int) and 1 <= self.cluster_rounds <= 4):
            raise ValueError(f"SolveSettings: cluster_rounds = {self.cluster_rounds!r} must be an integer in 1..4")

    @property
    def far_field_gmres_tol(self) -> float:
        """The far field's GMRES relative residual: far_field_tol, or FAR_FIELD_TOL_FACTOR cg_tol."""
        return FAR_FIELD_TOL_FACTOR * self.cg_tol if self.far_field_tol is None else self.far_field_tol


class FlowSolution(NamedTuple):
    """One solve of the mobility problem for forcing b at shear rate g.

    velocity: (N, 6) disturbance velocities and angular velocities;
    stresslets: (N, 3, 3) particle stresslets of that flow (Einstein part included);
    info: jaxsusp.solve.SolveInfo; s_next: FCM stresslets to warm-start the
    next far-field solve (None in the near field); direct: () bool, the dense
    fallback was used (False where it does not exist).
    """

    velocity: jax.Array
    stresslets: jax.Array
    info: object
    s_next: object
    direct: jax.Array


class FlowSolver(NamedTuple):
    """The mobility problem of one configuration, near or far field.

    solve(b, g, x0, s0) -> FlowSolution: velocities for the force/torque
      forcing b (N, 6) at shear rate g (x0, s0: warm starts or None);
    superpose(g, sol_1, sol_c) -> (velocity, stresslets): the flow
      g V_1 + V_c of two solutions (stress control);
    fft_round_trips: None, or the far-field FFT count of a list of infos.
    """

    solve: Callable
    superpose: Callable
    fft_round_trips: Callable | None


def near_field_solver(hydro, nf, op, precond, *, iterative_needed: bool, direct_dense, settings: SolveSettings,
                      symmetric: bool = True):
    """CG on the near-field operator ``op`` (drag + lubrication [+ dt springs]).

    nf: the lubrication blocks (stresslets come from them); op: the operator
    as a hydrodynamics.SplitOperator; precond: block Jacobi of ``op``;
    iterative_needed: False where ``op`` is the diagonal drag
    (the preconditioner is then the exact inverse); direct_dense: None or a
    function returning the dense matrix for the Cholesky fallback.
    """
    apply = lambda v: hydro.apply_split(op, v)  # noqa: E731
    never = jnp.zeros((), bool)

    def velocities(b, x0):
        if not iterative_needed:
            return precond(b), _solve.SolveInfo(jnp.zeros((), jnp.int32), jnp.zeros(()), jnp.ones((), bool)), never
        if symmetric:
            iterative = lambda b_, x0_: _solve.pcg(apply, b_, precond, x0=x0_, tol=settings.cg_tol,  # noqa: E731
                                                   maxiter=settings.cg_maxiter)
        else:
            nonsym = _solve.bicgstab if settings.nonsymmetric_solver == "bicgstab" else _solve.gmres
            iterative = lambda b_, x0_: _solve.implicit_derivative(  # noqa: E731
                nonsym, apply, b_, precond, x0=x0_, tol=settings.cg_tol, maxiter=settings.cg_maxiter)
        if direct_dense is None:
            x, info = iterative(b, x0)
            return x, info, never
        return _solve.with_direct_fallback(iterative, direct_dense, settings.cg_tol, settings.member_axis,
                                           symmetric=symmetric)(b, x0)

    def solve(b, g, x0, s0=None):
        v, info, direct = velocities(b, x0)
        return FlowSolution(v, hydro.stresslets(nf, v, g), info, None, direct)

    def superpose(g, sol_1, sol_c):
        v = g * sol_1.velocity + sol_c.velocity
        return v, hydro.stresslets(nf, v, g)

    return FlowSolver(solve, superpose, None)


def far_field_solver(ff, hydro, nf, x_cart, offset, op, precond, *, symmetric: bool = True):
    """GMRES on the FCM far field coupled with the near-field correction (jaxsusp.farfield):
    (I + M R_corr) V = M b + V_shear, R_corr = ``op`` (a hydrodynamics.SplitOperator) minus drag.
    symmetric: False where ``op`` is not (load-coupled springs): the preconditioner's
    inner near-field solve is then BiCGStab instead of CG."""
    apply = lambda v: hydro.apply_split(op, v)  # noqa: E731

    def solve(b, g, x0, s0=None):
        sol = ff.solve(x_cart, offset, apply, precond, b, g, x0, s0, near_symmetric=symmetric)
        # FCM stresslets (Einstein part included) + the correction's pair part.
        s_tot = sol.stresslets + hydro.stresslets(nf, sol.velocity, g) - g * ff.einstein
        return FlowSolution(sol.velocity, s_tot, sol.info, sol.stresslets, jnp.zeros((), bool))

    def superpose(g, sol_1, sol_c):
        return g * sol_1.velocity + sol_c.velocity, g * sol_1.stresslets + sol_c.stresslets

    return FlowSolver(solve, superpose, lambda infos: sum(i.fft_round_trips for i in infos))


def solve_flow(solver: FlowSolver, forcing_e, f_c, p, *, stress_control: bool, volume: float, contact_shear,
               v_guess, s_guess):
    """Velocities and shear rate of the balance, rate or stress control (written once).

    Args:
      forcing_e: (N, 6) forcing per unit shear rate (R_FE : E_hat plus the
        implicit springs' affine part); f_c: (N, 6) contact forces.
      p: Params (p.gammadot under rate control, p.stress the imposed reduced
        shear stress under stress control).
      contact_shear(v, g, with_forces) -> () the contact shear stress of the flow
        (v, g), counting the current contact forces or only their change over
        the step (None without contacts). The contact stress is affine in
        gammadot, so under stress control it splits like the velocity.
      v_guess, s_guess: warm starts of a rate-controlled solve.
    Returns:
      (velocity (N, 6), stresslets (N, 3, 3), gammadot (), solutions tuple).
    """
    if not stress_control:
        g = p.gammadot
        sol = solver.solve(g * forcing_e + f_c, g, v_guess, s_guess)
        return sol.velocity, sol.stresslets, g, (sol,)
    sol_1 = solver.solve(forcing_e, 1.0, None)
    sol_c = solver.solve(f_c, 0.0, None)
    eta_1 = 1.0 + jnp.sum(sol_1.stresslets[:, 0, 1]) / volume
    sig_c = jnp.sum(sol_c.stresslets[:, 0, 1]) / volume
    if contact_shear is not None:
        eta_1 = eta_1 + contact_shear(sol_1.velocity, 1.0, False)
        sig_c = sig_c + contact_shear(sol_c.velocity, 0.0, True)
    g = (p.stress - sig_c) / eta_1
    v, s = solver.superpose(g, sol_1, sol_c)
    return v, s, g, (sol_1, sol_c)


def _solve_info(solutions):
    """Iterations (summed), worst residual, all converged, dense fallbacks used."""
    infos = [s.info for s in solutions]
    iterations = sum(i.iterations for i in infos)
    if len(infos) == 1:
        residual, converged = infos[0].residual, infos[0].converged
    else:
        residual = jnp.maximum(infos[0].residual, infos[1].residual)
        converged = infos[0].converged & infos[1].converged
    return iterations, residual, converged


def _midpoint_geometry(geom, v, g, dt):
    """The pairs moved by half a step at velocities v (N, 6) and rate g; no gap
    closes by more than half in the prediction."""
    dr = v[geom.j, :3] - v[geom.i, :3]
    dr = dr.at[:, 0].add(g * geom.r[:, 1])
    r = geom.r + 0.5 * dt * dr
    dist = jnp.sqrt(jnp.sum(r * r, -1))
    contact_dist = geom.a_i + geom.a_j
    floor = contact_dist + 0.5 * geom.gap
    scale = jnp.where(dist < floor, floor / jnp.where(dist > 0, dist, 1.0), 1.0)
    r = r * scale[:, None]
    dist = jnp.maximum(dist, floor)
    return geom._replace(r=r, dist=dist, n=r / dist[:, None], gap=dist - contact_dist)


def make_evaluate(*, radii, box_length: float, contact: bool, friction: bool, lubrication: bool, gap_cutoff: float,
                  hr: float, stress_control: bool, hydro, ff, settings: SolveSettings,
                  estimate_step_error: bool = False):
    """Build (evaluate, geometry) of one scene.

    evaluate(state, p, dt=None, listed=None) -> Evaluation: one velocity solve;
    geometry(state) -> PairGeometry of every listed pair, masked to the range.

    Args:
      radii: (N,) particle radii (a1); box_length: L (a1).
      contact, friction, lubrication: the scene's physics flags.
      gap_cutoff: lubrication cut-off in units of the pair mean radius;
        hr: roughness (a1; the asperity range 2 hr bounds the pairs without
        lubrication).
      hydro: the near-field model (with the far field: lubrication minus FCM's
        own pair); ff: the far-field model or None.
      estimate_step_error: trace the implicit step's error estimate
        (info["step_error"], for StepSettings.step_tol); 0 otherwise.
    """
    n, L, volume = radii.shape[0], float(box_length), float(box_length) ** 3
    has_contact, has_friction, lub = contact, friction and contact, lubrication
    use_direct = settings.direct_fallback and n <= 500 and ff is None
    # The contacts' load coupling makes the implicit operator non-symmetric.
    coupled = settings.load_coupling and has_friction

    def range_capacity(state):
        """Static number K of packed pair slots (neighbours.pairs_in_range): a fixed
        fraction of the list's capacity, so it grows with reallocation; all slots
        once the list holds every other particle (small boxes: it cannot grow)."""
        p_cap = state.y.shape[0]
        if _nb.capacity(state.nbrs) >= n - 1:
            return p_cap
        return min(p_cap, max(int(math.ceil(settings.range_fraction * p_cap)), 8))

    def geometry(state):
        """Geometry of every listed pair, masked to the interaction range."""
        geom = _nb.pair_geometry(state.u, radii, _nb.pairs(state.nbrs), L, state.offset, jnp.inf)
        cut = gap_cutoff * 0.5 * (geom.a_i + geom.a_j) if lub else 2.0 * hr
        return geom._replace(mask=geom.mask & (geom.gap < cut))

    def evaluate(state, p, dt=None, listed=None):
        """One velocity solve; with ``dt`` the contact springs are linearised over the step.
        ``listed``: geometry(state) of all listed pairs, if the caller has it."""
        listed = geometry(state) if listed is None else listed
        geom, slots, range_overflow = _nb.pairs_in_range(listed, range_capacity(state))
        implicit = dt is not None and has_contact
        if has_contact:
            y = state.y[jnp.minimum(slots, state.y.shape[0] - 1)]
            cf = _cf.contact_forces(geom, y, p, friction=has_friction)
            f_c = _cf.particle_forces(geom, cf, n)
        else:
            cf = None
            f_c = jnp.zeros((n, 6))
        # Lubrication at the step's midpoint as the warm start predicts it
        # (SolveSettings.lubrication_midpoint), or at its start.
        midpoint = implicit and lub and settings.lubrication_midpoint
        geom_h = _midpoint_geometry(geom, state.v_guess, state.rate, dt) if midpoint else geom
        nf = hydro.assemble(geom_h)
        if implicit:
            k = _cf.contact_stiffness(geom, cf, p, friction=has_friction, load_coupling=coupled)
            # Springs and lubrication in one set of pair blocks: one product per
            # iteration; the springs in factored form, added block by block.
            springs = _cf.stiffness_blocks(geom, k, friction=has_friction).scaled(dt)
            # The affine shear compresses and shears the springs too (per unit rate).
            affine = dt * _cf.pair_to_particles(geom, _cf.spring_force_rate(geom, k, jnp.zeros((n, 6)), 1.0), n)
        else:
            k = springs = None
            affine = jnp.zeros((n, 6))
        split_op = hydro.split(nf, springs=springs)
        diag = split_op.diag
        has_pairs = split_op.i is not None

        def unfolded():
            """The operator's pairs as (P, 12, 12) blocks (dense matrix, cluster blocks)."""
            if springs is None:
                return nf
            full = springs.full()
            return (_hyd.NearField(geom.i, geom.j, full, None, None, None, None) if nf is None
                    else nf._replace(fu=nf.fu + full))

        if settings.preconditioner == "cluster" and ff is None and has_pairs:
            precond = _clusters.cluster_block_jacobi(diag, geom.i, geom.j, unfolded().fu, rounds=settings.cluster_rounds)
        elif settings.preconditioner == "two_level" and ff is None and has_pairs:
            space = _two_level.rigid_cells(state.u, _nb.box_matrix(L, state.offset), settings.coarse_cells,
                                             settings.coarse_motions)
            precond = _two_level.two_level_preconditioner(split_op, _solve.block_jacobi(diag), space)
        else:
            precond = _solve.block_jacobi(diag)
        f_shear = hydro.shear_forcing(nf)

        def effective(cf_, v, g):
            """Contact forces at the end of the implicit step (those in the balance)."""
            if not implicit:
                return cf_
            w = _cf.normal_velocity(geom, v, g)
            fn = cf_.fn + dt * k.kn * w
            ft = cf_.ft
            if has_friction:
                ft = ft + dt * _cf.tangential_force_rate(k, _cf.contact_velocity(geom, v, g), w)
            return cf_._replace(fn=fn, ft=ft)

        def end_loads(v, g):
            """The law's normal loads at the end configuration of the step, (P,), and
            which pairs touch there (delta + dt d(delta)/dt > 0: contacts that close
            within the step included, those that open left out)."""
            delta_end = cf.delta + dt * _cf.normal_velocity(geom, v, g)
            closed_end = geom.mask & (delta_end > 0)
            d_end = jnp.where(closed_end, delta_end, 0.0)
            return closed_end, d_end, jnp.where(closed_end, _law.normal_force(d_end, p.lc, p.delta_c, p.hr, p.nu), 0.0)

        def step_error(v, g, eta, cf_lin, ends):
            """Defect of the linearised implicit step, relative to the shear stress
            (docs/numerics.md "Error-controlled step").

            The step is one Newton iteration of backward Euler: the balance holds for
            the contact forces linearised over the step (Fn + dt kn d(delta)/dt,
            Ft + dt dFt/dt of contact_forces.tangential_force_rate) and for
            lubrication at the start geometry. The defect is what backward Euler's
            own equations leave over at the end of the step, per listed pair: the
            law's force at the end configuration (delta + dt d(delta)/dt, spring
            y + dt u_t, stick or slip decided there, contacts that open or close
            within the step included) minus the linearised force, and
            the change of the squeeze resistance 6 pi a_red^2 / gap over the step
            times the approach speed. Each part is summed as force moments without
            signs, sum_c |r_c| |dF_c| / V, over |eta gammadot|. ``cf_lin``: the
            linearised end-of-step forces, effective(cf, v, g); ``ends``:
            end_loads(v, g).

            Returns (error, parts): error = normal + tangential + squeeze, the
            relative stress error the step's velocities answer to; parts also holds
            "sliding", the defect of contacts sliding at the start of the step that
            re-stick within the step, which is left out of the error: their force is
            linearised on the Coulomb circle for the step and the next step corrects
            it from the spring it was given. Measured (benchmarks/step_defect.py),
            that part is at most 1e-4 of the stress at Gamma 1 and 100, 6e-4 at
            mu = 1, Gamma = 0.01, and up to 0.008 (at the step cap) with the Brizmer
            law at Gamma = 0.01; with the sliding force pinned over the step
            (before its linearisation on the Coulomb circle) it was 0.13-0.18,
            flat in dt.
            """
            norm = _cf._safe_norm
            r_len = norm(geom.r)
            scale = jnp.abs(eta * g)
            rel = lambda size: jnp.where(scale > 0, jnp.sum(r_len * size) / volume / jnp.where(scale > 0, scale, 1.0),  # noqa: E731
                                         0.0)
            w = _cf.normal_velocity(geom, v, g)  # d(delta)/dt = -d(gap)/dt
            closed_end, d_end, fn_law = ends
            parts = dict(normal=rel(jnp.abs(fn_law - cf_lin.fn)))
            if has_friction:
                u_t = _cf.contact_velocity(geom, v, g)
                y_end = jnp.where(cf.closed[:, None], cf.y, 0.0) + dt * u_t
                limit_end = p.friction_law.threshold(fn_law, p.lc)
                ft_law, _, _ = _law.spring_slider(y_end, _law.tangential_stiffness(fn_law, d_end), limit_end)
                ft_law = jnp.where(closed_end[:, None], ft_law, 0.0)
                # Sliding at the start: against the law's force if it slides on, at
                # the end-of-step limit along the end-of-step spring (its re-stick
                # is the "sliding" part below).
                size_y = norm(y_end)
                on_circle = -y_end * (limit_end / jnp.where(size_y > 0, size_y, 1.0))[:, None]
                d_t = norm(jnp.where(cf.sliding[:, None] & closed_end[:, None], on_circle, ft_law) - cf_lin.ft)
                parts["tangential"] = rel(d_t)
                parts["sliding"] = rel(jnp.where(cf.sliding & closed_end, norm(ft_law - on_circle), 0.0))
            if lub:
                # Lubrication at the midpoint: the error of its predicted gap
                # against the solved one; at the start: the change over the step.
                end = geom.gap - (0.5 if midpoint else 1.0) * dt * w
                change = _cf.squeeze_resistance(geom, end, p.hr) - _cf.squeeze_resistance(geom, geom_h.gap, p.hr)
                real = geom.mask & (geom.i != geom.j)
                parts["squeeze"] = rel(jnp.where(real, jnp.abs(change * w), 0.0))
            error = sum(v_ for k_, v_ in parts.items() if k_ != "sliding")
            return error, parts

        def contact_shear(v, g, with_forces):
            cf_ = cf if with_forces else cf._replace(fn=jnp.zeros_like(cf.fn), ft=jnp.zeros_like(cf.ft))
            mom_n, mom_t, _ = _cf.contact_stress(geom, effective(cf_, v, g))
            return (mom_n[0, 1] + mom_t[0, 1]) / volume

        symmetric = not (coupled and implicit)  # load-coupled springs make the operator non-symmetric
        if ff is not None:
            x_cart = _nb.to_cartesian(state.u, L, state.offset)
            solver = far_field_solver(ff, hydro, nf, x_cart, state.offset, split_op, precond, symmetric=symmetric)
        else:
            dense = (lambda: hydro.dense(unfolded())) if use_direct else None
            solver = near_field_solver(hydro, nf, split_op, precond, iterative_needed=lub or implicit,
                                       direct_dense=dense, settings=settings, symmetric=symmetric)
        v, s_h, gammadot, sols = solve_flow(
            solver, f_shear + affine, f_c, p, stress_control=stress_control, volume=volume,
            contact_shear=contact_shear if has_contact else None, v_guess=state.v_guess, s_guess=state.s_guess)
        s_guess = sols[0].s_next if (ff is not None and not stress_control) else state.s_guess
        iters, resid, conv = _solve_info(sols)

        cf_eff = effective(cf, v, gammadot) if has_contact else None
        f_c_eff = _cf.particle_forces(geom, cf_eff, n) if has_contact else f_c
        # What is written obeys the law: the linearised end-of-step forces cut
        # back onto Fn >= 0 and |Ft| <= mu(Fn) Fn (the balance above used them as
        # solved; they differ only where a contact opens or starts to slide
        # within the step, by O(dt^2) of the linearisation).
        cf_end = _cf.project_onto_law(cf_eff, p, friction=has_friction) if implicit else cf_eff
        # The law's state at the end of the step: the error estimate and <mu> share it.
        ends = end_loads(v, gammadot) if implicit and (has_friction or estimate_step_error) else None
        mu_end = None
        if implicit and has_friction:
            # <mu> at the end of the step, over the pairs touching there (observables: the trapezoid rule).
            closed_end, _, fn_end = ends
            mu_end = (closed_end, _cf.friction_coefficient(p, fn_end, closed_end))
        obs = _obs.stress_observables(geom, cf, cf_end, s_h, gammadot, p, volume=volume, n_particles=n, mu_end=mu_end)
        # Force/torque balance F_h + F_c of the solved velocities, relative to the
        # force scale of the problem (drag, shear forcing, contacts): F_h alone is
        # ~0 without contacts.
        rv, fe_v = hydro.apply(nf, v), gammadot * f_shear
        scale = jnp.sqrt(jnp.sum(rv**2) + jnp.sum(fe_v**2) + jnp.sum(f_c_eff**2))
        bal = jnp.sqrt(jnp.sum((fe_v - rv + f_c_eff) ** 2)) / jnp.maximum(scale, 1e-300)
        real = geom.i != geom.j
        min_gap = jnp.min(jnp.where(real & geom.mask, geom.gap, jnp.inf)) / p.hr
        n_c = jnp.sum(cf.closed) if has_contact else jnp.zeros((), jnp.int32)
        info = dict(iterations=iters, residual=resid, converged=conv, balance=bal, min_gap_over_hr=min_gap,
                    n_contacts=n_c, range_overflow=range_overflow, step_error=jnp.zeros(()))
        if implicit and estimate_step_error:
            info["step_error"], parts = step_error(v, gammadot, obs["eta"], cf_eff, ends)
            info.update({"step_error_" + key: value for key, value in parts.items()})
        direct = [s.direct for s in sols] if use_direct else []
        info["direct_solves"] = sum(d.astype(jnp.int32) for d in direct) if direct else jnp.zeros((), jnp.int32)
        if ff is not None:  # the coupled residual is the balance (velocity form)
            info["balance"] = resid
            info["fft_round_trips"] = solver.fft_round_trips([s.info for s in sols])
            info["coarse_round_trips"] = sum(s.info.coarse_round_trips for s in sols)
        return Evaluation(v, gammadot, cf_end, geom, slots, obs, info, s_guess)

    return evaluate, geometry
