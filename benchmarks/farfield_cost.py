"""Cost of the far field (FCM + lubrication/contact correction) against the
near-field-only solve, and the viscosity with the far field on and off.

Per-step cost: wall time per implicit step of sim.advance (compile excluded),
GMRES iterations and FFT round trips per step, fine grid and coarse grid of the
two-level preconditioner (from sim.evaluate at the end state); the round trip
is timed on the far-field model's own windows. The far-field / near-field ratio
per N and the log-log slope of the far-field cost against N are printed.
Viscosity: short runs (strain given in the table) from the same packing with
far field on and off; the errors are statistical (short runs, few particles:
read them as an indication, not a converged rheology).

Before/after a change: run the same script with PYTHONPATH pointing at the old
tree and --name farfield_cost_before (both tables come from the same machine,
back to back).

Usage: python benchmarks/farfield_cost.py [--quick] [--n 100 200 1000 3000] [--name NAME]
       [--strain 0.01] [--repeats 1] [--no-viscosity] [--fcm-precision float64|float32]
"""
from __future__ import annotations

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from _common import write  # noqa: E402
from jaxsusp.neighbours import advance_until  # noqa: E402

from jaxsusp import farfield, neighbours, packing, simulate  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402


def _time_round_trip(solver, x, radii, offset, repeats):
    win = solver.windows(x, radii, offset)
    rng = np.random.default_rng(0)
    f, t = (jax.numpy.asarray(rng.normal(size=x.shape)) for _ in range(2))
    s = jax.numpy.zeros((x.shape[0], 3, 3))
    jax.block_until_ready(solver.apply_windows(win, f, t, s))
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(repeats):
            out = solver.apply_windows(win, f, t, s)
        jax.block_until_ready(out)
        best = min(best, (time.perf_counter() - t0) / repeats)
    return 1e3 * best


def round_trip_ms(sim, state, repeats=20):
    """One FCM round trip (spread, Stokes FFT, interpolate) on prebuilt windows at
    the state's configuration, the unit of the far-field solve, on the far-field
    model's fine grid and (where it has one) coarse grid; best of 3 x repeats."""
    model = farfield.far_field_model(sim.radii, sim.box_length, lubrication=False)
    x = neighbours.to_cartesian(state.u, sim.box_length, state.offset)
    radii = jax.numpy.asarray(sim.radii)
    fine = _time_round_trip(model.fcm, x, radii, state.offset, repeats)
    coarse = getattr(model, "coarse", None)
    coarse_ms = _time_round_trip(coarse, x, radii, state.offset, repeats) if coarse is not None else 0.0
    widths = getattr(model.fcm.grid, "half_widths", (model.fcm.grid.half_width,))
    grid = f"{model.fcm.grid.n_grid}, " + "/".join(str(2 * p + 1) for p in widths)
    if coarse is not None:
        grid += f" (coarse {coarse.grid.n_grid}, " + "/".join(str(2 * p + 1) for p in coarse.grid.half_widths) + ")"
    return fine, grid, coarse_ms


