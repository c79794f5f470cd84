"""Error of the window-averaged viscosity against wall time, for every integrator.

Sections (select with --sections, default all):

a) fixed-step schemes: ``integrator="implicit"`` (contact springs by linearised
   backward Euler) and ``"euler"`` (explicit), each at several fixed steps
   ``scene.dt`` (strain units) and with its automatic step (dt=None);
b) ``integrator="adaptive"`` (diffrax Tsit5, PID controller) at rtol = 1e-2..1e-6,
   atol = 1e-4 rtol (so that the Scene default pair rtol = 1e-4, atol = 1e-8 is
   one point of the sweep);
c) the statistical error of a strain average against the window length and the
   wall time it costs (one long implicit run, automatic step).

Deterministic error (a, b). Every run starts from the SAME pre-sheared state
(phi = 0.45, constant mu = 1, Gamma = 1, N = 40 by default; pre-sheared with the
implicit scheme, automatic step, so that contacts exist) and integrates the same
short window of strain (0.05 by default: short enough that trajectories of
different schemes stay close, i.e. the chaotic divergence does not swamp the
discretisation error). The observable is the strain-weighted mean viscosity
over the window, ``cs.mean["eta"]``.

Reference: the first-order Richardson extrapolation of the implicit pair with
the two smallest steps h1 < h2 of its ladder, eta* = eta(h1) + (eta(h1) -
eta(h2)) h1/(h2 - h1). Not the smallest-dt run alone: its own error (~|eta(h1)
- eta(h2)|) turned out larger than the explicit scheme's errors at its smaller
steps. Not the adaptive integrator at rtol = 1e-8: (i) it is the most expensive point by far
(the stiff contact mode makes Tsit5 stability-limited, with many rejections),
and (ii) its limit is not exactly the fixed-step one: it resets opened springs
and cuts slipping springs back only at its chunk boundaries (integrators.py),
so it converges to a slightly different model. Both fixed-step schemes are
first-order consistent discretisations of the same equations, so they share
the limit dt -> 0. The uncertainty of the reference (the "floor") is the
distance to the same extrapolation of the explicit pair with the two smallest
steps (an independent estimate of the same limit); points whose error is below
3x the floor are flagged and left out of the order fits, as is the implicit
reference pair (its slope is 1 by construction).

Error = |eta_window - eta_ref|. Observed order: least-squares slope of
log(error) against log(dt) (log(rtol) for the adaptive runs) over the finite
points above the floor. A run is "unstable" if it produced NaN/inf or its gap
fell below 0.2 hr (the asperity wall); such points are kept in the table and
left out of the fits.

Wall time: best of up to 3 timed passes (repeated while cheap) over the
window from the start state, each pass a sequence of jitted ``sim.advance``
calls of --piece strain (0.01; --adaptive-piece 0.001 for the adaptive runs,
whose chunking then follows the piece); compilation is done by a first call to
a strain 1e-6 past the start and reported apart. A run stops between calls once
it has used --budget seconds (120 s) and is reported "over budget" with the
strain it reached (not fitted); one call cannot be interrupted, so a run at a
tight tolerance can overshoot the budget by the length of its last call. Note: ``scene.dt`` is static (closed over by
the jitted stepper), so every step size compiles again.

Outputs: results/error_vs_runtime.{json,md} and results/error_vs_runtime.png
(results/error_vs_runtime.partial.json after every run while it works; the
report can be redone from either with --from-json).
The machine is shared: timings are noisy (see the load average in the json).

Usage: python benchmarks/error_vs_runtime.py [--sections a b c] [--full]
       [--n 40] [--window 0.05] [--stat-strain 8]
"""
from __future__ import annotations

import argparse
import math
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from _common import RESULTS, block, peak_rss_mb, write  # noqa: E402
from jaxsusp.neighbours import advance_until  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402
from jaxsusp.stats import block_average  # noqa: E402

