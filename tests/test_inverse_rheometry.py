"""Rheometry of section 4: Mooney-Rabinowitsch (eq. 4.2) and the Shields number (eq. 4.1)."""
import os

import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from inverse import (
    correct_rim_values,
    flow_curves_from_arrays,
    log_slope,
    mooney_rabinowitsch,
    parallel_plate_rim_stress,
    read_flow_curves,
    settling_flags,
    shields_number,
    simulate_flow_curves,
)
from jaxsusp.closure import viscosity_vs_stress
from jaxsusp.friction import brizmer_law

EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "data", "example_flow_curves.csv")


# --------------------------------------------------------------------------- Mooney-Rabinowitsch
@pytest.mark.parametrize("n", [0.3, 0.6, 1.0, 1.5])
def test_power_law_rim_viscosity_is_exact(n):
    """tau = K gammadot^n: sigma_R = 4 int_0^1 K (g s)^n s^2 ds = 4 K g^n/(n + 3), so
    eta_mes = 4/(n + 3) K g^(n-1), and eq. 4.2 gives back eta = K g^(n-1) exactly
    (dln eta_mes/dln g = n - 1; the local quadratic slope is exact on a line)."""
    K = 2.5
    gd = np.logspace(-2, 3, 17)
    eta_mes = 4.0 / (n + 3.0) * K * gd ** (n - 1.0)
    np.testing.assert_allclose(mooney_rabinowitsch(gd, eta_mes), K * gd ** (n - 1.0), rtol=1e-12)


@pytest.mark.parametrize("n", [0.3, 1.0, 1.5])
def test_parallel_plate_forward_model_on_power_law(n):
    K = 2.5
    gd = np.logspace(-2, 3, 9)
    sigma_r = parallel_plate_rim_stress(jnp.asarray(gd), lambda g: K * g**n, n_nodes=64)
    # s^(2+n) is not a polynomial for non-integer n: Gauss-Legendre converges algebraically.
    np.testing.assert_allclose(sigma_r, 4.0 * K * gd**n / (n + 3.0), rtol=1e-7 if n != 1.0 else 1e-13)


def _carreau(g):
    return g * (0.1 + 1.0 / (1.0 + g**2) ** 0.3)


def test_mooney_rabinowitsch_converges_at_second_order_on_a_carreau_fluid():
    """Apparent curve of a Carreau-like fluid by quadrature, corrected by eq. 4.2: the
    error of the local-quadratic slope falls as h^2 with the spacing h (log-log slope ~2)."""
    errors = []
    densities = np.array([8, 16, 32])
    for per_decade in densities:
        gd = np.logspace(-2, 2, 4 * per_decade + 1)
        sigma_r = np.asarray(parallel_plate_rim_stress(jnp.asarray(gd), _carreau, n_nodes=128))
        eta = mooney_rabinowitsch(gd, sigma_r / gd)
        errors.append(np.max(np.abs(eta / (_carreau(gd) / gd) - 1.0)))
    slopes = -np.diff(np.log(errors)) / np.diff(np.log(densities))
    assert errors[0] < 1e-2
    assert np.all((slopes > 1.7) & (slopes < 2.3)), slopes


def test_log_slope_exact_on_quadratics_and_gradients():
    x = jnp.asarray(np.sort(np.random.default_rng(0).uniform(-3, 3, 12)))
    y = 0.7 - 1.3 * x + 0.4 * x**2
    np.testing.assert_allclose(log_slope(x, y, window=5), -1.3 + 0.8 * x, atol=1e-11)
    check_grads(lambda yy: log_slope(x, yy, window=5), (y,), order=1, modes=("fwd", "rev"))


def test_log_slope_does_not_recompile():
    x = jnp.linspace(0.0, 1.0, 11)
    log_slope(x, x**2, window=5)
    size = log_slope._cache_size()
    log_slope(x, jnp.sin(x), window=5)
    assert log_slope._cache_size() == size


def test_mooney_rabinowitsch_rejects_a_non_monotone_rate():
    gd = np.array([1.0, 2.0, 1.5, 3.0, 4.0])
    with pytest.raises(ValueError, match=r"point 3: the rim shear rate must be strictly increasing"):
        mooney_rabinowitsch(gd, np.ones(5))


def test_mooney_rabinowitsch_bad_window():
    with pytest.raises(ValueError, match=r"window = 4 must be an odd integer >= 3"):
        mooney_rabinowitsch(np.arange(1.0, 6.0), np.ones(5), window=4)


