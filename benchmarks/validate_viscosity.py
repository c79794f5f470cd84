"""Slow validation: relative viscosity against phi for mu = 0 and mu = 1.

Near-field scene (lubrication + contacts, no far field: the LF-DEM model),
rate control at Gamma = 1, bidisperse 1:1.4. For each (mu, phi) the viscosity
is block-averaged over the steady window; eq. 3.1, eta = alpha0/(1 - phi/phi_m)^2,
is fitted per mu and phi_m compared with published values for
lubrication-plus-contact models:
  Mari, Seto, Morris & Denn 2014 (J. Rheol. 58, 1693): phi_m ~ 0.66 (mu = 0),
  ~ 0.58 (mu = 1) (values as recalled, not checked against the publication);
and with the paper's closure (Table 3, which includes the far field):
  phi_m(0) = 0.700, phi_m(1) = 0.566 (closure.phi_m).

Usage: python benchmarks/validate_viscosity.py [--n 100] [--strain 5] [--phi 0.40 0.45 0.50]
Writes results/validate_viscosity.{json,md}. About 90 s on 2 cores at the default
size (2026-12-15); --quick (N = 40, strain 1) only checks that it runs.
"""
import argparse

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from _common import write  # noqa: E402
from jaxsusp import closure  # noqa: E402
from jaxsusp.runner import run  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402

PUBLISHED_PHI_M = {0.0: 0.66, 1.0: 0.58}  # Mari et al. 2014, as recalled


def fit_phi_m(phi, eta, err):
    """Weighted least squares of 1/sqrt(eta) = (1 - phi/phi_m)/sqrt(alpha0), linear in phi."""
    y = 1.0 / np.sqrt(eta)
    w = 1.0 / np.maximum(0.5 * err / eta**1.5, 1e-12) ** 2
    A = np.vstack([np.ones_like(phi), phi]).T
    cov = np.linalg.inv(A.T @ (A * w[:, None]))
    c0, c1 = cov @ (A.T @ (w * y))
    phi_m = -c0 / c1
    # d phi_m = -dc0/c1 + c0 dc1 / c1^2
    g = np.array([-1.0 / c1, c0 / c1**2])
    return float(phi_m), float(np.sqrt(g @ cov @ g)), float(1.0 / c0**2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--strain", type=float, default=5.0)
    ap.add_argument("--phi", type=float, nargs="+", default=[0.40, 0.45, 0.50])
    ap.add_argument("--mu", type=float, nargs="+", default=[0.0, 1.0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.quick:
        args.n, args.strain = 40, 1.0
    rows = []
    for mu in args.mu:
        for phi in args.phi:
            scene = Scene(phi=phi, n_particles=args.n, mu=("constant", mu), reduced_shear_rate=1.0, strain=args.strain, output_every=0.05)
            r = run(scene, progress=False, steady_from=min(1.0, 0.3 * args.strain))
            e = r.summary["eta"]
            rows.append(dict(mu=mu, phi=phi, eta=e.mean, eta_err=e.stderr, eta_contact=r.summary["eta_contact"].mean, wall_s=r.wall_s, steps=r.steps,
                             closure_table3=float(closure.viscosity(phi, mu))))
            print(rows[-1], flush=True)
    fits = {}
    for mu in args.mu:
        sel = [x for x in rows if x["mu"] == mu]
        if len(sel) >= 2:
            phi_m, phi_m_err, alpha0 = fit_phi_m(np.array([x["phi"] for x in sel]), np.array([x["eta"] for x in sel]), np.array([x["eta_err"] for x in sel]))
            fits[mu] = dict(phi_m=phi_m, phi_m_err=phi_m_err, alpha0=alpha0, published=PUBLISHED_PHI_M.get(mu), table3=float(closure.phi_m(mu)))
    table = "| mu | phi | eta_S | error | contact part | closure (Table 3, with far field) | wall s |\n|---|---|---|---|---|---|---|\n"
    table += "\n".join(f"| {x['mu']} | {x['phi']} | {x['eta']:.3g} | {x['eta_err']:.2g} | {x['eta_contact']:.3g} | {x['closure_table3']:.3g} | {x['wall_s']:.0f} |" for x in rows)
    table += "\n\n| mu | fitted phi_m | error | alpha0 | Mari et al. 2014 | paper Table 3 |\n|---|---|---|---|---|---|\n"
    table += "\n".join(f"| {mu} | {f['phi_m']:.3f} | {f['phi_m_err']:.3f} | {f['alpha0']:.2f} | {f['published']} | {f['table3']:.3f} |" for mu, f in fits.items())
    table += f"\n\nN = {args.n}, strain {args.strain}, Gamma = 1, near field only; errors are block-averaged statistical errors."
    write("validate_viscosity", {"rows": rows, "fits": {str(k): v for k, v in fits.items()}, "n": args.n, "strain": args.strain}, table)


if __name__ == "__main__":
    main()
