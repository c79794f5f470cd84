"""Campaigns: campaign files, the steady-state and extension rules, sweeps on Dask, resume, calibration."""
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

from jaxsusp.campaign import Campaign, CampaignError
from jaxsusp.campaign_table import analyse_timeseries, next_strain, plan
from jaxsusp.stats import mser_truncation
from jaxsusp.sweep import load_directory, run_task, sweep

TINY = textwrap.dedent("""
    [campaign]
    members = 2
    strain = 0.05
    min_transient = 0.0
    seed = 1000

    [scene]
    n_particles = 20
    reduced_shear_rate = 1.0
    mu = ["brizmer", 0.27, 0.35]
    output_every = 0.01
    checkpoint_every = 0.02

    [axes]
    phi = [0.3, 0.35]
""")


def _write(tmp_path, text, name="c.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def _file_contents(path):
    """Every dataset and attribute of an HDF5 file, except what records wall-clock time."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and not name.endswith("wall_s"):
                out[name] = obj[()]
            for k, a in obj.attrs.items():
                out[f"{name}@{k}"] = a
        f.visititems(visit)
        out.update({f"@{k}": a for k, a in f.attrs.items() if k != "created"})
    return out


def _same(a, b):
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        if x.shape != y.shape or not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
            return False
    return True


# ------------------------------------------------------------------ files
def test_expansion_names_seeds_and_laws(tmp_path):
    text = TINY.replace('phi = [0.3, 0.35]', 'phi = [0.3, 0.35]\nmu = [0, 1, "brizmer"]\nreduced_shear_rate = [0.1, 10]')
    c = Campaign.from_toml(_write(tmp_path, text))
    tasks = c.tasks()
    assert len(tasks) == 2 * 3 * 2 * 2 and len({t.name for t in tasks}) == len(tasks)
    by = {t.name: t for t in tasks}
    t = by["phi0.35_mu0_G10_m1"]
    assert t.scene.phi == 0.35 and t.scene.reduced_shear_rate == 10.0 and t.scene.seed == 1001
    assert t.scene.friction is False  # mu = 0: frictionless, the tangential springs are not traced
    assert by["phi0.3_mu1_G0.1_m0"].scene.mu == ("constant", 1.0) and by["phi0.3_mu1_G0.1_m0"].scene.friction
    assert by["phi0.3_mubrizmer_G0.1_m0"].scene.mu == ("brizmer", 0.27, 0.35)
    assert all(t.scene.strain == 0.05 for t in tasks)
    # The same packings at every point: member m has seed 1000 + m everywhere.
    assert {t.scene.seed for t in tasks if t.member == 0} == {1000}
    stress = Campaign.from_toml(_write(tmp_path, TINY.replace("phi = [0.3, 0.35]", "phi = [0.3, 0.35]\nreduced_stress = [0.5, 2]"),
                                         "s.toml"))
    assert [(t.scene.control, t.scene.reduced_shear_rate) for t in stress.tasks()] == [("stress", None)] * 8
    assert Campaign.from_record(c.record()).record() == c.record()
    # The error-controlled step: given in [campaign] or in [scene], every task scene carries it.
    for text in (TINY.replace("seed = 1000", "seed = 1000\nstep_tol = 0.01"),
                 TINY.replace("n_particles = 20", "n_particles = 20\nstep_tol = 0.01")):
        tol = Campaign.from_toml(_write(tmp_path, text, "tol.toml"))
        assert tol.step_tol == 0.01 and {t.scene.step_tol for t in tol.tasks()} == {0.01}
        assert Campaign.from_record(tol.record()).record() == tol.record()
    assert {t.scene.step_tol for t in tasks} == {0.01}  # the Scene's default
    rules = Campaign.from_toml(_write(tmp_path, TINY.replace("seed = 1000", 'seed = 1000\nstep_tol = "rules"'),
                                      "rules.toml"))
    assert {t.scene.step_tol for t in rules.tasks()} == {"rules"} and "step rules" in rules.describe()
    assert {t.scene.structure.step_tol for t in rules.tasks()} == {None}
    assert Campaign.from_record(rules.record()).record() == rules.record()


@pytest.mark.parametrize("change, message", [
    (("phi = [0.3, 0.35]", "gamma = [1, 2]"), "unknown axis 'gamma'"),
    (("phi = [0.3, 0.35]", "phi = []"), "axis 'phi' is empty"),
    (("phi = [0.3, 0.35]", "phi = [0.3, 0.7]"), "point phi = 0.7: Scene.phi = 0.7"),
    (("phi = [0.3, 0.35]", "phi = [0.3, -0.1]"), "phi value -0.1: must be > 0"),
    (("phi = [0.3, 0.35]", "phi = [0.3, 0.3]"), "repeats a value"),
    (("phi = [0.3, 0.35]", 'mu = ["coulomb"]'), "unknown friction law kind 'coulomb'"),
    (("members = 2", "members = 0"), "members = 0 must be >= 1"),
    (("strain = 0.05", "strain = 0.05\nmax_strain = 0.01"), "max_strain = 0.01 is below strain"),
    (("strain = 0.05", "strain = 0.05\ntarget_error = 5"), "target_error = 5 is a relative error"),
    (("seed = 1000", "seed = 1000\nwalltime = 3"), "unknown key(s) ['walltime']"),
    (("[axes]", "[axis]"), "unknown table(s) ['axis']"),
    (("phi = [0.3, 0.35]", "reduced_shear_rate = [1.0]\nreduced_stress = [1.0]"), "not both"),
    (("n_particles = 20", "n_particles = 20\nseed = 3"), "seed is set by [campaign]"),
    (("n_particles = 20", "n_particles = 20\nstep_tol = 2.0"), "Scene.step_tol = 2.0 must lie in (0, 1)"),
])
def test_bad_campaign_files_are_refused_by_name(tmp_path, change, message):
    with pytest.raises(CampaignError) as err:
        Campaign.from_toml(_write(tmp_path, TINY.replace(*change)))
    assert message in str(err.value) and "c.toml" in str(err.value)


def test_step_tol_given_twice_and_not_the_same_is_refused(tmp_path):
    text = (TINY.replace("seed = 1000", "seed = 1000\nstep_tol = 0.01")
            .replace("n_particles = 20", "n_particles = 20\nstep_tol = 0.02"))
    with pytest.raises(CampaignError, match="give it once"):
        Campaign.from_toml(_write(tmp_path, text))


@pytest.mark.parametrize("name", sorted(p for p in os.listdir(os.path.join(os.path.dirname(__file__), "..", "examples"))
                                         if p.startswith("campaign_") and p.endswith(".toml")))
def test_shipped_campaign_files_expand(name):
    """Every campaign file in examples/ is valid: all its tasks' scenes build."""
    c = Campaign.from_toml(os.path.join(os.path.dirname(__file__), "..", "examples", name))
    tasks = c.tasks()
    assert len(tasks) == len({t.name for t in tasks}) >= 4


def test_bad_toml_and_missing_file(tmp_path):
    with pytest.raises(CampaignError, match="invalid TOML"):
        Campaign.from_toml(_write(tmp_path, "[campaign\nmembers = 1"))
    with pytest.raises(CampaignError, match="does not exist"):
        Campaign.from_toml(str(tmp_path / "nope.toml"))


# ------------------------------------------------------------- the rules
def test_mser_cuts_an_exponential_transient_and_not_a_stationary_series():
    rng = np.random.default_rng(0)
    n = 2000
    strain = np.arange(1, n + 1) * 0.01
    noise = rng.normal(0, 0.5, n)
    k, settled = mser_truncation(20.0 + 30.0 * np.exp(-strain / 0.5) + noise)
    # The transient's excess falls below the noise of a 5-sample batch mean (0.22) near strain 2.4.
    assert settled and 1.2 <= k * 0.01 <= 4.0
    k0, settled0 = mser_truncation(20.0 + noise)
    assert settled0 and k0 * 0.01 < 1.0
    # A series still drifting at its end: the minimum lies in its second half.
    assert not mser_truncation(np.linspace(50, 20, n) + noise)[1]


def test_extension_rule_grows_the_window_to_the_target_and_stops_at_the_budget(tmp_path):
    c = Campaign.from_toml(_write(tmp_path, TINY.replace("strain = 0.05", "strain = 4.0\ntarget_error = 0.002\n"
                                                         "max_strain = 20.0").replace("min_transient = 0.0",
                                                                                      "min_transient = 1.0")))
    rng = np.random.default_rng(1)
    strain = np.arange(1, 401) * 0.01
    ts = {"strain": strain, "eta": 10.0 + rng.normal(0, 1.0, strain.size)}
    a = analyse_timeseries(ts, c)
    assert a.steady_from >= 1.0 and a.n_rows == int(np.sum(strain > a.steady_from + 1e-12))
    assert a.relative_error > 0.002
    want = next_strain(a, c, 0.01)
    window = (a.strain - a.steady_from) * (a.relative_error / 0.002) ** 2 * 1.2
    assert want == pytest.approx(min(max(a.steady_from + window, 1.25 * a.strain), 20.0), abs=0.011)
    at_budget = analyse_timeseries({"strain": np.arange(1, 2001) * 0.01, "eta": 10 + rng.normal(0, 5.0, 2000)}, c)
    assert at_budget.relative_error > 0.002 and next_strain(at_budget, c, 0.01) is None
    loose = Campaign.from_toml(_write(tmp_path, TINY, "loose.toml"))
    assert next_strain(a, loose, 0.01) is None  # no target: never extended
    # The plan replays the rule on the rows each decision was due at: rows written later
    # (a run killed in the middle of its extension) do not change it.
    long = {"strain": np.arange(1, 2001) * 0.01, "eta": 10.0 + rng.normal(0, 1.0, 2000)}
    w1 = next_strain(analyse_timeseries({k: v[:400] for k, v in long.items()}, c), c, 0.01)
    assert 4.0 < w1 < 20.0
    cut = {k: v[long["strain"] <= 0.5 * (4.0 + w1)] for k, v in long.items()}
    assert plan(cut, False, c, 0.01)[:2] == (w1, False)
    final, done, _ = plan(long, True, c, 0.01)
    assert done and final >= w1


# ---------------------------------------------------------------- sweeps
@pytest.fixture(scope="module")
def serial_campaign(tmp_path_factory):
    d = tmp_path_factory.mktemp("serial")
    c = Campaign.from_toml(_write(d, TINY))
    result = sweep(c, str(d / "out"), executor="serial", progress=False, campaign_text=TINY)
    return c, d / "out", result


def test_dask_local_cluster_gives_the_serial_run_files_bit_for_bit(serial_campaign, tmp_path):
    c, serial_dir, serial = serial_campaign
    assert [o.status for o in serial.outcomes] == ["done"] * 4
    out = tmp_path / "dask"
    result = sweep(c, str(out), executor="dask", workers=2, progress=False)
    assert [o.status for o in result.outcomes] == ["done"] * 4 and all(o.ran for o in result.outcomes)
    for task in c.tasks():
        a = _file_contents(serial_dir / "runs" / f"{task.name}.h5")
        b = _file_contents(out / "runs" / f"{task.name}.h5")
        assert _same(a, b), task.name
    # The tables: one row per task and per point, CSV and netCDF (xarray).
    import xarray as xr

    ds = xr.open_dataset(result.tables["netcdf"], engine="h5netcdf")
    assert ds.sizes == {"task": 4, "point": 2}
    assert list(ds["members_done"].values) == [2, 2]
    eta = ds["eta"].values
    assert np.all(np.isfinite(eta)) and np.all(eta > 1)
    tasks_eta = ds["task_eta"].values.reshape(2, 2)
    np.testing.assert_allclose(eta, tasks_eta.mean(axis=1), rtol=1e-12)
    assert np.all(ds["eta_err"].values >= np.maximum(ds["eta_err_members"].values, ds["eta_err_blocks"].values) - 1e-15)
    with open(result.tables["points"]) as fh:
        assert fh.readline().startswith("phi,n_particles,far_field,control")
    # A sweep run again recomputes nothing.
    mtimes = {p: os.stat(out / "runs" / p).st_mtime_ns for p in os.listdir(out / "runs") if p.endswith(".h5")}
    again = sweep(c, str(out), executor="serial", progress=False)
    assert not any(o.ran for o in again.outcomes)
    assert mtimes == {p: os.stat(out / "runs" / p).st_mtime_ns for p in mtimes}


def test_a_changed_campaign_is_refused_and_nothing_is_overwritten(serial_campaign, tmp_path):
    c, out, _ = serial_campaign
    before = {p: (out / "runs" / p).read_bytes() for p in os.listdir(out / "runs") if p.endswith(".h5")}
    changed = Campaign.from_toml(_write(tmp_path, TINY.replace("phi = [0.3, 0.35]", "phi = [0.3, 0.32]")))
    with pytest.raises(CampaignError, match=r"another campaign \(axes: .*0\.35.*0\.32.*Nothing was run"):
        sweep(changed, str(out), executor="serial", progress=False)
    more = Campaign.from_toml(_write(tmp_path, TINY.replace("members = 2", "members = 3"), "m.toml"))
    with pytest.raises(CampaignError, match="members: 2 there, 3 now"):
        sweep(more, str(out), executor="serial", progress=False)
    assert before == {p: (out / "runs" / p).read_bytes() for p in before}
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("mine")
    with pytest.raises(CampaignError, match="not a campaign directory"):
        sweep(c, str(junk), executor="serial", progress=False)
    assert os.listdir(junk) == ["notes.txt"]


def test_a_killed_sweep_resumes_with_nothing_lost_or_recomputed(serial_campaign, tmp_path):
    c, serial_dir, _ = serial_campaign
    longer = TINY.replace("strain = 0.05", "strain = 0.3")
    path = _write(tmp_path, longer)
    out = tmp_path / "killed"
    script = ("import sys; from inverse.cli import jaxsusp_main; "
              f"sys.exit(jaxsusp_main(['sweep', {path!r}, '--out', {str(out)!r}, '--executor', 'serial', "
              "'--no-progress']))")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    runs = out / "runs"
    # Killed while the third task (a new structure: compiling, then running) is under way.
    third = runs / "phi0.35_m0.h5"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if third.exists() and third.stat().st_size > 0:
            time.sleep(1.0)
            break
        time.sleep(0.2)
    assert proc.poll() is None, "the sweep ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = {p: (runs / p).read_bytes() for p in ("phi0.3_m0.h5", "phi0.3_m1.h5")}
    status = [r["status"] for r in load_directory(str(out))[1]]
    assert status[:2] == ["done", "done"] and status[2] != "done", status
    result = sweep(Campaign.from_toml(path), str(out), executor="serial", progress=False)
    assert [o.status for o in result.outcomes] == ["done"] * 4
    assert [o.ran for o in result.outcomes] == [False, False, True, True]
    assert finished == {p: (runs / p).read_bytes() for p in finished}
    # The resumed task matches an uninterrupted run of it.
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    campaign = Campaign.from_toml(path)
    run_task(next(t for t in campaign.tasks() if t.name == "phi0.35_m0"), campaign, str(fresh))
    assert _same(_file_contents(third), _file_contents(fresh / "phi0.35_m0.h5"))


@pytest.mark.slow
def test_a_lost_worker_reruns_its_task_and_nothing_is_lost(serial_campaign, tmp_path):
    """A worker process killed (SIGKILL) in the middle of a task: its nanny starts a new
    worker, the scheduler gives it the task again, the task resumes from its run file's
    checkpoint, and every run file equals the uninterrupted serial sweep's."""
    import threading

    from distributed import Client, LocalCluster

    from jaxsusp.sweep import WORKER_ENV

    c, serial_dir, _ = serial_campaign
    longer = TINY.replace("strain = 0.05", "strain = 0.3")
    campaign = Campaign.from_toml(_write(tmp_path, longer))
    out = tmp_path / "lost"
    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0",
                           env=dict(WORKER_ENV))
    client = Client(cluster)
    done = {}
    thread = threading.Thread(target=lambda: done.update(result=sweep(
        campaign, str(out), scheduler=cluster.scheduler_address, progress=False)))
    try:
        thread.start()
        # The second task (the first's structure is compiled: it runs at once) is under way.
        second = out / "runs" / "phi0.3_m1.h5"
        deadline = time.time() + 240
        while time.time() < deadline and not (second.exists() and second.stat().st_size > 0):
            time.sleep(0.1)
        time.sleep(0.5)
        (pid,) = client.run(os.getpid).values()
        processing = [k for keys in client.processing().values() for k in keys]
        assert any("phi0.3_m1" in str(k) for k in processing), f"the task ended before it could be lost: {processing}"
        os.kill(pid, signal.SIGKILL)
        thread.join(timeout=600)
        assert not thread.is_alive(), "the sweep did not finish after the worker was lost"
        (new_pid,) = client.run(os.getpid).values()
        assert new_pid != pid
    finally:
        client.close()
        cluster.close()
    result = done["result"]
    assert [o.status for o in result.outcomes] == ["done"] * 4
    serial = tmp_path / "serial"
    reference = sweep(campaign, str(serial), executor="serial", progress=False)
    assert [o.status for o in reference.outcomes] == ["done"] * 4
    for task in campaign.tasks():
        assert _same(_file_contents(out / "runs" / f"{task.name}.h5"),
                     _file_contents(serial / "runs" / f"{task.name}.h5")), task.name


