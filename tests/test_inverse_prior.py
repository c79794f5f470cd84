"""Closure constants from simulations as a prior of the rheometer fit (inverse.prior).

The data see Sigma_c only through Sigma_c x stress_scale (eq. 3.4, 3.5); a
log-normal prior on stress_scale of width s must add s^2 to var(ln Sigma_c)
exactly, leave the friction law's errors alone, and make the chain
"simulated 1.69 -> rheometer fit -> Sigma_c, Lc" cover the truth at its
reported error over seeds.
"""
import dataclasses
import json
import math
import os

import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import inverse
from inverse import ClosurePrior, build_problem, fit_flow_curves, read_closure_prior, simulate_flow_curves
from inverse import simfit as sf
from inverse.cli import main
from jaxsusp.closure import TABLE3, viscosity_vs_stress
from jaxsusp.friction import brizmer_law

HERE = os.path.dirname(__file__)
EXAMPLE = os.path.join(HERE, "..", "data", "example_flow_curves.csv")
RESULTS = os.path.join(HERE, "..", "benchmarks", "results")
SHIPPED_PRIOR = os.path.join(RESULTS, "closure_prior.json")  # fit (c): stress_scale, phi_m0, phi_m_inf
SHIPPED_SS_PRIOR = os.path.join(RESULTS, "closure_prior_table3_fixed.json")  # fit (a): stress_scale alone
SIGMA_C, LAW = 9.53, brizmer_law(0.27, 0.35)
PHI = (0.40, 0.43, 0.45, 0.47, 0.49)
STRESS = np.logspace(-1, np.log10(600.0), 24)


def _curves(seed, with_errors=True, closure=TABLE3):
    return simulate_flow_curves(sigma_c=SIGMA_C, law=LAW, phi=PHI, stress=STRESS, eta0=0.487, a1=16e-6,
                                noise=0.03, seed=seed, with_errors=with_errors, closure=closure)


def _ss_prior(value, log_width):
    return ClosurePrior(("stress_scale",), np.array([value]), np.array([[log_width**2]]), "test")


@pytest.fixture(scope="module")
def curves():
    return _curves(0)


@pytest.fixture(scope="module")
def fixed_fit(curves):
    return fit_flow_curves(curves)


@pytest.mark.parametrize("with_errors", [True, False])
def test_stress_scale_prior_adds_its_variance_to_sigma_c(with_errors, curves, fixed_fit):
    """var ln Sigma_c = var ln(Sigma_c stress_scale)_data + s^2 (the data see the product only);
    the product, mu_inf and the exponent and their errors are those of the fit with the
    1.69 held fixed; Lc's error follows Sigma_c's. With estimated errors (no error column)
    only the data rows are rescaled by their reduced chi2, not the prior's."""
    data = curves if with_errors else _curves(0, with_errors=False)
    base = fixed_fit if with_errors else fit_flow_curves(data)
    s = 0.3
    r = fit_flow_curves(data, closure_prior=_ss_prior(1.69, s))
    assert r.converged and not r.identifiability["singular"]
    assert r.sigma_c == pytest.approx(base.sigma_c, rel=1e-6)
    assert r.sigma_c_times_stress_scale_err == pytest.approx(base.sigma_c_times_stress_scale_err, rel=1e-6)
    rel0 = base.sigma_c_err / base.sigma_c
    assert r.sigma_c_err / r.sigma_c == pytest.approx(math.hypot(rel0, s), rel=1e-6)
    assert r.critical_load_err / r.critical_load == pytest.approx(math.hypot(rel0, s), rel=1e-6)
    for k in ("mu_inf", "exponent"):
        assert r.mu_law[k] == pytest.approx(base.mu_law[k], rel=1e-6)
        assert r.mu_law[k + "_err"] == pytest.approx(base.mu_law[k + "_err"], rel=1e-6)
    assert r.closure_err["stress_scale"] == pytest.approx(1.69 * s, rel=1e-6)  # the data add nothing
    assert r.chi2_prior < 1e-12 and r.dof == base.dof
    # mu at a load in newtons: same value, larger error (it inherits Lc's).
    fn = np.array([1e-8, 1e-7, 1e-6])
    (mu0, e0), (mu1, e1) = base.friction(fn), r.friction(fn)
    np.testing.assert_allclose(mu1, mu0, rtol=1e-6)
    assert np.all(e1 > 1.5 * e0)


