"""Simulation-based fit of Lc: parameter error against simulation budget (inverse.simfit).

Problem: phi = 0.45, Brizmer friction (eq. 2.11), rate control at Gamma_ref = 1 and 3
(two flow-curve points on one Simulation), windows at the fixed step dt = 5e-4
(pre-shear with the automatic step). The truth is
Lc = 1.5 Lc_ref (theta_true = ln 1.5). Targets are made by the simulator at the truth
from an INDEPENDENT target ensemble (other seeds), with the same window protocol
(pre-shear at Lc_ref, relax 0.01, average over the window): the noise of the fit's
ensemble and of the target's do not cancel, as with a real target. Each (M, window)
cell fits ln Lc/Lc_ref by Gauss-Newton with forward-mode Jacobians from M members per
point, starting from theta = 0, every final Jacobian checked against central
differences with common random numbers.

Also reported: signal and noise against the window length at the reference, i.e. the
sensitivities d ln eta/d ln Lc and d ln eta/d ln(delta_c/hr) (how much of the response a
short window sees, how weakly delta_c/hr acts) and the member-to-member sd of ln eta,
with the number of members per point they imply for sigma(ln Lc) = 0.1; a two-parameter
fit (Lc and delta_c/hr) with its identifiability statement; and the closure's
stress_scale (the 1.69) calibrated against the simulation points, from eta (eq. 3.3)
and from <mu> (eq. 3.4).

Writes benchmarks/results/inverse_budget.{json,md}.

Usage: python benchmarks/inverse_budget.py [--quick]
"""
from __future__ import annotations

import argparse
import math
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from _common import peak_rss_mb, write  # noqa: E402
from inverse import simfit as sf  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402

GAMMAS = (1.0, 3.0)
THETA_TRUE = math.log(1.5)
RELAX = 0.01
# dt = 1e-3 overran the contact wall in a window from one of 16 pre-sheared N = 40 states
# (a near-wall contact event); 5e-4 held in all of them.
DT = 5e-4


def _scan(fit_ens, windows, m_tangent):
    """Signal and noise against the window length, at the reference parameters.

    Signal: S = d ln<eta>/d ln Lc and d ln<eta>/d ln(delta_c/hr) (forward mode, the
    first ``m_tangent`` members). Noise: the member-to-member sd of ln eta (all members,
    primal for the rest). Returns rows per (window, point).
    """
    rows = []
    for w in windows:
        for g, e in zip(GAMMAS, fit_ens):
            r = sf.window_response(e.subset(range(m_tangent)), None, w, relax=RELAX, wrt=("log_lc", "log_delta_c"))
            vals, wall = r.member_values[:, 0], r.wall_s
            if e.n_members - m_tangent >= 2:
                rest = sf.window_response(e.subset(range(m_tangent, e.n_members)), None, w, relax=RELAX, wrt=())
                vals, wall = np.concatenate([vals, rest.member_values[:, 0]]), wall + rest.wall_s
            s, se = r.jacobian[0] / r.value[0], r.jacobian_stderr[0] / r.value[0]
            rows.append(dict(gamma=g, window=w, members_tangent=m_tangent, members=int(vals.size),
                             eta=float(vals.mean()), eta_err=float(vals.std(ddof=1) / math.sqrt(vals.size)),
                             sd_log_eta=float(np.std(np.log(vals), ddof=1)),
                             s_lc=float(s[0]), s_lc_err=float(se[0]), s_dc=float(s[1]), s_dc_err=float(se[1]),
                             wall_s=wall))
            print(f"  scan Gamma={g} window={w}: eta = {vals.mean():.2f}, sd(ln eta) = {rows[-1]['sd_log_eta']:.3f}, "
                  f"d ln eta/d ln Lc = {s[0]:.4f} +- {se[0]:.4f}, d ln eta/d ln(dc/hr) = {s[1]:.4f} +- {se[1]:.4f} "
                  f"({rows[-1]['wall_s']:.0f} s)", flush=True)
    return rows


