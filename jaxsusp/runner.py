"""Running a scene: the loop around the jitted stepper, with I/O kept out of the physics.

:func:`run` advances the state chunk by chunk (one chunk = ``output_every``
strain, one jitted call), writes each chunk's strain-averaged observables as a
time-series row, checkpoints and snapshots at their cadence, handles neighbour
overflow outside jit (reallocate and redo the chunk from its start: nothing is
lost), and finishes with block-averaged means and errors.

Resume: a run file holds the full state at its last checkpoint (positions,
springs, box offset, neighbour list and the CG warm start), so a resumed run
takes exactly the steps an uninterrupted one takes (tests/test_runner.py). A
new file gets a checkpoint at strain 0 with its strain-0 snapshot, so a run
killed before its first regular checkpoint resumes from the start with the
snapshots of an uninterrupted run. A resume with another scene is refused
before the file is touched, naming the differing fields.

Run files (tests/test_misuse.py): one writer at a time (the lock
``RUN.h5.lock``, :class:`jaxsusp.runfile.RunLock`, taken before anything is
opened for writing and held to the end); ``overwrite`` writes a temporary file
next to the old one and renames it over it at its first checkpoint after
strain 0 (at the latest at the end): the old file is never truncated, and it
stays as it was if the new run fails or is killed before then.

Faults stop the run with a :class:`SimulationError` before the chunk's row is
written, so the rows and checkpoint written so far stay readable: non-finite
states; :class:`NonPhysicalStateError` for overlaps past ``MIN_GAP_OVER_HR``
(with contacts) or eta outside [0, ``MAX_ETA``]; :class:`StepCollapseError`
when a chunk does not reach its strain (the runner's own Simulation caps a
chunk of the automatic step at ``output_every / MIN_MEAN_STRAIN_STEP`` steps),
or its mean step falls below ``MIN_MEAN_STRAIN_STEP``. The thresholds and their
margins against the stability suite are documented where they are defined.
"""
from __future__ import annotations

import math
import os
import time
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import compilation_cache as _compilation_cache
from . import neighbours as _nb
from . import packing as _packing
from . import runfile as _runfile
from . import simulate as _sim
from . import stats as _stats
from .scene import Scene
from .state import OBSERVABLES, PER_CONTACT, SimState

__all__ = ["RunResult", "run", "runner_simulation", "SUMMARY_KEYS", "state_to_arrays", "state_from_arrays", "SimulationError",
           "NonPhysicalStateError", "StepCollapseError"]

#: Observables summarised with block-averaged errors at the end of a run.
SUMMARY_KEYS = tuple(k for k in OBSERVABLES if k not in {
    "N1_hydro", "N2_hydro", "N1_contact", "N2_contact", "sliding_fraction", "gammadot"})

_DIAGNOSTICS = ("steps", "rejected", "direct_solves", "cg_iterations_max", "cg_residual_max", "min_gap_over_hr", "converged", "wall_s")
COLUMNS = ("strain", "time") + OBSERVABLES + _DIAGNOSTICS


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
    arrays = dict(
        u=np.asarray(state.u),
        offset=np.asarray(state.offset),
        strain=np.asarray(state.strain),
        time=np.asarray(state.time),
        y=np.asarray(state.y),
        v_guess=np.asarray(state.v_guess),
        dv_dt=np.asarray(state.dv_dt),
        dt_last=np.asarray(state.dt_last),
        strain_at_build=np.asarray(state.strain_at_build),
        rate=np.asarray(state.rate),
        s_guess=np.asarray(state.s_guess),
        dt_next=np.asarray(state.dt_next),
    )
    nbr_arrays, attrs = _nb.to_arrays(state.nbrs)
    arrays.update(nbr_arrays)
    return arrays, attrs


