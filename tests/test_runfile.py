"""Tests of jaxsusp.runfile: round trips, atomic checkpoints, resume truncation, no clobbering."""
import os
import subprocess
import sys
import textwrap

import h5py
import jax
import numpy as np
import pytest

from jaxsusp.runfile import RunFile, create_run, open_for_resume
from jaxsusp.scene import Scene
from jaxsusp.stats import block_average

SCENE = Scene(phi=0.4, n_particles=60, mu=("brizmer", 0.27, 0.35), reduced_shear_rate=0.5)


def state_arrays(step):
    rng = np.random.default_rng(step)
    return {"positions": rng.uniform(size=(60, 3)), "tangential_y": rng.normal(size=(90, 3)),
            "key": np.array([step, 7], dtype=np.uint32), "pairs": np.arange(180).reshape(2, 90)}


def test_round_trip_of_all_pieces(tmp_path):
    path = tmp_path / "run.h5"
    with create_run(path, SCENE, columns=["strain", "eta_s", "n_contacts"]) as run:
        assert run.columns == ("strain", "eta_s", "n_contacts") and run.n_rows == 0
        run.append_row({"strain": 0.0, "eta_s": 3.5, "n_contacts": 12})
        run.append_rows({"strain": [0.01, 0.02], "eta_s": np.array([3.6, 3.7]), "n_contacts": [13, 11]})
        idx = run.write_snapshot(np.ones((60, 3)), SCENE.radii(), 0.02, velocities=np.zeros((60, 6)))
        assert idx == 0 and run.write_snapshot(np.zeros((60, 3)), SCENE.radii(), 0.5) == 1
        run.write_checkpoint(state_arrays(3), {"strain": 0.02, "step": 3, "integrator": "euler"})
        series = np.random.default_rng(0).normal(size=256)
        run.write_summary({"eta_s": (3.6, 0.05), "mu_mean": 0.8, "n1": block_average(series)})

    with RunFile.open(path) as run:
        assert run.scene == SCENE
        assert run.jaxsusp_version and run.created.endswith("+00:00")
        ts = run.read_timeseries()
        np.testing.assert_array_equal(ts["strain"], [0.0, 0.01, 0.02])
        np.testing.assert_array_equal(ts["n_contacts"], [12.0, 13.0, 11.0])
        assert run.snapshot_indices() == [0, 1]
        snap = run.read_snapshot(0)
        np.testing.assert_array_equal(snap["positions"], np.ones((60, 3)))
        np.testing.assert_array_equal(snap["radii"], SCENE.radii())
        assert snap["strain"] == 0.02 and snap["velocities"].shape == (60, 6)
        assert "snapshots/000001" in run.h5
        ck = run.read_checkpoint()
        for name, arr in state_arrays(3).items():
            np.testing.assert_array_equal(ck.arrays[name], arr)
            assert ck.arrays[name].dtype == arr.dtype
        assert ck.attrs["strain"] == 0.02 and ck.attrs["step"] == 3 and ck.attrs["integrator"] == "euler"
        assert ck.attrs["n_timeseries_rows"] == 3 and ck.attrs["next_snapshot"] == 2
        summary = run.read_summary()
        assert summary["eta_s"] == 3.6 and summary["eta_s_err"] == 0.05
        assert summary["mu_mean"] == 0.8 and "mu_mean_err" not in summary
        assert summary["n1_err"] == pytest.approx(block_average(series).stderr, rel=1e-15)


def test_first_row_defines_columns_and_rows_must_match(tmp_path):
    with create_run(tmp_path / "run.h5", SCENE) as run:
        run.append_row({"strain": 0.0, "sigma12": 1.0})
        assert run.columns == ("strain", "sigma12")
        with pytest.raises(ValueError, match=r"missing \['sigma12'\], unknown \['s12'\]"):
            run.append_row({"strain": 0.1, "s12": 1.0})
        with pytest.raises(ValueError, match="different lengths"):
            run.append_rows({"strain": [0.1, 0.2], "sigma12": [1.0]})
        assert run.n_rows == 1


