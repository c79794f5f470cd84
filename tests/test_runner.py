"""Runs: determinism from the seed, resume equals an uninterrupted run, the CLI,
bad configurations rejected, no recompilation between chunks."""
import os

import numpy as np
import pytest

from jaxsusp import runfile
from inverse.cli import jaxsusp_main as cli_main
from jaxsusp.packing import random_packing
from jaxsusp.runner import COLUMNS, run
from jaxsusp.scene import Scene
from jaxsusp.simulate import make_simulation

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")


@pytest.fixture(scope="module")
def scene():
    return Scene(phi=0.40, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0, strain=0.12, output_every=0.02, checkpoint_every=0.04, snapshot_every=0.04)


@pytest.fixture(scope="module")
def sim(scene):
    return make_simulation(scene)


@pytest.fixture(scope="module")
def reference(scene, sim, tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    return run(scene, out=path, progress=False, simulation=sim)


def test_run_writes_everything(reference):
    r = reference
    assert set(COLUMNS) <= set(r.timeseries)
    assert len(r.timeseries["strain"]) == 6
    np.testing.assert_allclose(r.timeseries["strain"], 0.02 * np.arange(1, 7), rtol=0, atol=1e-12)
    assert np.all(np.isfinite(r.timeseries["eta"]))
    assert np.all(r.timeseries["converged"] == 1)
    assert np.all(r.timeseries["min_gap_over_hr"] > 0.2)
    with runfile.RunFile.open(r.path) as f:
        assert f.n_rows == 6
        assert f.scene == r.scene
        assert f.read_summary()["eta"] == pytest.approx(r.summary["eta"].mean)
        assert len(f.snapshot_indices()) >= 3
        assert f.read_checkpoint() is not None


def test_determinism_from_seed(scene, sim, reference):
    again = run(scene, progress=False, simulation=sim)
    np.testing.assert_array_equal(again.timeseries["eta"], reference.timeseries["eta"])
    other = run(scene.replace(seed=1), progress=False)
    assert not np.array_equal(other.timeseries["eta"], reference.timeseries["eta"])


def test_resume_equals_uninterrupted(scene, sim, reference, tmp_path):
    path = tmp_path / "part.h5"
    run(scene, strain=0.08, out=path, progress=False, simulation=sim)
    resumed = run(scene, out=path, resume=True, progress=False, simulation=sim)
    for c in COLUMNS:
        if c != "wall_s":
            np.testing.assert_array_equal(resumed.timeseries[c], reference.timeseries[c], err_msg=c)
    np.testing.assert_array_equal(np.asarray(resumed.state.u), np.asarray(reference.state.u))
    np.testing.assert_array_equal(np.asarray(resumed.state.y), np.asarray(reference.state.y))


def test_resume_after_crash_between_checkpoints(scene, sim, reference, tmp_path, monkeypatch):
    """A run killed after the checkpoint at row 4 with row 5 already written:
    resume drops row 5, recomputes it and finishes exactly as the uninterrupted run."""
    path = tmp_path / "crash.h5"
    original = runfile.RunFile.append_row
    calls = {"n": 0}

    def dying_append(self, row):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt("simulated kill")
        return original(self, row)

    monkeypatch.setattr(runfile.RunFile, "append_row", dying_append)
    with pytest.raises(KeyboardInterrupt):
        run(scene, out=path, progress=False, simulation=sim)
    monkeypatch.setattr(runfile.RunFile, "append_row", original)
    with runfile.RunFile.open(path) as f:
        assert f.n_rows == 5
        assert f.read_checkpoint().attrs["chunk"] == 4
    resumed = run(scene, out=path, resume=True, progress=False, simulation=sim)
    np.testing.assert_array_equal(resumed.timeseries["eta"], reference.timeseries["eta"])


def test_existing_file_is_not_clobbered(scene, reference):
    with pytest.raises(FileExistsError):
        run(scene, out=reference.path, progress=False)


def test_overlapping_configuration_rejected(scene):
    x, _ = random_packing(scene)
    x[1] = x[0] + np.array([0.5, 0.0, 0.0])
    with pytest.raises(ValueError, match="overlap"):
        run(scene, positions=x, progress=False)


def test_no_recompilation_between_chunks(scene, sim):
    x, _ = random_packing(scene)
    st = sim.init(x / scene.box_length)
    st, _ = sim.advance(st, sim.params, 0.01)
    n = sim.advance._cache_size()
    st, _ = sim.advance(st, sim.params, 0.02)
    st, _ = sim.advance(st, sim.params, 0.03)
    assert sim.advance._cache_size() == n


def test_cli_runs_example(tmp_path, capsys):
    out = tmp_path / "cli.h5"
    rc = cli_main(["run", os.path.join(EXAMPLES, "small_rate.toml"), "--out", str(out), "--strain", "0.04", "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "eta" in text and "run file" in text
    assert out.exists()
    rc = cli_main(["run", os.path.join(EXAMPLES, "small_rate.toml"), "--out", str(out), "--strain", "0.04", "--no-progress"])
    assert rc == 2  # refuses to overwrite without --overwrite/--resume


def test_cli_bad_scene(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("phi = 0.8\nn_particles = 50\nmu = ['constant', 1.0]\nreduced_shear_rate = 1.0\n")
    rc = cli_main(["run", str(bad), "--out", str(tmp_path / "x.h5"), "--no-progress"])
    assert rc == 2
    assert "phi" in capsys.readouterr().err
