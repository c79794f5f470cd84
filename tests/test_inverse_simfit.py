"""Simulation-based fit (inverse.simfit): forward-mode derivatives of short windows against
central finite differences with common random numbers, the ensemble error, a round-trip
recovery of Lc, the closure calibration (the 1.69 of eq. 3.4/3.5), and bad input.

Tiny scenes (N = 30, strain windows of a few 1e-2 at a fixed step) so that the default
run stays well inside the suite's budget; the stress-control identity is @slow.
"""
import dataclasses
import math

import jax.numpy as jnp
import numpy as np
import pytest

from inverse import simfit as sf
from inverse.ensemble import shear_members
from jaxsusp.closure import TABLE3, viscosity_vs_rate, viscosity_vs_stress
from jaxsusp.friction import brizmer_law, constant
from jaxsusp.scene import Scene
from jaxsusp.simulate import make_simulation

# One Simulation serves every rate-controlled point below (Gamma enters through Params).
# The step without the consistent step's options: the gradient checks below
# compare with central differences at their noise floor (cg_tol / h), and the
# coupled step's BiCGStab residual (not monotone, unlike CG's) lifts that floor
# above their 1e-4 (measured 2026-12-18: 3.5e-4 in eta at cg_tol 1e-9; 1.2e-4 in
# <mu> at 1e-12, where a pair enters the end-of-step set). The consistent step's
# own forward derivatives are checked in tests/test_consistent_step.py.
SCENE = Scene(phi=0.45, n_particles=30, mu=("brizmer",), reduced_shear_rate=1.0, dt=1e-3, consistent_step=False)
GAMMAS = (1.0, 3.0)
WINDOW, RELAX = 0.03, 0.01


@pytest.fixture(scope="module")
def ensembles():
    """Two flow-curve points (Gamma = 1 and 3), two pre-sheared members each."""
    return [sf.presheared_ensemble(SCENE.replace(reduced_shear_rate=g), 2, 0.2, seed0=10 * i)
            for i, g in enumerate(GAMMAS)]


def test_members_share_one_simulation_and_shapes(ensembles):
    a, b = ensembles
    assert a.simulation is b.simulation
    caps = {s.nbrs.idx.shape for e in ensembles for s in e.states}
    assert len(caps) == 1, caps
    # Pre-sheared to the requested strain at the scene's own Lc = 6 pi / Gamma (eq. 2.12).
    for e, g in zip(ensembles, GAMMAS):
        assert all(abs(float(s.strain) - 0.2) < 1e-9 for s in e.states)
        assert abs(float(e.params.lc) - 6 * math.pi / g) < 1e-12
        assert e.preshear_eta.shape == (2, 4) and np.all(np.isfinite(e.preshear_eta))


def test_forward_mode_matches_central_differences_with_common_random_numbers():
    """d<eta>/d ln Lc, d<eta>/d ln delta_c (and <mu>) of every member: jvp vs central
    differences from the SAME start states, h = 1e-5 in ln p, fixed dt. Agreement to
    1e-4 relative is required. The solves run at cg_tol 1e-12 here: at the package's
    1e-9 the differences' own noise floor is about cg_tol / h = 1e-4 (measured on this
    point 2026-12-18: 3.2e-4 in one entry, 1e-5 in the others, where 1e-12 gives
    1.9e-5 at most and 1.6e-7 or less in six of the eight entries)."""
    e = sf.presheared_ensemble(SCENE.replace(reduced_shear_rate=GAMMAS[1]), 2, 0.2, seed0=10, cg_tol=1e-12)
    wrt, obs = ("log_lc", "log_delta_c"), ("eta", "mu_mean")
    check = sf.finite_difference_check(e, window=WINDOW, relax=RELAX, wrt=wrt, observables=obs, h=1e-5)
    assert check.jacobian.shape == (2, 2, 2)
    # Not a trivial pass: d<eta>/d ln Lc is a sizeable fraction of <eta> (shear thinning).
    assert np.all(np.abs(check.jacobian[:, 0, 0]) > 1e-2), check.jacobian
    assert check.max_rel_error < 1e-4, check.rel_error
    assert np.all(check.mean_rel_error < 1e-4)


