"""Members batched into one program (jaxsusp.members): the same numbers as the members
one by one, the dense fallback taken only where a member needs it, one compilation, and
bad stacks refused. (inverse's batched ensembles: tests/test_inverse_simfit.py.)

Tiny scenes (N = 30, a few 1e-2 strain) so the file stays inside the suite's budget.
"""
import numpy as np
import pytest

from jaxsusp import members as mb
from jaxsusp import neighbours as nb
from jaxsusp.packing import random_packing
from jaxsusp.scene import Scene
from jaxsusp.simulate import make_simulation

SCENE = Scene(phi=0.45, n_particles=30, mu=("brizmer",), reduced_shear_rate=1.0)


def _states(sim, scene, seeds):
    return [sim.init(np.mod(random_packing(scene, seed=s)[0] / sim.box_length, 1.0)) for s in seeds]


def _assert_same_member(one, batch, m, stats_one, stats_batch):
    """Member m of a batch equals the member run alone: positions, contact history, stats."""
    # Round-off apart: identical with CG; with the default step's BiCGStab and LU the
    # batched reductions round differently, up to 1.3e-12 relative (measured). The
    # integer counts below must match exactly.
    close = dict(rtol=1e-10, atol=1e-13)
    for name in ("u", "y", "strain", "offset", "rate", "dt_next"):
        np.testing.assert_allclose(np.asarray(getattr(batch, name))[m], np.asarray(getattr(one, name)),
                                   err_msg=name, **close)
    for key, value in stats_one.mean.items():
        np.testing.assert_allclose(np.asarray(stats_batch.mean[key])[m], np.asarray(value), err_msg=key, **close)
    for name in ("steps", "rejected", "direct_solves", "total_iterations", "max_iterations"):
        assert int(np.asarray(getattr(stats_batch, name))[m]) == int(getattr(stats_one, name)), name


def test_batched_members_equal_members_one_by_one():
    """Automatic step: the members take different step counts (the batch runs to the
    slowest, holding the others), and cg_maxiter = 12 makes the default step's BiCGStab
    (the coupled, non-symmetric solve) fail in some solves and not others (measured:
    1, 22 and 1 dense LU fallbacks in 28, 38 and 27 steps), so the dense fallback is
    taken by one member where another does not need it. Each batched member still
    gets exactly its own trajectory, stats and fallback count."""
    sim = make_simulation(SCENE, cg_maxiter=12)
    batch = mb.stack(_states(sim, SCENE, (4, 5, 6)))
    bsim = mb.batched_simulation(sim)
    _, end_b, stats_b = nb.advance_until(bsim, batch, sim.params, 0.05)
    steps, direct = np.asarray(stats_b.steps), np.asarray(stats_b.direct_solves)
    assert len(set(steps.tolist())) > 1, steps  # not a trivial lock-step
    assert np.all(direct < steps) and len(set(direct.tolist())) > 1, (direct, steps)
    for m, state in enumerate(mb.unstack(batch)):
        _, end, stats = nb.advance_until(sim, state, sim.params, 0.05)
        _assert_same_member(end, end_b, m, stats, stats_b)
    # Per-member strain targets, and a second call with new targets does not compile again.
    size = bsim.batched_advance._cache_size()
    ends = np.array([0.06, 0.065, 0.07])
    again, _ = bsim.advance(end_b, sim.params, ends)
    np.testing.assert_allclose(np.asarray(again.strain), ends, atol=1e-12)
    assert bsim.batched_advance._cache_size() == size


def test_stack_refuses_what_it_cannot_batch():
    sim = make_simulation(SCENE)
    states = _states(sim, SCENE, (1, 2))
    with pytest.raises(ValueError, match="at least one"):
        mb.stack([])
    with pytest.raises(ValueError, match="unstack a batch first"):
        mb.stack([mb.stack(states)])
    with pytest.raises(ValueError, match="Simulation"):
        mb.batched_simulation(SCENE)
    round_trip = mb.unstack(mb.stack(states))
    assert len(round_trip) == 2 and mb.n_members(mb.stack(round_trip)) == 2
    np.testing.assert_array_equal(np.asarray(round_trip[1].u), np.asarray(states[1].u))
