"""Sparse direct solvers and algebraic multigrid on the LF-DEM scene's near-field operator.

The same operator as benchmarks/near_field_preconditioner.py (N = 200,
phi = 0.45, constant mu = 1, Gamma = 1, after --strain of shear: drag +
lubrication + dt springs of the implicit step, 1200 unknowns), as a SciPy
sparse matrix. Timed (best of --repeats, factorisation + one solve, as a step
would need): dense Cholesky (SciPy/LAPACK), SuperLU with each column ordering
and its fill, a sparse LDL^T with AMD ordering (qdldl, where installed), and
smoothed-aggregation algebraic multigrid as a CG preconditioner (PyAMG,
where installed; near-null space: the six unit translations/rotations per
particle): setup time, levels, CG iterations to 1e-6. The reference is the
jitted near-field step of the same scene (docs/numerics.md, ~10 ms). Neither
qdldl nor PyAMG is a dependency of jaxsusp: install them to measure.
Writes results/near_field_direct.{json,md}.

Usage: python benchmarks/near_field_direct.py [--strain 2] [--repeats 10]
"""
import argparse

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import scipy.linalg as sla  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402

from _common import best_ms, write  # noqa: E402
from near_field_preconditioner import lfdem_state, operator_at  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--strain", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    d = operator_at(*lfdem_state(args.strain))
    a, b = d["a"], d["b"]
    A = sp.csc_matrix(a)
    rows = [dict(method="dense Cholesky (LAPACK)", ms=best_ms(lambda: sla.cho_solve(sla.cho_factor(a), b), args.repeats),
                 note="")]
    for order in ("COLAMD", "MMD_AT_PLUS_A", "MMD_ATA", "NATURAL"):
        fill = spla.splu(A, permc_spec=order).L.nnz
        rows.append(dict(method=f"SuperLU, {order}", ms=best_ms(lambda: spla.splu(A, permc_spec=order).solve(b),
                                                                 args.repeats), note=f"L has {fill} nonzeros"))
    try:
        import qdldl

        x_q = qdldl.Solver(A).solve(b)
        res = np.linalg.norm(a @ x_q - b) / np.linalg.norm(b)
        rows.append(dict(method="qdldl LDL^T, AMD", ms=best_ms(lambda: qdldl.Solver(A).solve(b), args.repeats),
                         note=f"residual {res:.1e}"))
    except ImportError:
        rows.append(dict(method="qdldl LDL^T, AMD", ms=float("nan"), note="not installed"))
    try:
        import pyamg

        near_null = np.zeros((a.shape[0], 6))
        for k in range(6):
            near_null[k::6, k] = 1.0
        A_csr = sp.csr_matrix(a)
        setup = best_ms(lambda: pyamg.smoothed_aggregation_solver(A_csr, B=near_null, max_coarse=50), args.repeats)
        ml = pyamg.smoothed_aggregation_solver(A_csr, B=near_null, max_coarse=50)
        residuals = []
        ml.solve(b, tol=1e-6, accel="cg", residuals=residuals)
        sizes = "/".join(str(level.A.shape[0]) for level in ml.levels)
        rows.append(dict(method="PyAMG smoothed aggregation + CG", ms=setup,
                         note=f"setup only; {len(ml.levels)} levels ({sizes} unknowns), "
                              f"{len(residuals) - 1} CG iterations to 1e-6"))
    except ImportError:
        rows.append(dict(method="PyAMG smoothed aggregation + CG", ms=float("nan"), note="not installed"))
    table = [f"LF-DEM scene after {args.strain} strain: {a.shape[0]} unknowns, {A.nnz} nonzeros, "
             f"{d['n_pairs']} pairs in range, {d['n_contacts']} contacts; best of {args.repeats}.", "",
             "| method | ms (factor + solve) | note |", "|---|---|---|"]
    table += [f"| {r['method']} | {r['ms']:.1f} | {r['note']} |" for r in rows]
    write("near_field_direct", {"rows": rows, "unknowns": a.shape[0], "nonzeros": int(A.nnz)}, "\n".join(table))


if __name__ == "__main__":
    main()
