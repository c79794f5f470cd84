"""``jaxsusp fit``: closure fit of rheometer flow curves from the command line.

    jaxsusp fit DATA.csv --eta0 0.487 --a1 16e-6 --out FIT.json \\
        [--law brizmer|monotone] [--closure-prior PRIOR.json] [--figures DIR]

(also ``python -m inverse.cli ...``). Steps: read and validate DATA.csv (and
DATA.toml beside it), Mooney-Rabinowitsch on rows marked apparent (eq. 4.2),
Shields-number flags (eq. 4.1) where the density difference is known, the
joint closure fit of Sigma_c and mu(Fn) (eqs. 3.1-3.5), the per-stress
alpha0/phi_m/mu_eff table (figures 12, 13, 17); writes FIT.json, prints a
summary (long per-stress tables summarised: at most TABLE_HEAD + TABLE_TAIL
rows printed, all of them in FIT.json), optionally figures.

Every fit is judged (:func:`inverse.fit.goodness_of_fit`): its verdict, the
chi2 p-value (or, with estimated errors, the misfit against the scatter along
each curve) and its threshold ``--p-reject`` (1e-3) are in FIT.json under
``goodness_of_fit`` and in the summary; parameters at a bound or unphysical
under ``warnings``.

Exit status: 0 success; 2 bad input (a message naming the file, row, column
and value); 3 the fit was REJECTED (the model does not describe the data;
FIT.json is still written, with the verdict) unless ``--accept-misfit``.

:func:`jaxsusp_main` is the ``jaxsusp`` console script: the one place where the
two packages' command lines meet (``run`` -> :func:`jaxsusp.cli.run_main`,
``fit`` -> :func:`main`), so that the simulator never imports this package.
"""
from __future__ import annotations

import argparse
import math
import os
import sys

import jax
import numpy as np

__all__ = ["EXIT_BAD_INPUT", "EXIT_REJECTED", "TABLE_HEAD", "TABLE_TAIL", "USAGE", "build_parser",
           "jaxsusp_main", "main"]

#: Exit status on bad input.
EXIT_BAD_INPUT = 2
#: Exit status when the goodness-of-fit test rejects the fit (without --accept-misfit).
EXIT_REJECTED = 3
#: Rows of the per-stress table printed before and after the "... N more rows" line.
TABLE_HEAD, TABLE_TAIL = 30, 10

#: Usage line of the ``jaxsusp`` console script.
USAGE = "usage: jaxsusp {run,sweep,calibrate,fit} ...   (jaxsusp COMMAND --help)"


