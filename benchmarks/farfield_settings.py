"""The far-field solve's settings against its cost, at fixed states, interleaved.

One far-field velocity solve (sim.evaluate, jitted) at the same state for each
setting of jaxsusp.farfield.far_field_model (coarse iterations, coarse grid,
coarse window tolerance, the inner near-field PCG's tolerance and cap), and the
near-field solve of the same state; all compiled first, then timed in turns
(--rounds rounds, best of them), so that a noisy machine slows every setting
alike. Prints ms per solve, outer GMRES iterations, fine and coarse FFT round
trips, contacts, and the velocity's distance to the default setting's (every
setting solves the same system to gmres_tol: the distance is the tolerance,
not an error). Writes results/farfield_settings.{json,md}.

States: --states "N,phi,strain" triples; constant mu 0.5, Gamma 1, from a
random packing sheared that strain with the far field (the default: a
contact-free N = 200, phi 0.4 state and a contact-rich N = 300, phi 0.5 one).

Usage: python benchmarks/farfield_settings.py [--rounds 10] [--states 200,0.4,0.004 300,0.5,0.1] [--tag TAG]
"""
from __future__ import annotations

import argparse

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from _common import add_tag_argument, best_in_turns, compiled_evaluate, tagged, write  # noqa: E402
from jaxsusp import farfield, packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402

SETTINGS = {
    "default": {},
    "coarse_iterations 6": dict(coarse_iterations=6),
    "coarse_iterations 8": dict(coarse_iterations=8),
    "coarse_iterations 12": dict(coarse_iterations=12),
    "coarse grid 18 per side": dict(coarse_grid=18),
    "coarse_window_tol 0.05": dict(coarse_window_tol=0.05),
    "precondition_tol 0.3": dict(precondition_tol=0.3),
    "precondition_tol 0.8": dict(precondition_tol=0.8),
    "precondition_maxiter 1": dict(precondition_maxiter=1),
    "precondition_maxiter 0 (block Jacobi)": dict(precondition_maxiter=0),
    "one level": dict(coarse_grid=None),
}


def build(scene, options, state=None, positions=None, strain=0.0):
    """_common.compiled_evaluate with the far-field model built with ``options``."""
    original = farfield.far_field_model
    farfield.far_field_model = lambda *a, **k: original(*a, **{**k, **options})
    try:
        return compiled_evaluate(scene, state, positions, strain)
    finally:
        farfield.far_field_model = original


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--states", nargs="+", default=["200,0.4,0.004", "300,0.5,0.1"])
    add_tag_argument(ap)
    args = ap.parse_args()
    rows, table = [], []
    for spec in args.states:
        n, phi, strain = int(spec.split(",")[0]), float(spec.split(",")[1]), float(spec.split(",")[2])
        scene = Scene(phi, n_particles=n, far_field=True, mu=("constant", 0.5), reduced_shear_rate=1.0, seed=3)
        positions, _ = packing.random_packing(scene)
        # The default setting's run reaches the state; every setting and the near field solve at it.
        runs = {"default": build(scene, {}, positions=positions, strain=strain)}
        state = runs["default"][1]
        runs.update({name: build(scene, opts, state=state) for name, opts in SETTINGS.items() if name != "default"})
        runs["near field only"] = compiled_evaluate(scene.replace(far_field=False), state)
        best = best_in_turns(runs, args.rounds)
        ref = np.asarray(runs["default"][3].v)
        table += [f"N = {n}, phi = {phi}, after {strain} strain (constant mu 0.5, Gamma 1), best of {args.rounds}:", "",
                  "| setting | ms per solve | x default | GMRES it. | FFT trips | coarse trips | contacts | |dV|/|V| to default |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, (_, _, _, e) in runs.items():
            i = e.info
            row = dict(N=n, phi=phi, strain=strain, setting=name, ms=1e3 * best[name],
                       iterations=int(i["iterations"]), fft_round_trips=int(i.get("fft_round_trips", 0)),
                       coarse_round_trips=int(i.get("coarse_round_trips", 0)), contacts=int(i["n_contacts"]),
                       distance=float(np.linalg.norm(np.asarray(e.v) - ref) / np.linalg.norm(ref)))
            rows.append(row)
            table.append(f"| {name} | {row['ms']:.1f} | {best[name] / best['default']:.2f} | {row['iterations']} | "
                         f"{row['fft_round_trips']} | {row['coarse_round_trips']} | {row['contacts']} | "
                         f"{row['distance']:.1e} |")
            print(row, flush=True)
        table.append("")
    table.append("The near-field row solves the near-field model at the same state (its |dV| is the far field's "
                 "share of the velocities, not an error).")
    write(tagged("farfield_settings", args.tag), {"rows": rows}, "\n".join(table))


if __name__ == "__main__":
    main()
