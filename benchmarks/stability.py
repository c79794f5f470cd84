"""Stability suite of the forward simulator (slow; not part of the default tests).

Each case is a short run from a fresh random packing (N = 40, strain 0.3 by
default; --full: N = 100, strain 1) with the default integrator ("implicit",
automatic step) over the hazards of the model:

* stiffness: delta_c/hr in {5e-2, 1e-2, 1e-3} (the normal stiffness grows like
  Lc/delta_c);
* rate control: Gamma = 1e-3 .. 1e3 (Lc = 6 pi / Gamma: stiff contacts at low
  Gamma, soft ones and deep asperity overlaps at high Gamma);
* stress control: Sigma12/Sigma_c = eta_S Gamma in {1e-2, 1, 1e2};
* volume fraction: phi = 0.3 .. 0.56;
* constant friction mu = 0 .. 10 and inf;
* the Brizmer law (eq. 2.11), which diverges as Fn -> 0, at Gamma = 1e-3, 1, 1e3;
* the FCM far field (N = 60 at least) at Gamma = 1e-2, 1, 1e2.

Recorded per case: NaN/inf anywhere (``cs.finite`` of every chunk), the
smallest gap over hr (the asperity wall must keep it above 0.2), the largest CG
iteration count, CG convergence and residual, steps, rejections, wall time, the
window-averaged viscosity, and a forward-mode derivative: ``jax.jvp`` of the
window-averaged eta (a further --jvp-window strain from the end state) with
respect to ``params.lc``, reported as d eta / d ln Lc, with a central finite
difference (relative step 1e-3, same start state) beside it for information
(the automatic step makes the step count depend on Lc, so the two may differ
by more than round-off; only finiteness is a pass criterion).

A case FAILS if: it raises, any chunk is non-finite, min gap < 0.2 hr, CG did
not converge, the derivative is not finite, or the step size collapses (one
chunk of --chunk strain needs more than --max-steps steps). A case whose run exceeds the
wall budget (--budget seconds) is reported as INCOMPLETE with the strain it
reached (too slow is not unstable, but it is reported). Nothing is hidden: every
case gets a row, failures say what happened.

Cases that differ only in traced parameters (Gamma under rate control,
delta_c/hr, the values of a friction law of one kind) share one compiled
simulation (the case's own ``make_simulation(scene).params`` are used, so the
physics is exactly that of the case's scene); this saves a compilation per case.

Outputs: results/stability.{json,md}.

Usage: python benchmarks/stability.py [--full] [--only NAME ...] [--budget 300] [--resume]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
import traceback

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _common import RESULTS, block, peak_rss_mb, write  # noqa: E402
from jaxsusp.neighbours import advance_until  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import FRICTION_LAWS, Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402

GAP_FLOOR = 0.2
JAMMED_Z = 4.0
_CANONICAL_LAW = {"constant": ("constant", 1.0), "brizmer": ("brizmer", 0.27, 0.35)}
assert set(_CANONICAL_LAW) == set(FRICTION_LAWS)


def cases(n):
    """(name, category, Scene kwargs) of every case."""
    base = dict(phi=0.45, n_particles=n, mu=("constant", 1.0), reduced_shear_rate=1.0)
    out = []
    for dc in (5e-2, 1e-2, 1e-3):
        out.append((f"delta_c/hr={dc:g}", "stiffness", {**base, "delta_c_over_hr": dc}))
    for g in (1e-3, 1e-2, 1e-1, 1e1, 1e2, 1e3):
        out.append((f"Gamma={g:g}", "rate control", {**base, "reduced_shear_rate": g}))
    for s in (1e-2, 1.0, 1e2):
        kw = {**base, "control": "stress", "reduced_stress": s}
        kw.pop("reduced_shear_rate")
        out.append((f"stress={s:g}", "stress control", kw))
    for phi in (0.3, 0.4, 0.5, 0.56):
        out.append((f"phi={phi:g}", "volume fraction", {**base, "phi": phi}))
    # The densest case again in a bigger box: separates a small-box artefact from the physics.
    out.append((f"phi=0.56 N={max(100, n)}", "volume fraction", {**base, "phi": 0.56, "n_particles": max(100, n)}))
    for mu in (0.0, 2.0, 5.0, 10.0, math.inf):
        out.append((f"mu={mu:g}", "constant mu", {**base, "mu": ("constant", mu)}))
    for g in (1e-3, 1.0, 1e3):
        out.append((f"brizmer Gamma={g:g}", "Brizmer law", {**base, "mu": ("brizmer", 0.27, 0.35), "reduced_shear_rate": g}))
    # FCM far field: N >= 60, the smallest box that holds its lubrication cut-off of 1 at phi 0.45.
    for g in (1e-2, 1.0, 1e2):
        out.append((f"far field Gamma={g:g}", "far field",
                    {**base, "far_field": True, "n_particles": max(60, n), "reduced_shear_rate": g}))
    return out


def structural_key(scene):
    """The scene with its traced-only fields set to canonical values (what compiles)."""
    kw = dict(delta_c_over_hr=0.05)
    if scene.control == "rate":
        kw["reduced_shear_rate"] = 1.0
    if scene.mu is not None:
        kw["mu"] = _CANONICAL_LAW[scene.mu[0]]
    return scene.replace(**kw)


class Sims:
    """Compiled simulations shared by cases that differ in traced parameters only.

    ``max_steps`` caps the steps of one advance() call (one chunk): a chunk that
    hits it has not reached its strain, which the suite reports as a step-size
    collapse instead of waiting for it."""

    def __init__(self, max_steps, **sim_kw):
        self._sims = {}
        self.max_steps = max_steps
        self.sim_kw = sim_kw  # further make_simulation options (step-size bounds)

    def get(self, scene):
        key = structural_key(scene)
        if key not in self._sims:
            self._sims[key] = make_simulation(key, max_steps=self.max_steps, **self.sim_kw)
        sim = self._sims[key]
        own = make_simulation(scene).params  # the case's exact parameters
        if jax.tree_util.tree_structure(own) != jax.tree_util.tree_structure(sim.params):
            raise RuntimeError("parameter trees differ: cannot share the compiled simulation")
        return sim, own


def run_case(sims, name, category, kw, strain, chunk, jvp_window, budget, jvp_dt=None):
    rec = dict(name=name, category=category, status="", problems=[])
    t_case = time.perf_counter()
    try:
        scene = Scene(**kw)
        rec["scene"] = scene.to_dict()
        sim, p = sims.get(scene)
        x, _ = random_packing(scene)
        st = sim.init(x / scene.box_length)
        finite, conv, gmin, it_max, res_max, steps, rej = True, True, math.inf, 0, 0.0, 0, 0
        direct, z_last = 0, 0.0
        etas, weights, rates = [], [], []
        wall, compile_s, reached, target = 0.0, None, 0.0, 0.0
        first = True
        while target < strain - 1e-12:
            target = min(target + chunk, strain)
            t0 = time.perf_counter()
            _, st_new, cs = advance_until(sim, st, p, target)
            block(cs)
            dt_wall = time.perf_counter() - t0
            if first:  # the first chunk includes the compilation (if this group is new)
                compile_s, first = dt_wall, False
            wall += dt_wall
            finite &= bool(cs.finite)
            conv &= bool(cs.all_converged)
            gmin = min(gmin, float(cs.min_gap_over_hr))
            if gmin < GAP_FLOOR and "first_bad_gap_strain" not in rec:
                rec["first_bad_gap_strain"] = float(st_new.strain)
            it_max = max(it_max, int(cs.max_iterations))
            res_max = max(res_max, float(cs.max_residual))
            steps += int(cs.steps)
            rej += int(cs.rejected)
            direct += int(cs.direct_solves)
            z_last = float(cs.mean["contact_number"])
            etas.append(float(cs.mean["eta"]))
            weights.append(float(st_new.strain) - float(st.strain))
            rates.append(float(cs.mean["reduced_shear_rate"]))
            st = st_new
            reached = float(st.strain)
            if int(cs.steps) >= sims.max_steps and reached < target - 1e-9:
                rec["problems"].append(f"step-size collapse: {sims.max_steps} steps did not cover the chunk to strain "
                                       f"{target:.4g} (reached {reached:.6g})")
                rec["step_collapse"] = True
                break
            if not bool(cs.finite):
                rec["problems"].append(f"non-finite state in the chunk ending at strain {reached:.4g}")
                break
            if wall > budget:
                break
        w = np.asarray(weights)
        rec.update(
            strain_target=strain, strain_reached=reached, finite=finite, cg_converged=conv, cg_iterations_max=it_max,
            cg_residual_max=res_max, min_gap_over_hr=gmin, steps=steps, rejected=rej, direct_solves=direct, wall_s=wall,
            contact_number_last=z_last,
            first_chunk_s=compile_s,
            eta_mean=float(np.sum(np.asarray(etas) * w) / max(w.sum(), 1e-300)) if etas else float("nan"),
            reduced_shear_rate_mean=float(np.sum(np.asarray(rates) * w) / max(w.sum(), 1e-300)) if rates else float("nan"),
        )
        ev = sim.evaluate(st, p)
        rec["contacts_end"] = int(ev.info["n_contacts"])
        rec["mu_mean_end"] = float(ev.obs["mu_mean"])
        if not finite:
            pass
        elif wall > budget and reached < strain - 1e-9:
            rec["problems"].append(f"wall budget {budget:.0f} s spent at strain {reached:.4g} of {strain}")
        # A rigid spanning contact network under rate control: the stress diverges
        # (physics, not a numerical failure), and the loads outgrow the wall.
        if etas and z_last >= JAMMED_Z and max(etas) > 100 * etas[0]:
            rec["problems"].append(f"jammed: contact number {z_last:.2f} >= {JAMMED_Z} (frictional isostatic) and eta rose "
                                   f"from {etas[0]:.3g} to {max(etas):.3g}")
            rec["jammed"] = True
        if gmin < GAP_FLOOR:
            rec["problems"].append(f"min gap {gmin:.3g} hr < {GAP_FLOOR} hr (first in the chunk ending at strain "
                                   f"{rec['first_bad_gap_strain']:.3g})")
        if not conv:
            rec["problems"].append(f"CG not converged (max residual {res_max:.2e}, max iterations {it_max})")
        # Forward-mode derivative of the window-averaged eta with respect to Lc.
        if rec.get("step_collapse"):
            rec["problems"].append("derivative not computed (step-size collapse)")
        elif finite:
            end = reached + jvp_window
            if jvp_dt is not None:  # a fixed step: the step sequence no longer depends on Lc
                sim, p = sims.get(scene.replace(dt=jvp_dt))
            st, _, cs_w = advance_until(sim, st, p, end)  # also settles the neighbour capacity

            def eta_of_lc(lc):
                _, cs = sim.advance(st, dataclasses.replace(p, lc=lc), end)
                return cs.mean["eta"]

            t0 = time.perf_counter()
            val, tan = jax.jvp(eta_of_lc, (p.lc,), (jnp.ones_like(p.lc),))
            block(tan)
            rec["jvp_s"] = time.perf_counter() - t0
            lc = float(p.lc)
            dlog = float(tan) * lc
            h = 1e-3
            e_p = float(eta_of_lc(jnp.asarray(lc * (1 + h))))
            e_m = float(eta_of_lc(jnp.asarray(lc * (1 - h))))
            fd = (e_p - e_m) / (2 * h)
            rec.update(jvp_eta=float(val), deta_dlnLc=dlog, deta_dlnLc_fd=fd, jvp_finite=bool(math.isfinite(dlog)),
                       jvp_fd_rel_diff=abs(dlog - fd) / max(abs(fd), abs(dlog), 1e-300))
            if not math.isfinite(dlog):
                rec["problems"].append("forward-mode derivative d eta/d Lc is not finite")
        failed = (not finite) or gmin < GAP_FLOOR or (not conv) or (finite and not rec.get("jvp_finite", False) and not rec.get("step_collapse"))
        failed |= rec.get("step_collapse", False)
        if failed:
            rec["status"] = "FAIL"
        elif reached < strain - 1e-9:
            rec["status"] = "INCOMPLETE"
        else:
            rec["status"] = "ok"
    except Exception as err:  # one failure must not stop the suite
        rec["status"] = "FAIL"
        rec["problems"].append(f"{type(err).__name__}: {err}".split("\n")[0][:300])
        rec["traceback"] = traceback.format_exc()
    rec["case_wall_s"] = time.perf_counter() - t_case
    print(f"{rec['status']:10s} {name:22s} " + ", ".join(
        f"{k}={rec[k]:.4g}" if isinstance(rec.get(k), float) else f"{k}={rec.get(k)}"
        for k in ("strain_reached", "steps", "min_gap_over_hr", "cg_iterations_max", "wall_s", "eta_mean", "deta_dlnLc", "deta_dlnLc_fd"))
        + ("; " + "; ".join(rec["problems"]) if rec["problems"] else ""), flush=True)
    return rec


def g(rec, key, spec=".3g"):
    v = rec.get(key)
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--full", action="store_true", help="N = 100, strain 1, jvp window 0.05")
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--strain", type=float, default=None)
    ap.add_argument("--chunk", type=float, default=0.01)
    ap.add_argument("--max-steps", type=int, default=5_000, help="steps per chunk before a step-size collapse is declared")
    ap.add_argument("--resume", action="store_true", help="keep the cases already in results/<name>.json (same settings), run the rest")
    ap.add_argument("--jvp-window", type=float, default=None)
    ap.add_argument("--budget", type=float, default=None, help="wall seconds per case run (default 300, full 3000)")
    ap.add_argument("--only", nargs="+", default=None, help="run only the cases whose name contains one of these")
    ap.add_argument("--jvp-dt", type=float, default=None,
                    help="fixed step (strain) for the derivative window (default: the automatic step)")
    ap.add_argument("--name", default="stability", help="results file name (results/<name>.json/.md)")
    ap.add_argument("--compression-fraction", type=float, default=None,
                    help="make_simulation(compression_fraction=...): the implicit step's contact-compression bound")
    ap.add_argument("--gap-fraction", type=float, default=None, help="make_simulation(gap_fraction=...)")
    ap.add_argument("--step-tol", type=float, default=None,
                    help="make_simulation(step_tol=...): the error-controlled step (default: the scene's, 0.01)")
    ap.add_argument("--rules", action="store_true",
                    help="the step rules without the consistent step (step_tol 'rules', load_coupling and "
                         "lubrication_midpoint off: the default before 2026-12-18)")
    args = ap.parse_args()
    n = args.n or (100 if args.full else 40)
    strain = args.strain or (1.0 if args.full else 0.3)
    jvp_window = args.jvp_window or (0.05 if args.full else 0.01)
    budget = args.budget or (3000.0 if args.full else 300.0)
    todo = cases(n)
    if args.only:
        todo = [c for c in todo if any(s in c[0] for s in args.only)]
    sim_kw = {k: v for k, v in (("compression_fraction", args.compression_fraction), ("gap_fraction", args.gap_fraction),
                                ("step_tol", args.step_tol)) if v is not None}
    if args.rules:
        if args.step_tol is not None:
            ap.error("--rules and --step-tol: give one")
        sim_kw.update(step_tol="rules", load_coupling=False, lubrication_midpoint=False)
    sims = Sims(args.max_steps, **sim_kw)
    t0 = time.perf_counter()
    recs, done = [], {}
    settings = dict(n=n, strain=strain, chunk=args.chunk, jvp_window=jvp_window, jvp_dt=args.jvp_dt, sim_kw=sim_kw)
    path = os.path.join(RESULTS, args.name + ".json")
    if args.resume and os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if all(old.get(k, {} if k == "sim_kw" else None) == v for k, v in settings.items()):
            done = {r["name"]: r for r in old["cases"]}
            t0 -= old.get("total_s", 0.0)
        else:
            print(f"--resume: {path} has other settings; starting afresh", flush=True)
    for name, cat, kw in todo:
        if name in done:
            recs.append(done[name])
            continue
        recs.append(run_case(sims, name, cat, kw, strain, args.chunk, jvp_window, budget, args.jvp_dt))
        # Written after every case: a killed suite keeps what it measured.
        emit(args, recs, len(todo), n, strain, jvp_window, budget, time.perf_counter() - t0, sim_kw)


def emit(args, recs, n_todo, n, strain, jvp_window, budget, total, sim_kw):
    head = (f"N = {n}, strain {strain} from a fresh random packing (chunks of {args.chunk}), implicit integrator with "
            f"its automatic step; derivative window {jvp_window} strain "
            f"({'automatic step' if args.jvp_dt is None else f'fixed dt = {args.jvp_dt:g}'})"
            f"{'; make_simulation options ' + str(sim_kw) if sim_kw else ''}. Wall times on 2 shared cores (load average "
            f"{os.getloadavg()[0]:.1f} at the end): noisy. 'first chunk' includes compilation when the case opened a new "
            "compiled group. Pass: finite, min gap >= 0.2 hr, CG converged, finite derivative, no step-size collapse. "
            "'rejected': implicit steps solved again shorter (the solved velocities closed a pair by more than 3/4 of its "
            "room to the wall); 'direct solves': CG did not converge and dense Cholesky solved the step. 'jvp vs FD': "
            "|jvp - FD| / max(|jvp|, |FD|) over the derivative window, FD central with h = 1e-3 in ln Lc: contacts "
            "opening, closing or switching stick/slip inside the window make the window average non-smooth in Lc, "
            "which FD sees and the jvp (the derivative along the realised event sequence) does not, so a "
            "disagreement is not by itself an error; it is shown, not judged.")
    lines = [head, "", "| case | kind | status | strain | steps | min gap/hr | max CG it | CG conv | finite | wall (s) | first chunk (s) "
             "| rejected | direct solves | Z end | eta | Gamma mean | d eta/d ln Lc (jvp) | (FD) | jvp vs FD | what happened |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in recs:
        lines.append(" | ".join([
            f"| {r['name']}", r["category"], f"**{r['status']}**" if r["status"] != "ok" else "ok", g(r, "strain_reached"),
            g(r, "steps"), g(r, "min_gap_over_hr"), g(r, "cg_iterations_max"), g(r, "cg_converged"), g(r, "finite"),
            g(r, "wall_s"), g(r, "first_chunk_s"), g(r, "rejected"), g(r, "direct_solves"), g(r, "contact_number_last", ".2f"),
            g(r, "eta_mean", ".4g"), g(r, "reduced_shear_rate_mean"),
            g(r, "deta_dlnLc", ".4g"), g(r, "deta_dlnLc_fd", ".4g"), g(r, "jvp_fd_rel_diff", ".2g"),
            "; ".join(r["problems"]) or "-"]) + " |")
    n_fail = sum(r["status"] == "FAIL" for r in recs)
    n_inc = sum(r["status"] == "INCOMPLETE" for r in recs)
    done = "" if len(recs) == n_todo else f" (PARTIAL: {len(recs)} of {n_todo} cases run so far)"
    lines += ["", f"{len(recs)} cases{done}: {len(recs) - n_fail - n_inc} ok, {n_fail} FAIL, {n_inc} INCOMPLETE; "
              f"total {total:.0f} s, peak RSS {peak_rss_mb():.0f} MiB."]
    write(args.name, dict(n=n, strain=strain, chunk=args.chunk, jvp_window=jvp_window, jvp_dt=args.jvp_dt, budget_s=budget,
                          max_steps=args.max_steps, sim_kw=sim_kw, cases=recs, complete=len(recs) == n_todo, total_s=total,
                          load_average=os.getloadavg()), "\n".join(lines))


if __name__ == "__main__":
    main()
