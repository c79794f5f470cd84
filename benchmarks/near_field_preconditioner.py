"""Preconditioners of the near-field velocity solve on the LF-DEM scene's contact network.

N = 200, phi = 0.45, constant mu = 1, Gamma = 1, sheared --strain (2 by
default: the network is formed). At that state the implicit step's operator
(drag + lubrication + dt springs) is built densely and studied in NumPy:
- the spectrum of the block-Jacobi-preconditioned operator (condition number,
  how many small eigenvalues, how extended and translational their modes are);
- PCG iterations to 1e-6 (cold start and from the previous step's velocities)
  for block Jacobi, exact cluster blocks (greedy matching, clusters of
  <= 2 .. 16), block Jacobi plus the rigid modes of contact clusters, two-level
  schemes on geometric cells (additive and a symmetric two-grid cycle), and
  cluster blocks plus rigid modes of clusters;
- the time of a sparse LU (SciPy) and a dense Cholesky of the matrix.
Then the jitted evaluation of the step in JAX (block Jacobi against
jaxsusp.clusters at 1 and 2 matching rounds) at cg_tol 1e-9, 1e-6, 1e-4:
iterations and ms per solve (best of 10), same state, same process.
Writes results/near_field_preconditioner.{json,md}.

Usage: python benchmarks/near_field_preconditioner.py [--strain 2]
"""
import argparse
import math
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sla  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.csgraph as csg  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402

from _common import implicit_step_evaluation, write  # noqa: E402
from jaxsusp import contact_forces as _cf  # noqa: E402
from jaxsusp import hydrodynamics as _hyd  # noqa: E402
from jaxsusp import neighbours as _nb  # noqa: E402
from jaxsusp import step_control as _sc  # noqa: E402
from jaxsusp import velocity as _vel  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402


def operator_at(scene, sim, st):
    """Dense operator, forcing and pair data of the implicit step at state st."""
    p, n, L = sim.params, scene.n_particles, sim.box_length
    radii = jnp.asarray(sim.radii)
    gc = float(scene.structure.lubrication_cutoff)
    hydro = _hyd.near_field_model(radii, lubrication=True, gap_cutoff=gc)
    geom_all = _nb.pair_geometry(st.u, radii, _nb.pairs(st.nbrs), L, st.offset, jnp.inf)
    geom_all = geom_all._replace(mask=geom_all.mask & (geom_all.gap < gc * 0.5 * (geom_all.a_i + geom_all.a_j)))
    geom, slots, _ = _nb.pairs_in_range(geom_all, max(int(math.ceil(0.4 * st.y.shape[0])), 8))
    cf = _cf.contact_forces(geom, st.y[jnp.minimum(slots, st.y.shape[0] - 1)], p, friction=True)
    nf = hydro.assemble(geom)
    control = _sc.make_step_control(_sc.StepSettings(), fixed_dt=None, contact=True, friction=True, lubrication=True)
    dt = float(control.implicit_step(st, p, geom_all))
    k = _cf.contact_stiffness(geom, cf, p, friction=True)
    springs = dt * _cf.stiffness_pair_blocks(geom, k)
    op = nf._replace(fu=nf.fu + springs)
    affine = dt * _cf.pair_to_particles(geom, _cf.spring_force_rate(geom, k, jnp.zeros((n, 6)), 1.0), n)
    b = hydro.shear_forcing(nf) + affine + _cf.particle_forces(geom, cf, n)
    real = np.asarray(geom.mask & (geom.i != geom.j))
    return dict(a=np.asarray(hydro.dense(op)), a_lub=np.asarray(hydro.dense(nf)), b=np.asarray(b).reshape(-1),
                x0=np.asarray(st.v_guess).reshape(-1), i=np.asarray(geom.i)[real], j=np.asarray(geom.j)[real],
                r=np.asarray(geom.r)[real], closed=np.asarray(cf.closed)[real], u=np.asarray(st.u),
                L=L, offset=float(st.offset), dt=dt, n_pairs=int(real.sum()), n_contacts=int(np.asarray(cf.closed).sum()))


