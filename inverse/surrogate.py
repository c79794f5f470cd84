"""Simulation surrogate of the flow curve: window responses of several ensembles as flow-curve points."""
from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np

from jaxsusp.simulate import Params

from .ensemble import Ensemble, check_ensembles
from .window import check_observables, resolve_params, window_response

__all__ = ["Surrogate", "flow_curve_surrogate"]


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
    ensembles = check_ensembles(ensembles)
    if params is not None and len(params) != len(ensembles):
        raise ValueError(f"params: {len(params)} given for {len(ensembles)} ensembles")
    observables = check_observables(observables)
    obs_all = tuple(dict.fromkeys(observables + ("reduced_shear_rate", "reduced_stress")))
    responses, gam, sig, budget, wall = [], [], [], 0.0, 0.0
    for i, ens in enumerate(ensembles):
        p = resolve_params(ens, None if params is None else params[i])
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
