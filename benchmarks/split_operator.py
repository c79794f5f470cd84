"""The solver's split form of R_FU (hydrodynamics.SplitOperator) against the pair form, same states.

For each state (--states "N,phi,mu,strain,far"), the jitted evaluate of the
scene is compiled twice in one process: as it is (products from the split
form: 6x6 diagonal blocks plus the (i, j) and (j, i) blocks of each pair) and
with the split replaced by the pair form (one 12x12 product per pair,
hydrodynamics' ``apply``). Both are then timed in turns (--rounds, best of),
so a noisy machine slows both alike. Prints ms per solve, the ratio and the
velocities' distance (rounding only). Writes results/split_operator.{json,md}.

Usage: python benchmarks/split_operator.py [--rounds 10]
         [--states 200,0.4,0.5,0.004,1 1000,0.4,0.5,0.004,1 200,0.45,1,1,0 1000,0.45,1,0.3,0]
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from _common import best_in_turns, compiled_evaluate, write  # noqa: E402
from jaxsusp import hydrodynamics, packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402


@contextlib.contextmanager
def pair_form():
    """Models built inside multiply with the pair form: split is the identity, apply_split is apply."""
    original = hydrodynamics.near_field_model

    def model(*args, **kwargs):
        m = original(*args, **kwargs)
        return dataclasses.replace(m, split=lambda nf, diag=None: nf, apply_split=m.apply)

    hydrodynamics.near_field_model = model
    try:
        yield
    finally:
        hydrodynamics.near_field_model = original


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--states", nargs="+",
                    default=["200,0.4,0.5,0.004,1", "1000,0.4,0.5,0.004,1", "200,0.45,1,1,0", "1000,0.45,1,0.3,0"])
    args = ap.parse_args()
    rows = []
    table = ["| N | phi | mu | strain | far field | contacts | split ms | pair form ms | split / pair | |dV|/|V| |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for spec in args.states:
        n, phi, mu, strain, far = spec.split(",")
        scene = Scene(float(phi), n_particles=int(n), far_field=bool(int(far)), mu=("constant", float(mu)),
                      reduced_shear_rate=1.0, seed=3)
        positions, _ = packing.random_packing(scene)
        runs = {"split": compiled_evaluate(scene, positions=positions, strain=float(strain))}
        with pair_form():
            runs["pair"] = compiled_evaluate(scene, state=runs["split"][1])
        best = best_in_turns(runs, args.rounds)
        v_s, v_p = np.asarray(runs["split"][3].v), np.asarray(runs["pair"][3].v)
        row = dict(N=int(n), phi=float(phi), mu=float(mu), strain=float(strain), far_field=bool(int(far)),
                   contacts=int(runs["split"][3].info["n_contacts"]), split_ms=1e3 * best["split"],
                   pair_ms=1e3 * best["pair"], distance=float(np.linalg.norm(v_s - v_p) / np.linalg.norm(v_p)))
        rows.append(row)
        table.append(f"| {n} | {phi} | {mu} | {strain} | {row['far_field']} | {row['contacts']} | "
                     f"{row['split_ms']:.1f} | {row['pair_ms']:.1f} | {row['split_ms'] / row['pair_ms']:.2f} | "
                     f"{row['distance']:.1e} |")
        print(table[-1], flush=True)
    table += ["", f"One evaluate (velocity solve) per state, best of {args.rounds}, both forms in one process, "
              "timed in turns; constant mu, Gamma 1, from a random packing sheared the strain given."]
    write("split_operator", {"rows": rows}, "\n".join(table))


if __name__ == "__main__":
    main()
