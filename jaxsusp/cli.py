"""Command line: ``jaxsusp run SCENE.toml --out RUN.h5`` and ``jaxsusp fit DATA.csv ...``.

``run`` shears the scene of a TOML file (see examples/) and prints a summary
table of block-averaged means and errors; ``--resume`` continues a run file
from its last checkpoint. ``fit`` infers the friction law from flow curves
(the inverse package; ``jaxsusp fit --help``).
"""
from __future__ import annotations

import argparse
import os
import sys

__all__ = ["main", "format_summary"]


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


def _run(argv):
    ap = argparse.ArgumentParser(prog="jaxsusp run", description="Shear a suspension scene and write an HDF5 run file.")
    ap.add_argument("scene", help="scene TOML file (see examples/)")
    ap.add_argument("--out", required=True, help="HDF5 run file to write")
    ap.add_argument("--strain", type=float, default=None, help="total strain (default: the scene's)")
    ap.add_argument("--resume", action="store_true", help="continue --out from its last checkpoint")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--float32", action="store_true", help="run in float32 (not recommended: DESIGN.md)")
    args = ap.parse_args(argv)

    import jax

    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    from .runner import run
    from .scene import Scene

    try:
        scene = Scene.from_toml(args.scene)
    except (ValueError, OSError) as e:
        print(f"jaxsusp run: {e}", file=sys.stderr)
        return 2
    if os.path.exists(args.out) and not (args.resume or args.overwrite):
        print(f"jaxsusp run: {args.out} exists; use --resume to continue it or --overwrite to replace it", file=sys.stderr)
        return 2
    print(scene.describe())
    result = run(scene, strain=args.strain, out=args.out, resume=args.resume, overwrite=args.overwrite, progress=not args.no_progress)
    print(format_summary(result))
    print(f"run file: {args.out}")
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    usage = "usage: jaxsusp {run,fit} ...   (jaxsusp run --help, jaxsusp fit --help)"
    if not argv or argv[0] in ("-h", "--help"):
        print(usage)
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    if cmd == "run":
        return _run(rest)
    if cmd == "fit":
        from inverse.cli import main as fit_main

        return fit_main(rest)
    print(f"jaxsusp: unknown command {cmd!r}\n{usage}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
