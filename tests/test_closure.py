"""Tests of jaxsusp.closure: the viscosity closure of Lobry et al. 2019, section 3.3."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxsusp import closure
from jaxsusp.closure import (
    FIT_NAMES,
    TABLE3,
    ClosureParams,
    alpha0,
    check_below_jamming,
    critical_load_from_stress,
    critical_stress_from_load,
    fit_closure,
    inverse_phi_m,
    mu_eff,
    phi_m,
    viscosity,
    viscosity_vs_rate,
    viscosity_vs_stress,
)
from jaxsusp.friction import brizmer, constant, monotone_law_from_points

# Table 2 / section 3.1 of the paper: the constant-mu runs
PAPER_MU = [0.0, 0.27, 0.5, 1.0, 2.0, 5.0, 10.0]
PAPER_PHI = [0.3, 0.4, 0.45, 0.47, 0.5]


def eq32_textbook(mu, lim0, liminf, x):
    """Eq. 3.2 as printed (numpy), an independent implementation."""
    e = np.exp(-np.pi * x / 2)
    return liminf + (lim0 - liminf) * (np.exp(-x * np.arctan(mu)) - e) / (1 - e)


# ----------------------------------------------------------------------------- eq. 3.2
def test_phi_m_paper_values():
    # Section 3.3: "phi_m levels off at the value 0.625 computed from equation 3.2 for mu = 0.27"
    assert phi_m(0.27) == pytest.approx(0.625, abs=5e-4)
    # Table 3 limits, exact by construction
    assert phi_m(0.0) == 0.700
    assert phi_m(jnp.inf) == 0.546
    assert alpha0(0.0) == 1.00
    assert alpha0(jnp.inf) == 0.640


def test_eq32_matches_textbook_form():
    mu = np.array([0.0, 0.1, 0.27, 0.5, 1.0, 2.0, 5.0, 10.0, 1e3, 1e6])
    np.testing.assert_allclose(phi_m(mu), eq32_textbook(mu, 0.700, 0.546, 2.43), rtol=1e-13)
    np.testing.assert_allclose(alpha0(mu), eq32_textbook(mu, 1.00, 0.640, 1.85), rtol=1e-13)
    # decreasing in mu (figure 6)
    grid = np.logspace(-4, 6, 500)
    assert np.all(np.diff(np.asarray(phi_m(grid))) < 0)
    assert np.all(np.diff(np.asarray(alpha0(grid))) < 0)


def test_eq32_gradients_finite_at_mu_zero_and_inf():
    for f in (phi_m, alpha0):
        for mu in (0.0, 1.0, 1e300, jnp.inf):
            assert np.isfinite(jax.grad(f)(jnp.asarray(mu)))
            assert np.isfinite(jax.grad(jax.grad(f))(jnp.asarray(mu)))
            gp = jax.grad(lambda p: f(mu, p))(TABLE3)
            assert all(np.isfinite(x) for x in jax.tree.leaves(gp))
    # d phi_m/d mu at 0, closed form: -(phi0 - phiinf) X / (1 - exp(-pi X/2))
    x = 2.43
    expected = -(0.700 - 0.546) * x / (1 - math.exp(-math.pi * x / 2))
    assert jax.grad(phi_m)(0.0) == pytest.approx(expected, rel=1e-12)
    check_grads(jax.jit(phi_m), (jnp.array([0.05, 0.27, 1.0, 3.0, 20.0]),), order=2, modes=("fwd", "rev"))


def test_inverse_phi_m_round_trip_and_ends():
    mu = np.array([0.0, 1e-3, 0.27, 0.99, 1.0, 1.01, 2.0, 10.0, 1e4])
    np.testing.assert_allclose(inverse_phi_m(phi_m(mu)), mu, rtol=1e-9, atol=1e-15)
    v = np.linspace(0.547, 0.699, 50)
    np.testing.assert_allclose(phi_m(inverse_phi_m(v)), v, rtol=1e-14)
    # outside (phi_m_inf, phi_m0): the limits of eq. 3.2, with zero gradient
    assert inverse_phi_m(0.7) == 0.0 and inverse_phi_m(0.75) == 0.0
    assert inverse_phi_m(0.546) == jnp.inf and inverse_phi_m(0.5) == jnp.inf
    for v0 in (0.5, 0.546, 0.7, 0.75):
        assert jax.grad(inverse_phi_m)(v0) == 0.0
    # inverse function rule
    for m in (0.27, 2.0):
        assert jax.grad(inverse_phi_m)(phi_m(m)) == pytest.approx(1.0 / float(jax.grad(phi_m)(m)), rel=1e-9)


# ----------------------------------------------------------------------------- eq. 3.1
def test_viscosity_eq31_and_jamming():
    phi = np.array(PAPER_PHI)
    for mu in PAPER_MU:
        pm = eq32_textbook(mu, 0.700, 0.546, 2.43)
        a0 = eq32_textbook(mu, 1.00, 0.640, 1.85)
        np.testing.assert_allclose(viscosity(phi, mu), a0 / (1 - phi / pm) ** 2, rtol=1e-12)
    # at and above jamming: +inf, never nan, zero gradient
    pm = float(phi_m(1.0))
    eta = viscosity(jnp.array([pm, pm + 0.01, 0.99]), 1.0)
    assert np.all(eta == jnp.inf)
    g = jax.grad(lambda p, m: viscosity(p, m), argnums=(0, 1))(pm + 0.01, 1.0)
    assert g == (0.0, 0.0)
    assert check_below_jamming(0.5, 1.0) == pytest.approx(pm)
    with pytest.raises(ValueError, match="jamming"):
        check_below_jamming([0.5, 0.6], 1.0)
    with pytest.raises(ValueError, match="phi"):
        viscosity(1.2, 0.5)
    with pytest.raises(ValueError, match="mu"):
        viscosity(0.4, -1.0)


# ----------------------------------------------------------------------------- eqs. 3.4, 3.5
def test_mu_eff_limits():
    # eq. 3.4: plateau 0.27 at high stress, ~ (stress)^-0.35 at low stress
    assert mu_eff(1e6) == pytest.approx(0.27, rel=1e-10)
    s1, s2 = 1e-8, 1e-6
    slope = math.log(mu_eff(s2) / mu_eff(s1)) / math.log(s2 / s1)
    assert slope == pytest.approx(-0.35, abs=1e-5)
    # Fn/Lc = eta_S Gamma / 1.69 (eq. 3.5)
    assert mu_eff(1.69) == pytest.approx(float(brizmer(1.0, 1.0)), rel=1e-14)
    # phi_m(mu_eff) spans figure 13: 0.546 at low stress, 0.625 at high stress (section 3.3)
    assert phi_m(mu_eff(1e-8)) == pytest.approx(0.546, abs=1e-3)
    assert phi_m(mu_eff(1e8)) == pytest.approx(0.625, abs=5e-4)
    # finite gradients at zero and huge stress
    for s in (0.0, 1e-300, 1e300, jnp.inf):
        assert np.isfinite(jax.grad(mu_eff)(jnp.asarray(s)))
        assert np.isfinite(jax.grad(lambda x: viscosity_vs_stress(0.45, x))(jnp.asarray(s)))


def test_critical_load_section5():
    # Section 5: Sigma_c = 9.53 Pa, a1 = 16 um -> Lc = 6 pi a1^2 Sigma_c = 46 nN
    lc = critical_load_from_stress(9.53, 16e-6)
    assert lc == pytest.approx(46e-9, rel=5e-3)
    assert critical_stress_from_load(lc, 16e-6) == pytest.approx(9.53, rel=1e-14)
    with pytest.raises(ValueError):
        critical_load_from_stress(-1.0, 16e-6)


# ----------------------------------------------------------------------------- eq. 3.3
PHI_FLOW = jnp.array([0.3, 0.4, 0.45, 0.47, 0.5, 0.54])


def test_viscosity_vs_rate_is_self_consistent():
    gamma = jnp.logspace(-4, 4, 33)[:, None]
    eta = viscosity_vs_rate(PHI_FLOW, gamma)
    assert eta.shape == (33, 6)
    assert np.all(np.isfinite(eta))
    # eq. 3.3: eta(Gamma) equals the explicit closure at stress eta Gamma
    np.testing.assert_allclose(viscosity_vs_stress(PHI_FLOW, eta * gamma), eta, rtol=1e-12)
    # shear thinning for phi >= 0.4 (figure 7): eta decreases with Gamma
    assert np.all(np.diff(np.asarray(eta[:, 1:]), axis=0) < 0)
    # plateaus: high rate -> mu = 0.27 (eq. 3.4); low rate -> mu at the load-floor cap ~ inf
    np.testing.assert_allclose(viscosity_vs_rate(PHI_FLOW, 1e12), viscosity(PHI_FLOW, 0.27), rtol=1e-6)
    np.testing.assert_allclose(viscosity_vs_rate(PHI_FLOW[:5], 1e-16), viscosity(PHI_FLOW[:5], jnp.inf), rtol=1e-3)


def test_viscosity_vs_rate_yield_and_jammed_states():
    # Above phi_m_inf the suspension jams at low stress: as Gamma -> 0, eta Gamma -> the
    # yield stress sigma_y where phi_m(mu_eff(sigma_y)) = phi. Independently of the solver:
    # mu_y = inverse eq. 3.2, then Brizmer inverted, coth z = mu/0.27 -> Fn/Lc = (z/0.27)^(1/0.35).
    phi = 0.58
    m = float(inverse_phi_m(phi)) / 0.27
    sigma_y = 1.69 * (0.5 * math.log((m + 1) / (m - 1)) / 0.27) ** (1 / 0.35)
    gamma = jnp.array([1e-14, 1e-12, 1e-10, 1e-8])
    eta = viscosity_vs_rate(phi, gamma)
    assert np.all(np.isfinite(eta)) and np.all(np.diff(np.asarray(eta)) < 0)
    sigma = np.asarray(eta * gamma)
    # near yield d log eta / d log sigma ~ sigma_y/(sigma - sigma_y) ~ 1e7 amplifies round-off
    np.testing.assert_allclose(viscosity_vs_stress(phi, sigma), eta, rtol=1e-7)
    # (1 - phi/phi_m)^2 ~ Gamma near yield, so sigma - sigma_y ~ Gamma^(1/2)
    excess = sigma - sigma_y
    assert np.all(excess > 0)
    slopes = np.diff(np.log(excess)) / np.diff(np.log(np.asarray(gamma)))
    np.testing.assert_allclose(slopes, 0.5, atol=2e-3)
    # above phi_m(0.27) = 0.625 no stress lets it flow with the Brizmer law
    assert viscosity_vs_rate(0.63, 1.0) == jnp.inf
    assert jax.grad(viscosity_vs_rate)(0.63, 1.0) == 0.0
    with pytest.raises(ValueError, match="gamma"):
        viscosity_vs_rate(0.4, 0.0)


def test_flow_curve_uniqueness():
    # d log Gamma / d log(eta Gamma) = 1 - d log eta / d log sigma > 0 => one eta per Gamma.
    s = jnp.linspace(-30.0, 30.0, 1201)
    dres = jax.jit(jax.vmap(jax.grad(closure._residual), in_axes=(0, None, None, None, None)))
    law = closure._default_law(None)
    for phi in (0.0, 0.2, 0.3, 0.4, 0.5, 0.54, 0.58, 0.62):
        d = dres(s, phi, 0.0, law, TABLE3)
        finite = np.isfinite(np.asarray(closure._residual(s, phi, 0.0, law, TABLE3)))
        assert np.min(np.asarray(d)[finite]) > 0.95


def test_viscosity_vs_rate_constant_law_is_eq31():
    for mu in (0.0, 0.5, jnp.inf):
        eta = viscosity_vs_rate(PHI_FLOW, jnp.array([[1e-3], [1.0], [1e3]]), law=constant(mu))
        np.testing.assert_allclose(eta, np.broadcast_to(viscosity(PHI_FLOW, mu), (3, 6)), rtol=1e-13)


def test_viscosity_vs_rate_derivatives():
    f = jax.jit(viscosity_vs_rate)
    phi, gamma = jnp.array([0.4, 0.47, 0.5, 0.58]), jnp.array([0.02, 0.3, 5.0, 0.1])
    # log eta vs (phi, log Gamma): well scaled for the finite differences of check_grads
    log_f = jax.jit(lambda p, x: jnp.log(viscosity_vs_rate(p, jnp.exp(x))))
    check_grads(log_f, (phi, jnp.log(gamma)), order=2, modes=("fwd",), eps=1e-5)
    check_grads(log_f, (phi, jnp.log(gamma)), order=1, modes=("rev",), eps=1e-5)
    # against central differences in log Gamma, and the explicit relation
    # d log eta / d log Gamma = e / (1 - e), e = d log eta_stress / d log sigma
    lg = jnp.log(gamma)
    h = 1e-5
    dlog = jax.vmap(jax.grad(log_f, argnums=1))(phi, lg)
    fd = (jnp.log(f(phi, jnp.exp(lg + h))) - jnp.log(f(phi, jnp.exp(lg - h)))) / (2 * h)
    np.testing.assert_allclose(dlog, fd, rtol=1e-6)
    sigma = f(phi, gamma) * gamma
    e = jax.vmap(jax.grad(lambda p, x: jnp.log(viscosity_vs_stress(p, jnp.exp(x))), argnums=1))(phi, jnp.log(sigma))
    np.testing.assert_allclose(dlog, e / (1 - e), rtol=1e-9)


def test_viscosity_vs_rate_parameter_gradients():
    # gradients with respect to the closure parameters and the friction law's parameters
    loads = np.logspace(-3, 3, 9)
    law = monotone_law_from_points(loads, np.asarray(brizmer(loads, 1.0)))
    def f(p, lw):
        return jnp.sum(jnp.log(viscosity_vs_rate(PHI_FLOW, 0.5, law=lw, params=p)))
    gp, gl = jax.jit(jax.grad(f, argnums=(0, 1)))(TABLE3, law)
    h = 1e-6
    for name in ("phi_m_inf", "x_p", "alpha_inf", "stress_scale"):
        up = ClosureParams(**{**TABLE3.__dict__, name: getattr(TABLE3, name) + h})
        dn = ClosureParams(**{**TABLE3.__dict__, name: getattr(TABLE3, name) - h})
        assert getattr(gp, name) == pytest.approx(float(f(up, law) - f(dn, law)) / (2 * h), rel=1e-5)
    theta = law.params[0]
    for k in (2, 5, 8):
        e = jnp.zeros_like(theta).at[k].set(h)
        lp = type(law)(law.kind, (theta + e,) + law.params[1:])
        lm = type(law)(law.kind, (theta - e,) + law.params[1:])
        assert gl.params[0][k] == pytest.approx(float(f(TABLE3, lp) - f(TABLE3, lm)) / (2 * h), rel=1e-5, abs=1e-9)


def test_viscosity_vs_rate_no_recompilation():
    phi = jnp.array([0.4, 0.45])
    viscosity_vs_rate(phi, jnp.array([0.1, 1.0]))
    n = closure._viscosity_vs_rate._cache_size()
    viscosity_vs_rate(phi + 0.01, jnp.array([0.2, 3.0]))
    viscosity_vs_rate(phi, jnp.array([0.2, 3.0]), params=ClosureParams(x_p=2.0))
    assert closure._viscosity_vs_rate._cache_size() == n


# ----------------------------------------------------------------------------- fit of eqs. 3.1/3.2
def paper_grid():
    mu, phi = (a.ravel() for a in np.meshgrid(PAPER_MU, PAPER_PHI))
    return mu, phi, np.asarray(viscosity(phi, mu))


def table3_vector():
    return np.array([getattr(TABLE3, n) for n in FIT_NAMES])


def fitted_vector(fit, field="params"):
    return np.array([float(getattr(getattr(fit, field), n)) for n in FIT_NAMES])


def test_fit_closure_exact_data():
    mu, phi, eta = paper_grid()
    fit = fit_closure(mu, phi, eta, init=ClosureParams(0.66, 0.57, 1.5, 0.9, 0.7, 1.2))
    assert bool(fit.converged)
    np.testing.assert_allclose(fitted_vector(fit), table3_vector(), rtol=1e-6)
    assert float(fit.chi2) < 1e-12
    assert fit.params.stress_scale == 1.69


def test_fit_closure_recovers_table3_within_errors():
    mu, phi, eta = paper_grid()
    rng = np.random.default_rng(2019)
    rel = 0.03  # 3 % errors on eta
    z = []
    for _ in range(60):
        data = eta * np.exp(rel * rng.standard_normal(eta.shape))
        fit = fit_closure(mu, phi, data, eta_err=rel * data)
        assert bool(fit.converged)
        p = fitted_vector(fit)
        assert 0 < p[1] < p[0] < 1 and np.all(p[2:] > 0)  # bounds hold
        z.append((p - table3_vector()) / fitted_vector(fit, "stderr"))
    z = np.array(z)
    # first data set: every parameter within 3 reported standard errors
    assert np.all(np.abs(z[0]) < 3)
    # the reported errors are honest: z-scores have unit spread (60 fits; +-25 %)
    assert np.all((np.std(z, axis=0) > 0.75) & (np.std(z, axis=0) < 1.25))
    assert np.all(np.abs(np.mean(z, axis=0)) < 0.5)


def test_fit_closure_unweighted_errors_and_bad_input():
    mu, phi, eta = paper_grid()
    rng = np.random.default_rng(5)
    data = eta * np.exp(0.02 * rng.standard_normal(eta.shape))
    fit = fit_closure(mu, phi, data)
    weighted = fit_closure(mu, phi, data, eta_err=0.02 * data)
    # same optimum; errors from the scatter equal the weighted ones times sqrt(chi2_w/dof)
    np.testing.assert_allclose(fitted_vector(fit), fitted_vector(weighted), rtol=1e-6)
    ratio = fitted_vector(fit, "stderr") / fitted_vector(weighted, "stderr")
    np.testing.assert_allclose(ratio, math.sqrt(float(weighted.chi2) / weighted.dof), rtol=1e-5)
    assert fit.covariance.shape == (6, 6)
    with pytest.raises(ValueError, match="equal length"):
        fit_closure(mu, phi[:-1], eta)
    with pytest.raises(ValueError, match="eta"):
        fit_closure(mu, phi, -eta)
    with pytest.raises(ValueError, match="phi_m_inf < phi_m0"):
        fit_closure(mu, phi, eta, init=ClosureParams(phi_m0=0.5, phi_m_inf=0.6))
