"""Far-field viscosity against the paper's closure and against the near-field model.

For phi in {0.40, 0.45, 0.50} and the friction laws mu = 0, mu = 1 and the
Brizmer law, rate control at Gamma = 1, N particles (default 200, bidisperse
1:1.4): one run with the far field (FCM + lubrication correction, the paper's
hydrodynamics) and one with the near field only (the LF-DEM model), from the
same random packing. eta is block-averaged over the steady window (errors:
jaxsusp.stats.block_average); the closure is eq. 3.1 with Table 3 for
constant mu and eq. 3.3 (self-consistent, Brizmer law) for the Brizmer scene
(jaxsusp.closure.viscosity, viscosity_vs_rate).

Each run writes an HDF5 run file under --runs (default
benchmarks/results/farfield_viscosity_runs, not committed) and a finished run
is read back instead of rerun, so a killed campaign resumes where it stopped.
Points can be split over processes (--points i j ...), each writing its own
part file; --collect merges the parts into results/farfield_viscosity.{json,md}.

Usage:
  python benchmarks/farfield_viscosity.py [--n 200] [--strain 2.5] [--steady-from 0.5]
      [--points 0 1 2 ...] [--part NAME]
  python benchmarks/farfield_viscosity.py --collect
"""
from __future__ import annotations

import argparse
import glob
import json
import os

import jax

jax.config.update("jax_enable_x64", True)

from _common import RESULTS, write  # noqa: E402
from jaxsusp import closure  # noqa: E402
from jaxsusp.runner import run  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402

PHIS = (0.40, 0.45, 0.50)
LAWS = {"mu=0": ("constant", 0.0), "mu=1": ("constant", 1.0), "Brizmer": ("brizmer",)}


def points():
    """(phi, law name, far field) of every run, far-field runs last (the costly ones)."""
    return [(phi, law, far) for far in (False, True) for phi in PHIS for law in LAWS]


def closure_value(phi: float, law: str) -> float:
    if law == "Brizmer":
        return float(closure.viscosity_vs_rate(phi, 1.0))
    return float(closure.viscosity(phi, LAWS[law][1]))


def one_run(phi, law, far, args):
    scene = Scene(phi=phi, n_particles=args.n, mu=LAWS[law], reduced_shear_rate=1.0, far_field=far,
                  strain=args.strain, output_every=0.05, seed=args.seed)
    os.makedirs(args.runs, exist_ok=True)
    path = os.path.join(args.runs, f"phi{phi:.2f}_{law.replace('=', '')}_{'far' if far else 'near'}.h5")
    resume = os.path.exists(path)
    r = run(scene, out=path, resume=resume, progress=False, steady_from=args.steady_from)
    s = r.summary
    return dict(phi=phi, law=law, far_field=far, n=args.n, strain=float(r.timeseries["strain"][-1]),
                eta=s["eta"].mean, eta_err=s["eta"].stderr, eta_hydro=s["eta_hydro"].mean,
                eta_contact=s["eta_contact"].mean, mu_mean=s["mu_mean"].mean if "mu_mean" in s else None,
                steps=r.steps, wall_s=r.wall_s, resumed=resume, closure=closure_value(phi, law))


def collect():
    rows = []
    for part in sorted(glob.glob(os.path.join(RESULTS, "farfield_viscosity_part_*.json"))):
        with open(part) as f:
            rows += json.load(f)["rows"]
    by = {(r["phi"], r["law"], r["far_field"]): r for r in rows}
    table = ["| phi | law | eta far field | error | eta near field | error | far / near | "
             "closure (Table 3) | far / closure | far: steps, wall s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for phi in PHIS:
        for law in LAWS:
            f, n = by.get((phi, law, True)), by.get((phi, law, False))
            if f is None and n is None:
                continue

            def cell(r, key, fmt):
                return fmt.format(r[key]) if r is not None else "not run"

            ratio = f"{f['eta'] / n['eta']:.3f}" if f and n else "-"
            c = (f or n)["closure"]
            fc = f"{f['eta'] / c:.3f}" if f else "-"
            cost = f"{f['steps']}, {f['wall_s']:.0f}" if f else "-"
            table.append(f"| {phi:.2f} | {law} | {cell(f, 'eta', '{:.3g}')} | {cell(f, 'eta_err', '{:.2g}')} | "
                         f"{cell(n, 'eta', '{:.3g}')} | {cell(n, 'eta_err', '{:.2g}')} | {ratio} | {c:.3g} | "
                         f"{fc} | {cost} |")
    any_row = rows[0] if rows else {}
    table += ["", f"N = {any_row.get('n')}, Gamma = 1, strain {any_row.get('strain')} per run, averages "
              "from the steady window (block errors); closure: eq. 3.1 with Table 3 (constant mu) and "
              "eq. 3.3 with the Brizmer law (Brizmer scene)."]
    write("farfield_viscosity", {"rows": rows}, "\n".join(table))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--strain", type=float, default=2.5)
    ap.add_argument("--steady-from", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--points", type=int, nargs="*", default=None, help="indices into the point list")
    ap.add_argument("--part", default="all")
    ap.add_argument("--runs", default=os.path.join(RESULTS, "farfield_viscosity_runs"))
    ap.add_argument("--collect", action="store_true")
    args = ap.parse_args()
    if args.collect:
        collect()
        return
    todo = points()
    chosen = range(len(todo)) if args.points is None else args.points
    part = os.path.join(RESULTS, f"farfield_viscosity_part_{args.part}.json")
    rows = []
    for i in chosen:
        rows.append(one_run(*todo[i], args))
        print(rows[-1], flush=True)
        with open(part, "w") as f:
            json.dump({"rows": rows, "args": vars(args)}, f, indent=2, default=float)


if __name__ == "__main__":
    main()
