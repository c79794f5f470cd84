"""Running a scene: the loop around the jitted stepper, with I/O kept out of the physics.

:func:`run` advances the state chunk by chunk (one chunk = ``output_every``
strain, one jitted call), writes each chunk's strain-averaged observables as a
time-series row, checkpoints and snapshots at their cadence, handles neighbour
overflow outside jit (reallocate and redo the chunk from its start: nothing is
lost), and finishes with block-averaged means and errors.

Resume: a run file holds the full state at its last checkpoint (positions,
springs, box offset, neighbour list and the CG warm start), so a resumed run
takes exactly the steps an uninterrupted one takes (tests/test_run.py).
"""
from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import neighbours as _nb
from . import packing as _packing
from . import runfile as _runfile
from . import simulate as _sim
from . import stats as _stats

__all__ = ["RunResult", "run", "SUMMARY_KEYS", "state_to_arrays", "state_from_arrays"]

#: Observables summarised with block-averaged errors at the end of a run.
SUMMARY_KEYS = (
    "eta",
    "eta_hydro",
    "eta_contact",
    "eta_contact_normal",
    "eta_contact_tangential",
    "N1",
    "N2",
    "mu_mean",
    "frac_plastic",
    "contact_number",
    "reduced_shear_rate",
    "reduced_stress",
)

_DIAGNOSTICS = ("steps", "rejected", "direct_solves", "cg_iterations_max", "cg_residual_max", "min_gap_over_hr", "converged", "wall_s")
COLUMNS = ("strain", "time") + _sim.OBSERVABLES + _DIAGNOSTICS


class RunResult(NamedTuple):
    """Outcome of :func:`run`.

    scene: the Scene; timeseries: dict column -> (rows,) numpy array (COLUMNS);
    summary: dict name -> jaxsusp.stats.BlockAverage over the steady window;
    steady_from: strain where the averaging window starts;
    state: final SimState; path: run file or None; wall_s: wall time (s);
    steps: total time steps.
    """

    scene: object
    timeseries: dict
    summary: dict
    steady_from: float
    state: object
    path: str | None
    wall_s: float
    steps: int


def state_to_arrays(state) -> tuple[dict, dict]:
    """Flatten a SimState into (arrays, attrs) for a checkpoint."""
    nb = state.nbrs
    arrays = dict(
        u=np.asarray(state.u),
        offset=np.asarray(state.offset),
        strain=np.asarray(state.strain),
        time=np.asarray(state.time),
        y=np.asarray(state.y),
        v_guess=np.asarray(state.v_guess),
        strain_at_build=np.asarray(state.strain_at_build),
        rate=np.asarray(state.rate),
        s_guess=np.asarray(state.s_guess),
        nbr_idx=np.asarray(nb.idx),
        nbr_reference=np.asarray(nb.reference_position),
    )
    attrs = dict(
        nbr_max_occupancy=int(nb.max_occupancy),
        nbr_cell_capacity=-1 if nb.cell_list_capacity is None else int(nb.cell_list_capacity),
    )
    return arrays, attrs


def state_from_arrays(sim, arrays, attrs):
    """Rebuild the exact SimState of a checkpoint (same neighbour capacity and order)."""
    st = sim.init(arrays["u"])
    cap = int(attrs["nbr_cell_capacity"])
    nbrs = dataclasses.replace(
        st.nbrs,
        idx=jnp.asarray(arrays["nbr_idx"]),
        reference_position=jnp.asarray(arrays["nbr_reference"]),
        max_occupancy=int(attrs["nbr_max_occupancy"]),
        cell_list_capacity=None if cap < 0 else cap,
        error=dataclasses.replace(st.nbrs.error, code=jnp.zeros_like(st.nbrs.error.code)),
    )
    return _sim.SimState(
        u=jnp.asarray(arrays["u"]),
        offset=jnp.asarray(arrays["offset"]),
        strain=jnp.asarray(arrays["strain"]),
        time=jnp.asarray(arrays["time"]),
        y=jnp.asarray(arrays["y"]),
        nbrs=nbrs,
        strain_at_build=jnp.asarray(arrays["strain_at_build"]),
        v_guess=jnp.asarray(arrays["v_guess"]),
        rate=jnp.asarray(arrays["rate"]),
        # Checkpoints written before the far-field warm start: the fresh state's.
        s_guess=jnp.asarray(arrays["s_guess"]) if "s_guess" in arrays else st.s_guess,
    )


def _summarise(ts, steady_from):
    keep = ts["strain"] > steady_from
    if keep.sum() < 2:
        keep = np.ones_like(ts["strain"], bool)
    return {k: _stats.block_average(ts[k][keep]) for k in SUMMARY_KEYS if k in ts}


class SimulationError(RuntimeError):
    """The integration produced non-finite values or lost force balance."""


