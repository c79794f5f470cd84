"""Campaign results: the steady state of each run, its errors, and the campaign tables.

Per task (:func:`analyse_timeseries`), from the run file's time series (one
row per ``output_every`` of strain):

* **Transient.** The start-up transient is cut at the larger of the MSER-5
  truncation of eta (:func:`jaxsusp.stats.mser_truncation`) and the campaign's
  ``min_transient`` strain. A run whose MSER minimum lies in its second half
  is flagged ``transient not settled``.
* **Errors.** Every observable is block-averaged over the rest
  (:func:`jaxsusp.stats.block_average`); an unconverged blocking estimate is
  flagged ``error not converged``.
* **Target.** With a ``target_error``, a task whose relative error of eta
  exceeds it is extended (:func:`next_strain`): the steady window is grown
  by (error / target)^2 (x 1.2, and by at least a quarter of the strain), up
  to ``max_strain``; one that misses the target at the budget is flagged
  ``target error missed``. The rule uses only the run's own rows, so it takes
  the same decisions in any order, on any worker, after any restart.

Per point (:func:`point_rows`): the mean over the members of their means,
with two errors: from the members' scatter (std / sqrt(M), M >= 2) and from
the members' block errors (sqrt(sum se^2) / M). ``<obs>_err`` is the larger.

Tables (:func:`write_tables`): ``tasks.csv``, ``points.csv`` and
``campaign.nc`` (netCDF, dimensions ``task`` and ``point``; read with
``xarray.open_dataset``).
"""
from __future__ import annotations

import csv
import dataclasses
import math
import os

import numpy as np

from . import stats as _stats
from .campaign import Campaign, Task, law_label

__all__ = ["TABLE_OBSERVABLES", "TaskAnalysis", "analyse_timeseries", "next_strain", "plan", "point_rows",
           "read_task", "task_rows", "write_tables"]

#: Observables of the tables (each with its error).
TABLE_OBSERVABLES = ("eta", "eta_hydro", "eta_contact", "eta_contact_normal", "eta_contact_tangential",
                     "N1", "N2", "mu_mean", "contact_number", "frac_plastic", "reduced_stress",
                     "reduced_shear_rate")
#: Growth factor on the window the error estimate asks for, and the least relative extension.
EXTENSION_MARGIN, MIN_EXTENSION = 1.2, 0.25


@dataclasses.dataclass(frozen=True)
class TaskAnalysis:
    """The steady state of one run (see the module docstring).

    strain: strain reached; steady_from: start of the averaging window;
    settled: MSER found its cut in the first half; n_rows: rows averaged;
    means, errors: observable -> value (NaN where undefined); relative_error:
    of eta; flags: tuple of problems ("" none).
    """

    strain: float
    steady_from: float
    settled: bool
    n_rows: int
    means: dict
    errors: dict
    relative_error: float
    flags: tuple


def analyse_timeseries(ts: dict, campaign: Campaign) -> TaskAnalysis:
    """Cut the transient and block-average a run's rows (``ts``: column -> (rows,) array)."""
    strain = np.asarray(ts["strain"], float)
    eta = np.asarray(ts["eta"], float)
    flags = []
    k, settled = _stats.mser_truncation(eta)
    start = strain[k - 1] if k > 0 else 0.0
    steady_from = max(float(start), campaign.min_transient)
    keep = strain > steady_from + 1e-12
    if keep.sum() < 2:
        flags.append("too short")
        keep = np.ones_like(strain, bool)
    if not settled:
        flags.append("transient not settled")
    means, errors = {}, {}
    for name in TABLE_OBSERVABLES:
        if name not in ts:
            continue
        x = np.asarray(ts[name], float)[keep]
        x = x[np.isfinite(x)]
        if x.shape[0] >= 2:
            ba = _stats.block_average(x)
            means[name], errors[name] = ba.mean, ba.stderr
            if name == "eta" and not ba.converged:
                flags.append("error not converged")
        else:
            means[name] = float(x[0]) if x.shape[0] else math.nan
            errors[name] = math.nan
    rel = errors["eta"] / abs(means["eta"]) if means["eta"] else math.inf
    return TaskAnalysis(float(strain[-1]), steady_from, settled, int(keep.sum()), means, errors, float(rel),
                        tuple(flags))


