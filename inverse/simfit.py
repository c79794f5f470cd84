"""Simulation-based fit: Lc, delta_c/hr and the closure's constants from short simulations.

The closure (eqs. 3.1-3.5, :mod:`jaxsusp.closure`) gives the *shape* of the
flow curve; what it cannot see (the critical load Lc, i.e. Sigma_c, separately
from its 1.69; the contact stiffness delta_c/hr; the 1.69 and Table 3
themselves) has to come from simulations. Long runs are chaotic: a tangent
(or adjoint) carried over many strain units grows like exp(lambda gamma) and
the derivative of a long-time average is useless. So the simulation path
differentiates *short windows* in forward mode (this module gathers its
public names; each step lives in its own module):

1. :func:`presheared_ensemble` (:mod:`inverse.ensemble`): M members (different packing seeds) sheared at
   reference parameters to a common strain, so that each starts in a sheared
   microstructure. The members are the common random numbers of every later
   evaluation: all parameter values (the +/- of a finite difference, every
   iterate of a fit) are evaluated from the *same* M states.
2. :func:`window_response` (:mod:`inverse.window`): every member is advanced over a short strain
   window at fixed step (``scene.dt``): ``relax`` strain (not averaged; lets
   the stiff contact mode, relaxation strain ~1e-2 Gamma, adjust to new
   parameters) then ``window`` strain whose strain-weighted averages
   (eta, mu_mean, ...; :data:`jaxsusp.simulate.OBSERVABLES`) are the outputs.
   Their derivatives with respect to log Lc, log delta_c (and log Sigma_12
   under stress control) come from ``jax.jvp`` through ``sim.advance``, one
   tangent per parameter (no reverse-mode tape). Under stress control the
   carried shear rate of the start state is rescaled by Sigma/Sigma_ref, so
   that the discrete window keeps the similarity eta_S(Sigma, Lc) =
   eta_S(k Sigma, k Lc) of the dynamics exactly (tested). The ensemble mean is the
   *simulation surrogate* of the flow curve at that point, with the standard
   error of the mean, std/sqrt(M), for values and Jacobian.
3. :func:`finite_difference_check` (:mod:`inverse.window`): every such Jacobian against central
   differences with common random numbers (same member states for +h and -h).
4. :func:`calibrate_closure` (:mod:`inverse.calibration`; the points from
   :func:`flow_curve_surrogate`, :mod:`inverse.surrogate`): least squares of the closure (stress_scale = the
   1.69 and/or Table 3 fields, log-transformed) against surrogate points in
   (phi, reduced stress or reduced rate), weighted by the ensemble errors.
   ``ClosureCalibration.prior()`` hands the result, with its covariance, to
   the rheometer fit (:class:`inverse.ClosurePrior`): the closure fits the
   shape of the measured flow curves, the simulations supply the 1.69 that
   turns the identified Sigma_c x 1.69 into Sigma_c and Lc, with its error.
5. :func:`fit_contact_parameters` (:mod:`inverse.contact_fit`): Gauss-Newton (Levenberg-Marquardt damped)
   on ln(observable) at the surrogate points against target values, with the
   forward-mode Jacobian; errors from (J^T W J)^-1; a quantitative
   identifiability statement per parameter from the sensitivities
   d ln eta / d ln p and their ensemble errors.
6. :func:`rheometer_targets` (:mod:`inverse.targets`): measured flow-curve points (SI units) as
   stress-controlled targets, the scenes to simulate them in, and the fitted
   lc_ratio back in SI: Sigma_c = lc_ratio x Sigma_c,ref [Pa], Lc [N].

What a short window measures (stated, not hidden): the window average at
parameters p from states pre-sheared at p0 is the response of a p0
microstructure to p over ``relax + window`` strain. Its derivative contains
the fast response (contact forces, friction, the stiff contact mode) but not
the slow rearrangement of the microstructure, which takes strains of order
one. Two ways of using it:

* ``reshear_strain = 0`` (sample-average approximation): the fit minimises the
  misfit of this window protocol from fixed states; it is deterministic and
  recovers parameters exactly when the target was produced by the same
  protocol (the round-trip test), and its Jacobian is checked by finite
  differences.
* ``reshear_strain > 0``: before each iteration the members are sheared on at
  the current parameters, so that at convergence the window starts from the
  steady microstructure of the fitted parameters: the fixed point is the
  steady-state match, while the short-window Jacobian (which underestimates
  the slow part of the response) only sets the step and the error bars.

The fixed step is the user's choice and is not bounded by the gaps: a step
that is fine for most states can overrun the contact wall (0.8 hr) in a rare
near-wall event, which then shows as a SimulationFailure naming the member
(measured: dt = 1e-3 failed in one of 16 N = 40 members at Gamma = 1 after a
0.5 pre-shear, 5e-4 held; the pre-shear itself can use the automatic step,
``preshear_step="auto"``).

Units: simulator units (a1 = 1, eta0 = 1; rate control Lc = 6 pi/Gamma, stress
control Lc = 6 pi with the imposed stress = Sigma_12/Sigma_c). Parameters are
fitted as theta = ln(p/p_ref) relative to each ensemble's reference Params:
``lc_ratio = exp(theta_lc)`` multiplies every point's Lc (so under stress
control Sigma_c = lc_ratio x Sigma_c,ref, under rate control every Gamma is
divided by lc_ratio), ``exp(theta_delta_c)`` multiplies delta_c/hr.
"""
from __future__ import annotations

from .calibration import ClosureCalibration, calibrate_closure
from .contact_fit import ContactFit, fit_contact_parameters
from .ensemble import Ensemble, SimulationFailure, presheared_ensemble, scene_params
from .surrogate import Surrogate, flow_curve_surrogate
from .targets import RheometerTargets, rheometer_targets
from .window import (
    FIT_WRT,
    WRT_NAMES,
    GradientCheck,
    WindowResponse,
    finite_difference_check,
    params_at,
    window_response,
)
# For tests that inspect the compilation cache and the ensemble error.
from .window import ensemble_stderr as _stderr  # noqa: F401
from .window import tangent_advance as _tangent_advance  # noqa: F401

__all__ = [
    "FIT_WRT",
    "WRT_NAMES",
    "ClosureCalibration",
    "ContactFit",
    "Ensemble",
    "GradientCheck",
    "RheometerTargets",
    "Surrogate",
    "WindowResponse",
    "calibrate_closure",
    "finite_difference_check",
    "fit_contact_parameters",
    "flow_curve_surrogate",
    "params_at",
    "presheared_ensemble",
    "rheometer_targets",
    "scene_params",
    "SimulationFailure",
    "window_response",
]
