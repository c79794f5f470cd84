"""Error of the coupled far-field solve against its run time, old and new path.

One sheared configuration (N = 200, phi 0.4, mu 0.5, Gamma 1, 0.02 strain from
a random packing, implicit-step springs at dt = 1e-3): the velocities V and
the viscosity of one `evaluate` for several FCM accuracy settings, against a
converged reference (fcm_tol 1e-8, GMRES 1e-10; with the new code, one-level
preconditioner) computed in the same process. Reported: relative error of V
(2-norm over all particles), of eta - 1, GMRES iterations, ms per solve (best
of 5 interleaved rounds, compile excluded).

Old path: run with PYTHONPATH pointing at the old tree and --label old (only
fcm_tol is varied there); new path: the default (--label new). Each writes
results/farfield_accuracy_<label>.json; the plot (results/farfield_accuracy.png)
and the table results/farfield_accuracy.md show every label found.

Usage: python benchmarks/farfield_accuracy.py [--label new|old] [--plot-only]
"""
from __future__ import annotations

import argparse
import glob
import inspect
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _common import RESULTS, machine  # noqa: E402


def configurations(params):
    """(name, far_field_model keywords) of the settings measured; ``params``: the
    names far_field_model takes (the old path has fewer)."""
    if "coarse_grid" not in params:
        return [(f"fcm_tol {t:g}", dict(fcm_tol=t)) for t in (1e-2, 3e-3, 1e-3, 3e-4, 1e-4)]
    # New path: fcm_tol sets the grid, window_tol (default 3e-3) the windows.
    rows = [(f"fcm_tol {t:g}", dict(fcm_tol=t)) for t in (1e-2, 1e-3, 1e-4)]
    rows += [(f"fcm_tol {t:g}, window_tol {t:g}", dict(fcm_tol=t, window_tol=t)) for t in (1e-3, 1e-4)]
    rows += [("fcm_tol 0.001, one level", dict(fcm_tol=1e-3, coarse_grid=None))]
    # The simulation's default since 2026-12-18: GMRES at 10 cg_tol = 1e-5.
    rows += [("fcm_tol 0.001, GMRES 1e-5 (default)", dict(fcm_tol=1e-3, gmres_tol=1e-5))]
    if "coarse_precision" in params:
        # Since 2026-12-24 the coarse grid is float32 by default; the fine one may be.
        rows += [("fcm_tol 0.001, GMRES 1e-5, coarse grid float64", dict(fcm_tol=1e-3, gmres_tol=1e-5,
                                                                        coarse_precision="float64")),
                 ("fcm_tol 0.001, GMRES 1e-5, fine grid float32", dict(fcm_tol=1e-3, gmres_tol=1e-5,
                                                                      grid_precision="float32"))]
    return rows


