"""Do the velocities of successive implicit steps alternate? Warm starts against the step size.

The LF-DEM scene (N = 200, phi 0.45, mu 1, Gamma 1) sheared --strain, then
--steps implicit steps at the automatic step times a factor (--factors; 1 is
the rules' step). At each step k >= 2 the same solve is started cold, from the
previous step's velocities (the default warm start) and from their linear
extrapolation; printed: the CG iterations of each, how far each guess is from
the solution, the cosine between successive velocity changes (near -1: a
period-2 oscillation, the velocities alternate from step to step), the
rotational share of the change, and whether contacts flip between sticking
and sliding or reverse their friction force. A second table repeats the
rules' step for other constant friction coefficients (--mus; the same scene
otherwise, each sheared --strain from its packing). Writes
results/step_chatter.{json,md}.

--sliding-stiffness (a diagnostic, not physics): sliding contacts get the
sticking contacts' tangential stiffness in the implicit step's operator,
isotropic (so it also resists slip along the force, which the law does not),
instead of none; the rules' step of the mu = 1 scene only, written to
results/step_chatter_sliding_stiffness.{json,md}.

Usage: python benchmarks/step_chatter.py [--strain 1] [--steps 25] [--factors 1 0.5 0.25] [--mus 0 0.27 10]
       python benchmarks/step_chatter.py --sliding-stiffness
"""
import argparse
import dataclasses

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _common import implicit_step_parts, write  # noqa: E402
from near_field_preconditioner import lfdem_state  # noqa: E402
from jaxsusp import contact as _law  # noqa: E402
from jaxsusp import contact_forces as _cf  # noqa: E402
from jaxsusp import neighbours as _nb  # noqa: E402
from jaxsusp import velocity as _vel  # noqa: E402
from jaxsusp.packing import random_packing  # noqa: E402
from jaxsusp.scene import Scene  # noqa: E402
from jaxsusp.simulate import make_simulation  # noqa: E402


def per_slot(ev, values, p_cap, fill):
    """Packed per-pair values onto the neighbour list's slots (pairs keep their slot between steps)."""
    out = np.full((p_cap + 1,) + np.shape(values)[1:], fill, dtype=float)
    slots = np.asarray(ev.slots)
    ok = slots < p_cap
    out[slots[ok]] = np.asarray(values)[ok]
    return out[:p_cap]