def measure(scene, strain_warm, strain_run, repeats=1, **settings):
    """Wall time per step over strain_run after strain_warm (compile and warm-up
    excluded); with repeats > 1 the same stretch is rerun from the same state and
    the fastest run is kept (the same steps each time). ``settings``: of
    make_simulation."""
    positions, _ = packing.random_packing(scene)
    sim = simulate.make_simulation(scene, **settings)
    st0 = sim.init(positions / scene.box_length)
    t0 = time.perf_counter()
    st0, st1, cs = advance_until(sim, st0, sim.params, strain_warm)  # compile + warm-up
    jax.block_until_ready(st1.u)
    t_compile = time.perf_counter() - t0
    wall = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, st2, cs = advance_until(sim, st1, sim.params, strain_warm + strain_run)
        jax.block_until_ready(st2.u)
        wall = min(wall, time.perf_counter() - t0)
    steps = int(cs.steps)
    ev = sim.evaluate(st2, sim.params)
    trip = round_trip_ms(sim, st2) if scene.far_field else (0.0, "-", 0.0)
    return {
        "round_trip_ms": trip[0], "grid": trip[1], "coarse_round_trip_ms": trip[2],
        "N": int(scene.n_particles), "phi": scene.phi, "far_field": scene.far_field,
        "box_length": float(scene.box_length),
        "strain": strain_run, "steps": steps, "ms_per_step": 1e3 * wall / max(steps, 1),
        "first_call_s": t_compile,
        "iterations_max": int(cs.max_iterations),
        "iterations_end": int(ev.info["iterations"]),
        "fft_round_trips_end": int(ev.info.get("fft_round_trips", 0)),
        "coarse_round_trips_end": int(ev.info.get("coarse_round_trips", 0)),
        "eta": float(cs.mean["eta"]), "eta_hydro": float(cs.mean["eta_hydro"]),
        "all_converged": bool(cs.all_converged),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, nargs="*", default=[100, 200, 1000, 3000],
                    help="particle numbers of the phi = 0.4 cost cases (plus N = 300 at phi = 0.5)")
    ap.add_argument("--name", default="farfield_cost")
    ap.add_argument("--no-viscosity", action="store_true")
    ap.add_argument("--strain", type=float, default=0.01,
                    help="strain timed per cost case (0.01: about 5 steps; more steps, less noise)")
    ap.add_argument("--repeats", type=int, default=1, help="runs of that strain per case, the fastest kept")
    ap.add_argument("--fcm-precision", default="float64", choices=["float64", "float32"],
                    help="the far field's fine FCM grid (make_simulation's fcm_precision)")
    args = ap.parse_args()
    base = dict(mu=("constant", 0.5), reduced_shear_rate=1.0, seed=3)
    cost_cases = [(100, 0.3)] if args.quick else [(n, 0.4) for n in args.n] + [(300, 0.5)]
    rows = []
    for n, phi in cost_cases:
        for ff in (False, True):
            rows.append(measure(Scene(phi, n_particles=n, far_field=ff, **base), 0.004, args.strain, args.repeats,
                                fcm_precision=args.fcm_precision))
            print({k: rows[-1][k] for k in ("N", "phi", "far_field", "ms_per_step", "iterations_end",
                                            "fft_round_trips_end", "coarse_round_trips_end")}, flush=True)
    visc = []
    for phi in (() if args.no_viscosity else (0.3,) if args.quick else (0.3, 0.4, 0.5)):
        for ff in (False, True):
            visc.append(measure(Scene(phi, n_particles=60, far_field=ff, **base), 0.02, 0.1))
    table = ["| N | phi | far field | ms/step | far / near | steps | GMRES/CG it. (max) | (end) | "
             "FFT trips/step (end) | coarse trips (end) | grid n, window P | ms/round trip (coarse) | first call s |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    near_ms = {(r["N"], r["phi"]): r["ms_per_step"] for r in rows if not r["far_field"]}
    for r in rows:
        grid = r["grid"]
        trip = (f"{r['round_trip_ms']:.2f} ({r['coarse_round_trip_ms']:.2f})" if r["far_field"] else "-")
        ratio = f"{r['ms_per_step'] / near_ms[(r['N'], r['phi'])]:.1f}" if r["far_field"] else "-"
        table.append(f"| {r['N']} | {r['phi']} | {r['far_field']} | {r['ms_per_step']:.1f} | {ratio} | {r['steps']} | "
                     f"{r['iterations_max']} | {r['iterations_end']} | {r['fft_round_trips_end']} | "
                     f"{r['coarse_round_trips_end']} | {grid} | {trip} | {r['first_call_s']:.1f} |")
    slopes = {}
    for ff in (False, True):
        sel = [r for r in rows if r["far_field"] == ff and r["phi"] == 0.4]
        if len(sel) >= 2:
            slopes[str(ff)] = float(np.polyfit(np.log([r["N"] for r in sel]), np.log([r["ms_per_step"] for r in sel]), 1)[0])
    table += ["", f"Each cost case: {args.strain:g} strain timed after 0.004 of warm-up, the fastest of "
              f"{args.repeats} run(s)."]
    table += ["", "Log-log slope of ms/step against N at phi = 0.4: "
              + ", ".join(f"{'far' if k == 'True' else 'near'} field {v:.2f}" for k, v in slopes.items())]
    table += ["", "| phi | N | strain | far field | eta | eta_hydro | converged |", "|---|---|---|---|---|---|---|"]
    for r in visc:
        table.append(f"| {r['phi']} | {r['N']} | {r['strain']} | {r['far_field']} | {r['eta']:.3f} | "
                     f"{r['eta_hydro']:.3f} | {r['all_converged']} |")
    table.append("")
    table.append("Viscosities: strain-averaged over a short window after 0.02 strain from a random "
                 "packing; errors are statistical and not small at this strain. JFSD reference: "
                 "~1 step/s at N = 200 on 2 cores.")
    write(args.name, {"cost": rows, "viscosity": visc, "slopes": slopes}, "\n".join(table))


if __name__ == "__main__":
    main()
