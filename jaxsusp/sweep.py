"""Running a campaign: every task a resumable run file, on Dask or in this process.

:func:`sweep` expands a :class:`~jaxsusp.campaign.Campaign` into tasks and runs
the ones not finished, each as an ordinary :func:`jaxsusp.run` into
``DIR/runs/<task>.h5`` (resumed from its checkpoint when the file exists), then
writes the campaign tables (:mod:`jaxsusp.campaign_table`).

Layout of ``DIR``: ``campaign.toml`` (the campaign file as given, from the command line),
``campaign.json`` (its record: what decides the results; a later sweep with
another record is refused, :func:`jaxsusp.campaign.check_record`), ``runs/``,
``tasks.csv``, ``points.csv``, ``campaign.nc``, and ``sweep.lock`` (one sweep
per directory at a time).

Executors:

* ``"dask"`` (default): a :class:`distributed.LocalCluster` with one
  single-threaded worker process per core, started and stopped here, or an
  existing cluster (``scheduler`` address, e.g. one started by dask-jobqueue
  on Slurm). A worker lost in the middle of a task: the scheduler runs the
  task again elsewhere, and it resumes from its run file's last checkpoint.
* ``"serial"``: the tasks one after the other in this process.
* ``"threads"``: a thread pool in this process (for comparison; the GIL and
  XLA's own threads share the cores).

A task is finished when its run file ended at the strain the extension rule
asks for (:func:`jaxsusp.campaign_table.plan`); a sweep run again skips it. A task that stops on a :class:`jaxsusp.runner.SimulationError`
(jammed, non-physical) leaves ``runs/<task>.failed`` with the message and is
tried again by the next sweep (from its last checkpoint).
"""
from __future__ import annotations

import datetime
import json
import math
import os
import time
from typing import NamedTuple

from .campaign import Campaign, CampaignError, Task, check_record

__all__ = ["EXECUTORS", "SweepResult", "TaskOutcome", "WORKER_ENV", "load_directory", "prepare_directory", "run_task",
           "sweep"]

