"""What the velocity solve's tolerance costs and buys (near field, LF-DEM scene).

N = 200, phi = 0.45, constant mu = 1, Gamma = 1, lubrication + contacts.
The scene is sheared to --preshear strain (contact network formed); then
- one-solve error: at --snapshots states along 0.2 further strain, the implicit
  step's solve at each cg_tol is compared with cg_tol = 1e-12 on the same state
  and step: relative error of the velocities and of eta, its contact part and
  N1 of that solve (what a tolerance does to what is measured, free of chaos);
- trajectory: from the same state, --strain of shear at each cg_tol: steps,
  mean and max CG iterations, ms per step and the eta of the window (the
  paired difference from the tightest tolerance against the window's
  standard error from its chunks);
- low Gamma: N = 40, mu = 1, phi = 0.45, Gamma = 0.01 and 1, three packings,
  0.5 strain after 0.5 of pre-shear at each cg_tol (--low-gamma-tols): the
  sliding fraction and eta, where the stick/slip of elastic contacts is what
  a loose tolerance spoils.
Writes results/solver_tolerance.{json,md}.

--far-field: the same three studies for the far field's GMRES tolerance
(make_simulation(far_field_tol=...)), on the far-field scene of
benchmarks/farfield_viscosity.py (N = 200, phi = 0.45, mu = 1, Gamma = 1; the
one-solve error of the implicit step at a fixed strain step 1e-3 against
far_field_tol = 1e-10; FFT round trips per step beside the iterations) and
at low Gamma on N = 60 far-field scenes. Writes
results/solver_tolerance_far_field.{json,md}.

Usage: python benchmarks/solver_tolerance.py [--tols 1e-8 1e-6 1e-5 1e-4 1e-3] [--preconditioner block_jacobi]
       python benchmarks/solver_tolerance.py --far-field [--tols 1e-6 1e-5 1e-4 1e-3]
"""
import argparse
import math
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _common import implicit_step_evaluation, write  # noqa: E402
from jaxsusp import velocity as _vel  # noqa: E402
from jaxsusp.neighbours import advance_until  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402


def step_evaluator(scene, sim, tol, preconditioner):
    """jit(state, params -> Evaluation of the implicit step) at one tolerance."""
    settings = _vel.SolveSettings(cg_tol=tol, cg_maxiter=2000, direct_fallback=False, preconditioner=preconditioner)
    return implicit_step_evaluation(scene, sim, settings)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-8, 1e-6, 1e-5, 1e-4, 1e-3])
    ap.add_argument("--preshear", type=float, default=1.0)
    ap.add_argument("--strain", type=float, default=0.5)
    ap.add_argument("--snapshots", type=int, default=10)
    ap.add_argument("--preconditioner", default="block_jacobi")
    ap.add_argument("--low-gamma-tols", type=float, nargs="+", default=[1e-8, 1e-6, 1e-5, 1e-4])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001, 1002])
    ap.add_argument("--out", default=None)
    ap.add_argument("--far-field", action="store_true")
    args = ap.parse_args()
    if args.far_field:
        return far_field_study(args)
    args.out = args.out or "solver_tolerance"
    scene = Scene(phi=0.45, n_particles=200, mu=("constant", 1.0), reduced_shear_rate=1.0)
    x, _ = random_packing(scene)
    base = make_simulation(scene)
    st0 = base.init(x / scene.box_length)
    _, st0, _ = advance_until(base, st0, base.params, args.preshear)
    p = base.params

    # One-solve error on snapshots.
    snaps, st = [], st0
    for k in range(args.snapshots):
        _, st, _ = advance_until(base, st, p, args.preshear + 0.2 * (k + 1) / args.snapshots)
        snaps.append(st)
    ref_ev = step_evaluator(scene, base, 1e-12, args.preconditioner)
    refs = [ref_ev(s, p) for s in snaps]
    one = []
    for tol in args.tols:
        f = step_evaluator(scene, base, tol, args.preconditioner)
        ev_err, eta_err, etac_err, n1_err, its = [], [], [], [], []
        for s, r in zip(snaps, refs):
            e = f(s, p)
            ev_err.append(float(jnp.linalg.norm(e.v - r.v) / jnp.linalg.norm(r.v)))
            eta_err.append(abs(float(e.obs["eta"] - r.obs["eta"])) / abs(float(r.obs["eta"])))
            etac_err.append(abs(float(e.obs["eta_contact"] - r.obs["eta_contact"])) / abs(float(r.obs["eta"])))
            n1_err.append(abs(float(e.obs["N1"] - r.obs["N1"])) / abs(float(r.obs["eta"])))
            its.append(int(e.info["iterations"]))
        one.append(dict(cg_tol=tol, velocity_rel_err_max=max(ev_err), eta_rel_err_max=max(eta_err),
                        eta_contact_err_max=max(etac_err), n1_err_max=max(n1_err), iterations_mean=float(np.mean(its)),
                        iterations_max=max(its)))
        print(one[-1], flush=True)

    # Trajectories from the same state.
    traj = []
    for tol in args.tols:
        sim = make_simulation(scene, cg_tol=tol, preconditioner=args.preconditioner)
        traj.append(dict(cg_tol=tol, **trajectory(sim, st0, p, args.preshear, args.strain, 10)))
        print(traj[-1], flush=True)
    ref_eta = traj[0]["eta"]
    for t in traj:
        t["eta_minus_tightest"] = t["eta"] - ref_eta

    low = low_gamma(args.low_gamma_tols, args.seeds)
    table = ("One solve (implicit step) against cg_tol = 1e-12, worst of "
             f"{args.snapshots} states (errors relative to eta):\n\n"
             "| cg_tol | velocity rel. err | eta err | eta_contact err | N1 err | CG it mean | CG it max |\n"
             "|---|---|---|---|---|---|---|\n")
    table += "\n".join(f"| {r['cg_tol']:.0e} | {r['velocity_rel_err_max']:.1e} | {r['eta_rel_err_max']:.1e} | "
                       f"{r['eta_contact_err_max']:.1e} | {r['n1_err_max']:.1e} | {r['iterations_mean']:.1f} | "
                       f"{r['iterations_max']} |" for r in one)
    table += (f"\n\nTrajectories of {args.strain} strain from the same state (preconditioner "
              f"{args.preconditioner}):\n\n"
              "| cg_tol | steps | ms/step | CG it mean | CG it max | eta | eta - eta(tightest) | window s.e. |\n"
              "|---|---|---|---|---|---|---|---|\n")
    table += "\n".join(f"| {r['cg_tol']:.0e} | {r['steps']} | {r['ms_per_step']:.2f} | {r['iterations_mean']:.1f} | "
                       f"{r['iterations_max']} | {r['eta']:.3f} | {r['eta_minus_tightest']:+.3f} | "
                       f"{r['eta_sem']:.3f} |" for r in traj)
    table += ("\n\nLow Gamma (N = 40, mu = 1, phi = 0.45; 0.5 strain after 0.5 of pre-shear, same packing "
              "per seed):\n\n| seed | Gamma | cg_tol | sliding fraction | eta | steps | CG it mean |\n"
              "|---|---|---|---|---|---|---|\n")
    table += low_gamma_rows(low, "cg_tol")
    write(args.out, {"one_solve": one, "trajectory": traj, "low_gamma": low, "args": vars(args)}, table)


