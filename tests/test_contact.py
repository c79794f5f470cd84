"""Tests of jaxsusp.contact: the single-asperity contact law of Lobry et al. 2019,
section 2.2 (eqs 2.3-2.10). Paper numbers are cited where used; conftest enables x64.

Units: material functions in SI; the force law in the simulator's style of units
(hr = 1, delta_c/hr = 0.05 as in Table 2, Lc = 1)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxsusp import contact

# Table 1 of the paper (polystyrene): E, Y0, nu and hr = 5e-3 * 20 um = 100 nm.
E_PS, Y0_PS, NU_PS, HR_TABLE1 = 3.0e9, 60.0e6, 0.4, 100e-9
LC, DC, HR = 1.0, 0.05, 1.0          # Table 2: delta_c/hr = 5e-2
DTYPES = [jnp.float32, jnp.float64]

# One compiled executable per signature is much cheaper here than op-by-op eager
# dispatch; input validation (eager only) is tested on the contact.* functions.
jit_critical_load = jax.jit(contact.critical_load)
jit_asperity_radius = jax.jit(contact.asperity_radius)
jit_wall_factor = jax.jit(contact.wall_factor)
jit_normal_force = jax.jit(contact.normal_force)
jit_normal_stiffness = jax.jit(contact.normal_stiffness)
jit_tangential_stiffness = jax.jit(contact.tangential_stiffness)
jit_coulomb_threshold = jax.jit(contact.coulomb_threshold)
jit_spring_slider = jax.jit(contact.spring_slider)
jit_tangential_update = jax.jit(contact.tangential_update)
jit_tangential_force = jax.jit(contact.tangential_force)
jit_tangential_rate = jax.jit(contact.tangential_rate)


def _fn(d, lc=LC, dc=DC, hr=HR):
    return jit_normal_force(d, lc, dc, hr)


def _paper_law_numpy(x, nu=NU_PS):
    """Eqs 2.3 / 2.8 without the wall, written directly in NumPy (x = delta/delta_c)."""
    beta = 0.174 + 0.08 * nu
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        plastic = x ** 1.5 * (1.0 - np.exp(1.0 / (1.0 - x ** beta)))
    return np.where(x <= 0, 0.0, np.where(x <= 1, np.abs(x) ** 1.5, plastic))


def _ulp_neighbours(x, dtype):
    """x rounded to dtype and its two neighbouring floats (-1 ulp, +1 ulp)."""
    t = np.dtype(dtype).type
    x = t(x)
    return [np.nextafter(x, t(-np.inf)), x, np.nextafter(x, t(np.inf))]


def _assert_finite_with_grads(f, cases):
    """Scalar f and its gradient w.r.t. every argument are finite at every case.

    cases: list of argument tuples (same shapes and dtypes); evaluated in one
    jit(vmap) call to keep the test fast."""
    batched = [jnp.stack([jnp.asarray(c[i]) for c in cases]) for i in range(len(cases[0]))]
    value_and_grads = jax.vmap(jax.value_and_grad(f, argnums=tuple(range(len(batched)))))
    value, grads = jax.jit(value_and_grads)(*batched)
    for out in (value, *grads):
        ok = np.isfinite(np.asarray(out)).reshape(len(cases), -1).all(axis=1)
        assert ok.all(), [cases[k] for k in np.flatnonzero(~ok)]


# --------------------------------------------------------------------------
# Material -> Lc, delta_c (eqs 2.4-2.7)
# --------------------------------------------------------------------------
def test_table1_critical_load_and_overlap():
    # Table 1 quotes one significant figure: "Lc ~ 20 nN", "delta_c/hr ~ 1e-2".
    # One-figure rounding of 20 nN covers [15, 25) nN; "~1e-2" is an order of
    # magnitude, taken as [5e-3, 2e-2]. (Evaluated: 18.87 nN, 8.54e-3.)
    lc, dc = jit_critical_load(E_PS, Y0_PS, NU_PS, HR_TABLE1)
    assert 15e-9 <= float(lc) < 25e-9
    assert 5e-3 <= float(dc) / HR_TABLE1 <= 2e-2


def test_section5_asperity_radius_and_round_trips():
    # Section 5: Lc = Sigma_c 6 pi a1^2 = 46 nN, with the Table 1 material and
    # eq 2.4, gives R_exp ~ 156 nm (three figures quoted: tolerance 0.5 nm).
    hr = jit_asperity_radius(46e-9, E_PS, Y0_PS, NU_PS)
    assert abs(float(hr) - 156e-9) < 0.5e-9
    lc, _ = jit_critical_load(E_PS, Y0_PS, NU_PS, hr)
    np.testing.assert_allclose(lc, 46e-9, rtol=1e-13)
    lc1, _ = jit_critical_load(E_PS, Y0_PS, NU_PS, HR_TABLE1)
    np.testing.assert_allclose(jit_asperity_radius(lc1, E_PS, Y0_PS, NU_PS), HR_TABLE1, rtol=1e-13)
    # float32 round trip
    f32 = [np.float32(v) for v in (46e-9, E_PS, Y0_PS, NU_PS)]
    hr32 = jit_asperity_radius(*f32)
    assert hr32.dtype == jnp.float32
    lc32, _ = jit_critical_load(f32[1], f32[2], f32[3], hr32)
    np.testing.assert_allclose(lc32, 46e-9, rtol=2e-6)


@pytest.mark.parametrize("nu", [0.2, 0.3, 0.4, 0.5])
def test_critical_values_are_hertz_yield_inception(nu):
    # Independent check of where every factor enters (2.4, 2.5): with the two-body
    # modulus E* = E / (2 (1 - nu^2)) and R* = hr (section 2.2.3), the Hertz maximum
    # pressure (2 E*/pi) (delta/R)^(1/2) equals C_nu Y0 at delta_c / dcbar, and
    # Lc / Lcbar is the Hertz load (4/3) E* R^(1/2) (delta_c/dcbar)^(3/2).
    E, Y0, hr = 3e9, 60e6, 100e-9
    lc, dc = jit_critical_load(E, Y0, nu, hr)
    e_star = E / (2 * (1 - nu**2))
    lc_bar = 8.88 * nu - 10.13 * (nu**2 + 0.089)
    dc_bar = 6.82 * nu - 7.83 * (nu**2 + 0.0586)
    d_hertz = float(dc) / dc_bar
    np.testing.assert_allclose(2 * e_star / math.pi * math.sqrt(d_hertz / hr),
                               (1.234 + 1.256 * nu) * Y0, rtol=1e-13)
    np.testing.assert_allclose(float(lc) / lc_bar, 4 / 3 * e_star * math.sqrt(hr) * d_hertz**1.5,
                               rtol=1e-13)


def test_critical_load_gradients():
    # Lc ~ hr^2 and delta_c ~ hr: d ln Lc / d ln hr = 2, d ln delta_c / d ln hr = 1.
    dlc = jax.grad(lambda h: jnp.log(jit_critical_load(E_PS, Y0_PS, NU_PS, jnp.exp(h))[0]))
    ddc = jax.grad(lambda h: jnp.log(jit_critical_load(E_PS, Y0_PS, NU_PS, jnp.exp(h))[1]))
    np.testing.assert_allclose(dlc(jnp.log(HR_TABLE1)), 2.0, rtol=1e-12)
    np.testing.assert_allclose(ddc(jnp.log(HR_TABLE1)), 1.0, rtol=1e-12)
    # Lc ~ Y0^3 / E^2 at fixed nu.
    dly = jax.grad(lambda y: jnp.log(jit_critical_load(E_PS, jnp.exp(y), NU_PS, HR_TABLE1)[0]))
    dle = jax.grad(lambda e: jnp.log(jit_critical_load(jnp.exp(e), Y0_PS, NU_PS, HR_TABLE1)[0]))
    np.testing.assert_allclose(dly(jnp.log(Y0_PS)), 3.0, rtol=1e-12)
    np.testing.assert_allclose(dle(jnp.log(E_PS)), -2.0, rtol=1e-12)

    # Order-1 quantities so that check_grads' finite steps are meaningful.
    def scaled(e, y, nu, h):
        lc, dc = jit_critical_load(e * 1e9, y * 1e7, nu, h * 1e-7)
        return lc * 1e8, dc * 1e9, jit_asperity_radius(lc, e * 1e9, y * 1e7, nu) * 1e7

    check_grads(jax.jit(scaled), (3.0, 6.0, 0.4, 1.0), order=1, modes=["fwd", "rev"])


def test_material_input_errors():
    with pytest.raises(ValueError, match="E"):
        contact.critical_load(-1.0, Y0_PS, NU_PS, HR_TABLE1)
    with pytest.raises(ValueError, match="hr"):
        contact.critical_load(E_PS, Y0_PS, NU_PS, 0.0)
    for nu in (0.05, 0.6):      # Lcbar(0.05) < 0; nu > 0.5 unphysical
        with pytest.raises(ValueError, match="nu"):
            contact.critical_load(E_PS, Y0_PS, nu, HR_TABLE1)
    with pytest.raises(ValueError, match="Lc"):
        contact.asperity_radius(-46e-9, E_PS, Y0_PS, NU_PS)


# --------------------------------------------------------------------------
# Normal force (eqs 2.3, 2.8) and the wall
# --------------------------------------------------------------------------
def test_elastic_branch_is_hertzian_power_law():
    # Eq 2.3: Fn = Lc (delta/delta_c)^(3/2); log-log slope 1.5 over six decades.
    x = np.logspace(-6, 0, 25)
    fn = _fn(x * DC)
    slope = np.polyfit(np.log(x), np.log(np.asarray(fn)), 1)[0]
    assert abs(slope - 1.5) < 1e-10
    np.testing.assert_allclose(_fn(DC), LC, rtol=1e-15)
    assert float(_fn(0.0)) == 0.0 and float(_fn(-0.3)) == 0.0


def test_plastic_branch_matches_eq_2_8_and_is_softer():
    x = np.array([1.2, 1.5, 2.0, 3.0, 5.0, 10.0, 14.0])     # delta/hr <= 0.7
    fn = np.asarray(_fn(x * DC))
    np.testing.assert_allclose(fn, LC * _paper_law_numpy(x), rtol=1e-12)
    assert np.all(fn < LC * x**1.5)                           # "the normal force is softer"
    # figure 2 (dashed line) at delta/hr = 0.7 with delta_c/hr = 0.05: Fn/Lc ~ 39
    assert 30 < fn[-1] < 50


def test_continuity_at_delta_c_is_smooth():
    # (2.8) -> (2.3) as x -> 1+: exp(1/(1 - x^beta)) = exp(-1/u) is flat at u = 0+,
    # so the junction is C-infinity. Check value, slope and curvature both sides.
    d1 = jax.grad(_fn)
    d2 = jax.grad(d1)
    d3 = jax.grad(d2)
    # derivatives of Lc (delta/delta_c)^(3/2), the limit from both sides
    eps = np.array([1e-9, 1e-6, 1e-3, 1e-2])
    x = np.concatenate([1 - eps, 1 + eps])
    hertz = [x**1.5, 1.5 * x**0.5 / DC, 0.75 * x**-0.5 / DC**2, -0.375 * x**-1.5 / DC**3]
    for deriv, exact in zip((_fn, d1, d2, d3), hertz):
        np.testing.assert_allclose(jax.jit(jax.vmap(deriv))(x * DC), LC * exact, rtol=1e-12)
    # the plastic correction is invisible (< 1e-14 relative) up to x = 1.15
    x = np.linspace(1.0 + 1e-9, 1.15, 50)
    np.testing.assert_allclose(_fn(x * DC), LC * x**1.5, rtol=1e-14)


@pytest.mark.parametrize("dtype", DTYPES)
def test_branch_point_one_ulp(dtype):
    p = (dtype(LC), dtype(DC), dtype(HR))
    d = np.array(_ulp_neighbours(DC, dtype))
    fn = _fn(d, *p)
    assert fn.dtype == dtype
    np.testing.assert_allclose(fn, 1.0, rtol=10 * np.finfo(dtype).eps)
    slope = jax.vmap(jax.grad(_fn), in_axes=(0, None, None, None))(d, *p)
    np.testing.assert_allclose(slope, 1.5 / DC, rtol=10 * np.finfo(dtype).eps)
    _assert_finite_with_grads(_fn, [(x, *p) for x in d])


def test_wall_is_exactly_one_below_onset():
    xh = np.concatenate([np.linspace(-1.0, contact.WALL_ONSET, 201), [0.7]])
    w = np.asarray(jit_wall_factor(xh * HR, HR))
    assert np.all(w == 1.0)
    np.testing.assert_allclose(_fn(xh * HR), LC * _paper_law_numpy(xh * HR / DC), rtol=1e-13)
    assert float(jax.grad(jit_wall_factor)(0.7 * HR, HR)) == 0.0


def test_wall_is_c1_at_onset():
    # One-sided finite-difference slopes of Fn at 0.7 hr agree; the wall's own
    # right slope -> 0 (it is flat: exp(-1/t)).
    d0 = 0.7 * HR
    for h in (1e-4, 1e-5, 1e-6):
        left = (_fn(d0) - _fn(d0 - h)) / h
        right = (_fn(d0 + h) - _fn(d0)) / h
        assert abs(float(right - left)) < 10 * h * abs(float(jax.grad(jax.grad(_fn))(d0))) + 1e-8
    np.testing.assert_allclose(jax.grad(_fn)(d0 + 1e-3 * HR), jax.grad(_fn)(d0 - 1e-3 * HR), rtol=2e-3)
    assert float(jax.grad(jit_wall_factor)(d0 + 1e-3 * HR, HR)) < 1e-30


def test_wall_diverges_at_limit_and_stays_finite_beyond():
    # Paper: the factor "goes to infinity for s = 0.2 hr (delta = 0.8 hr)".
    assert float(_fn(0.7995 * HR)) > 1e6 * LC
    xh = np.linspace(0.7, 0.85, 3001)
    fn = np.asarray(_fn(xh * HR))
    assert np.all(np.isfinite(fn)) and np.all(np.diff(fn) > 0)
    # documented divergence (w - 1) ~ (0.1 hr / (0.8 hr - delta))^2: log-log slope -2
    gap = np.logspace(-2.9, -2.0, 10)                     # (0.8 - delta/hr)
    w = np.asarray(jit_wall_factor((0.8 - gap) * HR, HR))
    slope = np.polyfit(np.log(gap), np.log(w - 1), 1)[0]
    assert abs(slope + 2) < 0.05
    for d in (0.8, 0.81, 1.0, 3.0, 100.0):
        fn_d = float(_fn(d * HR))
        kn_d = float(jit_normal_stiffness(d * HR, LC, DC, HR))
        assert np.isfinite(fn_d) and np.isfinite(kn_d) and kn_d > 0


def test_normal_force_monotone_and_stiffness_positive():
    d = np.concatenate([np.linspace(1e-8, 0.8, 20001), np.linspace(0.8, 2.0, 101)[1:]]) * HR
    fn = np.asarray(_fn(d))
    kn = np.asarray(jit_normal_stiffness(d, LC, DC, HR))
    assert np.all(np.diff(fn) > 0)
    assert np.all(kn > 0)


def test_stiffness_matches_autodiff_and_finite_differences():
    d = np.concatenate([np.linspace(-0.1, 1.2, 1301), [DC, 0.7, 0.7999, 0.8]]) * HR
    kn = np.asarray(jit_normal_stiffness(d, LC, DC, HR))
    ad = np.asarray(jax.vmap(jax.grad(_fn))(jnp.asarray(d)))
    np.testing.assert_allclose(kn, ad, rtol=1e-10, atol=1e-300)
    # central differences in smooth regions (elastic, plastic, wall ramp)
    for x in (0.3 * DC, 3 * DC, 0.5, 0.75, 0.79):
        h = 1e-6 * x
        fd = (float(_fn(x + h)) - float(_fn(x - h))) / (2 * h)
        np.testing.assert_allclose(jit_normal_stiffness(x, LC, DC, HR), fd, rtol=1e-6)
    # nu enters beta: the stiffness follows nu too
    f_nu = lambda x: jit_normal_force(x, LC, DC, HR, nu=0.3)
    np.testing.assert_allclose(jit_normal_stiffness(0.3, LC, DC, HR, nu=0.3), jax.grad(f_nu)(0.3),
                               rtol=1e-12)


def test_check_grads_normal_force():
    # all four arguments, forward and reverse, to second order, at points inside each
    # smooth region: elastic (2.3), plastic (2.8), the wall ramp (mild and steep)
    delta = jnp.asarray([0.3 * DC, 4 * DC, 0.5, 0.72, 0.76, 0.79])
    args = (delta, LC, DC, HR)
    check_grads(jit_normal_force, args, order=2, modes=["fwd", "rev"], eps=1e-6, rtol=1e-4)
    check_grads(jit_normal_stiffness, args, order=1, modes=["fwd", "rev"], eps=1e-6, rtol=1e-4)


@pytest.mark.parametrize("dtype", DTYPES)
def test_normal_force_finite_at_singular_points(dtype):
    points = [-1.0, 0.0, 1e-30, 1e-12, *_ulp_neighbours(DC, dtype), *_ulp_neighbours(0.7, dtype),
              0.7995, *_ulp_neighbours(0.8, dtype), 0.85, 1.0, 10.0]
    p = (dtype(LC), dtype(DC), dtype(HR))
    stiff = lambda d, lc, dc, hr: jit_normal_stiffness(d, lc, dc, hr)
    d = np.array(points, dtype=dtype)
    fn = _fn(d, *p)
    kn = stiff(d, *p)
    assert fn.dtype == dtype and kn.dtype == dtype
    assert np.all(np.isfinite(fn)) and np.all(np.isfinite(kn)) and np.all(fn >= 0) and np.all(kn >= 0)
    cases = [(x, *p) for x in d]
    _assert_finite_with_grads(_fn, cases)
    _assert_finite_with_grads(stiff, cases)
    assert float(jax.grad(_fn)(dtype(0.0), *p)) == 0.0


def test_normal_force_input_errors():
    with pytest.raises(ValueError, match="delta_c"):
        contact.normal_force(0.01, LC, -0.05, HR)
    with pytest.raises(ValueError, match="lc"):
        contact.normal_stiffness(0.01, 0.0, DC, HR)
    with pytest.raises(ValueError, match="hr"):
        contact.wall_factor(0.01, -1.0)


# --------------------------------------------------------------------------
# Tangential stiffness and Coulomb threshold (eqs 2.9, 2.10)
# --------------------------------------------------------------------------
def test_tangential_stiffness_values():
    np.testing.assert_allclose(jit_tangential_stiffness(-3.5, 0.25), 2 / 7 * 3.5 / 0.25, rtol=1e-15)
    assert float(jit_tangential_stiffness(2.0, 0.0)) == 0.0
    assert float(jit_tangential_stiffness(2.0, -1.0)) == 0.0
    # with eq 2.3, kt = (2/7) Lc delta^(1/2) / delta_c^(3/2) -> 0 continuously at delta -> 0
    d = np.logspace(-12, np.log10(DC), 7)
    kt = jit_tangential_stiffness(_fn(d), d)
    np.testing.assert_allclose(kt, 2 / 7 * LC * np.sqrt(d) / DC**1.5, rtol=1e-13)


@pytest.mark.parametrize("dtype", DTYPES)
def test_tangential_stiffness_and_threshold_finite_gradients(dtype):
    kt = lambda fn, d: jit_tangential_stiffness(fn, d)
    tiny = 1e-30     # with the load of eq 2.3 there: kt ~ delta^(1/2)
    cases = [(0.0, 0.0), (1.0, 0.0), (0.0, 0.1), (LC * (tiny / DC) ** 1.5, tiny), (-2.0, 0.1)]
    _assert_finite_with_grads(kt, [(dtype(fn), dtype(d)) for fn, d in cases])
    # kt composed with the force law: finite gradient through delta = 0
    kt_of_delta = lambda d: jit_tangential_stiffness(_fn(d, dtype(LC), dtype(DC), dtype(HR)), d)
    _assert_finite_with_grads(kt_of_delta, [(dtype(d),) for d in (0.0, 1e-30, DC)])

    thr = lambda mu, fn: jit_coulomb_threshold(mu, fn)
    big = dtype(1e30)
    cases = [(np.inf, 0.0), (big, 0.0), (0.5, -2.0), (0.0, 0.0), (10.0, 1e-30)]
    _assert_finite_with_grads(thr, [(dtype(mu), dtype(fn)) for mu, fn in cases])
    # mu = inf, fn != 0: the threshold is inf (no sliding), its gradients finite (0)
    grads = jax.grad(thr, argnums=(0, 1))(dtype(np.inf), dtype(2.0))
    assert all(float(g) == 0.0 for g in grads)
    assert float(thr(dtype(np.inf), dtype(0.0))) == 0.0
    assert float(thr(big, dtype(0.0))) == 0.0
    assert float(thr(dtype(np.inf), dtype(2.0))) == np.inf
    np.testing.assert_allclose(thr(dtype(0.5), dtype(-2.0)), 1.0, rtol=1e-7)
    np.testing.assert_allclose(jax.grad(thr, argnums=1)(dtype(0.5), dtype(-2.0)), -0.5, rtol=1e-7)


def test_coulomb_threshold_rejects_negative_mu():
    with pytest.raises(ValueError, match="mu"):
        contact.coulomb_threshold(-0.1, 1.0)


# --------------------------------------------------------------------------
# Spring-slider (eq 2.9)
# --------------------------------------------------------------------------
def _random_vectors(seed, shape):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape + (3,)))


def test_spring_slider_stick():
    y = _random_vectors(0, (50,))
    kt = jnp.linspace(0.5, 2.0, 50)
    threshold = kt * jnp.linalg.norm(y, axis=-1) * 1.01      # just above |kt y|
    ft, y_new, sliding = jit_spring_slider(y, kt, threshold)
    np.testing.assert_allclose(ft, -kt[:, None] * y, rtol=1e-15)
    np.testing.assert_array_equal(y_new, y)
    assert not bool(jnp.any(sliding))
    ft, y_new, sliding = jit_spring_slider(y, kt, jnp.inf)   # mu = inf: never slides
    np.testing.assert_array_equal(y_new, y)
    assert not bool(jnp.any(sliding))


def test_spring_slider_slip_caps_force():
    y = _random_vectors(1, (50,))
    kt = jnp.linspace(0.5, 2.0, 50)
    mu, fn = 0.5, jnp.linspace(0.1, 1.0, 50)
    threshold = jit_coulomb_threshold(mu, fn)
    assert bool(jnp.all(kt * jnp.linalg.norm(y, axis=-1) > threshold))
    ft, y_new, sliding = jit_spring_slider(y, kt, threshold)
    assert bool(jnp.all(sliding))
    np.testing.assert_allclose(jnp.linalg.norm(ft, axis=-1), mu * fn, rtol=1e-14)
    cos = jnp.sum(ft * y, -1) / (jnp.linalg.norm(ft, axis=-1) * jnp.linalg.norm(y, axis=-1))
    np.testing.assert_allclose(cos, -1.0, rtol=1e-14)                 # antiparallel to y
    np.testing.assert_allclose(kt * jnp.linalg.norm(y_new, axis=-1), threshold, rtol=1e-14)
    np.testing.assert_allclose(ft, -kt[:, None] * y_new, rtol=1e-14)  # still -kt y_new
    cos_y = jnp.sum(y_new * y, -1) / (jnp.linalg.norm(y_new, axis=-1) * jnp.linalg.norm(y, axis=-1))
    np.testing.assert_allclose(cos_y, 1.0, rtol=1e-14)               # cut back along itself


@pytest.mark.parametrize("dtype", DTYPES)
def test_spring_slider_degenerate_inputs_finite(dtype):
    def loss(y, kt, thr):
        ft, y_new, _ = jit_spring_slider(y, kt, thr)
        return jnp.sum(ft) + jnp.sum(y_new**2)

    zero = jnp.zeros(3, dtype)
    one = jnp.asarray([0.3, -0.4, 1.2], dtype)
    cases = [(zero, 1.0, 1.0), (zero, 1.0, 0.0), (zero, 0.0, 0.0), (one, 0.0, 0.0),
             (one, 1.0, 0.0), (one, 1.0, np.inf), (zero, 0.0, np.inf), (one * 1e-20, 1e-14, 1e-36)]
    cases = [(y, dtype(kt), dtype(thr)) for y, kt, thr in cases]
    ft, y_new, _ = jit_spring_slider(*[jnp.stack([jnp.asarray(c[i]) for c in cases]) for i in range(3)])
    assert ft.dtype == dtype and bool(jnp.all(jnp.isfinite(ft))) and bool(jnp.all(jnp.isfinite(y_new)))
    _assert_finite_with_grads(loss, cases)
    # zero threshold (mu = 0 or open contact): no force and nothing stored
    ft, y_new, sliding = jit_spring_slider(one, dtype(1.0), dtype(0.0))
    assert bool(sliding) and float(jnp.max(jnp.abs(ft))) == 0.0 and float(jnp.max(jnp.abs(y_new))) == 0.0

    # the whole chain mu = inf, fn = 0 or > 0, y = 0 or not, delta = 0 or > 0
    def chain(y, fn, delta):
        ft, y_new, _ = jit_tangential_update(y, fn, delta, jnp.zeros(3, dtype), dtype(0.1),
                                                 dtype(np.inf), jnp.asarray([0, 0, 1], dtype))
        return jnp.sum(ft) + jnp.sum(y_new)

    loads = [(0.0, 0.0), (0.0, 0.1), (1.0, 0.1), (LC * (1e-30 / DC) ** 1.5, 1e-30)]
    _assert_finite_with_grads(chain, [(y, dtype(fn), dtype(d)) for y in (zero, one) for fn, d in loads])


def test_spring_slider_check_grads():
    def f(y, kt, threshold):
        ft, y_new, _ = contact.spring_slider(y, kt, threshold)
        return ft, y_new

    # one contact sticking (threshold 10 > |kt y| = 1.95), one slipping (0.2)
    y = jnp.asarray([[0.3, -0.4, 1.2], [0.3, -0.4, 1.2]])
    check_grads(jax.jit(f), (y, jnp.asarray([1.5, 1.5]), jnp.asarray([10.0, 0.2])),
                order=2, modes=["fwd", "rev"])


def test_spring_slider_batch_shapes_and_vmap():
    y = _random_vectors(2, (4, 5))
    kt = jnp.full((4, 5), 1.3)
    thr = jnp.linspace(0.0, 3.0, 20).reshape(4, 5)
    out = jit_spring_slider(y, kt, thr)
    assert out[0].shape == (4, 5, 3) and out[1].shape == (4, 5, 3) and out[2].shape == (4, 5)
    assert out[2].dtype == jnp.bool_
    vm = jax.vmap(jax.vmap(jit_spring_slider))(y, kt, thr)
    for a, b in zip(out, vm):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="y"):
        contact.spring_slider(jnp.zeros((4, 2)), 1.0, 1.0)


# --------------------------------------------------------------------------
# Explicit tangential update
# --------------------------------------------------------------------------
def _rot_z(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_tangential_update_rotation_keeps_plane_and_length():
    # The contact normal turns by 90 degrees about z in K steps; u_t = 0, mu = inf.
    # y must stay in the tangent plane, keep its length (the elastic energy
    # kt |y|^2 / 2 at fixed kt), and follow the rigid rotation of the frame, with a
    # direction error that is first order in the step angle.
    n0 = np.array([1.0, 0.0, 0.0])
    y0 = np.array([0.0, 0.6, 0.8])
    fn, delta = 2.0, 0.1

    def run(k_steps):
        y = jnp.asarray(y0)
        for k in range(1, k_steps + 1):
            n = jnp.asarray(_rot_z(0.5 * np.pi * k / k_steps) @ n0)
            ft, y, sliding = jit_tangential_update(y, fn, delta, jnp.zeros(3), 0.1, jnp.inf, n)
            assert abs(float(jnp.dot(y, n))) < 1e-14
            assert not bool(sliding)
        return np.asarray(y), np.asarray(ft), np.asarray(n)

    y_exact = _rot_z(0.5 * np.pi) @ y0
    errors = []
    for k_steps in (20, 200):
        y, ft, n = run(k_steps)
        np.testing.assert_allclose(np.linalg.norm(y), 1.0, rtol=1e-14)
        np.testing.assert_allclose(ft, -2 / 7 * fn / delta * y, rtol=1e-14)
        errors.append(np.linalg.norm(y - y_exact))
    assert errors[1] < 0.15 * errors[0]             # ~1/10 for first order
    assert errors[1] < 0.01


def test_tangential_update_stick_then_slip():
    # Constant relative velocity along x (plus a normal part that must be ignored):
    # y grows as u t while kt |y| < mu Fn, then |Ft| = mu Fn (eq 2.9), Ft along -u.
    n = jnp.asarray([0.0, 0.0, 1.0])
    u_t = jnp.asarray([1.0, 0.0, 5.0])
    fn, delta, mu, dt = 2.0, 0.1, 0.5, 1e-3
    kt = 2 / 7 * fn / delta
    y = jnp.zeros(3)
    t_slip = mu * fn / kt                               # time to reach the cone at |u| = 1
    for k in range(1, 201):
        ft, y, sliding = jit_tangential_update(y, fn, delta, u_t, dt, mu, n)
        t = k * dt
        if t < t_slip - 1e-9:
            assert not bool(sliding)
            np.testing.assert_allclose(y, [t, 0.0, 0.0], rtol=1e-12, atol=1e-15)
        else:
            assert bool(sliding)
            np.testing.assert_allclose(ft, [-mu * fn, 0.0, 0.0], rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(y, [t_slip, 0.0, 0.0], rtol=1e-12, atol=1e-15)
    # unloading: reversing u immediately gives a stick branch (memory kept)
    ft, y2, sliding = jit_tangential_update(y, fn, delta, -u_t, dt, mu, n)
    assert not bool(sliding)
    np.testing.assert_allclose(y2, [t_slip - dt, 0.0, 0.0], rtol=1e-12)


def test_tangential_update_resets_open_contacts_batched():
    n = _random_vectors(3, (6,))
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    y = _random_vectors(4, (6,))
    u_t = _random_vectors(5, (6,))
    delta = jnp.asarray([-0.1, 0.0, 0.01, 0.05, 0.2, 0.7])
    fn = _fn(delta)
    mu = jnp.asarray([0.5, 0.5, 0.0, 1.0, jnp.inf, 10.0])
    ft, y_new, sliding = jit_tangential_update(y, fn, delta, u_t, 0.01, mu, n)
    assert ft.shape == (6, 3) and sliding.shape == (6,)
    np.testing.assert_array_equal(y_new[:2], 0.0)
    np.testing.assert_array_equal(ft[:2], 0.0)
    assert not bool(jnp.any(sliding[:2]))
    assert bool(sliding[2]) and float(jnp.max(jnp.abs(ft[2]))) == 0.0    # mu = 0
    np.testing.assert_allclose(jnp.sum(y_new * n, -1), 0.0, atol=1e-14 * float(jnp.max(jnp.abs(y_new))))
    assert bool(jnp.all(jnp.linalg.norm(ft, axis=-1) <= mu * fn * (1 + 1e-14) + 1e-300))
    with pytest.raises(ValueError, match="dt"):
        contact.tangential_update(y, fn, delta, u_t, -0.01, mu, n)


# --------------------------------------------------------------------------
# Continuous-time rate
# --------------------------------------------------------------------------
def test_tangential_rate_branches():
    n = jnp.asarray([0.0, 0.0, 1.0])
    n_dot = jnp.asarray([0.3, -0.2, 0.0])
    fn, delta, mu = 2.0, 0.1, 0.5
    kt = 2 / 7 * fn / delta
    r_cone = mu * fn / kt
    u_t = jnp.asarray([1.0, 1.0, 7.0])
    u = jnp.asarray([1.0, 1.0, 0.0])
    # stick: full tangential velocity, plus the rotation term
    y = jnp.asarray([0.3 * r_cone, 0.0, 0.0])
    rate = jit_tangential_rate(y, fn, delta, u_t, mu, n, n_dot)
    np.testing.assert_allclose(rate, u - jnp.dot(y, n_dot) * n, rtol=1e-15)
    np.testing.assert_allclose(jnp.dot(rate, n) + jnp.dot(y, n_dot), 0.0, atol=1e-15)  # d(Y.n)/dt = 0
    # sliding outward: the radial part is removed, |Y| constant, Y stays in the plane
    y = jnp.asarray([r_cone, 0.0, 0.0]) * 1.0000001
    rate = jit_tangential_rate(y, fn, delta, u_t, mu, n, n_dot)
    np.testing.assert_allclose(jnp.dot(y, rate), 0.0, atol=1e-15)
    np.testing.assert_allclose(rate, [0.0, 1.0, -jnp.dot(y, n_dot)], rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(jnp.dot(rate, n) + jnp.dot(y, n_dot), 0.0, atol=1e-15)
    # sliding, moving inward (unloading the spring): kept as is
    rate = jit_tangential_rate(y, fn, delta, -u_t, mu, n)
    np.testing.assert_allclose(rate, -u, rtol=1e-15)
    # mu = 0 and Y = 0: nothing can be stored
    rate = jit_tangential_rate(jnp.zeros(3), fn, delta, u_t, 0.0, n)
    np.testing.assert_array_equal(rate, 0.0)
    # open contact
    np.testing.assert_array_equal(jit_tangential_rate(y, 0.0, -0.1, u_t, mu, n, n_dot), 0.0)


def _rk4(f, y, t0, t1, steps):
    h = (t1 - t0) / steps
    t = t0
    for _ in range(steps):
        k1 = f(t, y)
        k2 = f(t + h / 2, y + h / 2 * k1)
        k3 = f(t + h / 2, y + h / 2 * k2)
        k4 = f(t + h, y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t = t + h
    return y


def test_tangential_rate_rotation_is_rigid():
    # n(t) = R_z(w t) e_x, u_t = 0: dY/dt = -(Y . n_dot) n integrates to Y(t) = R_z(w t) Y0.
    w = 2.0
    n_of = lambda t: jnp.asarray([jnp.cos(w * t), jnp.sin(w * t), 0.0])
    ndot_of = lambda t: w * jnp.asarray([-jnp.sin(w * t), jnp.cos(w * t), 0.0])
    y0 = jnp.asarray([0.0, 0.6, 0.8]) * 0.01
    f = jax.jit(lambda t, y: jit_tangential_rate(y, 2.0, 0.1, jnp.zeros(3), jnp.inf, n_of(t), ndot_of(t)))
    t1 = np.pi / 4
    y1 = _rk4(f, y0, 0.0, t1, 64)
    np.testing.assert_allclose(y1, _rot_z(w * t1) @ np.asarray(y0), rtol=0, atol=1e-9)
    np.testing.assert_allclose(jnp.linalg.norm(y1), 0.01, rtol=1e-8)


def test_tangential_rate_sliding_keeps_cone_radius():
    # Sliding with u pushing outward at 45 degrees to Y: Y turns towards u at
    # constant |Y| and ends aligned with u, where the rate vanishes. Y starts 0.1 %
    # outside the Coulomb circle r = mu Fn / kt so that RK4's stages stay in the
    # sliding branch (a stage that falls inside the circle sticks and moves Y out by
    # up to |u| h: the documented overshoot of an explicit step across the cone).
    n = jnp.asarray([0.0, 0.0, 1.0])
    fn, delta, mu = 2.0, 0.1, 0.5
    r_cone = mu * fn / (2 / 7 * fn / delta)
    u = jnp.asarray([1.0, 1.0, 0.0])
    f = jax.jit(lambda t, y: jit_tangential_rate(y, fn, delta, u, mu, n))
    r0 = r_cone * (1 + 1e-3)
    y1 = _rk4(f, jnp.asarray([r0, 0.0, 0.0]), 0.0, 2.0, 200)
    np.testing.assert_allclose(jnp.linalg.norm(y1), r0, rtol=1e-6)    # RK4: O(h^4) in |Y|
    np.testing.assert_allclose(y1 / jnp.linalg.norm(y1), u / jnp.linalg.norm(u), atol=1e-6)
    ft, sliding = jit_tangential_force(y1, fn, delta, mu)
    assert bool(sliding)
    np.testing.assert_allclose(jnp.linalg.norm(ft), mu * fn, rtol=1e-14)


@pytest.mark.parametrize("dtype", DTYPES)
def test_tangential_rate_and_force_finite_gradients(dtype):
    n = jnp.asarray([0.0, 0.0, 1.0], dtype)
    n_dot = jnp.asarray([0.1, 0.0, 0.0], dtype)

    def loss(y, fn, delta, u_t, mu):
        rate = jit_tangential_rate(y, fn, delta, u_t, mu, n, n_dot)
        ft, _ = jit_tangential_force(y, fn, delta, mu)
        return jnp.sum(rate) + jnp.sum(ft)

    zero = jnp.zeros(3, dtype)
    y1 = jnp.asarray([0.01, 0.02, 0.0], dtype)
    u_t = jnp.asarray([1.0, 0.5, 0.2], dtype)
    cases = [(y, dtype(fn), dtype(delta), u_t, dtype(mu))
             for y in (zero, y1) for fn, delta in [(0.0, 0.0), (0.0, 0.1), (2.0, 0.1)]
             for mu in (0.0, 0.5, np.inf)]
    assert loss(*cases[-1]).dtype == dtype
    _assert_finite_with_grads(loss, cases)


# --------------------------------------------------------------------------
# Compilation
# --------------------------------------------------------------------------
def test_jitted_contact_step_does_not_retrace():
    traces = []

    @jax.jit
    def step(delta, y, u_t, n, mu):
        traces.append(None)            # Python side effect: runs only when tracing
        fn = contact.normal_force(delta, LC, DC, HR)
        kn = contact.normal_stiffness(delta, LC, DC, HR)
        ft, y_new, sliding = contact.tangential_update(y, fn, delta, u_t, 1e-3, mu, n)
        return fn, kn, ft, y_new, sliding

    n = _random_vectors(6, (8,))
    n = n / jnp.linalg.norm(n, axis=-1, keepdims=True)
    out1 = step(jnp.linspace(-0.1, 0.79, 8), jnp.zeros((8, 3)), _random_vectors(7, (8,)), n, 0.5)
    out2 = step(jnp.linspace(0.0, 0.5, 8), out1[3], _random_vectors(8, (8,)), n, 0.7)
    assert len(traces) == 1
    assert all(bool(jnp.all(jnp.isfinite(o))) for o in out2[:4])
