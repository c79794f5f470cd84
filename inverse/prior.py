"""Closure constants measured by simulations, as a Gaussian prior of the rheometer fit.

Flow curves see Sigma_c only through Sigma_c x stress_scale (eq. 3.4, 3.5):
Sigma_c, hence Lc = 6 pi a1^2 Sigma_c, needs the 1.69 from simulations, and
that number has an error of its own (so do Table 3's constants). A
:class:`ClosurePrior` carries such measured constants as a log-normal prior,

    ln c ~ N(ln c_hat, C),   C the (F, F) covariance of ln c,

which :func:`inverse.fit_flow_curves` adds to the least squares as F whitened
residual rows, r = L^-1 (ln c - ln c_hat) with C = L L^T, freeing those
constants. The Laplace covariance is then the posterior one: with a prior on
stress_scale alone, var(ln Sigma_c) = var(ln Sigma_c stress_scale)_data +
var(ln stress_scale)_prior exactly (the data see the product only), and the
error of mu at a load in newtons inherits it through Lc. This is how "the
closure gives the shape, the simulations the parameters the closure cannot
see" becomes one number with one error bar.

Sources: :meth:`inverse.calibration.ClosureCalibration.prior` (a closure calibrated
against simulation points, its covariance scaled by chi2/dof when the closure
misses them), :meth:`ClosurePrior.from_errors` (a published value with an
error), and :func:`read_closure_prior` (the JSON that ``to_json`` writes, e.g.
``benchmarks/results/closure_prior.json``; ``jaxsusp fit
--closure-prior``).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Mapping

import numpy as np

from jaxsusp.closure import ClosureParams

__all__ = ["PRIOR_KIND", "ClosurePrior", "read_closure_prior"]

CLOSURE_FIELDS = tuple(f.name for f in dataclasses.fields(ClosureParams))
#: The ``kind`` written into (and required from) a prior file.
PRIOR_KIND = "jaxsusp.closure_prior"


@dataclasses.dataclass(frozen=True)
class ClosurePrior:
    """Log-normal prior on closure constants (a simulation measurement).

    Attributes:
      fields: (F,) names of :class:`jaxsusp.closure.ClosureParams` fields.
      values: (F,) measured values c_hat (positive; the closure's own units).
      log_covariance: (F, F) covariance of ln c (symmetric positive definite).
      source: where the numbers come from (free text, kept in FIT.json).
    """

    fields: tuple
    values: np.ndarray
    log_covariance: np.ndarray
    source: str = ""

    def __post_init__(self):
        fields = tuple(self.fields) if not isinstance(self.fields, str) else (self.fields,)
        what = f"closure prior{f' ({self.source})' if self.source else ''}"
        if not fields:
            raise ValueError(f"{what}: no fields")
        unknown = [f for f in fields if f not in CLOSURE_FIELDS]
        if unknown:
            raise ValueError(f"{what}: unknown closure field(s) {unknown}; known: {list(CLOSURE_FIELDS)}")
        if len(set(fields)) != len(fields):
            raise ValueError(f"{what}: repeated field in {fields}")
        values = np.asarray(self.values, dtype=float).reshape(-1)
        cov = np.asarray(self.log_covariance, dtype=float)
        if values.shape != (len(fields),):
            raise ValueError(f"{what}: {values.size} values for {len(fields)} fields")
        if not (np.all(np.isfinite(values)) and np.all(values > 0)):
            raise ValueError(f"{what}: values must be finite and positive, got {values.tolist()}")
        if cov.shape != (len(fields), len(fields)):
            raise ValueError(f"{what}: log_covariance has shape {cov.shape}, expected {(len(fields),) * 2}")
        if not np.all(np.isfinite(cov)):
            raise ValueError(f"{what}: log_covariance has non-finite entries (a constant the "
                             "simulations did not identify cannot be a prior)")
        if not np.allclose(cov, cov.T, rtol=1e-10, atol=1e-300):
            raise ValueError(f"{what}: log_covariance is not symmetric")
        try:
            np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise ValueError(f"{what}: log_covariance is not positive definite "
                             f"(diagonal {np.diag(cov).tolist()})") from None
        object.__setattr__(self, "fields", fields)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "log_covariance", 0.5 * (cov + cov.T))

    @classmethod
    def from_errors(cls, errors: Mapping[str, tuple[float, float]], source: str = "") -> "ClosurePrior":
        """Independent priors from {field: (value, one-sigma error)} (errors in the field's units).

        The error is turned into a log-normal width sigma(ln c) = err/value.
        """
        if not errors:
            raise ValueError("closure prior: no fields given")
        fields, values, widths = [], [], []
        for name, pair in errors.items():
            try:
                value, err = (float(x) for x in pair)
            except (TypeError, ValueError):
                raise ValueError(f"closure prior: {name}: expected (value, error), got {pair!r}") from None
            if not (math.isfinite(err) and err > 0):
                raise ValueError(f"closure prior: {name}: the error must be finite and > 0, got {err!r}")
            fields.append(name), values.append(value), widths.append(err / value if value > 0 else math.nan)
        return cls(tuple(fields), np.asarray(values), np.diag(np.square(widths)), source)

    @property
    def log_stderr(self) -> np.ndarray:
        """(F,) sigma(ln c)."""
        return np.sqrt(np.diag(self.log_covariance))

    @property
    def stderr(self) -> np.ndarray:
        """(F,) one-sigma errors in the fields' units, to first order (c_hat sigma(ln c))."""
        return self.values * self.log_stderr

    def whitening(self) -> np.ndarray:
        """(F, F) L^-1 with C = L L^T: the prior's residual rows are L^-1 (ln c - ln c_hat)."""
        return np.linalg.inv(np.linalg.cholesky(self.log_covariance))

    def apply_to(self, closure: ClosureParams) -> ClosureParams:
        """``closure`` with the prior's fields set to their measured values."""
        return dataclasses.replace(closure, **{f: float(v) for f, v in zip(self.fields, self.values)})

    def to_dict(self, extra: Mapping | None = None) -> dict:
        out = {
            "kind": PRIOR_KIND,
            "fields": list(self.fields),
            "values": [float(v) for v in self.values],
            "stderr": [float(v) for v in self.stderr],
            "log_covariance": [[float(v) for v in row] for row in self.log_covariance],
            "source": self.source,
        }
        if extra:
            out.update(extra)
        return out

    def to_json(self, path: str | os.PathLike | None = None, extra: Mapping | None = None) -> str:
        """The prior as JSON text (also written to ``path`` if given); ``extra`` keys ride along."""
        text = json.dumps(self.to_dict(extra), indent=2, allow_nan=False)
        if path is not None:
            with open(os.fspath(path), "w") as fh:
                fh.write(text + "\n")
        return text

    def values_text(self) -> str:
        """'field = value +- error, ...' (with the one-sigma factor where sigma(ln c) > 0.2)."""
        return ", ".join(f"{f} = {v:.4g} +- {e:.3g}" + (f" (a factor {math.exp(w):.3g} at one sigma)" if w > 0.2 else "")
                         for f, v, e, w in zip(self.fields, self.values, self.stderr, self.log_stderr))

    def summary(self) -> str:
        return f"closure prior: {self.values_text()} (source: {self.source or 'not given'})"


def read_closure_prior(path: str | os.PathLike) -> ClosurePrior:
    """Read a prior written by :meth:`ClosurePrior.to_json`; ValueError naming the problem."""
    path = os.fspath(path)
    try:
        with open(path) as fh:
            d = json.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{path}: closure prior file not found") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(d, dict) or d.get("kind") != PRIOR_KIND:
        raise ValueError(f"{path}: not a closure prior (expected \"kind\": \"{PRIOR_KIND}\")")
    missing = [k for k in ("fields", "values", "log_covariance") if k not in d]
    if missing:
        raise ValueError(f"{path}: missing key(s) {missing}")
    try:
        values = np.asarray(d["values"], dtype=float)
        cov = np.asarray(d["log_covariance"], dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: values and log_covariance must be numbers (null = not identified)") from None
    source = str(d.get("source") or "") or os.path.basename(path)
    try:
        return ClosurePrior(tuple(d["fields"]), values, cov, source)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
