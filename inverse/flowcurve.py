"""Rheometer flow curves: reading, validation and writing.

A flow-curve file is a CSV with one row per measured point and the columns

  ``phi``               particle volume fraction, in (0, 0.7)
  ``stress_Pa``         shear stress Sigma_12 [Pa]
  ``viscosity_Pa_s``    viscosity eta [Pa s]
  ``shear_rate_1_s``    optional, shear rate [1/s]; must equal stress/viscosity
  ``viscosity_err_Pa_s`` optional, one-sigma error on eta [Pa s]
  ``apparent``          optional, 0/1: the row is an apparent rim value of a
                        parallel-plate rheometer (eta_mes = sigma_R/gammadot_R,
                        eq. 4.2), to be corrected by Mooney-Rabinowitsch

Lines starting with ``#`` are comments. Beside it, a TOML file with the same
stem (``curves.csv`` -> ``curves.toml``) may hold the metadata::

  eta0_Pa_s = 0.487          # suspending-fluid viscosity
  a1_m = 16e-6               # small-particle radius of the closure (Lc = 6 pi a1^2 Sigma_c)
  particle_radius_m = 20e-6  # radius used in the Shields number (eq. 4.1)
  delta_rho_kg_m3 = 72.0     # particle - fluid density difference
  plate_radius_m = 0.030     # parallel-plate geometry (section 4.2)
  gap_m = 1e-3
  apparent = false           # every row is an apparent rim value (instead of the column)
  description = "..."
  [provenance]               # free-form

Keyword arguments to :func:`read_flow_curves` take precedence over the TOML
(a differing value is warned about). Both files are UTF-8 (a byte-order mark
at the start, as spreadsheet programs write, is accepted). Every problem found
raises a ``ValueError`` that names the problem, the file, the row (1-based
data row and file line), the column or metadata field and the bad value.
"""
from __future__ import annotations

import csv
import dataclasses
import math
import os
import tomllib
import warnings
from typing import Any

import numpy as np

from jaxsusp.closure import TABLE3

__all__ = [
    "FlowCurves",
    "read_flow_curves",
    "flow_curves_from_arrays",
    "write_flow_curves",
    "REQUIRED_COLUMNS",
    "OPTIONAL_COLUMNS",
]

REQUIRED_COLUMNS = ("phi", "stress_Pa", "viscosity_Pa_s")
OPTIONAL_COLUMNS = ("shear_rate_1_s", "viscosity_err_Pa_s", "apparent")

_METADATA_FLOATS = (
    "eta0_Pa_s",
    "a1_m",
    "particle_radius_m",
    "delta_rho_kg_m3",
    "plate_radius_m",
    "gap_m",
)
_METADATA_KEYS = _METADATA_FLOATS + ("apparent", "description", "provenance")

# phi must lie in (0, PHI_MAX): above the frictionless random close packing
# of the closure (Table 3, phi_m0 = 0.70) a suspension does not flow.
PHI_MAX = 0.7
# stress = viscosity * shear rate must hold to this relative tolerance.
_RATE_RTOL = 0.02
# Plausibility bound of eta/eta0 (a unit slip, mPa s for Pa s, is a factor
# 1000): 100 x the frictional-jamming bound 1/(1 - phi/phi_m_inf)^2 of Table 3
# (alpha0 <= 1, phi_m >= phi_m_inf) below phi = 0.5, and 1e6 at any phi.
_ETA_REL_MAX = 1e6
_BOUND_FACTOR = 100.0
_BOUND_PHI = 0.5


def _eta_rel_bound(phi: np.ndarray) -> np.ndarray:
    x = 1.0 - np.minimum(phi, _BOUND_PHI) / TABLE3.phi_m_inf
    return np.where(phi < _BOUND_PHI, np.minimum(_BOUND_FACTOR / x**2, _ETA_REL_MAX), _ETA_REL_MAX)