def state_from_arrays(sim, arrays, attrs):
    """Rebuild the exact SimState of a checkpoint (same neighbour capacity and order)."""
    st = sim.init(arrays["u"])
    return SimState(
        u=jnp.asarray(arrays["u"]),
        offset=jnp.asarray(arrays["offset"]),
        strain=jnp.asarray(arrays["strain"]),
        time=jnp.asarray(arrays["time"]),
        y=jnp.asarray(arrays["y"]),
        nbrs=_nb.from_arrays(st.nbrs, arrays, attrs),
        strain_at_build=jnp.asarray(arrays["strain_at_build"]),
        v_guess=jnp.asarray(arrays["v_guess"]),
        # Checkpoints written before the extrapolated warm start: no trend yet.
        dv_dt=jnp.asarray(arrays["dv_dt"]) if "dv_dt" in arrays else st.dv_dt,
        dt_last=jnp.asarray(arrays["dt_last"]) if "dt_last" in arrays else st.dt_last,
        rate=jnp.asarray(arrays["rate"]),
        # Checkpoints written before the far-field warm start: the fresh state's.
        s_guess=jnp.asarray(arrays["s_guess"]) if "s_guess" in arrays else st.s_guess,
        # Checkpoints written before the error-controlled step: none proposed.
        dt_next=jnp.asarray(arrays["dt_next"]) if "dt_next" in arrays else st.dt_next,
    )


def _nan_average(n: int) -> "_stats.BlockAverage":
    """What the summary holds for an observable without two usable rows."""
    nan = float("nan")
    return _stats.BlockAverage(nan, nan, nan, 0.0, 1, 0, False, n, np.zeros(0), np.zeros(0), np.zeros(0))


def _without_contact_means(ts: dict) -> dict:
    """A row (name -> float) or series (name -> array) with the per-contact means
    (:data:`jaxsusp.state.PER_CONTACT`: <mu>, plastic and sliding fractions) set to NaN
    where the interval had no contact at all (contact_number 0: the chunk reports 0
    there, which is no mean). Rows are written to the run file, to RunResult.timeseries
    and to the summary this way; resume applies it again to files written before it
    (idempotent)."""
    none = np.asarray(ts["contact_number"]) == 0.0
    if not np.any(none):
        return ts
    out = dict(ts)
    for key in PER_CONTACT:
        if key in out:
            if np.ndim(out[key]) == 0:
                out[key] = float("nan")
            else:
                out[key] = np.where(none, np.nan, np.asarray(out[key], float))
    return out


def _summarise(ts, steady_from):
    """Block averages over the rows after ``steady_from`` (all rows if fewer than 2).

    Per-contact observables (:data:`jaxsusp.state.PER_CONTACT`) are NaN in rows
    whose interval had no contact: those rows are left out of their average
    (not counted as zeros). With a single usable row the mean is that row and
    the error NaN; with none, mean and error are NaN."""
    keep = ts["strain"] > steady_from
    if keep.sum() < 2:
        keep = np.ones_like(ts["strain"], bool)
    out = {}
    for k in SUMMARY_KEYS:
        if k not in ts:
            continue
        x = ts[k][keep]
        if k in PER_CONTACT:
            x = x[np.isfinite(x)]
        if x.shape[0] >= 2:
            out[k] = _stats.block_average(x)
        elif x.shape[0] == 1:
            out[k] = _nan_average(1)._replace(mean=float(x[0]), n_eff=1.0)
        else:
            out[k] = _nan_average(0)
    return out


class SimulationError(RuntimeError):
    """The integration produced non-finite values or lost force balance."""


class NonPhysicalStateError(SimulationError):
    """The run reached a non-physical state (overlap far past the asperity wall,
    negative or absurd viscosity)."""


class StepCollapseError(SimulationError):
    """The automatic step collapsed (a jammed configuration): a chunk did not reach its strain."""


#: A pair gap below this (in hr) is an overlap far past the asperity wall. The wall is
#: at gap 0.2 hr (delta = 0.8 hr, jaxsusp.contact.WALL_LIMIT); legitimate runs stay
#: above ~0.14 hr (benchmarks/results/stability.md: >= 0.2 hr in every passing case).
#: -0.8 hr means the surfaces themselves overlap by 0.8 hr, 1 hr past the wall.
MIN_GAP_OVER_HR = -0.8
#: A chunk-averaged relative viscosity above this is absurd (numerical blow-up). The
#: densest passing scene of the stability suite (phi 0.56, N 100) reads 357; the case
#: that collapsed there (phi 0.56, N 40) reached 1.4e8 when it jammed.
MAX_ETA = 1e8
#: Smallest mean strain per step of a chunk under the automatic step before the run is
#: declared collapsed: at output_every 0.01 a chunk may take 5000 steps. The passing
#: stability cases take at most 273 steps in one chunk of 0.01 (Gamma 1e-3, its first
#: chunk; ~40 on average), 18x below this (benchmarks/results/misuse_runs.md); a fixed
#: dt (Scene.dt) is never capped.
MIN_MEAN_STRAIN_STEP = 2e-6