def low_gamma_rows(low, key):
    """Markdown rows of the low-Gamma table (``key``: the tolerance's name)."""
    return "\n".join(f"| {r['seed']} | {r['gamma']:g} | {r[key]:.0e} | {r['sliding_fraction']:.3f} | "
                     f"{r['eta']:.3f} | {r['steps']} | {r['iterations_mean']:.1f} |" for r in low)


def trajectory(sim, st0, p, preshear, strain, n_chunks):
    """``strain`` of shear from st0 (compiled first) in n_chunks: steps, ms per step,
    iterations per step (mean, max), eta and its standard error over the chunks."""
    _, warm, _ = advance_until(sim, st0, p, preshear + 0.002)  # compile
    jax.block_until_ready(warm.u)
    st, etas, steps, its_tot, its_max = st0, [], 0, 0, 0
    t0 = time.perf_counter()
    for c in range(n_chunks):
        _, st, cs = advance_until(sim, st, p, preshear + strain * (c + 1) / n_chunks)
        etas.append(float(cs.mean["eta"]))
        steps += int(cs.steps)
        its_tot += int(cs.total_iterations)
        its_max = max(its_max, int(cs.max_iterations))
    jax.block_until_ready(st.u)
    wall = time.perf_counter() - t0
    return dict(steps=steps, ms_per_step=1e3 * wall / steps, iterations_mean=its_tot / steps, iterations_max=its_max,
                eta=float(np.mean(etas)), eta_sem=float(np.std(etas, ddof=1) / math.sqrt(n_chunks)))


