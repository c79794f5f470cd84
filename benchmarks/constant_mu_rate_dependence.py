"""Is the viscosity rate-independent at constant friction? (what the closure of section 3.3 assumes)

The closure (eqs. 3.1-3.3) makes eta depend on the reduced shear rate Gamma only
through mu_eff: the constant-mu correlations (Table 3) were measured at Gamma = 1
(Table 2) and used at every Gamma. This script measures eta(Gamma) of this
simulator at CONSTANT mu (rate control, near-field model, the paper's contact
law: elastic below Lc, plastic above, eqs. 2.3-2.8; tangential spring
kt = (2/7) |Fn|/delta, eq. 2.10, so that a contact slides once its tangential
displacement exceeds mu |Fn|/kt = 3.5 mu delta), with the contact statistics
that explain it: contact number, plastic fraction, sliding fraction, and the
hydrodynamic and contact parts of eta. mu = 0 is the control (no stick-slip).

Each point: ``--members`` independent packings, pre-sheared ``--preshear``
strain, averaged over ``--window`` strain, automatic step; errors are the
standard errors of the member means.

Writes benchmarks/results/constant_mu_rate_dependence.{json,md} (``--name``). The
run with ``--compression-fraction none --name constant_mu_rate_dependence_before``
reproduces the automatic step as it was before the elastic-contact bound.

Usage: python benchmarks/constant_mu_rate_dependence.py [--n 60] [--members 3] [--phi 0.45]
       [--mu 0 1] [--gamma 0.01 0.1 1 10 100] [--preshear 1.0] [--window 1.5]
"""
from __future__ import annotations

import argparse
import math
import time

import jax

jax.config.update("jax_enable_x64", True)


from _common import peak_rss_mb, rate_ensemble_point, write  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402

OBS = ("eta", "eta_hydro", "eta_contact", "contact_number", "frac_plastic", "sliding_fraction")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--members", type=int, default=3)
    ap.add_argument("--phi", type=float, default=0.45)
    ap.add_argument("--mu", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--gamma", type=float, nargs="+", default=[0.01, 0.1, 1.0, 10.0, 100.0])
    ap.add_argument("--preshear", type=float, default=1.0)
    ap.add_argument("--window", type=float, default=1.5)
    ap.add_argument("--compression-fraction", default="default",
                    help="make_simulation(compression_fraction=...): a number, 'none' (no elastic-contact bound, "
                    "the behaviour before 2026-12-15 night) or 'default'")
    ap.add_argument("--name", default="constant_mu_rate_dependence")
    args = ap.parse_args()
    sim_kw = {}
    if args.compression_fraction != "default":
        sim_kw["compression_fraction"] = None if args.compression_fraction == "none" else float(args.compression_fraction)
    t0 = time.perf_counter()
    rows = []
    for mu in args.mu:
        scene = Scene(phi=args.phi, n_particles=args.n, mu=("constant", mu), reduced_shear_rate=1.0)
        sim = make_simulation(scene, **sim_kw)
        for g in args.gamma:
            t = time.perf_counter()
            mean, err, gmin, steps = rate_ensemble_point(sim, scene, g, args.members, args.preshear, args.window, OBS)
            row = dict(mu=mu, Gamma=g, min_gap_over_hr=gmin, wall_s=time.perf_counter() - t)
            row.update({o: float(mean[k]) for k, o in enumerate(OBS)})
            row.update({o + "_err": float(err[k]) for k, o in enumerate(OBS)})
            row["steps_per_member"] = steps
            rows.append(row)
            print(f"mu {mu:g} Gamma {g:g}: eta {row['eta']:.4g} +- {row['eta_err']:.2g}, sliding "
                  f"{row['sliding_fraction']:.2f}, plastic {row['frac_plastic']:.2f}, {row['wall_s']:.0f} s", flush=True)
    lines = ["| mu | Gamma | eta_S | error | hydro part | contact part | contacts per particle | plastic fraction "
             "| sliding fraction | min gap/hr | steps per member (window) |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['mu']:g} | {r['Gamma']:g} | {r['eta']:.3g} | {r['eta_err']:.2g} | {r['eta_hydro']:.3g} | "
                     f"{r['eta_contact']:.3g} | {r['contact_number']:.2f} | {r['frac_plastic']:.2f} | "
                     f"{r['sliding_fraction']:.2f} | {r['min_gap_over_hr']:.3g} | {r['steps_per_member']:.0f} |")
    summary = []
    for mu in args.mu:
        e = {r["Gamma"]: (r["eta"], r["eta_err"]) for r in rows if r["mu"] == mu}
        lo, hi = min(e), max(e)
        ratio = e[hi][0] / e[lo][0]
        ratio_err = ratio * math.hypot(e[hi][1] / e[hi][0], e[lo][1] / e[lo][0])
        summary.append(f"mu = {mu:g}: eta(Gamma = {hi:g}) / eta(Gamma = {lo:g}) = {ratio:.2f} +- {ratio_err:.2f}")
    lines += ["", *summary, "",
              f"phi = {args.phi}, N = {args.n}, {args.members} members per point, pre-shear {args.preshear} strain, "
              f"window {args.window} strain, automatic step (compression_fraction {args.compression_fraction}), "
              "near-field model, hr = 5e-3, delta_c/hr = 5e-2. "
              f"Total {time.perf_counter() - t0:.0f} s, peak RSS {peak_rss_mb():.0f} MiB."]
    write(args.name, dict(args=vars(args), points=rows, summary=summary,
                                              wall_s=time.perf_counter() - t0), "\n".join(lines))


if __name__ == "__main__":
    main()
