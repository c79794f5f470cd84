"""Rheometer targets: measured flow-curve points (SI units) as stress-controlled simulation targets.

A fitted lc_ratio maps back to SI: Sigma_c = lc_ratio x Sigma_c,ref [Pa] and
Lc = 6 pi a1^2 Sigma_c [N] (eq. 3.5).
"""
from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Sequence

import numpy as np

from jaxsusp.scene import Scene

from .checks import positive_finite
from .errors import log_errors
from .flowcurve import FlowCurves

if TYPE_CHECKING:
    from .contact_fit import ContactFit

__all__ = ["RheometerTargets", "rheometer_targets"]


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
    sigma_c_ref = positive_finite("sigma_c_ref", sigma_c_ref)
    points = list(points)
    if not points:
        raise ValueError("points: give at least one (phi, stress_Pa) pair")
    sigma_log, _, _ = log_errors(curves)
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