def test_refuses_to_clobber(tmp_path):
    path = tmp_path / "run.h5"
    create_run(path, SCENE).close()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        create_run(path, SCENE)
    with RunFile.open(path, "r+") as run:
        run.append_row({"x": 1.0})
    with create_run(path, SCENE.replace(phi=0.45), overwrite=True) as run:
        assert run.n_rows == 0 and run.scene.phi == 0.45


def test_rejects_foreign_files_and_bad_arrays(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as h5:
        h5["x"] = 1.0
    with pytest.raises(ValueError, match="not a jaxsusp run file"):
        RunFile.open(path)
    with create_run(tmp_path / "run.h5", SCENE) as run:
        with pytest.raises(ValueError, match="key_data"):
            run.write_checkpoint({"key": jax.random.key(0)})
        with pytest.raises(ValueError, match="reserved"):
            run.write_checkpoint({"x": np.zeros(3)}, {"sequence": 5})
        with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
            run.write_snapshot(np.zeros((60, 2)), SCENE.radii(), 0.0)
        assert run.read_checkpoint() is None


def test_failure_mid_write_keeps_previous_checkpoint(tmp_path):
    path = tmp_path / "run.h5"
    run = create_run(path, SCENE)
    run.write_checkpoint(state_arrays(1), {"strain": 1.0})

    def hook(name):
        if name == "tangential_y":  # second array: the new group is half written
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError, match="simulated crash"):
        run.write_checkpoint(state_arrays(2), {"strain": 2.0}, hook=hook)
    ck = run.read_checkpoint()
    assert ck.attrs["strain"] == 1.0
    np.testing.assert_array_equal(ck.arrays["positions"], state_arrays(1)["positions"])
    run.close()
    with RunFile.open(path) as run:
        assert set(run.h5.keys()) == {"checkpoint", "snapshots", "summary", "timeseries"}
        assert run.read_checkpoint().attrs["strain"] == 1.0


def test_hard_kill_mid_write_keeps_previous_checkpoint(tmp_path):
    # A real crash: the writing process dies (os._exit, no cleanup, no close) while the
    # new checkpoint is half written.
    path = tmp_path / "run.h5"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from jaxsusp.runfile import create_run
        from jaxsusp.scene import Scene
        run = create_run({str(path)!r}, Scene.from_toml_string({SCENE.to_toml_string()!r}))
        run.append_row({{"strain": 0.0}})
        run.write_checkpoint({{"x": np.full((60, 3), 1.0), "y": np.arange(5)}}, {{"strain": 1.0}})
        run.append_row({{"strain": 1.5}})
        run.write_checkpoint({{"x": np.full((60, 3), 2.0), "y": np.arange(5)}}, {{"strain": 2.0}},
                             hook=lambda name: os._exit(3))
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3, proc.stderr
    resume = open_for_resume(path)
    with resume.run:
        assert resume.checkpoint.attrs["strain"] == 1.0
        np.testing.assert_array_equal(resume.checkpoint.arrays["x"], np.full((60, 3), 1.0))
        assert resume.n_rows == 1 and resume.run.read_timeseries()["strain"].tolist() == [0.0]


def test_interrupted_swap_is_recovered(tmp_path):
    # Failure between the renames: /checkpoint was moved to /checkpoint_old and the
    # complete /checkpoint_new not yet moved in. The newest complete one wins.
    path = tmp_path / "run.h5"
    with create_run(path, SCENE) as run:
        run.write_checkpoint({"x": np.zeros(2)}, {"strain": 1.0})
        run.write_checkpoint({"x": np.ones(2)}, {"strain": 2.0})
        h5 = run.h5
        h5.copy("checkpoint", "checkpoint_new")
        h5["checkpoint_new"].attrs["sequence"] = 2
        h5["checkpoint_new"].attrs["strain"] = 3.0
        h5.move("checkpoint", "checkpoint_old")
    with RunFile.open(path) as run:
        assert run.read_checkpoint().attrs["strain"] == 3.0
    resume = open_for_resume(path)
    with resume.run:
        assert resume.checkpoint.attrs["strain"] == 3.0
        assert {"checkpoint_new", "checkpoint_old"}.isdisjoint(resume.run.h5.keys())
        resume.run.write_checkpoint({"x": np.ones(2)}, {"strain": 4.0})
        assert resume.run.read_checkpoint().attrs["sequence"] == 3


