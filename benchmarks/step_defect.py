"""The implicit step's defect (its error estimate) against the step, part by part.

For each scenario of benchmarks/step_convergence.py (phi = 0.45, N = 50) one
packing is pre-sheared --preshear strain with the default step; then, at
--states configurations --spacing strain apart along that run, one implicit
step is solved for each strain step in --dts and its defect is read
(Evaluation.info["step_error"] and its parts, jaxsusp.velocity.make_evaluate):
normal, tangential (sticking contacts and the Coulomb limit of sliding ones),
squeeze (lubrication's change over the step) and sliding (re-stick or turn
of contacts sliding at the start, left out of the error). Printed and
written: the mean over states of each part with its standard error, and the
log-log slope of the error between successive steps (1 for a first-order
scheme). Writes results/step_defect.{json,md}.

Usage: python benchmarks/step_defect.py [--scenarios brizmer_0.01 brizmer_1 brizmer_100 constant_0.01]
       [--seed 1000] [--states 12] [--dts 1.6e-5 6.25e-5 2.5e-4 1e-3 2e-3]
"""
import argparse
import math

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from _common import write  # noqa: E402
from jaxsusp.neighbours import advance_until  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402
from step_convergence import SCENARIOS  # noqa: E402

PARTS = ("step_error", "step_error_normal", "step_error_tangential", "step_error_squeeze", "step_error_sliding")


def scenario(name, args):
    scene = Scene(phi=args.phi, n_particles=args.n, seed=args.seed, **SCENARIOS[name])
    x, _ = random_packing(scene)
    pre = make_simulation(scene)
    _, st, _ = advance_until(pre, pre.init(x / scene.box_length), pre.params, args.preshear)
    probe = make_simulation(scene, step_tol=1.0)  # any step_tol: it only switches the estimate on
    values = {k: [] for k in PARTS}
    for _ in range(args.states):
        _, st, _ = advance_until(pre, st, pre.params, float(st.strain) + args.spacing)
        g = abs(float(st.rate))
        info = [probe.evaluate(st, probe.params, d / g).info for d in args.dts]
        for k in PARTS:
            values[k].append([float(i.get(k, np.nan)) for i in info])
    out = {}
    for k in PARTS:
        a = np.array(values[k])
        out[k] = dict(mean=a.mean(0).tolist(), sem=(a.std(0, ddof=1) / math.sqrt(len(a))).tolist())
    m = np.array(out["step_error"]["mean"])
    out["slopes"] = [float(np.log(m[i + 1] / m[i]) / np.log(args.dts[i + 1] / args.dts[i]))
                     for i in range(len(m) - 1)]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--phi", type=float, default=0.45)
    ap.add_argument("--preshear", type=float, default=0.5)
    ap.add_argument("--states", type=int, default=12)
    ap.add_argument("--spacing", type=float, default=0.01)
    ap.add_argument("--dts", type=float, nargs="+", default=[1.6e-5, 6.25e-5, 2.5e-4, 1e-3, 2e-3])
    ap.add_argument("--out", default="step_defect")
    args = ap.parse_args()
    results = {}
    table = ""
    for name in args.scenarios:
        res = results[name] = scenario(name, args)
        table += (f"\n### {name} (N = {args.n}, phi = {args.phi}, seed {args.seed}, {args.states} states "
                  f"{args.spacing} strain apart after {args.preshear})\n\n"
                  "| part | " + " | ".join(f"dt {d:g}" for d in args.dts) + " |\n"
                  "|---|" + "---|" * len(args.dts) + "\n")
        for k in PARTS:
            if all(np.isnan(res[k]["mean"])):
                continue
            table += (f"| {k.replace('step_error_', '') if k != 'step_error' else 'error'} | "
                      + " | ".join(f"{m:.3g} +- {e:.1g}" for m, e in zip(res[k]["mean"], res[k]["sem"])) + " |\n")
        table += "| slope of error | " + " | ".join(f"{s:.2f}" for s in res["slopes"]) + " | |\n"
        print(table, flush=True)
    write(args.out, {"args": vars(args), "results": results}, table)


if __name__ == "__main__":
    main()