@pytest.mark.slow  # about 50 s (two batched programs); tests/test_members.py checks the batched members by default; keeps the default suite under 15 min
def test_batched_ensemble_gives_the_serial_values_and_derivatives(ensembles):
    """The same point with its members batched into one program (jaxsusp.members; for a
    GPU): pre-shear, window values and forward-mode Jacobians equal the serial members."""
    serial = ensembles[1]
    batched = sf.presheared_ensemble(serial.scene, 2, 0.2, seed0=10, batched=True)
    assert batched.batched and not serial.batched and batched.simulation is serial.simulation
    close = dict(rtol=1e-12, atol=1e-14)  # identical here (measured): room for another CPU's rounding
    np.testing.assert_allclose(batched.preshear_eta, serial.preshear_eta, **close)
    kw = dict(window=WINDOW, relax=RELAX, wrt=("log_lc", "log_delta_c"), observables=("eta", "mu_mean"))
    r_s, r_b = sf.window_response(serial, **kw), sf.window_response(batched, **kw)
    np.testing.assert_allclose(r_b.member_values, r_s.member_values, **close)
    np.testing.assert_allclose(r_b.member_jacobian, r_s.member_jacobian, rtol=1e-11, atol=1e-12)
    assert np.abs(r_s.member_jacobian[:, 0, 0]).min() > 1e-2  # the derivatives compared are not zeros
    np.testing.assert_array_equal(r_b.steps, r_s.steps)
    np.testing.assert_allclose(r_b.window_strain, r_s.window_strain, **close)
    assert r_b.converged == r_s.converged
    assert r_b.min_gap_over_hr == pytest.approx(r_s.min_gap_over_hr, rel=1e-12)
    for a, b in zip(r_s.states, r_b.states):
        np.testing.assert_allclose(np.asarray(a.u), np.asarray(b.u), **close)
    # The fit's re-shear between iterates runs batched too (inverse.ensemble.shear_members).
    p = sf.params_at(serial.params, ("log_lc",), np.array([0.1]))
    moved_s, eta_s = shear_members(serial.simulation, serial.states, p, 0.25, "test", False)
    moved_b, eta_b = shear_members(serial.simulation, serial.states, p, 0.25, "test", True)
    np.testing.assert_allclose(eta_b, eta_s, **close)
    np.testing.assert_allclose(np.asarray(moved_b[1].u), np.asarray(moved_s[1].u), **close)


def test_round_trip_recovers_lc_within_its_error(ensembles):
    """Targets made by the simulator at Lc = 1.5 Lc_ref from the same start states
    (common random numbers); the fit from Lc_ref recovers ln 1.5 within its reported
    error (and, being the same protocol and states, to much better than that)."""
    theta_true = np.array([math.log(1.5)])
    target = np.array([
        sf.window_response(e, sf.params_at(e.params, ("log_lc",), theta_true), WINDOW, relax=RELAX,
                           wrt=(), observables=("eta",)).value[0]
        for e in ensembles])
    # step_tol far below the statistical sigma: iterate until the protocol itself is inverted.
    fit = sf.fit_contact_parameters(ensembles, target, 0.02 * target, wrt=("log_lc",),
                                    window=WINDOW, relax=RELAX, max_iter=6, step_tol=1e-3)
    assert fit.converged
    err = abs(fit.theta[0] - theta_true[0])
    assert err < fit.stderr[0], (fit.theta, fit.stderr)
    assert err < 2e-3, fit.summary()
    assert abs(fit.lc_ratio - 1.5) < 3e-3
    # Each gradient used is checked against central differences (CRN) at the optimum.
    assert fit.gradient_check is not None
    assert max(c.max_rel_error for c in fit.gradient_check) < 1e-4
    note = fit.identifiability["log_lc"]
    assert note["sigma_log"] == pytest.approx(fit.stderr[0])
    assert note["change_for_factor_2"] == pytest.approx(2 ** note["max_abs_sensitivity"] - 1)
    # One compilation of the tangent window and of the primal advance for everything above.
    sim = ensembles[0].simulation
    assert sf._tangent_advance(sim)._cache_size() == 1
    assert sim.advance._cache_size() == 1