GAP_FLOOR = 0.2  # the asperity wall keeps s > 0.2 hr (docs/physics.md, "Contact law")


def advance_pieces(sim, start, strain_end, piece, budget_s):
    """Advance from ``start`` to ``strain_end`` in calls of ``piece`` strain.

    Splitting changes nothing for the fixed-step schemes (the piece is a
    multiple of every fixed dt used) and is the same for every run of a scheme;
    it lets a run that exceeds ``budget_s`` stop with what it reached.
    Returns (start, summary dict, wall_s) where summary holds the strain-weighted
    mean eta over what was integrated and the worst diagnostics.
    """
    p = sim.params
    g0 = float(start.strain)
    n = max(int(math.ceil((strain_end - g0) / piece - 1e-9)), 1)
    acc = dict(eta=0.0, steps=0, rejected=0, finite=True, min_gap_over_hr=math.inf, cg_iterations_max=0,
               cg_converged=True, reached=g0)
    st, wall = start, 0.0
    for k in range(n):
        target = strain_end if k == n - 1 else g0 + (k + 1) * piece
        t0 = time.perf_counter()
        st0, st_new, cs = advance_until(sim, st, p, target)
        block((st_new, cs))
        dwall = time.perf_counter() - t0
        if st0 is not st:
            if k == 0:
                start = st0
            # A reallocation recompiled: time the call again.
            t0 = time.perf_counter()
            _, st_new, cs = advance_until(sim, st0, p, target)
            block((st_new, cs))
            dwall = time.perf_counter() - t0
        wall += dwall
        dg = float(st_new.strain) - float(st.strain)
        acc["eta"] += float(cs.mean["eta"]) * dg
        acc["steps"] += int(cs.steps)
        acc["rejected"] += int(cs.rejected)
        acc["finite"] &= bool(cs.finite)
        acc["min_gap_over_hr"] = min(acc["min_gap_over_hr"], float(cs.min_gap_over_hr))
        acc["cg_iterations_max"] = max(acc["cg_iterations_max"], int(cs.max_iterations))
        acc["cg_converged"] &= bool(cs.all_converged)
        st = st_new
        acc["reached"] = float(st.strain)
        if not bool(cs.finite) or wall > budget_s:
            break
    acc["eta"] = acc["eta"] / (acc["reached"] - g0) if acc["reached"] > g0 else float("nan")
    acc["complete"] = acc["reached"] >= strain_end - 1e-9
    return start, acc, wall


def timed_window(sim, start, strain_end, piece, budget_s, min_total_s=3.0, max_repeat=3):
    """Compile, then time the window from ``start`` (best of up to ``max_repeat`` while cheap).

    Returns (start, summary, best_wall_s, compile_s, repeats)."""
    t0 = time.perf_counter()
    start, _, cs = advance_until(sim, start, sim.params, float(start.strain) + 1e-6)
    block(cs)
    compile_s = time.perf_counter() - t0
    walls = []
    while True:
        start, acc, wall = advance_pieces(sim, start, strain_end, piece, budget_s)
        walls.append(wall)
        if not acc["complete"] or len(walls) >= max_repeat or sum(walls) > min_total_s:
            break
    return start, acc, min(walls), compile_s, len(walls)


def run_case(scene, start, strain_end, label, value, piece, budget_s):
    sim = make_simulation(scene)
    start, acc, wall, compile_s, reps = timed_window(sim, start, strain_end, piece, budget_s)
    row = dict(
        scheme=label,
        dt=scene.dt,
        rtol=scene.rtol if scene.integrator == "adaptive" else None,
        atol=scene.atol if scene.integrator == "adaptive" else None,
        value=value,
        wall_s=wall,
        compile_s=compile_s,
        repeats=reps,
        **acc,
    )
    row["unstable"] = (not row["finite"]) or (not math.isfinite(row["eta"])) or row["min_gap_over_hr"] < GAP_FLOOR
    print(f"  {label:9s} {'rtol' if scene.integrator == 'adaptive' else 'dt'}={value!s:>10} steps={row['steps']:6d} "
          f"rej={row['rejected']:5d} wall={wall:7.2f}s compile={compile_s:5.1f}s eta={row['eta']!r} "
          f"gap/hr={row['min_gap_over_hr']:.3f}" + ("" if row["complete"] else f" OVER BUDGET at strain {row['reached']:.4g}"),
          flush=True)
    return start, row


