"""Closure fit (inverse.fit): recovery, uncertainties, identifiability, gradients.

Synthetic data come from the model itself (eq. 3.3 with the paper's
Sigma_c = 9.53 Pa, Brizmer mu_inf = 0.27, exponent = 0.35, Table 3, section 5),
so the truth is known and the reported one-sigma errors can be tested by pulls.
"""
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from inverse import fit as fit_module
from inverse import (
    build_problem,
    estimate_log_scatter,
    fit_flow_curves,
    flow_curves_from_arrays,
    per_stress_jamming,
    read_flow_curves,
    simulate_flow_curves,
)
from jaxsusp.closure import ClosureParams, alpha0, critical_load_from_stress, mu_eff, phi_m, viscosity_vs_stress
from jaxsusp.contact import asperity_radius
from jaxsusp.friction import brizmer, brizmer_law

EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "data", "example_flow_curves.csv")

SIGMA_C = 9.53  # Pa, paper section 5
MU_INF, EXPONENT = 0.27, 0.35  # eq. 2.11
ETA0, A1 = 0.487, 16e-6  # Pa s, m (sections 4.1, 5)
PHI = (0.40, 0.43, 0.45, 0.47, 0.49)
STRESS = np.logspace(-1, np.log10(600.0), 24)
LAW = brizmer_law(MU_INF, EXPONENT)


def _simulate(seed, noise=0.03, with_errors=True, **kw):
    return simulate_flow_curves(sigma_c=SIGMA_C, law=LAW, phi=PHI, stress=STRESS, eta0=ETA0, a1=A1,
                                noise=noise, seed=seed, with_errors=with_errors, **kw)


def _pulls(result):
    m = result.mu_law
    return np.array([
        (result.sigma_c - SIGMA_C) / result.sigma_c_err,
        (m["mu_inf"] - MU_INF) / m["mu_inf_err"],
        (m["exponent"] - EXPONENT) / m["exponent_err"],
    ])


@pytest.fixture(scope="module")
def example_fit():
    curves = read_flow_curves(EXAMPLE)
    return curves, fit_flow_curves(curves)


# --------------------------------------------------------------------------- recovery
def test_recovery_over_seeds_with_given_errors():
    """5 noise draws: every parameter within 3 sigma of the truth, pulls of sensible
    width, chi2 consistent with n - p, optimiser converged."""
    pulls = []
    for seed in range(5):
        r = fit_flow_curves(_simulate(seed))
        assert r.converged and r.errors_given
        assert r.error_model.startswith("given")
        assert abs(r.chi2 - r.dof) < 5 * math.sqrt(2 * r.dof)
        pulls.append(_pulls(r))
    pulls = np.array(pulls)
    assert np.all(np.abs(pulls) < 3.0), pulls
    rms = math.sqrt(np.mean(pulls**2))
    assert 0.3 < rms < 1.8, (rms, pulls)


def test_recovery_with_estimated_errors():
    """Without an error column the scatter is estimated (model-free), the covariance is
    scaled by the reduced chi2, and the truth is still within 3 sigma."""
    for seed in (10, 11, 12):
        curves = _simulate(seed, with_errors=False)
        assert curves.viscosity_err is None
        assert estimate_log_scatter(curves) == pytest.approx(0.03, rel=0.25)
        r = fit_flow_curves(curves)
        assert not r.errors_given and r.error_model.startswith("estimated")
        assert "scaled by the reduced chi2" in r.error_model
        assert 0.6 < r.reduced_chi2 < 1.5
        assert np.all(np.abs(_pulls(r)) < 3.0)


def test_sigma_c_held_fixed():
    r = fit_flow_curves(_simulate(3), sigma_c=SIGMA_C)
    assert r.sigma_c_fixed and r.sigma_c == SIGMA_C and r.n_parameters == 2
    assert r.parameter_names == ("log_mu_inf", "logit_exponent")
    assert abs((r.mu_law["exponent"] - EXPONENT) / r.mu_law["exponent_err"]) < 3