def study(scene, sim, st0, factor, steps):
    _, evaluate, geometry, control = implicit_step_parts(scene, sim, _vel.SolveSettings(cg_tol=1e-6))

    @jax.jit
    def step_eval(state, p):
        geom = geometry(state)
        dt = control.implicit_step(state, p, geom) * factor
        return evaluate(state, p, dt, geom), dt

    p, st = sim.params, st0
    states, evs, dts = [], [], []
    for _ in range(steps):
        ev, dt = step_eval(st, p)
        states.append(st), evs.append(ev), dts.append(float(dt))
        _, st, _ = _nb.advance_until(sim, st, p, float(st.strain) + float(dt) * float(ev.gammadot))
    p_cap = states[0].y.shape[0]
    closed = [per_slot(e, e.contacts.closed, p_cap, 0) > 0 for e in evs]
    sliding = [per_slot(e, e.contacts.sliding & e.contacts.closed, p_cap, 0) > 0 for e in evs]
    ft = [per_slot(e, e.contacts.ft, p_cap, 0.0) for e in evs]
    rows = []
    for k in range(2, steps):
        v, v1, v2 = evs[k].v, evs[k - 1].v, evs[k - 2].v
        extrapolated = v1 + (dts[k - 1] / dts[k - 2]) * (v1 - v2)
        its = {name: int(step_eval(dataclasses.replace(states[k], v_guess=guess), p)[0].info["iterations"])
               for name, guess in (("cold", jnp.zeros_like(v)), ("previous", v1), ("extrapolated", extrapolated))}
        err = lambda g: float(jnp.linalg.norm(g - v) / jnp.linalg.norm(v))  # noqa: E731
        d1, d0 = (v - v1).ravel(), (v1 - v2).ravel()
        change = np.asarray(v - v1)
        both = closed[k] & closed[k - 1]
        n1, n0 = np.linalg.norm(ft[k], axis=1), np.linalg.norm(ft[k - 1], axis=1)
        loaded = both & (n1 > 0) & (n0 > 0)
        cos_ft = np.sum(ft[k] * ft[k - 1], axis=1)[loaded] / (n1 * n0)[loaded]
        rows.append(dict(
            step=k, dt=dts[k], iterations=its, guess_error_previous=err(v1), guess_error_extrapolated=err(extrapolated),
            cos_successive_changes=float(jnp.dot(d1, d0) / (jnp.linalg.norm(d1) * jnp.linalg.norm(d0))),
            rotational_share=float(np.sum(change[:, 3:] ** 2) / np.sum(change**2)),
            contacts=int(both.sum()), sliding=int((both & sliding[k]).sum()), stick_slip_flips=int((both & (sliding[k] != sliding[k - 1])).sum()),
            reversed_friction=int(np.sum(cos_ft < 0))))
    return rows


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--strain", type=float, default=1.0)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--factors", type=float, nargs="+", default=[1.0, 0.5, 0.25])
    ap.add_argument("--mus", type=float, nargs="*", default=[0.0, 0.27, 10.0])
    ap.add_argument("--sliding-stiffness", action="store_true")
    args = ap.parse_args()
    name = "step_chatter"
    if args.sliding_stiffness:
        original = _cf.contact_stiffness

        def with_sliding(geom, cf, params, friction=True, load_coupling=False):
            k = original(geom, cf, params, friction, load_coupling)
            d = jnp.where(cf.closed, cf.delta, 0.0)
            return k._replace(kt=jnp.where(cf.closed, _law.tangential_stiffness(cf.fn, d), 0.0),
                             ks=jnp.zeros_like(k.ks))

        _cf.contact_stiffness = with_sliding
        args.factors, args.mus, name = [1.0], [], "step_chatter_sliding_stiffness"
    header = ("| {} | dt (strain) | CG it. cold / previous V / extrapolated | "
              "guess error previous / extrapolated | cos of successive changes | rotational share | "
              "contacts | sliding | stick-slip flips per step | friction reversals per step |")
    rule = "|---|---|---|---|---|---|---|---|---|---|"

    def line(label, rows):
        med = lambda key: float(np.median([r[key] for r in rows]))  # noqa: E731
        mean = lambda key: float(np.mean([r[key] for r in rows]))  # noqa: E731
        its = {k: np.mean([r["iterations"][k] for r in rows]) for k in ("cold", "previous", "extrapolated")}
        return (f"| {label} | {med('dt'):.2e} | {its['cold']:.1f} / {its['previous']:.1f} / {its['extrapolated']:.1f} | "
                f"{med('guess_error_previous'):.1e} / {med('guess_error_extrapolated'):.1e} | "
                f"{med('cos_successive_changes'):.2f} | {med('rotational_share'):.2f} | {mean('contacts'):.0f} | "
                f"{mean('sliding'):.0f} | {mean('stick_slip_flips'):.1f} | {mean('reversed_friction'):.1f} |")

    scene, sim, st = lfdem_state(args.strain)
    out, table = {"factors": {}, "mu": {}}, [header.format("step / rules' step (mu = 1)"), rule]
    for f in args.factors:
        out["factors"][str(f)] = rows = study(scene, sim, st, f, args.steps)
        table.append(line(f"{f:g}", rows))
        print(table[-1], flush=True)
    if args.mus:
        table += ["", header.format("mu (rules' step)"), rule]
        for mu in args.mus:
            scene_mu = Scene(phi=0.45, n_particles=200, mu=("constant", mu), reduced_shear_rate=1.0)
            x, _ = random_packing(scene_mu)
            sim_mu = make_simulation(scene_mu, cg_tol=1e-6)
            _, st_mu, _ = _nb.advance_until(sim_mu, sim_mu.init(x / scene_mu.box_length), sim_mu.params, args.strain)
            out["mu"][str(mu)] = rows = study(scene_mu, sim_mu, st_mu, 1.0, args.steps)
            table.append(line(f"{mu:g}", rows))
            print(table[-1], flush=True)
    table += ["", f"LF-DEM scene (N = 200, phi 0.45, Gamma 1) after {args.strain} strain, {args.steps} steps per row "
              f"(statistics over steps 2..{args.steps - 1}: iterations are means, the rest medians or means per step), "
              "cg_tol 1e-6; sliding: contacts at the Coulomb limit."]
    if args.sliding_stiffness:
        table.append("Diagnostic: sliding contacts carry the sticking contacts' tangential stiffness in the "
                     "implicit step (pre-shear included).")
    write(name, {"rows": out, "strain": args.strain, "sliding_stiffness": args.sliding_stiffness}, "\n".join(table))


if __name__ == "__main__":
    main()
