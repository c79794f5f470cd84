"""Misuse and faults of run files, runs and ``jaxsusp run``: what each bad input does.

Runs every case against a source tree (default: this one) in subprocesses and
classifies the outcome as one of

  clear error   refused or stopped with a message naming the problem, nothing lost;
  correct       does the right thing;
  traceback     a Python traceback instead of a message;
  silent wrong  exit 0 / no error, but the result or the file is wrong;
  data lost     a file already written becomes unreadable or loses rows;
  hang          no output until the case's time limit;
  unclear error an error that does not say what is wrong (e.g. AttributeError 'radii').

Before/after: make a clean copy of the code before the change (``git worktree
add /tmp/misuse_pre d6a3fe0``: HEAD d365220 already holds part of this work) and run

    .venv/bin/python benchmarks/misuse_runs.py --tree /tmp/misuse_pre --label before
    .venv/bin/python benchmarks/misuse_runs.py --label after

then ``--table`` merges both into results/misuse_runs.md (the json files hold the
details: exit status, the last line of stderr, timings).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PY = sys.executable

SCENE = dict(phi=0.5, n_particles=40, mu=["constant", 1.0], reduced_shear_rate=1.0, strain=0.04,
             output_every=0.01, checkpoint_every=0.01, snapshot_every=0.02)


def toml(d):
    def v(x):
        if isinstance(x, str):
            return f'"{x}"'
        if isinstance(x, bool):
            return "true" if x else "false"
        if isinstance(x, list):
            return "[" + ", ".join(v(i) for i in x) + "]"
        return repr(x)
    return "".join(f"{k} = {v(x)}\n" for k, x in d.items())


class Tree:
    def __init__(self, path, work):
        self.path, self.work = path, work
        self.env = dict(os.environ, PYTHONPATH=path, JAX_PLATFORMS="cpu", JAXSUSP_COMPILATION_CACHE="0")

    def py(self, code, *args, timeout=300):
        return self.popen(code, *args).communicate_timeout(timeout)

    def popen(self, code, *args):
        p = subprocess.Popen([PY, "-c", textwrap.dedent(code), *map(str, args)], cwd=self.path, env=self.env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        return Proc(p)

    def cli(self, *args, timeout=300):
        return self.py(CLI, *args, timeout=timeout)

    def cli_popen(self, *args):
        return self.popen(CLI, *args)

    def file(self, name, text=None, data=None):
        path = os.path.join(self.work, name)
        if text is not None:
            open(path, "w").write(text)
        if data is not None:
            open(path, "wb").write(data)
        return path


CLI = """
import sys, jax
jax.config.update("jax_enable_x64", True)
try:
    from jaxsusp.cli import run_main
except ImportError:  # before the CLI moved (commit d6a3fe0): jaxsusp.cli.main(["run", ...])
    from jaxsusp.cli import main
    run_main = lambda argv: main(["run"] + argv)  # noqa: E731
sys.exit(run_main(["--no-progress"] + sys.argv[1:]))
"""

INSPECT = """
import sys, json
from jaxsusp import runfile
try:
    with runfile.RunFile.open(sys.argv[1]) as f:
        ts = f.read_timeseries()
        ck = f.read_checkpoint()
        snaps = [(i, f.read_snapshot(i)["strain"]) for i in f.snapshot_indices()]
        print(json.dumps(dict(ok=True, rows=f.n_rows, strain=[round(x, 6) for x in ts.get("strain", [])],
                              ck_rows=None if ck is None else int(ck.attrs["n_timeseries_rows"]),
                              snapshots=snaps, phi=f.scene.phi)))
except Exception as e:
    print(json.dumps(dict(ok=False, error=f"{type(e).__name__}: {e}"[:300])))