# --------------------------------------------------------------------------- paper chain
def test_paper_chain_sigma_c_to_lc_to_asperity_radius(example_fit):
    """Section 5: Sigma_c = 9.53 Pa, a1 = 16 um -> Lc = 6 pi a1^2 Sigma_c = 46 nN ->
    asperity radius ~156 nm (eq. 2.4, Table 1 material E = 3 GPa, Y0 = 60 MPa, nu = 0.4)."""
    lc = float(critical_load_from_stress(SIGMA_C, A1))
    assert lc == pytest.approx(46e-9, rel=0.005)
    assert float(asperity_radius(lc, 3e9, 60e6, 0.4)) == pytest.approx(156e-9, abs=1e-9)
    # The fit of the example data (generated with Sigma_c = 9.53 Pa) carries the chain.
    curves, r = example_fit
    assert r.critical_load == pytest.approx(6 * math.pi * A1**2 * r.sigma_c, rel=1e-12)
    assert r.critical_load_err == pytest.approx(6 * math.pi * A1**2 * r.sigma_c_err, rel=1e-12)
    assert abs(r.critical_load - lc) < 3 * r.critical_load_err
    hr, hr_err = r.asperity_radius(3e9, 60e6, 0.4)
    assert abs(hr - 156.1e-9) < 3 * hr_err
    assert hr_err / hr == pytest.approx(0.5 * r.critical_load_err / r.critical_load, rel=1e-12)


def test_a1_error_propagates_to_lc():
    curves = _simulate(4)
    r0 = fit_flow_curves(curves)
    r1 = fit_flow_curves(curves, a1_err=0.8e-6)  # 5 % on a1 -> 10 % on a1^2
    rel = math.hypot(r0.sigma_c_err / r0.sigma_c, 0.1)
    assert r1.critical_load_err / r1.critical_load == pytest.approx(rel, rel=1e-9)


# --------------------------------------------------------------------------- identifiability
def test_sigma_c_and_stress_scale_are_degenerate(example_fit):
    """Eq. 3.4 sees Sigma_12/(Sigma_c stress_scale) only: with both free J^T W J is
    singular along d ln Sigma_c = -d ln stress_scale, the fit says so, and only the
    product is identified (the same value and error as with stress_scale fixed)."""
    curves, fixed = example_fit
    r = fit_flow_curves(curves, free_closure=("stress_scale",))
    ident = r.identifiability
    assert ident["singular"]
    assert set(ident["unidentified"]) == {"log_sigma_c", "log_stress_scale"}
    (direction,) = ident["null_directions"]
    assert set(direction) == {"log_sigma_c", "log_stress_scale"}
    assert abs(direction["log_sigma_c"]) == pytest.approx(1 / math.sqrt(2), abs=1e-6)
    assert direction["log_sigma_c"] == pytest.approx(-direction["log_stress_scale"], abs=1e-6)
    assert min(ident["scaled_hessian_eigenvalues"]) < 1e-12 * max(ident["scaled_hessian_eigenvalues"])
    assert "J^T W J is singular" in ident["note"]
    assert math.isinf(r.sigma_c_err) and math.isinf(r.critical_load_err)
    assert math.isinf(r.closure_err["stress_scale"])
    assert r.sigma_c_times_stress_scale == pytest.approx(fixed.sigma_c_times_stress_scale, rel=1e-6)
    assert r.sigma_c_times_stress_scale_err == pytest.approx(fixed.sigma_c_times_stress_scale_err, rel=1e-4)
    assert r.mu_law["mu_inf"] == pytest.approx(fixed.mu_law["mu_inf"], rel=1e-6)
    # Exactly flat: the loss does not change along the null direction.
    theta = jnp.asarray(r.theta)
    step = jnp.zeros_like(theta).at[r.parameter_names.index("log_sigma_c")].set(0.3)
    step = step.at[r.parameter_names.index("log_stress_scale")].set(-0.3)
    assert float(r.problem.loss(theta + step)) == pytest.approx(float(r.problem.loss(theta)), rel=1e-12)
    # The JSON carries the statement and no number for the unidentified error.
    d = json.loads(r.to_json())
    assert d["sigma_c_err_Pa"] is None and d["identifiability"]["singular"] is True
    # With stress_scale fixed (the default) the same note explains what Sigma_c means.
    assert not fixed.identifiability["singular"]
    assert "only the product Sigma_c x stress_scale is identified" in fixed.identifiability["note"]
    assert "stress_scale = 1.69 held fixed" in fixed.identifiability["note"]


# --------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("kind", ["brizmer", "monotone_and_closure"])
def test_loss_gradient_matches_finite_differences(kind):
    """Gradient of chi2/2 w.r.t. theta: forward and reverse mode against central
    differences (jax.test_util.check_grads), and component by component."""
    curves = _simulate(5)
    if kind == "brizmer":
        problem = build_problem(curves)
        theta = jnp.array([math.log(8.0), math.log(0.3), 0.2])
    else:
        problem = build_problem(curves, law="monotone", sigma_c=SIGMA_C, n_knots=5,
                                free_closure=("phi_m_inf", "x_p", "stress_scale"))
        theta = jnp.array([0.3, -0.2, 0.5, -1.0, -1.3, math.log(0.55), math.log(2.3), math.log(1.6)])
    loss = jax.jit(problem.loss)
    check_grads(loss, (theta,), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-6, rtol=1e-6)
    grad = np.asarray(jax.jit(jax.grad(problem.loss))(theta))
    h = 1e-6
    eye = np.eye(theta.size)
    fd = np.array([(float(loss(theta + h * e)) - float(loss(theta - h * e))) / (2 * h) for e in eye])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())
    assert np.all(np.isfinite(grad)) and np.all(grad != 0)