def pcg(a, b, m, tol=1e-6, x0=None, maxit=3000):
    x = np.zeros_like(b) if x0 is None else x0.copy()
    r = b - a @ x
    z = m(r)
    p, rz, bn = z.copy(), r @ z, np.linalg.norm(b)
    for k in range(maxit):
        if np.linalg.norm(r) <= tol * bn:
            return k
        ap = a @ p
        al = rz / (p @ ap)
        x += al * p
        r -= al * ap
        z = m(r)
        rzn = r @ z
        p = z + rzn / rz * p
        rz = rzn
    return maxit


def skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def study(d):
    """The NumPy study of one operator: dict of results."""
    a, b, x0 = d["a"], d["b"], d["x0"]
    n = a.shape[0] // 6
    I, J = d["i"], d["j"]
    blocks = np.stack([a[6 * k:6 * k + 6, 6 * k:6 * k + 6] for k in range(n)])
    binv = np.linalg.inv(blocks)

    def bj(r):
        return np.einsum("nij,nj->ni", binv, r.reshape(n, 6)).reshape(-1)

    out = {"n_pairs": d["n_pairs"], "n_contacts": d["n_contacts"]}
    lam, vec = sla.eigh(a, sla.block_diag(*blocks))
    modes = []
    for k in (0, 1, 2, 5, 10, 20, 50):
        v = vec[:, k].reshape(n, 6)
        e = (v**2).sum(1)
        e /= e.sum()
        modes.append(dict(k=k, eigenvalue=float(lam[k]), participating_particles=float(1 / (e**2).sum()),
                          translational_share=float((v[:, :3] ** 2).sum() / (v**2).sum())))
    out["spectrum"] = dict(condition=float(lam[-1] / lam[0]), below_0_05=int((lam < 0.05).sum()),
                           below_0_1=int((lam < 0.1).sum()), modes=modes)
    rows = [dict(name="block Jacobi", coarse=0, cold=pcg(a, b, bj), warm=pcg(a, b, bj, x0=x0))]
    a_lub = d["a_lub"]
    bl_lub = np.linalg.inv(np.stack([a_lub[6 * k:6 * k + 6, 6 * k:6 * k + 6] for k in range(n)]))
    rows.append(dict(name="block Jacobi, lubrication only (no springs)", coarse=0,
                     cold=pcg(a_lub, b, lambda r: np.einsum("nij,nj->ni", bl_lub, r.reshape(n, 6)).reshape(-1)),
                     warm=None))

    off = np.array([np.linalg.norm(a[6 * i:6 * i + 6, 6 * j:6 * j + 6]) for i, j in zip(I, J)])
    tr = np.array([np.trace(x) for x in blocks])
    w = off / np.sqrt(tr[I] * tr[J])

    def greedy(max_size):
        agg = np.arange(n)
        for _ in range(int(round(math.log2(max_size)))):
            ai, aj = agg[I], agg[J]
            weights = {}
            for a1, a2, ww in zip(ai, aj, w):
                if a1 != a2:
                    key = (min(a1, a2), max(a1, a2))
                    weights[key] = weights.get(key, 0.0) + ww
            size = np.bincount(agg, minlength=n)
            used, new = set(), {}
            for (a1, a2), _ww in sorted(weights.items(), key=lambda t: -t[1]):
                if a1 in used or a2 in used or size[a1] + size[a2] > max_size:
                    continue
                used |= {a1, a2}
                new[a2] = a1
            agg = np.array([new.get(x, x) for x in agg])
        return agg

    def cluster_blocks(agg):
        inv = []
        for c in np.unique(agg):
            idx = (6 * np.nonzero(agg == c)[0][:, None] + np.arange(6)).ravel()
            inv.append((idx, np.linalg.inv(a[np.ix_(idx, idx)])))

        def m(r):
            z = np.zeros_like(r)
            for idx, iv in inv:
                z[idx] = iv @ r[idx]
            return z

        return m

    for size in (2, 4, 8, 16):
        m = cluster_blocks(greedy(size))
        rows.append(dict(name=f"exact cluster blocks, <= {size} particles", coarse=0, cold=pcg(a, b, m),
                         warm=pcg(a, b, m, x0=x0)))

    def with_coarse(p_cols, smoother):
        pm = np.array(p_cols).T
        aci = np.linalg.inv(pm.T @ a @ pm)

        def q(r):
            return pm @ (aci @ (pm.T @ r))

        def add(r):
            return smoother(r) + q(r)

        def two_grid(r):
            z = 0.7 * smoother(r)
            z = z + q(r - a @ z)
            return z + 0.7 * smoother(r - a @ z)

        return pm.shape[1], add, two_grid

    def rigid_modes(lab, positions):
        cols = []
        for c in np.unique(lab):
            idx = np.nonzero(lab == c)[0]
            if len(idx) < 2:
                continue
            ctr = positions[idx].mean(0)
            for k in range(6):
                v = np.zeros((n, 6))
                if k < 3:
                    v[idx, k] = 1.0
                else:
                    e = np.zeros(3)
                    e[k - 3] = 1.0
                    v[idx, 3:] = e
                    v[idx, :3] = np.cross(e, positions[idx] - ctr)
                cols.append(v.reshape(-1))
        return cols

    def unwrapped(lab, edges):
        """Positions inside each cluster from the pair vectors (clusters may wrap the box)."""
        pos = np.full((n, 3), np.nan)
        adj = [[] for _ in range(n)]
        for e in np.nonzero(edges)[0]:
            adj[I[e]].append((J[e], d["r"][e]))
            adj[J[e]].append((I[e], -d["r"][e]))
        for c in np.unique(lab):
            root = np.nonzero(lab == c)[0][0]
            pos[root] = 0.0
            todo = [root]
            while todo:
                q_ = todo.pop()
                for v, rr in adj[q_]:
                    if np.isnan(pos[v, 0]):
                        pos[v] = pos[q_] + rr
                        todo.append(v)
        return np.nan_to_num(pos)

    closed = d["closed"]
    g = sp.coo_matrix((np.ones(closed.sum()), (I[closed], J[closed])), shape=(n, n))
    _, lab = csg.connected_components(g, directed=False)
    dim, add, _ = with_coarse(rigid_modes(lab, unwrapped(lab, closed)), bj)
    rows.append(dict(name=f"block Jacobi + rigid modes of contact clusters (largest {np.bincount(lab).max()})",
                     coarse=dim, cold=pcg(a, b, add), warm=pcg(a, b, add, x0=x0)))
    box = np.array([[d["L"], d["offset"] * d["L"], 0], [0, d["L"], 0], [0, 0, d["L"]]])
    for nc in (2, 3, 4, 5):
        cell = np.floor(d["u"] * nc).astype(int) % nc
        lab = (cell[:, 0] * nc + cell[:, 1]) * nc + cell[:, 2]
        pos = (d["u"] - (cell + 0.5) / nc) @ box.T
        dim, add, two = with_coarse(rigid_modes(lab, pos), bj)
        rows.append(dict(name=f"two-level, {nc**3} geometric cells, additive", coarse=dim, cold=pcg(a, b, add),
                         warm=pcg(a, b, add, x0=x0)))
        rows.append(dict(name=f"two-level, {nc**3} geometric cells, symmetric two-grid cycle (3 products/iteration)",
                         coarse=dim, cold=pcg(a, b, two), warm=pcg(a, b, two, x0=x0)))
    agg4 = greedy(4)
    dim, add, _ = with_coarse(rigid_modes(agg4, unwrapped(agg4, agg4[I] == agg4[J])), cluster_blocks(agg4))
    rows.append(dict(name="cluster blocks (<= 4) + rigid modes of the same clusters", coarse=dim,
                     cold=pcg(a, b, add), warm=pcg(a, b, add, x0=x0)))
    out["iterations"] = rows
    t = time.perf_counter()
    spla.splu(sp.csc_matrix(a))
    t_lu = time.perf_counter() - t
    t = time.perf_counter()
    np.linalg.cholesky(a)
    out["direct_ms"] = dict(sparse_lu=1e3 * t_lu, dense_cholesky=1e3 * (time.perf_counter() - t))
    return out