def next_strain(analysis: TaskAnalysis, campaign: Campaign, output_every: float) -> float | None:
    """The strain to extend a task to, or None (target met, no target, or budget spent)."""
    target = campaign.target_error
    if target is None or analysis.relative_error <= target:
        return None
    reached = analysis.strain
    if reached >= campaign.max_strain * (1 - 1e-9):
        return None
    rel = analysis.relative_error if math.isfinite(analysis.relative_error) else 2.0 * target
    window = reached - analysis.steady_from
    want = analysis.steady_from + window * (rel / target) ** 2 * EXTENSION_MARGIN
    want = min(max(want, reached * (1.0 + MIN_EXTENSION)), campaign.max_strain)
    return math.ceil(want / output_every - 1e-9) * output_every


def read_task(path: str):
    """(time series, complete) of a task's run file, or (None, False) if it has none.

    complete: the file's last checkpoint holds every row and a summary was
    written (a run that ended, not one killed with rows past its checkpoint)."""
    from .runfile import RunFile

    if not os.path.exists(path):
        return None, False
    with RunFile.open(path, "r") as rf:
        ts = rf.read_timeseries() if rf.n_rows else None
        ck = rf.read_checkpoint()
        complete = (ts is not None and bool(rf.read_summary()) and ck is not None
                    and int(ck.attrs.get("n_timeseries_rows", -1)) == rf.n_rows)
    return ts, complete


def plan(ts, complete: bool, campaign: Campaign, output_every: float) -> tuple[float, bool, TaskAnalysis | None]:
    """(target strain, done, analysis at it) of a task, by replaying the extension rule.

    From the campaign's strain, each decision is taken on the rows up to the
    strain it was due at (never on rows written later), so a task killed in
    the middle of an extension gets the same plan as one that ran through."""
    target = campaign.strain
    while True:
        if ts is None or ts["strain"][-1] < target * (1 - 1e-9):
            return target, False, None
        keep = ts["strain"] <= target * (1 + 1e-9)
        a = analyse_timeseries({k: np.asarray(v)[keep] for k, v in ts.items()}, campaign)
        want = next_strain(a, campaign, output_every)
        if want is None:
            done = complete and bool(keep.all())
            return target, done, a
        target = want


def task_rows(campaign: Campaign, runs_dir: str, tasks: list[Task] | None = None) -> list[dict]:
    """One row per task: coordinates, status, window, means and errors (NaN unless done).

    status: "done" (finished: the extension rule asks for nothing more), "to
    extend" (on its way to the strain the rule asked for), "partial" (on its
    way to the campaign's strain), "pending" (no run file), "running" (a sweep
    has the run file open for writing: not read) or "failed" (``<task>.failed``
    beside the run file, its first line in flags)."""
    rows = []
    for task in tasks if tasks is not None else campaign.tasks():
        path = os.path.join(runs_dir, task.name + ".h5")
        row = {"task": task.name, "point": task.point, "member": task.member, "seed": task.scene.seed}
        row.update(_scene_columns(task))
        try:
            ts, complete = read_task(path)
        except BlockingIOError:  # a sweep holds the file open for writing (HDF5's file lock)
            ts, complete, busy = None, False, True
        else:
            busy = False
        target, done, a = plan(ts, complete, campaign, task.scene.output_every)
        failed = os.path.join(runs_dir, task.name + ".failed")
        flags = ""
        if busy:
            status, flags, target = "running", "being written by a sweep: its strain shows once it closes", math.nan
        elif os.path.exists(failed):
            with open(failed) as fh:
                status, flags = "failed", fh.read().strip().splitlines()[0]
        elif done:
            status = "done"
            missed = campaign.target_error is not None and a.relative_error > campaign.target_error
            flags = "; ".join(a.flags + (("target error missed",) if missed else ()))
        elif ts is None:
            status = "pending"
        else:
            status = "to extend" if target > campaign.strain else "partial"
            a = None
        row.update(status=status, flags=flags, run_file=os.path.relpath(path, os.path.dirname(runs_dir)),
                   strain=float(ts["strain"][-1]) if ts is not None else math.nan, target_strain=target, steady_from=a.steady_from if a else math.nan,
                   rows_averaged=a.n_rows if a else 0,
                   steps=int(np.sum(ts["steps"])) if ts is not None else 0,
                   wall_s=float(np.sum(ts["wall_s"])) if ts is not None else 0.0)
        for name in TABLE_OBSERVABLES:
            row[name] = a.means.get(name, math.nan) if a and status == "done" else math.nan
            row[name + "_err"] = a.errors.get(name, math.nan) if a and status == "done" else math.nan
        rows.append(row)
    return rows


