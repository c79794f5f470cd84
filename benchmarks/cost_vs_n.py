"""Cost of a time step against the number of particles (it must grow about linearly).

phi = 0.45, constant mu = 1, Gamma = 1, lubrication + contacts; each N is
pre-sheared by 0.05 strain (contacts form), then timed over --strain more.
Prints ms per step, CG iterations and the fitted log-log slope; writes
results/cost_vs_n.{json,md}.

Usage: python benchmarks/cost_vs_n.py [--n 100 300 1000 3000] [--strain 0.05] [--tag before]
"""
import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from _common import add_tag_argument, peak_rss_mb, tagged, write  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.neighbours import advance_until, capacity  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402


def advance(sim, st, target):
    _, new, cs = advance_until(sim, st, sim.params, target)
    return new, cs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, nargs="+", default=[100, 300, 1000, 3000])
    ap.add_argument("--strain", type=float, default=0.05)
    ap.add_argument("--phi", type=float, default=0.45)
    add_tag_argument(ap)
    args = ap.parse_args()
    out = []
    for n in args.n:
        scene = Scene(phi=args.phi, n_particles=n, mu=("constant", 1.0), reduced_shear_rate=1.0)
        x, _ = random_packing(scene)
        sim = make_simulation(scene)
        st = sim.init(x / scene.box_length)
        st, _ = advance(sim, st, 0.05)
        jax.block_until_ready(st.u)
        t0 = time.perf_counter()
        st, cs = advance(sim, st, 0.05 + args.strain)
        jax.block_until_ready(st.u)
        wall = time.perf_counter() - t0
        out.append(dict(N=n, steps=int(cs.steps), ms_per_step=1e3 * wall / int(cs.steps), us_per_particle_step=1e6 * wall / int(cs.steps) / n, cg_iterations_max=int(cs.max_iterations), pairs=capacity(st.nbrs)))
        print(out[-1], flush=True)
    ns = np.array([r["N"] for r in out], float)
    ms = np.array([r["ms_per_step"] for r in out])
    slope = float(np.polyfit(np.log(ns), np.log(ms), 1)[0]) if len(ns) > 1 else float("nan")
    table = "| N | steps | ms/step | us/(particle step) | max CG it | pair slots |\n|---|---|---|---|---|---|\n"
    table += "\n".join(f"| {r['N']} | {r['steps']} | {r['ms_per_step']:.3g} | {r['us_per_particle_step']:.3g} | {r['cg_iterations_max']} | {r['pairs']} |" for r in out)
    table += f"\n\nlog-log slope of ms/step against N: {slope:.2f} (1 = linear); peak RSS {peak_rss_mb():.0f} MiB"
    write(tagged("cost_vs_n", args.tag), {"rows": out, "slope": slope}, table)


if __name__ == "__main__":
    main()
