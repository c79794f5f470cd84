"""FCM far field: accuracy against grid spacing, and the cost of one mobility solve.

Run:  /work/venv/bin/python benchmarks/fcm_error_vs_runtime.py [--quick]

Part 1 (error vs h/sigma): one sphere (a = 1) in the L = 16 periodic cube; the
relative error of the translational and rotational self mobilities against the
converged (exact Gaussian) values 1 - 2.837297 a/L + 4 (a/L)^3 and
1 - (4 pi/3)(a/L)^3 (derived in tests/test_fcm.py), on grids n = 20 ... 64 with
a wide Gaussian window (tol 1e-10, so only the resolution matters); and the
wall time of one rigid mobility solve (shear, stresslet iteration) of the
paper's phi = 0.5 scene on the same grids (window of tol 1e-6).

Part 2 (accuracy setting): fcm_solver(tol) with n_grid = grid_for_accuracy(...)
for the paper's scene (L = 16, bidisperse a = 1 / 1.4 at equal volume
fractions phi/2: 245 + 89 = 334 spheres, phi = 0.50, paper section 2.1), on a
Lees-Edwards offset s = 0.3: iterations of the stresslet (rigidity) solve, FFT
round trips, wall time per solve, and the error of the particle velocities
against the tol = 1e-8 solution; for forces only (contact-like random forces),
for the imposed shear only, and for a warm-started next step.

Writes benchmarks/results/fcm_error_vs_runtime.md and .json. Timings are on
this machine's CPU (2 cores, shared); each is the best of several calls of the
compiled function (compile time excluded and reported separately).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxsusp import fcm  # noqa: E402

BOX = 16.0
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def timed(fn, *args, repeats=3, **kwargs):
    """(best wall time of `repeats` calls after a warm-up call, warm-up time, output)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    first = time.perf_counter() - t0
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args, **kwargs))
        best = min(best, time.perf_counter() - t0)
    return best, first, out


def paper_scene(seed=0):
    """245 spheres a = 1 and 89 spheres a = 1.4 in L = 16 (phi = 0.50), no overlaps.

    Random positions relaxed by gradient descent on a harmonic overlap energy
    (target gap 0.01 a1) in the cubic periodic box."""
    n1, n2 = 245, 89
    radii = jnp.concatenate([jnp.ones(n1), jnp.full(n2, 1.4)])
    rng = np.random.default_rng(seed)
    x = jnp.array(rng.uniform(0.0, BOX, (n1 + n2, 3)))
    contact = radii[:, None] + radii[None, :] + 0.01
    off_diagonal = ~jnp.eye(n1 + n2, dtype=bool)

    def energy(x):
        d = x[:, None, :] - x[None, :, :]
        d = d - BOX * jnp.round(d / BOX)
        r2 = jnp.sum(d * d, -1)
        r = jnp.sqrt(jnp.where(off_diagonal, r2, 1.0))
        overlap = jnp.where(off_diagonal, jnp.maximum(contact - r, 0.0), 0.0)
        return 0.5 * jnp.sum(overlap**2)

    grad = jax.jit(jax.grad(energy))

    @jax.jit
    def relax(x):
        return jax.lax.fori_loop(0, 500, lambda _, x: x - 0.2 * grad(x), x)

    for _ in range(20):
        x = relax(x)
        if float(energy(x)) < 1e-12:
            break
    x = jnp.mod(x, BOX)
    phi = float(jnp.sum(4.0 / 3.0 * math.pi * radii**3)) / BOX**3
    d = x[:, None, :] - x[None, :, :]
    d = d - BOX * jnp.round(d / BOX)
    r = jnp.sqrt(jnp.sum(d * d, -1) + jnp.eye(n1 + n2))
    min_gap = float(jnp.min(jnp.where(off_diagonal, r - radii[:, None] - radii[None, :], 1e9)))
    return x, radii, phi, min_gap


