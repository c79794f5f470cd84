"""Bit-level fingerprint of the forward simulator, to show that a refactor changes nothing.

Runs a fixed set of short scenes through every code path (rate and stress
control, implicit / explicit Euler / adaptive integrators, near and far field,
with and without lubrication, constant and Brizmer friction) with the public
``make_simulation`` API and records, per output chunk, the step counts and every
strain-averaged observable, plus checksums of the final state, at full precision.
``--lfdem`` adds the LF-DEM reference scene (N = 200, phi = 0.45, mu = 1,
Gamma = 1, 2 strain; about a minute).

Usage:
  python benchmarks/regression_fingerprint.py --out FILE.json [--lfdem]
  python benchmarks/regression_fingerprint.py --compare OLD.json NEW.json [--rtol 1e-12]
"""
import argparse
import json
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402

try:
    from jaxsusp.neighbours import advance_until
except ImportError:  # the simulator before neighbours.advance_until (to fingerprint old commits)
    def advance_until(sim, st, p, target):
        while True:
            new, cs = sim.advance(st, p, target)
            if not bool(cs.overflow):
                return st, new, cs
            st = sim.reallocate(st)

BRIZMER = ("brizmer", 0.27, 0.35)
CASES = {
    "rate_implicit": (dict(phi=0.45, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0), 0.1, 0.02),
    "rate_implicit_lowgamma": (dict(phi=0.45, n_particles=40, mu=BRIZMER, reduced_shear_rate=0.01), 0.05, 0.01),
    "stress_implicit": (dict(phi=0.45, n_particles=40, mu=BRIZMER, control="stress", reduced_stress=1.0), 0.1, 0.02),
    "rate_fixed_dt": (dict(phi=0.40, n_particles=40, mu=("constant", 0.5), reduced_shear_rate=1.0, dt=1e-3), 0.04, 0.02),
    "rate_euler": (dict(phi=0.40, n_particles=30, mu=("constant", 0.5), reduced_shear_rate=1.0, integrator="euler"), 0.004, 0.002),
    "rate_adaptive": (dict(phi=0.40, n_particles=30, mu=("constant", 0.5), reduced_shear_rate=1.0, integrator="adaptive"), 0.004, 0.002),
    "no_lubrication": (dict(phi=0.45, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0, lubrication=False), 0.05, 0.025),
    "frictionless": (dict(phi=0.45, n_particles=40, friction=False, reduced_shear_rate=1.0), 0.05, 0.025),
    "hydro_only": (dict(phi=0.30, n_particles=30, contact=False, friction=False, reduced_shear_rate=1.0), 0.02, 0.01),
    "far_field_rate": (dict(phi=0.40, n_particles=60, mu=("constant", 1.0), reduced_shear_rate=1.0, far_field=True), 0.01, 0.005),
    "far_field_stress": (dict(phi=0.40, n_particles=60, mu=BRIZMER, control="stress", reduced_stress=1.0, far_field=True), 0.01, 0.005),
}
LFDEM = (dict(phi=0.45, n_particles=200, mu=("constant", 1.0), reduced_shear_rate=1.0), 2.0, 0.05)


def run_case(kwargs, strain, chunk):
    scene = Scene(strain=max(strain, chunk), output_every=chunk, **kwargs)
    x, _ = random_packing(scene)
    sim = make_simulation(scene)
    st = sim.init(np.mod(x / sim.box_length, 1.0))
    rows = []
    n_chunks = int(round(strain / chunk))
    t0 = time.perf_counter()
    for k in range(n_chunks):
        target = (k + 1) * chunk
        _, st, cs = advance_until(sim, st, sim.params, target)
        row = {"steps": int(cs.steps), "rejected": int(cs.rejected), "max_iterations": int(cs.max_iterations),
               "direct_solves": int(cs.direct_solves), "min_gap_over_hr": float(cs.min_gap_over_hr)}
        row.update({k_: float(v) for k_, v in cs.mean.items()})
        rows.append(row)
    final = {"u": float(np.sum(np.asarray(st.u) * np.arange(1, st.u.size + 1).reshape(st.u.shape))),
             "y": float(np.sum(np.abs(np.asarray(st.y)))), "strain": float(st.strain), "time": float(st.time),
             "offset": float(st.offset)}
    return {"rows": rows, "final": final, "wall_s": time.perf_counter() - t0}


def compare(old_path, new_path, rtol):
    old, new = json.load(open(old_path)), json.load(open(new_path))
    worst, bad = 0.0, []
    for name in old:
        if name not in new:
            bad.append(f"{name}: missing")
            continue
        a, b = old[name], new[name]
        pairs = [(f"final.{k}", a["final"][k], b["final"][k]) for k in a["final"]]
        if len(a["rows"]) != len(b["rows"]):
            bad.append(f"{name}: {len(a['rows'])} rows vs {len(b['rows'])}")
        for i, (ra, rb) in enumerate(zip(a["rows"], b["rows"])):
            pairs += [(f"row{i}.{k}", ra[k], rb.get(k, float("nan"))) for k in ra]
        for key, x, y in pairs:
            err = abs(x - y) / max(abs(x), 1e-300) if x != y else 0.0
            if not np.isfinite(x) and not np.isfinite(y):
                err = 0.0
            worst = max(worst, err)
            if err > rtol:
                bad.append(f"{name}.{key}: {x!r} -> {y!r} (rel {err:.2e})")
        print(f"{name:<24} wall {a['wall_s']:7.1f} s -> {b['wall_s']:7.1f} s")
    print(f"largest relative difference: {worst:.3e}")
    for line in bad[:50]:
        print("DIFF", line)
    return 1 if bad else 0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out")
    ap.add_argument("--compare", nargs=2)
    ap.add_argument("--rtol", type=float, default=1e-12)
    ap.add_argument("--lfdem", action="store_true")
    ap.add_argument("--only", nargs="*")
    args = ap.parse_args()
    if args.compare:
        sys.exit(compare(*args.compare, args.rtol))
    cases = dict(CASES)
    if args.lfdem:
        cases["lfdem_scene"] = LFDEM
    if args.only:
        cases = {k: v for k, v in cases.items() if k in args.only}
    out = {}
    for name, (kwargs, strain, chunk) in cases.items():
        out[name] = run_case(kwargs, strain, chunk)
        r = out[name]["rows"][-1]
        print(f"{name:<24} {sum(x['steps'] for x in out[name]['rows']):6d} steps  eta {r['eta']:.10g}  "
              f"{out[name]['wall_s']:.1f} s", flush=True)
        json.dump(out, open(args.out, "w"), indent=1)


if __name__ == "__main__":
    main()