# ------------------------------------------------------------ calibration
def _point(phi, law, eta, err, control="rate", gamma=math.nan, stress=math.nan):
    return {"phi": phi, "law": law, "mu": float(law.split()[1]) if law.startswith("constant") else math.nan,
            "control": control, "far_field": 0, "members_done": 2, "eta": eta, "eta_err": err,
            "reduced_shear_rate": gamma, "reduced_stress": stress}


def test_calibration_recovers_the_closure_it_was_given():
    import dataclasses

    from inverse.campaign_calibration import calibrate_campaign, campaign_prior
    from jaxsusp.closure import TABLE3, phi_m, viscosity, viscosity_vs_rate
    from jaxsusp.friction import brizmer_law

    rng = np.random.default_rng(3)
    rel = 0.01
    points = []
    for mu in (0.0, 0.27, 0.5, 1.0, 10.0):
        for phi in (0.40, 0.45, 0.50, 0.53):
            eta = float(viscosity(phi, mu)) * (1 + rel * rng.normal())
            points.append(_point(phi, f"constant {mu:g}", eta, rel * eta))
    truth = dataclasses.replace(TABLE3, stress_scale=1.69)
    law = brizmer_law(0.27, 0.35)
    for phi in (0.45, 0.5):
        for g in (0.01, 0.1, 1.0, 10.0, 100.0):
            eta = float(viscosity_vs_rate(phi, g, law, truth)) * (1 + rel * rng.normal())
            points.append(_point(phi, "brizmer 0.27 0.35", eta, rel * eta, gamma=g, stress=eta * g))
    cal = calibrate_campaign(points)
    for row in cal.per_mu:
        assert abs(row["phi_m"] - float(phi_m(row["mu"]))) < 4 * row["phi_m_err"] + 1e-9
        assert row["phi_m_err"] < 0.01
    assert cal.table3 is not None and cal.closure_used == "campaign"
    assert abs(cal.table3.phi_m_inf - TABLE3.phi_m_inf) < 4 * cal.table3_err.phi_m_inf
    assert abs(cal.stress_scale - 1.69) < 4 * cal.stress_scale_err and cal.stress_scale_err < 0.3
    prior = campaign_prior(cal, "test")
    assert prior.fields[-1] == "stress_scale" and len(prior.fields) == 7
    # Without the constant-mu points: the stress scale against the paper's Table 3.
    only = calibrate_campaign([p for p in points if p["law"].startswith("brizmer")])
    assert only.table3 is None and only.closure_used == "paper"
    assert campaign_prior(only, "test").fields == ("stress_scale",)
    with pytest.raises(ValueError, match="no finished point"):
        calibrate_campaign([dict(points[0], members_done=0, eta=math.nan)])


