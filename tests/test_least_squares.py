"""Tests of jaxsusp.least_squares (physics-free): the shared Levenberg-Marquardt and
Laplace errors against closed forms and finite differences."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp.least_squares import (
    Damping,
    damped_step,
    laplace,
    laplace_covariance,
    levenberg_marquardt,
    limit_step,
    posterior,
    update_damping,
)


def _linear_problem(seed=0, n=40, p=3):
    rng = np.random.default_rng(seed)
    x = np.linspace(0.0, 2.0, n)
    design = np.stack([x**k for k in range(p)], axis=1)  # polynomial, (n, p)
    sigma = 0.1 + 0.05 * rng.random(n)
    y = design @ np.array([1.0, -2.0, 0.5]) + sigma * rng.standard_normal(n)
    return design, y, sigma


def test_linear_fit_matches_normal_equations():
    design, y, sigma = _linear_problem()
    a = design / sigma[:, None]
    b = y / sigma

    def rj(theta):
        return a @ theta - b, jnp.asarray(a)

    res = jax.jit(lambda t: levenberg_marquardt(rj, t, max_iter=50))(jnp.zeros(3))
    exact = np.linalg.solve(a.T @ a, a.T @ b)
    np.testing.assert_allclose(res.theta, exact, rtol=1e-8, atol=1e-10)
    assert bool(res.converged)
    post = posterior(res.jacobian, res.residuals, ("c0", "c1", "c2"))
    np.testing.assert_allclose(post.covariance, np.linalg.inv(a.T @ a), rtol=1e-8)
    assert post.chi2 == pytest.approx(float(np.sum((a @ exact - b) ** 2)), rel=1e-10)
    assert post.dof == design.shape[0] - 3
    assert post.reduced_chi2 == pytest.approx(post.chi2 / post.dof)
    assert not post.rank["singular"]
    # Errors estimated from the scatter: covariance times the reduced chi2.
    scaled = posterior(res.jacobian, res.residuals, ("c0", "c1", "c2"), rescale_rows=design.shape[0])
    np.testing.assert_allclose(scaled.covariance, post.covariance * post.reduced_chi2, rtol=1e-8)


def test_exponential_decay_recovers_parameters():
    t = np.linspace(0.0, 5.0, 30)
    truth = np.array([math.log(3.0), math.log(0.7)])  # theta = (ln A, ln k)

    def model(theta):
        return jnp.exp(theta[0]) * jnp.exp(-jnp.exp(theta[1]) * t)

    y = np.asarray(model(jnp.asarray(truth)))
    resid = lambda th: (model(th) - y) / 0.01  # noqa: E731
    rj = lambda th: (resid(th), jax.jacfwd(resid)(th))  # noqa: E731
    res = levenberg_marquardt(rj, jnp.array([0.0, 0.0]), max_iter=200)
    np.testing.assert_allclose(res.theta, truth, atol=1e-8)
    assert float(res.chi2) < 1e-12
    assert 0 < int(res.n_iter) < 200


def test_laplace_covariance_is_inverse_finite_difference_hessian():
    """At the optimum of a noisy nonlinear fit the Gauss-Newton covariance (J^T J)^-1 is
    the inverse of the Hessian of chi2/2 up to the residual-curvature term, which is
    small when the model fits: compare with a finite-difference Hessian."""
    rng = np.random.default_rng(3)
    t = np.linspace(0.0, 4.0, 200)
    y = 2.0 * np.exp(-0.8 * t) + 1e-3 * rng.standard_normal(t.size)

    def resid(th):
        return (th[0] * jnp.exp(-th[1] * t) - y) / 1e-3

    rj = lambda th: (resid(th), jax.jacfwd(resid)(th))  # noqa: E731
    res = levenberg_marquardt(rj, jnp.array([1.0, 0.5]), max_iter=200)
    half_chi2 = lambda th: 0.5 * float(jnp.sum(resid(jnp.asarray(th)) ** 2))  # noqa: E731
    theta, h = np.asarray(res.theta), 1e-5
    hess = np.zeros((2, 2))
    eye = np.eye(2) * h
    for i in range(2):
        for j in range(2):
            hess[i, j] = (half_chi2(theta + eye[i] + eye[j]) - half_chi2(theta + eye[i] - eye[j])
                          - half_chi2(theta - eye[i] + eye[j]) + half_chi2(theta - eye[i] - eye[j])) / (4 * h * h)
    post = posterior(res.jacobian, res.residuals, ("a", "k"))
    np.testing.assert_allclose(post.covariance, np.linalg.inv(hess), rtol=2e-3)


def test_bounds_are_respected():
    # Unconstrained minimum at theta = 5; the box stops it at 2.
    rj = lambda th: (th - 5.0, jnp.eye(1))  # noqa: E731
    res = levenberg_marquardt(rj, jnp.array([0.0]), lower=jnp.array([-2.0]), upper=jnp.array([2.0]),
                              max_iter=50, damping=Damping(clip=False))
    assert float(res.theta[0]) == pytest.approx(2.0, abs=1e-12)
    assert float(res.theta[0]) <= 2.0


def test_infeasible_trials_are_rejected():
    # Minimum at theta = -1, but only theta > 0 is feasible: the iterate stays positive.
    rj = lambda th: (th + 1.0, jnp.eye(1))  # noqa: E731
    res = levenberg_marquardt(rj, jnp.array([3.0]), rtol=None, max_iter=60, feasible=lambda th: th[0] > 0)
    assert 0 < float(res.theta[0]) <= 3.0
    assert int(res.n_iter) == 60


def test_singular_information_reports_null_direction():
    # r depends on theta only through theta_0 + theta_1: the difference is not identified.
    jac = np.array([[1.0, 1.0], [2.0, 2.0], [0.5, 0.5]])
    lap = laplace(jac.T @ jac, ("a", "b"))
    assert lap["singular"] and lap["unidentified"] == ["a", "b"]
    (direction,) = lap["null_directions"]
    assert abs(abs(direction["a"]) - math.sqrt(0.5)) < 1e-9
    assert direction["a"] * direction["b"] < 0
    post = posterior(jac, np.zeros(3), ("a", "b"))
    assert np.all(np.isinf(post.stderr))
    # A coordinate the residuals ignore is dead.
    lap = laplace(np.diag([4.0, 0.0]), ("a", "b"))
    assert lap["unidentified"] == ["b"] and lap["covariance"][0, 0] == pytest.approx(0.25)


def test_damping_schedule_and_step():
    d = Damping()
    assert float(update_damping(1e-3, True, d)) == pytest.approx(3e-4)
    assert float(update_damping(1e-3, False, d)) == pytest.approx(1e-2)
    assert float(update_damping(1e12, False, d)) == 1e12  # clipped
    assert float(update_damping(1e12, False, Damping(clip=False))) == 1e13
    assert float(update_damping(1e-12, True, Damping(minimum=1e-9))) == 1e-9
    # lambda -> 0: the Gauss-Newton step; batched over a leading axis.
    jac = np.array([[[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]]] * 2)
    r = np.array([[1.0, 2.0, 3.0], [0.0, 1.0, 0.0]])
    step = np.asarray(damped_step(jac, r, np.zeros(2), floor=0.0, tiny=0.0))
    for b in range(2):
        np.testing.assert_allclose(step[b], -np.linalg.lstsq(jac[b], r[b], rcond=None)[0], rtol=1e-12)
    # Large lambda: a short step along -D^-1 J^T r.
    big = np.asarray(damped_step(jac[0], r[0], 1e8))
    g = jac[0].T @ r[0]
    np.testing.assert_allclose(big * 1e8, -g / np.diag(jac[0].T @ jac[0]), rtol=1e-6)
    np.testing.assert_allclose(limit_step(np.array([4.0, -1.0]), 2.0), [2.0, -0.5])


def test_laplace_covariance_batched_matches_inverse():
    rng = np.random.default_rng(1)
    jac = rng.standard_normal((5, 10, 3))
    info = np.einsum("bni,bnj->bij", jac, jac)
    cov = np.asarray(laplace_covariance(info)[0])
    np.testing.assert_allclose(cov, np.linalg.inv(info), rtol=1e-9)