@dataclasses.dataclass(frozen=True)
class FlowCurves:
    """Validated flow curves, all volume fractions together, in SI units.

    Rows keep the file order; within each volume fraction the stress is
    strictly increasing. Shapes: every array is (n,).

    Attributes:
      phi: volume fraction.
      stress: shear stress Sigma_12 [Pa] (the rim value sigma_R where
        ``apparent``).
      viscosity: viscosity eta [Pa s] (eta_mes where ``apparent``).
      shear_rate: shear rate [1/s] (stress/viscosity when not given).
      viscosity_err: one-sigma error on eta [Pa s], or None when not given.
      apparent: bool, row is an apparent parallel-plate rim value (eq. 4.2).
      eta0: suspending-fluid viscosity [Pa s].
      a1: small-particle radius of the closure [m].
      particle_radius: radius for the Shields number [m], or None.
      delta_rho: particle - fluid density difference [kg/m^3], or None.
      plate_radius, gap: parallel-plate geometry [m], or None.
      lines: (n,) int, file line of each row (for error messages).
      source: file name (or a description) the data came from.
      description: free text from the metadata.
    """

    phi: np.ndarray
    stress: np.ndarray
    viscosity: np.ndarray
    shear_rate: np.ndarray
    viscosity_err: np.ndarray | None
    apparent: np.ndarray
    eta0: float
    a1: float
    particle_radius: float | None = None
    delta_rho: float | None = None
    plate_radius: float | None = None
    gap: float | None = None
    lines: np.ndarray | None = None
    source: str = "<arrays>"
    description: str = ""

    @property
    def n_points(self) -> int:
        return int(self.phi.shape[0])

    @property
    def relative_viscosity(self) -> np.ndarray:
        """eta_S = eta/eta0, (n,)."""
        return self.viscosity / self.eta0

    @property
    def log_viscosity_err(self) -> np.ndarray | None:
        """One-sigma error of ln eta, err/eta (first order), (n,) or None."""
        if self.viscosity_err is None:
            return None
        return self.viscosity_err / self.viscosity

    @property
    def phi_values(self) -> np.ndarray:
        """Distinct volume fractions, sorted, (n_phi,)."""
        return np.unique(self.phi)

    def curve_indices(self, phi: float) -> np.ndarray:
        """Row indices of the flow curve at volume fraction ``phi`` (stress order)."""
        idx = np.flatnonzero(self.phi == phi)
        if idx.size == 0:
            raise ValueError(f"{self.source}: no flow curve at phi = {phi}")
        return idx

    def replace(self, **changes: Any) -> "FlowCurves":
        """A copy with some fields changed (re-validated; the unit plausibility
        bound was applied, or waived, when the data were read)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(changes)
        return _validated(fields, min_points_per_phi=1, check_units=False)

    def select(self, mask: np.ndarray) -> "FlowCurves":
        """The rows where ``mask`` is true, (n,) bool."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != self.phi.shape:
            raise ValueError(f"mask shape {mask.shape} != ({self.n_points},)")
        arrays = {
            name: (None if getattr(self, name) is None else getattr(self, name)[mask])
            for name in ("phi", "stress", "viscosity", "shear_rate", "viscosity_err",
                         "apparent", "lines")
        }
        return self.replace(**arrays)


def _where(source: str, row: int, lines: np.ndarray | None) -> str:
    """'file: row r (line l)' for error messages; row is a 0-based index."""
    if lines is None:
        return f"{source}: row {row + 1}"
    return f"{source}: row {row + 1} (line {int(lines[row])})"


