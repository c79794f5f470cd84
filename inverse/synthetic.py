"""Synthetic flow curves drawn from the closure model (eq. 3.3), measured or as parallel-plate rim values."""
from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np

from jaxsusp.closure import TABLE3, ClosureParams, viscosity_vs_stress
from jaxsusp.friction import FrictionLaw

from .flowcurve import FlowCurves, flow_curves_from_arrays
from .rheometry import parallel_plate_rim_stress

__all__ = ["simulate_flow_curves"]


def _model_flow_curve(phi, stress, sigma_c, law, closure):
    """eta_S of eq. 3.3 at (phi, stress [Pa])."""
    return np.asarray(viscosity_vs_stress(jnp.asarray(phi), jnp.asarray(stress) / sigma_c, law, closure))


def simulate_flow_curves(
    *,
    sigma_c: float,
    law: FrictionLaw,
    phi: Sequence[float],
    stress: Sequence[float],
    eta0: float,
    a1: float,
    closure: ClosureParams = TABLE3,
    noise: float = 0.03,
    seed: int = 0,
    apparent: bool = False,
    with_errors: bool = True,
    particle_radius: float | None = None,
    delta_rho: float | None = None,
    plate_radius: float | None = None,
    gap: float | None = None,
    description: str = "",
) -> FlowCurves:
    """Synthetic flow curves drawn from the closure model (eq. 3.3).

    eta = eta0 eta_S(phi, Sigma_12/Sigma_c) exp(noise N(0, 1)) (multiplicative
    lognormal), at the given stresses for every phi (numpy Generator
    ``default_rng(seed)``, draws in row order).

    With ``apparent=True`` the rows are what a parallel plate would report at
    the given apparent rim stresses sigma_R: gammadot_R solves
    sigma_R(gammadot_R) = 4 int_0^1 tau(gammadot_R s) s^2 ds for the model's
    true flow curve tau(gammadot) (inverse of eq. 4.2), eta_mes =
    sigma_R/gammadot_R, then the same noise.

    Returns:
      FlowCurves (errors = noise x eta when ``with_errors``).
    """
    phi_arr = np.asarray(phi, dtype=float)
    stress_arr = np.asarray(stress, dtype=float)
    rng = np.random.default_rng(seed)
    rows_phi, rows_stress, rows_eta = [], [], []
    for p in phi_arr:
        if not apparent:
            eta = eta0 * _model_flow_curve(p, stress_arr, sigma_c, law, closure)
        else:
            # True flow curve on a dense log grid: (gammadot, tau) parametrised by tau.
            tau = np.logspace(np.log10(stress_arr.min()) - 7, np.log10(stress_arr.max()) + 1, 3000)
            eta_true = eta0 * _model_flow_curve(p, tau, sigma_c, law, closure)
            log_gd, log_tau = np.log(tau / eta_true), np.log(tau)
            if np.any(np.diff(log_gd) <= 0):
                raise ValueError(f"model flow curve at phi = {p} is not monotone; no parallel-plate inverse")
            lo_gd, lo_tau = log_gd[0], log_tau[0]

            def stress_of_rate(g):
                lg = jnp.log(g)
                # Below the table: Newtonian low-stress plateau (tau proportional to gammadot).
                inside = jnp.interp(lg, jnp.asarray(log_gd), jnp.asarray(log_tau))
                return jnp.exp(jnp.where(lg < lo_gd, lo_tau + (lg - lo_gd), inside))

            gd_grid = np.exp(np.linspace(log_gd[0] + 8, log_gd[-1] - 0.5, 1500))
            sigma_r = np.asarray(parallel_plate_rim_stress(jnp.asarray(gd_grid), stress_of_rate, 96))
            if np.any(np.diff(sigma_r) <= 0) or sigma_r[0] > stress_arr.min() or sigma_r[-1] < stress_arr.max():
                raise ValueError("apparent-stress table does not cover the requested stresses monotonically")
            gd_r = np.exp(np.interp(np.log(stress_arr), np.log(sigma_r), np.log(gd_grid)))
            eta = stress_arr / gd_r
        eta = eta * np.exp(noise * rng.standard_normal(stress_arr.size))
        rows_phi.append(np.full(stress_arr.size, p))
        rows_stress.append(stress_arr)
        rows_eta.append(eta)
    phi_rows = np.concatenate(rows_phi)
    stress_rows = np.concatenate(rows_stress)
    eta_rows = np.concatenate(rows_eta)
    return flow_curves_from_arrays(
        phi_rows, stress_rows, eta_rows, eta0=eta0, a1=a1,
        viscosity_err=noise * eta_rows if (with_errors and noise > 0) else None,
        apparent=np.full(phi_rows.size, apparent),
        particle_radius=particle_radius, delta_rho=delta_rho,
        plate_radius=plate_radius, gap=gap,
        source="<simulated>", description=description,
        min_points_per_phi=1,
    )