def build_parser(prog: str = "jaxsusp fit") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Fit the critical stress Sigma_c and the friction law mu(Fn) to flow curves "
        "through the viscosity closure of Lobry et al. 2019 (eqs. 3.1-3.5).",
    )
    parser.add_argument("data", help="flow-curve CSV (phi, stress_Pa, viscosity_Pa_s[, ...])")
    parser.add_argument("--out", required=True, help="output JSON file")
    parser.add_argument("--eta0", type=float, help="suspending-fluid viscosity [Pa s] (else eta0_Pa_s of the TOML)")
    parser.add_argument("--a1", type=float, help="small-particle radius [m], e.g. 16e-6 (else a1_m of the TOML)")
    parser.add_argument("--a1-err", type=float, default=0.0, help="one-sigma error of a1 [m], added to Lc's")
    parser.add_argument("--metadata", help="TOML metadata (default: DATA.toml beside the CSV)")
    parser.add_argument("--law", choices=("brizmer", "monotone"), default="brizmer",
                        help="friction law: Brizmer eq. 2.11 (mu_inf, exponent) or a general monotone law")
    parser.add_argument("--knots", type=int, default=6, help="knots of the monotone law")
    parser.add_argument("--sigma-c", type=float, help="hold Sigma_c fixed at this value [Pa]")
    parser.add_argument("--free-closure", nargs="+", default=(), metavar="FIELD",
                        help="closure constants to fit too (e.g. stress_scale: shows the degeneracy)")
    parser.add_argument("--closure-prior", metavar="PRIOR.json",
                        help="closure constants measured by simulations, with errors (inverse.ClosurePrior JSON, "
                        "e.g. benchmarks/results/closure_prior.json): fitted with that prior, so "
                        "Sigma_c and Lc carry the error of the simulated stress_scale (the 1.69)")
    parser.add_argument("--mr-window", type=int, default=7,
                        help="points per local quadratic fit of the Mooney-Rabinowitsch slope")
    parser.add_argument("--sh-min", type=float, default=10.0,
                        help="flag points with Shields number below this (eq. 4.1)")
    parser.add_argument("--exclude-settling", action="store_true", help="drop the flagged points from the fit")
    parser.add_argument("--min-points", type=int, default=5, help="fewest points accepted per volume fraction")
    parser.add_argument("--material", nargs=3, type=float, metavar=("E", "Y0", "NU"),
                        help="asperity material (Pa, Pa, -) to convert Lc to an asperity radius (eq. 2.4)")
    parser.add_argument("--figures", help="folder for figures (flow curves fig. 16, mu(Fn) fig. 17, figs. 12-13)")
    parser.add_argument("--p-reject", type=float, default=1e-3,
                        help="goodness-of-fit threshold: a p-value below it rejects the fit (exit status 3)")
    parser.add_argument("--accept-misfit", action="store_true",
                        help="exit 0 even when the goodness-of-fit test rejects the fit (the verdict is still "
                        "printed and written)")
    parser.add_argument("--no-unit-check", action="store_true",
                        help="accept relative viscosities beyond the unit plausibility bound (100 x the "
                        "frictional jamming limit of Table 3; read_flow_curves(check_units=False))")
    parser.add_argument("--quiet", action="store_true", help="no summary on stdout")
    return parser


def _fmt(v, e=None, fmt="{:.4g}"):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if e is None:
        return fmt.format(v)
    if not math.isfinite(e):
        return f"{fmt.format(v)} +- inf"
    return f"{fmt.format(v)} +- {fmt.format(e)}"


