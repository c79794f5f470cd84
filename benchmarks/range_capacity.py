"""Cost of a step against the capacity of the packed pairs in range (range_fraction).

Every pair product of the velocity solve, the lubrication blocks and the contact
forces run over all K = range_fraction x P packed slots (P the neighbour list's
pair slots), used or not (docs/numerics.md "Pairs in range"). This script
builds one simulation per range_fraction in the same process, shears one
packing by --preshear strain, then times the same chunk (--chunk strain) from
that state with each simulation in turn, --repeats times (interleaved, so a
slow spell of a shared machine hits all of them). It prints the best and the
quartiles of ms per step, the steps, iterations and eta of the chunk (equal
unless a capacity overflows and the list is reallocated), and the fraction of
slots in range at the start; writes results/range_capacity.{json,md}.

With one fraction and --tag it times one code's step (PYTHONPATH=<worktree of
an older commit> for the other side of a before/after).

Usage: python benchmarks/range_capacity.py [--phi 0.45 0.53] [--fractions 0.4 0.3 0.25] [--tag before]
"""
import argparse

import jax

jax.config.update("jax_enable_x64", True)


from _common import add_interleaved_arguments, add_tag_argument, interleaved_rows, tagged, write  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    add_interleaved_arguments(ap, repeats=40)
    ap.add_argument("--fractions", type=float, nargs="+", default=[0.4, 0.3, 0.25])
    add_tag_argument(ap)
    args = ap.parse_args()
    rows = interleaved_rows(args, "range_fraction", [(f, dict(range_fraction=f)) for f in args.fractions])
    base = {r["phi"]: r["ms_best"] for r in rows if r["range_fraction"] == args.fractions[0]}
    table = ("| phi | range_fraction | ms/step best | quartile 1 | median | x first (best) | steps | iterations | eta | "
             "list slots at the end |\n|---|---|---|---|---|---|---|---|---|---|\n")
    table += "\n".join(
        f"| {r['phi']} | {r['range_fraction']} | {r['ms_best']:.3f} | {r['ms_q25']:.3f} | {r['ms_median']:.3f} | "
        f"{r['ms_best'] / base[r['phi']]:.2f} | {r['steps']} | {r['iterations']} | {r['eta']:.10g} | {r['slots']} |"
        for r in rows)
    table += (f"\n\nN = {args.n}, constant mu = 1, Gamma = 1, after {args.preshear} strain; each fraction timed "
              f"{args.repeats} times over the same {args.chunk}-strain chunk, interleaved. More list slots at the end "
              "than at the start: the capacity overflowed and the list was reallocated (the chunk redone).")
    write(tagged("range_capacity", args.tag), {"rows": rows}, table)


if __name__ == "__main__":
    main()