def fit_order(xs, errs):
    """Least-squares slope of log(err) against log(x); nan with fewer than 2 points."""
    xs, errs = np.asarray(xs, float), np.asarray(errs, float)
    if xs.size < 2:
        return float("nan")
    return float(np.polyfit(np.log(xs), np.log(errs), 1)[0])


def presheared_state(base, preshear):
    """The common start: a random packing sheared to ``preshear`` (implicit, automatic step)."""
    x, _ = random_packing(base)
    sim = make_simulation(base.replace(integrator="implicit", dt=None))
    st = sim.init(x / base.box_length)
    t0 = time.perf_counter()
    _, st, cs = advance_until(sim, st, sim.params, preshear)
    block(st)
    if not bool(cs.finite):
        raise RuntimeError("the pre-shear run is not finite")
    ev = sim.evaluate(st, sim.params)
    info = dict(preshear=preshear, steps=int(cs.steps), wall_s=time.perf_counter() - t0,
                n_contacts=int(ev.info["n_contacts"]), eta_now=float(ev.obs["eta"]))
    print(f"pre-shear to {preshear}: {info}", flush=True)
    return st, info


def deterministic(base, start, window, implicit_dts, euler_dts, rtols, piece, budget_s, fixed_step=True,
                  adaptive_piece=None, on_row=lambda rows: None):
    """Sections a (fixed_step: both ladders and automatic steps) and b (rtols).

    Without section a only the two smallest implicit steps run (the reference
    and its Richardson partner). ``on_row(rows)`` is called after every run.
    The adaptive runs use ``adaptive_piece`` (shorter calls: the wall budget is
    checked between calls, and a tight-tolerance call can take many minutes)."""
    g0 = float(start.strain)
    end = g0 + window
    rows = _Rows(on_row)
    for dt in implicit_dts if fixed_step else sorted(implicit_dts)[:2]:
        start, r = run_case(base.replace(integrator="implicit", dt=dt), start, end, "implicit", dt, piece, budget_s)
        rows.append(r)
    if fixed_step:
        start, r = run_case(base.replace(integrator="implicit", dt=None), start, end, "implicit", None, piece, budget_s)
        rows.append(r)
        for dt in euler_dts:
            start, r = run_case(base.replace(integrator="euler", dt=dt), start, end, "euler", dt, piece, budget_s)
            rows.append(r)
        start, r = run_case(base.replace(integrator="euler", dt=None), start, end, "euler", None, piece, budget_s)
        rows.append(r)
    for rtol in rtols:
        start, r = run_case(base.replace(integrator="adaptive", dt=None, rtol=rtol, atol=1e-4 * rtol), start, end, "adaptive", rtol,
                            adaptive_piece or piece, budget_s)
        rows.append(r)

    return list(rows)


class _Rows(list):
    """A list that reports every append (incremental results)."""

    def __init__(self, on_row):
        super().__init__()
        self._on_row = on_row

    def append(self, row):
        super().append(row)
        self._on_row(list(self))


def richardson(rows, scheme):
    """First-order Richardson extrapolation from the two smallest usable fixed steps
    of ``scheme``: eta* = eta(h1) + (eta(h1) - eta(h2)) h1 / (h2 - h1). None if missing."""
    pts = sorted((r for r in rows if r["scheme"] == scheme and r["dt"] is not None and r["usable"]), key=lambda r: r["dt"])
    if len(pts) < 2:
        return None
    a, b = pts[0], pts[1]
    return dict(eta=a["eta"] + (a["eta"] - b["eta"]) * a["dt"] / (b["dt"] - a["dt"]), dts=(a["dt"], b["dt"]),
                correction=abs(a["eta"] - b["eta"]) * a["dt"] / (b["dt"] - a["dt"]), rows=(a, b))