def jax_solves(scene, sim, st):
    """ms per evaluation of the implicit step and its iterations, per preconditioner and tolerance."""
    p = sim.params
    rows, ref = [], None
    for tol in (1e-9, 1e-6, 1e-4):
        for pre, rounds in (("block_jacobi", 1), ("cluster", 1), ("cluster", 2)):
            settings = _vel.SolveSettings(cg_tol=tol, cg_maxiter=2000, direct_fallback=False, preconditioner=pre,
                                          cluster_rounds=rounds)
            f = implicit_step_evaluation(scene, sim, settings)
            e = f(st, p)
            jax.block_until_ready(e.v)
            best = math.inf
            for _ in range(10):
                t = time.perf_counter()
                e = f(st, p)
                jax.block_until_ready(e.v)
                best = min(best, time.perf_counter() - t)
            if ref is None:
                ref = e.v
            rows.append(dict(cg_tol=tol, preconditioner=pre if pre == "block_jacobi" else f"cluster, <= {2**rounds}",
                             iterations=int(e.info["iterations"]), ms=1e3 * best,
                             velocity_err_vs_first=float(jnp.linalg.norm(e.v - ref) / jnp.linalg.norm(ref))))
            print(rows[-1], flush=True)
    return rows


def lfdem_state(strain):
    """(scene, sim, state): the LF-DEM scene (N = 200, phi 0.45, mu 1, Gamma 1, cg_tol 1e-6)
    sheared ``strain`` from its random packing."""
    scene = Scene(phi=0.45, n_particles=200, mu=("constant", 1.0), reduced_shear_rate=1.0)
    x, _ = random_packing(scene)
    sim = make_simulation(scene, cg_tol=1e-6)
    st = sim.init(x / scene.box_length)
    _, st, _ = _nb.advance_until(sim, st, sim.params, strain)
    return scene, sim, st


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--strain", type=float, default=2.0)
    args = ap.parse_args()
    scene, sim, st = lfdem_state(args.strain)
    res = study(operator_at(scene, sim, st))
    res["jax"] = jax_solves(scene, sim, st)
    sp_ = res["spectrum"]
    table = (f"State after {args.strain} strain: {res['n_pairs']} pairs in range, {res['n_contacts']} contacts.\n\n"
             f"Block-Jacobi-preconditioned operator: condition number {sp_['condition']:.3g}; "
             f"{sp_['below_0_05']} eigenvalues below 0.05, {sp_['below_0_1']} below 0.1 (of {6 * 200}).\n\n"
             "| mode | eigenvalue | particles taking part | translational share |\n|---|---|---|---|\n")
    table += "\n".join(f"| {m['k']} | {m['eigenvalue']:.4f} | {m['participating_particles']:.0f} | "
                       f"{m['translational_share']:.2f} |" for m in sp_["modes"])
    table += ("\n\nPCG iterations to 1e-6 (NumPy, same operator and forcing):\n\n"
              "| preconditioner | coarse unknowns | cold start | from the previous velocities |\n|---|---|---|---|\n")
    table += "\n".join(f"| {r['name']} | {r['coarse']} | {r['cold']} | {r['warm'] if r['warm'] is not None else '-'} |"
                       for r in res["iterations"])
    table += (f"\n\nDirect: sparse LU {res['direct_ms']['sparse_lu']:.1f} ms, dense Cholesky "
              f"{res['direct_ms']['dense_cholesky']:.1f} ms.\n\n"
              "Jitted evaluation of the implicit step (JAX, best of 10, same state):\n\n"
              "| cg_tol | preconditioner | iterations | ms per evaluation | velocity difference from the first row |\n"
              "|---|---|---|---|---|\n")
    table += "\n".join(f"| {r['cg_tol']:.0e} | {r['preconditioner']} | {r['iterations']} | {r['ms']:.2f} | "
                       f"{r['velocity_err_vs_first']:.1e} |" for r in res["jax"])
    write("near_field_preconditioner", res, table)


if __name__ == "__main__":
    main()
