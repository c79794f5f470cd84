"""State types of a simulation, as immutable pytrees (N particles, P pair slots).

- :class:`Params`: the traced physical values (differentiable);
- :class:`SimState`: the state carried from step to step;
- :class:`Evaluation`: what one velocity solve gives;
- :class:`ChunkStats`: averages and diagnostics of one ``advance`` call;
- :data:`OBSERVABLES`, :data:`PER_CONTACT`: the per-step observables.

Which terms exist is decided by the scene's structure at trace time
(:class:`jaxsusp.scene.Structure`); these types only carry values.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax

__all__ = ["Params", "SimState", "Evaluation", "ChunkStats", "OBSERVABLES", "PER_CONTACT"]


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
    dv_dt: (N, 6) change of the velocity solution per time unit over the last
       step; the implicit step extrapolates its warm start with it (0 until
       two solutions exist).
    dt_last: () length of the last step (time units T; 0 before the first):
       the extrapolation reaches no further than it.
    rate: () shear rate of the last step (the next implicit step's bound uses it).
    s_guess: (N, 3, 3) FCM stresslets of the last far-field solve (warm start
       of its GMRES); (0, 3, 3) in scenes without the far field.
    dt_next: () the next implicit step proposed by the error control
       (time units T; inf where there is none: other step rules, first step).
    """

    u: jax.Array
    offset: jax.Array
    strain: jax.Array
    time: jax.Array
    y: jax.Array
    nbrs: object
    strain_at_build: jax.Array
    v_guess: jax.Array
    dv_dt: jax.Array
    dt_last: jax.Array
    rate: jax.Array
    s_guess: jax.Array
    dt_next: jax.Array


jax.tree_util.register_dataclass(
    SimState,
    data_fields=["u", "offset", "strain", "time", "y", "nbrs", "strain_at_build", "v_guess", "dv_dt", "dt_last", "rate",
                 "s_guess", "dt_next"],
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
    controller's rejections); max_iterations, total_iterations: the largest
    and the summed iteration count of the accepted steps' velocity solves
    (mean per step = total_iterations / steps); direct_solves: velocity solves that fell back to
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
    total_iterations: jax.Array