def test_fit_does_not_recompile():
    fit_flow_curves(_simulate(6))
    size = fit_module._optimise._cache_size()
    fit_flow_curves(_simulate(7))
    assert fit_module._optimise._cache_size() == size


# --------------------------------------------------------------------------- monotone law
def test_monotone_law_follows_the_truth(example_fit):
    curves, brizmer_fit = example_fit
    r = fit_flow_curves(curves, law="monotone")
    assert r.converged and r.sigma_c_fixed
    assert r.sigma_c == pytest.approx(brizmer_fit.sigma_c, rel=1e-12)
    assert "held fixed" in r.identifiability["note"]
    mu = np.asarray(r.mu_law["mu"])
    err = np.asarray(r.mu_law["mu_err"])
    assert np.all(np.diff(mu) <= 0)
    truth = np.asarray(brizmer(np.asarray(r.mu_law["fn_N"]), float(critical_load_from_stress(SIGMA_C, A1))))
    pulls = (mu - truth) / err
    # Inner knots (the end knots sit at the edges of the data and carry the
    # spline's constant extrapolation).
    assert np.all(np.abs(pulls[1:-1]) < 3.0), pulls
    assert 0.6 < r.reduced_chi2 < 1.5
    d = r.to_dict()
    assert d["mu_law"]["kind"] == "monotone" and d["mu_law"]["exponent"] is None


# --------------------------------------------------------------------------- bad input
def test_fit_rejects_apparent_rows():
    curves = read_flow_curves(EXAMPLE).replace(apparent=np.ones(120, bool))
    with pytest.raises(ValueError, match=r"120 row\(s\) are apparent rim values; apply inverse.correct_rim_values"):
        fit_flow_curves(curves)


def test_fit_rejects_unknown_law_and_field():
    curves = read_flow_curves(EXAMPLE)
    with pytest.raises(ValueError, match=r"law = 'coulomb': expected one of \('brizmer', 'monotone'\)"):
        fit_flow_curves(curves, law="coulomb")
    with pytest.raises(ValueError, match=r"free_closure: unknown closure field\(s\) \['phi_jam'\]"):
        fit_flow_curves(curves, free_closure=("phi_jam",))
    with pytest.raises(ValueError, match=r"sigma_c = -1.0 must be a positive number"):
        fit_flow_curves(curves, sigma_c=-1.0)


# --------------------------------------------------------------------------- output
def test_json_holds_the_required_fields(example_fit, tmp_path):
    curves, r = example_fit
    table = per_stress_jamming(curves, sigma_c=r.sigma_c)
    path = tmp_path / "fit.json"
    r.to_json(path, per_stress=table)
    d = json.loads(path.read_text())
    for key in ("sigma_c_Pa", "sigma_c_err_Pa", "Lc_N", "Lc_err_N", "mu_law", "correlations", "chi2",
                "n_points", "identifiability", "per_stress", "error_model"):
        assert key in d, key
    for key in ("mu_inf", "exponent", "mu_inf_err", "exponent_err"):
        assert isinstance(d["mu_law"][key], float), key
    assert d["n_points"] == 120 and d["sigma_c_Pa"] == r.sigma_c
    corr = np.array(d["correlations"]["matrix"])
    np.testing.assert_allclose(np.diag(corr), 1.0, rtol=1e-12)
    np.testing.assert_allclose(corr, corr.T, atol=1e-12)
    assert len(d["per_stress"]["phi_m"]) == table.stress.size
    assert "Sigma_c" in r.summary()