def analyse(rows, window, g0):
    """Errors against the reference and the observed orders (in place on ``rows``)."""
    for r in rows:
        r["usable"] = r["complete"] and not r["unstable"]
    ref = richardson(rows, "implicit")
    if ref is None:
        raise RuntimeError("the reference pair (two smallest implicit steps) is missing, unstable or incomplete")
    eta_ref = ref["eta"]
    smallest = ref["rows"][0]
    cross = richardson(rows, "euler")
    # Uncertainty of the reference: an independent extrapolation (the explicit
    # scheme's) if there is one, else the size of the correction itself.
    floor = abs(cross["eta"] - eta_ref) if cross is not None else ref["correction"]
    ref_ids = {id(x) for x in ref["rows"]}
    for r in rows:
        r["is_reference"] = id(r) in ref_ids
        r["error"] = abs(r["eta"] - eta_ref) if math.isfinite(r["eta"]) else float("nan")
        r["rel_error"] = r["error"] / abs(eta_ref)
        r["error_vs_smallest_dt"] = abs(r["eta"] - smallest["eta"]) if math.isfinite(r["eta"]) else float("nan")
        r["above_floor"] = r["error"] > 3.0 * floor
    for scheme, key in (("implicit", "dt"), ("euler", "dt"), ("adaptive", "rtol")):
        # Local order between neighbouring steps (convergence here is not a clean power law).
        pts = sorted((r for r in rows if r["scheme"] == scheme and r[key] is not None and r["usable"]), key=lambda r: r[key])
        for small, big in zip(pts[:-1], pts[1:]):
            small["local_order"] = (math.log(big["error"] / small["error"]) / math.log(big[key] / small[key])
                                    if small["error"] > 0 and big["error"] > 0 else float("nan"))
    orders = {}
    for scheme, key in (("implicit", "dt"), ("euler", "dt"), ("adaptive", "rtol")):
        # The reference pair is left out: its errors follow from the extrapolation (slope 1 by construction).
        pts = [r for r in rows if r["scheme"] == scheme and r[key] is not None and r["usable"] and r["above_floor"] and not r["is_reference"]]
        orders[scheme] = dict(order=fit_order([r[key] for r in pts], [r["error"] for r in pts]), n_points=len(pts), against=key,
                              slope_error_vs_wall=fit_order([r["wall_s"] for r in pts], [r["error"] for r in pts]))
    return dict(eta_ref=eta_ref, ref_dts=ref["dts"], ref_correction=ref["correction"], eta_smallest_dt=smallest["eta"],
                eta_ref_euler=None if cross is None else cross["eta"], euler_dts=None if cross is None else cross["dts"],
                ref_floor=floor, window=window, start_strain=g0, orders=orders)