def _chunk_step_cap(scene, output_every: float):
    """max_steps per chunk of the runner's own Simulation, or None (the default)."""
    st = scene.structure
    if st.integrator == "adaptive" or st.dt is not None:
        return None
    return max(1000, int(math.ceil(output_every / MIN_MEAN_STRAIN_STEP)))


def runner_simulation(scene, **settings):
    """The Simulation :func:`run` builds for ``scene`` (the chunk step cap applied), with
    ``settings`` of :func:`jaxsusp.make_simulation` (e.g. ``step_tol``) added."""
    cap = _chunk_step_cap(scene, float(scene.protocol.output_every))
    if cap is not None:
        settings.setdefault("max_steps", cap)
    return _sim.make_simulation(scene, **settings)


def _what_to_change(scene) -> str:
    if scene.structure.control == "stress":
        return "lower phi, a higher imposed stress (a packing jammed at this stress does not flow), or a smaller fixed dt"
    return "lower phi, stress control (the rate of a jammed packing drops instead), or a smaller fixed dt"


def _check_chunk(scene, sim, state, new, cs, row, target, out):
    """Raise a SimulationError for a non-physical or collapsed chunk (nothing of it is written)."""
    start, reached = float(state.strain), float(new.strain)
    where = (f"the rows and the last checkpoint written so far stay readable in {out}" if out
             else "no run file was written")
    span = f"between strain {start:.6g} and {target:.6g}"
    if sim.structure.contact and row["min_gap_over_hr"] < MIN_GAP_OVER_HR:
        raise NonPhysicalStateError(
            f"non-physical overlap {span}: min gap {row['min_gap_over_hr']:.3g} hr, far past the asperity wall "
            f"(gap 0.2 hr; limit {MIN_GAP_OVER_HR} hr): the step is too long for the contact stiffness; "
            f"use a smaller fixed dt, the implicit integrator or the automatic step (dt unset); {where}")
    eta = row["eta"]
    if eta < 0 or eta > MAX_ETA:
        what = "negative" if eta < 0 else f"absurd (> {MAX_ETA:g})"
        raise NonPhysicalStateError(
            f"{what} viscosity eta = {eta:.4g} {span} (min gap {row['min_gap_over_hr']:.3g} hr): the integration "
            f"blew up or the packing jammed; {_what_to_change(scene)}; {where}")
    covered = abs(reached - start)
    # Short of the target (the loop stopped at its step cap); passing it is fine (stress control
    # steps in time and ends a little beyond the chunk's strain).
    shortfall = (target - reached) * (1.0 if target >= start else -1.0)
    if shortfall > 1e-9 * max(1.0, abs(target)):
        raise StepCollapseError(
            f"jammed / step collapse {span}: {int(cs.steps)} steps covered only {covered:.3g} of the chunk's "
            f"{abs(target - start):.3g} strain (mean step {covered / max(int(cs.steps), 1):.3g} strain; "
            f"eta {eta:.4g}, contact number {row['contact_number']:.3g}, min gap {row['min_gap_over_hr']:.3g} hr); "
            f"{_what_to_change(scene)}; {where}")
    st = sim.structure
    if st.integrator != "adaptive" and st.dt is None and int(cs.steps) > 0 and covered > 0 and (
            covered / int(cs.steps) < MIN_MEAN_STRAIN_STEP and int(cs.steps) > 1000):
        raise StepCollapseError(
            f"jammed / step collapse {span}: {int(cs.steps)} steps for {covered:.3g} strain (mean step "
            f"{covered / int(cs.steps):.3g} < {MIN_MEAN_STRAIN_STEP:g} strain; eta {eta:.4g}, contact number "
            f"{row['contact_number']:.3g}); {_what_to_change(scene)}; {where}")