def _as_float_array(name: str, values, source: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{source}: column '{name}' must be one-dimensional, got shape {arr.shape}")
    return arr


def _check_finite_positive(name, arr, source, lines, positive=True):
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        r = bad[0]
        raise ValueError(
            f"{_where(source, r, lines)}: column '{name}' is {float(arr[r])} (NaN or infinite values are not allowed)"
        )
    if positive:
        bad = np.flatnonzero(arr <= 0)
        if bad.size:
            r = bad[0]
            raise ValueError(
                f"{_where(source, r, lines)}: column '{name}' = {arr[r]:g} is not positive"
            )


def _validated(f: dict[str, Any], min_points_per_phi: int, check_units: bool = True) -> FlowCurves:
    """Check every array and scalar of a FlowCurves field dict; build it."""
    source = str(f.get("source", "<arrays>"))
    lines = f.get("lines")
    lines = None if lines is None else np.asarray(lines, dtype=np.int64)
    phi = _as_float_array("phi", f["phi"], source)
    n = phi.shape[0]
    if n == 0:
        raise ValueError(f"{source}: no data rows")
    stress = _as_float_array("stress_Pa", f["stress"], source)
    viscosity = _as_float_array("viscosity_Pa_s", f["viscosity"], source)
    for name, arr in (("stress_Pa", stress), ("viscosity_Pa_s", viscosity)):
        if arr.shape != (n,):
            raise ValueError(f"{source}: column '{name}' has {arr.shape[0]} rows, phi has {n}")
    if lines is not None and lines.shape != (n,):
        raise ValueError(f"{source}: 'lines' has shape {lines.shape}, expected ({n},)")

    _check_finite_positive("phi", phi, source, lines, positive=False)
    for r in range(n):
        if not 0.0 < phi[r] < PHI_MAX:
            hint = " (phi looks like a percentage: give a fraction)" if 1.0 < phi[r] <= 100.0 else ""
            raise ValueError(
                f"{_where(source, r, lines)}: phi = {phi[r]:g} is outside (0, {PHI_MAX}){hint}"
            )
    _check_finite_positive("stress_Pa", stress, source, lines)
    _check_finite_positive("viscosity_Pa_s", viscosity, source, lines)

    eta0 = f.get("eta0")
    a1 = f.get("a1")
    if eta0 is None:
        raise ValueError(
            f"{source}: the suspending-fluid viscosity eta0 [Pa s] is missing "
            "(give it as an argument or as eta0_Pa_s in the .toml beside the data)"
        )
    if a1 is None:
        raise ValueError(
            f"{source}: the particle radius a1 [m] is missing "
            "(give it as an argument or as a1_m in the .toml beside the data)"
        )
    scalars = {}
    for name, unit in (("eta0", "Pa s"), ("a1", "m"), ("particle_radius", "m"),
                       ("delta_rho", "kg/m^3"), ("plate_radius", "m"), ("gap", "m")):
        v = f.get(name)
        if v is None:
            scalars[name] = None
            continue
        origin = (f.get("origins") or {}).get(name)
        where = f" ({origin})" if origin else ""
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{source}: {name} = {v!r}{where} is not a number [{unit}]") from None
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{source}: {name} = {v!r}{where} must be a positive number [{unit}]")
        scalars[name] = v
    if scalars["a1"] > 1e-2:
        origin = (f.get("origins") or {}).get("a1")
        raise ValueError(
            f"{source}: a1 = {scalars['a1']:g} m is larger than a centimetre: a1 is in metres "
            "(16 um is 16e-6)" + (f"; value taken {origin}" if origin else "")
        )

    # Unit sanity: a suspension is more viscous than its solvent, and at
    # phi < 0.7 not a million times more.
    eta_rel = viscosity / scalars["eta0"]
    low = np.flatnonzero(eta_rel < 1.0)
    if low.size:
        r = low[0]
        raise ValueError(
            f"{_where(source, r, lines)}: relative viscosity eta/eta0 = {eta_rel[r]:.3g} < 1 "
            f"(viscosity_Pa_s = {viscosity[r]:g}, eta0 = {scalars['eta0']:g} Pa s): a suspension "
            "cannot be less viscous than its suspending fluid; check the units "
            "(both in Pa s, not mPa s)"
        )
    high = np.flatnonzero(eta_rel > _eta_rel_bound(phi)) if check_units else np.zeros(0, int)
    if high.size:
        r = high[0]
        raise ValueError(
            f"{_where(source, r, lines)}: relative viscosity eta/eta0 = {eta_rel[r]:.3g} is "
            f"implausibly large at phi = {phi[r]:g}; check the units (is viscosity_Pa_s "
            f"in mPa s?): the bound is {_eta_rel_bound(phi[r:r + 1])[0]:.3g}, 100 x the frictional "
            "jamming limit 1/(1 - phi/phi_m_inf)^2 of Table 3; if the units are right, pass "
            "check_units=False (read_flow_curves, flow_curves_from_arrays) or --no-unit-check (jaxsusp fit)"
        )

    shear_rate = f.get("shear_rate")
    if shear_rate is None:
        shear_rate = stress / viscosity
    else:
        shear_rate = _as_float_array("shear_rate_1_s", shear_rate, source)
        if shear_rate.shape != (n,):
            raise ValueError(f"{source}: column 'shear_rate_1_s' has {shear_rate.shape[0]} rows, phi has {n}")
        _check_finite_positive("shear_rate_1_s", shear_rate, source, lines)
        mismatch = np.abs(viscosity * shear_rate / stress - 1.0)
        bad = np.flatnonzero(mismatch > _RATE_RTOL)
        if bad.size:
            r = bad[0]
            raise ValueError(
                f"{_where(source, r, lines)}: stress_Pa = {stress[r]:g} but viscosity_Pa_s x "
                f"shear_rate_1_s = {viscosity[r] * shear_rate[r]:g} (ratio "
                f"{viscosity[r] * shear_rate[r] / stress[r]:.4g}); the columns are inconsistent, "
                "check their units"
            )

    err = f.get("viscosity_err")
    if err is not None:
        err = _as_float_array("viscosity_err_Pa_s", err, source)
        if err.shape != (n,):
            raise ValueError(f"{source}: column 'viscosity_err_Pa_s' has {err.shape[0]} rows, phi has {n}")
        _check_finite_positive("viscosity_err_Pa_s", err, source, lines)
        big = np.flatnonzero(err >= viscosity)
        if big.size:
            r = big[0]
            raise ValueError(
                f"{_where(source, r, lines)}: viscosity_err_Pa_s = {err[r]:g} is not smaller than "
                f"viscosity_Pa_s = {viscosity[r]:g} (an error of 100% or more: is it a relative "
                "error, or in other units?)"
            )

    apparent = f.get("apparent")
    if apparent is None:
        apparent = np.zeros(n, dtype=bool)
    else:
        apparent_arr = np.asarray(apparent)
        if apparent_arr.ndim == 0:
            apparent_arr = np.full(n, bool(apparent_arr))
        if apparent_arr.shape != (n,):
            raise ValueError(f"{source}: column 'apparent' has {apparent_arr.shape[0]} rows, phi has {n}")
        if apparent_arr.dtype != bool:
            vals = apparent_arr.astype(np.float64)
            bad = np.flatnonzero(~np.isin(vals, (0.0, 1.0)))
            if bad.size:
                r = bad[0]
                raise ValueError(
                    f"{_where(source, r, lines)}: column 'apparent' = {float(vals[r]):g} must be 0 or 1"
                )
            apparent_arr = vals == 1.0
        apparent = apparent_arr

    # Within each volume fraction: strictly increasing stress, in file order.
    phis, counts = np.unique(phi, return_counts=True)
    for p, c in zip(phis, counts):
        idx = np.flatnonzero(phi == p)
        s = stress[idx]
        for k in range(1, idx.size):
            if s[k] == s[k - 1]:
                raise ValueError(
                    f"{_where(source, idx[k], lines)}: duplicate point: stress {s[k]:g} Pa at "
                    f"phi = {p:g} already given at row {idx[k - 1] + 1}"
                )
            if s[k] < s[k - 1]:
                raise ValueError(
                    f"{_where(source, idx[k], lines)}: unsorted points: at phi = {p:g} the stress "
                    f"must be strictly increasing, but {s[k]:g} Pa follows {s[k - 1]:g} Pa "
                    f"(row {idx[k - 1] + 1})"
                )
        if c < min_points_per_phi:
            raise ValueError(
                f"{source}: only {c} point(s) at phi = {p:g} (rows "
                f"{', '.join(str(i + 1) for i in idx)}); at least {min_points_per_phi} per volume "
                "fraction are needed"
            )

    return FlowCurves(
        phi=phi,
        stress=stress,
        viscosity=viscosity,
        shear_rate=shear_rate,
        viscosity_err=err,
        apparent=apparent,
        eta0=scalars["eta0"],
        a1=scalars["a1"],
        particle_radius=scalars["particle_radius"],
        delta_rho=scalars["delta_rho"],
        plate_radius=scalars["plate_radius"],
        gap=scalars["gap"],
        lines=lines,
        source=source,
        description=str(f.get("description", "")),
    )


def flow_curves_from_arrays(
    phi,
    stress,
    viscosity,
    *,
    eta0: float,
    a1: float,
    viscosity_err=None,
    shear_rate=None,
    apparent=None,
    particle_radius: float | None = None,
    delta_rho: float | None = None,
    plate_radius: float | None = None,
    gap: float | None = None,
    source: str = "<arrays>",
    description: str = "",
    min_points_per_phi: int = 5,
    check_units: bool = True,
) -> FlowCurves:
    """Build validated :class:`FlowCurves` from (n,) arrays in SI units.

    Same checks as :func:`read_flow_curves`; rows are numbered from 1.
    """
    return _validated(
        dict(phi=phi, stress=stress, viscosity=viscosity, viscosity_err=viscosity_err,
             shear_rate=shear_rate, apparent=apparent, eta0=eta0, a1=a1,
             particle_radius=particle_radius, delta_rho=delta_rho,
             plate_radius=plate_radius, gap=gap, source=source, description=description),
        min_points_per_phi=min_points_per_phi,
        check_units=check_units,
    )


def _read_text(path: str, what: str) -> str:
    """The UTF-8 text of ``path`` (a leading byte-order mark dropped)."""
    with open(path, "rb") as fh:
        raw = fh.read()
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ValueError(
            f"{path}: the {what} is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}, line "
            f"{line}); save it as UTF-8 (e.g. 'CSV UTF-8' in a spreadsheet)"
        ) from None


def _read_metadata(path: str) -> dict[str, Any]:
    text = _read_text(path, "metadata file")
    try:
        meta = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from None
    unknown = sorted(set(meta) - set(_METADATA_KEYS))
    if unknown:
        raise ValueError(
            f"{path}: unknown metadata key(s) {unknown}; allowed: {list(_METADATA_KEYS)}"
        )
    for key in _METADATA_FLOATS:
        if key in meta and (isinstance(meta[key], bool) or not isinstance(meta[key], (int, float))):
            raise ValueError(f"{path}: {key} = {meta[key]!r} must be a number (the field {key}; write it "
                             "without quotes)")
    if "apparent" in meta and not isinstance(meta["apparent"], bool):
        raise ValueError(f"{path}: apparent = {meta['apparent']!r} must be true or false")
    return meta


def read_flow_curves(
    path: str | os.PathLike,
    *,
    eta0: float | None = None,
    a1: float | None = None,
    metadata: str | os.PathLike | None = None,
    min_points_per_phi: int = 5,
    check_units: bool = True,
) -> FlowCurves:
    """Read and validate a flow-curve CSV (format in the module docstring).

    Args:
      path: the CSV file.
      eta0: suspending-fluid viscosity [Pa s]; overrides ``eta0_Pa_s`` of the TOML.
      a1: small-particle radius [m] (16e-6 for the paper); overrides ``a1_m``.
      metadata: TOML file; default: same stem as ``path`` with ``.toml``, if present.
      min_points_per_phi: fewest points accepted per volume fraction.
      check_units: reject relative viscosities beyond 100 x the frictional
        jamming bound of Table 3 at phi < 0.5 (or above 1e6) as a unit slip.
    Returns:
      FlowCurves.
    Raises:
      ValueError naming the problem, the file and the row.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such file")
    meta_path = os.fspath(metadata) if metadata is not None else os.path.splitext(path)[0] + ".toml"
    meta: dict[str, Any] = {}
    if metadata is not None and not os.path.isfile(meta_path):
        raise ValueError(f"{meta_path}: metadata file not found")
    if os.path.isfile(meta_path):
        meta = _read_metadata(meta_path)

    text = _read_text(path, "flow-curve file")
    rows = [(i + 1, line) for i, line in enumerate(text.split("\n"))]
    data_rows = [(ln, line) for ln, line in rows if line.strip() and not line.lstrip().startswith("#")]
    if not data_rows:
        raise ValueError(f"{path}: empty file (no header)")
    header_line, header = data_rows[0]
    columns = [c.strip() for c in next(csv.reader([header]))]
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        hint = ""
        sep = next((d for d in (";", "\t", "|") if d in header), None)
        if len(columns) == 1 and sep is not None:
            hint = f"; the header looks {sep!r}-separated: flow-curve files are comma-separated"
        elif any(("mpa" in c.lower() or "kpa" in c.lower() or "cp" == c.lower().rsplit("_", 1)[-1])
                 for c in columns):
            hint = ("; the columns are in SI units: viscosity_Pa_s in Pa s (mPa s / 1000), "
                    "stress_Pa in Pa (kPa x 1000)")
        raise ValueError(
            f"{path}: missing column(s) {missing} in the header (line {header_line}); found "
            f"{columns}; required {list(REQUIRED_COLUMNS)}, optional {list(OPTIONAL_COLUMNS)}{hint}"
        )
    dup = sorted({c for c in columns if columns.count(c) > 1})
    if dup:
        raise ValueError(f"{path}: duplicate column(s) {dup} in the header (line {header_line})")
    wanted = [c for c in REQUIRED_COLUMNS + OPTIONAL_COLUMNS if c in columns]
    values: dict[str, list[float]] = {c: [] for c in wanted}
    lines: list[int] = []
    for row_no, (ln, line) in enumerate(data_rows[1:]):
        cells = [c.strip() for c in next(csv.reader([line]))]
        if len(cells) != len(columns):
            raise ValueError(
                f"{path}: row {row_no + 1} (line {ln}): {len(cells)} fields, the header has {len(columns)}"
            )
        for c in wanted:
            text = cells[columns.index(c)]
            try:
                v = float(text) if text else math.nan
            except ValueError:
                raise ValueError(
                    f"{path}: row {row_no + 1} (line {ln}): column '{c}' = {text!r} is not a number"
                ) from None
            if math.isnan(v):
                raise ValueError(
                    f"{path}: row {row_no + 1} (line {ln}): column '{c}' is NaN or empty (the cell is "
                    f"{text!r}; every row needs a number there)"
                )
            values[c].append(v)
        lines.append(ln)

    if "apparent" in values and "apparent" in meta:
        raise ValueError(
            f"{path}: both an 'apparent' column and 'apparent' in {meta_path}: give one of them"
        )

    origins = {}

    def pick(arg, key, name):
        if arg is None:
            if key in meta:
                origins[name] = f"from {key} in {meta_path}"
            return meta.get(key)
        origins[name] = f"from the {name} argument (jaxsusp fit --{name})"
        if key in meta and not math.isclose(float(arg), float(meta[key]), rel_tol=1e-9):
            warnings.warn(
                f"{name} = {arg} given as argument overrides {key} = {meta[key]} of {meta_path}",
                stacklevel=3,
            )
        return arg

    return _validated(
        dict(
            phi=values["phi"],
            stress=values["stress_Pa"],
            viscosity=values["viscosity_Pa_s"],
            shear_rate=values.get("shear_rate_1_s"),
            viscosity_err=values.get("viscosity_err_Pa_s"),
            apparent=values["apparent"] if "apparent" in values else meta.get("apparent"),
            eta0=pick(eta0, "eta0_Pa_s", "eta0"),
            a1=pick(a1, "a1_m", "a1"),
            particle_radius=meta.get("particle_radius_m"),
            delta_rho=meta.get("delta_rho_kg_m3"),
            plate_radius=meta.get("plate_radius_m"),
            gap=meta.get("gap_m"),
            lines=lines,
            source=path,
            description=str(meta.get("description", "")),
            origins={**origins, **{k: f"from {key} in {meta_path}" for k, key in
                                   (("particle_radius", "particle_radius_m"), ("delta_rho", "delta_rho_kg_m3"),
                                    ("plate_radius", "plate_radius_m"), ("gap", "gap_m")) if key in meta}},
        ),
        min_points_per_phi=min_points_per_phi,
        check_units=check_units,
    )


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    raise TypeError(f"cannot write {v!r} to TOML")


def write_flow_curves(
    path: str | os.PathLike,
    curves: FlowCurves,
    *,
    header_comment: str = "",
    provenance: dict[str, Any] | None = None,
) -> None:
    """Write ``curves`` as CSV plus the TOML metadata beside it (same stem).

    The ``apparent`` column is written only when some row is apparent; the
    error column only when errors are present. ``provenance`` (flat dict of
    numbers/strings/bools) goes to the TOML ``[provenance]`` table.
    """
    path = os.fspath(path)
    cols = ["phi", "stress_Pa", "viscosity_Pa_s", "shear_rate_1_s"]
    arrays = [curves.phi, curves.stress, curves.viscosity, curves.shear_rate]
    if curves.viscosity_err is not None:
        cols.append("viscosity_err_Pa_s")
        arrays.append(curves.viscosity_err)
    write_apparent = bool(np.any(curves.apparent))
    with open(path, "w", newline="") as fh:
        for line in header_comment.splitlines():
            fh.write(f"# {line}\n")
        fh.write(",".join(cols + (["apparent"] if write_apparent else [])) + "\n")
        for i in range(curves.n_points):
            cells = [repr(float(a[i])) for a in arrays]
            if write_apparent:
                cells.append(str(int(curves.apparent[i])))
            fh.write(",".join(cells) + "\n")
    meta = {"eta0_Pa_s": curves.eta0, "a1_m": curves.a1}
    for key, value in (("particle_radius_m", curves.particle_radius),
                       ("delta_rho_kg_m3", curves.delta_rho),
                       ("plate_radius_m", curves.plate_radius), ("gap_m", curves.gap)):
        if value is not None:
            meta[key] = value
    if curves.description:
        meta["description"] = curves.description
    with open(os.path.splitext(path)[0] + ".toml", "w") as fh:
        for key, value in meta.items():
            fh.write(f"{key} = {_toml_value(value)}\n")
        if provenance:
            fh.write("\n[provenance]\n")
            for key, value in provenance.items():
                fh.write(f"{key} = {_toml_value(value)}\n")