def _members_needed(scan_rows, window, sigma_goal=0.1):
    """Members per point for sigma(ln Lc) = sigma_goal with a target ensemble of the same size:
    sigma^2 = 1 / (M sum_i S_i^2 / (2 sd_i^2)) (fit and target noise add)."""
    rows = [r for r in scan_rows if r["window"] == window]
    info = sum(r["s_lc"] ** 2 / (2 * r["sd_log_eta"] ** 2) for r in rows)
    return math.inf if info <= 0 else 1.0 / (sigma_goal**2 * info)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="N = 30, fewer members and windows, shorter pre-shear")
    ap.add_argument("--n", type=int, default=None, help="particles (default 40; 30 with --quick)")
    args = ap.parse_args()
    n = args.n or (30 if args.quick else 40)
    ms = (2, 4) if args.quick else (2, 4, 8)
    fit_windows = (0.02, 0.05)
    scan_windows = (0.02, 0.05) if args.quick else (0.02, 0.05, 0.1)
    preshear = 0.2 if args.quick else 0.5
    m_max = max(ms)
    m_tan = min(4, m_max)
    base = Scene(phi=0.45, n_particles=n, mu=("brizmer",), reduced_shear_rate=1.0, dt=DT)
    t_all = time.perf_counter()

    t0 = time.perf_counter()
    # Pre-shear with the automatic (gap- and compression-bounded) step; windows at dt = DT.
    fit_ens = [sf.presheared_ensemble(base.replace(reduced_shear_rate=g), m_max, preshear, seed0=100 * i,
                                      preshear_step="auto")
               for i, g in enumerate(GAMMAS)]
    tgt_ens = [sf.presheared_ensemble(base.replace(reduced_shear_rate=g), m_max, preshear, seed0=5000 + 100 * i,
                                      preshear_step="auto")
               for i, g in enumerate(GAMMAS)]
    t_pre = time.perf_counter() - t0
    print(f"pre-shear of {4 * m_max} members to strain {preshear}: {t_pre:.1f} s", flush=True)

    scan = _scan(fit_ens, scan_windows, m_tan)

    # ---------------------------------------------------------------- error vs budget
    rows = []
    for w in fit_windows:
        t0 = time.perf_counter()
        tr = [sf.window_response(e, sf.params_at(e.params, ("log_lc",), [THETA_TRUE]), w, relax=RELAX, wrt=())
              for e in tgt_ens]
        target = np.array([r.value[0] for r in tr])
        target_err = np.array([r.stderr[0] for r in tr])
        t_tgt = time.perf_counter() - t0
        for m in ms:
            ens = [e.subset(range(m)) for e in fit_ens]
            fit = sf.fit_contact_parameters(ens, target, target_err, wrt=("log_lc",), window=w, relax=RELAX,
                                            max_iter=6)
            err = float(fit.theta[0] - THETA_TRUE)
            fd = max(c.max_rel_error for c in fit.gradient_check)
            rows.append(dict(members=m, window=w, budget_member_strain=fit.budget_member_strain,
                             wall_s=fit.wall_s, theta=float(fit.theta[0]), stderr=float(fit.stderr[0]),
                             error=err, pull=err / float(fit.stderr[0]), lc_ratio=fit.lc_ratio,
                             lc_ratio_err=fit.lc_ratio_err, chi2=fit.chi2, n_iter=fit.n_iter,
                             converged=fit.converged, fd_max_rel_error=fd,
                             sensitivity=fit.sensitivity[:, 0].tolist(), target=target.tolist(),
                             target_err=target_err.tolist(), target_members=m_max, target_wall_s=t_tgt))
            print(f"  M={m} window={w}: theta = {fit.theta[0]:+.3f} +- {fit.stderr[0]:.3f} (true {THETA_TRUE:+.3f}), "
                  f"error {err:+.3f}, budget {fit.budget_member_strain:.2f}, {fit.wall_s:.1f} s, "
                  f"FD check {fd:.1e}", flush=True)

    # ---------------------------------------------------------------- common random numbers
    # Target made from the fit's OWN states (as when calibrating against simulations):
    # the member noise cancels and only the protocol's nonlinearity is left.
    crn_rows = []
    for w in fit_windows:
        ens = [e.subset(range(ms[0])) for e in fit_ens]
        target = np.array([sf.window_response(e, sf.params_at(e.params, ("log_lc",), [THETA_TRUE]), w,
                                              relax=RELAX, wrt=()).value[0] for e in ens])
        fit = sf.fit_contact_parameters(ens, target, 0.02 * target, wrt=("log_lc",), window=w, relax=RELAX,
                                        max_iter=6)
        crn_rows.append(dict(members=ms[0], window=w, theta=float(fit.theta[0]), stderr=float(fit.stderr[0]),
                             error=float(fit.theta[0] - THETA_TRUE), n_iter=fit.n_iter, wall_s=fit.wall_s,
                             budget_member_strain=fit.budget_member_strain))
        print(f"  CRN M={ms[0]} window={w}: error {crn_rows[-1]['error']:+.2e} (reported sigma "
              f"{crn_rows[-1]['stderr']:.3f}, which assumes independent targets)", flush=True)

    # ---------------------------------------------------------------- two parameters
    w2 = fit_windows[0] if args.quick else 0.05
    tr = [sf.window_response(e, sf.params_at(e.params, ("log_lc",), [THETA_TRUE]), w2, relax=RELAX, wrt=())
          for e in tgt_ens]
    target = np.array([r.value[0] for r in tr])
    target_err = np.array([r.stderr[0] for r in tr])
    fit2 = sf.fit_contact_parameters([e.subset(range(m_tan)) for e in fit_ens], target, target_err,
                                     wrt=("log_lc", "log_delta_c"), window=w2, relax=RELAX, max_iter=6)
    print(fit2.summary(), flush=True)

    # ---------------------------------------------------------------- closure calibration
    sur = sf.flow_curve_surrogate(fit_ens, scan_windows[-1], relax=RELAX, observables=("eta", "mu_mean"))
    cal_eta = sf.calibrate_closure(sur, free=("stress_scale",))
    cal_mu = sf.calibrate_closure(sur, free=("stress_scale",), observable="mu_mean")
    print(cal_eta.summary())
    print(cal_mu.summary())
    wall = time.perf_counter() - t_all

    lines = [
        f"Fit of ln(Lc/Lc_ref) (truth ln 1.5 = {THETA_TRUE:.4f}), N = {n}, phi = 0.45, Brizmer law, "
        f"rate control at Gamma_ref = {GAMMAS}, dt = {DT}, pre-shear {preshear} (automatic step), relax {RELAX}; "
        f"targets from an independent {m_max}-member ensemble per point at the truth (its error enters the weights).",
        "",
        "| members M | window | budget (member-strain) | wall [s] | theta | sigma | error | error/sigma | chi2 | iters | FD rel. err. |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['members']} | {r['window']} | {r['budget_member_strain']:.2f} | {r['wall_s']:.0f} | "
                     f"{r['theta']:+.3f} | {r['stderr']:.3f} | {r['error']:+.3f} | {r['pull']:+.2f} | "
                     f"{r['chi2']:.2f} | {r['n_iter']} | {r['fd_max_rel_error']:.1e} |")
    lines += ["", "Same fit with the target made from the fit's own states (common random numbers: "
              "the member noise cancels; the reported sigma assumes an independent target):", "",
              "| members M | window | theta | error | iters | wall [s] |", "|---|---|---|---|---|---|"]
    for r in crn_rows:
        lines.append(f"| {r['members']} | {r['window']} | {r['theta']:+.4f} | {r['error']:+.1e} | {r['n_iter']} | "
                     f"{r['wall_s']:.0f} |")
    lines += ["", f"Signal and noise at the reference (sensitivities from {m_tan} members, spread from {m_max}); "
              "members per point needed for sigma(ln Lc) = 0.1 with an equal target ensemble:", "",
              "| Gamma | window | <eta> | sd(ln eta) per member | d ln eta/d ln Lc | d ln eta/d ln(delta_c/hr) |",
              "|---|---|---|---|---|---|"]
    for r in scan:
        lines.append(f"| {r['gamma']} | {r['window']} | {r['eta']:.2f} +- {r['eta_err']:.2f} | {r['sd_log_eta']:.3f} | "
                     f"{r['s_lc']:.4f} +- {r['s_lc_err']:.4f} | {r['s_dc']:.4f} +- {r['s_dc_err']:.4f} |")
    needed = {w: _members_needed(scan, w) for w in scan_windows}
    lines += [""] + [f"- window {w}: about {m:.0f} members per point for sigma(ln Lc) = 0.1" for w, m in needed.items()]
    lines += ["", "Two-parameter fit:", "", "```", fit2.summary(), "```", "",
              "Closure stress_scale (the 1.69) against these simulation points:", "", "```",
              cal_eta.summary(), cal_mu.summary(), "```", "",
              f"pre-shear {t_pre:.0f} s; total {wall:.0f} s; peak RSS {peak_rss_mb():.0f} MiB"]
    table = "\n".join(lines)
    payload = dict(
        setup=dict(n_particles=n, phi=0.45, law="brizmer 0.27 0.35", gammas=GAMMAS, dt=DT, preshear=preshear,
                   relax=RELAX, theta_true=THETA_TRUE, members=ms, fit_windows=fit_windows,
                   scan_windows=scan_windows, quick=args.quick),
        rows=rows, crn_rows=crn_rows, scan=scan, members_needed_for_sigma_0p1={str(w): m for w, m in needed.items()},
        two_parameter=dict(window=w2, members=m_tan, theta=fit2.theta.tolist(), stderr=fit2.stderr.tolist(),
                           correlation=fit2.correlation.tolist(), identifiability=fit2.identifiability,
                           chi2=fit2.chi2, n_iter=fit2.n_iter, wall_s=fit2.wall_s),
        closure=dict(eta=dict(stress_scale=float(cal_eta.values[0]), err=float(cal_eta.stderr[0]),
                              err_scaled=float(cal_eta.stderr_scaled[0]), chi2=cal_eta.chi2,
                              identifiability=cal_eta.identifiability),
                     mu_mean=dict(stress_scale=float(cal_mu.values[0]), err=float(cal_mu.stderr[0]),
                                  err_scaled=float(cal_mu.stderr_scaled[0]), chi2=cal_mu.chi2,
                                  identifiability=cal_mu.identifiability),
                     points=dict(gamma=sur.reduced_shear_rate.tolist(), reduced_stress=sur.reduced_stress.tolist(),
                                 eta=sur.values["eta"].tolist(), eta_err=sur.stderr["eta"].tolist(),
                                 mu_mean=sur.values["mu_mean"].tolist(), mu_err=sur.stderr["mu_mean"].tolist())),
        preshear_wall_s=t_pre, wall_s=wall, peak_rss_mb=peak_rss_mb(),
    )
    write("inverse_budget" + ("_quick" if args.quick else ""), payload, table)


if __name__ == "__main__":
    main()