# --------------------------------------------------------------------------- per stress
def test_per_stress_noise_free_is_exact():
    """At one stress every phi shares mu_eff (eq. 3.4), so eq. 3.1 holds exactly over
    phi with alpha0(mu_eff), phi_m(mu_eff) (eq. 3.2): the per-stress fit returns them,
    and inverting phi_m returns mu_eff itself, at Fn = 6 pi a1^2 Sigma/1.69."""
    phi = np.repeat(PHI, STRESS.size)
    stress = np.tile(STRESS, len(PHI))
    eta = ETA0 * np.asarray(viscosity_vs_stress(phi, stress / SIGMA_C, LAW))
    curves = flow_curves_from_arrays(phi, stress, eta, eta0=ETA0, a1=A1, viscosity_err=0.03 * eta)
    t = per_stress_jamming(curves, sigma_c=SIGMA_C)
    mu_true = np.asarray(mu_eff(STRESS / SIGMA_C, LAW))
    np.testing.assert_allclose(t.stress, STRESS)
    np.testing.assert_allclose(t.reduced_stress, STRESS / SIGMA_C)
    np.testing.assert_allclose(t.phi_m, np.asarray(phi_m(mu_true)), rtol=1e-9)
    np.testing.assert_allclose(t.alpha0, np.asarray(alpha0(mu_true)), rtol=1e-8)
    np.testing.assert_allclose(t.chi2, 0.0, atol=1e-12)
    assert np.all(t.invertible) and np.all(t.n_phi == 5)
    np.testing.assert_allclose(t.mu_eff, mu_true, rtol=1e-6)
    np.testing.assert_allclose(t.fn, 6 * math.pi * A1**2 * STRESS / 1.69, rtol=1e-12)
    # mu_eff at Fn is the Brizmer law at Fn/Lc (figure 17's solid line).
    np.testing.assert_allclose(t.mu_eff, np.asarray(brizmer(t.fn, float(critical_load_from_stress(SIGMA_C, A1)))),
                               rtol=1e-6)


def test_per_stress_errors_have_sensible_pulls():
    for seed in (20, 21):
        t = per_stress_jamming(_simulate(seed), sigma_c=SIGMA_C)
        mu_true = np.asarray(mu_eff(t.stress / SIGMA_C, LAW))
        for est, err, truth in ((t.phi_m, t.phi_m_err, phi_m(mu_true)), (t.alpha0, t.alpha0_err, alpha0(mu_true))):
            pulls = (est - np.asarray(truth)) / err
            assert np.all(np.abs(pulls) < 4.0), pulls
            assert 0.4 < math.sqrt(np.mean(pulls**2)) < 1.6
        k = t.invertible
        assert np.all(t.mu_eff_lo[k] <= t.mu_eff[k]) and np.all(t.mu_eff[k] <= t.mu_eff_hi[k])


def test_per_stress_interpolates_between_different_grids():
    """Curves measured at different stresses: each level uses linear ln-ln
    interpolation of the curves spanning it (noise-free: small interpolation error)."""
    rows = []
    for j, p in enumerate(PHI):
        s = np.logspace(-1 + 0.05 * j, np.log10(600.0) - 0.05 * j, 30 + j)
        rows.append((np.full(s.size, p), s))
    phi = np.concatenate([r[0] for r in rows])
    stress = np.concatenate([r[1] for r in rows])
    eta = ETA0 * np.asarray(viscosity_vs_stress(phi, stress / SIGMA_C, LAW))
    curves = flow_curves_from_arrays(phi, stress, eta, eta0=ETA0, a1=A1, viscosity_err=0.03 * eta)
    inner = np.logspace(-0.5, 2.5, 24)
    # Levels outside the curves' ranges are dropped, not extrapolated.
    t = per_stress_jamming(curves, stress_levels=np.concatenate([[0.05], inner, [1e4]]))
    np.testing.assert_array_equal(t.stress, inner)
    assert np.all(t.n_phi == 5)
    truth = np.asarray(phi_m(mu_eff(inner / SIGMA_C, LAW)))
    np.testing.assert_allclose(t.phi_m, truth, atol=2e-3)


def test_per_stress_marks_the_non_invertible_window():
    """mu_eff exists only for phi_m_inf < phi_m < phi_m0 (section 5, Fn > 3 nN): with a
    closure whose phi_m_inf lies above the low-stress phi_m, those levels are not inverted."""
    t = per_stress_jamming(_simulate(22, noise=0.0, with_errors=False).replace(
        viscosity_err=0.03 * _simulate(22, noise=0.0, with_errors=False).viscosity),
        closure=ClosureParams(phi_m_inf=0.56))
    low = t.phi_m <= 0.56
    assert low.any() and (~low).any()
    assert not np.any(t.invertible[low]) and np.all(np.isnan(t.mu_eff[low]))
    assert np.all(t.invertible[~low]) and np.all(np.isfinite(t.mu_eff[~low]))


def test_per_stress_needs_three_volume_fractions():
    curves = read_flow_curves(EXAMPLE)
    two = curves.select(curves.phi <= 0.43)
    with pytest.raises(ValueError, match=r"2 volume fraction\(s\); fitting eq. 3.1 over phi needs at least 3"):
        per_stress_jamming(two)