def far_field_study(args):
    """The far field's GMRES tolerance: one-solve errors, trajectories, low Gamma."""
    scene = Scene(phi=0.45, n_particles=200, mu=("constant", 1.0), reduced_shear_rate=1.0, far_field=True, seed=3)
    x, _ = random_packing(scene)
    ref_sim = make_simulation(scene, far_field_tol=1e-10)
    p = ref_sim.params
    dt = 1e-3 / float(p.gammadot)
    _, st0, _ = advance_until(ref_sim, ref_sim.init(x / scene.box_length), p, args.preshear)
    snaps, st = [], st0
    for k in range(args.snapshots):
        _, st, _ = advance_until(ref_sim, st, p, args.preshear + 0.1 * (k + 1) / args.snapshots)
        snaps.append(st)
    refs = [ref_sim.evaluate(s_, p, dt) for s_ in snaps]
    one = []
    for tol in args.tols:
        sim = make_simulation(scene, far_field_tol=tol)
        errs = {"v": [], "eta": [], "eta_contact": [], "N1": []}
        its, trips, coarse = [], [], []
        for s_, r in zip(snaps, refs):
            e = sim.evaluate(s_, p, dt)
            errs["v"].append(float(jnp.linalg.norm(e.v - r.v) / jnp.linalg.norm(r.v)))
            for k in ("eta", "eta_contact", "N1"):
                errs[k].append(abs(float(e.obs[k] - r.obs[k])) / abs(float(r.obs["eta"])))
            its.append(int(e.info["iterations"]))
            trips.append(int(e.info["fft_round_trips"]))
            coarse.append(int(e.info["coarse_round_trips"]))
        one.append(dict(far_field_tol=tol, velocity_rel_err_max=max(errs["v"]), eta_rel_err_max=max(errs["eta"]),
                        eta_contact_err_max=max(errs["eta_contact"]), n1_err_max=max(errs["N1"]),
                        iterations_mean=float(np.mean(its)), iterations_max=max(its),
                        fft_round_trips_mean=float(np.mean(trips)), coarse_round_trips_mean=float(np.mean(coarse))))
        print(one[-1], flush=True)
    traj = []
    for tol in args.tols:
        sim = make_simulation(scene, far_field_tol=tol)
        traj.append(dict(far_field_tol=tol, **trajectory(sim, st0, p, args.preshear, args.strain, 5)))
        print(traj[-1], flush=True)
    for t in traj:
        t["eta_minus_tightest"] = t["eta"] - traj[0]["eta"]
    low = low_gamma(args.low_gamma_tols, args.seeds, far_field=True, preshear=0.3, window=0.3)
    table = ("Far field (N = 200, phi = 0.45, mu = 1, Gamma = 1). One implicit-step solve (strain step 1e-3) "
             f"against far_field_tol = 1e-10, worst of {args.snapshots} states after {args.preshear} strain "
             "(errors relative to eta):\n\n"
             "| far_field_tol | velocity rel. err | eta err | eta_contact err | N1 err | GMRES it mean | max | "
             "FFT trips mean | coarse trips mean |\n|---|---|---|---|---|---|---|---|---|\n")
    table += "\n".join(f"| {r['far_field_tol']:.0e} | {r['velocity_rel_err_max']:.1e} | {r['eta_rel_err_max']:.1e} | "
                       f"{r['eta_contact_err_max']:.1e} | {r['n1_err_max']:.1e} | {r['iterations_mean']:.1f} | "
                       f"{r['iterations_max']} | {r['fft_round_trips_mean']:.1f} | "
                       f"{r['coarse_round_trips_mean']:.1f} |" for r in one)
    table += (f"\n\nTrajectories of {args.strain} strain from the same state:\n\n"
              "| far_field_tol | steps | ms/step | eta | eta - eta(tightest) | window s.e. |\n|---|---|---|---|---|---|\n")
    table += "\n".join(f"| {r['far_field_tol']:.0e} | {r['steps']} | {r['ms_per_step']:.1f} | {r['eta']:.3f} | "
                       f"{r['eta_minus_tightest']:+.3f} | {r['eta_sem']:.3f} |" for r in traj)
    table += ("\n\nLow Gamma, far field (N = 60, mu = 1, phi = 0.45; 0.3 strain after 0.3 of pre-shear, same "
              "packing per seed):\n\n| seed | Gamma | far_field_tol | sliding fraction | eta | steps | GMRES it mean |\n"
              "|---|---|---|---|---|---|---|\n")
    table += low_gamma_rows(low, "far_field_tol")
    write(args.out or "solver_tolerance_far_field", {"one_solve": one, "trajectory": traj, "low_gamma": low,
                                                     "args": vars(args)}, table)


def low_gamma(tols, seeds, preshear=0.5, window=0.5, far_field=False):
    """Sliding fraction and eta at Gamma = 0.01 and 1 for each tolerance and packing."""
    import dataclasses

    rows = []
    for seed in seeds:
        # 60 with the far field: 40 makes the box too small for its lubrication cut-off of 1.
        scene = Scene(phi=0.45, n_particles=60 if far_field else 40, mu=("constant", 1.0), reduced_shear_rate=1.0,
                      seed=seed, far_field=far_field)
        x, _ = random_packing(scene)
        for gamma in (0.01, 1.0):
            for tol in tols:
                sim = make_simulation(scene, far_field_tol=tol) if far_field else make_simulation(scene, cg_tol=tol)
                p = dataclasses.replace(sim.params, lc=jnp.asarray(6 * math.pi / gamma))
                st = sim.init(x / scene.box_length)
                _, st, _ = advance_until(sim, st, p, preshear)
                _, st, cs = advance_until(sim, st, p, preshear + window)
                rows.append(dict(seed=seed, gamma=gamma, **{"far_field_tol" if far_field else "cg_tol": tol}, sliding_fraction=float(cs.mean["sliding_fraction"]),
                                 eta=float(cs.mean["eta"]), steps=int(cs.steps),
                                 iterations_mean=int(cs.total_iterations) / int(cs.steps)))
                print(rows[-1], flush=True)
    return rows


if __name__ == "__main__":
    main()
