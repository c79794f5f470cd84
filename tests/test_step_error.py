"""The error-controlled implicit step (make_simulation(step_tol=...)): the defect
estimate of jaxsusp.velocity.make_evaluate and the controller of
jaxsusp.step_control."""

import jax.numpy as jnp
import numpy as np
import pytest

from _derivatives import eta_log_lc_derivative
from jaxsusp import runner as _runner
from jaxsusp.neighbours import advance_until
from jaxsusp.packing import random_packing
from jaxsusp.runfile import RunFile
from jaxsusp.scene import Scene
from jaxsusp.simulate import make_simulation

# The rules' linearisation (the scene's default step is the consistent one).
PLAIN = dict(load_coupling=False, lubrication_midpoint=False)


@pytest.fixture(scope="module")
def sheared():
    """Brizmer law, phi 0.45, N = 30, Gamma 1, 0.1 strain of pre-shear with the rules."""
    scene = Scene(phi=0.45, n_particles=30, mu=("brizmer",), reduced_shear_rate=1.0, seed=1001)
    x, _ = random_packing(scene)
    pre = make_simulation(scene, step_tol="rules", **PLAIN)
    _, st, _ = advance_until(pre, pre.init(x / scene.box_length), pre.params, 0.1)
    assert np.isinf(float(st.dt_next))  # the rules propose nothing
    return scene, st


def test_error_falls_with_the_tolerance_at_first_order(sheared):
    """0.05 strain from one state, against a fixed step of 1e-5 (5000 steps): halving
    step_tol halves the error of the window's eta and doubles the steps, with the rules'
    linearisation (the consistent step's error here, 5e-4 to 8e-4 at step_tol
    0.04-0.01, sits below what the tolerance resolves: steps at the strain cap; see
    the next test). Measured with
    this setup (a throwaway run printing these values, 2026-12-17; step_tol 0.04 / 0.02
    / 0.01): relative error 2.1e-3 / 1.3e-3 / 7.0e-4 at 30 / 56 /
    113 steps, log-log slope 0.7-1.0."""
    scene, st = sheared
    end = float(st.strain) + 0.05
    ref = make_simulation(scene.replace(dt=1e-5), **PLAIN)
    _, _, cs = advance_until(ref, st, ref.params, end)
    eta_ref = float(cs.mean["eta"])
    errors, steps = [], []
    tols = (0.04, 0.02, 0.01)
    for tol in tols:
        sim = make_simulation(scene, step_tol=tol, **PLAIN)
        _, fin, cs = advance_until(sim, st, sim.params, end)
        assert bool(cs.finite) and bool(cs.all_converged)
        assert np.isfinite(float(fin.dt_next)) and float(fin.dt_next) > 0
        errors.append(abs(float(cs.mean["eta"]) / eta_ref - 1))
        steps.append(int(cs.steps))
    assert errors[0] > errors[1] > errors[2], errors
    order = np.polyfit(np.log(tols), np.log(errors), 1)[0]
    assert 0.6 < order < 1.5, (order, errors)
    assert errors[-1] < 2e-3, errors
    for a, b in zip(steps, steps[1:]):
        assert 1.5 < b / a < 3.0, steps


def test_consistent_step_stays_within_the_tolerance(sheared):
    """The default (consistent) step with the strain cap lifted to 0.02, so that
    step_tol alone sets the steps: at every tolerance the window's eta error is below
    a fifth of it, and the steps grow as it tightens. Measured (throwaway run,
    2026-12-18; step_tol 0.08 / 0.04 / 0.02 / 0.01 / 0.005): errors 2.2e-3, 6.5e-4,
    1.7e-3, 9.9e-4, 3.5e-4 at 7 / 11 / 14 / 20 / 25 steps: no clean order over so
    few steps."""
    scene, st = sheared
    end = float(st.strain) + 0.05
    ref = make_simulation(scene.replace(dt=1e-5))
    _, _, cs = advance_until(ref, st, ref.params, end)
    eta_ref = float(cs.mean["eta"])
    steps = []
    for tol in (0.04, 0.01):
        sim = make_simulation(scene, step_tol=tol, max_strain_step=0.02)
        _, _, cs = advance_until(sim, st, sim.params, end)
        assert bool(cs.finite) and bool(cs.all_converged)
        assert abs(float(cs.mean["eta"]) / eta_ref - 1) < 0.2 * tol
        steps.append(int(cs.steps))
    assert steps[1] > 1.5 * steps[0], steps


