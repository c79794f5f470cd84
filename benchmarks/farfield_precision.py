"""The far field's FCM grids in single precision: time per step and what it moves.

jaxsusp.farfield.far_field_model has two grids: the fine one, whose round
trips give the solution, and the coarse one of the two-level preconditioner
(docs/numerics.md "Far field: GMRES"). Either can do its arithmetic
(spreading, FFTs, interpolation) in float32 (fcm.fcm_solver(precision=...)).
This script builds three programs of one far-field scene in one process:

* "double": both grids float64 (the default before 2026-12-24);
* "coarse single": the coarse grid float32 (the default since);
* "all single": both float32 (make_simulation(fcm_precision="float32")),

shears the packing with the first, then runs the same --strain from that
state --repeats times per program, in turns (_common.interleaved_runs): steps,
iterations, eta and the largest change of a fractional position against
"double" over that stretch. Prints and writes
results/farfield_precision[_TAG].{json,md}: best and median ms per step and
the median of the per-turn ratios to "double".

Usage: python benchmarks/farfield_precision.py [--cases 200:0.4 1000:0.4 300:0.5]
       [--strain 0.02] [--repeats 6] [--tag TAG]
"""
from __future__ import annotations

import argparse
import functools

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from _common import add_tag_argument, interleaved_runs, tagged, write  # noqa: E402

from jaxsusp import farfield, packing, simulate  # noqa: E402
from jaxsusp.neighbours import advance_until  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402

VARIANTS = (("double", "float64", "float64"), ("coarse single", "float64", "float32"),
            ("all single", "float32", "float32"))


def programs(scene):
    """One Simulation per VARIANTS entry: the fine grid's precision through
    make_simulation(fcm_precision=...), the coarse grid's by far_field_model's
    default, patched (the program cache is cleared before each build, so that each
    is compiled with its own)."""
    build = farfield.far_field_model
    sims = []
    try:
        for _, grid, coarse in VARIANTS:
            farfield.far_field_model = functools.partial(build, coarse_precision=coarse)
            simulate._compiled.cache_clear()
            sims.append(simulate.make_simulation(scene, fcm_precision=grid))
    finally:
        farfield.far_field_model = build
        simulate._compiled.cache_clear()
    return sims


def measure(n, phi, preshear, strain, repeats):
    scene = Scene(phi, n_particles=n, far_field=True, mu=("constant", 0.5), reduced_shear_rate=1.0, seed=3)
    x, _ = packing.random_packing(scene)
    sims = programs(scene)
    _, st, _ = advance_until(sims[0], sims[0].init(x / scene.box_length), sims[0].params, preshear)
    runs = interleaved_runs(sims, st, strain, repeats)
    ms0, end0, _ = runs[0]
    rows = []
    for (name, grid, coarse), (ms, end, cs) in zip(VARIANTS, runs):
        du = np.abs(np.asarray(end.u) - np.asarray(end0.u))
        rows.append({"N": n, "phi": phi, "variant": name, "fine_grid": grid, "coarse_grid": coarse,
                     "ms_best": float(ms.min()), "ms_median": float(np.median(ms)),
                     "ratio_median": float(np.median(ms / ms0)), "steps": int(cs.steps),
                     "iterations": int(cs.total_iterations), "eta": float(cs.mean["eta"]),
                     "max_du": float(np.minimum(du, 1.0 - du).max())})
        print(rows[-1], flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", nargs="+", default=["200:0.4", "1000:0.4", "300:0.5"],
                    help="N:phi (phi 0.5 is sheared 0.1 strain first so that contacts form)")
    ap.add_argument("--strain", type=float, default=0.02)
    ap.add_argument("--repeats", type=int, default=6)
    add_tag_argument(ap)
    args = ap.parse_args()
    rows = []
    for case in args.cases:
        n, phi = case.split(":")
        phi = float(phi)
        rows += measure(int(n), phi, 0.1 if phi >= 0.5 else 0.004, args.strain, args.repeats)
    table = ("| N | phi | fine / coarse grid | ms/step best | median | x double (median of turns) | steps | "
             "GMRES it. | eta | largest change of a fractional position |\n|---|---|---|---|---|---|---|---|---|---|\n")
    table += "\n".join(
        f"| {r['N']} | {r['phi']} | {r['fine_grid']} / {r['coarse_grid']} | {r['ms_best']:.1f} | {r['ms_median']:.1f} | "
        f"{r['ratio_median']:.3f} | {r['steps']} | {r['iterations']} | {r['eta']:.10g} | {r['max_du']:.1e} |"
        for r in rows)
    table += (f"\n\nconstant mu 0.5, Gamma 1; {args.strain} strain per turn after the pre-shear (0.004, or 0.1 at "
              f"phi >= 0.5), {args.repeats} turns per program, interleaved, in one process.")
    write(tagged("farfield_precision", args.tag), {"rows": rows}, table)


if __name__ == "__main__":
    main()
