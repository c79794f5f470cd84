"""The closure's 1.69 (eq. 3.4-3.5) measured from simulations of the shear-thinning flow curve.

The paper tuned the factor 1.69 of mu_eff = 0.27 coth(0.27 (eta_S Gamma / 1.69)^0.35)
"in order the model to fit to the simulation data" (section 3.3). This script
does the same with this simulator: Brizmer friction (0.27, 0.35; eq. 2.11),
rate control over Gamma = 1e-2 ... 1e2, at one or more phi; each point an
ensemble of independent packings (seeds), each pre-sheared to steady state and
then averaged over a long window, both with the simulator's automatic step
(fixed-step windows, inverse.simfit.window_response, overran the contact wall
at phi = 0.5, Gamma >= 10 with dt = 5e-4); the ensemble error of each point
(standard error of the member means) weights the fit. Fitted (inverse.simfit.calibrate_closure):
  (a) stress_scale (the 1.69) from eta against eq. 3.3 with Table 3 fixed;
  (b) stress_scale from the mean friction coefficient <mu> against eq. 3.4
      (figure 10: mu_eff is close to <mu>);
  (c) stress_scale with phi_m(0) and phi_m(inf) free (eq. 3.2) from eta, because
      Table 3 comes from FCM simulations (far field on) and this scene is the
      near-field model.
What differs from the paper: near-field hydrodynamics unless --far-field,
N and strains much smaller than the paper's.

Writes benchmarks/results/calibrate_closure[_far_field].{json,md} and the
prior closure_prior[_far_field].json: fit (a) with its chi2-scaled error, in the
format of inverse.ClosurePrior, for ``jaxsusp fit --closure-prior`` (the
rheometer fit then carries the simulations' error of stress_scale into Sigma_c
and Lc). ``--refit`` redoes the fits and the prior from the points stored in
the results JSON, without simulating.

Usage: python benchmarks/calibrate_closure.py [--n 60] [--members 4] [--phi 0.45 0.5]
       [--gamma 0.01 0.1 1 10 100] [--preshear 1.0] [--window 1.5] [--far-field] [--name NAME] [--refit]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import math  # noqa: E402


from _common import RESULTS, peak_rss_mb, rate_ensemble_point, write  # noqa: E402
from inverse import simfit as sf  # noqa: E402
from jaxsusp.closure import TABLE3  # noqa: E402
from jaxsusp.friction import brizmer_law  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402

OBS = ("eta", "mu_mean", "eta_contact", "reduced_stress")
LAW = (0.27, 0.35)  # Brizmer mu_inf, exponent (eq. 2.11; the paper's fit)


def scene_for(phi, args):
    return Scene(phi=phi, n_particles=args.n, mu=("brizmer", *LAW), reduced_shear_rate=1.0,
                 far_field=args.far_field)


def simulate(args):
    """Run every (phi, Gamma) ensemble; returns the point rows (means, errors, smallest gap)."""
    rows = []
    for phi in args.phi:
        scene = scene_for(phi, args)
        sim = make_simulation(scene)
        for g in args.gamma:
            t = time.perf_counter()
            mean, err, gmin, _ = rate_ensemble_point(sim, scene, g, args.members, args.preshear, args.window, OBS)
            m, e = dict(zip(OBS, mean)), dict(zip(OBS, err))
            rows.append(dict(phi=float(phi), Gamma=float(g), reduced_stress=float(m["reduced_stress"]),
                             eta=float(m["eta"]), eta_err=float(e["eta"]), mu_mean=float(m["mu_mean"]),
                             mu_mean_err=float(e["mu_mean"]), eta_contact=float(m["eta_contact"]),
                             min_gap_over_hr=gmin))
            print(f"phi {phi} Gamma {g:g}: eta {m['eta']:.4g} +- {e['eta']:.2g}, <mu> {m['mu_mean']:.3f}, "
                  f"min gap {gmin:.3g} hr, {time.perf_counter() - t:.0f} s", flush=True)
    return rows


def surrogate(rows):
    """The simulation points as an inverse.simfit.Surrogate (rate control, Brizmer law LAW)."""
    col = lambda k: np.asarray([r[k] for r in rows], float)  # noqa: E731
    law = brizmer_law(*LAW)
    return sf.Surrogate(phi=col("phi"), control=("rate",) * len(rows), reduced_shear_rate=col("Gamma"),
                        reduced_stress=col("reduced_stress"), laws=(law,) * len(rows),
                        values={"eta": col("eta"), "mu_mean": col("mu_mean")},
                        stderr={"eta": col("eta_err"), "mu_mean": col("mu_mean_err")},
                        jacobian={}, jacobian_stderr={}, wrt=(), responses=(), budget_member_strain=math.nan,
                        wall_s=math.nan)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--phi", type=float, nargs="+", default=[0.45, 0.5])
    ap.add_argument("--gamma", type=float, nargs="+", default=[0.01, 0.1, 1.0, 10.0, 100.0])
    ap.add_argument("--preshear", type=float, default=1.0)
    ap.add_argument("--window", type=float, default=1.5)
    ap.add_argument("--far-field", action="store_true",
                    help="FCM far field on (the paper's model); writes calibrate_closure_far_field.*")
    ap.add_argument("--name", help="results name (default calibrate_closure[_far_field]); the prior is "
                    "written as closure_prior<rest of the name>.json")
    ap.add_argument("--refit", action="store_true",
                    help="no simulation: refit the points stored in the results JSON (its run's arguments are kept)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    name = args.name or ("calibrate_closure_far_field" if args.far_field else "calibrate_closure")
    if not name.startswith("calibrate_closure"):
        raise SystemExit(f"--name {name!r}: must start with 'calibrate_closure'")
    if args.refit:
        with open(os.path.join(RESULTS, name + ".json")) as fh:
            stored = json.load(fh)
        rows, run_args = stored["points"], stored["args"]
        simulated = dict(machine=stored.get("simulated_on", stored["machine"]),
                         wall_s=stored.get("simulation_wall_s", stored["wall_s"]))
        args = argparse.Namespace(**{"far_field": args.far_field, **run_args, "name": name, "refit": True})
    else:
        rows = simulate(args)
        simulated = None
    sur = surrogate(rows)
    cal = {
        "a: eta, Table 3 fixed": sf.calibrate_closure(sur, ("stress_scale",), observable="eta"),
        "b: <mu> (eq. 3.4)": sf.calibrate_closure(sur, ("stress_scale",), observable="mu_mean"),
        "c: eta, phi_m(0), phi_m(inf) free": sf.calibrate_closure(sur, ("stress_scale", "phi_m0", "phi_m_inf"), observable="eta"),
    }
    lines = ["| phi | Gamma | eta_S Gamma | eta_S | error | <mu> | error | contact part | min gap/hr |",
             "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['phi']} | {r['Gamma']:g} | {r['reduced_stress']:.3g} | {r['eta']:.3g} | {r['eta_err']:.2g} | "
              f"{r['mu_mean']:.3f} | {r['mu_mean_err']:.2g} | {r['eta_contact']:.3g} | {r['min_gap_over_hr']:.3g} |" for r in rows]
    cutoff = scene_for(args.phi[0], args).resolved_lubrication_cutoff
    model = (f"FCM far field + near-field correction (lubrication cut-off {cutoff:g})" if args.far_field
             else "near-field model")
    lines += ["", f"Paper: 1.69 (Table 3: phi_m(0) = {TABLE3.phi_m0}, phi_m(inf) = {TABLE3.phi_m_inf}).", ""]
    fits = {}
    for key, c in cal.items():
        fits[key] = dict(free=list(c.free), values=[float(v) for v in c.values], stderr=[float(v) for v in c.stderr],
                         stderr_scaled=[float(v) for v in c.stderr_scaled], chi2=c.chi2, dof=c.dof, converged=c.converged,
                         identifiability={k: v for k, v in c.identifiability.items() if k in ("singular", "unidentified", "at_bound")})
        lines += [f"({key})", "", "```", c.summary(), "```", ""]
    # Two priors for `jaxsusp fit --closure-prior`: (c) the closure this simulator
    # calibrates (stress_scale with its own phi_m(0), phi_m(inf), correlated), and
    # (a) stress_scale alone with Table 3 held (what a fit keeping Table 3 needs).
    stem = name.replace("calibrate_closure", "closure_prior")
    for key, file in (("c: eta, phi_m(0), phi_m(inf) free", stem), ("a: eta, Table 3 fixed", stem + "_table3_fixed")):
        try:
            prior = cal[key].prior(scaled=True, source=f"benchmarks/results/{file}.json: fit ({key}) of {name}: "
                                   f"{model}, N = {args.n}, {len(rows)} points x {args.members} members, "
                                   "errors scaled by chi2/dof")
        except ValueError as exc:
            lines.append(f"No prior from fit ({key}): {exc}.")
            continue
        prior.to_json(os.path.join(RESULTS, file + ".json"), extra={"calibration": fits[key], "run": vars(args)})
        lines.append(f"Prior written to results/{file}.json (fit {key.split(':')[0]}, chi2-scaled): {prior.summary()}.")
    lines.append("")
    wall = simulated["wall_s"] if simulated else time.perf_counter() - t0
    lines.append(f"N = {args.n}, {args.members} members per point, pre-shear {args.preshear} strain, window "
                 f"{args.window} strain, automatic step; {model}. Errors: ensemble standard errors (members are "
                 f"independent packings); fit errors from the Gauss-Newton covariance. Simulations {wall:.0f} s"
                 + (f" (run of {simulated['machine']['date']}; fits redone with --refit)" if simulated else
                    f", peak RSS {peak_rss_mb():.0f} MiB") + ".")
    payload = dict(args=vars(args), points=rows, fits=fits, wall_s=wall,
                   budget_member_strain=len(rows) * args.members * (args.preshear + args.window))
    if simulated:
        payload.update(simulated_on=simulated["machine"], simulation_wall_s=simulated["wall_s"])
    write(name, payload, "\n".join(lines))


if __name__ == "__main__":
    main()
