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
What differs from the paper: near-field hydrodynamics only (no FCM far field),
N and strains much smaller than the paper's.

Writes benchmarks/results/calibrate_closure.{json,md}.

Usage: python benchmarks/calibrate_closure.py [--n 60] [--members 4] [--phi 0.45 0.5]
       [--gamma 0.01 0.1 1 10 100] [--preshear 1.0] [--window 1.5]
"""
from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import dataclasses  # noqa: E402
import math  # noqa: E402

import jax.numpy as jnp  # noqa: E402

from _common import advance_to, peak_rss_mb, write  # noqa: E402
from inverse import simfit as sf  # noqa: E402
from jaxsusp.closure import TABLE3  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402

OBS = ("eta", "mu_mean", "eta_contact", "reduced_stress")


def point(sim, scene, gamma, members, preshear, window):
    """Member means of OBS over the window at reduced shear rate gamma (Lc = 6 pi / Gamma)."""
    p = dataclasses.replace(sim.params, lc=jnp.asarray(6 * math.pi / gamma))
    vals, gmin = [], math.inf
    for m in range(members):
        x, _ = random_packing(scene.replace(seed=1000 + m))
        st = sim.init(x / scene.box_length)
        _, st, _ = advance_to(sim, st, p, preshear)
        _, st, cs = advance_to(sim, st, p, preshear + window)
        if not bool(cs.finite):
            raise RuntimeError(f"Gamma {gamma:g} member {m}: non-finite state")
        vals.append([float(cs.mean[o]) for o in OBS])
        gmin = min(gmin, float(cs.min_gap_over_hr))
    v = np.asarray(vals)
    return v.mean(0), v.std(0, ddof=1) / math.sqrt(members), gmin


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
    args = ap.parse_args()
    t0 = time.perf_counter()
    phis, gams, means, errs, laws, gaps = [], [], [], [], [], []
    for phi in args.phi:
        scene = Scene(phi=phi, n_particles=args.n, mu=("brizmer", 0.27, 0.35), reduced_shear_rate=1.0,
                      far_field=args.far_field)
        sim = make_simulation(scene)
        for g in args.gamma:
            t = time.perf_counter()
            mean, err, gmin = point(sim, scene, g, args.members, args.preshear, args.window)
            phis.append(phi), gams.append(g), means.append(mean), errs.append(err), laws.append(sim.params.friction_law)
            gaps.append(gmin)
            print(f"phi {phi} Gamma {g:g}: eta {mean[0]:.4g} +- {err[0]:.2g}, <mu> {mean[1]:.3f}, min gap {gmin:.3g} hr, "
                  f"{time.perf_counter() - t:.0f} s", flush=True)
    means, errs = np.asarray(means), np.asarray(errs)
    k = {o: i for i, o in enumerate(OBS)}
    sur = sf.Surrogate(phi=np.asarray(phis), control=("rate",) * len(phis), reduced_shear_rate=np.asarray(gams),
                       reduced_stress=means[:, k["reduced_stress"]], laws=tuple(laws),
                       values={o: means[:, k[o]] for o in OBS}, stderr={o: errs[:, k[o]] for o in OBS},
                       jacobian={}, jacobian_stderr={}, wrt=(), responses=(),
                       budget_member_strain=len(phis) * args.members * (args.preshear + args.window),
                       wall_s=time.perf_counter() - t0)
    cal = {
        "a: eta, Table 3 fixed": sf.calibrate_closure(sur, ("stress_scale",), observable="eta"),
        "b: <mu> (eq. 3.4)": sf.calibrate_closure(sur, ("stress_scale",), observable="mu_mean"),
        "c: eta, phi_m(0), phi_m(inf) free": sf.calibrate_closure(sur, ("stress_scale", "phi_m0", "phi_m_inf"), observable="eta"),
    }
    rows = []
    for i in range(sur.n_points):
        rows.append(dict(phi=float(sur.phi[i]), Gamma=float(sur.reduced_shear_rate[i]), reduced_stress=float(sur.reduced_stress[i]),
                         eta=float(sur.values["eta"][i]), eta_err=float(sur.stderr["eta"][i]),
                         mu_mean=float(sur.values["mu_mean"][i]), mu_mean_err=float(sur.stderr["mu_mean"][i]),
                         eta_contact=float(sur.values["eta_contact"][i]), min_gap_over_hr=gaps[i]))
    lines = ["| phi | Gamma | eta_S Gamma | eta_S | error | <mu> | error | contact part | min gap/hr |",
             "|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['phi']} | {r['Gamma']:g} | {r['reduced_stress']:.3g} | {r['eta']:.3g} | {r['eta_err']:.2g} | "
              f"{r['mu_mean']:.3f} | {r['mu_mean_err']:.2g} | {r['eta_contact']:.3g} | {r['min_gap_over_hr']:.3g} |" for r in rows]
    model = ("FCM far field + near-field correction (lubrication cut-off "
             f"{scene.resolved_lubrication_cutoff:g})" if args.far_field else "near-field model")
    lines += ["", f"Paper: 1.69 (Table 3: phi_m(0) = {TABLE3.phi_m0}, phi_m(inf) = {TABLE3.phi_m_inf}).", ""]
    fits = {}
    for name, c in cal.items():
        fits[name] = dict(free=list(c.free), values=[float(v) for v in c.values], stderr=[float(v) for v in c.stderr],
                          stderr_scaled=[float(v) for v in c.stderr_scaled], chi2=c.chi2, dof=c.dof, converged=c.converged,
                          identifiability={k: v for k, v in c.identifiability.items() if k in ("singular", "unidentified", "at_bound")})
        lines += [f"({name})", "", "```", c.summary(), "```", ""]
    lines.append(f"N = {args.n}, {args.members} members per point, pre-shear {args.preshear} strain, window "
                 f"{args.window} strain, automatic step; {model}. Errors: ensemble standard errors (members are "
                 f"independent packings); fit errors from the Gauss-Newton covariance. Total {time.perf_counter() - t0:.0f} s, "
                 f"peak RSS {peak_rss_mb():.0f} MiB.")
    write("calibrate_closure_far_field" if args.far_field else "calibrate_closure", dict(args=vars(args), points=rows, fits=fits, wall_s=time.perf_counter() - t0,
                                    budget_member_strain=sur.budget_member_strain), "\n".join(lines))


if __name__ == "__main__":
    main()