def part1(quick, scene):
    x_scene, radii, _, _ = scene
    a, xl = 1.0, 1.0 / BOX
    exact_t = 1 - fcm.HASIMOTO_CONSTANT * xl + 4 * xl**3
    exact_r = 1 - 4 * math.pi / 3 * xl**3
    grad_u = fcm.simple_shear_gradient(1.0)
    zero = jnp.zeros_like(x_scene)
    rows = []
    grids = (20, 24, 32, 40, 48) if quick else (20, 24, 28, 32, 36, 40, 48, 56, 64)
    for n in grids:
        h = BOX / n
        single = fcm.fcm_solver(BOX, n, radii_kinds=(a,), tol=1e-10, stresslet_tol=1e-12)
        y = jnp.array([[8.0, 8.0, 8.0]]) + jnp.array([[0.31, 0.17, 0.23]]) * h
        e = jnp.eye(3)[:1]
        z1 = jnp.zeros((1, 3))
        mu_t = float(single.mobility(y, jnp.ones(1), e, z1, 0.0).velocity[0, 0]) * 6 * math.pi
        mu_r = float(single.mobility(y, jnp.ones(1), z1, e, 0.0).angular_velocity[0, 0]) * 8 * math.pi
        scene_solver = fcm.fcm_solver(BOX, n, radii_kinds=(1.0, 1.4), tol=1e-6)
        t_solve, t_first, res = timed(scene_solver.mobility, x_scene, radii, zero, zero, 0.3,
                                      grad_u, repeats=2)
        rows.append(dict(
            n_grid=n, h_over_sigma=h / fcm.monopole_width(a), h_over_sigma_d=h / fcm.dipole_width(a),
            error_translation=abs(mu_t - exact_t) / exact_t,
            error_rotation=abs(mu_r - exact_r) / exact_r,
            scene_window=scene_solver.grid.window,
            scene_iterations=int(res.info.iterations),
            scene_round_trips=int(res.info.fft_round_trips),
            scene_solve_s=t_solve, scene_first_call_s=t_first,
        ))
        print(f"  n={n:3d} h/sigma={rows[-1]['h_over_sigma']:.3f} "
              f"err_t={rows[-1]['error_translation']:.2e} err_r={rows[-1]['error_rotation']:.2e} "
              f"scene: P={scene_solver.grid.window} it={rows[-1]['scene_iterations']} "
              f"solve={t_solve:.3f}s", flush=True)
    return rows


def part2(quick, scene):
    x, radii, _, _ = scene
    s = 0.3
    grad_u = fcm.simple_shear_gradient(1.0)
    rng = np.random.default_rng(1)
    forces = jnp.array(rng.normal(size=x.shape))  # contact-like, F0 units
    torques = jnp.array(0.3 * rng.normal(size=x.shape))
    zero = jnp.zeros_like(x)
    tols = (1e-3, 1e-4, 1e-6) if quick else (1e-2, 1e-3, 1e-4, 1e-6)

    reference = fcm.fcm_solver(BOX, None, radii_kinds=(1.0, 1.4), tol=1e-8, stresslet_tol=1e-10)
    ref_f = reference.mobility(x, radii, forces, torques, s)
    ref_e = reference.mobility(x, radii, zero, zero, s, grad_u)

    def rel(a, b):
        return float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))

    rows = []
    for tol in tols:
        solver = fcm.fcm_solver(BOX, None, radii_kinds=(1.0, 1.4), tol=tol,
                                stresslet_tol=max(tol, 1e-6))
        t_f, c_f, res_f = timed(solver.mobility, x, radii, forces, torques, s)
        t_e, c_e, res_e = timed(solver.mobility, x, radii, zero, zero, s, grad_u)
        # next step: particles moved by 1e-3 strain of the shear flow, warm start
        x_next = x + 1e-3 * (x @ grad_u.T)
        t_w, _, res_w = timed(solver.mobility, x_next, radii, zero, zero, s + 1e-3, grad_u,
                              stresslet_guess=res_e.stresslet)
        field = solver.spread(x, radii, forces, torques, res_f.stresslet, s)
        t_fft, _, _ = timed(solver.stokes, field, s)
        t_spread, _, _ = timed(solver.spread, x, radii, forces, torques, res_f.stresslet, s)
        t_interp, _, _ = timed(solver.interpolate, field, x, radii, s)
        row = dict(
            tol=tol, n_grid=solver.grid.n_grid, window=solver.grid.window,
            h_over_sigma_d_min=solver.grid.h / fcm.dipole_width(1.0),
            forces_iterations=int(res_f.info.iterations),
            forces_round_trips=int(res_f.info.fft_round_trips),
            forces_solve_s=t_f, forces_compile_and_first_s=c_f,
            forces_velocity_error=rel(res_f.velocity, ref_f.velocity),
            shear_iterations=int(res_e.info.iterations),
            shear_round_trips=int(res_e.info.fft_round_trips),
            shear_solve_s=t_e,
            shear_velocity_error=rel(res_e.velocity - x @ grad_u.T, ref_e.velocity - x @ grad_u.T),
            shear_stress_error=rel(fcm.stresslet_stress(res_e.stresslet, BOX**3),
                                   fcm.stresslet_stress(ref_e.stresslet, BOX**3)),
            warm_iterations=int(res_w.info.iterations), warm_solve_s=t_w,
            stokes_fft_s=t_fft, spread_s=t_spread, interpolate_s=t_interp,
            residual=float(res_e.info.residual),
        )
        rows.append(row)
        print(f"  tol={tol:.0e} n={row['n_grid']} P={row['window']} "
              f"forces: it={row['forces_iterations']} {t_f:.3f}s err={row['forces_velocity_error']:.1e} | "
              f"shear: it={row['shear_iterations']} {t_e:.3f}s err={row['shear_velocity_error']:.1e} | "
              f"warm: it={row['warm_iterations']} {t_w:.3f}s | fft={t_fft * 1e3:.1f}ms "
              f"spread={t_spread * 1e3:.1f}ms interp={t_interp * 1e3:.1f}ms", flush=True)
    return rows


