"""Near-field preconditioners of the step: block Jacobi against the two-level scheme.

jaxsusp.two_level adds the rigid motions of n^3 cells of the box to block
Jacobi (docs/numerics.md "Near-field preconditioner"). This script builds one
simulation per preconditioner (block Jacobi; two_level with 2, 3, 4 cells per
side) in the same process, shears one packing by --preshear strain, then times
the same chunk (--chunk strain) from that state with each simulation in turn,
--repeats times (interleaved, so a slow spell of a shared machine hits all of
them). It prints the best and the quartiles of ms per step, the steps, the
iterations (total and the largest of one solve), the dense fallbacks and eta
of the chunk (the same to the solver tolerance); writes results/two_level.{json,md}.

Usage: python benchmarks/two_level.py [--phi 0.45 0.53] [--cells 2 3 4] [--tag TAG]
"""
import argparse

import jax

jax.config.update("jax_enable_x64", True)


from _common import add_interleaved_arguments, add_tag_argument, interleaved_rows, tagged, write  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    add_interleaved_arguments(ap, repeats=15)
    ap.add_argument("--cells", type=int, nargs="*", default=[2, 3, 4])
    ap.add_argument("--translations", type=int, nargs="*", default=[],
                    help="cells per side of two-level variants with the cells' translations only")
    add_tag_argument(ap)
    args = ap.parse_args()
    variants = [("block Jacobi", {})] + [(f"two-level, {c}^3 cells", dict(preconditioner="two_level", coarse_cells=c))
                                         for c in args.cells]
    variants += [(f"two-level, {c}^3 cells, translations", dict(preconditioner="two_level", coarse_cells=c,
                                                                 coarse_motions=3)) for c in args.translations]
    rows = interleaved_rows(args, "preconditioner", variants)
    base = {r["phi"]: r["ms_best"] for r in rows if r["preconditioner"] == "block Jacobi"}
    table = ("| phi | preconditioner | ms/step best | quartile 1 | median | x block Jacobi (best) | steps | iterations | "
             "largest per solve | dense fallbacks | eta |\n|---|---|---|---|---|---|---|---|---|---|---|\n")
    table += "\n".join(
        f"| {r['phi']} | {r['preconditioner']} | {r['ms_best']:.3f} | {r['ms_q25']:.3f} | {r['ms_median']:.3f} | "
        f"{r['ms_best'] / base[r['phi']]:.2f} | {r['steps']} | {r['iterations']} | {r['max_iterations']} | "
        f"{r['direct_solves']} | {r['eta']:.8g} |" for r in rows)
    table += (f"\n\nN = {args.n}, constant mu = 1, Gamma = 1, after {args.preshear} strain; each preconditioner timed "
              f"{args.repeats} times over the same {args.chunk}-strain chunk, interleaved; the scene's default step "
              "(consistent, BiCGStab: two preconditioner calls per iteration).")
    write(tagged("two_level", args.tag), {"rows": rows}, table)


if __name__ == "__main__":
    main()