def test_surrogate_bookkeeping(ensembles):
    """Rate control: the reduced stress recorded is the window average of eta_S Gamma
    at the imposed Gamma = 6 pi/Lc, i.e. exactly Gamma x <eta>."""
    s = sf.flow_curve_surrogate(ensembles, WINDOW, relax=RELAX, observables=("eta", "mu_mean"))
    np.testing.assert_allclose(s.reduced_shear_rate, GAMMAS, rtol=1e-12)
    np.testing.assert_allclose(s.reduced_stress, np.asarray(GAMMAS) * s.values["eta"], rtol=1e-9)
    assert s.budget_member_strain == pytest.approx(2 * 2 * (WINDOW + RELAX))
    np.testing.assert_allclose(s.stderr["eta"], [r.stderr[0] for r in s.responses], rtol=1e-12)


def test_ensemble_error_shrinks_as_one_over_sqrt_m():
    """24 independent members (different packing seeds), one short window each: the
    standard error pooled over disjoint sub-ensembles of m = 3, 6, 12, 24 members falls
    as m^-1/2. Bounds from Monte Carlo of the same statistic (5e4 draws each) on 24
    independent normal, Student-t(3) and lognormal samples: slope in (-0.6, -0.17) with
    probability > 1 - 2e-4 (mean -0.496, sd 0.047); not dividing by sqrt(m) would give
    ~0, identical members a zero error."""
    n = 24
    e = sf.presheared_ensemble(SCENE, n, 0.0, seed0=1000)
    r = sf.window_response(e, None, 0.01, wrt=(), observables=("eta",))
    x = r.member_values[:, 0]
    assert np.unique(np.round(x, 12)).size == n  # independent members, not copies
    ms = (3, 6, 12, 24)
    pooled = []
    for m in ms:
        # The ensemble error of each disjoint sub-ensemble, as window_response reports it.
        se = [float(sf._stderr(x[k:k + m, None])[0]) for k in range(0, n, m)]
        pooled.append(math.sqrt(np.mean(np.square(se))))
    assert pooled[-1] == pytest.approx(r.stderr[0], rel=1e-12)
    slope = np.polyfit(np.log(ms), np.log(pooled), 1)[0]
    assert -0.6 < slope < -0.17, (slope, pooled)


# --------------------------------------------------------------------------- closure calibration
def _synthetic_surrogate(reduced_stress, stress_scale, law, control="stress", phi=0.45, rel_err=0.02):
    """Surrogate points made by the closure itself (eq. 3.3) at a known stress_scale."""
    closure = dataclasses.replace(TABLE3, stress_scale=stress_scale)
    sig = np.asarray(reduced_stress, float)
    eta = np.asarray(viscosity_vs_stress(phi, jnp.asarray(sig), law, closure))
    mu = np.asarray(law.mu(jnp.asarray(sig / stress_scale), 1.0))
    n = sig.size
    return sf.Surrogate(
        phi=np.full(n, phi), control=(control,) * n, reduced_shear_rate=sig / eta, reduced_stress=sig,
        laws=(law,) * n, values={"eta": eta, "mu_mean": mu},
        stderr={"eta": rel_err * eta, "mu_mean": rel_err * mu},
        jacobian={}, jacobian_stderr={}, wrt=(), responses=(), budget_member_strain=0.0, wall_s=0.0)


@pytest.mark.parametrize("control", ["stress", "rate"])
def test_calibrate_closure_recovers_stress_scale(control):
    """Points from eq. 3.3 with stress_scale = 2.5 (Brizmer law, eq. 2.11) are fitted back
    exactly, whether given as stress-controlled (viscosity_vs_stress) or rate-controlled
    points (viscosity_vs_rate at Gamma = Sigma/eta); the error follows from the weights."""
    s = _synthetic_surrogate(np.logspace(-1, 1, 5), 2.5, brizmer_law(), control=control)
    cal = sf.calibrate_closure(s, free=("stress_scale",))
    assert cal.converged
    assert cal.values[0] == pytest.approx(2.5, rel=1e-7)
    assert cal.chi2 < 1e-10
    # Linear error propagation by hand: sigma(ln s) = 1/|A|, A = (d ln eta/d ln s)/sigma_ln,
    # the derivative taken at the imposed variable: Sigma (stress) or Gamma (rate) fixed.
    h = 1e-6

    def log_eta(scale):
        closure = dataclasses.replace(TABLE3, stress_scale=scale)
        if control == "stress":
            return np.log(np.asarray(viscosity_vs_stress(0.45, jnp.asarray(s.reduced_stress), brizmer_law(), closure)))
        return np.log(np.asarray(viscosity_vs_rate(0.45, jnp.asarray(s.reduced_shear_rate), brizmer_law(), closure)))

    a = (log_eta(2.5 * math.exp(h)) - log_eta(2.5 * math.exp(-h))) / (2 * h) / 0.02
    assert cal.stderr[0] == pytest.approx(2.5 / math.sqrt(a @ a), rel=1e-4)


