"""Shared helpers of the benchmark scripts: machine description, results files."""
from __future__ import annotations

import json
import os
import platform
import resource
import time

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def machine() -> dict:
    import jax

    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
    }


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write(name: str, payload: dict, table: str) -> None:
    """Write results/<name>.json and results/<name>.md and print the table."""
    os.makedirs(RESULTS, exist_ok=True)
    payload = {"machine": machine(), **payload}
    with open(os.path.join(RESULTS, name + ".json"), "w") as f:
        json.dump(payload, f, indent=2, default=float)
    with open(os.path.join(RESULTS, name + ".md"), "w") as f:
        f.write(f"# {name}\n\nmachine: {payload['machine']}\n\n{table}\n")
    print(table)


def add_tag_argument(ap) -> None:
    """--tag TAG: the results file gets _TAG appended (runs of other code side by side)."""
    ap.add_argument("--tag", default=None, help="append _TAG to the name (runs of other code side by side)")


def tagged(name: str, tag: str | None) -> str:
    """``name``, or ``name_tag`` (see add_tag_argument)."""
    return name if tag is None else f"{name}_{tag}"


def rate_ensemble_point(sim, scene, gamma, members, preshear, window, observables):
    """Ensemble means of ``observables`` at reduced shear rate gamma (Lc = 6 pi / Gamma).

    Members are independent packings (seeds 1000, 1001, ...), each sheared
    ``preshear`` strain and then averaged over ``window`` strain.
    Returns (means, standard errors of the mean, smallest gap/hr, window steps per member).
    """
    import dataclasses
    import math

    import jax.numpy as jnp
    import numpy as np

    from jaxsusp.neighbours import advance_until
    from jaxsusp.packing import random_packing

    p = dataclasses.replace(sim.params, lc=jnp.asarray(6 * math.pi / gamma))
    vals, gmin, steps = [], math.inf, 0
    for m in range(members):
        x, _ = random_packing(scene.replace(seed=1000 + m))
        st = sim.init(x / scene.box_length)
        _, st, _ = advance_until(sim, st, p, preshear)
        _, st, cs = advance_until(sim, st, p, preshear + window)
        if not bool(cs.finite):
            raise RuntimeError(f"Gamma {gamma:g} member {m}: non-finite state")
        vals.append([float(cs.mean[o]) for o in observables])
        gmin = min(gmin, float(cs.min_gap_over_hr))
        steps += int(cs.steps)
    v = np.asarray(vals)
    return v.mean(0), v.std(0, ddof=1) / math.sqrt(members), gmin, steps / members


def block(tree):
    """Wait for every array of a pytree (honest wall times under async dispatch)."""
    import jax

    return jax.block_until_ready(tree)


def implicit_step_parts(scene, sim, settings):
    """The near-field pieces of a scene's implicit step with the solve settings exposed
    (the wiring of jaxsusp.simulate for lubrication + friction + contacts, rate control).

    Returns (hydro, evaluate, geometry, control): the near-field model,
    jaxsusp.velocity.make_evaluate's pair and the default step control.
    """
    import jax.numpy as jnp

    from jaxsusp import hydrodynamics as _hyd
    from jaxsusp import step_control as _sc
    from jaxsusp import velocity as _vel

    radii = jnp.asarray(sim.radii)
    gc = float(scene.structure.lubrication_cutoff)
    hydro = _hyd.near_field_model(radii, lubrication=True, gap_cutoff=gc)
    evaluate, geometry = _vel.make_evaluate(
        radii=radii, box_length=sim.box_length, contact=True, friction=True, lubrication=True, gap_cutoff=gc,
        hr=float(scene.hr), stress_control=False, hydro=hydro, ff=None, settings=settings)
    control = _sc.make_step_control(_sc.StepSettings(), fixed_dt=None, contact=True, friction=True, lubrication=True)
    return hydro, evaluate, geometry, control


def implicit_step_evaluation(scene, sim, settings):
    """jit((state, params) -> Evaluation of the automatic implicit step) with these solve settings."""
    import jax

    _, evaluate, geometry, control = implicit_step_parts(scene, sim, settings)

    def ev(state, p):
        geom = geometry(state)
        return evaluate(state, p, control.implicit_step(state, p, geom), geom)

    return jax.jit(ev)


def compiled_evaluate(scene, state=None, positions=None, strain=0.0):
    """(jitted evaluate, state, sim, first Evaluation) of a program of its own for ``scene``
    (the compilation cache is cleared first, so module patches made by the caller take
    effect); the state: ``state``, or ``positions`` sheared ``strain``."""
    import jax

    from jaxsusp import simulate
    from jaxsusp.neighbours import advance_until

    simulate._compiled.cache_clear()
    sim = simulate.make_simulation(scene)
    if state is None:
        _, state, _ = advance_until(sim, sim.init(positions / scene.box_length), sim.params, strain)
    ev = jax.jit(sim.evaluate)
    first = ev(state, sim.params)
    jax.block_until_ready(first.v)
    return ev, state, sim, first


