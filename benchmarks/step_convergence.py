"""Bias of the time step in what users measure, against a converged fixed step, paired.

Scenarios (--scenarios): Brizmer law at Gamma = 0.01, 1 and 100, and constant
mu = 1 at Gamma = 0.01; phi = 0.45, N = 50 (--n), rate control. For each of
--seeds packings the scene is pre-sheared --preshear strain with the default
automatic step; from that one saved state every method then runs --window
strain:
- fixed dt (strain per step) down to --ref-dt, the reference (1.6e-5);
- the automatic step as it is (rules: strain, gaps, elastic compression);
- the error-controlled step at several step_tol (make_simulation(step_tol=));
- with --load-coupling, each automatic method again with the load coupling
  (make_simulation(load_coupling=True)); with --midpoint, again with
  lubrication at the midpoint, alone and with the coupling
  (docs/numerics.md "Consistent implicit step");
- each with cg_tol as given (--cg-tol; the solve's own error is part of
  "converged": benchmarks/solver_tolerance.py shows that it matters at low
  Gamma).
Printed and written: per method, the mean over packings of eta, <mu> and the
sliding fraction, their paired difference from the reference (mean and its
standard error over packings, relative to the reference mean), steps, and
wall time; and the error (|bias| + its error) against wall time
(results/step_convergence.png). Writes results/step_convergence.{json,md}.

--reuse FILE takes the reference's rows (or those of --reuse-labels) from
FILE, an earlier results JSON of this script with the same --n, --phi,
--preshear, --window, --cg-tol and seeds, instead of running it again: the
reference costs most of the time. Everything else is run (and timed) anew.
The reused labels are listed in the output JSON ("reused").

Usage: python benchmarks/step_convergence.py [--scenarios brizmer_0.01 brizmer_1 brizmer_100 constant_0.01]
       [--seeds 1000 1001 1002 1003 1004] [--window 0.25] [--step-tols 1e-2 3e-3 1e-3]
       [--fixed-dts 2.5e-4 6.25e-5] [--ref-dt 1.6e-5] [--load-coupling] [--midpoint] [--consistent-only] [--reuse results/step_convergence.json]
       [--out step_convergence]
"""
import argparse
import json
import math
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from _common import RESULTS, write  # noqa: E402
from jaxsusp.neighbours import advance_until  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402

SCENARIOS = {
    "brizmer_0.01": dict(mu=("brizmer",), reduced_shear_rate=0.01),
    "brizmer_1": dict(mu=("brizmer",), reduced_shear_rate=1.0),
    "brizmer_100": dict(mu=("brizmer",), reduced_shear_rate=100.0),
    "constant_0.01": dict(mu=("constant", 1.0), reduced_shear_rate=0.01),
}
QUANTITIES = ("eta", "mu_mean", "sliding_fraction")


# Without the consistent step's options (the scene's default has them).
PLAIN = {"load_coupling": False, "lubrication_midpoint": False}


def methods(args):
    out = [(f"fixed dt {args.ref_dt:g}", dict(dt=args.ref_dt), PLAIN)]
    out += [(f"fixed dt {dt:g}", dict(dt=dt), PLAIN) for dt in args.fixed_dts]
    auto = [("automatic (rules)", {"step_tol": "rules"}, {})]
    auto += [(f"step_tol {tol:g}", {}, dict(step_tol=tol)) for tol in args.step_tols]
    both = {"load_coupling": True, "lubrication_midpoint": True}
    variants = [("", PLAIN)]
    if args.load_coupling:
        variants.append((" + load coupling", {"load_coupling": True}))
    if args.midpoint:
        variants += [(" + midpoint", {"lubrication_midpoint": True}), (" + coupling + midpoint", both)]
    if args.consistent_only:
        # The rules without the options stay as the baseline (today's steps).
        out.append(("automatic (rules)", {"step_tol": "rules"}, PLAIN))
        variants = [(" + coupling + midpoint", both)]
    return out + [(label + suffix, scene_kw, {**kw, **extra}) for suffix, extra in variants for label, scene_kw, kw in auto]


def run_window(scene, state, sim_kw, window, cg_tol):
    sim = make_simulation(scene, cg_tol=cg_tol, **sim_kw)
    # Compile outside the timing (a first, tiny advance of the same function).
    _, warm, _ = advance_until(sim, state, sim.params, float(state.strain) + 1e-6)
    jax.block_until_ready(warm.u)
    t0 = time.perf_counter()
    _, st, cs = advance_until(sim, state, sim.params, float(state.strain) + window)
    jax.block_until_ready(st.u)
    wall = time.perf_counter() - t0
    return {**{q: float(cs.mean[q]) for q in QUANTITIES}, "steps": int(cs.steps), "rejected": int(cs.rejected),
            "wall_s": wall, "finite": bool(cs.finite)}


def reusable(args):
    """{scenario: {label: rows}} of --reuse, checked against these settings."""
    if not args.reuse:
        return {}
    with open(args.reuse) as f:
        old = json.load(f)
    same = ("n", "phi", "preshear", "window", "cg_tol", "seeds")
    diff = [k for k in same if old["args"][k] != vars(args)[k]]
    if diff:
        raise SystemExit(f"--reuse {args.reuse}: its {', '.join(diff)} differ from this run's")
    labels = args.reuse_labels or [methods(args)[0][0]]
    return {res["scenario"]: {k: v for k, v in res["rows"].items() if k in labels} for res in old["results"]}