def test_calibrate_closure_from_mean_friction():
    """Eq. 3.4 against <mu>: mu_mean = law(eta_S Gamma / stress_scale) gives stress_scale back."""
    s = _synthetic_surrogate(np.logspace(-1, 1, 4), 1.69, brizmer_law())
    cal = sf.calibrate_closure(s, free=("stress_scale",), observable="mu_mean",
                               closure=dataclasses.replace(TABLE3, stress_scale=1.0))
    assert cal.values[0] == pytest.approx(1.69, rel=1e-7)


def test_stress_scale_not_identified_on_the_plateau():
    """At reduced stresses ~1e8 mu_eff sits on its plateau 0.27 (eq. 2.11), so the viscosity
    no longer depends on the 1.69: J^T W J is singular and the error is reported as such."""
    s = _synthetic_surrogate(np.array([1e8, 3e8, 1e9]), 1.69, brizmer_law())
    cal = sf.calibrate_closure(s, free=("stress_scale",))
    assert cal.identifiability["singular"] or cal.stderr[0] > 1e3 * cal.values[0]
    # Points on the plateau that the model cannot reach (5 % below it) push the 1.69 to
    # its bound: reported as not constrained, not as a value.
    s = dataclasses.replace(s, values={"eta": 0.95 * s.values["eta"], "mu_mean": s.values["mu_mean"]})
    cal = sf.calibrate_closure(s, free=("stress_scale",))
    assert not cal.converged and cal.identifiability["at_bound"] == ["stress_scale"]
    assert math.isinf(cal.stderr[0])


def test_calibrate_table3_with_stress_scale():
    """Two fields at once (stress_scale and phi_m_inf) from points spanning the thinning."""
    law = brizmer_law()
    true = dataclasses.replace(TABLE3, stress_scale=2.0, phi_m_inf=0.56)
    sig = np.logspace(-2, 2, 7)
    eta = np.asarray(viscosity_vs_stress(0.5, jnp.asarray(sig), law, true))
    s = sf.Surrogate(phi=np.full(7, 0.5), control=("stress",) * 7, reduced_shear_rate=sig / eta,
                     reduced_stress=sig, laws=(law,) * 7, values={"eta": eta}, stderr={"eta": 0.01 * eta},
                     jacobian={}, jacobian_stderr={}, wrt=(), responses=(), budget_member_strain=0.0, wall_s=0.0)
    cal = sf.calibrate_closure(s, free=("stress_scale", "phi_m_inf"))
    np.testing.assert_allclose(cal.values, [2.0, 0.56], rtol=1e-6)
    assert cal.closure.stress_scale == pytest.approx(2.0, rel=1e-6)