def _n_chunks(total: float, d_out: float) -> int:
    """Chunks of ``d_out`` to reach ``total``: a partial last chunk is rounded up."""
    return max(int(math.ceil(total / d_out - 1e-9)), 1)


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
      scene: jaxsusp.Scene (a path or dict is refused: ``Scene.from_toml(path)``).
      strain: total strain (default scene.strain), at least one ``output_every``;
        one that is not a whole number of ``output_every`` is rounded up (with a
        warning). With ``resume`` it is the total including what the file holds.
      out: path of an HDF5 run file (None: nothing written, no checkpoints).
      resume: continue the run in ``out`` from its last checkpoint.
      overwrite: replace an existing ``out``: the new run writes a temporary file
        next to it (``.NAME.tmp-PID``) and renames it over ``out`` once its first
        checkpoint after strain 0 is written (at the latest at the end of the
        run); if it fails before that, ``out`` is untouched and the temporary
        file removed.
      progress: show a progress bar (tqdm).
      positions: (N, 3) Cartesian start configuration (a1); default a random
        packing from scene.seed (jaxsusp.packing.random_packing). Validated.
      params: jaxsusp.simulate.Params overriding the scene's physical values.
      steady_from: strain from which the summary averages (default: 20 % of the
        total strain, at most 2).
      simulation: a prebuilt Simulation of this scene (reuses its compilation).
    Returns:
      RunResult.
    Raises:
      TypeError: scene is not a Scene. ValueError: bad strain, or a resume with
      another scene (naming the differing fields). FileExistsError, FileNotFoundError.
      jaxsusp.runfile.RunFileBusyError: another process writes ``out``.
      SimulationError (NonPhysicalStateError, StepCollapseError): the run stopped
      on a non-physical state; what was written before stays readable.

    A new run file holds a checkpoint at strain 0 (with the strain-0 snapshot),
    so a run killed before its first regular checkpoint resumes from the start
    with its snapshots numbered as in an uninterrupted run.
    """
    if not isinstance(scene, Scene):
        hint = " (to run a scene file: jaxsusp.run(jaxsusp.Scene.from_toml(path)))" if isinstance(
            scene, (str, os.PathLike)) else ""
        raise TypeError(f"run: scene must be a jaxsusp.Scene, got {type(scene).__name__}{hint}")
    protocol = scene.protocol
    total = float(protocol.strain if strain is None else strain)
    if not (total > 0 and math.isfinite(total)):
        raise ValueError(f"strain must be a positive finite number, got {strain!r}")
    d_out = float(protocol.output_every)
    if total < d_out * (1 - 1e-9):
        raise ValueError(f"strain {total:g} is less than one output interval (output_every {d_out:g}): "
                         f"nothing would be recorded; ask for at least {d_out:g}")
    n_chunks = _n_chunks(total, d_out)
    if abs(n_chunks * d_out - total) > 1e-9 * max(1.0, total):
        warnings.warn(f"strain {total:g} is not a multiple of output_every {d_out:g}: running to "
                      f"{n_chunks * d_out:.10g}", stacklevel=2)
    ck_every = max(int(round(protocol.checkpoint_every / d_out)), 1)
    snap_every = max(int(round(protocol.snapshot_every / d_out)), 1)
    if (resume or overwrite) and out is None:
        raise ValueError("resume=True and overwrite=True need the run file path `out`")

    # Every file check before the heavy start-up, the write lock before anything is opened for writing.
    lock = None
    tmp_path = None
    if out is not None:
        out = os.fspath(out)
        if resume:
            if not os.path.exists(out):
                raise FileNotFoundError(f"run file {out} does not exist: nothing to resume")
        elif os.path.exists(out) and not overwrite:
            raise FileExistsError(f"run file {out} already exists; pass overwrite=True to replace it, "
                                  "or resume=True to continue it")
        lock = _runfile.RunLock(out)
    try:
        if resume:
            with _runfile.RunFile.open(out, "r") as ro:
                stored = ro.scene
            if stored.replace(strain=scene.strain) != scene:
                diffs = "; ".join(_runfile.scene_differences(stored, scene)) or "they differ"
                raise ValueError(f"{out} was written for another scene ({diffs}); nothing in the file "
                                 "was changed. Resume with the file's scene (RunFile.open(...).scene) or "
                                 "write a new run")
        # A second run of the same scene reads its compiled program back (off: JAXSUSP_COMPILATION_CACHE=0).
        _compilation_cache.enable()
        sim = simulation if simulation is not None else runner_simulation(scene)
        p = params if params is not None else sim.params

        rf = None
        rows: dict[str, list] = {c: [] for c in COLUMNS}
        k0 = 0
        state = None
        if resume:
            res = _runfile.open_for_resume(out)
            rf = res.run
            old = _without_contact_means(rf.read_timeseries()) if rf.n_rows else {}
            for c in COLUMNS:
                rows[c] = list(old.get(c, []))
            if res.checkpoint is not None:
                state = state_from_arrays(sim, res.checkpoint.arrays, res.checkpoint.attrs)
                k0 = int(res.checkpoint.attrs["chunk"])
            # else: a file of an older jaxsusp killed before its first checkpoint: restart from strain 0.
        elif out is not None:
            if os.path.exists(out):  # overwrite: keep the old file until the new one has a checkpoint
                d, name = os.path.split(out)
                tmp_path = os.path.join(d, f".{name}.tmp-{os.getpid()}")
                if os.path.exists(tmp_path):
                    os.remove(tmp_path)
                rf = _runfile.create_run(tmp_path, scene, columns=COLUMNS)
            else:
                rf = _runfile.create_run(out, scene, columns=COLUMNS)
    except BaseException:
        if lock is not None:
            lock.release()
        raise

    def replace_old():
        nonlocal rf, tmp_path
        rf.close()
        os.replace(tmp_path, out)
        tmp_path = None
        rf = _runfile.RunFile.open(out, "r+")

    bar = None
    t_start = time.perf_counter()
    total_steps = 0
    try:
        if state is None:
            if positions is None:
                positions, _ = _packing.random_packing(scene)
            else:
                positions = np.asarray(positions, float)
                _packing.validate_configuration(positions, sim.radii, sim.box_length)
            state = sim.init(np.mod(np.asarray(positions) / sim.box_length, 1.0))
            if rf is not None:
                rf.write_snapshot(np.asarray(positions), sim.radii, 0.0)
                arrays, attrs = state_to_arrays(state)
                attrs["chunk"] = 0
                rf.write_checkpoint(arrays, attrs)
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=n_chunks, initial=min(k0, n_chunks), desc="strain", unit="chunk", leave=False)
        for k in range(k0, n_chunks):
            target = (k + 1) * d_out
            t0 = time.perf_counter()
            # On overflow: reallocated outside jit from the chunk's start, nothing lost.
            state, new, cs = _nb.advance_until(sim, state, p, target)
            wall = time.perf_counter() - t0
            if not bool(cs.finite):
                raise SimulationError(
                    f"non-finite state between strain {float(state.strain):.6g} and {target:.6g}; "
                    f"the last good state is in the checkpoint of {out}" if out else "non-finite state"
                )
            row = {"strain": float(new.strain), "time": float(new.time)}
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
            _check_chunk(scene, sim, state, new, cs, row, target, out)
            state = new
            total_steps += int(cs.steps)
            row = _without_contact_means(row)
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
                    if tmp_path is not None:
                        replace_old()
            if bar is not None:
                bar.update(1)
                bar.set_postfix(eta=f"{row['eta']:.3g}", steps=row["steps"])
        ts = {c: np.asarray(v, float) for c, v in rows.items()}
        sf = steady_from if steady_from is not None else min(0.2 * total, 2.0)
        summary = _summarise(ts, sf)
        if rf is not None:
            if tmp_path is not None:
                replace_old()
            rf.write_summary(summary)
    finally:
        if bar is not None:
            bar.close()
        if rf is not None:
            rf.close()
        if tmp_path is not None and os.path.exists(tmp_path):
            os.remove(tmp_path)  # the new run failed before its first checkpoint: the old file stays
        if lock is not None:
            lock.release()
    return RunResult(scene, ts, summary, sf, state, None if out is None else str(out), time.perf_counter() - t_start, total_steps)
