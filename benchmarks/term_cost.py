"""What each physical term costs: per-step and per-strain cost with terms on and off.

Scene: phi = 0.45, N = 150 (--n), constant mu = 1, Gamma = 1, implicit
integrator with its automatic step. Term sets (Scene flags):

  all       lubrication + contact + friction (the paper's model without far field)
  -friction lubrication + contact
  -contact  lubrication only
  -lub      contact + friction with Stokes drag only (no pair resistance)
  -lub -friction, drag only (no lubrication, no contact)
  +far_field  all + ``far_field=True`` (FCM far field): "not available" if the
              Scene or make_simulation refuses it, or if the flag changes nothing
              (velocities identical to far_field=False at the same state).

Every term set starts from the same configuration: the full model sheared to
strain 1 (where the Lees-Edwards offset is back to 0, so the positions are a
valid start at zero strain), springs reset. Measured per set:

* ms per velocity solve (``sim.evaluate``, jitted, at that common
  configuration, best of 10): the cost of the terms on one configuration;
* ms per step and steps per strain over --window strain (0.2; --ff-window
  0.05 for the far field) after a warm-up of 0.01 strain (which also
  compiles): the automatic step depends on the terms (contacts and closing
  gaps bound it), so the strain per second is what a user gets.

Outputs: results/term_cost.{json,md}. The machine is shared: timings are noisy.

Usage: python benchmarks/term_cost.py [--n 150] [--window 0.2]
"""
from __future__ import annotations

import argparse
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from _common import block, peak_rss_mb, write  # noqa: E402
from jaxsusp.neighbours import advance_until  # noqa: E402
from jaxsusp import neighbours as nb  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402

TERM_SETS = (
    ("all", dict(lubrication=True, contact=True, friction=True)),
    ("-friction", dict(lubrication=True, contact=True, friction=False)),
    ("-contact (lubrication only)", dict(lubrication=True, contact=False, friction=False)),
    ("-lubrication (contact + friction, drag)", dict(lubrication=False, contact=True, friction=True)),
    ("-lubrication -friction (contact, drag)", dict(lubrication=False, contact=True, friction=False)),
    ("drag only", dict(lubrication=False, contact=False, friction=False)),
)


def best_of(fn, k=5):
    walls = []
    for _ in range(k):
        t0 = time.perf_counter()
        block(fn())
        walls.append(time.perf_counter() - t0)
    return min(walls)


def common_configuration(base, preshear):
    """Cartesian positions (N, 3) of the full model after ``preshear`` strain (integer: offset 0)."""
    sim = make_simulation(base)
    x, _ = random_packing(base)
    st = sim.init(x / base.box_length)
    t0 = time.perf_counter()
    _, st, cs = advance_until(sim, st, sim.params, preshear)
    block(st)
    if not bool(cs.finite):
        raise RuntimeError("pre-shear went non-finite")
    off = float(st.offset)
    if abs(off) > 1e-9:
        raise RuntimeError(f"Lees-Edwards offset {off} is not 0 after strain {preshear}: use an integer strain")
    x = np.mod(np.asarray(nb.to_cartesian(st.u, base.box_length, st.offset)), base.box_length)
    print(f"pre-shear to {preshear}: {int(cs.steps)} steps, {time.perf_counter() - t0:.1f} s", flush=True)
    return x


