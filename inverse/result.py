"""Result of the closure fit of flow curves: values, Laplace errors, JSON and a summary."""
from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxsusp.closure import ClosureParams
from jaxsusp.contact import asperity_radius as contact_asperity_radius
from jaxsusp.friction import FrictionLaw

from .jsonio import json_array, json_number
from .prior import CLOSURE_FIELDS, ClosurePrior
from .problem import FlowCurveProblem

if TYPE_CHECKING:
    from .jamming import JammingTable

__all__ = ["FitResult"]

#: How the summary names the physical parameters of ``identifiability["identified"]``.
_DISPLAY = {"sigma_c": "Sigma_c", "Lc": "Lc", "sigma_c_times_stress_scale": "Sigma_c x stress_scale"}


@jax.jit
def _friction_and_jacobian(problem: FlowCurveProblem, theta, fn, lc_factor):
    """mu(Fn) = law.mu(Fn, Lc = lc_factor Sigma_c) at loads fn [N] and d mu/d theta."""
    def mu_of(t):
        log_sigma_c, law, _ = problem.unpack(t)
        return law.mu(fn, lc_factor * jnp.exp(log_sigma_c))

    return mu_of(theta), jax.jacfwd(mu_of)(theta)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """Result of :func:`fit_flow_curves` (SI units; errors are one sigma).

    Attributes:
      law_kind: "brizmer" or "monotone".
      sigma_c, sigma_c_err: critical stress Sigma_c [Pa] (err inf when not
        identified; 0 when held fixed).
      sigma_c_fixed: Sigma_c was held fixed (law="monotone" or a given value).
      critical_load, critical_load_err: Lc = 6 pi a1^2 Sigma_c [N] (eq. 3.5).
      sigma_c_times_stress_scale, ..._err: the identified product [Pa].
      mu_law: dict describing the fitted law with errors (see :meth:`to_dict`).
      closure: closure constants used (fitted ones included).
      closure_err: {field: error} of the freed closure fields.
      parameter_names: names of the fitted coordinates theta.
      theta, covariance: optimum (p,) and its covariance (p, p) in theta.
      correlation: (p, p) correlation matrix (the same for the physical
        parameters to first order: each is a monotone map of one theta).
      chi2, n_points, n_parameters: chi2 = sum of squared weighted residuals
        (data rows and, with a closure prior, its rows; dof counts both).
      closure_prior: the :class:`ClosurePrior` used (None without); chi2_prior
        its rows' share of chi2 (a value well above F says the data pull the
        constants away from the simulations' values).
      error_model: how sigma(ln eta) was obtained.
      errors_given: True if the data carried errors.
      identifiability: dict: note, singular flag, eigenvalues, null directions.
      converged: optimiser converged (Newton decrement and gradient small).
      problem: the FlowCurveProblem (for predictions).
      eta0, a1: metadata used [Pa s], [m].
      goodness_of_fit: the verdict of :func:`inverse.fit.goodness_of_fit`
        (chi2, dof, p_value, threshold, verdict "accepted"/"rejected", reasons,
        message, error_rescaling); empty for a result built by hand.
      warnings: fitted values at the edge of what the data constrain, or
        unphysical (also in the JSON and the summary).
      identifiability["identified"]: per physical parameter "identified",
        "not identified" or "fixed": what every line of the summary follows.
    """

    law_kind: str
    sigma_c: float
    sigma_c_err: float
    sigma_c_fixed: bool
    critical_load: float
    critical_load_err: float
    sigma_c_times_stress_scale: float
    sigma_c_times_stress_scale_err: float
    mu_law: dict
    closure: ClosureParams
    closure_err: dict
    parameter_names: tuple[str, ...]
    theta: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    chi2: float
    n_points: int
    n_parameters: int
    error_model: str
    errors_given: bool
    identifiability: dict
    converged: bool
    gradient_norm: float
    problem: FlowCurveProblem
    eta0: float
    a1: float
    source: str = ""
    closure_prior: ClosurePrior | None = None
    chi2_prior: float = 0.0
    goodness_of_fit: dict = dataclasses.field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def rejected(self) -> bool:
        """The goodness-of-fit test rejected the fit (the model does not describe the data)."""
        return self.goodness_of_fit.get("verdict") == "rejected"

    def status(self, name: str) -> str:
        """"identified", "not identified" or "fixed" for a physical parameter (sigma_c, Lc,
        mu_inf, exponent, sigma_c_times_stress_scale, a freed closure field); from
        ``identifiability["identified"]`` (errors decide where that is missing)."""
        ident = self.identifiability.get("identified", {})
        if name in ident:
            return ident[name]
        return "identified"

    def all_warnings(self, per_stress: "JammingTable | None" = None) -> list[str]:
        """This fit's warnings and those of a per-stress table."""
        out = list(self.warnings)
        if per_stress is not None:
            out += [f"per-stress table: {w}" for w in getattr(per_stress, "warnings", ())]
        return out

    @property
    def n_prior(self) -> int:
        """Residual rows of the closure prior (one per field)."""
        return 0 if self.closure_prior is None else len(self.closure_prior.fields)

    @property
    def dof(self) -> int:
        return self.n_points + self.n_prior - self.n_parameters

    @property
    def reduced_chi2(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else math.nan

    @property
    def law(self) -> FrictionLaw:
        """The fitted law of Fn/Lc."""
        return self.problem.unpack(jnp.asarray(self.theta))[1]

    def predict(self, phi, stress) -> np.ndarray:
        """Model relative viscosity eta_S at ``phi`` and shear stress ``stress`` [Pa] (eq. 3.3)."""
        phi, stress = np.broadcast_arrays(np.asarray(phi, float), np.asarray(stress, float))
        return np.exp(np.asarray(self.problem.log_model(jnp.asarray(self.theta), phi, stress)))

    def friction(self, fn) -> tuple[np.ndarray, np.ndarray]:
        """Fitted mu at normal loads ``fn`` [N] and its propagated one-sigma error.

        mu(Fn) = law.mu(Fn, Lc) with Lc = 6 pi a1^2 Sigma_c; errors from
        cov(theta) by linearisation (inf where a direction is not identified).
        """
        fn = jnp.asarray(np.asarray(fn, float))
        mu, jac = (np.asarray(a) for a in _friction_and_jacobian(
            self.problem, jnp.asarray(self.theta), fn, 6.0 * math.pi * self.a1**2))
        var = np.einsum("ni,ij,nj->n", jac, self.covariance, jac)
        if self.identifiability.get("singular"):
            touched = [self.parameter_names.index(n) for n in self.identifiability["unidentified"]]
            if touched and np.any(np.abs(jac[:, touched]) > 0):
                var = np.where(np.any(np.abs(jac[:, touched]) > 0, axis=1), np.inf, var)
        return mu, np.sqrt(var)

    def asperity_radius(self, E: float, Y0: float, nu: float) -> tuple[float, float]:
        """Asperity radius hr [m] that gives the fitted Lc, and its one-sigma error.

        Eq. 2.4 inverted (:func:`jaxsusp.contact.asperity_radius`; section 5:
        Lc = 46 nN with E = 3 GPa, Y0 = 60 MPa, nu = 0.4 gives 156 nm). Since
        Lc is proportional to hr^2, sigma_hr/hr = sigma_Lc/(2 Lc).

        Args:
          E: Young modulus [Pa]; Y0: yield stress [Pa]; nu: Poisson ratio.
        """
        hr = float(contact_asperity_radius(self.critical_load, E, Y0, nu))
        return hr, hr * 0.5 * self.critical_load_err / self.critical_load

    def to_dict(self, per_stress: "JammingTable | None" = None, extra: dict | None = None) -> dict:
        """JSON-ready dict; inf/nan become null."""
        names = list(self.parameter_names)
        out = {
            "source": self.source,
            "law": self.law_kind,
            "sigma_c_Pa": json_number(self.sigma_c),
            "sigma_c_err_Pa": json_number(self.sigma_c_err),
            "sigma_c_fixed": self.sigma_c_fixed,
            "Lc_N": json_number(self.critical_load),
            "Lc_err_N": json_number(self.critical_load_err),
            "sigma_c_log_err": json_number(self.sigma_c_err / self.sigma_c),
            "Lc_log_err": json_number(self.critical_load_err / self.critical_load),
            "a1_m": self.a1,
            "eta0_Pa_s": self.eta0,
            "sigma_c_times_stress_scale_Pa": json_number(self.sigma_c_times_stress_scale),
            "sigma_c_times_stress_scale_err_Pa": json_number(self.sigma_c_times_stress_scale_err),
            "mu_law": self.mu_law,
            "closure": {f: float(getattr(self.closure, f)) for f in CLOSURE_FIELDS},
            "closure_free": {k: {"value": float(getattr(self.closure, k)), "err": json_number(v)}
                             for k, v in self.closure_err.items()},
            "parameters": names,
            "theta": json_array(self.theta),
            "correlations": {"names": names, "matrix": json_array(self.correlation)},
            "chi2": json_number(self.chi2),
            "n_points": self.n_points,
            "n_parameters": self.n_parameters,
            "dof": self.dof,
            "reduced_chi2": json_number(self.reduced_chi2),
            "error_model": self.error_model,
            "identifiability": self.identifiability,
            "converged": self.converged,
            "gradient_norm": json_number(self.gradient_norm),
            "goodness_of_fit": self.goodness_of_fit,
            "warnings": self.all_warnings(per_stress),
        }
        if self.closure_prior is not None:
            out["closure_prior"] = self.closure_prior.to_dict()
            out["closure_prior"]["chi2"] = json_number(self.chi2_prior)
        if per_stress is not None:
            out["per_stress"] = per_stress.to_dict()
        if extra:
            out.update(extra)
        return out

    def to_json(self, path: str | os.PathLike | None = None, per_stress: "JammingTable | None" = None,
                extra: dict | None = None) -> str:
        """The result as JSON text (also written to ``path`` if given)."""
        text = json.dumps(self.to_dict(per_stress, extra), indent=2, allow_nan=False)
        if path is not None:
            with open(os.fspath(path), "w") as fh:
                fh.write(text + "\n")
        return text

    def summary(self) -> str:
        """A short human-readable table: the verdict, values, identifiability, warnings."""
        def pm(v, e, status="identified", fmt="{:.4g}"):
            if status == "not identified":
                return f"{fmt.format(v)} +- (NOT IDENTIFIED)"
            if e is None or not math.isfinite(e):
                return f"{fmt.format(v)} +- inf"
            return f"{fmt.format(v)} +- {fmt.format(e)}"

        def factor(v, e):
            w = e / v if v > 0 else math.nan
            if not (math.isfinite(w) and w > 0.2):
                return ""
            return f" (a factor {math.exp(w):.3g} at one sigma)" if w < 700 else f" (a factor e^{w:.3g} at one sigma)"

        def err(v):
            return v if v is not None else math.inf

        def val(v):
            return v if v is not None else math.nan

        gof = self.goodness_of_fit
        lines = [f"closure fit ({self.law_kind} law) of {self.source or 'flow curves'}"]
        if self.rejected:
            lines.append(f"  {gof['message']}")
        sc_status = self.status("sigma_c")
        fixed = " (held fixed)" if self.sigma_c_fixed else ""
        lines.append(f"  Sigma_c          {pm(self.sigma_c, self.sigma_c_err, sc_status)} Pa{fixed}"
                     f"{factor(self.sigma_c, self.sigma_c_err)}")
        lines.append(f"  Lc = 6pi a1^2 Sc {pm(self.critical_load * 1e9, self.critical_load_err * 1e9, self.status('Lc'))} nN"
                     f"  (a1 = {self.a1 * 1e6:g} um){factor(self.critical_load, self.critical_load_err)}")
        m = self.mu_law
        if self.law_kind == "brizmer":
            lines.append(f"  mu_inf           {pm(val(m['mu_inf']), err(m['mu_inf_err']), self.status('mu_inf'))}")
            lines.append(f"  exponent         {pm(val(m['exponent']), err(m['exponent_err']), self.status('exponent'))}")
        else:
            knots = self.identifiability.get("identified", {}).get("mu_knots", [None] * len(m["fn_N"]))
            for f, mu, e, st in zip(m["fn_N"], m["mu"], m["mu_err"], knots):
                st = st or ("identified" if e is not None else "not identified")
                lines.append(f"  mu(Fn = {f:.3g} N) {pm(mu, err(e), st)}")
        for k, v in self.closure_err.items():
            lines.append(f"  {k:<16} {pm(float(getattr(self.closure, k)), v, self.status(k))}")
        if self.closure_prior is not None:
            lines.append(f"  {self.closure_prior.summary()}; its chi2 share {self.chi2_prior:.3g}")
        prod_status = self.status("sigma_c_times_stress_scale")
        lines.append(f"  Sigma_c x stress_scale = "
                     f"{pm(self.sigma_c_times_stress_scale, self.sigma_c_times_stress_scale_err, prod_status)} Pa"
                     + ("" if prod_status == "not identified" else f" ({prod_status})"))
        resc = gof.get("error_rescaling", {})
        if self.errors_given:
            how = "errors given"
        elif "scatter_sigma_ln_eta" in gof:
            how = (f"errors estimated: sigma(ln eta) = {gof['scatter_sigma_ln_eta']:.3g} from the scatter along "
                   "each curve")
        else:
            how = f"errors {self.error_model.split(':')[0]}"
        lines.append(f"  chi2 = {self.chi2:.4g} for {self.n_points} points, {self.n_parameters} parameters "
                     f"(reduced {self.reduced_chi2:.3g}); {how}")
        if resc.get("applied"):
            lines.append(f"  parameter errors RESCALED by sqrt(chi2/dof) = {resc['error_factor']:.3g} "
                         "(estimated errors); the verdict is judged against the scatter, before rescaling")
        if gof:
            lines.append(f"  goodness of fit: {gof['message']}" if not self.rejected else
                         f"  goodness of fit: REJECTED (p < {gof['threshold']:g}; see goodness_of_fit in the JSON)")
        not_id = [_DISPLAY.get(k, k) for k, v in self.identifiability.get("identified", {}).items()
                  if v == "not identified" and k != "mu_knots"]
        if not self.identifiability.get("identified"):
            not_id = list(self.identifiability.get("unidentified", ()))
        knots = self.identifiability.get("identified", {}).get("mu_knots", [])
        if any(k == "not identified" for k in knots):
            not_id.append(f"mu at {sum(k == 'not identified' for k in knots)} of {len(knots)} knots")
        if not_id:
            coords = ", ".join(self.identifiability.get("unidentified", ()))
            lines.append(f"  NOT IDENTIFIED: {', '.join(not_id)}"
                         + (f" (coordinates {coords}; J^T W J singular; see identifiability)" if coords else ""))
        for w in self.warnings:
            lines.append(f"  WARNING: {w}")
        return "\n".join(lines)
