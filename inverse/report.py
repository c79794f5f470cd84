"""Figures of a closure fit (matplotlib, no pyplot: works with any backend).

* :func:`plot_flow_curves`: eta_S against Sigma_12/Sigma_c, data and model (figure 16).
* :func:`plot_friction_law`: mu against Fn [N], fitted law with its one-sigma
  band, per-stress mu_eff from the data, and the paper's law (figure 17).
* :func:`plot_jamming`: alpha0 and phi_m against Sigma_12/Sigma_c (figures 12, 13).
* :func:`write_figures`: all of them as PNG files in a folder.
"""
from __future__ import annotations

import math
import os

import jax.numpy as jnp
import numpy as np
from matplotlib.figure import Figure

from jaxsusp.closure import alpha0 as closure_alpha0, mu_eff, phi_m as closure_phi_m
from jaxsusp.friction import brizmer

from .flowcurve import FlowCurves
from .jamming import JammingTable
from .result import FitResult

__all__ = ["plot_flow_curves", "plot_friction_law", "plot_jamming", "write_figures"]

# Section 5 of the paper: Lc = 46 nN with the Brizmer law (figure 17's solid line).
PAPER_LC_N = 46e-9


def plot_flow_curves(result: FitResult, curves: FlowCurves) -> Figure:
    """Figure 16: relative viscosity against reduced stress Sigma_12/Sigma_c, data and model."""
    fig = Figure(figsize=(6.0, 4.5))
    ax = fig.add_subplot()
    sc = result.sigma_c
    x_all = curves.stress / sc
    grid = np.logspace(np.log10(x_all.min()) - 0.3, np.log10(x_all.max()) + 0.3, 200)
    colours = [f"C{i}" for i in range(10)]
    for i, p in enumerate(curves.phi_values):
        idx = curves.curve_indices(p)
        c = colours[i % len(colours)]
        yerr = None if curves.viscosity_err is None else curves.viscosity_err[idx] / curves.eta0
        ax.errorbar(curves.stress[idx] / sc, curves.relative_viscosity[idx], yerr=yerr, fmt="o", ms=3.5,
                    color=c, mfc="none", lw=0.8, label=f"phi = {p:g}")
        ax.plot(grid, result.predict(np.full_like(grid, p), grid * sc), color=c, lw=1.2)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(r"$\eta_S\Gamma = \Sigma_{12}/\Sigma_c$")
    ax.set_ylabel(r"$\eta_S = \eta/\eta_0$")
    ax.set_title(f"flow curves, model eq. 3.3 (Sigma_c = {sc:.3g} Pa)", fontsize=9)
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    return fig


def plot_friction_law(result: FitResult, table: JammingTable | None = None) -> Figure:
    """Figure 17: friction coefficient against normal load Fn [N].

    Fitted law mu(Fn) = law(Fn/Lc) with its one-sigma band (linearised), the
    per-stress mu_eff from eq. 3.2 inverted (Fn = 6 pi a1^2 Sigma/stress_scale;
    bars from phi_m -+ its error, open-ended where phi_m - err <= phi_m_inf),
    and the paper's Brizmer law with Lc = 46 nN.
    """
    fig = Figure(figsize=(6.0, 4.5))
    ax = fig.add_subplot()
    lc = result.critical_load
    lo, hi = lc * 1e-3, lc * 1e2
    if table is not None and np.any(table.invertible):
        lo = min(lo, table.fn[table.invertible].min() / 2)
        hi = max(hi, table.fn[table.invertible].max() * 2)
    fn = np.logspace(math.log10(lo), math.log10(hi), 200)
    mu, mu_err = result.friction(fn)
    finite = np.isfinite(mu_err)
    ax.plot(fn, mu, color="C0", lw=1.5, label=f"fit ({result.law_kind}), Lc = {lc * 1e9:.3g} nN")
    if np.any(finite):
        ax.fill_between(fn[finite], (mu - mu_err)[finite], (mu + mu_err)[finite], color="C0", alpha=0.25, lw=0)
    ax.plot(fn, np.asarray(brizmer(jnp.asarray(fn), PAPER_LC_N)), "k--", lw=1.0,
            label="paper: Brizmer eq. 2.11, Lc = 46 nN")
    top = 3.0
    if table is not None and np.any(table.invertible):
        k = table.invertible
        m = table.mu_eff[k]
        lower = np.clip(m - table.mu_eff_lo[k], 0, None)
        upper = np.where(np.isfinite(table.mu_eff_hi[k]), table.mu_eff_hi[k] - m, 10.0 * top)
        ax.errorbar(table.fn[k], m, yerr=[lower, upper], fmt="s", ms=4, color="C3", mfc="none", lw=0.8,
                    label=r"data: $\mu_{eff}$ from $\phi_m$ (eq. 3.2 inverted)")
    ax.set_xscale("log")
    ax.set_ylim(0.0, top)
    ax.set_xlabel(r"$F_n$ (N)")
    ax.set_ylabel(r"$\mu$")
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    return fig


def plot_jamming(table: JammingTable, result: FitResult) -> Figure:
    """Figures 12 and 13: alpha0 and phi_m per stress level against Sigma_12/Sigma_c.

    Lines: eq. 3.2 at mu_eff(Sigma_12/Sigma_c) of the fitted law (eq. 3.4).
    """
    fig = Figure(figsize=(9.0, 3.8))
    ax_a, ax_p = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    x = table.stress / result.sigma_c
    grid = np.logspace(np.log10(x.min()) - 0.3, np.log10(x.max()) + 0.3, 200)
    mu = mu_eff(jnp.asarray(grid), result.law, result.closure)
    ax_a.errorbar(x, table.alpha0, yerr=table.alpha0_err, fmt="o", ms=4, mfc="none", color="C1", lw=0.8,
                  label="data (eq. 3.1 over phi)")
    ax_a.plot(grid, np.asarray(closure_alpha0(mu, result.closure)), color="k", lw=1.2, label="model")
    ax_p.errorbar(x, table.phi_m, yerr=table.phi_m_err, fmt="o", ms=4, mfc="none", color="C2", lw=0.8,
                  label="data (eq. 3.1 over phi)")
    ax_p.plot(grid, np.asarray(closure_phi_m(mu, result.closure)), color="k", lw=1.2, label="model")
    for ax, name in ((ax_a, r"$\alpha_0$ (figure 12)"), (ax_p, r"$\phi_m$ (figure 13)")):
        ax.set_xscale("log")
        ax.set_xlabel(r"$\Sigma_{12}/\Sigma_c$")
        ax.set_ylabel(name)
        ax.legend(fontsize=7, frameon=False)
    ax_p.axhline(float(result.closure.phi_m_inf), color="grey", lw=0.6, ls=":")
    fig.tight_layout()
    return fig


def write_figures(result: FitResult, curves: FlowCurves, table: JammingTable | None, directory) -> list[str]:
    """Write flow_curves.png (fig. 16), friction_law.png (fig. 17) and, with a
    table, jamming.png (figs. 12, 13) into ``directory``; returns the paths."""
    directory = os.fspath(directory)
    os.makedirs(directory, exist_ok=True)
    figures = {
        "flow_curves.png": plot_flow_curves(result, curves),
        "friction_law.png": plot_friction_law(result, table),
    }
    if table is not None:
        figures["jamming.png"] = plot_jamming(table, result)
    paths = []
    for name, fig in figures.items():
        path = os.path.join(directory, name)
        fig.savefig(path, dpi=120)
        paths.append(path)
    return paths
