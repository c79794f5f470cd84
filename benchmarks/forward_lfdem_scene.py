"""Forward-simulator benchmark on the LF-DEM reference scene.

N = 200, phi = 0.45, constant mu = 1, rate-controlled (Gamma = 1: normal
stiffness ~6000 F0/a1, about LF-DEM's kn = 5000), lubrication + contacts,
2 strain units. Prints wall time (compile excluded and included), steps,
strain per second, CG iterations and peak memory; writes
results/forward_lfdem_scene.{json,md}. LF-DEM takes about 40 s for this on a
2-core machine like ours (measured; benchmarks/README.md).

The scene's default step (step_tol 0.01 with the consistent implicit step,
docs/numerics.md) unless: --step-tol T runs the error-controlled step at T
(make_simulation(step_tol=T); results/forward_lfdem_scene_step_tol_T.*);
--rules runs the step rules without error control and without the consistent
step's options (the default before 2026-12-18; results/forward_lfdem_scene_rules.*).
--solver gmres solves the consistent step's non-symmetric system by restarted
GMRES instead of BiCGStab (results/..._solver_gmres.*). --tag TAG appends _TAG to the name (runs of other code, e.g.
PYTHONPATH=<worktree of an older commit>, side by side).

--preconditioner two_level [--coarse-cells C] uses jaxsusp.two_level for the
near-field solve.

Usage: python benchmarks/forward_lfdem_scene.py [--strain 2] [--n 200] [--step-tol 0.01 | --rules] [--solver gmres]
       [--preconditioner two_level --coarse-cells 3] [--tag before]
"""
import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from _common import add_tag_argument, peak_rss_mb, tagged, write  # noqa: E402
from jaxsusp.neighbours import advance_until, capacity  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.stats import block_average  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--strain", type=float, default=2.0)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--phi", type=float, default=0.45)
    ap.add_argument("--seed", type=int, default=0, help="seed of the initial packing (another realisation of the scene)")
    ap.add_argument("--integrator", default="implicit", choices=["implicit", "euler", "adaptive"])
    ap.add_argument("--step-tol", type=float, default=None)
    add_tag_argument(ap)
    ap.add_argument("--solver", default=None, choices=["bicgstab", "gmres"],
                    help="the solver of the consistent step's non-symmetric system (make_simulation's "
                         "nonsymmetric_solver; default bicgstab); results/..._solver_S.*")
    ap.add_argument("--preconditioner", default=None, choices=["block_jacobi", "two_level"],
                    help="the near-field preconditioner (make_simulation's; default block Jacobi)")
    ap.add_argument("--coarse-cells", type=int, default=None, help="cells per side of two_level")
    ap.add_argument("--coarse-motions", type=int, default=None, choices=[3, 6],
                    help="two_level's coarse space: the cells' rigid motions (6, the default) or translations (3)")
    ap.add_argument("--rules", action="store_true",
                    help="the step rules without the consistent step (step_tol 'rules', load_coupling and "
                         "lubrication_midpoint off)")
    args = ap.parse_args()
    if args.rules and args.step_tol is not None:
        ap.error("--rules and --step-tol: give one")
    scene = Scene(phi=args.phi, n_particles=args.n, mu=("constant", 1.0), reduced_shear_rate=1.0, integrator=args.integrator,
                  seed=args.seed)
    x, _ = random_packing(scene)
    t0 = time.perf_counter()
    if args.rules:
        kw = dict(step_tol="rules", load_coupling=False, lubrication_midpoint=False)
    else:
        kw = {} if args.step_tol is None else dict(step_tol=args.step_tol)
    if args.solver is not None:
        kw["nonsymmetric_solver"] = args.solver
    if args.preconditioner is not None:
        kw["preconditioner"] = args.preconditioner
    if args.coarse_cells is not None:
        kw["coarse_cells"] = args.coarse_cells
    if args.coarse_motions is not None:
        kw["coarse_motions"] = args.coarse_motions
    sim = make_simulation(scene, **kw)
    st = sim.init(x / scene.box_length)
    # Compile on a tiny chunk (a first call of the same jitted function).
    st, cs = sim.advance(st, sim.params, 1e-4)
    jax.block_until_ready(st.u)
    t_compile = time.perf_counter() - t0
    chunk = 0.05
    steps = 0
    iters = []
    total_iterations = 0
    etas = []
    t1 = time.perf_counter()
    target = 1e-4
    width = capacity(st.nbrs)
    while target < args.strain - 1e-12:
        target = min(target + chunk, args.strain)
        start, st, cs = advance_until(sim, st, sim.params, target)
        if capacity(start.nbrs) != width:
            width = capacity(start.nbrs)
            print(f"  neighbour buffer overflow: reallocated to {width} pair slots", flush=True)
        steps += int(cs.steps)
        total_iterations += int(cs.total_iterations)
        print(f"  strain {target:.3f}: {int(cs.steps)} steps, max CG iterations {int(cs.max_iterations)}, "
              f"eta {float(cs.mean['eta']):.3g}, Z {float(cs.mean['contact_number']):.2f}, "
              f"{time.perf_counter() - t1:.1f} s", flush=True)
        iters.append(int(cs.max_iterations))
        etas.append(float(cs.mean["eta"]))
    jax.block_until_ready(st.u)
    wall = time.perf_counter() - t1
    rows = {
        "N": args.n,
        "phi": args.phi,
        "strain": args.strain,
        "integrator": args.integrator,
        "step_tol": args.step_tol,
        "rules": args.rules,
        "nonsymmetric_solver": args.solver or "bicgstab",
        "preconditioner": args.preconditioner or "block_jacobi",
        "coarse_cells": args.coarse_cells,
        "coarse_motions": args.coarse_motions,
        "compile_s": t_compile,
        "wall_s": wall,
        "wall_including_compile_s": wall + t_compile,
        "steps": steps,
        "strain_per_s": args.strain / wall,
        "ms_per_step": 1e3 * wall / max(steps, 1),
        "cg_iterations_max": max(iters),
        "cg_iterations_mean": total_iterations / max(steps, 1),
        "seed": args.seed,
        "eta_mean_last_half": float(np.mean(etas[len(etas) // 2 :])),
        # Of the 0.05-strain chunk means, corrected for their correlation (blocking).
        "eta_stderr_last_half": float(block_average(np.array(etas[len(etas) // 2 :]), min_blocks=4).stderr),
        "peak_rss_MiB": peak_rss_mb(),
        "lfdem_reference_s": 40.0,
    }
    table = "| quantity | value |\n|---|---|\n" + "\n".join(f"| {k} | {v:.4g} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in rows.items())
    name = "forward_lfdem_scene" + ("_rules" if args.rules else "" if args.step_tol is None else f"_step_tol_{args.step_tol:g}")
    name += "" if args.solver is None else f"_solver_{args.solver}"
    write(tagged(name, args.tag), rows, table)


if __name__ == "__main__":
    main()
