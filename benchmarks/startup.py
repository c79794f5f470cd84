"""Start-up cost of a run: where the time goes before the first step, before and after the cuts.

Each measurement is a fresh Python process (so imports and compilations are
cold) that goes through what ``jaxsusp run`` does before its first chunk:

  import_jax        import jax, float64 on
  import_jaxsusp    import jaxsusp.cli, jaxsusp.runner, jaxsusp.scene (the run path)
  scene             the scene: Scene.from_toml (example) or Scene(...) (reference)
  packing           random_packing (jaxsusp.packing)
  make_simulation   make_simulation(scene)
  init              sim.init (neighbour-list allocation), blocked
  first_advance     the first sim.advance, to strain 1e-4 (compilation + ~1 step), blocked

Variants, all on the same code in the same invocation:

  before      jax_md imported whole (as before jaxsusp._jax_md), no compilation cache
  cold_cache  jax-md loaded on demand, compilation cache on, empty cache directory
  warm_cache  the same, second process on the cache the cold one wrote (a repeated run)

Scenes: examples/small_rate.toml (N = 80, phi = 0.40) and the LF-DEM reference
scene of forward_lfdem_scene.py (N = 200, phi = 0.45, constant mu = 1, Gamma = 1).
Positions after packing and the state after the first advance are compared
bit for bit between variants (np.array_equal). The slowest top-level imports
(python -X importtime, cumulative) are listed per variant.

Usage: python benchmarks/startup.py [--repeats 2] [--scenes small_rate,reference]
Writes results/startup.{json,md}.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
PHASES = ("import_jax", "import_jaxsusp", "scene", "packing", "make_simulation", "init", "first_advance")
VARIANTS = ("before", "cold_cache", "warm_cache")


def _child(scene_name: str, variant: str, cache_dir: str, dump: str) -> None:
    """One measured start-up (runs in its own process); prints a JSON line."""
    t = {}
    t0 = time.perf_counter()
    import jax

    jax.config.update("jax_enable_x64", True)
    t["import_jax"] = time.perf_counter() - t0

    hits = {"hits": 0, "requests": 0}
    from jax._src import monitoring

    def _listen(event, **_):
        if event == "/jax/compilation_cache/cache_hits":
            hits["hits"] += 1
        elif event == "/jax/compilation_cache/compile_requests_use_cache":
            hits["requests"] += 1

    monitoring.register_event_listener(_listen)

    t0 = time.perf_counter()
    if variant == "before":
        import jax_md  # noqa: F401  the whole package, as ``from jax_md import partition`` did
    import jaxsusp.cli  # noqa: F401
    from jaxsusp import compilation_cache
    if variant == "before":
        compilation_cache.disable()
    else:
        compilation_cache.enable(cache_dir)
    import jaxsusp.runner  # noqa: F401
    from jaxsusp.packing import random_packing
    from jaxsusp.scene import Scene
    from jaxsusp.simulate import make_simulation
    t["import_jaxsusp"] = time.perf_counter() - t0

    import numpy as np

    t0 = time.perf_counter()
    if scene_name == "small_rate":
        scene = Scene.from_toml(os.path.join(ROOT, "examples", "small_rate.toml"))
    else:
        scene = Scene(phi=0.45, n_particles=200, mu=("constant", 1.0), reduced_shear_rate=1.0)
    t["scene"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    x, _ = random_packing(scene)
    t["packing"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    sim = make_simulation(scene)
    t["make_simulation"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    st = jax.block_until_ready(sim.init(x / scene.box_length))
    t["init"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    st, cs = sim.advance(st, sim.params, 1e-4)
    jax.block_until_ready(st)
    t["first_advance"] = time.perf_counter() - t0

    np.savez(dump, positions=x, u=np.asarray(st.u), strain=np.asarray(st.strain),
             eta=np.asarray(cs.mean["eta"]), steps=np.asarray(cs.steps))
    print("STARTUP " + json.dumps({"phases": t, "cache_hits": hits["hits"],
                                   "cache_requests": hits["requests"], "cache_on": compilation_cache.enabled()}))


def _top_imports(stderr: str, n: int = 6) -> list[tuple[str, float]]:
    """Slowest top-level imports (cumulative seconds) from python -X importtime output."""
    rows = []
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line:
            continue
        _, cum, name = line[len("import time:"):].split("|")
        if name.startswith("  ") or not cum.strip().isdigit():
            continue  # nested import: counted in its importer
        rows.append((name.strip(), int(cum) * 1e-6))
    return sorted(rows, key=lambda r: -r[1])[:n]


def _measure(scene_name, variant, cache_dir, dump):
    env = dict(os.environ, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    env.pop("JAXSUSP_COMPILATION_CACHE", None)
    env["PYTHONPATH"] = os.pathsep.join([ROOT, HERE, env.get("PYTHONPATH", "")])
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-X", "importtime", os.path.abspath(__file__), "--child", scene_name,
                           variant, cache_dir, dump], capture_output=True, text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("STARTUP ")]
    if proc.returncode or not line:
        raise RuntimeError(f"{scene_name}/{variant} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    out = json.loads(line[0][len("STARTUP "):])
    out["process_wall"] = wall
    out["top_imports"] = _top_imports(proc.stderr)
    return out


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        _child(*sys.argv[2:6])
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--scenes", default="small_rate,reference")
    args = ap.parse_args()
    import numpy as np

    from _common import write

    results = {}
    identical = {}
    with tempfile.TemporaryDirectory(prefix="jaxsusp-startup-") as tmp:
        for scene_name in args.scenes.split(","):
            runs = {v: [] for v in VARIANTS}
            for r in range(args.repeats):
                cache_dir = os.path.join(tmp, f"cache-{scene_name}-{r}")  # empty for cold_cache
                for v in VARIANTS:
                    dump = os.path.join(tmp, f"{scene_name}-{v}-{r}.npz")
                    res = _measure(scene_name, v, cache_dir, dump)
                    res["dump"] = dump
                    runs[v].append(res)
                    print(f"{scene_name:11s} {v:11s} repeat {r}: total {sum(res['phases'].values()):6.1f} s "
                          f"(process {res['process_wall']:.1f} s), cache hits {res['cache_hits']}", flush=True)
            ref = np.load(runs["before"][0]["dump"])
            same = {}
            for v in VARIANTS:
                for res in runs[v]:
                    d = np.load(res["dump"])
                    for k in ref.files:
                        same.setdefault(k, True)
                        same[k] &= bool(np.array_equal(ref[k], d[k]))
                    del res["dump"]
            identical[scene_name] = same
            results[scene_name] = runs

    def med(xs):
        return statistics.median(xs)

    lines = []
    for scene_name, runs in results.items():
        lines.append(f"\n### {scene_name}: seconds, median of {args.repeats} fresh processes (min-max)\n")
        lines.append("| phase | " + " | ".join(VARIANTS) + " |")
        lines.append("|---|" + "---|" * len(VARIANTS))
        for ph in PHASES + ("total", "process_wall"):
            cells = []
            for v in VARIANTS:
                if ph == "total":
                    xs = [sum(r["phases"].values()) for r in runs[v]]
                elif ph == "process_wall":
                    xs = [r["process_wall"] for r in runs[v]]
                else:
                    xs = [r["phases"][ph] for r in runs[v]]
                cells.append(f"{med(xs):.2f} ({min(xs):.2f}-{max(xs):.2f})")
            lines.append(f"| {ph} | " + " | ".join(cells) + " |")
        hits = [f"{v}: {runs[v][0]['cache_hits']}/{runs[v][0]['cache_requests']}" for v in VARIANTS]
        lines.append(f"\npersistent-cache hits / compile requests (repeat 0): {', '.join(hits)}")
        lines.append("bit-identical to `before` (np.array_equal): "
                     + ", ".join(f"{k} {'yes' if ok else 'NO'}" for k, ok in identical[scene_name].items()))
        for v in VARIANTS:
            top = ", ".join(f"{n} {s:.2f}" for n, s in runs[v][0]["top_imports"])
            lines.append(f"slowest top-level imports, {v} (s, cumulative): {top}")
    table = "\n".join(lines)
    write("startup", {"repeats": args.repeats, "phases": PHASES, "variants": VARIANTS,
                      "results": results, "bit_identical": identical}, table)


if __name__ == "__main__":
    main()