def test_correct_rim_values_recovers_the_model_curve():
    """Noise-free apparent rim values of the closure model (paper's parameters), corrected
    by eq. 4.2, match the true flow curve at the corrected stresses; uncorrected they
    are off by up to ~4 %."""
    law = brizmer_law(0.27, 0.35)
    apparent = simulate_flow_curves(sigma_c=9.53, law=law, phi=(0.40, 0.49), stress=np.logspace(-1, np.log10(600), 24),
                                    eta0=0.487, a1=16e-6, noise=0.0, apparent=True)
    assert np.all(apparent.apparent)
    true = correct_rim_values(apparent)
    assert not np.any(true.apparent)
    np.testing.assert_array_equal(true.shear_rate, apparent.shear_rate)
    model = 0.487 * np.asarray(viscosity_vs_stress(true.phi, true.stress / 9.53, law))
    before = np.abs(apparent.viscosity / (0.487 * np.asarray(viscosity_vs_stress(
        apparent.phi, apparent.stress / 9.53, law))) - 1)
    after = np.abs(true.viscosity / model - 1)
    assert before.max() > 0.02
    assert after.max() < 3e-3


def test_correct_rim_values_touches_only_apparent_rows():
    phi = np.repeat([0.40, 0.45], 6)
    stress = np.tile(np.logspace(0, 2, 6), 2)
    eta = np.tile(5.0 * np.logspace(0, 2, 6) ** -0.2, 2)
    err = 0.03 * eta
    apparent = np.repeat([True, False], 6)
    c = flow_curves_from_arrays(phi, stress, eta, eta0=0.487, a1=16e-6, viscosity_err=err, apparent=apparent)
    d = correct_rim_values(c)
    # eta_mes ~ sigma^-0.2 -> gammadot ~ sigma^1.2, dln eta/dln gammadot = -1/6: factor 1 - 1/24.
    np.testing.assert_allclose(d.viscosity[:6], eta[:6] * (1 - 1 / 24), rtol=1e-12)
    np.testing.assert_allclose(d.viscosity_err[:6], err[:6] * (1 - 1 / 24), rtol=1e-12)
    np.testing.assert_allclose(d.stress[:6], stress[:6] * (1 - 1 / 24), rtol=1e-12)
    np.testing.assert_array_equal(d.viscosity[6:], eta[6:])
    np.testing.assert_array_equal(d.stress[6:], stress[6:])


def test_correct_rim_values_rejects_non_monotone_flow_curve():
    stress = np.logspace(0, 2, 6)
    eta = stress / np.array([1.0, 2.0, 3.0, 2.5, 5.0, 6.0])  # shear rate falls at row 4
    c = flow_curves_from_arrays(np.full(6, 0.4), stress, eta, eta0=0.487, a1=16e-6, apparent=np.ones(6, bool),
                                check_units=False)
    with pytest.raises(ValueError, match=r"row 4: apparent rim shear rate 2.5 1/s does not increase along the "
                                         r"flow curve at phi = 0.4"):
        correct_rim_values(c)


# --------------------------------------------------------------------------- Shields
def test_shields_number_paper_value():
    """Section 4.1: 40 um PS spheres (a = 20 um), Delta_rho = 1044 - 972 = 72 kg/m^3:
    "Sh = 1 for tau = 0.03 Pa" (2 a Delta_rho g = 0.0282 Pa, which the paper rounds)."""
    a, drho = 20e-6, 72.0
    tau_1 = 2 * a * drho * 9.80665
    assert float(shields_number(tau_1, a, drho)) == pytest.approx(1.0, rel=1e-14)
    assert tau_1 == pytest.approx(0.03, rel=0.1)
    # The lowest stress of the experiments, 0.1 Pa, has Sh ~ 3.5.
    assert float(shields_number(0.1, a, drho)) == pytest.approx(3.54, abs=0.01)


def test_settling_flags_on_the_example():
    c = read_flow_curves(EXAMPLE)
    flags = settling_flags(c, sh_min=10.0)
    # Sh < 10 below 10 x 0.02824 = 0.282 Pa: 0.1, 0.146, 0.213 Pa at each of 5 phi.
    assert flags.sum() == 15
    assert c.stress[flags].max() < 0.2824 < c.stress[~flags].min()


def test_settling_flags_need_density_difference():
    c = read_flow_curves(EXAMPLE).replace(delta_rho=None)
    with pytest.raises(ValueError, match=r"the density difference is unknown"):
        settling_flags(c)
