"""Throughput of one set of campaign tasks: serial, 2 threads in one process, a 2-worker LocalCluster.

The same campaign (N = 50, phi 0.40 and 0.45, constant mu 1 and the Brizmer
law, Gamma 1, 2 members, 1.5 strain per task: 8 tasks over 4 compiled
structures) is swept into a fresh directory by each executor of
``jaxsusp.sweep.sweep``, back to back, each in a fresh Python process (no
executor reuses another's compiled programs). Reported: wall time, tasks per hour,
and the engine's overhead per task = (wall x parallelism - sum of the tasks'
own wall times) / tasks, where a task's own time includes the compilations
its process needed (a worker compiles each structure it meets once; the
persistent compilation cache is off, so every executor compiles from
scratch). Also checked: every executor writes the same eta for every task.

Usage: python benchmarks/sweep_throughput.py [--strain 1.5] [--n 50]
Writes benchmarks/results/sweep_throughput.{json,md}.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

os.environ["JAXSUSP_COMPILATION_CACHE"] = "0"

from _common import write  # noqa: E402

CAMPAIGN = """
[campaign]
members = 2
strain = {strain}
min_transient = 0.0
[scene]
n_particles = {n}
reduced_shear_rate = 1.0
output_every = 0.01
checkpoint_every = 0.25
[axes]
phi = [0.40, 0.45]
mu = [1.0, "brizmer"]
"""


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--strain", type=float, default=1.5)
    ap.add_argument("--n", type=int, default=50)
    args = ap.parse_args()
    from jaxsusp.campaign import Campaign
    from jaxsusp.campaign_table import task_rows

    work = tempfile.mkdtemp(prefix="sweep_throughput_")
    path = os.path.join(work, "c.toml")
    with open(path, "w") as fh:
        fh.write(CAMPAIGN.format(strain=args.strain, n=args.n))
    campaign = Campaign.from_toml(path)
    rows, etas = [], {}
    for executor, workers in (("serial", 1), ("threads", 2), ("dask", 2)):
        out = os.path.join(work, executor)
        code = ("import json, sys, time\n"
                "from jaxsusp.campaign import Campaign\nfrom jaxsusp.sweep import sweep\n"
                "if __name__ == '__main__':\n"
                f"    t0 = time.perf_counter()\n"
                f"    r = sweep(Campaign.from_toml({path!r}), {out!r}, executor={executor!r}, workers={workers}, "
                "progress=False)\n"
                "    print('RESULT', json.dumps([time.perf_counter() - t0, sum(o.wall_s for o in r.outcomes), "
                "len(r.outcomes)]))\n")
        script = os.path.join(work, f"run_{executor}.py")
        with open(script, "w") as fh:
            fh.write(code)
        done = subprocess.run([sys.executable, script], capture_output=True, text=True, check=True)
        wall, own, n = json.loads(done.stdout.split("RESULT", 1)[1])
        etas[executor] = [r["eta"] for r in task_rows(campaign, os.path.join(out, "runs"))]
        rows.append(dict(executor=executor, workers=workers, tasks=n, wall_s=wall, tasks_per_hour=3600 * n / wall,
                         task_wall_sum_s=own, overhead_per_task_s=(wall * workers - own) / n))
        print(rows[-1], flush=True)
    same = all(etas[e] == etas["serial"] for e in etas)
    shutil.rmtree(work)
    lines = ["| executor | parallel | tasks | wall (s) | tasks/hour | sum of task walls (s) | overhead/task (s) |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['executor']} | {r['workers']} | {r['tasks']} | {r['wall_s']:.1f} | {r['tasks_per_hour']:.0f} | "
              f"{r['task_wall_sum_s']:.1f} | {r['overhead_per_task_s']:.2f} |" for r in rows]
    lines += ["", f"{campaign.describe()}", "",
              f"eta of every task identical across the executors: {same}.", "",
              "Overhead = wall x parallelism - sum of the tasks' own walls, per task: it holds the cluster's "
              "start-up and stop, idle workers at the end, and (threads) the GIL and XLA threads sharing the "
              "cores. Compilation is inside the tasks' own walls (each worker process compiles every "
              "structure it meets; the serial process once)."]
    write("sweep_throughput", dict(args=vars(args), rows=rows, identical_eta=same), "\n".join(lines))


if __name__ == "__main__":
    main()
