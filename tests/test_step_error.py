"""The experimental error-controlled implicit step (make_simulation(step_tol=...))."""
import jax.numpy as jnp
import numpy as np

from jaxsusp import runner as _runner
from jaxsusp.neighbours import advance_until
from jaxsusp.packing import random_packing
from jaxsusp.scene import Scene
from jaxsusp.simulate import make_simulation


def test_step_follows_the_tolerance_and_keeps_the_wall():
    """Tighter step_tol, more and shorter steps (first order: steps ~ 1/step_tol within a
    factor 3 over a decade); the proposed step travels in the state; no pair passes the
    wall; without step_tol nothing is proposed."""
    scene = Scene(phi=0.45, n_particles=40, mu=("brizmer",), reduced_shear_rate=0.1, seed=1001)
    x, _ = random_packing(scene)
    pre = make_simulation(scene)
    _, st, _ = advance_until(pre, pre.init(x / scene.box_length), pre.params, 0.05)
    assert np.isinf(float(st.dt_next))
    steps = {}
    for tol in (3.0, 0.3):
        sim = make_simulation(scene, step_tol=tol)
        _, end, cs = advance_until(sim, st, sim.params, 0.06)
        assert bool(cs.finite) and bool(cs.all_converged)
        assert float(cs.min_gap_over_hr) > -0.8
        assert np.isfinite(float(end.dt_next)) and float(end.dt_next) > 0
        steps[tol] = int(cs.steps)
    ratio = steps[0.3] / steps[3.0]
    assert 10 / 3 < ratio < 30, steps


def test_proposed_step_survives_a_checkpoint():
    scene = Scene(phi=0.45, n_particles=40, mu=("constant", 1.0), reduced_shear_rate=1.0)
    x, _ = random_packing(scene)
    sim = make_simulation(scene, step_tol=1.0)
    _, st, _ = advance_until(sim, sim.init(x / scene.box_length), sim.params, 0.01)
    arrays, attrs = _runner.state_to_arrays(st)
    back = _runner.state_from_arrays(sim, arrays, attrs)
    assert float(back.dt_next) == float(st.dt_next)
    # A checkpoint written before the field existed resumes with none proposed.
    arrays.pop("dt_next")
    assert jnp.isinf(_runner.state_from_arrays(sim, arrays, attrs).dt_next)