def point_rows(campaign: Campaign, tasks: list[dict]) -> list[dict]:
    """One row per point: member means with errors from members and from blocks (module docstring)."""
    out = []
    by_point: dict[int, list[dict]] = {}
    for row in tasks:
        by_point.setdefault(row["point"], []).append(row)
    for k in sorted(by_point):
        members = by_point[k]
        done = [r for r in members if r["status"] == "done"]
        row = {key: members[0][key] for key in _scene_keys()}
        row.update(point=k, members=len(members), members_done=len(done),
                   strain_per_member=float(np.mean([r["strain"] for r in done])) if done else math.nan,
                   flags="; ".join(sorted({f"{r['task']}: {r['flags']}" for r in members if r["flags"]})))
        for name in TABLE_OBSERVABLES:
            x = np.asarray([r[name] for r in done], float)
            se = np.asarray([r[name + "_err"] for r in done], float)
            m = x.shape[0]
            mean = float(np.mean(x)) if m else math.nan
            e_members = float(np.std(x, ddof=1) / math.sqrt(m)) if m >= 2 else math.nan
            e_blocks = float(math.sqrt(np.sum(se**2)) / m) if m else math.nan
            both = [e for e in (e_members, e_blocks) if math.isfinite(e)]
            row[name] = mean
            row[name + "_err"] = max(both) if both else math.nan
            row[name + "_err_members"] = e_members
            row[name + "_err_blocks"] = e_blocks
        out.append(row)
    return out


def write_tables(out_dir: str, campaign: Campaign, tasks: list[dict], points: list[dict]) -> dict:
    """Write tasks.csv, points.csv and campaign.nc into ``out_dir``; returns their paths."""
    paths = {"tasks": os.path.join(out_dir, "tasks.csv"), "points": os.path.join(out_dir, "points.csv"),
             "netcdf": os.path.join(out_dir, "campaign.nc")}
    for key in ("tasks", "points"):
        rows = tasks if key == "tasks" else points
        tmp = paths[key] + ".tmp"
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows({k: _csv_value(v) for k, v in r.items()} for r in rows)
        os.replace(tmp, paths[key])
    ds = to_dataset(campaign, tasks, points)
    tmp = paths["netcdf"] + ".tmp"
    ds.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, paths["netcdf"])
    return paths


def to_dataset(campaign: Campaign, tasks: list[dict], points: list[dict]):
    """The tables as one xarray Dataset: variables ``task_<column>`` on ``task`` and
    ``<column>`` on ``point``; the campaign record in the attributes."""
    import json

    import xarray as xr

    data = {}
    for dim, rows, prefix in (("task", tasks, "task_"), ("point", points, "")):
        for key in rows[0]:
            if key in ("task", "point"):
                continue
            values = [r[key] for r in rows]
            data[prefix + key] = (dim, np.asarray(values, dtype=str if isinstance(values[0], str) else None))
    coords = {"task": [r["task"] for r in tasks], "point": [r["point"] for r in points]}
    return xr.Dataset(data, coords=coords, attrs={"campaign": json.dumps(campaign.record()),
                                                 "description": campaign.describe()})


def _scene_keys():
    return ("phi", "n_particles", "far_field", "control", "reduced_shear_rate_imposed", "reduced_stress_imposed",
            "law", "mu")


def _scene_columns(task: Task) -> dict:
    s = task.scene
    law = s.mu if s.mu is not None else ("constant", 0.0)
    return {"phi": s.phi, "n_particles": s.n_particles, "far_field": int(s.far_field), "control": s.control,
            "reduced_shear_rate_imposed": s.reduced_shear_rate if s.reduced_shear_rate is not None else math.nan,
            "reduced_stress_imposed": s.reduced_stress if s.reduced_stress is not None else math.nan,
            "law": law_label(law),
            "mu": law[1] if law[0] == "constant" else math.nan}


def _csv_value(v):
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else repr(v))
    return v