"""


class Proc:
    def __init__(self, p):
        self.p, self.t0 = p, time.perf_counter()

    def communicate_timeout(self, timeout):
        try:
            out, err = self.p.communicate(timeout=timeout)
            rc = self.p.returncode
        except subprocess.TimeoutExpired:
            os.killpg(self.p.pid, signal.SIGKILL)
            out, err = self.p.communicate()
            rc = "timeout"
        return Result(rc, out, err, time.perf_counter() - self.t0)

    def kill9(self):
        os.killpg(self.p.pid, signal.SIGKILL)
        return self.communicate_timeout(30)


class Result:
    def __init__(self, rc, out, err, wall):
        self.rc, self.out, self.err, self.wall = rc, out, err, wall

    @property
    def traceback(self):
        return "Traceback (most recent call last)" in self.err

    @property
    def last(self):
        lines = [ln for ln in self.err.strip().splitlines() if ln.strip() and "Warning" not in ln
                 and not ln.startswith("  warnings.warn")]
        return lines[-1][:300] if lines else ""

    def info(self):
        return dict(rc=self.rc, wall_s=round(self.wall, 1), stderr_last=self.last, traceback=self.traceback)


def inspect(tree, path):
    return json.loads(tree.py(INSPECT, path).out.strip().splitlines()[-1])


def wait_for(pred, timeout, proc=None):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return True
        if proc is not None and proc.p.poll() is not None:
            return False
        time.sleep(1.0)
    return False


def rows_at_least(tree, path, n):
    def pred():
        if not os.path.exists(path):
            return False
        f = inspect(tree, path)
        return f.get("ok") and f["rows"] >= n
    return pred


def fake_file(tree, path, n_rows=14, ck=10):
    code = """
    import sys, numpy as np
    from jaxsusp import runfile
    from jaxsusp.runner import COLUMNS
    from jaxsusp.scene import Scene
    sc = Scene.from_toml(sys.argv[2])
    with runfile.create_run(sys.argv[1], sc, columns=COLUMNS) as f:
        f.write_snapshot(np.zeros((2, 3)), np.ones(2), 0.0)
        for i in range(int(sys.argv[3])):
            f.append_row({c: float(i) for c in COLUMNS})
            if i + 1 == int(sys.argv[4]):
                f.write_checkpoint({"x": np.zeros(3)}, {"chunk": int(sys.argv[4])})
    """
    r = tree.py(code, path, tree.scene_file, n_rows, ck)
    assert r.rc == 0, r.err[-2000:]


# ----------------------------------------------------------------------------- cases
CASES = []


def case(group, name):
    def deco(fn):
        CASES.append((group, name, fn))
        return fn
    return deco


def _cli_error(r, words, quick=None):
    if r.rc == "timeout":
        return "hang"
    if r.traceback:
        return "traceback"
    if r.rc == 0:
        return "silent wrong"
    ok = all(w in r.err for w in words) and (quick is None or r.wall < quick)
    return "clear error" if ok else "unclear error"


@case("1 one writer", "two `--overwrite` runs of one file at once")
def c_two_overwrites(t):
    out = os.path.join(t.work, "two.h5")
    t.cli(t.scene_file, "--out", out, "--strain", "0.01")
    a = t.cli_popen(t.scene_file, "--out", out, "--overwrite", "--strain", "0.04")
    b = t.cli_popen(t.scene_file, "--out", out, "--overwrite", "--strain", "0.04")
    ra, rb = a.communicate_timeout(400), b.communicate_timeout(400)
    f = inspect(t, out)
    refused = [r for r in (ra, rb) if r.rc == 2 and "another process" in r.err]
    if not f["ok"]:
        outcome = "data lost"
    elif len(refused) == 1 and 0 in (ra.rc, rb.rc) and f["rows"] == 4:
        outcome = "clear error"
    elif ra.rc == rb.rc == 0:
        outcome = "silent wrong"
    else:
        outcome = "traceback" if ra.traceback or rb.traceback else "unclear error"
    return outcome, dict(a=ra.info(), b=rb.info(), file=f)


@case("1 one writer", "`--overwrite` while a run writes the file")
def c_overwrite_during(t):
    """A long run A (strain 40) writes; B overwrites the file; then A is killed (-9)."""
    out = os.path.join(t.work, "during.h5")
    a = t.cli_popen(t.scene_file, "--out", out, "--strain", "40")
    # HDF5 locks the file of a writer against readers too: wait for it, then give A time to write rows.
    wait_for(lambda: os.path.exists(out), 240, a)
    time.sleep(45)
    f_mid = dict(rows=1)
    rb = t.cli(t.scene_file, "--out", out, "--overwrite", "--strain", "0.02")
    a_alive = a.p.poll() is None
    ra = a.kill9()
    f = inspect(t, out)
    if not a_alive:
        outcome = "harness error"  # A ended before B: no overlap
    elif not f["ok"]:
        outcome = "data lost"
    elif rb.rc == 2 and "another process" in rb.err and f["ck_rows"] is not None and f["rows"] >= f["ck_rows"]:
        outcome = "clear error"
    elif rb.rc == 0:
        outcome = "data lost"  # A's rows replaced while A was writing
    else:
        outcome = "traceback" if rb.traceback else "unclear error"
    return outcome, dict(first=ra.info(), first_alive_at_overwrite=a_alive, overwrite=rb.info(), file_mid=f_mid,
                         file=f)


@case("1 one writer", "kill -9 during a checkpoint write, then `--resume`")
def c_kill_checkpoint(t):
    out = os.path.join(t.work, "killed.h5")
    marker = os.path.join(t.work, "marker")
    code = """
    import sys, time, jax
    jax.config.update("jax_enable_x64", True)
    from jaxsusp import runfile
    from jaxsusp.runner import run
    from jaxsusp.scene import Scene
    out, marker, scene = sys.argv[1:4]
    orig = runfile.RunFile.write_checkpoint
    n = {"n": 0}
    def slow(self, arrays, attrs=None, hook=None):
        n["n"] += 1
        def stall(name):
            if self.n_rows >= 2 and name == "y" and n.setdefault("hit", 0) == 0:
                n["hit"] = 1
                open(marker, "w").write("x")
                time.sleep(300)
        return orig(self, arrays, attrs, hook=stall)
    runfile.RunFile.write_checkpoint = slow
    run(Scene.from_toml(scene), out=out, progress=False)
    """
    a = t.popen(code, out, marker, t.scene_file)
    wait_for(lambda: os.path.exists(marker), 300, a)
    ra = a.kill9()
    f = inspect(t, out)
    if not f["ok"]:
        return "data lost", dict(writer=ra.info(), file=f)
    rr = t.cli(t.scene_file, "--out", out, "--resume")
    g = inspect(t, out)
    ok = f["rows"] >= (f["ck_rows"] or 0) and rr.rc == 0 and g["ok"] and g["rows"] == 4
    return ("correct" if ok else ("traceback" if rr.traceback else "silent wrong")), dict(
        writer=ra.info(), after_kill=f, resume=rr.info(), after_resume=g)


@case("2 resume", "`--resume` with another phi (file: 14 rows, checkpoint at 10)")
def c_resume_other(t):
    out = os.path.join(t.work, "other.h5")
    fake_file(t, out)
    other = t.file("other.toml", toml(dict(SCENE, phi=0.45)))
    r = t.cli(other, "--out", out, "--resume")
    f = inspect(t, out)
    if r.rc == 0:
        outcome = "silent wrong"
    elif f["rows"] != 14:
        outcome = "data lost"
    else:
        outcome = _cli_error(r, ["phi", "0.5", "0.45"])
    return outcome, dict(run=r.info(), file=f)


@case("2 resume", "`--resume` of a run killed before its first checkpoint")
def c_resume_early(t):
    out = os.path.join(t.work, "early.h5")
    code = """
    import sys, jax
    jax.config.update("jax_enable_x64", True)
    from jaxsusp import runfile
    from jaxsusp.runner import run
    from jaxsusp.scene import Scene
    def die(self, row):
        raise KeyboardInterrupt
    runfile.RunFile.append_row = die
    try:
        run(Scene.from_toml(sys.argv[2]), out=sys.argv[1], progress=False)
    except KeyboardInterrupt:
        pass
    """
    t.py(code, out, t.scene_file)
    r = t.cli(t.scene_file, "--out", out, "--resume")
    f = inspect(t, out)
    good = f["ok"] and f["rows"] == 4 and f["snapshots"] == [[0, 0.0], [1, 0.02], [2, 0.04]]
    return ("correct" if good and r.rc == 0 else "traceback" if r.traceback else "silent wrong"), dict(
        run=r.info(), file=f)


@case("3 non-physical", "explicit Euler, fixed dt 1e-3, phi 0.55, Gamma 1e4")
def c_euler(t):
    sc = t.file("euler.toml", toml(dict(SCENE, phi=0.55, reduced_shear_rate=1e4, integrator="euler", dt=1e-3)))
    out = os.path.join(t.work, "euler.h5")
    r = t.cli(sc, "--out", out, "--strain", "0.05")
    f = inspect(t, out)
    if r.rc == 0:
        outcome = "silent wrong"
    elif not f["ok"]:
        outcome = "data lost"
    else:
        outcome = _cli_error(r, ["overlap", "hr"]) if "overlap" in r.err else _cli_error(r, ["viscosity"])
    eta = [ln for ln in r.out.splitlines() if ln.startswith("eta ")]
    return outcome, dict(run=r.info(), file=f, eta_line=eta[0] if eta else None)


@case("3 non-physical", "jammed: phi 0.56, N 40, mu 1, automatic step (stability suite's FAIL case), 150 s limit")
def c_jam(t):
    sc = t.file("jam.toml", toml(dict(SCENE, phi=0.56, strain=0.3)))
    out = os.path.join(t.work, "jam.h5")
    a = t.cli_popen(sc, "--out", out)
    r = a.communicate_timeout(150)
    f = inspect(t, out) if os.path.exists(out) else dict(ok=False, error="no file")
    if r.rc == "timeout":
        outcome = "hang"
    elif r.rc == 0:
        outcome = "silent wrong"
    else:
        outcome = _cli_error(r, ["step collapse"]) if "collapse" in r.err else _cli_error(r, ["viscosity"])
    return outcome, dict(run=r.info(), file=f)


def _bad_strain(value, words):
    def fn(t):
        out = os.path.join(t.work, f"strain{value}.h5")
        r = t.cli(t.scene_file, "--out", out, "--strain", value)
        return _cli_error(r, words, quick=8.0), dict(run=r.info(), file_exists=os.path.exists(out))
    return fn


for _v, _w in (("0", ["--strain"]), ("-1", ["--strain"]), ("nan", ["--strain"]),
               ("0.004", ["output"])):
    case("4 command line", f"`--strain {_v}`")(_bad_strain(_v, _w))


@case("4 command line", "`--strain 0.025` (output_every 0.01)")
def c_strain_round(t):
    out = os.path.join(t.work, "round.h5")
    r = t.cli(t.scene_file, "--out", out, "--strain", "0.025")
    f = inspect(t, out)
    if r.rc != 0:
        return ("traceback" if r.traceback else "unclear error"), dict(run=r.info(), file=f)
    said = "0.03" in r.err and "multiple" in r.err
    return ("correct" if said and f["strain"] == [0.01, 0.02, 0.03] else "silent wrong"), dict(run=r.info(), file=f)


@case("4 command line", "`--out` in a missing directory")
def c_out_missing(t):
    r = t.cli(t.scene_file, "--out", os.path.join(t.work, "nodir", "x.h5"))
    return _cli_error(r, ["nodir", "does not exist"], quick=8.0), dict(run=r.info())


@case("4 command line", "`--out` is a directory")
def c_out_dir(t):
    r = t.cli(t.scene_file, "--out", t.work)
    return _cli_error(r, ["directory"], quick=8.0), dict(run=r.info())


@case("4 command line", "scene file missing")
def c_scene_missing(t):
    r = t.cli(os.path.join(t.work, "missing.toml"), "--out", os.path.join(t.work, "m.h5"))
    return _cli_error(r, ["missing.toml"], quick=8.0), dict(run=r.info())


@case("4 command line", "scene file with a UTF-8 BOM")
def c_bom(t):
    sc = t.file("bom.toml", data=b"\xef\xbb\xbf" + toml(SCENE).encode())
    out = os.path.join(t.work, "bom.h5")
    r = t.cli(sc, "--out", out, "--strain", "0.01")
    return ("correct" if r.rc == 0 else "traceback" if r.traceback else "unclear error"), dict(run=r.info())


def _api(arg, words):
    def fn(t):
        code = f"""
        import jax, jaxsusp
        jax.config.update("jax_enable_x64", True)
        jaxsusp.run({arg}, progress=False)
        """
        r = t.py(code)
        last = r.last
        if r.rc == 0:
            return "silent wrong", dict(run=r.info())
        ok = last.startswith("TypeError") and all(w in last for w in words)
        return ("clear error" if ok else "unclear error"), dict(run=r.info())
    return fn


case("5 API types", "`jaxsusp.run(dict)`")(_api(repr(SCENE), ["Scene"]))
case("5 API types", "`jaxsusp.run(\"file.toml\")`")(_api('"scene.toml"', ["Scene", "from_toml"]))


@case("6 per-contact means", "`<mu>` at Gamma 1e6, constant mu = 1 (first intervals without contacts)")
def c_mu(t):
    code = """
    import sys, json, jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    import jaxsusp
    sc = jaxsusp.Scene.from_toml(sys.argv[1]).replace(reduced_shear_rate=1e6)
    r = jaxsusp.run(sc, strain=0.04, progress=False, steady_from=0.0)
    ts = r.timeseries
    print(json.dumps(dict(mu=[None if np.isnan(x) else x for x in ts["mu_mean"]], Z=list(ts["contact_number"]),
                          eta=[float(x).hex() for x in ts["eta"]], mu_summary=r.summary["mu_mean"].mean)))
    """
    r = t.py(code, t.scene_file)
    d = json.loads(r.out.strip().splitlines()[-1])
    ok = abs(d["mu_summary"] - 1.0) < 1e-12 and all(m is None for m, z in zip(d["mu"], d["Z"]) if z == 0)
    return ("correct" if ok else "silent wrong"), d


LEGIT = """
import json, math, sys, time, warnings
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, "benchmarks")
from stability import cases
from jaxsusp.runner import SimulationError, run
from jaxsusp.scene import Scene
out = []
for name, kind, kw in cases(40):
    # "phi=0.56" (N 40) is the suite's own FAIL (jams at strain 0.17): it is expected to stop.
    t0 = time.perf_counter()
    try:
        r = run(Scene(**kw), strain=0.3, progress=False)
        res = dict(name=name, stopped=None, eta=r.summary["eta"].mean, steps=r.steps,
                   max_chunk_steps=int(r.timeseries["steps"].max()), min_gap=float(r.timeseries["min_gap_over_hr"].min()))
    except SimulationError as e:
        res = dict(name=name, stopped=f"{type(e).__name__}: {e}"[:400])
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(res), flush=True)
"""


def legit(tree):
    """The stability suite's scenes (N = 40, strain 0.3, chunks of 0.01) through run():
    none of the passing ones may be stopped by the fault checks."""
    t = Tree(os.path.abspath(tree), tempfile.gettempdir())
    r = t.py(LEGIT, timeout=1800)
    rows = [json.loads(ln) for ln in r.out.splitlines() if ln.startswith("{")]
    json.dump(rows, open(os.path.join(HERE, "results", "misuse_runs_legit.json"), "w"), indent=1)
    for row in rows:
        print(row)
    if r.rc != 0:
        print(r.err[-3000:])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tree", default=ROOT)
    ap.add_argument("--label", default="after")
    ap.add_argument("--only", nargs="*", help="substrings of case names")
    ap.add_argument("--table", action="store_true", help="print the before/after table from the json files")
    ap.add_argument("--legit", action="store_true", help="the stability suite's scenes through run() (no false alarms)")
    args = ap.parse_args()
    if args.table:
        return table()
    if args.legit:
        return legit(args.tree)
    res = []
    with tempfile.TemporaryDirectory() as work:
        t = Tree(os.path.abspath(args.tree), work)
        t.scene_file = t.file("scene.toml", toml(SCENE))
        for group, name, fn in CASES:
            if args.only and not any(s in name for s in args.only):
                continue
            t0 = time.perf_counter()
            try:
                outcome, detail = fn(t)
            except Exception as e:  # the harness itself
                outcome, detail = "harness error", dict(error=repr(e))
            print(f"[{args.label}] {group} | {name}: {outcome} ({time.perf_counter() - t0:.0f} s)", flush=True)
            res.append(dict(group=group, name=name, outcome=outcome, detail=detail))
    path = os.path.join(HERE, "results", f"misuse_runs_{args.label}.json")
    old = json.load(open(path)) if args.only and os.path.exists(path) else []
    keep = [r for r in old if r["name"] not in {x["name"] for x in res}]
    json.dump(dict_sorted(keep + res), open(path, "w"), indent=1, default=str)


def dict_sorted(rows):
    order = {name: i for i, (_, name, _) in enumerate(CASES)}
    return sorted(rows, key=lambda r: order.get(r["name"], 1e9))


def table():
    load = lambda lab: {r["name"]: r for r in json.load(open(os.path.join(HERE, "results", f"misuse_runs_{lab}.json")))}  # noqa: E731
    before, after = load("before"), load("after")
    lines = ["| group | bad input / fault | before | after |", "|---|---|---|---|"]
    for group, name, _ in CASES:
        b, a = before.get(name, {}).get("outcome", "-"), after.get(name, {}).get("outcome", "-")
        lines.append(f"| {group} | {name} | {b} | {a} |")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