def measure(label: str):
    from jaxsusp import farfield, packing, simulate, velocity
    from jaxsusp.neighbours import advance_until
    from jaxsusp.scene import Scene

    params = inspect.signature(farfield.far_field_model).parameters
    new_api = "coarse_grid" in params
    scene = Scene(0.4, n_particles=200, far_field=True, mu=("constant", 0.5), reduced_shear_rate=1.0, seed=3)
    positions, _ = packing.random_packing(scene)
    sim = simulate.make_simulation(scene)
    _, state, _ = advance_until(sim, sim.init(positions / scene.box_length), sim.params, 0.02)
    s = scene.structure
    radii = jnp.asarray(sim.radii)

    def build(gmres_tol, **kw):
        ff = farfield.far_field_model(np.asarray(sim.radii), sim.box_length, lubrication=True,
                                      gap_cutoff=float(s.lubrication_cutoff), gmres_tol=gmres_tol, **kw)
        ev, _ = velocity.make_evaluate(
            radii=radii, box_length=sim.box_length, contact=True, friction=True, lubrication=True,
            gap_cutoff=float(s.lubrication_cutoff), hr=float(s.hr), stress_control=False, hydro=ff.near_field,
            ff=ff, settings=velocity.SolveSettings(cg_tol=gmres_tol))
        return jax.jit(lambda st, p: ev(st, p, dt=1e-3)), ff

    # The reference's windows at 1e-8 too (window_tol=None), not at the default 3e-3.
    ref_kw = dict(fcm_tol=1e-8, coarse_grid=None, window_tol=None) if new_api else dict(fcm_tol=1e-8)
    ref = build(1e-10, **ref_kw)[0](state, sim.params)
    # Every setting compiled first, then timed in interleaved rounds (best of 5):
    # the machine's drifts then hit all settings alike.
    # GMRES at 1e-6 unless a setting names its own tolerance.
    built = [(name, *build(kw.get("gmres_tol", 1e-6), **{k: v for k, v in kw.items() if k != "gmres_tol"}))
             for name, kw in configurations(params)]
    results = {name: jax.block_until_ready(f(state, sim.params)) for name, f, _ in built}
    best = {name: np.inf for name, _, _ in built}
    for _ in range(5):
        for name, f, _ in built:
            t0 = time.perf_counter()
            jax.block_until_ready(f(state, sim.params))
            best[name] = min(best[name], time.perf_counter() - t0)
    rows = []
    for name, _, ff in built:
        e = results[name]
        grid = ff.fcm.grid
        widths = getattr(grid, "half_widths", (grid.half_width,))
        rows.append(dict(
            label=label, name=name, n_grid=grid.n_grid, windows=[2 * p + 1 for p in widths],
            iterations=int(e.info["iterations"]), ms=1e3 * best[name],
            err_v=float(jnp.linalg.norm(e.v - ref.v) / jnp.linalg.norm(ref.v)),
            err_eta=float(abs(e.obs["eta"] - ref.obs["eta"]) / (ref.obs["eta"] - 1.0))))
        print(rows[-1], flush=True)
    with open(os.path.join(RESULTS, f"farfield_accuracy_{label}.json"), "w") as fh:
        json.dump({"machine": machine(), "rows": rows}, fh, indent=2)


def report():
    rows = []
    for path in sorted(glob.glob(os.path.join(RESULTS, "farfield_accuracy_*.json"))):
        with open(path) as fh:
            rows += json.load(fh)["rows"]
    table = ["| path | setting | grid n | windows P | GMRES it. | ms per solve | error V | error eta - 1 |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        table.append(f"| {r['label']} | {r['name']} | {r['n_grid']} | {'/'.join(map(str, r['windows']))} | "
                     f"{r['iterations']} | {r['ms']:.0f} | {r['err_v']:.1e} | {r['err_eta']:.1e} |")
    table += ["", "Reference: fcm_tol 1e-8, GMRES 1e-10 (one level); one configuration, N = 200, phi 0.4. "
              "Old and new rows come from two processes run back to back on the same machine."]
    with open(os.path.join(RESULTS, "farfield_accuracy.md"), "w") as fh:
        fh.write("# farfield_accuracy\n\n" + "\n".join(table) + "\n")
    print("\n".join(table))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for label, marker in (("old", "s"), ("new", "o")):
        sel = sorted((r for r in rows if r["label"] == label and "," not in r["name"]), key=lambda r: r["ms"])
        if sel:
            ax.loglog([r["ms"] for r in sel], [r["err_v"] for r in sel], marker + "-", label=f"{label} path (fcm_tol)")
    other = [r for r in rows if r["label"] == "new" and "," in r["name"]]
    for r in other:
        ax.loglog([r["ms"]], [r["err_v"]], "x", label=f"new: {r['name']}")
    ax.axhline(1e-3, color="grey", lw=0.8, ls=":")
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # the minor labels overlap
    ax.set_xlabel("ms per coupled solve (N = 200, phi 0.4)")
    ax.set_ylabel("relative error of V")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(RESULTS, "farfield_accuracy.png"), dpi=120)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--label", default="new")
    ap.add_argument("--plot-only", action="store_true")
    args = ap.parse_args()
    if not args.plot_only:
        measure(args.label)
    report()


if __name__ == "__main__":
    main()