def markdown(meta, rows1, rows2):
    lines = ["# FCM far field: error against grid spacing, cost per mobility solve", ""]
    lines += [f"Machine: {meta['machine']}; jax {meta['jax']}; float64; CPU wall times, "
              "best of repeated calls of the compiled function. Load average at the end of "
              f"the run: {meta['load_average_at_end']} (a shared machine: timings are upper "
              "bounds, errors and iteration counts are exact).", ""]
    lines += [f"Scene: L = {BOX:g}, {meta['n_particles']} spheres (245 a = 1, 89 a = 1.4), "
              f"phi = {meta['phi']:.3f}, minimum gap {meta['min_gap']:.3f} a1, "
              "Lees-Edwards offset s = 0.3, simple shear gammadot = 1.", ""]
    lines += ["## 1. Self-mobility error against h / sigma (one sphere, a = 1, L = 16)", "",
              "Error against the converged (exact Gaussian-lattice) values; the scene "
              "columns time one rigid solve in shear of the phi = 0.5 scene on the same grid "
              "(window of tol = 1e-6).", "",
              "| n | h/sigma | h/sigma_D | err mu_t | err mu_r | scene P | CG its | FFT round trips | solve (s) |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in rows1:
        lines.append(f"| {r['n_grid']} | {r['h_over_sigma']:.3f} | {r['h_over_sigma_d']:.3f} | "
                     f"{r['error_translation']:.1e} | {r['error_rotation']:.1e} | {r['scene_window']} | "
                     f"{r['scene_iterations']} | {r['scene_round_trips']} | {r['scene_solve_s']:.3f} |")
    lines += ["", "The errors fall as exp(-pi^2 sigma^2/h^2) (sigma_D for the rotation): spectral "
              "convergence, until rounding (~1e-15).", ""]
    lines += ["## 2. Accuracy setting tol: the phi = 0.5 scene (s = 0.3)", "",
              "n_grid = grid_for_accuracy(1, 16, tol), window from tol, stresslet_tol = max(tol, 1e-6). "
              "Errors: relative 2-norm against the tol = 1e-8 solution (velocity relative to the "
              "ambient flow for the shear case; particle stress (1/V) sum S).", "",
              "| tol | n | P | forces: its / trips | forces solve (s) | forces err U | shear: its / trips | "
              "shear solve (s) | shear err U | shear err stress | warm step its | warm solve (s) | "
              "Stokes FFT solve (ms) | spread (ms) | interpolate (ms) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows2:
        lines.append(
            f"| {r['tol']:.0e} | {r['n_grid']} | {r['window']} | {r['forces_iterations']} / "
            f"{r['forces_round_trips']} | {r['forces_solve_s']:.3f} | {r['forces_velocity_error']:.1e} | "
            f"{r['shear_iterations']} / {r['shear_round_trips']} | {r['shear_solve_s']:.3f} | "
            f"{r['shear_velocity_error']:.1e} | {r['shear_stress_error']:.1e} | {r['warm_iterations']} | "
            f"{r['warm_solve_s']:.3f} | {1e3 * r['stokes_fft_s']:.1f} | {1e3 * r['spread_s']:.1f} | "
            f"{1e3 * r['interpolate_s']:.1f} |")
    lines += ["", "One FFT round trip = spread + Stokes solve (3 forward, 3 inverse real FFTs) + "
              "interpolate; a solve costs CG iterations + 2 round trips. Spreading and "
              "interpolation over the P^3 windows, not the FFTs, dominate on this CPU.", ""]
    return "\n".join(lines)


def plot(rows1, rows2, path):
    """Error against wall time: the accuracy setting (mobility and stress errors of
    the phi = 0.5 scene against one solve) and the grid sweep (self mobilities
    against the scene's solve on that grid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, (ax2, ax1) = plt.subplots(1, 2, figsize=(10, 4))
    for key, t_key, label, marker in (
            ("forces_velocity_error", "forces_solve_s", "U, imposed forces", "o"),
            ("shear_velocity_error", "shear_solve_s", "U, shear", "s"),
            ("shear_stress_error", "shear_solve_s", "particle stress (viscosity), shear", "^")):
        t = [r[t_key] for r in rows2]
        e = [r[key] for r in rows2]
        ax2.loglog(t, e, marker=marker, label=label)
    for r in rows2:
        ax2.annotate(f"tol {r['tol']:.0e}", (r["shear_solve_s"], r["shear_velocity_error"]),
                     textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax2.set_xlabel("wall time of one rigid solve [s]")
    ax2.set_ylabel("relative error")
    ax2.set_title("phi = 0.5 scene, accuracy setting tol")
    ax2.legend(fontsize=7)
    t = [r["scene_solve_s"] for r in rows1]
    for key, label in (("error_translation", "mu_t (one sphere)"), ("error_rotation", "mu_r (one sphere)")):
        ax1.loglog(t, [max(r[key], 1e-16) for r in rows1], marker="o", label=label)
    for r in rows1:
        ax1.annotate(f"n {r['n_grid']}", (r["scene_solve_s"], max(r["error_rotation"], 1e-16)),
                     textcoords="offset points", xytext=(4, 2), fontsize=7)
    ax1.set_xlabel("wall time of one scene solve on that grid [s]")
    ax1.set_ylabel("relative error of the self mobility")
    ax1.set_title("grid spacing sweep")
    ax1.legend(fontsize=7)
    for ax in (ax1, ax2):
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer grids and tolerances")
    args = parser.parse_args()
    print("Building the phi = 0.5 scene ...", flush=True)
    scene = paper_scene()
    x, radii, phi, min_gap = scene
    print(f"  N = {x.shape[0]}, phi = {phi:.4f}, minimum gap = {min_gap:.4f}", flush=True)
    print("Part 1: self-mobility error vs h/sigma", flush=True)
    rows1 = part1(args.quick, scene)
    print("Part 2: accuracy setting, phi = 0.5 scene", flush=True)
    rows2 = part2(args.quick, scene)
    meta = dict(machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
                jax=jax.__version__, n_particles=int(x.shape[0]), phi=phi, min_gap=min_gap,
                box_length=BOX, quick=args.quick,
                load_average_at_end=os.getloadavg()[0] if hasattr(os, "getloadavg") else None)
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "fcm_error_vs_runtime.json"), "w") as fh:
        json.dump(dict(meta=meta, error_vs_h=rows1, accuracy_setting=rows2), fh, indent=2)
    plot(rows1, rows2, os.path.join(RESULTS, "fcm_error_vs_runtime.png"))
    text = markdown(meta, rows1, rows2) + "\n![error against wall time](fcm_error_vs_runtime.png)\n"
    with open(os.path.join(RESULTS, "fcm_error_vs_runtime.md"), "w") as fh:
        fh.write(text)
    print()
    print(text)


if __name__ == "__main__":
    main()
