"""The closure's constants from a simulation campaign (``jaxsusp calibrate DIR``).

Reads a campaign directory written by ``jaxsusp sweep`` (its point table,
rebuilt from the run files: :func:`jaxsusp.sweep.load_directory`) and fits:

* **Constant-mu points** (the paper's figure 6 and Table 3):
  eq. 3.1, eta_S = alpha0 / (1 - phi/phi_m)^2, over phi at each mu
  (phi_m(mu), alpha0(mu) with Laplace errors, the per-level fit of
  :mod:`inverse.jamming`), and, with more than six points over at least three
  mu, the six Table 3 constants of eqs. 3.1-3.2 together
  (:func:`jaxsusp.closure.fit_closure`).
* **Brizmer points** (rate or stress control): the stress scale (the paper's
  1.69, eqs. 3.4-3.5) from eta against eq. 3.3
  (:func:`inverse.calibration.calibrate_closure`), with the Table 3 constants
  fitted from the same campaign when it has them (the model the stress scale
  belongs to), else the paper's.

Points are weighted by their campaign errors (the larger of the members' and
the block averages' error). :func:`campaign_prior` turns the result into the
:class:`inverse.ClosurePrior` that ``jaxsusp fit --closure-prior`` reads.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxsusp.closure import FIT_NAMES, TABLE3, ClosureParams, alpha0, fit_closure, phi_m

from .prior import ClosurePrior

__all__ = ["CampaignCalibration", "calibrate_campaign", "campaign_prior"]


@dataclasses.dataclass(frozen=True)
class CampaignCalibration:
    """What :func:`calibrate_campaign` fitted (fields None where the campaign has no such points).

    per_mu: list of dicts (mu, n_phi, phi_m, phi_m_err, alpha0, alpha0_err, chi2,
      and the paper's Table 3 phi_m(mu), alpha0(mu)); table3: the fitted
      ClosureParams, table3_err (ClosureParams of errors), table3_cov (6, 6 in
      FIT_NAMES order), table3_chi2/dof; stress_scale, stress_scale_err
      (chi2-scaled), stress_scale_fit (the ClosureCalibration), closure_used
      ("campaign" or "paper": the Table 3 the stress scale was fitted with);
      points: the point rows used; notes: what was left out and why.
    """

    per_mu: list
    table3: ClosureParams | None
    table3_err: ClosureParams | None
    table3_cov: np.ndarray | None
    table3_chi2: float
    table3_dof: int
    stress_scale: float | None
    stress_scale_err: float | None
    stress_scale_fit: object
    closure_used: str
    points: list
    notes: tuple

    def summary(self) -> str:
        lines = []
        if self.per_mu:
            lines += ["eq. 3.1 over phi at each mu (this campaign vs the paper's Table 3):",
                      f"{'mu':>8}{'n_phi':>6}{'phi_m':>10}{'err':>8}{'paper':>8}{'alpha0':>9}{'err':>8}{'paper':>8}"
                      f"{'chi2':>7}"]
            for r in self.per_mu:
                lines.append(f"{r['mu']:>8.3g}{r['n_phi']:>6d}{r['phi_m']:>10.4f}{r['phi_m_err']:>8.4f}"
                             f"{r['paper_phi_m']:>8.3f}{r['alpha0']:>9.3f}{r['alpha0_err']:>8.3f}"
                             f"{r['paper_alpha0']:>8.3f}{r['chi2']:>7.2f}")
        if self.table3 is not None:
            lines.append(f"Table 3 (eqs. 3.1-3.2, chi2 {self.table3_chi2:.3g} / {self.table3_dof} dof):")
            for name in FIT_NAMES:
                lines.append(f"  {name:<10} {getattr(self.table3, name):.4g} +- {getattr(self.table3_err, name):.2g}"
                             f"   (paper {getattr(TABLE3, name):.4g})")
        if self.stress_scale is not None:
            lines.append(f"stress scale (eq. 3.5; paper 1.69): {self.stress_scale:.4g} +- {self.stress_scale_err:.2g} "
                         f"(chi2-scaled; Table 3 from {self.closure_used})")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)


def _usable(points):
    ok = []
    for p in points:
        if p["members_done"] >= 1 and math.isfinite(p["eta"]) and p["eta"] > 0 and math.isfinite(p["eta_err"]) \
                and p["eta_err"] > 0:
            ok.append(p)
    return ok


def calibrate_campaign(points: list[dict]) -> CampaignCalibration:
    """Fit the closure's constants to a campaign's point rows (module docstring).

    Raises ValueError when no point can be used (none finished, or without an error).
    """
    from jaxsusp.friction import brizmer_law

    from .calibration import calibrate_closure
    from .jamming import _fit_levels
    from .surrogate import Surrogate

    notes = []
    used = _usable(points)
    skipped = len(points) - len(used)
    if skipped:
        notes.append(f"{skipped} point(s) left out: not finished, or without a finite error")
    if not used:
        raise ValueError("no finished point with a finite eta and error in this campaign: nothing to calibrate "
                         "(run `jaxsusp sweep` to the end first)")
    far = {p["far_field"] for p in used}
    if len(far) > 1:
        notes.append("the campaign mixes far-field and near-field points: they are fitted together")
    const = [p for p in used if p["law"].startswith("constant")]
    briz = [p for p in used if p["law"].startswith("brizmer")]

    per_mu = []
    if const:
        mus = sorted({p["mu"] for p in const})
        phis = np.asarray(sorted({p["phi"] for p in const}))
        log_eta = np.zeros((len(mus), phis.size))
        sigma = np.ones_like(log_eta)
        valid = np.zeros_like(log_eta, bool)
        for p in const:
            i, j = mus.index(p["mu"]), int(np.searchsorted(phis, p["phi"]))
            log_eta[i, j], sigma[i, j], valid[i, j] = math.log(p["eta"]), p["eta_err"] / p["eta"], True
        counts = valid.sum(axis=1)
        q, cov, chi2 = (np.asarray(a) for a in _fit_levels(phis, log_eta, sigma, valid))
        for i, mu in enumerate(mus):
            if counts[i] < 2:
                notes.append(f"mu = {mu:g}: {int(counts[i])} phi value(s), eq. 3.1 needs 2: no phi_m")
                continue
            a0, pm = math.exp(q[i, 0]), float(q[i, 1])
            per_mu.append(dict(mu=float(mu), n_phi=int(counts[i]), phi_m=pm, phi_m_err=float(math.sqrt(cov[i, 1, 1])),
                               alpha0=a0, alpha0_err=a0 * float(math.sqrt(cov[i, 0, 0])), chi2=float(chi2[i]),
                               paper_phi_m=float(phi_m(mu)), paper_alpha0=float(alpha0(mu))))
    table3 = table3_err = table3_cov = None
    t3_chi2, t3_dof = math.nan, 0
    n_mu = len({p["mu"] for p in const})
    if len(const) > len(FIT_NAMES) and n_mu >= 3:
        fit = fit_closure([p["mu"] for p in const], [p["phi"] for p in const], [p["eta"] for p in const],
                          [p["eta_err"] for p in const])
        if bool(fit.converged):
            table3, table3_err = (ClosureParams(**{x.name: float(getattr(c, x.name))
                                                   for x in dataclasses.fields(ClosureParams)})
                                  for c in (fit.params, fit.stderr))
            table3_cov, t3_chi2, t3_dof = np.asarray(fit.covariance), float(fit.chi2), int(fit.dof)
        else:
            notes.append("the Table 3 fit (eqs. 3.1-3.2) did not converge: not reported")
    elif const:
        notes.append(f"Table 3 needs more than {len(FIT_NAMES)} constant-mu points over >= 3 mu "
                     f"(have {len(const)} over {n_mu}): only phi_m(mu), alpha0(mu) per mu")

    scale = scale_err = scale_fit = None
    closure_used = ""
    if briz:
        laws = tuple(brizmer_law(*[float(v) for v in p["law"].split()[1:]]) for p in briz)
        col = lambda k: np.asarray([p[k] for p in briz], float)  # noqa: E731
        control = tuple(p["control"] for p in briz)
        sur = Surrogate(phi=col("phi"), control=control, reduced_shear_rate=col("reduced_shear_rate"),
                        reduced_stress=col("reduced_stress"), laws=laws, values={"eta": col("eta")},
                        stderr={"eta": col("eta_err")}, jacobian={}, jacobian_stderr={}, wrt=(), responses=(),
                        budget_member_strain=math.nan, wall_s=math.nan)
        base = table3 if table3 is not None else TABLE3
        closure_used = "campaign" if table3 is not None else "paper"
        if len(briz) < 2:
            notes.append("one Brizmer point: the stress scale is not fitted")
        else:
            scale_fit = calibrate_closure(sur, ("stress_scale",), closure=base, observable="eta")
            scale, scale_err = float(scale_fit.values[0]), float(scale_fit.stderr_scaled[0])
            if not scale_fit.converged:
                notes.append("the stress-scale fit did not converge (or ran to its bound): its error is not reliable")
    return CampaignCalibration(per_mu, table3, table3_err, table3_cov, t3_chi2, t3_dof, scale, scale_err, scale_fit,
                               closure_used, used, tuple(notes))


def campaign_prior(cal: CampaignCalibration, source: str) -> ClosurePrior:
    """The closure prior of a calibration: Table 3 (when fitted) and the stress scale (when fitted).

    ln-covariance: Table 3's covariance divided by the values' outer product; the
    stress scale independent of it (its fit holds Table 3 fixed). Raises
    ValueError when neither was fitted.
    """
    fields, values, blocks = [], [], []
    if cal.table3 is not None:
        v = np.asarray([getattr(cal.table3, f) for f in FIT_NAMES])
        fields += list(FIT_NAMES)
        values += list(v)
        blocks.append(cal.table3_cov / np.outer(v, v))
    if cal.stress_scale is not None and math.isfinite(cal.stress_scale_err) and cal.stress_scale_err > 0:
        fields.append("stress_scale")
        values.append(cal.stress_scale)
        blocks.append(np.asarray([[(cal.stress_scale_err / cal.stress_scale) ** 2]]))
    if not fields:
        raise ValueError("the campaign gave neither Table 3 (constant-mu points over >= 3 mu, > 6 points) nor the "
                         "stress scale (>= 2 Brizmer points): no closure prior")
    n = len(fields)
    cov = np.zeros((n, n))
    k = 0
    for b in blocks:
        m = b.shape[0]
        cov[k:k + m, k:k + m] = b
        k += m
    return ClosurePrior(tuple(fields), np.asarray(values), cov, source)
