"""Misuse and faults of run files, runs and ``jaxsusp run``: bad inputs get one clear
error naming the problem, faults stop the run with what was written kept, and a run
file has one writer at a time (benchmarks/results/misuse_runs.md lists every case,
before and after)."""
import math
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import jaxsusp
from jaxsusp import runfile
from jaxsusp import runner as _runner
from jaxsusp.cli import run_main
from jaxsusp.runner import COLUMNS, NonPhysicalStateError, StepCollapseError, run
from jaxsusp.scene import Scene

ROOT = os.path.join(os.path.dirname(__file__), "..")

# Tiny scene: 40 spheres, chunks of 0.01, a checkpoint every chunk.
BASE = dict(phi=0.50, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0, strain=0.04,
            output_every=0.01, checkpoint_every=0.02, snapshot_every=0.02)


@pytest.fixture(scope="module")
def scene():
    return Scene(**BASE)


@pytest.fixture(scope="module")
def sim(scene):
    # The Simulation run() itself builds (its step cap per chunk): run() hits this compilation.
    return _runner.runner_simulation(scene)


@pytest.fixture(scope="module")
def reference(scene, sim, tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    return run(scene, out=path, progress=False, simulation=sim)


@pytest.fixture(scope="module")
def scene_toml(scene, tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "tiny.toml"
    path.write_text(scene.to_toml_string())
    return str(path)


def _fake_run_file(path, scene, n_rows=14, checkpoint_at=10):
    """A run file without any simulation: rows, snapshot 0 and a checkpoint at row ``checkpoint_at``."""
    with runfile.create_run(path, scene, columns=COLUMNS) as f:
        f.write_snapshot(np.zeros((2, 3)), np.ones(2), 0.0)
        for i in range(n_rows):
            f.append_row({c: float(i) for c in COLUMNS})
            if i + 1 == checkpoint_at:
                f.write_checkpoint({"x": np.zeros(3)}, {"chunk": checkpoint_at})


def _cli(argv, capsys):
    t0 = time.perf_counter()
    rc = run_main(argv)
    err = capsys.readouterr().err
    return rc, err, time.perf_counter() - t0


# ------------------------------------------------------------------ 1. one writer at a time
def test_second_writer_refused_while_lock_held(scene, scene_toml, tmp_path, capsys):
    out = tmp_path / "busy.h5"
    _fake_run_file(out, scene)
    before = out.read_bytes()
    lock = runfile.RunLock(out)
    try:
        assert os.path.exists(str(out) + ".lock")
        for kw in (dict(overwrite=True), dict(resume=True)):
            with pytest.raises(runfile.RunFileBusyError, match="another process"):
                run(scene, out=out, progress=False, **kw)
        with pytest.raises(runfile.RunFileBusyError, match="busy2.h5"):
            _hold_and_try(tmp_path / "busy2.h5", scene)
        for extra in (["--overwrite"], ["--resume"]):
            rc, err, _ = _cli([scene_toml, "--out", str(out), "--no-progress", *extra], capsys)
            assert rc == 2 and "another process" in err and str(out) in err and "Traceback" not in err
    finally:
        lock.release()
    assert out.read_bytes() == before  # untouched
    with runfile.RunFile.open(out) as f:
        assert f.n_rows == 14


def _hold_and_try(path, scene):
    """A new run (no file yet) while another holds the lock of ``path``."""
    lock = runfile.RunLock(path)
    try:
        run(scene, out=path, progress=False)
    finally:
        lock.release()


_WRITER = r"""
import sys, time, os
import jax
jax.config.update("jax_enable_x64", True)
from jaxsusp import runfile
from jaxsusp.runner import run
from jaxsusp.scene import Scene
out, marker, scene_toml = sys.argv[1:4]
original = runfile.RunFile.write_checkpoint
calls = {"n": 0}
def slow_checkpoint(self, arrays, attrs=None, hook=None):
    calls["n"] += 1
    def stall(name):
        # Third checkpoint (strain 0.02 after the strain-0 and the 0.01 ones), mid-write.
        if calls["n"] == 3 and name == "y":
            open(marker, "w").write("x")
            time.sleep(120)
    return original(self, arrays, attrs, hook=stall)
runfile.RunFile.write_checkpoint = slow_checkpoint
run(Scene.from_toml(scene_toml), out=out, progress=False)
"""


def test_overwrite_during_run_and_kill_during_checkpoint(scene, sim, reference, tmp_path, capsys):
    """A writer subprocess (checkpoint every chunk) stalls inside its third checkpoint:
    an overwrite and a resume from here are refused; SIGKILL there leaves a readable
    file with every row of its last complete checkpoint; resume then finishes it as
    the uninterrupted run."""
    sc = scene.replace(checkpoint_every=0.01)
    toml = tmp_path / "ck.toml"
    toml.write_text(sc.to_toml_string())
    out, marker = tmp_path / "killed.h5", tmp_path / "marker"
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAXSUSP_COMPILATION_CACHE="0")
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(out), str(marker), str(toml)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 240
        while not marker.exists():
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.time() < deadline, "writer never reached its checkpoint"
            time.sleep(0.2)
        rc, err, wall = _cli([str(toml), "--out", str(out), "--overwrite", "--no-progress"], capsys)
        assert rc == 2 and "another process" in err and str(out) in err
        assert wall < 10  # refused before the start-up
        with pytest.raises(runfile.RunFileBusyError):
            run(sc, out=out, resume=True, progress=False, simulation=sim)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    with runfile.RunFile.open(out) as f:  # readable
        ck = f.read_checkpoint()
        assert ck is not None and ck.attrs["chunk"] == 1
        n = int(ck.attrs["n_timeseries_rows"])
        assert f.n_rows >= n == 1
        ts = f.read_timeseries()
        np.testing.assert_array_equal(ts["eta"][:n], reference.timeseries["eta"][:n])
    resumed = run(sc, out=out, resume=True, progress=False, simulation=sim)
    np.testing.assert_array_equal(resumed.timeseries["eta"], reference.timeseries["eta"])
    with runfile.RunFile.open(out) as f:
        assert f.n_rows == 4 and f.snapshot_indices() == [0, 1, 2]


def test_overwrite_keeps_old_file_until_first_checkpoint(scene, sim, reference, tmp_path, monkeypatch):
    out = tmp_path / "old.h5"
    _fake_run_file(out, scene)
    before = out.read_bytes()
    original = runfile.RunFile.append_row

    def dying(self, row):
        raise KeyboardInterrupt("killed in the first chunk")

    monkeypatch.setattr(runfile.RunFile, "append_row", dying)
    with pytest.raises(KeyboardInterrupt):
        run(scene, out=out, overwrite=True, progress=False, simulation=sim)
    monkeypatch.setattr(runfile.RunFile, "append_row", original)
    assert out.read_bytes() == before  # never truncated
    assert [p for p in os.listdir(tmp_path) if ".tmp-" in p] == []
    r = run(scene, out=out, overwrite=True, progress=False, simulation=sim)
    np.testing.assert_array_equal(r.timeseries["eta"], reference.timeseries["eta"])
    with runfile.RunFile.open(out) as f:
        assert f.n_rows == 4


# ------------------------------------------------------------------ 2. resume
def test_resume_with_other_scene_names_fields_and_keeps_file(scene, tmp_path, capsys):
    out = tmp_path / "other.h5"
    _fake_run_file(out, scene)
    before = out.read_bytes()
    with pytest.raises(ValueError, match=r"phi: 0\.5 in the file, 0\.45 given") as exc:
        run(scene.replace(phi=0.45, seed=3), out=out, resume=True, progress=False)
    assert "seed: 0 in the file, 3 given" in str(exc.value)
    assert out.read_bytes() == before
    with runfile.RunFile.open(out) as f:
        assert f.n_rows == 14
    other = tmp_path / "other.toml"
    other.write_text(scene.replace(phi=0.45).to_toml_string())
    rc, err, _ = _cli([str(other), "--out", str(out), "--resume", "--no-progress"], capsys)
    assert rc == 2 and "phi: 0.5 in the file, 0.45 given" in err
    assert out.read_bytes() == before


def test_resume_of_run_killed_before_first_checkpoint(scene, sim, reference, tmp_path, monkeypatch):
    path = tmp_path / "early.h5"
    original = runfile.RunFile.append_row

    def dying(self, row):
        raise KeyboardInterrupt("killed in the first chunk")

    monkeypatch.setattr(runfile.RunFile, "append_row", dying)
    with pytest.raises(KeyboardInterrupt):
        run(scene, out=path, progress=False, simulation=sim)
    monkeypatch.setattr(runfile.RunFile, "append_row", original)
    resumed = run(scene, out=path, resume=True, progress=False, simulation=sim)
    np.testing.assert_array_equal(resumed.timeseries["eta"], reference.timeseries["eta"])
    with runfile.RunFile.open(path) as a, runfile.RunFile.open(reference.path) as b:
        assert a.snapshot_indices() == b.snapshot_indices() == [0, 1, 2]
        for i in a.snapshot_indices():
            sa, sb = a.read_snapshot(i), b.read_snapshot(i)
            assert sa["strain"] == sb["strain"]
            np.testing.assert_array_equal(sa["positions"], sb["positions"])
        assert a.read_snapshot(0)["strain"] == 0.0


# ------------------------------------------------------------------ 3. non-physical states
def test_overlap_past_the_wall_stops_the_run(tmp_path):
    """Euler with a fixed dt far above the contact stiffness bound: overlaps of hundreds of hr."""
    sc = Scene(phi=0.55, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1e4, integrator="euler", dt=1e-3,
               output_every=0.01, checkpoint_every=0.01, snapshot_every=0.01)
    out = tmp_path / "blowup.h5"
    with pytest.raises(NonPhysicalStateError, match="overlap|viscosity") as exc:
        run(sc, strain=0.05, out=out, progress=False)
    assert str(out) in str(exc.value) and "dt" in str(exc.value)
    with runfile.RunFile.open(out) as f:
        ck = f.read_checkpoint()
        assert ck is not None
        ts = f.read_timeseries()
        assert f.n_rows == int(ck.attrs["n_timeseries_rows"]) >= 1
        assert np.all(ts["min_gap_over_hr"] > _runner.MIN_GAP_OVER_HR)
        assert np.all((ts["eta"] > 0) & (ts["eta"] < _runner.MAX_ETA))


def test_absurd_viscosity_stops_the_run(scene, sim, tmp_path, monkeypatch):
    monkeypatch.setattr(_runner, "MAX_ETA", 1.0)  # every eta of the scene is 'absurd' now
    out = tmp_path / "absurd.h5"
    with pytest.raises(NonPhysicalStateError, match="absurd"):
        run(scene, out=out, progress=False, simulation=sim)
    with runfile.RunFile.open(out) as f:
        assert f.n_rows == 0 and f.read_checkpoint().attrs["chunk"] == 0 and f.snapshot_indices() == [0]


def test_step_collapse_is_an_error(scene, sim, tmp_path, monkeypatch):
    """A chunk that its step cap does not cover (as a jammed packing does: the loop of
    jaxsusp.chunk stops at max_steps short of the chunk's strain) stops the run."""
    real = _runner._nb.advance_until

    def capped(simulation, state, params, strain_end, **kw):  # what the capped loop returns
        return real(simulation, state, params, float(state.strain) + 0.3 * (strain_end - float(state.strain)), **kw)

    monkeypatch.setattr(_runner._nb, "advance_until", capped)
    out = tmp_path / "collapse.h5"
    with pytest.raises(StepCollapseError, match="step collapse") as exc:
        run(scene, out=out, progress=False, simulation=sim)
    assert "lower phi" in str(exc.value)
    with runfile.RunFile.open(out) as f:
        assert f.n_rows == 0 and f.read_checkpoint() is not None


def test_stress_control_is_not_flagged():
    """Stress control steps in time: its chunks end a little past their strain (not a collapse)."""
    kw = dict(BASE, control="stress", reduced_stress=1.0)
    kw.pop("reduced_shear_rate")
    r = run(Scene(**kw), strain=0.03, progress=False)
    assert len(r.timeseries["strain"]) == 3 and np.all(r.timeseries["strain"] > np.array([0.01, 0.02, 0.03]) - 1e-9)


def test_runner_caps_steps_per_chunk(scene):
    assert _runner._chunk_step_cap(scene, 0.01) == 5000
    assert _runner._chunk_step_cap(scene.replace(integrator="euler", dt=1e-4), 0.01) is None


@pytest.mark.parametrize("option, value, text", [
    ("preconditioner", "twolevel", "preconditioner = 'twolevel' is not one of"),
    ("coarse_cells", 0, "coarse_cells = 0 must be an integer in 1..8"),
    ("coarse_cells", 2.0, "coarse_cells = 2.0 must be an integer"),
    ("coarse_motions", 4, "coarse_motions = 4 must be 6"),
    ("fcm_precision", "half", "fcm_precision = 'half' is not one of"),
    ("nonsymmetric_solver", "cg", "nonsymmetric_solver = 'cg' is not one of"),
    ("cluster_rounds", 9, "cluster_rounds = 9 must be an integer in 1..4"),
])
def test_unknown_solver_option_is_refused_not_replaced(option, value, text):
    """A misspelt preconditioner or solver is an error naming it, not a silent
    block-Jacobi CG (these checks sat unreachable after a return until 2026-12-24)."""
    from jaxsusp.simulate import make_simulation
    scene = Scene(phi=0.3, n_particles=20, mu=("constant", 0.5), reduced_shear_rate=1.0)
    with pytest.raises(ValueError, match=re.escape(text)):
        make_simulation(scene, **{option: value})


# ------------------------------------------------------------------ 4. command line
@pytest.mark.parametrize("strain, text", [("0", "positive"), ("-1", "positive"), ("nan", "positive"),
                                          ("0.004", "less than one output interval")])
def test_cli_bad_strain(scene_toml, tmp_path, capsys, strain, text):
    out = tmp_path / "s.h5"
    rc, err, wall = _cli([scene_toml, "--out", str(out), "--strain", strain, "--no-progress"], capsys)
    assert rc == 2 and text in err and "--strain" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and wall < 5 and not out.exists()


@pytest.mark.parametrize("tol, text", [("0", "must lie in (0, 1)"), ("nan", "must be finite"), ("3", "must lie in (0, 1)")])
def test_cli_bad_step_tol(scene_toml, tmp_path, capsys, tol, text):
    out = tmp_path / "t.h5"
    rc, err, wall = _cli([scene_toml, "--out", str(out), "--step-tol", tol, "--no-progress"], capsys)
    assert rc == 2 and text in err and "--step-tol" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and wall < 5 and not out.exists()


def test_cli_bad_paths(scene_toml, tmp_path, capsys):
    cases = [
        ([str(tmp_path / "missing.toml"), "--out", str(tmp_path / "a.h5")], "does not exist"),
        ([scene_toml, "--out", str(tmp_path / "nodir" / "a.h5")], "does not exist"),
        ([scene_toml, "--out", str(tmp_path)], "is a directory"),
        ([scene_toml, "--out", str(tmp_path / "b.h5"), "--resume"], "does not exist"),
    ]
    for argv, text in cases:
        rc, err, wall = _cli(argv + ["--no-progress"], capsys)
        assert rc == 2 and text in err and "Traceback" not in err, (argv, err)
        assert len(err.strip().splitlines()) == 1 and wall < 5


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes everywhere")
def test_cli_unwritable_dir(scene_toml, tmp_path, capsys):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    try:
        rc, err, _ = _cli([scene_toml, "--out", str(d / "a.h5"), "--no-progress"], capsys)
        assert rc == 2 and "not writable" in err
    finally:
        d.chmod(0o700)


def test_cli_strain_not_a_multiple_is_rounded_up(scene, tmp_path, capsys):
    toml = tmp_path / "bom.toml"
    toml.write_bytes(b"\xef\xbb\xbf" + scene.to_toml_string().encode())  # with a UTF-8 BOM
    out = tmp_path / "r.h5"
    rc = run_main([str(toml), "--out", str(out), "--strain", "0.025", "--no-progress"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "not a multiple of output_every 0.01: running to strain 0.03" in cap.err
    assert "run file" in cap.out
    with runfile.RunFile.open(out) as f:
        np.testing.assert_allclose(f.read_timeseries()["strain"], [0.01, 0.02, 0.03], atol=1e-12)


def test_api_strain_checks(scene):
    with pytest.raises(ValueError, match="less than one output interval"):
        run(scene, strain=0.004, progress=False)
    with pytest.raises(ValueError, match="positive finite"):
        run(scene, strain=math.nan, progress=False)


def test_scene_toml_with_bom(scene, tmp_path):
    text = scene.to_toml_string()
    assert Scene.from_toml_string("\ufeff" + text) == scene
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert Scene.from_toml(path) == scene


# ------------------------------------------------------------------ 5. API types
@pytest.mark.parametrize("bad", [dict(BASE), "scene.toml", None])
def test_run_rejects_non_scene(bad):
    with pytest.raises(TypeError, match=r"jaxsusp\.Scene") as exc:
        jaxsusp.run(bad, progress=False)
    if isinstance(bad, str):
        assert "Scene.from_toml" in str(exc.value)


# ------------------------------------------------------------------ 6. per-contact means
def test_summary_skips_intervals_without_contacts():
    ts = {c: np.ones(6) for c in COLUMNS}
    ts["strain"] = 0.01 * np.arange(1, 7)
    ts["mu_mean"] = np.array([np.nan, np.nan, 1.0, 1.0, 1.0, 1.0])
    s = _runner._summarise(ts, 0.0)
    assert s["mu_mean"].mean == 1.0 and s["mu_mean"].n == 4
    assert s["eta"].mean == 1.0 and s["eta"].n == 6
    ts["frac_plastic"] = np.full(6, np.nan)
    assert math.isnan(_runner._summarise(ts, 0.0)["frac_plastic"].mean)


def test_mu_mean_without_contacts_is_nan(tmp_path):
    """Gamma 1e6, constant mu = 1: the first intervals have no contact at all; their
    per-contact means are NaN in the result and in the run file, not zeros."""
    from jaxsusp.runfile import RunFile

    sc = Scene(**dict(BASE, reduced_shear_rate=1e6))  # same structure: the compiled program is reused
    r = run(sc, strain=0.04, progress=False, steady_from=0.0, out=tmp_path / "g.h5")
    ts = r.timeseries
    none = ts["contact_number"] == 0
    assert none.any() and (~none).any()
    with RunFile.open(tmp_path / "g.h5") as f:
        stored = f.read_timeseries()
    for key in ("mu_mean", "frac_plastic", "sliding_fraction"):
        assert np.all(np.isnan(ts[key][none])) and np.all(np.isfinite(ts[key][~none]))
        np.testing.assert_array_equal(stored[key], ts[key])
    assert r.summary["mu_mean"].mean == pytest.approx(1.0)
    assert np.all(np.isfinite(ts["eta"]))