def measure(scene, x, window, warmup=0.01):
    sim = make_simulation(scene)
    st = sim.init(np.mod(x / scene.box_length, 1.0))
    ev_fn = lambda: sim.evaluate(st, sim.params)  # noqa: E731
    block(ev_fn())  # compile
    solve_s = best_of(ev_fn, 10)
    ev = ev_fn()
    t0 = time.perf_counter()
    _, st, cs = advance_until(sim, st, sim.params, warmup)
    block(st)
    warm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, st2, cs = advance_until(sim, st, sim.params, warmup + window)
    block(st2)
    wall = time.perf_counter() - t0
    steps = int(cs.steps)
    return ev, dict(
        solve_ms=1e3 * solve_s,
        solve_cg_iterations=int(ev.info["iterations"]),
        warmup_compile_s=warm_s,
        steps=steps,
        ms_per_step=1e3 * wall / max(steps, 1),
        steps_per_strain=steps / window,
        s_per_strain=wall / window,
        cg_iterations_max=int(cs.max_iterations),
        finite=bool(cs.finite),
        contacts=int(ev.info["n_contacts"]),
        eta=float(cs.mean["eta"]),
        neighbour_idx_shape=list(st2.nbrs.idx.shape),
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=150)
    ap.add_argument("--phi", type=float, default=0.45)
    ap.add_argument("--window", type=float, default=0.2)
    ap.add_argument("--preshear", type=float, default=1.0)
    ap.add_argument("--ff-window", type=float, default=0.05, help="timed window of the far-field set (its steps cost seconds)")
    args = ap.parse_args()
    base = Scene(phi=args.phi, n_particles=args.n, mu=("constant", 1.0), reduced_shear_rate=1.0)
    print(base.describe(), flush=True)
    x = common_configuration(base, args.preshear)
    rows = []
    ev_all = None
    for name, flags in TERM_SETS:
        ev, r = measure(base.replace(**flags), x, args.window)
        if name == "all":
            ev_all = ev
        rows.append(dict(terms=name, available=True, **flags, **r))
        print(name, r, flush=True)

    # Far field: only if the simulator actually does something with the flag.
    ff = dict(terms="+far_field (all + far field)", lubrication=True, contact=True, friction=True, far_field=True)
    try:
        scene_ff = base.replace(far_field=True)
        sim_ff = make_simulation(scene_ff)
        st = sim_ff.init(np.mod(x / base.box_length, 1.0))
        ev_ff = sim_ff.evaluate(st, sim_ff.params)
        diff = float(np.max(np.abs(np.asarray(ev_ff.v) - np.asarray(ev_all.v))))
        if diff == 0.0:
            ff.update(available=False, note="not available: Scene(far_field=True) is accepted but make_simulation "
                      "ignores it (velocities identical to far_field=False at the same state)")
        else:
            ev, r = measure(scene_ff, x, args.ff_window)
            ff.update(available=True, velocity_change_vs_all=diff, **r)
    except Exception as err:  # noqa: BLE001 - recorded, not hidden
        ff.update(available=False, note=f"not available: {type(err).__name__}: {err}".split("\n")[0][:300])
    rows.append(ff)
    print(ff, flush=True)

    ref = rows[0]
    lines = [f"phi = {args.phi}, N = {args.n}, constant mu = 1, Gamma = 1, implicit (automatic step); common start: the "
             f"full model sheared to strain {args.preshear}. 2 shared cores (load average {os.getloadavg()[0]:.1f} at "
             "the end): noisy, +-30 % or more.", "",
             "| terms | ms / velocity solve | CG it (solve) | ms / step | x all | steps / strain | s / strain | x all | max CG it | contacts | eta (window) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if not r.get("available"):
            lines.append(f"| {r['terms']} | {r['note']} |" + " |" * 9)
            continue
        lines.append(f"| {r['terms']} | {r['solve_ms']:.3g} | {r['solve_cg_iterations']} | {r['ms_per_step']:.3g} | "
                     f"{r['ms_per_step'] / ref['ms_per_step']:.2f} | {r['steps_per_strain']:.0f} | {r['s_per_strain']:.3g} | "
                     f"{r['s_per_strain'] / ref['s_per_strain']:.2f} | {r['cg_iterations_max']} | {r['contacts']} | {r['eta']:.4g} |")
    lines += ["", f"peak RSS {peak_rss_mb():.0f} MiB"]
    write("term_cost", dict(scene=base.to_dict(), window=args.window, preshear=args.preshear, rows=rows,
                            load_average=os.getloadavg()), "\n".join(lines))


if __name__ == "__main__":
    main()
