"""The simulator's command line: ``jaxsusp run SCENE.toml --out RUN.h5`` and
``jaxsusp sweep CAMPAIGN.toml --out DIR``.

``run`` shears the scene of a TOML file (see examples/) and prints a summary
table of block-averaged means and errors; ``--resume`` continues a run file
from its last checkpoint. The ``jaxsusp`` console script itself is
:func:`inverse.cli.jaxsusp_main`, which dispatches ``run`` here and ``fit`` to
the inverse package: this module imports nothing from ``inverse`` (the
simulator does not depend on the package built on it).
"""
from __future__ import annotations

import argparse
import os
import sys

__all__ = ["build_run_parser", "build_sweep_parser", "format_summary", "run_main", "sweep_main"]


def _step_tol(text):
    """--step-tol: a number or "rules"."""
    if text == "rules":
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a number (e.g. 0.01) nor 'rules'") from None


def format_summary(result) -> str:
    """Plain-text table of a RunResult's block-averaged observables."""
    lines = [
        f"{'observable':<26}{'mean':>14}{'error':>12}{'n_eff':>8}",
        "-" * 60,
    ]
    for name, ba in result.summary.items():
        lines.append(f"{name:<26}{ba.mean:>14.6g}{ba.stderr:>12.3g}{ba.n_eff:>8.1f}")
    ts = result.timeseries
    lines.append("-" * 60)
    lines.append(
        f"strain {ts['strain'][-1]:.4g} (averaged from {result.steady_from:.3g}), "
        f"{result.steps} steps, wall {result.wall_s:.1f} s, "
        f"max CG iterations {int(ts['cg_iterations_max'].max())}, "
        f"min gap {ts['min_gap_over_hr'].min():.3g} hr"
    )
    return "\n".join(lines)


def build_run_parser(prog: str = "jaxsusp run") -> argparse.ArgumentParser:
    """Argument parser of ``jaxsusp run``."""
    ap = argparse.ArgumentParser(prog=prog, description="Shear a suspension scene and write an HDF5 run file.")
    ap.add_argument("scene", help="scene TOML file (see examples/)")
    ap.add_argument("--out", required=True, help="HDF5 run file to write")
    ap.add_argument("--strain", type=float, default=None, help="total strain (default: the scene's)")
    ap.add_argument("--step-tol", type=_step_tol, default=None, metavar="TOL",
                    help="error-controlled step: each step's error at most TOL of the shear stress, e.g. 0.01, "
                    "or 'rules' (the step rules only; Scene.step_tol; default: the scene's, 0.01 if not given)")
    ap.add_argument("--resume", action="store_true", help="continue --out from its last checkpoint")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--float32", action="store_true", help="run in float32 (not recommended: docs/numerics.md, Precision)")
    ap.add_argument("--no-compilation-cache", action="store_true",
                    help="do not read or write the persistent compilation cache "
                    "($JAXSUSP_CACHE_DIR or ~/.cache/jaxsusp/jax; also JAXSUSP_COMPILATION_CACHE=0)")
    return ap


def _fail(message: str) -> int:
    print(f"jaxsusp run: {message}", file=sys.stderr)
    return 2


def _check_args(args):
    """Check the arguments and the files before any heavy start-up.

    Returns (scene, strain or None, notes) or raises ValueError with the one-line
    message to print. A strain that is not a whole number of output intervals
    is rounded up (said in ``notes``)."""
    import math

    from .scene import Scene

    if not os.path.exists(args.scene):
        raise ValueError(f"scene file {args.scene} does not exist")
    if os.path.isdir(args.scene):
        raise ValueError(f"scene file {args.scene} is a directory")
    try:
        scene = Scene.from_toml(args.scene)
    except OSError as e:
        raise ValueError(f"cannot read scene file {args.scene}: {e.strerror or e}") from None
    except ValueError as e:
        raise ValueError(f"{args.scene}: {e}") from None
    if args.step_tol is not None:
        try:
            scene = scene.replace(step_tol=args.step_tol)
        except ValueError as e:
            raise ValueError(f"--step-tol {args.step_tol!r}: {e}") from None
    d_out = float(scene.protocol.output_every)
    strain = args.strain
    notes = []
    if strain is not None:
        if not (math.isfinite(strain) and strain > 0):
            raise ValueError(f"--strain {args.strain!r}: must be a positive finite number")
        if strain < d_out * (1 - 1e-9):
            raise ValueError(f"--strain {strain:g} is less than one output interval (output_every {d_out:g} "
                             f"in {args.scene}): nothing would be recorded; give at least {d_out:g}")
        n = max(int(math.ceil(strain / d_out - 1e-9)), 1)
        if abs(n * d_out - strain) > 1e-9 * max(1.0, strain):
            notes.append(f"--strain {strain:g} is not a multiple of output_every {d_out:g}: "
                         f"running to strain {n * d_out:.10g}")
            strain = n * d_out
    out = args.out
    if not out:
        raise ValueError("--out: empty path")
    if os.path.isdir(out):
        raise ValueError(f"--out {out} is a directory; give a file path such as {os.path.join(out, 'run.h5')}")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise ValueError(f"--out {out}: directory {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: directory {folder} is not writable")
    exists = os.path.exists(out)
    if args.resume and args.overwrite:
        raise ValueError("--resume and --overwrite exclude each other")
    if args.resume and not exists:
        raise ValueError(f"--resume: run file {out} does not exist")
    if exists and not (args.resume or args.overwrite):
        raise ValueError(f"{out} exists; use --resume to continue it or --overwrite to replace it")
    if exists and not os.access(out, os.R_OK | os.W_OK):
        raise ValueError(f"--out {out} is not readable and writable")
    # Another writer: refused now rather than after the start-up (run() takes the lock for good).
    from .runfile import RunFileBusyError, RunLock

    try:
        RunLock(out).release()
    except RunFileBusyError as e:
        raise ValueError(str(e)) from None
    if args.resume:
        from .runfile import RunFile, scene_differences

        try:
            with RunFile.open(out, "r") as f:
                stored = f.scene
        except (OSError, ValueError) as e:
            raise ValueError(f"--resume: cannot read run file {out}: {e}") from None
        if stored.replace(strain=scene.strain) != scene:
            diffs = "; ".join(scene_differences(stored, scene)) or "they differ"
            raise ValueError(f"--resume: {out} was written for another scene ({diffs}); the file is unchanged")
    return scene, strain, notes