def statistical(base, start, total, discard, windows_wanted, chunk=0.01):
    """One long implicit (automatic step) run in chunks of ``chunk`` strain."""
    sim = make_simulation(base.replace(integrator="implicit", dt=None))
    p = sim.params
    g0 = float(start.strain)
    t0 = time.perf_counter()
    start, _, cs = advance_until(sim, start, p, g0 + 1e-6)
    block(cs)
    compile_s = time.perf_counter() - t0
    st = start
    etas, walls, steps = [], [], []
    n_chunks = int(round(total / chunk))
    for k in range(n_chunks):
        t1 = time.perf_counter()
        _, st, cs = advance_until(sim, st, p, g0 + (k + 1) * chunk)
        block(st)
        walls.append(time.perf_counter() - t1)
        if not bool(cs.finite):
            raise RuntimeError(f"the long run went non-finite near strain {g0 + (k + 1) * chunk}")
        etas.append(float(cs.mean["eta"]))
        steps.append(int(cs.steps))
        if (k + 1) % max(n_chunks // 10, 1) == 0:
            print(f"  long run: strain {g0 + (k + 1) * chunk:.2f}, {sum(walls):.1f} s", flush=True)
    etas, walls = np.asarray(etas), np.asarray(walls)
    skip = int(round(discard / chunk))
    eta_s, wall_s = etas[skip:], walls[skip:]
    wall_per_strain = wall_s.sum() / (eta_s.size * chunk)
    steady = eta_s.size * chunk
    rows = []
    for n in sorted({int(round(w / chunk)) for w in windows_wanted}):
        if n < 2 or n > eta_s.size:
            continue
        ba = block_average(eta_s[:n])
        m = eta_s.size // n
        means = eta_s[: m * n].reshape(m, n).mean(1)
        spread = float(np.std(means, ddof=1)) if m >= 4 else float("nan")
        rows.append(dict(window=n * chunk, samples=n, block_stderr=ba.stderr, block_converged=bool(ba.converged),
                         block_size=ba.block_size, n_windows=m, window_spread=spread,
                         wall_s=n * chunk * wall_per_strain, mean=ba.mean))
    ok = [r for r in rows if math.isfinite(r["window_spread"]) and r["window"] >= 0.2]
    slope = fit_order([r["window"] for r in ok], [r["window_spread"] for r in ok])
    full = block_average(eta_s)
    info = dict(total_strain=total, discarded=discard, steady_strain=steady, chunk=chunk, compile_s=compile_s,
                wall_per_strain_s=wall_per_strain, steps_per_strain=float(np.sum(steps[skip:]) / steady),
                eta_mean=full.mean, eta_stderr=full.stderr, eta_stderr_converged=bool(full.converged),
                slope_spread_vs_window=slope)
    return rows, info, etas


def plot(det_rows, det_info, stat_rows, stat_info, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    colours = {"implicit": "C0", "euler": "C1", "adaptive": "C2"}
    if det_rows:
        floor = det_info["ref_floor"]
        ax = axes[0]
        for scheme in ("implicit", "euler"):
            pts = [r for r in det_rows if r["scheme"] == scheme and r["dt"] is not None]
            good = [r for r in pts if r["usable"]]
            bad = [r for r in pts if r["unstable"]]
            o = det_info["orders"][scheme]["order"]
            ax.loglog([r["dt"] for r in good], [max(r["error"], 1e-16) for r in good], "o-", color=colours[scheme], label=f"{scheme} (order {o:.2f})")
            for r in bad:
                ax.axvline(r["dt"], color=colours[scheme], ls=":", lw=1)
        ax.axhline(3 * floor, color="k", ls="--", lw=0.8, label="3 x reference floor")
        ax.set_xlabel("fixed step dt (strain)")
        ax.set_ylabel("|eta_window - eta_ref|")
        ax.set_title(f"error vs step (window {det_info['window']}; dotted: unstable dt)")
        ax.legend(fontsize=8)
        ax = axes[1]
        for scheme in ("implicit", "euler", "adaptive"):
            key = "rtol" if scheme == "adaptive" else "dt"
            pts = sorted((r for r in det_rows if r["scheme"] == scheme and r[key] is not None and r["usable"]), key=lambda r: r["wall_s"])
            ax.loglog([r["wall_s"] for r in pts], [max(r["error"], 1e-16) for r in pts], "o-", color=colours[scheme], label=scheme + (" (rtol)" if scheme == "adaptive" else " (fixed dt)"))
            auto = [r for r in det_rows if r["scheme"] == scheme and scheme != "adaptive" and r["dt"] is None and r["usable"]]
            for r in auto:
                ax.loglog([r["wall_s"]], [max(r["error"], 1e-16)], "*", ms=14, color=colours[scheme], label=f"{scheme} automatic step")
        ax.axhline(3 * floor, color="k", ls="--", lw=0.8)
        ax.set_xlabel("wall time of the window (s, compile excluded)")
        ax.set_ylabel("|eta_window - eta_ref|")
        ax.set_title("deterministic error vs wall time")
        ax.legend(fontsize=8)
    if stat_rows:
        ax = axes[2]
        ws = np.array([r["window"] for r in stat_rows])
        ax.loglog([r["wall_s"] for r in stat_rows], [r["block_stderr"] for r in stat_rows], "s-", color="C3", label="block-averaged stderr of one window")
        sp = [(r["wall_s"], r["window_spread"]) for r in stat_rows if math.isfinite(r["window_spread"])]
        if sp:
            ax.loglog(*zip(*sp), "^-", color="C4", label="spread of independent window means")
        top = ax.twiny()
        top.set_xscale("log")
        top.set_xlim(np.array(ax.get_xlim()) / stat_info["wall_per_strain_s"])
        top.set_xlabel("window length (strain)")
        if det_rows:
            auto = [r for r in det_rows if r["scheme"] == "implicit" and r["dt"] is None]
            for r in auto:
                ax.axhline(r["error"], color="C0", ls="--", lw=0.8, label="implicit auto-step error (window %.2g)" % det_info["window"])
        ax.set_xlabel("wall time (s) of the window, implicit automatic step")
        ax.set_ylabel("statistical error of eta")
        ax.set_title(f"statistical error (N = {stat_info.get('n', '?')})", pad=28)
        ax.legend(fontsize=8)
        del ws
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def fmt(v, spec=".3g"):
    if v is None:
        return "auto"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def report(raw, total_s):
    """Analyse the raw runs, write results/error_vs_runtime.{json,md,png}, print the tables."""
    det_rows, stat_rows, stat_info, pre = raw["deterministic"], raw["statistical"], raw["statistical_info"], raw["preshear"]
    sc = raw["scene"]
    det_info = analyse(det_rows, raw["window"], raw["start_strain"]) if det_rows else {}
    lines = [f"Scene: phi = {sc['phi']}, N = {sc['n_particles']}, constant mu = 1, Gamma = 1, rate control; start: pre-sheared "
             f"to strain {pre['preshear']} ({pre['n_contacts']} contacts). Timings: best of up to 3 calls, compile excluded; "
             f"2 shared cores (load average {raw['load_average'][0]:.1f} at the end): noisy."]
    if det_rows:
        o, d = det_info["orders"], det_info
        cross = ("no explicit pair to cross-check" if d["eta_ref_euler"] is None else
                 f"the same extrapolation of the explicit pair dt = {d['euler_dts'][0]:.3g}, {d['euler_dts'][1]:.3g} gives "
                 f"{d['eta_ref_euler']:.10g}")
        st_ = raw.get("settings", {})
        lines += ["", f"## Deterministic error, window {raw['window']} strain from strain {d['start_strain']:.3g}", "",
                  f"Calls of {st_.get('piece')} strain ({st_.get('adaptive_piece')} for the adaptive runs); wall budget "
                  f"{st_.get('budget_s')} s per run, checked between calls.", "",
                  f"Reference eta_ref = {d['eta_ref']:.10g}: first-order Richardson extrapolation of the implicit pair "
                  f"dt = {d['ref_dts'][0]:.4g}, {d['ref_dts'][1]:.4g} (the smallest-dt run alone, {d['eta_smallest_dt']:.10g}, "
                  f"is off by {d['ref_correction']:.2e}, more than the explicit runs' errors); {cross}. Floor (uncertainty "
                  f"of the reference) = {d['ref_floor']:.2e}; errors below 3 x floor are marked '(floor)' and not fitted; "
                  "the reference pair is not fitted either (slope 1 by construction).", "",
                  "'local order': log-log slope between this row and the next larger step of the same scheme. "
                  "'finite' is cs.finite: NaN/inf anywhere, or (adaptive) diffrax giving up (its step cap per chunk).", "",
                  "| scheme | dt or rtol | steps | rejected | wall (s) | compile (s) | eta_window | abs error | rel error | local order | min gap/hr | max CG it | finite, complete |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in det_rows:
            v = r["rtol"] if r["scheme"] == "adaptive" else r["dt"]
            if not r["complete"]:
                err = "-"
            else:
                err = fmt(r["error"], ".2e") + ("" if r["above_floor"] or r["unstable"] else " (floor)")
                err += " (ref pair)" if r["is_reference"] else ""
            stable = ("yes" if r["finite"] else "NO") + ("" if r["min_gap_over_hr"] >= GAP_FLOOR else ", GAP < 0.2 hr") + (
                "" if r["complete"] else f"; over budget, reached strain {r['reached']:.4g}")
            lines.append(f"| {r['scheme']} | {fmt(v, '.4g')} | {r['steps']} | {r['rejected']} | {r['wall_s']:.3g} | {r['compile_s']:.3g} | "
                         f"{fmt(r['eta'], '.8g')} | {err} | {fmt(r['rel_error'], '.1e') if r['complete'] else '-'} | {fmt(r.get('local_order'), '.2f') if 'local_order' in r else '-'} | "
                         f"{r['min_gap_over_hr']:.3f} | {r['cg_iterations_max']} | "
                         f"{stable} |")
        lines += ["", "Observed convergence orders (log-log slopes over the usable points above the floor):", "",
                  "| scheme | order | against | points | slope of error vs wall time |", "|---|---|---|---|---|"]
        for k, v in o.items():
            lines.append(f"| {k} | {v['order']:.2f} | {v['against']} | {v['n_points']} | {v['slope_error_vs_wall']:.2f} |")
    if stat_rows:
        lines += ["", f"## Statistical error (implicit, automatic step; {stat_info['total_strain']} strain, first "
                  f"{stat_info['discarded']} discarded; {stat_info['wall_per_strain_s']:.3g} s and "
                  f"{stat_info['steps_per_strain']:.0f} steps per strain unit)", "",
                  f"Mean over the whole steady part: eta = {stat_info['eta_mean']:.4g} +- {stat_info['eta_stderr']:.2g} "
                  f"(block average, plateau {'reached' if stat_info['eta_stderr_converged'] else 'NOT reached'}). "
                  f"Slope of the window spread against window length (>= 0.2): {stat_info['slope_spread_vs_window']:.2f} "
                  "(-1/2 once windows exceed the correlation strain).", "",
                  "| window (strain) | wall (s) | block stderr | plateau | spread of window means | windows |", "|---|---|---|---|---|---|"]
        for r in stat_rows:
            lines.append(f"| {r['window']:.3g} | {r['wall_s']:.3g} | {r['block_stderr']:.3g} | {fmt(r['block_converged'])} | "
                         f"{fmt(r['window_spread'])} | {r['n_windows']} |")
    lines += ["", f"Total {total_s:.0f} s of benchmark; peak RSS {raw.get('peak_rss_MiB', peak_rss_mb()):.0f} MiB."]
    os.makedirs(RESULTS, exist_ok=True)
    png = os.path.join(RESULTS, raw.get("name", "error_vs_runtime") + ".png")
    plot(det_rows, det_info, stat_rows, stat_info, png)
    payload = dict(raw, deterministic_info=det_info, total_s=total_s, plot=os.path.relpath(png, RESULTS))
    name = raw.get("name", "error_vs_runtime")
    write(name, payload, "\n".join(lines) + f"\n\n![error vs runtime]({name}.png)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sections", nargs="+", default=["a", "b", "c"], choices=["a", "b", "c"])
    ap.add_argument("--full", action="store_true", help="bigger: N = 60, window 0.1, longer ladders, strain 40")
    ap.add_argument("--n", type=int, default=None)
    ap.add_argument("--phi", type=float, default=0.45)
    ap.add_argument("--window", type=float, default=None)
    ap.add_argument("--preshear", type=float, default=0.2)
    ap.add_argument("--stat-strain", type=float, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--piece", type=float, default=0.01, help="strain per jitted call inside a window")
    ap.add_argument("--budget", type=float, default=None, help="wall seconds per run before it is cut (default 120, full 1800)")
    ap.add_argument("--name", default="error_vs_runtime", help="results file name (results/<name>.json/.md/.png)")
    ap.add_argument("--adaptive-piece", type=float, default=0.001, help="strain per call for the adaptive runs")
    ap.add_argument("--from-json", default=None, help="redo the analysis, tables and plot from a results json "
                    "(also results/error_vs_runtime.partial.json, written after every run)")
    args = ap.parse_args()
    if args.from_json:
        import json

        with open(args.from_json) as f:
            raw = json.load(f)
        report(raw, raw.get("total_s", float("nan")))
        return
    full = args.full
    n = args.n or (60 if full else 40)
    window = args.window or (0.1 if full else 0.05)
    stat_strain = args.stat_strain or (40.0 if full else 8.0)
    implicit_dts = [2e-3 * 2.0**-k for k in range(10 if full else 8)]
    euler_dts = [1e-4, 4e-5, 2e-5, 1e-5] + ([5e-6, 2.5e-6] if full else [])
    rtols = [1e-2, 1e-3, 1e-4, 1e-5, 1e-6] + ([1e-7] if full else [])
    budget = args.budget or (1800.0 if full else 120.0)

    base = Scene(phi=args.phi, n_particles=n, mu=("constant", 1.0), reduced_shear_rate=1.0, seed=args.seed)
    print(base.describe(), flush=True)
    t_all = time.perf_counter()
    start, pre = presheared_state(base, args.preshear)
    raw = dict(scene=base.to_dict(), preshear=pre, window=window, start_strain=float(start.strain),
               settings=dict(piece=args.piece, adaptive_piece=args.adaptive_piece, budget_s=budget), name=args.name, deterministic=[],
               statistical=[], statistical_info={}, timings={})
    partial = os.path.join(RESULTS, args.name + ".partial.json")

    def checkpoint(rows=None):
        import json

        if rows is not None:
            raw["deterministic"] = rows
        os.makedirs(RESULTS, exist_ok=True)
        with open(partial, "w") as f:
            json.dump(dict(raw, load_average=os.getloadavg(), total_s=time.perf_counter() - t_all), f, indent=1, default=float)

    if "a" in args.sections or "b" in args.sections:
        t0 = time.perf_counter()
        raw["deterministic"] = deterministic(base, start, window, implicit_dts, euler_dts,
                                             rtols if "b" in args.sections else [], args.piece, budget,
                                             fixed_step="a" in args.sections, adaptive_piece=args.adaptive_piece,
                                             on_row=checkpoint)
        raw["timings"]["deterministic_s"] = time.perf_counter() - t0
    if "c" in args.sections:
        t0 = time.perf_counter()
        wanted = [0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0]
        rows, info, series = statistical(base, start, stat_strain, 1.0, wanted + [stat_strain - 1.0])
        info["n"] = n
        raw.update(statistical=rows, statistical_info=info, statistical_series_eta=[float(v) for v in series])
        raw["timings"]["statistical_s"] = time.perf_counter() - t0
    raw["load_average"] = os.getloadavg()
    raw["peak_rss_MiB"] = peak_rss_mb()  # of the measuring run (a --from-json report keeps it)
    report(raw, time.perf_counter() - t_all)
    if os.path.exists(partial):
        os.remove(partial)


if __name__ == "__main__":
    main()