def best_ms(fn, repeats: int) -> float:
    """Best wall time (ms) of ``fn()`` over ``repeats`` calls (the caller blocks on
    asynchronous results inside ``fn`` and warms up compiled ones first)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def best_in_turns(runs: dict, rounds: int) -> dict:
    """Best wall time (s) of each ``runs[name] = (evaluate, state, sim, ...)``, all timed in
    turns for ``rounds`` rounds, so that a noisy machine slows each alike."""
    import jax

    best = dict.fromkeys(runs, float("inf"))
    for _ in range(rounds):
        for name, (ev, st, sim, *_) in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(ev(st, sim.params).v)
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def add_interleaved_arguments(ap, repeats: int) -> None:
    """--phi, --n, --preshear, --chunk, --repeats of interleaved_rows."""
    ap.add_argument("--phi", type=float, nargs="+", default=[0.45, 0.53])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--preshear", type=float, default=1.0)
    ap.add_argument("--chunk", type=float, default=0.02)
    ap.add_argument("--repeats", type=int, default=repeats)


def interleaved_rows(args, label: str, variants: list) -> list:
    """interleaved_chunk_times of ``variants`` ((name, make_simulation kwargs) pairs) on
    the scene N = args.n, constant mu = 1, Gamma = 1 at each args.phi: one row per phi
    and variant, {phi, N, <label>: name, **times}, printed as it comes."""
    from jaxsusp.scene import Scene

    rows = []
    for phi in args.phi:
        scene = Scene(phi=phi, n_particles=args.n, mu=("constant", 1.0), reduced_shear_rate=1.0)
        timed = interleaved_chunk_times(scene, [kw for _, kw in variants], args.preshear, args.chunk, args.repeats)
        for (name, _), t in zip(variants, timed):
            rows.append({"phi": phi, "N": args.n, label: name, **t})
            print(rows[-1], flush=True)
    return rows


def interleaved_chunk_times(scene, settings: list, preshear: float, chunk: float, repeats: int) -> list:
    """ms per step of one chunk of strain, with one simulation per entry of ``settings``
    (keyword dicts of make_simulation), timed in turns from the same state.

    The scene's packing is sheared ``preshear`` with the first simulation; each
    simulation is compiled on the chunk once, then the chunk (``chunk`` strain from
    that state) is run ``repeats`` times per simulation, interleaved, so that a
    slow spell of a shared machine hits all of them. Returns one dict per entry:
    ms_best, ms_q25, ms_median (ms per step), and the chunk's steps, iterations
    (total; max_iterations: the largest of one solve), direct_solves, eta and the
    list's slots at its end (more than at the start: a capacity overflowed)."""
    import jax
    import numpy as np

    from jaxsusp.neighbours import advance_until
    from jaxsusp.packing import random_packing
    from jaxsusp.simulate import make_simulation

    x, _ = random_packing(scene)
    sims = [make_simulation(scene, **kw) for kw in settings]
    st = sims[0].init(x / scene.box_length)
    _, st, _ = advance_until(sims[0], st, sims[0].params, preshear)
    jax.block_until_ready(st.u)
    out = []
    for ms, end, cs in interleaved_runs(sims, st, chunk, repeats):
        out.append(dict(listed_slots=int(st.y.shape[0]), ms_best=float(ms.min()), ms_q25=float(np.quantile(ms, 0.25)),
                        ms_median=float(np.median(ms)), steps=int(cs.steps), iterations=int(cs.total_iterations),
                        max_iterations=int(cs.max_iterations), direct_solves=int(cs.direct_solves),
                        eta=float(cs.mean["eta"]), slots=int(end.y.shape[0])))
    return out


def interleaved_runs(sims: list, state, chunk: float, repeats: int) -> list:
    """The same ``chunk`` of strain from ``state`` with each simulation of ``sims``:
    each compiled on it once, then run ``repeats`` times per simulation in turns
    (a slow spell of a shared machine hits all of them). Returns one
    (ms per step of each turn (repeats,) array, end state, ChunkStats) per simulation."""
    import jax
    import numpy as np

    from jaxsusp.neighbours import advance_until

    s0 = float(state.strain)
    for sim in sims:                                            # compile
        jax.block_until_ready(advance_until(sim, state, sim.params, s0 + chunk)[1].u)
    times = [[] for _ in sims]
    last = [None] * len(sims)
    for _ in range(repeats):
        for k, sim in enumerate(sims):
            t0 = time.perf_counter()
            _, end, cs = advance_until(sim, state, sim.params, s0 + chunk)
            jax.block_until_ready(end.u)
            times[k].append(1e3 * (time.perf_counter() - t0) / int(cs.steps))
            last[k] = (end, cs)
    return [(np.array(t), end, cs) for t, (end, cs) in zip(times, last)]