# --------------------------------------------------------------------------- bad input
def test_bad_input_errors(ensembles):
    e = ensembles[0]
    with pytest.raises(ValueError, match="dt"):
        sf.presheared_ensemble(SCENE.replace(dt=None), 2, 0.1)
    with pytest.raises(ValueError, match="n_members"):
        sf.presheared_ensemble(SCENE, 1, 0.1)
    with pytest.raises(ValueError, match="preshear_strain"):
        sf.presheared_ensemble(SCENE, 2, -0.1)
    with pytest.raises(ValueError, match="integrator"):
        sf.presheared_ensemble(SCENE.replace(integrator="adaptive"), 2, 0.1)
    with pytest.raises(ValueError, match="unknown parameter"):
        sf.window_response(e, wrt=("log_mu",))
    with pytest.raises(ValueError, match="stress-controlled"):
        sf.window_response(e, wrt=("log_stress",))
    with pytest.raises(ValueError, match="string"):
        sf.window_response(e, wrt="log_lc")
    with pytest.raises(ValueError, match="shorter than one step"):
        sf.window_response(e, window=1e-4)
    with pytest.raises(ValueError, match="observables"):
        sf.window_response(e, observables=("viscosity",))
    with pytest.raises(ValueError, match="Ensemble"):
        sf.window_response(object())
    with pytest.raises(ValueError, match="shape"):
        sf.fit_contact_parameters(ensembles, [10.0], [0.1])
    with pytest.raises(ValueError, match="> 0"):
        sf.fit_contact_parameters(ensembles, [10.0, -1.0], [0.1, 0.1])
    with pytest.raises(ValueError, match="unknown parameter"):
        sf.fit_contact_parameters(ensembles, [10.0, 10.0], [0.1, 0.1], wrt=("log_stress",))
    with pytest.raises(ValueError, match="theta0"):
        sf.fit_contact_parameters(ensembles, [10.0, 10.0], [0.1, 0.1], theta0=[0.0, 0.0])
    with pytest.raises(ValueError, match="theta_bound"):
        sf.fit_contact_parameters(ensembles, [10.0, 10.0], [0.1, 0.1], theta0=[5.0])
    with pytest.raises(ValueError, match="at least one"):
        sf.fit_contact_parameters([], [], [])
    with pytest.raises(ValueError, match="sequence of Ensemble"):
        sf.fit_contact_parameters(e, [10.0], [0.1])
    s = _synthetic_surrogate(np.logspace(-1, 1, 3), 1.69, brizmer_law())
    with pytest.raises(ValueError, match="closure fields"):
        sf.calibrate_closure(s, free=("phi_max",))
    with pytest.raises(ValueError, match="only stress_scale"):
        sf.calibrate_closure(s, free=("phi_m0",), observable="mu_mean")
    with pytest.raises(ValueError, match="cannot be fitted"):
        sf.calibrate_closure(s, free=("stress_scale", "phi_m0", "phi_m_inf", "x_p"))
    c = _synthetic_surrogate(np.logspace(-1, 1, 3), 1.69, constant(0.5))
    with pytest.raises(ValueError, match="constant friction law"):
        sf.calibrate_closure(c, observable="mu_mean")


# --------------------------------------------------------------------------- slow
@pytest.mark.slow
def test_stress_control_similarity_identity():
    """Stress control: eta_S depends on Sigma_12 and Lc only through Sigma_12/Sigma_c
    (inertia-free dynamics in strain, eq. 3.3), so d<eta>/d ln Lc = -d<eta>/d ln Sigma_12.
    Both come from forward mode and are checked against central differences (CRN).

    The identity is exact for the step with lubrication at the start geometry
    (lubrication_midpoint off: to 1e-11 measured). The default consistent step
    takes lubrication at the midpoint its warm start predicts, and the ensemble's
    states carry the guess of the reference run: the window's first step predicts
    its midpoint from velocities of the unperturbed stress, which a change of
    Sigma_12 rescales and a change of Lc does not, so the identity holds there to
    the size of that first-step error (3e-5 and 1.6e-4 measured for the two
    members). The differences need the solve to 1e-11: BiCGStab (the consistent
    step's non-symmetric springs) to 1e-9 leaves 4e-4 of noise in them at h = 1e-5."""
    scene = Scene(phi=0.45, n_particles=30, mu=("brizmer",), control="stress", reduced_stress=3.0, dt=1e-3)
    wrt = ("log_lc", "log_stress")
    for midpoint, identity_rtol in ((False, 1e-9), (True, 5e-4)):
        sim = make_simulation(scene, cg_tol=1e-11, lubrication_midpoint=midpoint)
        e = sf.presheared_ensemble(scene, 2, 0.2, seed0=50, cg_tol=1e-11, simulation=sim)
        check = sf.finite_difference_check(e, window=WINDOW, relax=RELAX, wrt=wrt, observables=("eta",))
        assert check.max_rel_error < 1e-4, (midpoint, check.max_rel_error)
        j = check.jacobian[:, 0, :]
        np.testing.assert_allclose(j[:, 0], -j[:, 1], rtol=identity_rtol, atol=1e-9 * np.abs(j).max())
        if midpoint:  # broken, if slightly, by the midpoint: the two checks differ
            assert np.max(np.abs(j[:, 0] + j[:, 1]) / np.abs(j[:, 0])) > 1e-8


# --------------------------------------------------------------------------- rheometer targets
def _one_curve(viscosity_at_4pa=1.0, viscosity_at_32pa=5.0):
    """A flow curve at phi = 0.45 in SI units: 8 stresses 0.5..64 Pa, eta0 = 0.5 Pa s, a1 = 16 um;
    viscosity 10 eta0 except the given values [Pa s] at 4 and 32 Pa; 2 % errors."""
    from inverse import flow_curves_from_arrays

    stress = 0.5 * 2.0 ** np.arange(8)
    eta = np.full(8, 5.0)
    eta[3], eta[6] = viscosity_at_4pa, viscosity_at_32pa
    return flow_curves_from_arrays(np.full(8, 0.45), stress, eta, eta0=0.5, a1=16e-6, viscosity_err=0.02 * eta)