def test_tight_prior_is_the_fit_with_those_constants_fixed(curves):
    """A prior of width 1e-7 on stress_scale and phi_m0 gives the fit with both held at
    the prior values (closure given explicitly): same Sigma_c, law and errors."""
    closure = dataclasses.replace(TABLE3, stress_scale=2.0, phi_m0=0.69)
    fixed = fit_flow_curves(curves, closure=closure)
    prior = ClosurePrior(("stress_scale", "phi_m0"), np.array([2.0, 0.69]), np.diag([1e-14, 1e-14]), "tight")
    r = fit_flow_curves(curves, closure_prior=prior)
    assert r.closure.stress_scale == pytest.approx(2.0, rel=1e-6)
    assert r.closure.phi_m0 == pytest.approx(0.69, rel=1e-6)
    for a, b in ((r.sigma_c, fixed.sigma_c), (r.sigma_c_err, fixed.sigma_c_err),
                 (r.mu_law["mu_inf"], fixed.mu_law["mu_inf"]), (r.mu_law["mu_inf_err"], fixed.mu_law["mu_inf_err"]),
                 (r.mu_law["exponent_err"], fixed.mu_law["exponent_err"])):
        assert a == pytest.approx(b, rel=1e-5)


def test_table3_prior_propagates_into_the_law(curves, fixed_fit):
    """An error on phi_m0 (Table 3) widens mu_inf's error; the data narrow phi_m0 below
    its prior width (they do see it), and the posterior stays near the truth."""
    prior = ClosurePrior(("phi_m0",), np.array([0.70]), np.array([[(0.01 / 0.70) ** 2]]), "phi_m0 +- 0.01")
    r = fit_flow_curves(curves, closure_prior=prior)
    assert r.converged
    assert r.mu_law["mu_inf_err"] > 1.2 * fixed_fit.mu_law["mu_inf_err"]
    assert r.closure_err["phi_m0"] < 0.01
    assert abs(r.closure.phi_m0 - 0.70) < 3 * r.closure_err["phi_m0"]


def test_chain_from_a_measured_stress_scale_covers_the_truth():
    """The section-5 chain (docs/physics.md, "Inversion of flow curves") end to end: data from Sigma_c = 9.53 Pa and stress_scale = 1.69;
    the 'simulations' measure stress_scale with a log-normal error of 0.3 (a seeded draw
    per data set); the fit with that prior returns Sigma_c within its own error over
    8 seeds. Bounds: |pull| < 3.5 each and mean square < 2.5 (the pulls are N(0, 1):
    P(chi2_8/8 > 2.5) = 1e-2, and the square sum here is independent of the data)."""
    rng = np.random.default_rng(7)
    pulls = []
    for seed in range(8):
        measured = 1.69 * math.exp(0.3 * rng.standard_normal())
        r = fit_flow_curves(_curves(100 + seed), closure_prior=_ss_prior(measured, 0.3))
        pulls.append(math.log(r.sigma_c / SIGMA_C) / (r.sigma_c_err / r.sigma_c))
    pulls = np.asarray(pulls)
    assert np.all(np.abs(pulls) < 3.5), pulls
    assert np.mean(pulls**2) < 2.5, pulls


def test_prior_residuals_have_correct_gradients(curves):
    """The whitened prior rows (correlated two-field prior) against finite differences."""
    cov = np.array([[0.04, 0.01], [0.01, 0.09]])
    prior = ClosurePrior(("stress_scale", "phi_m_inf"), np.array([1.5, 0.55]), cov, "correlated")
    problem = build_problem(curves, closure_prior=prior)
    assert problem.n_residuals == problem.n_data + 2
    theta = jnp.asarray([math.log(9.0), math.log(0.3), 0.0, math.log(1.6), math.log(0.56)])
    rows = problem.residuals(theta)[problem.n_data:]
    d = np.log([1.6, 0.56]) - np.log([1.5, 0.55])
    assert float(rows @ rows) == pytest.approx(d @ np.linalg.solve(cov, d), rel=1e-12)
    check_grads(problem.residuals, (theta,), order=1, modes=("fwd", "rev"))


