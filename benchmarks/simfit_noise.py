"""Noise of the simulation surrogate against system size and window length.

The simulation-based fit of Lc (inverse.simfit) is limited by the member-to-member
scatter of the window-averaged viscosity: sigma(ln Lc) ~ sd(ln eta) sqrt(2/M) / S,
S = d ln eta / d ln Lc (benchmarks/inverse_budget.py). This script measures
sd(ln eta) per member, at the reference parameters, for several N and window
lengths (primal only), from M members pre-sheared to the same strain, so that the
cost of a given sigma(ln Lc) can be read off:
members needed ~ 2 (sd / (S sigma))^2, cost ~ members x window x s/strain.

phi = 0.45, Brizmer friction, rate control Gamma = 3 (the better-determined
point of inverse_budget), fixed step dt = 5e-4 in the windows, automatic step in
the pre-shear.

Writes benchmarks/results/simfit_noise.{json,md}.

Usage: python benchmarks/simfit_noise.py [--n 40 160] [--members 8] [--windows 0.05 0.5]
"""
from __future__ import annotations

import argparse
import math
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from _common import write  # noqa: E402
from inverse import simfit as sf  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402

GAMMA = 3.0
DT = 5e-4
RELAX = 0.01


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[40, 160])
    ap.add_argument("--members", type=int, default=8)
    ap.add_argument("--windows", type=float, nargs="+", default=[0.05, 0.5])
    ap.add_argument("--preshear", type=float, default=0.5)
    args = ap.parse_args()
    rows = []
    for n in args.n:
        scene = Scene(phi=0.45, n_particles=n, mu=("brizmer",), reduced_shear_rate=GAMMA, dt=DT)
        t0 = time.perf_counter()
        ens = sf.presheared_ensemble(scene, args.members, args.preshear, seed0=300, preshear_step="auto")
        t_pre = time.perf_counter() - t0
        for w in args.windows:
            r = sf.window_response(ens, None, w, relax=RELAX, wrt=())
            vals = r.member_values[:, 0]
            steps = float(np.mean(r.steps))
            rows.append(dict(N=n, window=w, members=int(vals.size), eta=float(vals.mean()),
                             eta_err=float(vals.std(ddof=1) / math.sqrt(vals.size)),
                             sd_log_eta=float(np.std(np.log(vals), ddof=1)),
                             wall_s=r.wall_s, s_per_member_strain=r.wall_s / (vals.size * (w + RELAX)),
                             steps_per_member=steps, preshear_s=t_pre))
            print(rows[-1], flush=True)
    table = ["| N | window (strain) | members | <eta> | sd(ln eta) per member | wall s | s per member-strain |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        table.append(f"| {r['N']} | {r['window']} | {r['members']} | {r['eta']:.2f} +- {r['eta_err']:.2f} | "
                     f"{r['sd_log_eta']:.3f} | {r['wall_s']:.0f} | {r['s_per_member_strain']:.1f} |")
    table += ["", f"phi = 0.45, Brizmer law, Gamma = {GAMMA}, pre-shear {args.preshear} (automatic step), "
              f"relax {RELAX}, windows at dt = {DT}. sd(ln eta) has a relative error of about "
              f"1/sqrt(2 (M - 1)) = {1 / math.sqrt(2 * (args.members - 1)):.2f}."]
    write("simfit_noise", {"rows": rows, "gamma": GAMMA, "dt": DT, "preshear": args.preshear}, "\n".join(table))


if __name__ == "__main__":
    main()