def test_rheometer_targets_reduce_the_chosen_points():
    t = sf.rheometer_targets(_one_curve(7.0), 2.0, [(0.45, 4.2), (0.45, 60.0)])
    np.testing.assert_array_equal(t.rows, [3, 7])
    np.testing.assert_allclose(t.stress, [4.0, 64.0])
    np.testing.assert_allclose(t.reduced_stress, [2.0, 32.0])  # Sigma_12 / Sigma_c,ref
    np.testing.assert_allclose(t.target, [14.0, 10.0])  # eta / eta0
    np.testing.assert_allclose(t.target_err, [0.28, 0.2])
    scenes = t.scenes(SCENE)
    assert [s.control for s in scenes] == ["stress", "stress"]
    assert [s.reduced_stress for s in scenes] == [2.0, 32.0]
    assert all(s.reduced_shear_rate is None and s.n_particles == SCENE.n_particles for s in scenes)


@pytest.mark.parametrize("kwargs, match", [
    (dict(points=[(0.5, 4.0)]), "no flow curve at phi = 0.5"),
    (dict(points=[(0.45, 200.0)]), "within a factor 1.25"),
    (dict(points=[(0.45, 4.0), (0.45, 4.1)]), "picks row 3 twice"),
    (dict(points=[]), "at least one"),
    (dict(points=[(0.45, -1.0)]), "must be positive"),
    (dict(points=[0.45]), "pairs"),
    (dict(points=[(0.45, 4.0)], sigma_c_ref=0.0), "sigma_c_ref"),
])
def test_rheometer_targets_bad_input(kwargs, match):
    kwargs = {"sigma_c_ref": 2.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        sf.rheometer_targets(_one_curve(), kwargs["sigma_c_ref"], kwargs["points"])


@pytest.mark.slow  # about 45 s; test_round_trip_recovers_lc_within_its_error runs the same fit by default; keeps the default suite under 15 min
def test_simulation_fit_to_a_rheometer_point_returns_sigma_c_and_lc_in_si():
    """End to end in SI units, common random numbers: the 'measured' viscosity at 32 Pa is
    the simulator's own window value at Sigma_c = 3 Pa (lc_ratio 1.5 over Sigma_c,ref = 2 Pa,
    reduced stress 16 under stress control, N = 30, 2 members); the fit to that rheometer
    point returns Sigma_c = 3 Pa and Lc = 6 pi a1^2 3 Pa, to 3e-3 (a reversed lc_ratio
    would give 1.33 Pa). The reported error is large (two members, a weak window
    sensitivity): step_tol is set far below it so that the protocol itself is inverted."""
    probe = sf.rheometer_targets(_one_curve(), 2.0, [(0.45, 32.0)])
    base = SCENE.replace(control="stress", reduced_shear_rate=None, reduced_stress=1.0, dt=5e-4)
    ens = sf.presheared_ensemble(probe.scenes(base)[0], 2, 0.1, seed0=70)
    truth = sf.params_at(ens.params, ("log_lc",), np.array([math.log(1.5)]))
    eta_s = sf.window_response(ens, truth, WINDOW, relax=RELAX, wrt=(), observables=("eta",)).value[0]
    targets = sf.rheometer_targets(_one_curve(viscosity_at_32pa=0.5 * eta_s), 2.0, [(0.45, 32.0)])
    assert targets.target[0] == pytest.approx(eta_s, rel=1e-12)
    fit = sf.fit_contact_parameters([ens], targets.target, targets.target_err, wrt=("log_lc",),
                                    window=WINDOW, relax=RELAX, max_iter=8, step_tol=1e-6, check_gradients=False)
    sc, sc_err = targets.sigma_c(fit)
    assert abs(sc - 3.0) < 3e-3, fit.summary()
    lc, lc_err = targets.critical_load(fit)
    assert lc == pytest.approx(6 * math.pi * (16e-6) ** 2 * sc, rel=1e-12)
    assert lc_err == pytest.approx(lc * sc_err / sc, rel=1e-12)