EXECUTORS = ("dask", "serial", "threads")
#: Environment of the LocalCluster's worker processes: CPU only, one XLA thread each
#: (a worker per core; XLA's own thread pool would oversubscribe the cores).
WORKER_ENV = {"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false",
              "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class TaskOutcome(NamedTuple):
    """What one task did: name; status "done" or "failed"; strain reached;
    extensions (1 if the error target extended it past the campaign's strain, else 0); ran (False: it was
    already finished); message (the failure); wall_s."""

    name: str
    status: str
    strain: float
    extensions: int
    ran: bool
    message: str
    wall_s: float


class SweepResult(NamedTuple):
    """Outcome of :func:`sweep`: outcomes (per task, in task order), tables (paths), wall_s."""

    outcomes: list
    tables: dict
    wall_s: float

    @property
    def failed(self) -> list:
        return [o for o in self.outcomes if o.status != "done"]


def run_task(task: Task, campaign: Campaign, runs_dir: str) -> TaskOutcome:
    """Run (or resume, or extend) one task's run file until the campaign's rule is met.

    Deterministic: the strain a task is extended to depends only on its own
    rows, so any order of execution, and any number of restarts, give the same
    file. Safe to call again after it was killed. Float64 (as ``jaxsusp run``).
    """
    import jax

    jax.config.update("jax_enable_x64", True)
    from . import runner
    from .campaign_table import plan, read_task

    t0 = time.perf_counter()
    path = os.path.join(runs_dir, task.name + ".h5")
    failed = os.path.join(runs_dir, task.name + ".failed")
    d_out = task.scene.output_every
    ran = False
    while True:
        ts, complete = read_task(path)
        reached = float(ts["strain"][-1]) if ts is not None else 0.0
        target, done, _ = plan(ts, complete, campaign, d_out)
        if done:
            break
        try:  # the task scene carries the campaign's step_tol (Scene.step_tol)
            runner.run(task.scene, strain=target, out=path, resume=os.path.exists(path), progress=False)
        except runner.SimulationError as err:
            with open(failed, "w") as fh:
                fh.write(f"{type(err).__name__}: {err}\n")
            return TaskOutcome(task.name, "failed", reached, _extensions(target, campaign), True, str(err),
                               time.perf_counter() - t0)
        ran = True
    if os.path.exists(failed):
        os.remove(failed)
    return TaskOutcome(task.name, "done", reached, _extensions(target, campaign), ran, "", time.perf_counter() - t0)


def _extensions(target: float, campaign: Campaign) -> int:
    return int(target > campaign.strain * (1 + 1e-9))


def prepare_directory(campaign: Campaign, out_dir: str, campaign_text: str | None = None) -> str:
    """Create ``out_dir`` for the campaign, or check that it holds this campaign; returns runs/."""
    out_dir = os.fspath(out_dir)
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise CampaignError(f"--out {out_dir} is a file, not a directory")
    parent = os.path.dirname(os.path.abspath(out_dir))
    if not os.path.isdir(parent):
        raise CampaignError(f"--out {out_dir}: directory {parent} does not exist")
    record_path = os.path.join(out_dir, "campaign.json")
    runs = os.path.join(out_dir, "runs")
    if os.path.exists(record_path):
        check_record(_read_record(record_path).get("record", {}), campaign, out_dir)
    else:
        if os.path.isdir(out_dir) and os.listdir(out_dir):
            raise CampaignError(f"--out {out_dir} exists and is not a campaign directory (no campaign.json): "
                                "nothing was written; give a new or empty directory")
        os.makedirs(runs, exist_ok=True)
        if campaign_text is not None:
            with open(os.path.join(out_dir, "campaign.toml"), "w") as fh:
                fh.write(campaign_text)
        from .runfile import _package_version

        tmp = record_path + ".tmp"
        with open(tmp, "w") as fh:
            json.dump({"record": campaign.record(), "name": campaign.name,
                       "created": datetime.datetime.now(datetime.timezone.utc).isoformat(),
                       "jaxsusp_version": _package_version()}, fh, indent=2)
        os.replace(tmp, record_path)
    os.makedirs(runs, exist_ok=True)
    return runs


def _read_record(record_path: str) -> dict:
    try:
        with open(record_path) as fh:
            return json.load(fh)
    except (OSError, ValueError) as err:
        raise CampaignError(f"{record_path} is unreadable ({err}); it is not touched. Use a new --out "
                            "directory") from None


def load_directory(out_dir) -> tuple[Campaign, list[dict], list[dict]]:
    """(campaign, task rows, point rows) of a campaign directory, rebuilt from its run files
    (the state now, also of a sweep still running or stopped)."""
    from .campaign_table import point_rows, task_rows

    out_dir = os.fspath(out_dir)
    record_path = os.path.join(out_dir, "campaign.json")
    if not os.path.isdir(out_dir):
        raise CampaignError(f"{out_dir} is not a directory")
    if not os.path.exists(record_path):
        raise CampaignError(f"{out_dir} is not a campaign directory (no campaign.json: write one with "
                            "`jaxsusp sweep CAMPAIGN.toml --out DIR`)")
    stored = _read_record(record_path)
    try:
        campaign = Campaign.from_record(stored["record"], stored.get("name", ""))
    except (ValueError, KeyError) as err:
        raise CampaignError(f"{record_path} is unreadable: {err}") from None
    rows = task_rows(campaign, os.path.join(out_dir, "runs"))
    return campaign, rows, point_rows(campaign, rows)


def sweep(campaign: Campaign, out_dir, *, executor: str = "dask", scheduler: str | None = None,
          workers: int | None = None, progress: bool = True, campaign_text: str | None = None) -> SweepResult:
    """Run every unfinished task of ``campaign`` into ``out_dir`` and write the tables.

    Args:
      campaign: the campaign; out_dir: its directory (created, or checked to hold it).
      executor: "dask", "serial" or "threads" (module docstring).
      scheduler: address of an existing Dask scheduler (executor "dask" only).
      workers: LocalCluster workers / threads (default: the cores).
      progress: a progress bar of strain and tasks done, with the time left.
      campaign_text: the campaign file's text, kept as ``campaign.toml``.
    Raises:
      CampaignError: another campaign's directory, or another sweep holds it.
    """
    from .campaign_table import point_rows, task_rows, write_tables
    from .runfile import RunFileBusyError, RunLock

    if executor not in EXECUTORS:
        raise CampaignError(f"executor {executor!r}: one of {EXECUTORS}")
    if scheduler is not None and executor != "dask":
        raise CampaignError("a scheduler address needs the dask executor")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise CampaignError(f"workers = {workers!r} must be a positive integer")
    t0 = time.perf_counter()
    runs = prepare_directory(campaign, out_dir, campaign_text)
    try:
        lock = RunLock(os.path.join(os.fspath(out_dir), "sweep"))
    except RunFileBusyError:
        raise CampaignError(f"another sweep is running on {out_dir} (its lock {out_dir}/sweep.lock is held); "
                            "wait for it to finish") from None
    try:
        tasks = campaign.tasks()
        rows = task_rows(campaign, runs, tasks)
        done_strain = sum(r["strain"] for r in rows if math.isfinite(r["strain"]))
        finished = {r["task"] for r in rows if r["status"] == "done"}
        todo = [t for t in tasks if t.name not in finished]
        outcomes = {r["task"]: TaskOutcome(r["task"], "done", r["strain"], 0, False, "", 0.0)
                    for r in rows if r["task"] in finished}
        bar = _Progress(len(tasks), len(outcomes), done_strain, len(tasks) * campaign.strain, progress)
        strain_before = {r["task"]: (r["strain"] if math.isfinite(r["strain"]) else 0.0) for r in rows}
        try:
            for outcome in _execute(todo, campaign, runs, executor, scheduler, workers):
                outcomes[outcome.name] = outcome
                bar.task_done(outcome, outcome.strain - strain_before[outcome.name])
        finally:
            bar.close()
        rows = task_rows(campaign, runs, tasks)
        tables = write_tables(os.fspath(out_dir), campaign, rows, point_rows(campaign, rows))
    finally:
        lock.release()
    return SweepResult([outcomes[t.name] for t in tasks], tables, time.perf_counter() - t0)


def _execute(tasks, campaign, runs, executor, scheduler, workers):
    """Yield TaskOutcomes as the tasks finish."""
    if not tasks:
        return
    if executor == "serial":
        for task in tasks:
            yield run_task(task, campaign, runs)
        return
    n = workers or os.cpu_count() or 1
    if executor == "threads":
        from concurrent.futures import ThreadPoolExecutor, as_completed

        with ThreadPoolExecutor(n) as pool:
            futures = [pool.submit(run_task, t, campaign, runs) for t in tasks]
            for fut in as_completed(futures):
                yield fut.result()
        return
    import logging

    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=logging.ERROR, env=dict(WORKER_ENV))
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = [client.submit(run_task, t, campaign, runs, key=f"jaxsusp-task-{t.name}-{os.getpid()}",
                                 pure=False) for t in tasks]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class _Progress:
    """tqdm bar in strain units (tqdm's rate gives the time left), tasks in the postfix."""

    def __init__(self, n_tasks, n_done, strain_done, strain_total, show):
        self.n_tasks, self.n_done, self.bar = n_tasks, n_done, None
        if show:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=max(strain_total, strain_done), initial=strain_done, desc="sweep", unit="strain",
                            bar_format="{l_bar}{bar}| {n:.3g}/{total:.3g} strain [{elapsed}<{remaining}]{postfix}")
            self.bar.set_postfix_str(f"tasks {n_done}/{n_tasks}")

    def task_done(self, outcome, strain):
        self.n_done += 1
        if self.bar is not None:
            if self.bar.n + strain > self.bar.total:  # extended tasks add strain
                self.bar.total = self.bar.n + strain
            self.bar.update(max(strain, 0.0))
            failed = "" if outcome.status == "done" else f", {outcome.name} FAILED"
            self.bar.set_postfix_str(f"tasks {self.n_done}/{self.n_tasks}{failed}")

    def close(self):
        if self.bar is not None:
            self.bar.close()
