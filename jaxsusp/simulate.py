"""The sheared suspension as pure functions: parameters, state, the velocity solve
and the time steppers (jax-md style factory: :func:`make_simulation`).

Units (DESIGN.md): a1 = 1, eta0 = 1. The force unit is eta0 a1^2 / T for the time
unit T chosen so that the critical load is Lc = 6 pi / Gamma_T:
- rate control: T = 1/gammadot, gammadot = 1 and Lc = 6 pi / Gamma (eq 2.12);
- stress control: T = 6 pi eta0 a1^2 / Lc, i.e. Lc = 6 pi; the imposed shear
  stress is then the reduced stress eta_S Gamma = Sigma12/Sigma_c (eq 3.3), and
  the shear rate found each step IS the reduced shear rate Gamma.
Time integration runs in T; strain = integral of gammadot dt.

Physics per step (inertia-free, F_h + F_c = 0, T_h + T_c = 0, eqs 2.1-2.2):
  R_FU V = gammadot R_FE : E_hat + F_c(x, Y)
(hydrodynamics.py) solved by preconditioned CG (solve.py). Stress control
splits V = gammadot V_1 + V_c (R V_1 = R_FE : E_hat, R V_c = F_c) and picks
gammadot = (Sigma_target - Sigma_c)/eta_1: two solves per step.

What a Scene leaves out is not traced: without lubrication no pair resistance is
built (drag only), without contact no contact law is evaluated, without
friction no tangential spring exists.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import contact as _law
from . import contact_forces as _cf
from . import friction as _friction
from . import hydrodynamics as _hyd
from . import neighbours as _nb
from . import solve as _solve

__all__ = ["Params", "SimState", "Evaluation", "ChunkStats", "Simulation", "make_simulation", "OBSERVABLES"]


@dataclasses.dataclass(frozen=True)
class Params:
    """Traced physical parameters (differentiable; the Scene holds the static rest).

    lc: critical load Lc (simulator force units; 6 pi / Gamma under rate control).
    delta_c: critical asperity overlap (a1).
    hr: asperity radius / roughness height (a1).
    nu: Poisson's ratio (enters beta of eq 2.8).
    friction_law: jaxsusp.friction.FrictionLaw.
    gammadot: imposed shear rate (rate control; 1 by the unit choice).
    stress: imposed reduced shear stress Sigma12 (stress control).
    """

    lc: jax.Array
    delta_c: jax.Array
    hr: jax.Array
    nu: jax.Array
    friction_law: object
    gammadot: jax.Array
    stress: jax.Array


jax.tree_util.register_dataclass(
    Params, data_fields=["lc", "delta_c", "hr", "nu", "friction_law", "gammadot", "stress"], meta_fields=[]
)


@dataclasses.dataclass(frozen=True)
class SimState:
    """State of a run (a pytree; N particles, P pair slots of the neighbour list).

    u: (N, 3) fractional positions in [0, 1) on the sheared lattice.
    offset: () Lees-Edwards box offset s, folded to [-1/2, 1/2).
    strain: () accumulated strain gamma.
    time: () time in simulator units T.
    y: (P, 3) tangential spring displacement of each listed pair (a1),
       aligned with neighbours.pairs(nbrs); carried across rebuilds by pair key.
    nbrs: jax-md NeighborList (OrderedSparse).
    strain_at_build: () strain at the last neighbour rebuild.
    v_guess: (N, 6) last velocity solution (warm start of CG).
    rate: () shear rate of the last step (the next implicit step's bound uses it).
    s_guess: (N, 3, 3) FCM stresslets of the last far-field solve (warm start
       of its GMRES); (0, 3, 3) in scenes without the far field.
    """

    u: jax.Array
    offset: jax.Array
    strain: jax.Array
    time: jax.Array
    y: jax.Array
    nbrs: object
    strain_at_build: jax.Array
    v_guess: jax.Array
    rate: jax.Array
    s_guess: jax.Array


jax.tree_util.register_dataclass(
    SimState,
    data_fields=["u", "offset", "strain", "time", "y", "nbrs", "strain_at_build", "v_guess", "rate", "s_guess"],
    meta_fields=[],
)


#: Names of the per-step observables, each dimensionless (stresses over eta0 gammadot).
OBSERVABLES = (
    "eta",
    "eta_hydro",
    "eta_contact",
    "eta_contact_normal",
    "eta_contact_tangential",
    "N1",
    "N2",
    "N1_hydro",
    "N2_hydro",
    "N1_contact",
    "N2_contact",
    "mu_mean",
    "frac_plastic",
    "contact_number",
    "sliding_fraction",
    "gammadot",
    "reduced_shear_rate",
    "reduced_stress",
)


#: Observables that are means over the contacts (averaged with contact-count weights).
PER_CONTACT = ("mu_mean", "frac_plastic", "sliding_fraction")


class Evaluation(NamedTuple):
    """Everything one velocity solve gives (N particles, P pairs).

    v: (N, 6) disturbance velocities; gammadot: () shear rate;
    contacts: ContactForces or None and geom: PairGeometry, both of the K pairs
    in range (neighbours.pairs_in_range); slots: (K,) their list slots
    (padding = P; neighbours.to_slots scatters per-pair data back);
    obs: dict name -> () observable (OBSERVABLES);
    info: dict of solver diagnostics (iterations, residual, converged,
    min_gap_over_hr, n_contacts, range_overflow);
    s_guess: the next state's SimState.s_guess (the FCM stresslets of a
    rate-controlled far-field solve; the state's own otherwise).
    """

    v: jax.Array
    gammadot: jax.Array
    contacts: object
    geom: object
    slots: jax.Array
    obs: dict
    info: dict
    s_guess: jax.Array


class ChunkStats(NamedTuple):
    """Strain-weighted averages and extremes over one advance() call.

    rejected: implicit steps solved again with a shorter step (adaptive: the
    controller's rejections); direct_solves: velocity solves that fell back to
    dense Cholesky (adaptive: 1 if any did); overflow: neighbour list or pairs
    in range beyond capacity (reallocate and redo the chunk).
    """

    mean: dict
    steps: jax.Array
    rejected: jax.Array
    max_iterations: jax.Array
    max_residual: jax.Array
    all_converged: jax.Array
    min_gap_over_hr: jax.Array
    overflow: jax.Array
    finite: jax.Array
    direct_solves: jax.Array


@dataclasses.dataclass(frozen=True)
class Simulation:
    """Pure functions of one scene (static). Build with :func:`make_simulation`.

    scene: the Scene; radii: (N,) numpy; box_length: L.
    params: default Params of the scene.
    init(u) -> SimState: state at zero strain from fractional positions.
    evaluate(state, params) -> Evaluation.
    advance(state, params, strain_end) -> (SimState, ChunkStats): jitted,
      integrates to ``strain_end`` with the scene's integrator.
    reallocate(state) -> SimState: new neighbour capacity (outside jit).
    """

    scene: object
    radii: np.ndarray
    box_length: float
    params: Params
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
    range_fraction: float = 0.4,
    accept_fraction: float = 0.75,
    max_rejections: int = 6,
    max_steps: int = 2_000_000,
):
    """Build the pure functions of a scene.

    Args:
      scene: jaxsusp.Scene (static configuration).
      cg_tol, cg_maxiter: velocity-solve tolerance and cap.
      dt_safety: fraction of the explicit stability bound used by the
        automatic step (euler without a fixed dt).
      compression_fraction: implicit automatic step: largest change of the
        overlap of an elastic contact (delta < delta_c) in one step, in units of
        delta_c (default 0.1; None = no such bound). Without it the step
        resolves the gaps but not the elastic contacts of low Gamma (Fn/Lc << 1,
        delta << delta_c): they chatter open, lose their tangential history and
        slide. Measured (benchmarks/README.md, constant_mu_rate_dependence;
        mu = 1, phi = 0.45, N = 60): at Gamma = 0.01 the sliding fraction was
        0.70 and eta 13.4 without the bound, 0.30 and 20.9 with 0.1 (0.20
        with 0.02, at 3x the steps), and 0.18 and 23.3 at a fixed dt = 5e-5
        (Gamma = 1: 0.20 and 23.4-23.7 either way, at the same steps);
        only load-bearing elastic contacts count (compression_force_fraction).
        Plastic contacts are not bounded by it. A fixed dt is not bounded
        either: at Gamma = 0.01 it needs ~5e-5 (2e-4 still slid 0.50). The
        linearised springs are stable at any step; what keeps gaps above 0.2 hr
        is the room-to-the-wall bound, applied before the solve with the
        previous velocities (gap_fraction) and checked after it with the
        solved ones (accept_fraction, step rejection). Stability suite
        (benchmarks/results/stability.md): Gamma 1e-3..1e3, stress control,
        phi up to 0.56 at N = 100 hold the gap; phi = 0.56 at N = 40 jams (a
        rigid spanning network, Z ~ 4.2: the stress diverges under rate
        control). On phi = 0.45, Gamma = 1 the automatic step (~2e-3 strain)
        gives eta within 0.08 % of the reference over a 0.05-strain window;
        the error is irregular above dt ~ 1e-4 and first order only below
        (benchmarks/results/error_vs_runtime.md).
      compression_force_fraction: the elastic-contact bound applies to contacts
        whose Fn exceeds this fraction of the mean contact force (default 0.2).
        At high Gamma the few elastic contacts are weak ones; bounding the step
        by all of them (0) gave 5x the steps on the LF-DEM scene (N = 200,
        Gamma = 1: 5232 against 1039 without the bound, eta unchanged within
        its noise); 0.2 gives 1055. At Gamma = 0.1 (mu = 1, N = 60) 0.5 left
        the sliding fraction at 0.28 (eta 20.6 +- 0.3), 0.2 at 0.215 (23.1),
        0 at 0.20 (24.0); Gamma = 1: 0.20, eta 23.3.
      max_strain_step: largest strain increment of one step (automatic steps).
      gap_fraction: largest fraction of its room to the wall (gap - 0.2 hr)
        that a closing pair may use in one step (automatic steps).
      accept_fraction, max_rejections: implicit step: a step whose solved
        velocities close a pair by more than accept_fraction of its room to the
        wall is rejected and solved again with a shorter step (at most
        max_rejections times; counted in ChunkStats.rejected).
      direct_fallback: where CG does not converge within cg_maxiter (a stiff,
        jammed contact network), solve the same system by dense Cholesky
        (N <= 500, near field only); counted in ChunkStats.direct_solves.
      range_fraction: capacity of the pairs within range (lubrication cut-off or
        asperity range) as a fraction of the neighbour list's pair slots (about
        0.2 are in range at phi = 0.45); more is reported as overflow, and
        reallocate() grows both.
      max_steps: cap on steps per advance() call (reported, never silent).
    """
    radii_np = np.asarray(scene.radii(), dtype=float)
    radii = jnp.asarray(radii_np)
    n = radii_np.shape[0]
    L = float(scene.box_length)
    volume = L**3
    lub = bool(scene.lubrication)
    has_contact = bool(scene.contact)
    has_friction = bool(scene.friction) and has_contact
    stress_control = scene.control == "stress"
    gap_cut_factor = float(scene.resolved_lubrication_cutoff)
    hr0 = float(scene.hr)
    a_max = float(radii_np.max())
    # Pairs matter within the lubrication range, or within the asperity range.
    gap_range = gap_cut_factor * a_max if lub else 2.0 * hr0
    r_cutoff = 2 * a_max + gap_range
    skin = 0.3
    nfns = _nb.neighbour_fns(L, r_cutoff, skin=skin)
    hydro = _hyd.near_field_model(radii, lubrication=lub, gap_cutoff=gap_cut_factor)
    # ---- far field (issue 4): FCM + near-field correction, see jaxsusp/farfield.py ----
    far_field = bool(scene.far_field)
    if far_field:
        from . import farfield as _farfield

        ff = _farfield.far_field_model(radii_np, L, gmres_tol=cg_tol, lubrication=lub, gap_cutoff=gap_cut_factor)
        if lub:
            # Lubrication minus FCM's own pair resistance (fcm_pair), same interface.
            hydro = ff.near_field
    # ---- end far field ----
    fixed_dt = scene.dt
    # Dense (6N)^2 matrices only where they are small (N = 500: 144 MB).
    use_direct_fallback = direct_fallback and n <= 500 and not far_field
    implicit_contacts = scene.integrator == "implicit" and has_contact
    # First-step rate estimate under stress control: Einstein's viscosity.
    rate0 = scene.target_stress / (1 + 2.5 * scene.phi) if stress_control else 1.0

    lc, delta_c = scene.lc, scene.delta_c
    params = Params(
        lc=jnp.asarray(lc, float),
        delta_c=jnp.asarray(delta_c, float),
        hr=jnp.asarray(hr0, float),
        nu=jnp.asarray(scene.nu, float),
        friction_law=scene.friction_law() if scene.mu is not None else _friction.constant(0.0),
        gammadot=jnp.asarray(1.0, float),
        stress=jnp.asarray(scene.target_stress if stress_control else 0.0, float),
    )

    def range_capacity(state):
        """Static number K of packed pair slots (neighbours.pairs_in_range): a
        fixed fraction of the list's capacity, so it grows with reallocate(); all
        slots once the list holds every other particle (small boxes: the list
        cannot grow further)."""
        p_cap = state.y.shape[0]
        if state.nbrs.idx.shape[1] >= n - 1:
            return p_cap
        return min(p_cap, max(int(math.ceil(range_fraction * p_cap)), 8))

    def geometry(state):
        geom = _nb.pair_geometry(state.u, radii, _nb.pairs(state.nbrs), L, state.offset, jnp.inf)
        if lub:
            cut = gap_cut_factor * 0.5 * (geom.a_i + geom.a_j)
        else:
            cut = 2.0 * hr0
        return geom._replace(mask=geom.mask & (geom.gap < cut))

    def evaluate(state, p, dt=None, listed=None):
        """One velocity solve. With ``dt`` (implicit step) the contact springs are
        linearised: forces at the end of the step F_c + dt dF/dt(V) enter the
        balance, (R_FU + dt J^T k J) V = gammadot R_FE:E_hat + F_c + affine terms.
        ``listed``: geometry(state) of all listed pairs, if the caller has it."""
        listed = geometry(state) if listed is None else listed
        s_guess = state.s_guess
        geom, slots, range_overflow = _nb.pairs_in_range(listed, range_capacity(state))
        implicit = dt is not None and has_contact
        if has_contact:
            y = state.y[jnp.minimum(slots, state.y.shape[0] - 1)]
            cf = _cf.contact_forces(geom, y, p, friction=has_friction)
            f_c = _cf.particle_forces(geom, cf, n)
        else:
            cf = None
            f_c = jnp.zeros((n, 6))
        nf = hydro.assemble(geom)
        if implicit:
            k = _cf.contact_stiffness(geom, cf, p, friction=has_friction)
            # Springs and lubrication in one set of pair blocks: one product per CG iteration.
            springs = dt * _cf.stiffness_pair_blocks(geom, k)
            op = _hyd.NearField(geom.i, geom.j, springs, None, None, None) if nf is None else nf._replace(fu=nf.fu + springs)
            # The affine shear compresses and shears the springs too (per unit rate).
            affine = dt * _cf.pair_to_particles(geom, _cf.spring_force_rate(geom, k, jnp.zeros((n, 6)), 1.0), n)
        else:
            op = nf
            affine = jnp.zeros((n, 6))
        apply = lambda v: hydro.apply(op, v)
        precond = _solve.block_jacobi(hydro.diagonal_blocks(op))
        f_shear = hydro.shear_forcing(nf)
        f_e = f_shear + affine

        direct_solves = []

        def solve(b, x0):
            if not lub and not implicit:
                # Diagonal drag: the preconditioner is the exact inverse.
                return precond(b), _solve.SolveInfo(jnp.zeros((), jnp.int32), jnp.zeros(()), jnp.ones((), bool))
            iterative = lambda b_, x0_: _solve.pcg(apply, b_, precond, x0=x0_, tol=cg_tol, maxiter=cg_maxiter)
            if not use_direct_fallback:
                return iterative(b, x0)
            x, info, used = _solve.with_direct_fallback(iterative, lambda: hydro.dense(op), cg_tol)(b, x0)
            direct_solves.append(used)
            return x, info

        def effective(cf_, v, g):
            """Contact forces at the end of the implicit step (those in the balance)."""
            if not implicit:
                return cf_
            fn = cf_.fn + dt * k.kn * _cf.normal_velocity(geom, v, g)
            ft = cf_.ft
            if has_friction:
                ft = ft - dt * k.kt[:, None] * _cf.contact_velocity(geom, v, g)
            return cf_._replace(fn=fn, ft=ft)

        def shear_moment(cf_):
            mom_n, mom_t, _ = _cf.contact_stress(geom, cf_)
            return (mom_n[0, 1] + mom_t[0, 1]) / volume

        # ---- far field (issue 4): (I + M R_corr) V = M b + V_shear, jaxsusp/farfield.py;
        # R_corr = `apply` minus drag (lubrication + implicit springs), b = the forcing.
        if far_field:
            x_cart = _nb.to_cartesian(state.u, L, state.offset)

            def ff_solve(b, g_, x0, s0=None):
                sol = ff.solve(x_cart, state.offset, apply, precond, b, g_, x0, s0)
                # FCM stresslets (Einstein part included) + the correction's pair part.
                s_tot = sol.stresslets + hydro.stresslets(nf, sol.velocity, g_) - g_ * ff.einstein
                return sol.velocity, s_tot, sol.info, sol.stresslets

            if stress_control:
                v1, s1, info1, _ = ff_solve(f_e, 1.0, None)
                vc, sc, info2, _ = ff_solve(f_c, 0.0, None)
                eta1 = 1.0 + jnp.sum(s1[:, 0, 1]) / volume
                sig_c = jnp.sum(sc[:, 0, 1]) / volume
                if has_contact:
                    zero_cf = cf._replace(fn=jnp.zeros_like(cf.fn), ft=jnp.zeros_like(cf.ft))
                    eta1 = eta1 + shear_moment(effective(zero_cf, v1, 1.0))
                    sig_c = sig_c + shear_moment(effective(cf, vc, 0.0))
                gammadot = (p.stress - sig_c) / eta1
                v, s_ff = gammadot * v1 + vc, gammadot * s1 + sc
                ff_infos = (info1, info2)
            else:
                gammadot = p.gammadot
                v, s_ff, info1, s_guess = ff_solve(gammadot * f_e + f_c, gammadot, state.v_guess,
                                                   state.s_guess)
                ff_infos = (info1,)
            iters = sum(i.iterations for i in ff_infos)
            resid = jnp.max(jnp.stack([i.residual for i in ff_infos]))
            conv = jnp.all(jnp.stack([i.converged for i in ff_infos]))
        # ---- end far field ----
        elif stress_control:
            v1, info1 = solve(f_e, None)
            vc, info2 = solve(f_c, None)
            eta1 = 1.0 + jnp.sum(hydro.stresslets(nf, v1, 1.0)[:, 0, 1]) / volume
            sig_c = jnp.sum(hydro.stresslets(nf, vc, 0.0)[:, 0, 1]) / volume
            if has_contact:
                # The contact stress is affine in gammadot: split it like the velocity.
                zero_cf = cf._replace(fn=jnp.zeros_like(cf.fn), ft=jnp.zeros_like(cf.ft))
                eta1 = eta1 + shear_moment(effective(zero_cf, v1, 1.0))
                sig_c = sig_c + shear_moment(effective(cf, vc, 0.0))
            gammadot = (p.stress - sig_c) / eta1
            v = gammadot * v1 + vc
            iters = info1.iterations + info2.iterations
            resid = jnp.maximum(info1.residual, info2.residual)
            conv = info1.converged & info2.converged
        else:
            gammadot = p.gammadot
            v, info = solve(gammadot * f_e + f_c, state.v_guess)
            iters, resid, conv = info.iterations, info.residual, info.converged

        s_h = s_ff if far_field else hydro.stresslets(nf, v, gammadot)
        sig_h = jnp.sum(s_h, 0) / volume
        g = jnp.where(gammadot != 0, gammadot, 1.0)
        obs = {}
        obs["eta_hydro"] = 1.0 + sig_h[0, 1] / g
        obs["N1_hydro"] = (sig_h[0, 0] - sig_h[1, 1]) / g
        obs["N2_hydro"] = (sig_h[1, 1] - sig_h[2, 2]) / g
        if has_contact:
            cf_eff = effective(cf, v, gammadot)
            mom_n, mom_t, _ = _cf.contact_stress(geom, cf_eff)
            sig_cn, sig_ct = mom_n / volume, mom_t / volume
            sig_c = sig_cn + sig_ct
            closed = cf.closed
            n_c = jnp.sum(closed)
            n_c_safe = jnp.maximum(n_c, 1)
            obs["mu_mean"] = jnp.sum(jnp.where(closed, cf.mu, 0.0)) / n_c_safe
            obs["frac_plastic"] = jnp.sum(closed & (cf_eff.fn > p.lc)) / n_c_safe
            obs["contact_number"] = 2.0 * n_c / n
            obs["sliding_fraction"] = jnp.sum(cf.sliding) / n_c_safe
            f_c_eff = _cf.particle_forces(geom, cf_eff, n)
        else:
            cf_eff = None
            sig_cn = sig_ct = sig_c = jnp.zeros((3, 3))
            n_c = jnp.zeros((), jnp.int32)
            for key in ("mu_mean", "frac_plastic", "contact_number", "sliding_fraction"):
                obs[key] = jnp.zeros(())
            f_c_eff = f_c
        obs["eta_contact_normal"] = sig_cn[0, 1] / g
        obs["eta_contact_tangential"] = sig_ct[0, 1] / g
        obs["eta_contact"] = sig_c[0, 1] / g
        obs["N1_contact"] = (sig_c[0, 0] - sig_c[1, 1]) / g
        obs["N2_contact"] = (sig_c[1, 1] - sig_c[2, 2]) / g
        obs["eta"] = obs["eta_hydro"] + obs["eta_contact"]
        obs["N1"] = obs["N1_hydro"] + obs["N1_contact"]
        obs["N2"] = obs["N2_hydro"] + obs["N2_contact"]
        obs["gammadot"] = gammadot
        obs["reduced_shear_rate"] = 6 * jnp.pi * gammadot / p.lc
        obs["reduced_stress"] = obs["eta"] * obs["reduced_shear_rate"]
        # Force/torque balance F_h + F_c of the solved velocities, relative.
        # Relative to the force scale of the problem (drag, shear forcing, contacts):
        # F_h alone is ~0 without contacts.
        rv, fe_v = hydro.apply(nf, v), gammadot * f_shear
        scale = jnp.sqrt(jnp.sum(rv**2) + jnp.sum(fe_v**2) + jnp.sum(f_c_eff**2))
        bal = jnp.sqrt(jnp.sum((fe_v - rv + f_c_eff) ** 2)) / jnp.maximum(scale, 1e-300)
        real = geom.i != geom.j
        min_gap = jnp.min(jnp.where(real & geom.mask, geom.gap, jnp.inf)) / p.hr
        info = dict(
            iterations=iters, residual=resid, converged=conv, balance=bal, min_gap_over_hr=min_gap, n_contacts=n_c, range_overflow=range_overflow
        )
        info["direct_solves"] = sum(d.astype(jnp.int32) for d in direct_solves) if direct_solves else jnp.zeros((), jnp.int32)
        if far_field:  # ---- far field: the coupled residual is the balance (velocity form) ----
            info["balance"] = resid
            info["fft_round_trips"] = sum(i.fft_round_trips for i in ff_infos)
        return Evaluation(v, gammadot, cf_eff, geom, slots, obs, info, s_guess)

    def gap_bound(geom, v, gammadot, p):
        """Time for the fastest closing pair to use gap_fraction of its room to the wall
        (gap - 0.2 hr; without contacts the gap; no bound for free spheres).

        Every listed pair counts, not only those in range: an open pair must not
        jump across the asperity layer in one step."""
        du = v[geom.j, :3] - v[geom.i, :3]
        du = du.at[:, 0].add(gammadot * geom.r[:, 1])
        closing = -jnp.sum(du * geom.n, -1)
        # The floor lets a pair resting on the wall move at all; it is kept far
        # below the wall's scale (the wall force is 1e6 Lc at 1e-4 hr from it).
        # Without contacts there is no wall: the room is the gap itself down to
        # lubrication's floor xi = 1e-4 (below it the resistance is frozen, and
        # resolving the approach further buys nothing).
        if has_contact:
            room = jnp.maximum(geom.gap - 0.2 * p.hr, 1e-4 * p.hr)
        elif lub:
            room = jnp.maximum(geom.gap, 1e-4 * 0.5 * (geom.a_i + geom.a_j))
        else:  # free spheres (drag only): no force depends on the gaps
            return jnp.asarray(jnp.inf)
        near = (geom.i != geom.j) & (closing > 0)
        return jnp.min(jnp.where(near, gap_fraction * room / jnp.where(near, closing, 1.0), jnp.inf))

    def time_step(ev, p, geom_all):
        """Explicit stability bound (time units) of the contact springs and gaps."""
        if fixed_dt is not None:
            return jnp.asarray(fixed_dt, float) / jnp.maximum(jnp.abs(ev.gammadot), 1e-12)
        geom, cf = ev.geom, ev.contacts
        dt = jnp.minimum(max_strain_step / jnp.maximum(jnp.abs(ev.gammadot), 1e-12), gap_bound(geom_all, ev.v, ev.gammadot, p))
        if has_contact:
            closed = cf.closed
            kn = _law.normal_stiffness(jnp.where(closed, cf.delta, 0.0), p.lc, p.delta_c, p.hr, p.nu)
            a_red = geom.a_i * geom.a_j / (geom.a_i + geom.a_j)
            r_sq = 6 * jnp.pi * a_red**2 / jnp.maximum(geom.gap, 0.2 * p.hr) if lub else 0.0
            # Free-sphere mobilities bound those with lubrication from above, so
            # kn m and kt m bound the stiff eigenvalues of M K (Euler: dt < 2/lambda).
            m_free = 1 / (6 * jnp.pi * geom.a_i) + 1 / (6 * jnp.pi * geom.a_j)
            m_n = 1.0 / (r_sq + 1.0 / m_free)
            lam = jnp.max(jnp.where(closed, kn * m_n, 0.0))
            if has_friction:
                kt = _law.tangential_stiffness(cf.fn, jnp.where(closed, cf.delta, 0.0))
                m_t = m_free + 1 / (8 * jnp.pi * geom.a_i) + 1 / (8 * jnp.pi * geom.a_j)
                lam = jnp.maximum(lam, jnp.max(jnp.where(closed, kt * m_t, 0.0)))
            dt = jnp.minimum(dt, dt_safety / jnp.maximum(lam, 1e-300))
        return dt

    def implicit_time_step(state, p, geom):
        """Accuracy bound of the implicit step, from the previous step's velocities
        and shear rate: the flow moves by at most max_strain_step, the fastest
        closing pair by gap_fraction of its room to the wall, and no elastic
        contact (delta < delta_c) compresses or opens by more than
        compression_fraction delta_c (the linearised spring is stable at any
        step; this bounds its error where it matters for friction)."""
        g = state.rate
        if fixed_dt is not None:
            return jnp.asarray(fixed_dt, float) / jnp.maximum(jnp.abs(g), 1e-12)
        dt = jnp.minimum(max_strain_step / jnp.maximum(jnp.abs(g), 1e-12), gap_bound(geom, state.v_guess, g, p))
        if has_contact and compression_fraction is not None:
            delta = p.hr - geom.gap
            closed = geom.mask & (delta > 0)
            w = jnp.abs(_cf.normal_velocity(geom, state.v_guess, g))
            # Elastic contacts: there Fn ~ delta^(3/2) is most curved and the
            # linearised spring overshoots, the contact chatters open and loses its
            # tangential history (stick). Plastic contacts are left to the gap bound.
            # Only those that carry load (Fn above compression_force_fraction of the mean
            # contact force): at high Gamma the few elastic contacts are the weak ones,
            # and bounding the step by them would multiply its cost for nothing.
            fn = jnp.where(closed, _law.normal_force(jnp.where(closed, delta, 0.0), p.lc, p.delta_c, p.hr, p.nu), 0.0)
            mean_fn = jnp.sum(fn) / jnp.maximum(jnp.sum(closed), 1)
            elastic = closed & (delta < p.delta_c) & (w > 0) & (fn > compression_force_fraction * mean_fn)
            allow = compression_fraction * p.delta_c
            dt = jnp.minimum(dt, jnp.min(jnp.where(elastic, allow / jnp.where(w > 0, w, 1.0), jnp.inf)))
        return dt

    def commit(state, u, offset, strain, time, y, v, rate, s_guess):
        """Fold the box, update the neighbour list and carry y by pair key."""
        u = jnp.mod(u, 1.0)
        offset, u = jax.lax.cond(jnp.abs(offset) >= 0.5, lambda a: _nb.fold_strain(*a), lambda a: a, (offset, u))
        nbrs_new = nfns.update(u, offset, state.nbrs, strain - state.strain_at_build)
        rebuilt = jnp.any(nbrs_new.reference_position != state.nbrs.reference_position)
        y = jax.lax.cond(rebuilt, lambda yy: _nb.remap_pair_data(_nb.pairs(state.nbrs), _nb.pairs(nbrs_new), yy, n), lambda yy: yy, y)
        return SimState(
            u=u,
            offset=offset,
            strain=strain,
            time=time,
            y=y,
            nbrs=nbrs_new,
            strain_at_build=jnp.where(rebuilt, strain, state.strain_at_build),
            v_guess=v,
            # Strongly typed: a weak-typed carry would retrace the next call.
            rate=jax.lax.convert_element_type(rate, state.rate.dtype),
            s_guess=s_guess,
        )

    def _move(state, ev, dt, y_new):
        binv = jnp.linalg.inv(_nb.box_matrix(L, state.offset))
        u = state.u + dt * ev.v[:, :3] @ binv.T
        step = ev.gammadot * dt
        return commit(state, u, state.offset + step, state.strain + step, state.time + dt, y_new, ev.v, ev.gammadot,
                      ev.s_guess)

    def direction(p):
        """+1 for forward shear, -1 for reversed shear (negative rate or stress)."""
        return jnp.where((p.stress if stress_control else p.gammadot) < 0, -1.0, 1.0)

    def implicit_evaluation(state, p, dt, geom_all):
        """Solve the implicit step, rejecting it while the solved velocities close a
        pair by more than accept_fraction of its room to the wall.

        The step was sized from the previous step's velocities; when the new ones
        are much faster (a contact network forming or releasing, very weak walls
        at large Gamma) the step is shrunk and solved again (at most
        max_rejections times). Returns (Evaluation, dt, rejections)."""
        if fixed_dt is not None:
            return evaluate(state, p, dt, geom_all), dt, jnp.zeros((), jnp.int32)
        factor = accept_fraction / gap_fraction

        def cond(c):
            _, _, k, ok = c
            return ~ok & (k <= max_rejections)

        def body(c):
            ev, dt_, k, _ = c
            # gap_bound(ev) is the step that uses gap_fraction of the room at ev's velocities.
            dt_ = jnp.where(k == 0, dt_, jnp.minimum(gap_bound(geom_all, ev.v, ev.gammadot, p), 0.5 * dt_))
            ev = evaluate(state, p, dt_, geom_all)
            return ev, dt_, k + 1, dt_ <= factor * gap_bound(geom_all, ev.v, ev.gammadot, p)

        blank = jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(lambda: evaluate(state, p, dt, geom_all)))
        ev, dt, k, _ = jax.lax.while_loop(cond, body, (blank, dt, jnp.zeros((), jnp.int32), jnp.zeros((), bool)))
        return ev, dt, k - 1

    def euler_step(state, p, remaining_strain):
        geom_all = geometry(state)
        rejected = jnp.zeros((), jnp.int32)
        if implicit_contacts:
            g = jnp.maximum(jnp.abs(state.rate), 1e-12)
            dt = jnp.minimum(implicit_time_step(state, p, geom_all), remaining_strain / g)
            # Under stress control the rate found may differ from the estimate:
            # the last step of a chunk may then overshoot strain_end slightly.
            ev, dt, rejected = implicit_evaluation(state, p, dt, geom_all)
        else:
            ev = evaluate(state, p, listed=geom_all)
            dt = time_step(ev, p, geom_all)
            g = jnp.maximum(jnp.abs(ev.gammadot), 1e-12)
            dt = jnp.minimum(dt, remaining_strain / g)
        if has_friction:
            u_t = _cf.contact_velocity(ev.geom, ev.v, ev.gammadot)
            y_new = _nb.to_slots(ev.slots, jnp.where(ev.contacts.closed[:, None], ev.contacts.y + u_t * dt, 0.0), state.y.shape[0])
        else:
            y_new = state.y
        return _move(state, ev, dt, y_new), ev, dt, rejected

    def accumulate(acc, ev, dg):
        """Strain-weighted sums; per-contact means are weighted by the contact count too."""
        n_c = ev.info["n_contacts"].astype(float)
        out = {}
        for key in OBSERVABLES:
            w = dg * n_c if key in PER_CONTACT else dg
            out[key] = acc[key] + ev.obs[key] * w
        out["_w"] = acc["_w"] + dg
        out["_wc"] = acc["_wc"] + dg * n_c
        # Not strain-weighted: any overflowing evaluation makes it positive.
        out["_overflow"] = acc["_overflow"] + ev.info["range_overflow"].astype(dg.dtype)
        out["_direct"] = acc["_direct"] + ev.info["direct_solves"].astype(dg.dtype)
        return out

    def averages(acc):
        w = jnp.where(acc["_w"] > 0, acc["_w"], 1.0)
        wc = jnp.where(acc["_wc"] > 0, acc["_wc"], 1.0)
        return {key: acc[key] / (wc if key in PER_CONTACT else w) for key in OBSERVABLES}

    def zero_acc():
        acc = {k: jnp.zeros(()) for k in OBSERVABLES}
        acc["_w"] = jnp.zeros(())
        acc["_wc"] = jnp.zeros(())
        acc["_overflow"] = jnp.zeros(())
        acc["_direct"] = jnp.zeros(())
        return acc

    def advance_euler(state, p, strain_end):
        sgn = direction(p)

        def cond(c):
            st, k, *_ = c
            return (sgn * (strain_end - st.strain) > 1e-12) & (k < max_steps)

        def body(c):
            st, k, acc, rej, it, res, conv, gmin, fin = c
            st2, ev, dt, n_rej = euler_step(st, p, sgn * (strain_end - st.strain))
            acc = accumulate(acc, ev, jnp.abs(ev.gammadot) * dt)
            ok = jnp.all(jnp.isfinite(st2.u)) & jnp.isfinite(ev.obs["eta"]) & jnp.all(jnp.isfinite(st2.y))
            return (
                st2,
                k + 1,
                acc,
                rej + n_rej,
                jnp.maximum(it, ev.info["iterations"]),
                jnp.maximum(res, ev.info["residual"]),
                conv & ev.info["converged"],
                jnp.minimum(gmin, ev.info["min_gap_over_hr"]),
                fin & ok,
            )

        zi = jnp.zeros((), jnp.int32)
        init = (state, zi, zero_acc(), zi, zi, jnp.zeros(()), jnp.ones((), bool), jnp.asarray(jnp.inf), jnp.ones((), bool))
        st, k, acc, rej, it, res, conv, gmin, fin = jax.lax.while_loop(cond, body, init)
        overflow = (st.nbrs.did_buffer_overflow != 0) | (acc["_overflow"] > 0)
        return st, ChunkStats(averages(acc), k, rej, it, res, conv, gmin, overflow, fin, acc["_direct"].astype(jnp.int32))

    advance_impl = advance_euler
    if scene.integrator == "adaptive":
        from . import integrators as _int

        advance_impl = _int.make_adaptive_advance(
            evaluate=evaluate,
            commit=commit,
            accumulate=accumulate,
            averages=averages,
            zero_acc=zero_acc,
            direction=direction,
            box_length=L,
            has_friction=has_friction,
            chunk_strain=0.25 * skin / (r_cutoff + skin),
            rtol=scene.rtol,
            atol=scene.atol,
            max_steps=max_steps,
        )

    advance = jax.jit(advance_impl)

    def init(u):
        u = jnp.asarray(u, float)
        nbrs = nfns.allocate(u, 0.0)
        p_cap = _nb.pairs(nbrs).shape[1]
        return SimState(
            u=u,
            offset=jnp.zeros(()),
            strain=jnp.zeros(()),
            time=jnp.zeros(()),
            y=jnp.zeros((p_cap, 3)),
            nbrs=nbrs,
            strain_at_build=jnp.zeros(()),
            v_guess=jnp.zeros((n, 6)),
            rate=jnp.asarray(rate0, float),
            # Far field: the isolated-sphere stresslets, the dilute solution.
            s_guess=rate0 * ff.einstein if far_field else jnp.zeros((0, 3, 3)),
        )

    def reallocate(state, growth: float = 1.5):
        """New neighbour buffer (outside jit) at least ``growth`` times the old one:
        an overflow in the middle of a chunk needs more room than the pairs of
        the chunk's start, so re-allocating at the same size would overflow again."""
        old_cap = int(state.nbrs.idx.shape[1])
        nbrs = nfns.allocate(state.u, state.offset, extra_capacity=0)
        short = int(np.ceil(growth * old_cap)) - int(nbrs.idx.shape[1])
        if short > 0:
            nbrs = nfns.allocate(state.u, state.offset, extra_capacity=short)
        y = _nb.remap_pair_data(_nb.pairs(state.nbrs), _nb.pairs(nbrs), state.y, n)
        return dataclasses.replace(state, nbrs=nbrs, y=y, strain_at_build=state.strain)

    return Simulation(scene, radii_np, L, params, init, jax.jit(evaluate), advance, reallocate)