def _table_text(table, out: str = "FIT.json") -> str:
    """The per-stress table; beyond TABLE_HEAD + TABLE_TAIL rows, the first
    TABLE_HEAD, a "... N more rows" line and the last TABLE_TAIL."""
    n = table.stress.size
    flags = getattr(table, "flags", ()) or ("",) * n
    lines = ["  per stress (eq. 3.1 over phi; mu_eff from eq. 3.2 inverted):",
             "    Sigma [Pa]  n_phi  alpha0            phi_m              mu_eff           Fn [N]"
             + ("      flags" if any(flags) else "")]
    if n > TABLE_HEAD + TABLE_TAIL + 1:
        shown = list(range(TABLE_HEAD)) + [None] + list(range(n - TABLE_TAIL, n))
    else:
        shown = list(range(n))
    for i in shown:
        if i is None:
            lines.append(f"    ... {n - TABLE_HEAD - TABLE_TAIL} more rows (all {n} in {out}) ...")
            continue
        mu = _fmt(table.mu_eff[i], table.mu_eff_err[i], "{:.3g}") if table.invertible[i] else "(not invertible)"
        lines.append(
            f"    {table.stress[i]:10.4g}  {int(table.n_phi[i]):5d}  "
            f"{_fmt(table.alpha0[i], table.alpha0_err[i], '{:.3f}'):16s}  "
            f"{_fmt(table.phi_m[i], table.phi_m_err[i], '{:.4f}'):17s}  {mu:16s} "
            + (_fmt(table.fn[i], table.fn_err[i], "{:.3g}") if table.fn_err is not None and table.fn_err[i] > 0
               else f"{table.fn[i]:.3g}")
            + (f"  {flags[i]}" if flags[i] else "")
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    """Run ``jaxsusp fit``; returns the exit status (0 ok, 2 bad input, 3 fit rejected)."""
    jax.config.update("jax_enable_x64", True)
    from . import report
    from .fit import fit_flow_curves, per_stress_jamming
    from .flowcurve import read_flow_curves
    from .prior import read_closure_prior
    from .rheometry import correct_rim_values, settling_flags

    args = build_parser().parse_args(argv)
    try:
        if not 0.0 < args.p_reject < 1.0:
            raise ValueError(f"--p-reject {args.p_reject!r} must lie in (0, 1)")
        curves = read_flow_curves(args.data, eta0=args.eta0, a1=args.a1, metadata=args.metadata,
                                  min_points_per_phi=args.min_points, check_units=not args.no_unit_check)
        n_apparent = int(np.sum(curves.apparent))
        if n_apparent:
            curves = correct_rim_values(curves, window=args.mr_window)
        rheometry = {"mooney_rabinowitsch": {"corrected_rows": n_apparent, "window": args.mr_window}}
        if curves.delta_rho is not None:
            flags = settling_flags(curves, sh_min=args.sh_min)
            radius = curves.particle_radius if curves.particle_radius is not None else curves.a1
            rheometry["shields"] = {
                "sh_min": args.sh_min,
                "particle_radius_m": radius,
                "delta_rho_kg_m3": curves.delta_rho,
                "stress_at_sh_1_Pa": 2.0 * radius * abs(curves.delta_rho) * 9.80665,
                "flagged_rows": int(flags.sum()),
                "flagged_stress_max_Pa": float(curves.stress[flags].max()) if flags.any() else None,
                "excluded": bool(args.exclude_settling),
            }
            if args.exclude_settling and flags.any():
                curves = curves.select(~flags)
        else:
            flags = None
            rheometry["shields"] = "not computed: delta_rho_kg_m3 missing from the metadata"
        prior = read_closure_prior(args.closure_prior) if args.closure_prior else None
        result = fit_flow_curves(curves, law=args.law, free_closure=tuple(args.free_closure),
                                 sigma_c=args.sigma_c, n_knots=args.knots, a1_err=args.a1_err,
                                 closure_prior=prior, p_reject=args.p_reject)
        ss_err = result.closure_err.get("stress_scale", 0.0) if prior is not None else 0.0
        try:
            table = per_stress_jamming(curves, closure=result.closure, sigma_c=result.sigma_c,
                                       stress_scale_err=ss_err if math.isfinite(ss_err) else 0.0)
            table_note = None
        except ValueError as exc:
            table, table_note = None, str(exc)
        extra = {"rheometry": rheometry}
        if table_note:
            extra["per_stress_note"] = table_note
        if args.material is not None:
            hr, hr_err = result.asperity_radius(*args.material)
            extra["asperity_radius"] = {"E_Pa": args.material[0], "Y0_Pa": args.material[1],
                                        "nu": args.material[2], "hr_m": hr, "hr_err_m": hr_err}
        result.to_json(args.out, per_stress=table, extra=extra)
        paths = report.write_figures(result, curves, table, args.figures) if args.figures else []
    except ValueError as exc:
        print(f"jaxsusp fit: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not args.quiet:
        print(result.summary())
        if n_apparent:
            print(f"  Mooney-Rabinowitsch (eq. 4.2) applied to {n_apparent} apparent rim values")
        if flags is not None and flags.any():
            what = "excluded from" if args.exclude_settling else "kept in"
            print(f"  {int(flags.sum())} point(s) with Shields number < {args.sh_min:g} (settling possible, "
                  f"eq. 4.1; up to {rheometry['shields']['flagged_stress_max_Pa']:.3g} Pa): {what} the fit")
        if args.material is not None:
            print(f"  asperity radius (eq. 2.4): {_fmt(hr * 1e9, hr_err * 1e9)} nm")
        if table is not None:
            print(_table_text(table, args.out))
            for w in table.warnings:
                print(f"  WARNING: per-stress table: {w}")
        elif table_note:
            print(f"  per-stress table not computed: {table_note}")
        print(f"  identifiability: {result.identifiability['note']}")
        print(f"  wrote {args.out}" + (f" and {', '.join(paths)}" if paths else ""))
    if result.rejected:
        gof = result.goodness_of_fit
        if args.accept_misfit:
            print(f"jaxsusp fit: {gof['message']} (accepted anyway: --accept-misfit)", file=sys.stderr)
            return 0
        print(f"jaxsusp fit: {gof['message']}\n  (results written to {args.out} with the verdict; exit status "
              f"{EXIT_REJECTED}; pass --accept-misfit to exit 0 anyway)", file=sys.stderr)
        return EXIT_REJECTED
    return 0


def calibrate_main(argv=None) -> int:
    """``jaxsusp calibrate DIR [DIR ...] --out PRIOR.json``: the closure constants of
    campaign directories, their points pooled (e.g. a constant-mu campaign for
    Table 3 and a Brizmer campaign for the stress scale).

    Exit status 0, or 2 (not a campaign directory, nothing finished, nothing to fit)."""
    ap = argparse.ArgumentParser(prog="jaxsusp calibrate", description="Fit the closure's constants (eq. 3.1 per mu, "
                                 "Table 3, the stress scale) to a campaign written by `jaxsusp sweep`, and write "
                                 "them as a closure prior for `jaxsusp fit --closure-prior`.")
    ap.add_argument("campaign_dir", nargs="+",
                    help="campaign directories (jaxsusp sweep --out); their points are fitted together, so a "
                         "Brizmer campaign's stress scale uses a constant-mu campaign's Table 3")
    ap.add_argument("--out", required=True, help="closure prior JSON to write")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from jaxsusp.campaign import CampaignError
    from jaxsusp.sweep import load_directory

    from .campaign_calibration import calibrate_campaign, campaign_prior

    def fail(message):
        print(f"jaxsusp calibrate: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT

    if len(set(map(os.path.realpath, args.campaign_dir))) < len(args.campaign_dir):
        return fail("a campaign directory is given twice: its points would count twice")
    try:
        loaded = [load_directory(d) for d in args.campaign_dir]
        campaigns = [c for c, _, _ in loaded]
        cal = calibrate_campaign([p for _, _, pts in loaded for p in pts])
    except (CampaignError, ValueError, OSError) as e:
        return fail(str(e))
    for campaign in campaigns:
        print(campaign.describe())
    print(cal.summary())
    source = "; ".join(f"{d}: {c.describe().splitlines()[0]}" for d, c in zip(args.campaign_dir, campaigns))
    try:
        prior = campaign_prior(cal, f"jaxsusp calibrate {source}")
    except ValueError as e:
        return fail(str(e))
    from .jsonio import json_number

    per_mu = [{k: json_number(v) if isinstance(v, float) else v for k, v in row.items()} for row in cal.per_mu]
    records = [c.record() for c in campaigns]
    extra = {"per_mu": per_mu, "campaign": records[0] if len(records) == 1 else records, "notes": list(cal.notes),
             "table3_chi2": json_number(cal.table3_chi2), "table3_dof": cal.table3_dof,
             "closure_used": cal.closure_used, "points_used": len(cal.points)}
    try:
        prior.to_json(args.out, extra=extra)
    except OSError as e:
        return fail(f"cannot write {args.out}: {e}")
    print(prior.summary())
    print(f"prior: {args.out}")
    return 0


def jaxsusp_main(argv=None) -> int:
    """The ``jaxsusp`` console script: ``jaxsusp run ...`` (simulator) or ``jaxsusp fit ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "run":
        from jaxsusp.cli import run_main

        return run_main(rest)
    if cmd == "sweep":
        from jaxsusp.cli import sweep_main

        return sweep_main(rest)
    if cmd == "fit":
        return main(rest)
    if cmd == "calibrate":
        return calibrate_main(rest)
    print(f"jaxsusp: unknown command {cmd!r}\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