def test_calibration_prior_round_trips_through_json(tmp_path):
    """ClosureCalibration.prior(): the calibrated value, its chi2-scaled covariance, and
    the same prior back from the JSON file (which also carries extra keys)."""
    law = brizmer_law()
    sig = np.logspace(-1, 1, 5)
    closure = dataclasses.replace(TABLE3, stress_scale=2.5)
    eta = np.asarray(viscosity_vs_stress(0.45, jnp.asarray(sig), law, closure))
    eta_noisy = eta * np.exp(0.02 * np.array([1.0, -1.0, 0.5, -0.5, 1.5]))
    sur = sf.Surrogate(phi=np.full(5, 0.45), control=("stress",) * 5, reduced_shear_rate=sig / eta_noisy,
                       reduced_stress=sig, laws=(law,) * 5, values={"eta": eta_noisy}, stderr={"eta": 0.01 * eta_noisy},
                       jacobian={}, jacobian_stderr={}, wrt=(), responses=(), budget_member_strain=0.0, wall_s=0.0)
    cal = sf.calibrate_closure(sur, free=("stress_scale",))
    scaled, raw = cal.prior(), cal.prior(scaled=False)
    assert scaled.values[0] == cal.values[0]
    assert raw.stderr[0] == pytest.approx(cal.stderr[0], rel=1e-12)
    assert scaled.stderr[0] == pytest.approx(cal.stderr_scaled[0], rel=1e-12)
    assert cal.stderr_scaled[0] > cal.stderr[0]  # chi2/dof > 1 here: the noise is 2x the stated error
    path = tmp_path / "prior.json"
    scaled.to_json(path, extra={"calibration": {"chi2": cal.chi2}})
    back = read_closure_prior(path)
    assert back.fields == scaled.fields and back.source == scaled.source
    np.testing.assert_array_equal(back.values, scaled.values)
    np.testing.assert_allclose(back.log_covariance, scaled.log_covariance, rtol=1e-15)


def test_shipped_priors_are_what_the_benchmark_fitted():
    """benchmarks/results/closure_prior.json is fit (c) of calibrate_closure.json (stress_scale
    with this simulator's phi_m(0), phi_m(inf), correlated), closure_prior_table3_fixed.json
    fit (a) (stress_scale alone), both chi2-scaled."""
    with open(os.path.join(RESULTS, "calibrate_closure.json")) as fh:
        fits = json.load(fh)["fits"]
    for path, key in ((SHIPPED_PRIOR, "c: eta, phi_m(0), phi_m(inf) free"), (SHIPPED_SS_PRIOR, "a: eta, Table 3 fixed")):
        prior = read_closure_prior(path)
        assert list(prior.fields) == fits[key]["free"]
        np.testing.assert_array_equal(prior.values, fits[key]["values"])
        np.testing.assert_allclose(prior.stderr, fits[key]["stderr_scaled"], rtol=1e-12)
    assert read_closure_prior(SHIPPED_PRIOR).log_covariance[0, 2] > 0  # stress_scale and phi_m_inf correlate


def test_unidentified_calibration_cannot_be_a_prior():
    """Points on the high-stress plateau of mu_eff, 5 % below what the closure can reach:
    stress_scale runs to its bound, its error is inf, and no prior can be made of it."""
    law = brizmer_law()
    sig = np.array([1e8, 3e8, 1e9])
    eta = 0.95 * np.asarray(viscosity_vs_stress(0.45, jnp.asarray(sig), law, TABLE3))
    sur = sf.Surrogate(phi=np.full(3, 0.45), control=("stress",) * 3, reduced_shear_rate=sig / eta,
                       reduced_stress=sig, laws=(law,) * 3, values={"eta": eta}, stderr={"eta": 0.02 * eta},
                       jacobian={}, jacobian_stderr={}, wrt=(), responses=(), budget_member_strain=0.0, wall_s=0.0)
    cal = sf.calibrate_closure(sur, free=("stress_scale",))
    assert not math.isfinite(cal.stderr[0])
    with pytest.raises(ValueError, match="not identified"):
        cal.prior()


@pytest.mark.parametrize("fields, values, cov, match", [
    (("phi_max",), [0.6], [[0.01]], "unknown closure field"),
    (("stress_scale", "stress_scale"), [1.0, 1.0], np.eye(2), "repeated"),
    (("stress_scale",), [-1.69], [[0.01]], "finite and positive"),
    (("stress_scale",), [math.nan], [[0.01]], "finite and positive"),
    (("stress_scale", "phi_m0"), [1.69], np.eye(2), "1 values for 2 fields"),
    (("stress_scale",), [1.69], [[0.01, 0.0]], "shape"),
    (("stress_scale",), [1.69], [[math.inf]], "non-finite"),
    (("stress_scale", "phi_m0"), [1.69, 0.7], [[0.01, 0.0], [0.005, 0.01]], "not symmetric"),
    (("stress_scale", "phi_m0"), [1.69, 0.7], [[0.01, 0.02], [0.02, 0.01]], "not positive definite"),
    (("stress_scale",), [1.69], [[0.0]], "not positive definite"),
])
def test_bad_priors_are_refused(fields, values, cov, match):
    with pytest.raises(ValueError, match=match):
        ClosurePrior(fields, np.asarray(values, float), np.asarray(cov, float), "bad")