def test_calibrate_command_on_a_campaign_directory(serial_campaign, tmp_path, capsys):
    from inverse.cli import jaxsusp_main

    _, out, _ = serial_campaign
    prior = tmp_path / "prior.json"
    code = jaxsusp_main(["calibrate", str(out), "--out", str(prior)])
    captured = capsys.readouterr()
    # Two Brizmer points at 0.05 strain without contacts cannot see the stress scale: refused, no file.
    assert code == 2 and "stress scale" in captured.out + captured.err and not prior.exists()
    assert jaxsusp_main(["calibrate", str(tmp_path), "--out", str(prior)]) == 2
    assert "not a campaign directory" in capsys.readouterr().err
    # Several directories pool their points; the same one twice would count them twice.
    assert jaxsusp_main(["calibrate", str(out), str(out) + "/", "--out", str(prior)]) == 2
    assert "given twice" in capsys.readouterr().err and not prior.exists()
    assert jaxsusp_main(["calibrate", str(out), str(tmp_path), "--out", str(prior)]) == 2
    assert "not a campaign directory" in capsys.readouterr().err


def test_a_run_file_open_for_writing_is_listed_as_running(tmp_path):
    """--list / --tables while a sweep writes: HDF5's file lock refuses a reader; the task
    is shown as running (not a traceback, nothing read half-written)."""
    from jaxsusp.campaign_table import task_rows

    c = Campaign.from_toml(_write(tmp_path, TINY))
    runs = tmp_path / "runs"
    runs.mkdir()
    name = c.tasks()[0].name
    holder = subprocess.Popen([sys.executable, "-c", textwrap.dedent(f"""
        import sys, time, h5py
        f = h5py.File({str(runs / (name + '.h5'))!r}, "w")
        print("open", flush=True)
        sys.stdin.read()
    """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        rows = {r["task"]: r for r in task_rows(c, str(runs))}
    finally:
        holder.communicate("")
    assert rows[name]["status"] == "running" and "being written" in rows[name]["flags"]
    assert {r["status"] for t, r in rows.items() if t != name} == {"pending"}
