"""Persistent compilation cache (jaxsusp.compilation_cache): where it points, that the
environment switch and ``jaxsusp run --no-compilation-cache`` really turn it off, and that a
second process reading the cache gives bit-identical results."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxsusp import runfile

ROOT = os.path.join(os.path.dirname(__file__), "..")
EXAMPLE = os.path.join(ROOT, "examples", "small_rate.toml")

# The CLI path up to the run, with jaxsusp.runner.run replaced by a probe that
# reports jax.config (after calling enable() as jaxsusp.run does) and stops.
_PROBE = r"""
import json, sys
import jax
import jaxsusp.runner
from jaxsusp import cli, compilation_cache

class Stop(Exception):
    pass

def probe(*args, **kwargs):
    compilation_cache.enable()  # what jaxsusp.run calls: must not undo the CLI's switch
    print("PROBE " + json.dumps({"enabled": compilation_cache.enabled(),
                                  "dir": jax.config.values["jax_compilation_cache_dir"],
                                  "min_time": jax.config.values["jax_persistent_cache_min_compile_time_secs"]}))
    raise Stop

jaxsusp.runner.run = probe
try:
    cli.run_main(sys.argv[1:])
except Stop:
    pass
"""


def _env(tmp_path, **extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXSUSP_CACHE_DIR=str(tmp_path / "cache"))
    env.pop("JAXSUSP_COMPILATION_CACHE", None)
    env.update(extra)
    return env


def _python(code, args, env, timeout=300):
    proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env,
                          timeout=timeout, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return proc.stdout


def _probe(tmp_path, flags=(), **env):
    out = _python(_PROBE, [EXAMPLE, "--out", str(tmp_path / "x.h5"), "--no-progress", *flags], _env(tmp_path, **env))
    line = [ln for ln in out.splitlines() if ln.startswith("PROBE ")]
    assert line, out
    return json.loads(line[0][6:])


def test_cli_enables_the_cache_in_jaxsusp_cache_dir(tmp_path):
    got = _probe(tmp_path)
    assert got["enabled"] and got["dir"] == str(tmp_path / "cache") and got["min_time"] == 0.0
    assert (tmp_path / "cache").is_dir()


@pytest.mark.parametrize("value", ["0", "off", "OFF"])
def test_environment_switches_it_off(tmp_path, value):
    got = _probe(tmp_path, JAXSUSP_COMPILATION_CACHE=value)
    assert not got["enabled"] and got["dir"] is None
    assert not (tmp_path / "cache").exists()


def test_flag_switches_it_off(tmp_path):
    got = _probe(tmp_path, flags=["--no-compilation-cache"])
    assert not got["enabled"] and got["dir"] is None
    assert not (tmp_path / "cache").exists()


def test_enable_disable_in_process(tmp_path, monkeypatch):
    import jax

    from jaxsusp import compilation_cache as cc

    monkeypatch.delenv(cc.ENV_SWITCH, raising=False)
    before = {k: jax.config.values[k] for k in ("jax_enable_compilation_cache", "jax_compilation_cache_dir",
                                                 "jax_persistent_cache_min_compile_time_secs")}
    try:
        assert cc.enable(tmp_path / "c") == str(tmp_path / "c") and cc.enabled()
        cc.disable()
        assert not cc.enabled() and cc.enable(tmp_path / "c") is None and not cc.enabled()
        assert cc.enable(tmp_path / "c", force=True) == str(tmp_path / "c") and cc.enabled()
        monkeypatch.setenv(cc.ENV_SWITCH, "off")
        assert cc.switched_off_by_env()
        cc.disable()
        assert cc.enable(tmp_path / "c") is None
    finally:
        cc._disabled = False
        for k, v in before.items():
            jax.config.update(k, v)
        from jax.experimental.compilation_cache import compilation_cache

        compilation_cache.reset_cache()


_RUN = r"""
import sys
from jax._src import monitoring
from jaxsusp import cli

hits = []
monitoring.register_event_listener(
    lambda event, **kw: hits.append(event) if event == "/jax/compilation_cache/cache_hits" else None)
rc = cli.run_main(sys.argv[1:])
print("HITS", len(hits))
sys.exit(rc)
"""

_TINY = """phi = 0.35
n_particles = 30
mu = ["constant", 1.0]
reduced_shear_rate = 1.0
strain = 0.02
output_every = 0.01
checkpoint_every = 0.02
snapshot_every = 0.02
seed = 3
"""


def test_second_process_hits_the_cache_and_gives_identical_results(tmp_path):
    scene = tmp_path / "tiny.toml"
    scene.write_text(_TINY)
    env = _env(tmp_path)
    series, hits = [], []
    for name in ("cold", "warm"):
        out = _python(_RUN, [str(scene), "--out", str(tmp_path / f"{name}.h5"), "--no-progress"], env, timeout=600)
        hits.append(int(out.rsplit("HITS", 1)[1].split()[0]))
        with runfile.RunFile.open(tmp_path / f"{name}.h5") as f:
            series.append(f.read_timeseries())
    assert os.listdir(tmp_path / "cache")  # the first process wrote entries
    assert hits[0] == 0 and hits[1] > 0
    cold, warm = series
    assert set(cold) == set(warm) and len(cold["strain"]) == 2
    for key in cold:
        if key != "wall_s":
            assert np.array_equal(cold[key], warm[key], equal_nan=True), key