def test_from_errors():
    p = ClosurePrior.from_errors({"stress_scale": (1.69, 0.169), "phi_m0": (0.7, 0.007)})
    np.testing.assert_allclose(p.log_stderr, [0.1, 0.01], rtol=1e-12)
    np.testing.assert_allclose(p.stderr, [0.169, 0.007], rtol=1e-12)
    with pytest.raises(ValueError, match="error must be finite and > 0"):
        ClosurePrior.from_errors({"stress_scale": (1.69, 0.0)})
    with pytest.raises(ValueError, match="expected \\(value, error\\)"):
        ClosurePrior.from_errors({"stress_scale": 1.69})


@pytest.mark.parametrize("content, match", [
    (None, "not found"),
    ("{not json", "not valid JSON"),
    (json.dumps({"fields": ["stress_scale"]}), "not a closure prior"),
    (json.dumps({"kind": "jaxsusp.closure_prior", "fields": ["stress_scale"], "values": [1.69]}),
     "missing key\\(s\\) \\['log_covariance'\\]"),
    (json.dumps({"kind": "jaxsusp.closure_prior", "fields": ["stress_scale"], "values": [None],
                 "log_covariance": [[0.01]]}), "finite and positive"),
])
def test_bad_prior_files_are_named(tmp_path, content, match):
    path = tmp_path / "prior.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ValueError, match=match) as err:
        read_closure_prior(path)
    assert "prior.json" in str(err.value)


def test_fit_refuses_a_prior_of_the_wrong_type(curves):
    with pytest.raises(ValueError, match="closure_prior must be an inverse.ClosurePrior"):
        fit_flow_curves(curves, closure_prior={"stress_scale": (1.69, 0.1)})


def test_cli_with_a_shipped_prior(tmp_path, capsys):
    """``jaxsusp fit --closure-prior``: FIT.json carries the prior, Sigma_c's error includes
    it (hypot with the fit without prior, whose product it shares) and so do the per-stress
    loads; a bad prior file is a clean exit 2 that names it."""
    plain, with_prior = tmp_path / "plain.json", tmp_path / "prior.json"
    assert main([EXAMPLE, "--out", str(plain), "--quiet"]) == 0
    assert main([EXAMPLE, "--out", str(with_prior), "--closure-prior", SHIPPED_SS_PRIOR]) == 0
    text = capsys.readouterr().out
    prior = read_closure_prior(SHIPPED_SS_PRIOR)
    assert f"closure prior: stress_scale = {prior.values[0]:.4g}" in text and "a factor" in text
    d0, d = json.loads(plain.read_text()), json.loads(with_prior.read_text())
    assert d["closure_prior"]["fields"] == ["stress_scale"]
    assert d["sigma_c_times_stress_scale_Pa"] == pytest.approx(d0["sigma_c_times_stress_scale_Pa"], rel=1e-6)
    assert d["sigma_c_Pa"] == pytest.approx(d0["sigma_c_times_stress_scale_Pa"] / prior.values[0], rel=1e-6)
    assert d["sigma_c_log_err"] == pytest.approx(math.hypot(d0["sigma_c_log_err"], prior.log_stderr[0]), rel=1e-6)
    fn, fn_err = np.asarray(d["per_stress"]["Fn_N"]), np.asarray(d["per_stress"]["Fn_err_N"])
    np.testing.assert_allclose(fn_err / fn, prior.stderr[0] / prior.values[0], rtol=1e-6)
    assert d0["per_stress"]["Fn_err_N"] == [0.0] * len(fn)
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main([EXAMPLE, "--out", str(tmp_path / "x.json"), "--closure-prior", str(bad)]) == 2
    assert "bad.json: not a closure prior" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_cli_with_the_simulators_own_closure_flags_the_tension(tmp_path, capsys):
    """The three-field prior (this simulator's stress_scale, phi_m(0), phi_m(inf)) on data
    made with Table 3: the data pin phi_m_inf near Table 3's 0.546, away from the
    simulator's 0.525, and the prior rows' chi2 share reports that tension (> 3 for 3 rows)."""
    out = tmp_path / "fit.json"
    assert main([EXAMPLE, "--out", str(out), "--quiet", "--closure-prior", SHIPPED_PRIOR]) == 0
    d = json.loads(out.read_text())
    assert d["closure_prior"]["fields"] == ["stress_scale", "phi_m0", "phi_m_inf"]
    assert abs(d["closure_free"]["phi_m_inf"]["value"] - 0.546) < 3 * d["closure_free"]["phi_m_inf"]["err"]
    assert d["closure_prior"]["chi2"] > 3.0
    assert d["dof"] == d["n_points"] + 3 - d["n_parameters"]


def test_public_names():
    assert inverse.ClosurePrior is ClosurePrior and inverse.read_closure_prior is read_closure_prior