def test_rejection_keeps_the_wall_under_error_control(sheared):
    """The weak wall at Gamma = 1e3 (Lc so small that contacts are pressed onto
    0.8 hr) under the error control: steps are rejected and no gap goes below 0.2 hr.
    Same structure as the other tests (one compiled program)."""
    scene, _ = sheared
    scene = scene.replace(reduced_shear_rate=1e3)
    x, _ = random_packing(scene)
    # The rules' linearisation needs rejections here; the consistent step (the
    # default) did not, on this packing: the wall holds in both.
    for options, must_reject in ((dict(load_coupling=False, lubrication_midpoint=False), True), ({}, False)):
        sim = make_simulation(scene, step_tol=0.02, **options)
        st = sim.init(x / scene.box_length)
        rejected, gmin = 0, np.inf
        for target in (0.05, 0.1, 0.15):
            _, st, cs = advance_until(sim, st, sim.params, target)
            assert bool(cs.finite) and bool(cs.all_converged)
            rejected += int(cs.rejected)
            gmin = min(gmin, float(cs.min_gap_over_hr))
        assert rejected > 0 or not must_reject
        assert gmin >= 0.2, (options, gmin)


def test_forward_derivative_through_error_controlled_steps_matches_finite_differences(sheared):
    """d<eta>/d ln Lc over 0.01 strain of error-controlled steps (the step sizes depend
    on Lc through the defect): jax.jvp against central differences, h = 1e-4."""
    scene, st = sheared
    sim = make_simulation(scene, step_tol=0.02, cg_tol=1e-10)
    end = float(st.strain) + 0.01
    _, st, _ = advance_until(sim, st, sim.params, float(st.strain) + 1e-4)  # settles the neighbour capacity
    tangent, fd = eta_log_lc_derivative(sim, st, end)
    assert np.isfinite(tangent)
    assert abs(fd) > 1e-2  # not a trivial pass: eta depends on Lc at Gamma = 1
    assert abs(tangent - fd) < 1e-4 * abs(fd) + 1e-6, (tangent, fd)


def test_proposed_step_survives_a_checkpoint(sheared):
    scene, st = sheared
    sim = make_simulation(scene, step_tol=0.02)
    _, st, _ = advance_until(sim, st, sim.params, float(st.strain) + 0.005)
    arrays, attrs = _runner.state_to_arrays(st)
    back = _runner.state_from_arrays(sim, arrays, attrs)
    assert np.isfinite(float(st.dt_next))
    assert float(back.dt_next) == float(st.dt_next)
    # A checkpoint written before the field existed resumes with none proposed.
    arrays.pop("dt_next")
    assert jnp.isinf(_runner.state_from_arrays(sim, arrays, attrs).dt_next)


def test_scene_step_tol_is_the_same_simulation_and_survives_the_run_file(sheared, tmp_path):
    """Scene.step_tol = 0.02 builds the program make_simulation(step_tol=0.02) builds (no
    second compilation); a run written with it records it, and resumes with it."""
    scene, st = sheared
    with_tol = scene.replace(step_tol=0.02)
    sim = make_simulation(with_tol)
    assert sim.advance is make_simulation(scene, step_tol=0.02).advance
    assert sim.step_settings.step_tol == 0.02 and make_simulation(scene).step_settings.step_tol == 0.01
    assert make_simulation(scene.replace(step_tol="rules")).step_settings.step_tol is None
    with pytest.raises(ValueError, match="automatic step"):
        make_simulation(scene.replace(dt=1e-4), step_tol=0.02)
    out = str(tmp_path / "run.h5")
    short = with_tol.replace(strain=0.02, output_every=0.01)
    _runner.run(short, out=out, progress=False)
    _runner.run(short.replace(strain=0.03), out=out, resume=True, progress=False)
    with RunFile.open(out) as run:
        assert run.scene.step_tol == 0.02
        assert abs(float(run.read_timeseries()["strain"][-1]) - 0.03) < 1e-9
    with pytest.raises(ValueError, match="step_tol"):
        _runner.run(short.replace(strain=0.04, step_tol="rules"), out=out, resume=True, progress=False)


def test_defect_parts_vanish_with_the_step_and_are_first_order(sheared):
    """The defect of one step at one state: each part shrinks with dt, the total about
    linearly (slope 0.7-1.3 over 1e-4..1e-3 strain), and it is 0 at dt -> 0."""
    scene, st = sheared
    sim = make_simulation(scene, step_tol=0.02)
    g = abs(float(st.rate))
    infos = [sim.evaluate(st, sim.params, d / g).info for d in (1e-4, 1e-3)]
    total = [float(i["step_error"]) for i in infos]
    assert 0 < total[0] < total[1]
    slope = np.log(total[1] / total[0]) / np.log(10.0)
    assert 0.7 < slope < 1.3, total
    for part in ("normal", "tangential", "squeeze", "sliding"):
        small, large = (float(i["step_error_" + part]) for i in infos)
        assert 0 <= small <= large, (part, small, large)
    tiny = float(sim.evaluate(st, sim.params, 1e-9 / g).info["step_error"])
    assert tiny < 1e-4 * total[0]
