"""inverse: infer the interparticle friction law from rheometer flow curves.

Closure path (section 5 of Lobry et al. 2019): read and validate flow curves,
correct parallel-plate rim values (Mooney-Rabinowitsch, eq. 4.2), flag
settling (Shields number, eq. 4.1), fit Sigma_c and the friction law mu(Fn)
through the viscosity closure (eqs. 3.1-3.5) with Laplace uncertainties, and
extract alpha0(Sigma), phi_m(Sigma), mu_eff(Fn) per stress (figures 12, 13, 17).
Closure constants measured by simulations enter that fit as a prior with their
errors (:class:`ClosurePrior`), which is how Sigma_c and Lc get an error bar
that includes the simulations' error of the 1.69.

Simulation path (gathered in :mod:`inverse.simfit`): ensembles of pre-sheared
states, forward-mode derivatives of short windows (checked against finite
differences with common random numbers), the closure's own constants (the
1.69, Table 3) calibrated against simulation points, and Lc, delta_c/hr fitted
to targets. Its names are imported lazily (they pull in the simulator and
jax-md, which the closure path does not need).

Modules, one concept each:

* closure path: :mod:`~inverse.flowcurve` (flow-curve data, CSV),
  :mod:`~inverse.errors` (error model of ln eta), :mod:`~inverse.rheometry`
  (parallel plate, settling), :mod:`~inverse.prior` (closure prior),
  :mod:`~inverse.problem` (the closure model as a least-squares problem),
  :mod:`~inverse.fit` (the fit), :mod:`~inverse.result` (its result),
  :mod:`~inverse.jamming` (per-stress eq. 3.1), :mod:`~inverse.synthetic`
  (synthetic flow curves), :mod:`~inverse.report` (figures),
  :mod:`~inverse.jsonio` (JSON numbers);
* simulation path: :mod:`~inverse.ensemble`, :mod:`~inverse.window`,
  :mod:`~inverse.surrogate`, :mod:`~inverse.targets`,
  :mod:`~inverse.calibration`, :mod:`~inverse.contact_fit`.

The least-squares core they share (Levenberg-Marquardt, Laplace errors) is
:mod:`jaxsusp.least_squares`.
"""
from .errors import estimate_log_scatter as estimate_log_scatter
from .fit import fit_flow_curves as fit_flow_curves
from .jamming import (
    JammingTable as JammingTable,
    per_stress_jamming as per_stress_jamming,
)
from .problem import (
    IDENTIFIABILITY_NOTE as IDENTIFIABILITY_NOTE,
    FlowCurveProblem as FlowCurveProblem,
    build_problem as build_problem,
)
from .result import FitResult as FitResult
from .synthetic import simulate_flow_curves as simulate_flow_curves
from .flowcurve import (
    FlowCurves as FlowCurves,
    flow_curves_from_arrays as flow_curves_from_arrays,
    read_flow_curves as read_flow_curves,
    write_flow_curves as write_flow_curves,
)
from .prior import (
    CLOSURE_FIELDS as CLOSURE_FIELDS,
    ClosurePrior as ClosurePrior,
    read_closure_prior as read_closure_prior,
)
from .rheometry import (
    correct_rim_values as correct_rim_values,
    log_slope as log_slope,
    mooney_rabinowitsch as mooney_rabinowitsch,
    parallel_plate_rim_stress as parallel_plate_rim_stress,
    settling_flags as settling_flags,
    shields_number as shields_number,
)

# Simulation-path names, imported lazily: name -> module.
_LAZY = {
    "ClosureCalibration": "calibration",
    "calibrate_closure": "calibration",
    "ContactFit": "contact_fit",
    "fit_contact_parameters": "contact_fit",
    "Ensemble": "ensemble",
    "SimulationFailure": "ensemble",
    "presheared_ensemble": "ensemble",
    "scene_params": "ensemble",
    "Surrogate": "surrogate",
    "flow_curve_surrogate": "surrogate",
    "RheometerTargets": "targets",
    "rheometer_targets": "targets",
    "GradientCheck": "window",
    "WindowResponse": "window",
    "finite_difference_check": "window",
    "params_at": "window",
    "window_response": "window",
}
_SIMFIT = tuple(sorted(_LAZY))


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'inverse' has no attribute {name!r}")


__all__ = [
    "CLOSURE_FIELDS",
    "ClosurePrior",
    "IDENTIFIABILITY_NOTE",
    "FitResult",
    "FlowCurveProblem",
    "FlowCurves",
    "JammingTable",
    "build_problem",
    "correct_rim_values",
    "estimate_log_scatter",
    "fit_flow_curves",
    "flow_curves_from_arrays",
    "log_slope",
    "mooney_rabinowitsch",
    "parallel_plate_rim_stress",
    "per_stress_jamming",
    "read_closure_prior",
    "read_flow_curves",
    "settling_flags",
    "shields_number",
    "simulate_flow_curves",
    "write_flow_curves",
    *_SIMFIT,
]
