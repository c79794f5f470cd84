"""Members of one point batched into one program (jaxsusp.members) against one by one.

The simulation-based fit's window (inverse.window_response): phi = 0.45, the
Brizmer law, Gamma = 3, fixed dt = 5e-4, relax 0.01 then a 0.02 window with
d<eta>/d ln Lc by forward mode, from M random packings (no pre-shear: the
cost per step is what is compared). For each M the serial members and the
batched members run back to back in this process; each is timed on its
second call (the first compiles, its time is reported separately). Also
checked: the batched values and derivatives equal the serial ones.

On a CPU the batch cannot be faster: one member already keeps the cores busy
through XLA's threads, and a batch runs its slowest member's CG iterations
for every member. The option is for an accelerator, where an N = 30-200
member leaves most of the device idle; run this script there (the backend is
in the results' machine line).

Usage: python benchmarks/batched_members.py [--n 50] [--members 4 16]
Writes benchmarks/results/batched_members.{json,md}.
"""
from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("JAXSUSP_COMPILATION_CACHE", "0")

from _common import write  # noqa: E402


def _rel_difference(a, b) -> float:
    import numpy as np

    return float(np.max(np.abs(a - b) / np.maximum(np.maximum(np.abs(a), np.abs(b)), 1e-300)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--members", type=int, nargs="+", default=[4, 16])
    ap.add_argument("--window", type=float, default=0.02)
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from inverse import simfit as sf
    from jaxsusp import neighbours as nb
    from jaxsusp.scene import Scene

    scene = Scene(phi=0.45, n_particles=args.n, mu=("brizmer",), reduced_shear_rate=3.0, dt=5e-4)
    kw = dict(window=args.window, relax=0.01, wrt=("log_lc",), observables=("eta",))
    rows = []
    for m in args.members:
        out = {}
        for batched in (False, True):
            ens = sf.presheared_ensemble(scene, m, 0.0, seed0=1000, batched=batched)
            t0 = time.perf_counter()
            sf.window_response(ens, **kw)
            t_first = time.perf_counter() - t0
            out[batched] = (t_first, ens, sf.window_response(ens, **kw))
        (c_s, e_s, r_s), (c_b, _, r_b) = out[False], out[True]
        diff = max(_rel_difference(r_b.member_values, r_s.member_values),
                   _rel_difference(r_b.member_jacobian, r_s.member_jacobian))
        # A neighbour overflow reallocates one member alone, or every member of a batch:
        # other buffer widths, another order of some sums.
        widened = nb.capacity(r_s.states[0].nbrs) > nb.capacity(e_s.states[0].nbrs)
        strain = m * (kw["window"] + kw["relax"])
        rows.append(dict(members=m, serial_s=r_s.wall_s, batched_s=r_b.wall_s, ratio=r_b.wall_s / r_s.wall_s,
                         serial_first_s=c_s, batched_first_s=c_b, steps=int(np.max(r_s.steps)),
                         serial_member_strain_per_s=strain / r_s.wall_s,
                         batched_member_strain_per_s=strain / r_b.wall_s, max_rel_difference=diff,
                         buffers_widened=bool(widened)))
        print(rows[-1], flush=True)
    table = ["| members | serial s | batched s | batched / serial | first call s (serial, batched) | "
             "member-strain per s (serial, batched) | max rel. difference | buffers widened |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        table.append(f"| {r['members']} | {r['serial_s']:.2f} | {r['batched_s']:.2f} | {r['ratio']:.2f} | "
                     f"{r['serial_first_s']:.1f}, {r['batched_first_s']:.1f} | "
                     f"{r['serial_member_strain_per_s']:.3f}, {r['batched_member_strain_per_s']:.3f} | "
                     f"{r['max_rel_difference']:.1e} | {'yes' if r['buffers_widened'] else 'no'} |")
    table.append("")
    table.append(f"N = {args.n}, phi = 0.45, Brizmer law, Gamma = 3, dt = 5e-4, relax 0.01 + window "
                 f"{args.window}, d<eta>/d ln Lc by forward mode; timed on the second call (the first "
                 "compiles). Serial and batched back to back in one process.")
    write("batched_members", {"rows": rows, "n": args.n, "window": args.window}, "\n".join(table))


if __name__ == "__main__":
    main()