def run_main(argv=None) -> int:
    """Run ``jaxsusp run``; returns the exit status (0 ok, 1 the simulation stopped, 2 bad input)."""
    args = build_run_parser().parse_args(argv)
    try:
        scene, strain, notes = _check_args(args)
    except ValueError as e:
        return _fail(str(e))
    for note in notes:
        print(f"jaxsusp run: {note}", file=sys.stderr)

    import jax

    from . import compilation_cache

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    # Before anything compiles (the imports below run eager jax operations).
    if args.no_compilation_cache:
        compilation_cache.disable()
    else:
        compilation_cache.enable()
    from .runfile import RunFileBusyError
    from .runner import SimulationError, run

    print(scene.describe())
    try:
        result = run(scene, strain=strain, out=args.out, resume=args.resume, overwrite=args.overwrite,
                     progress=not args.no_progress)
    except (ValueError, TypeError, FileExistsError, FileNotFoundError, RunFileBusyError) as e:
        return _fail(str(e))
    except SimulationError as e:
        print(f"jaxsusp run: stopped: {e}", file=sys.stderr)
        return 1
    print(format_summary(result))
    print(f"run file: {args.out}")
    return 0


def build_sweep_parser(prog: str = "jaxsusp sweep") -> argparse.ArgumentParser:
    """Argument parser of ``jaxsusp sweep``."""
    ap = argparse.ArgumentParser(
        prog=prog, description="Run a campaign (a base scene plus axes, see examples/campaign_*.toml): one "
        "resumable run file per task under DIR/runs, then DIR/tasks.csv, points.csv and campaign.nc. "
        "Run again to resume: finished tasks are skipped.")
    ap.add_argument("campaign", help="campaign TOML file")
    ap.add_argument("--out", required=True, help="campaign directory (created; or the one this campaign started)")
    ap.add_argument("--workers", type=int, default=None, help="LocalCluster workers (default: one per core)")
    ap.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="address of an existing Dask scheduler (e.g. tcp://host:8786, or one started by "
                    "dask-jobqueue) instead of the embedded LocalCluster")
    ap.add_argument("--executor", choices=("dask", "serial", "threads"), default="dask",
                    help="dask (default), serial (this process, one task after the other) or threads")
    ap.add_argument("--list", action="store_true", help="print the tasks and their status; run nothing")
    ap.add_argument("--tables", action="store_true",
                    help="only rebuild DIR's tables from its run files (e.g. of a stopped sweep); run nothing")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def sweep_main(argv=None) -> int:
    """Run ``jaxsusp sweep``; returns 0 (every task done), 1 (some task failed) or 2 (bad input)."""
    args = build_sweep_parser().parse_args(argv)
    from .campaign import Campaign, CampaignError

    def fail(message):
        print(f"jaxsusp sweep: {message}", file=sys.stderr)
        return 2

    try:
        campaign = Campaign.from_toml(args.campaign)
        with open(args.campaign, encoding="utf-8-sig") as fh:
            text = fh.read()
    except (CampaignError, OSError) as e:
        return fail(str(e))
    print(campaign.describe())
    from . import sweep as _sweep

    if args.list or args.tables:
        from .campaign_table import point_rows, write_tables

        if not os.path.isdir(args.out):
            return fail(f"--out {args.out}: no such campaign directory (nothing has run)")
        try:
            stored, rows, points = _sweep.load_directory(args.out)
            from .campaign import check_record

            check_record(stored.record(), campaign, args.out)
        except CampaignError as e:
            return fail(str(e))
        for r in rows:
            print(f"{r['task']:<40}{r['status']:<10}{r['strain']:>8.3g}  {r['flags']}")
        if args.tables:
            print("tables: " + ", ".join(write_tables(args.out, campaign, rows, point_rows(campaign, rows)).values()))
        return 0
    try:
        result = _sweep.sweep(campaign, args.out, executor=args.executor, scheduler=args.scheduler,
                              workers=args.workers, progress=not args.no_progress, campaign_text=text)
    except CampaignError as e:
        return fail(str(e))
    ran = sum(o.ran for o in result.outcomes)
    print(f"{len(result.outcomes)} tasks: {ran} run, {len(result.outcomes) - ran} already finished, "
          f"{len(result.failed)} failed; {result.wall_s:.0f} s")
    for o in result.failed:
        print(f"  FAILED {o.name}: {o.message}", file=sys.stderr)
    print("tables: " + ", ".join(result.tables.values()))
    return 1 if result.failed else 0


if __name__ == "__main__":
    sys.exit(run_main())
