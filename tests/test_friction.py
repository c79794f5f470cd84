"""Tests of jaxsusp.friction: the friction laws mu(Fn) of Lobry et al. 2019, section 2.2."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxsusp import friction
from jaxsusp.friction import FrictionLaw, brizmer, brizmer_law, constant, monotone_law, monotone_law_from_points


def loglog_slope(f, x1, x2):
    return (np.log(f(x2)) - np.log(f(x1))) / (np.log(x2) - np.log(x1))


# ----------------------------------------------------------------------------- Brizmer, eq. 2.11
def test_brizmer_reference_points():
    # Eq. 2.11 of the paper evaluated (docs/physics.md, "Friction laws"): P/Lc = 1 -> 1.024,
    # P/Lc = 1000 -> 0.2713.
    assert brizmer(1.0, 1.0) == pytest.approx(1.024, abs=5e-4)
    assert brizmer(1000.0, 1.0) == pytest.approx(0.2713, abs=5e-5)
    # only the ratio Fn/Lc matters (46 nN: the paper's section 5 value of Lc)
    assert brizmer(46e-9, 46e-9) == pytest.approx(float(brizmer(1.0, 1.0)), rel=1e-14)


def test_brizmer_matches_textbook_coth():
    r = np.logspace(-6, 3, 50)
    expected = 0.27 / np.tanh(0.27 * r**0.35)
    np.testing.assert_allclose(brizmer(r, 1.0), expected, rtol=1e-13)


def test_brizmer_asymptotes():
    # high load: fully plastic plateau mu -> 0.27 (section 2.2.3)
    assert brizmer(1e8, 1.0) == pytest.approx(0.27, rel=1e-12)
    # low load: elastic regime mu ~ (Lc/Fn)^0.35, the Hertz-like slope of the paper
    f = lambda r: np.asarray(brizmer(r, 1.0))  # noqa: E731
    assert loglog_slope(f, 1e-8, 1e-6) == pytest.approx(-0.35, abs=1e-5)
    # and the Coulomb limit mu Fn -> 0 like Fn^0.65
    law = brizmer_law()
    g = lambda r: np.asarray(law.threshold(r, 1.0))  # noqa: E731
    assert loglog_slope(g, 1e-8, 1e-6) == pytest.approx(0.65, abs=1e-5)


def test_brizmer_monotone_decreasing():
    r = np.logspace(-12, 8, 2001)
    mu = np.asarray(brizmer(r, 1.0))
    assert np.all(np.diff(mu) <= 0)
    assert np.all(np.diff(mu[r < 1e3]) < 0)  # strictly, until coth rounds to 1


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_brizmer_finite_at_zero_load(dtype):
    law = brizmer_law()
    zero = jnp.zeros((), dtype)
    floor = friction.load_floor(dtype)
    cap = law.mu(zero, jnp.ones((), dtype))
    assert cap.dtype == dtype
    assert np.isfinite(cap)
    # the documented cap: mu at the load floor, ~ floor^-0.35
    assert float(cap) == pytest.approx(0.27 / np.tanh(0.27 * floor**0.35), rel=1e-5)
    assert float(cap) == pytest.approx(floor**-0.35, rel=1e-3)
    for fun in (law.mu, law.threshold):
        g = jax.grad(lambda x: fun(x, jnp.ones((), dtype)))(zero)
        assert np.isfinite(g)
        g2 = jax.grad(jax.grad(lambda x: fun(x, jnp.ones((), dtype))))(zero)
        assert np.isfinite(g2)
    assert law.threshold(zero, 1.0) == 0.0
    # gradients with respect to the law's parameters at zero load are finite too
    gl = jax.grad(lambda L: L.mu(zero, 1.0) + L.threshold(zero, 1.0))(law)
    assert all(np.isfinite(x) for x in jax.tree.leaves(gl))


def test_brizmer_huge_and_infinite_load():
    law = brizmer_law()
    for fn in (1e300, jnp.inf):
        assert law.mu(fn, 1.0) == pytest.approx(0.27, rel=1e-14)
        g = jax.grad(lambda x: law.mu(x, 1.0))(jnp.asarray(fn))
        assert np.isfinite(g)
        gl = jax.grad(lambda L: L.mu(fn, 1.0))(law)
        assert all(np.isfinite(x) for x in jax.tree.leaves(gl))
    assert law.threshold(jnp.inf, 1.0) == jnp.inf


def test_brizmer_gradients_match_finite_differences():
    law = brizmer_law()
    fn = jnp.array([1e-3, 0.1, 1.0, 10.0, 1e3])
    # in log load, so that the finite-difference step is relative
    # jitted: check_grads then differentiates compiled functions (fast)
    mu = jax.jit(lambda x: law.mu(jnp.exp(x), 1.0))
    thr = jax.jit(lambda x: law.threshold(jnp.exp(x), 1.0))
    check_grads(mu, (jnp.log(fn),), order=2, modes=("fwd", "rev"))
    check_grads(thr, (jnp.log(fn),), order=1, modes=("fwd", "rev"))
    check_grads(jax.jit(lambda lc: law.threshold(fn, lc)), (0.7,), order=1, modes=("fwd", "rev"))
    check_grads(jax.jit(lambda a, p: brizmer(fn, 1.0, a, p)), (0.27, 0.35), order=1, modes=("fwd", "rev"))


# ----------------------------------------------------------------------------- constant mu
@pytest.mark.parametrize("mu", [0.0, 0.27, 10.0, np.inf])
def test_constant_law(mu):
    law = constant(mu)
    fn = jnp.array([0.0, 1e-8, 1.0, 1e4])
    np.testing.assert_array_equal(law.mu(fn, 1.0), np.full(4, mu))
    thr = law.threshold(fn, 1.0)
    assert thr[0] == 0.0  # inf * 0 resolved to 0: no force at zero load
    np.testing.assert_array_equal(thr[1:], mu * np.asarray(fn[1:]) if np.isfinite(mu) else np.inf)
    g = jax.grad(lambda x: law.threshold(x, 1.0))(0.0)
    assert np.isfinite(g)
    gl = jax.grad(lambda L: jnp.sum(L.threshold(jnp.array([0.0, 2.0]), 1.0)))(law)
    assert jax.tree.leaves(gl)[0] == pytest.approx(2.0)


# ----------------------------------------------------------------------------- monotone law
KNOTS = np.log(np.logspace(-3, 3, 13))
_jit_mu = jax.jit(lambda law, fn: law.mu(fn, 1.0))
_jit_grad_threshold = jax.jit(jax.grad(lambda law, fn: jnp.sum(law.threshold(fn, 1.0))))


@pytest.mark.parametrize("seed", range(5))
def test_monotone_law_any_theta_is_valid(seed):
    rng = np.random.default_rng(seed)
    theta = rng.normal(0.0, 3.0, KNOTS.shape)
    theta[rng.integers(0, 13, 3)] = rng.choice([-40.0, 40.0], 3)  # extreme but real values
    mu_min = 0.05
    law = monotone_law(theta, KNOTS, mu_min)
    fn = jnp.concatenate([jnp.zeros(1), jnp.logspace(-6, 6, 4001)])
    mu = np.asarray(_jit_mu(law, fn))
    assert np.all(np.isfinite(mu))
    assert np.all(mu > mu_min)
    assert np.all(np.diff(mu) <= 1e-12 * mu[:-1])  # non-increasing in load
    # constant extrapolation beyond the knots, finite at zero load
    assert mu[0] == pytest.approx(mu[1], rel=1e-14)
    assert law.mu(1e9, 1.0) == pytest.approx(float(law.mu(np.exp(KNOTS[-1]), 1.0)), rel=1e-14)
    g = _jit_grad_threshold(law, fn)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))


def test_monotone_law_is_c1_in_log_load():
    rng = np.random.default_rng(7)
    law = monotone_law(rng.normal(size=KNOTS.shape), KNOTS, 0.05)
    dmu = jax.jit(jax.grad(lambda x: law.mu(jnp.exp(x), 1.0)))
    for k in KNOTS[1:-1]:
        left, right = dmu(k - 1e-9), dmu(k + 1e-9)
        assert left == pytest.approx(float(right), abs=1e-6)
    # zero slope at the ends: C1 join with the constant extrapolation
    assert dmu(KNOTS[0] + 1e-12) == pytest.approx(0.0, abs=1e-9)
    assert dmu(KNOTS[-1] - 1e-12) == pytest.approx(0.0, abs=1e-9)


def test_monotone_law_from_brizmer_points():
    loads = np.exp(KNOTS)
    target = np.asarray(brizmer(loads, 1.0))
    law = monotone_law_from_points(loads * 46e-9, target, lc=46e-9)
    np.testing.assert_allclose(_jit_mu(law, loads), target, rtol=1e-12)
    # between interior knots the monotone cubic stays close to eq. 2.11 (half a
    # decade spacing); the end intervals are flattened by the zero end slopes
    fn = np.exp(np.linspace(KNOTS[1], KNOTS[-2], 301))
    np.testing.assert_allclose(_jit_mu(law, fn), brizmer(fn, 1.0), rtol=1e-2)


def test_monotone_law_from_points_with_flat_segment():
    loads = np.array([0.1, 1.0, 10.0, 100.0])
    mu = np.array([1.0, 0.5, 0.5, 0.3])
    law = monotone_law_from_points(loads, mu, mu_min=0.1)
    np.testing.assert_allclose(_jit_mu(law, loads), mu, atol=1e-8)
    x = np.linspace(1.0, 10.0, 50)
    np.testing.assert_allclose(_jit_mu(law, x), 0.5, atol=1e-8)  # PCHIP keeps the flat part flat


def test_monotone_law_gradients_match_finite_differences():
    rng = np.random.default_rng(3)
    theta = jnp.asarray(rng.normal(size=KNOTS.shape))
    fn = jnp.array([0.0, 2e-3, 0.05, 0.9, 3.3, 400.0, 5e3])

    @jax.jit
    def f(th, x):
        return monotone_law(th, KNOTS, 0.05).threshold(x, 1.0)

    check_grads(lambda th: f(th, fn), (theta,), order=1, modes=("fwd", "rev"))
    check_grads(lambda x: f(theta, jnp.exp(x)), (jnp.log(fn[1:]),), order=1, modes=("fwd", "rev"))


# ----------------------------------------------------------------------------- pytree, jit, errors
def test_law_is_a_pytree_with_static_kind():
    law = brizmer_law()
    leaves, treedef = jax.tree.flatten(law)
    assert len(leaves) == 2
    assert jax.tree.unflatten(treedef, leaves).kind == "brizmer"
    doubled = jax.tree.map(lambda x: 2 * x, law)
    assert isinstance(doubled, FrictionLaw) and doubled.kind == "brizmer"


def test_jit_vmap_and_no_recompilation():
    traces = []

    @jax.jit
    def total_threshold(law, fn):
        traces.append(1)
        return jnp.sum(law.threshold(fn, 1.0))

    fn = jnp.linspace(0.0, 5.0, 64)
    a = total_threshold(brizmer_law(), fn)
    b = total_threshold(brizmer_law(0.3, 0.4), fn + 1.0)
    assert len(traces) == 1
    assert a != b
    # a different kind is a different static structure: one new trace, by design
    total_threshold(constant(0.5), fn)
    assert len(traces) == 2
    batched = jax.vmap(lambda m: brizmer(fn, 1.0, m))(jnp.array([0.2, 0.27]))
    assert batched.shape == (2, 64)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="mu"):
        constant(-0.1)
    with pytest.raises(ValueError, match="exponent"):
        brizmer_law(exponent=1.5)
    with pytest.raises(ValueError, match="mu_inf"):
        brizmer_law(mu_inf=0.0)
    with pytest.raises(ValueError, match="increasing"):
        monotone_law(np.zeros(3), np.array([0.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="shape"):
        monotone_law(np.zeros(2), np.array([0.0, 1.0, 2.0]))
    with pytest.raises(ValueError, match="non-increasing"):
        monotone_law_from_points([1.0, 2.0], [0.3, 0.5])
    with pytest.raises(ValueError, match="mu_min"):
        monotone_law_from_points([1.0, 2.0], [0.5, 0.3], mu_min=0.4)
    with pytest.raises(ValueError, match="kind"):
        FrictionLaw("coulomb", (0.3,)).mu(1.0, 1.0)