def run(
    scene,
    strain: float | None = None,
    out=None,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    positions=None,
    params=None,
    steady_from: float | None = None,
    simulation=None,
):
    """Shear a suspension and measure its rheology.

    Args:
      scene: jaxsusp.Scene.
      strain: total strain (default scene.strain). With ``resume`` it is the
        total including what the file already holds.
      out: path of an HDF5 run file (None: nothing written, no checkpoints).
      resume: continue the run in ``out`` from its last checkpoint.
      overwrite: replace an existing ``out``.
      progress: show a progress bar (tqdm).
      positions: (N, 3) Cartesian start configuration (a1); default a random
        packing from scene.seed (jaxsusp.packing.random_packing). Validated.
      params: jaxsusp.simulate.Params overriding the scene's physical values.
      steady_from: strain from which the summary averages (default: 20 % of the
        total strain, at most 2).
      simulation: a prebuilt Simulation of this scene (reuses its compilation).
    Returns:
      RunResult.
    """
    sim = simulation or _sim.make_simulation(scene)
    p = params if params is not None else sim.params
    total = float(scene.strain if strain is None else strain)
    if not (total > 0 and math.isfinite(total)):
        raise ValueError(f"strain must be a positive finite number, got {strain!r}")
    d_out = float(scene.output_every)
    n_chunks = max(int(round(total / d_out)), 1)
    ck_every = max(int(round(scene.checkpoint_every / d_out)), 1)
    snap_every = max(int(round(scene.snapshot_every / d_out)), 1)

    rf = None
    rows: dict[str, list] = {c: [] for c in COLUMNS}
    k0 = 0
    if resume:
        if out is None:
            raise ValueError("resume=True needs the run file path `out`")
        res = _runfile.open_for_resume(out)
        rf = res.run
        if res.scene.replace(strain=scene.strain) != scene:
            rf.close()
            raise ValueError(f"{out} was written for another scene; load it with RunFile.open(...).scene")
        old = rf.read_timeseries() if rf.n_rows else {}
        for c in COLUMNS:
            rows[c] = list(old.get(c, []))
        if res.checkpoint is None:
            state = None
        else:
            state = state_from_arrays(sim, res.checkpoint.arrays, res.checkpoint.attrs)
            k0 = int(res.checkpoint.attrs["chunk"])
    else:
        state = None
        if out is not None:
            rf = _runfile.create_run(out, scene, overwrite=overwrite, columns=COLUMNS)
    if state is None:
        if positions is None:
            positions, _ = _packing.random_packing(scene)
        else:
            positions = np.asarray(positions, float)
            _packing.validate_configuration(positions, sim.radii, sim.box_length)
        state = sim.init(np.mod(np.asarray(positions) / sim.box_length, 1.0))
        if rf is not None and not resume:
            rf.write_snapshot(np.asarray(positions), sim.radii, 0.0)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_chunks, initial=min(k0, n_chunks), desc="strain", unit="chunk", leave=False)
    t_start = time.perf_counter()
    total_steps = 0
    try:
        for k in range(k0, n_chunks):
            target = (k + 1) * d_out
            t0 = time.perf_counter()
            while True:
                new, cs = sim.advance(state, p, target)
                if bool(cs.overflow):
                    # Reallocate outside jit from the chunk's start: nothing lost.
                    state = sim.reallocate(state)
                    continue
                break
            wall = time.perf_counter() - t0
            if not bool(cs.finite):
                raise SimulationError(
                    f"non-finite state between strain {float(state.strain):.6g} and {target:.6g}; "
                    f"the last good state is in the checkpoint of {out}" if out else "non-finite state"
                )
            state = new
            total_steps += int(cs.steps)
            row = {"strain": float(state.strain), "time": float(state.time)}
            row.update({key: float(v) for key, v in cs.mean.items()})
            row.update(
                steps=int(cs.steps),
                rejected=int(cs.rejected),
                direct_solves=int(cs.direct_solves),
                cg_iterations_max=int(cs.max_iterations),
                cg_residual_max=float(cs.max_residual),
                min_gap_over_hr=float(cs.min_gap_over_hr),
                converged=float(bool(cs.all_converged)),
                wall_s=wall,
            )
            for c in COLUMNS:
                rows[c].append(row[c])
            if rf is not None:
                rf.append_row(row)
                last = k + 1 == n_chunks
                if (k + 1) % snap_every == 0 or last:
                    x = np.asarray(_nb.to_cartesian(state.u, sim.box_length, state.offset))
                    rf.write_snapshot(x, sim.radii, float(state.strain))
                if (k + 1) % ck_every == 0 or last:
                    arrays, attrs = state_to_arrays(state)
                    attrs["chunk"] = k + 1
                    rf.write_checkpoint(arrays, attrs)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(eta=f"{row['eta']:.3g}", steps=row["steps"])
        ts = {c: np.asarray(v, float) for c, v in rows.items()}
        sf = steady_from if steady_from is not None else min(0.2 * total, 2.0)
        summary = _summarise(ts, sf)
        if rf is not None:
            rf.write_summary(summary)
    finally:
        if bar is not None:
            bar.close()
        if rf is not None:
            rf.close()
    return RunResult(scene, ts, summary, sf, state, None if out is None else str(out), time.perf_counter() - t_start, total_steps)

