"""Where one implicit step's time goes (near field, LF-DEM scene after --strain).

N = 200 (--n), phi = 0.45, constant mu = 1, Gamma = 1. Each piece of the step
is jitted alone and timed at the same state (best of 20): the geometry of all
listed pairs, packing the pairs in range, the lubrication blocks, the contact
forces, the spring blocks (factored), the split operator the solver multiplies
by (its blocks and diagonal), the block-Jacobi preconditioner, one
matrix-vector product, the stresslets, the implicit step bound, the whole
evaluation and a whole step of advance. What is not CG iterations is the
fixed cost of a step. Writes results/step_cost_breakdown.{json,md}.

Usage: python benchmarks/step_cost_breakdown.py [--n 200] [--strain 1] [--tag before]
"""
import argparse
import math
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

from _common import add_tag_argument, implicit_step_parts, tagged, write  # noqa: E402
from _common import best_ms as _best_ms  # noqa: E402
from jaxsusp import contact_forces as _cf  # noqa: E402
from jaxsusp import neighbours as _nb  # noqa: E402
from jaxsusp import solve as _solve  # noqa: E402
from jaxsusp import velocity as _vel  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402


def best_ms(f, *args, repeats=20):
    """Best time (ms) of jit(f)(*args), compiled first."""
    f = jax.jit(f)
    jax.block_until_ready(f(*args))
    return _best_ms(lambda: jax.block_until_ready(f(*args)), repeats)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--strain", type=float, default=1.0)
    add_tag_argument(ap)
    args = ap.parse_args()
    scene = Scene(phi=0.45, n_particles=args.n, mu=("constant", 1.0), reduced_shear_rate=1.0)
    x, _ = random_packing(scene)
    sim = make_simulation(scene)
    _, st, _ = _nb.advance_until(sim, sim.init(x / scene.box_length), sim.params, args.strain)
    p, n = sim.params, args.n
    hydro, evaluate, geometry, control = implicit_step_parts(scene, sim, _vel.SolveSettings())
    k_slots = max(int(math.ceil(0.4 * st.y.shape[0])), 8)
    geom_all = geometry(st)
    geom, slots, _ = _nb.pairs_in_range(geom_all, k_slots)
    y = st.y[jnp.minimum(slots, st.y.shape[0] - 1)]
    cf = _cf.contact_forces(geom, y, p)
    k = _cf.contact_stiffness(geom, cf, p)
    nf = hydro.assemble(geom)
    dt = float(control.implicit_step(st, p, geom_all))
    springs = _cf.stiffness_blocks(geom, k).scaled(dt)
    split = hydro.split(nf, springs=springs)
    rows = [
        ("geometry of all listed pairs", best_ms(geometry, st)),
        ("pairs in range (packing)", best_ms(lambda g: _nb.pairs_in_range(g, k_slots), geom_all)),
        ("lubrication blocks (assemble)", best_ms(hydro.assemble, geom)),
        ("contact forces", best_ms(lambda g, yy: _cf.contact_forces(g, yy, p), geom, y)),
        ("spring blocks (factored, contact_forces.stiffness_blocks)", best_ms(lambda g: _cf.stiffness_blocks(g, k), geom)),
        # The whole operator returned, so that none of its blocks is compiled away.
        ("split operator (lubrication + springs, diagonal blocks)",
         best_ms(lambda f, s_: hydro.split(f, springs=s_), nf, springs)),
        ("block-Jacobi preconditioner (build + apply)",
         best_ms(lambda d: _solve.block_jacobi(d)(jnp.ones((n, 6))), split.diag)),
        ("one matrix-vector product", best_ms(lambda o, v: jax.lax.fori_loop(0, 10, lambda i, w: hydro.apply_split(o, w) * 1e-2, v),
                                              split, st.v_guess) / 10),
        ("stresslets", best_ms(lambda f, v: hydro.stresslets(f, v, 1.0), nf, st.v_guess)),
        ("implicit step bound", best_ms(lambda s, g: control.implicit_step(s, p, g), st, geom_all)),
        ("evaluation of the implicit step (all of the above + CG)",
         best_ms(lambda s, g: evaluate(s, p, dt, g).v, st, geom_all)),
    ]
    iters = int(jax.jit(lambda s, g: evaluate(s, p, dt, g).info["iterations"])(st, geom_all))
    _, warm, _ = _nb.advance_until(sim, st, p, args.strain + 0.002)
    jax.block_until_ready(warm.u)
    t0 = time.perf_counter()
    _, end, cs = _nb.advance_until(sim, st, p, args.strain + 0.05)
    jax.block_until_ready(end.u)
    per_step = 1e3 * (time.perf_counter() - t0) / int(cs.steps)
    rows.append((f"one step of advance (mean over {int(cs.steps)} steps, "
                 f"{int(cs.total_iterations) / int(cs.steps):.0f} CG iterations each)", per_step))
    matvec = rows[7][1]
    fixed = rows[-2][1] - iters * matvec
    table = (f"N = {n}, after {args.strain} strain; {int(jnp.sum(geom.mask))} of {k_slots} packed slots in range, "
             f"{st.y.shape[0]} listed slots; this state's solve: {iters} CG iterations.\n\n"
             "| piece | ms |\n|---|---|\n" + "\n".join(f"| {name} | {ms:.3f} |" for name, ms in rows)
             + f"\n\nEvaluation minus {iters} products: {fixed:.2f} ms of fixed cost per solve.")
    write(tagged("step_cost_breakdown", args.tag), {"rows": rows, "iterations": iters, "fixed_ms": fixed}, table)


if __name__ == "__main__":
    main()