def scenario(name, args, reuse):
    base = Scene(phi=args.phi, n_particles=args.n, **SCENARIOS[name])
    rows = {m[0]: [] for m in methods(args)}
    reused = [label for label in rows if label in reuse.get(name, {})]
    for label in reused:
        rows[label] = reuse[name][label]
    for seed in args.seeds:
        if len(reused) == len(rows):
            break
        scene = base.replace(seed=seed)
        x, _ = random_packing(scene)
        # The rules without the options, as in every run of this script (states comparable across runs).
        pre = make_simulation(scene.replace(step_tol="rules"), cg_tol=args.cg_tol, **PLAIN)
        _, st, _ = advance_until(pre, pre.init(x / scene.box_length), pre.params, args.preshear)
        for label, scene_kw, sim_kw in methods(args):
            if label in reused:
                continue
            r = run_window(scene.replace(**scene_kw) if scene_kw else scene, st, sim_kw, args.window, args.cg_tol)
            rows[label].append(r)
            print(f"{name} seed {seed} {label}: " + ", ".join(f"{k} {v:.5g}" if isinstance(v, float) else f"{k} {v}"
                                                           for k, v in r.items()), flush=True)
    ref = rows[methods(args)[0][0]]
    summary = []
    for label, rs in rows.items():
        s = dict(method=label, steps=float(np.mean([r["steps"] for r in rs])),
                 wall_s=float(np.mean([r["wall_s"] for r in rs])), all_finite=all(r["finite"] for r in rs))
        for q in QUANTITIES:
            vals = np.array([r[q] for r in rs])
            diff = vals - np.array([r[q] for r in ref])
            scale = abs(np.mean([r[q] for r in ref])) or 1.0
            s[q] = float(vals.mean())
            s[q + "_bias"] = float(diff.mean() / scale)
            s[q + "_bias_err"] = float(diff.std(ddof=1) / math.sqrt(len(diff)) / scale) if len(diff) > 1 else float("nan")
        summary.append(s)
    return dict(scenario=name, rows=rows, summary=summary, reused=reused)


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 3.6), squeeze=False)
    for ax, res in zip(axes[0], results):
        for s in res["summary"][1:]:
            err = abs(s["eta_bias"]) + s["eta_bias_err"]
            marker = "s" if s["method"].startswith("fixed") else ("o" if s["method"].startswith("step_tol") else "^")
            ax.loglog(s["wall_s"], max(err, 1e-5), marker, label=s["method"])
        ax.set_title(res["scenario"])
        ax.set_xlabel("wall time per window (s)")
        ax.set_ylabel("|eta bias| + its error (relative)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002, 1003, 1004])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--phi", type=float, default=0.45)
    ap.add_argument("--preshear", type=float, default=0.5)
    ap.add_argument("--window", type=float, default=0.25)
    ap.add_argument("--step-tols", type=float, nargs="*", default=[])
    ap.add_argument("--fixed-dts", type=float, nargs="*", default=[2.5e-4, 6.25e-5])
    ap.add_argument("--ref-dt", type=float, default=1.6e-5)
    ap.add_argument("--cg-tol", type=float, default=1e-6)
    ap.add_argument("--load-coupling", action="store_true",
                    help="also run every automatic method with the sliding contacts' load coupling "
                         "(make_simulation(load_coupling=True))")
    ap.add_argument("--midpoint", action="store_true",
                    help="also run every automatic method with lubrication at the midpoint, alone and with "
                         "the load coupling (make_simulation(lubrication_midpoint=True))")
    ap.add_argument("--consistent-only", action="store_true",
                    help="run the automatic methods only with both options (--midpoint's last variant), "
                         "and the rules without them as the baseline")
    ap.add_argument("--reuse", default=None)
    ap.add_argument("--reuse-labels", nargs="*", default=None,
                    help="method labels taken from --reuse (default: the reference only)")
    ap.add_argument("--out", default="step_convergence")
    args = ap.parse_args()
    reuse = reusable(args)
    results = [scenario(name, args, reuse) for name in args.scenarios]
    table = ""
    for res in results:
        table += (f"\n### {res['scenario']} (N = {args.n}, phi = {args.phi}, {len(args.seeds)} packings, "
                  f"window {args.window} strain after {args.preshear}; reference {res['summary'][0]['method']})\n\n"
                  "| method | steps | wall s | eta | eta bias | <mu> bias | sliding fraction | sliding bias |\n"
                  "|---|---|---|---|---|---|---|---|\n")
        for s in res["summary"]:
            mark = " (reused: steps and wall s from --reuse's run)" if s["method"] in res.get("reused", []) else ""
            table += (f"| {s['method']}{mark} | {s['steps']:.0f} | {s['wall_s']:.2f} | {s['eta']:.4g} | "
                      f"{100 * s['eta_bias']:+.2f} +- {100 * s['eta_bias_err']:.2f} % | "
                      f"{100 * s['mu_mean_bias']:+.2f} +- {100 * s['mu_mean_bias_err']:.2f} % | "
                      f"{s['sliding_fraction']:.3f} | {100 * s['sliding_fraction_bias']:+.1f} +- "
                      f"{100 * s['sliding_fraction_bias_err']:.1f} % |" + ("" if s["all_finite"] else " NOT FINITE") + "\n")
    os.makedirs(RESULTS, exist_ok=True)
    plot(results, os.path.join(RESULTS, args.out + ".png"))
    write(args.out, {"args": vars(args), "results": results}, table)
    print(json.dumps({"png": os.path.join(RESULTS, args.out + ".png")}))


if __name__ == "__main__":
    main()