def toy_run(path, n_steps, checkpoint_every=5, snapshot_every=4, crash_at=None, resume=False):
    """A deterministic 'simulation' writing rows, snapshots and checkpoints.

    The state (x, step, rng key) lives only in the checkpoint, as in the simulator.
    """
    if resume:
        r = open_for_resume(path)
        run = r.run
        x, step = r.checkpoint.arrays["x"], int(r.checkpoint.attrs["step"])
        rng = np.random.default_rng(r.checkpoint.arrays["rng_seed"])
    else:
        run = create_run(path, SCENE, columns=["step", "mean_x"])
        x, step, rng = np.zeros(4), 0, np.random.default_rng(np.array([11, 0]))
    with run:
        while step < n_steps:
            if crash_at is not None and step == crash_at:
                return  # the process dies: no checkpoint for the last steps
            x = x + rng.normal(size=4)
            step += 1
            run.append_row({"step": step, "mean_x": x.mean()})
            if step % snapshot_every == 0:
                run.write_snapshot(np.tile(x[:3], (60, 1)), SCENE.radii(), step * 0.1)
            if step % checkpoint_every == 0:
                # Reseed from the state so that the stream continues identically.
                seed = np.array([11, step])
                rng = np.random.default_rng(seed)
                run.write_checkpoint({"x": x, "rng_seed": seed}, {"step": step, "strain": step * 0.1})


def test_resume_truncates_to_the_checkpoint_and_reproduces_the_run(tmp_path):
    straight, crashed = tmp_path / "straight.h5", tmp_path / "crashed.h5"
    toy_run(straight, 23)
    toy_run(crashed, 23, crash_at=18)  # last checkpoint at step 15, snapshot 16 after it
    with RunFile.open(crashed) as run:
        assert run.n_rows == 18 and run.snapshot_indices() == [0, 1, 2, 3]
    r = open_for_resume(crashed)
    assert r.n_rows == 15 and r.run.n_rows == 15 and r.checkpoint.attrs["step"] == 15
    assert r.run.snapshot_indices() == [0, 1, 2]  # snapshots at steps 4, 8, 12
    assert r.scene == SCENE
    r.run.close()
    toy_run(crashed, 23, resume=True)
    with RunFile.open(straight) as a, RunFile.open(crashed) as b:
        ta, tb = a.read_timeseries(), b.read_timeseries()
        assert ta.keys() == tb.keys()
        for name in ta:
            np.testing.assert_array_equal(ta[name], tb[name])
        assert a.snapshot_indices() == b.snapshot_indices() == [0, 1, 2, 3, 4]
        for i in a.snapshot_indices():
            np.testing.assert_array_equal(a.read_snapshot(i)["positions"], b.read_snapshot(i)["positions"])
        ca, cb = a.read_checkpoint(), b.read_checkpoint()
        np.testing.assert_array_equal(ca.arrays["x"], cb.arrays["x"])
        assert ca.attrs["step"] == cb.attrs["step"] == 20


def test_resume_without_checkpoint_restarts_from_scratch(tmp_path):
    path = tmp_path / "run.h5"
    with create_run(path, SCENE) as run:
        run.append_row({"strain": 0.0})
        run.write_snapshot(np.zeros((60, 3)), SCENE.radii(), 0.0)
    r = open_for_resume(path)
    with r.run:
        assert r.checkpoint is None and r.n_rows == 0 and r.run.snapshot_indices() == []
    assert os.path.exists(path)
