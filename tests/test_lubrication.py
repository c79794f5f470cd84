"""Tests of jaxsusp.lubrication: exact two-sphere resistance functions (part a)
and the lubrication pair blocks of the near-field velocity solve (part b).

Exact references (none of them is the module's own formula):

* WILSON: values of all 22 functions from Wilson's Lamb's-method two-sphere code
  (H. J. Wilson, J. Comput. Phys. 245, 302 (2013)) as tabulated by A. K. Townsend
  in github.com/Pecnut/stokesian-dynamics, file
  find_resistance_scalars/scalars_general_resistance_midfield.txt (generated
  2023-09-05), columns XA YA YB XC YC XG YG YH XM YM ZM, rows "11" (gamma = 0) and
  "12" (gamma = 1); same normalisation as the module (Townsend 2018). That method
  works for s' >~ 2.014 and loses digits near that limit for the smallest
  couplings (Z12M at s' = 2.025, lam = 0.1 and 10, is off by 1 %), so those
  rows are not used.
* Independent exact solutions written here in NumPy: the bispherical stream
  function of Stimson & Jeffery (1926) for two spheres translating along their
  line of centres (X^A, any lam and gap; checked against WILSON and the Stokes
  limit), and Jeffery's (1915) rotlet images for rotation about that line (X^C;
  checked against WILSON and Jeffery's contact value with zeta(3)).
* The equal-sphere near-field constants of Jeffrey & Onishi (1984), also quoted
  by Kim & Karrila (1991, ch. 11), e.g. X11A = 1/(4 xi) + (9/40) ln(1/xi)
  + 0.995419 + (3/112) xi ln(1/xi); they are truncated sums good to ~1e-4.
* Lubrication theory: the singular coefficients g1, g2 (c1, c2 of
  docs/physics.md, "Lubrication") and Reynolds' squeeze force
  F = 6 pi eta R*^2 U/s, R* = a_i a_j/(a_i + a_j).
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.special import zeta

from jaxsusp import lubrication as lub

# ---------------------------------------------------------------------------
# Published table (WILSON, see module docstring of this file)
# ---------------------------------------------------------------------------
_COLS = ("XA", "YA", "YB", "XC", "YC", "XG", "YG", "YH", "XM", "YM", "ZM")
WILSON = {
    (1.0, 2.025): ("1.18308730e+01 1.61590039e+00 -7.02024331e-01 1.04199643e+00 1.46432992e+00 1.58037971e+01 "
                   "3.29727734e-01 2.54866110e-02 7.23050573e+00 1.33312338e+00 1.01928914e+00",
                   "-1.11842820e+01 -8.89093248e-01 9.35578689e-01 -1.37879292e-01 1.62461604e-01 -1.60759364e+01 "
                   "-3.67331831e-01 3.45628585e-01 6.36992242e+00 -8.38299159e-02 -6.42243096e-02"),
    (1.0, 2.05): ("6.67965088e+00 1.50311680e+00 -5.43189570e-01 1.03622840e+00 1.34305909e+00 8.09106562e+00 "
                  "2.50597799e-01 1.31997134e-02 4.14805921e+00 1.25504071e+00 1.01626618e+00",
                  "-6.03161686e+00 -7.74182446e-01 7.73049775e-01 -1.29597536e-01 1.31261868e-01 -8.36148633e+00 "
                  "-2.87183659e-01 2.80553957e-01 3.28852423e+00 -9.56318980e-02 -5.91351914e-02"),
    (1.0, 2.1): ("4.03209762e+00 1.39300628e+00 -3.94506440e-01 1.02830747e+00 1.23302792e+00 4.14245353e+00 "
                 "1.76820707e-01 3.76787258e-03 2.57280069e+00 1.18112811e+00 1.01215611e+00",
                 "-3.38119748e+00 -6.59875260e-01 6.17143953e-01 -1.16829552e-01 1.01739905e-01 -4.40942406e+00 "
                 "-2.11438886e-01 2.18019484e-01 1.71378851e+00 -1.02260669e-01 -5.10548596e-02"),
    (1.0, 2.2): ("2.64104859e+00 1.28803765e+00 -2.61871657e-01 1.01876447e+00 1.13980694e+00 2.09086839e+00 "
                 "1.11592065e-01 -1.90434870e-03 1.75869504e+00 1.11444484e+00 1.00747943e+00",
                 "-1.98449420e+00 -5.46750955e-01 4.70734368e-01 -9.83002797e-02 7.42610043e-02 -2.35089415e+00 "
                 "-1.42550244e-01 1.59204689e-01 8.97851528e-01 -1.01652310e-01 -3.94784054e-02"),
    (1.0, 3.0): ("1.36847960e+00 1.09210175e+00 -5.67464848e-02 1.00195915e+00 1.01798571e+00 3.25938286e-01 "
                 "1.62044262e-02 -1.56235633e-03 1.08534939e+00 1.01453981e+00 1.00052004e+00",
                 "-6.70175041e-01 -2.97175858e-01 1.85388140e-01 -3.71453527e-02 2.16646652e-02 -5.30278172e-01 "
                 "-2.89982523e-02 4.81558479e-02 1.82264970e-01 -6.11896566e-02 -8.22854979e-03"),
    (1.0, 4.0): ("1.16947014e+00 1.04330302e+00 -2.03314200e-02 1.00029641e+00 1.00422573e+00 1.10027539e-01 "
                 "3.56419012e-03 -3.31239739e-04 1.02060263e+00 1.00253634e+00 1.00005024e+00",
                 "-4.27211856e-01 -2.04476858e-01 9.81522764e-02 -1.56306964e-02 8.45802368e-03 -2.55391830e-01 "
                 "-8.48550280e-03 1.97006133e-02 7.42487908e-02 -3.13561598e-02 -1.95304646e-03"),
    (0.1, 2.05): ("1.42430903e+00 1.12239727e+00 -1.76786235e-01 1.00053219e+00 1.08606169e+00 6.60161486e-01 "
                  "7.11039018e-02 3.41108815e-02 1.27395977e+00 1.03427135e+00 1.00035708e+00",
                  "-4.28621034e-01 -1.40881972e-01 2.02389604e-01 -7.40711116e-04 7.93737896e-04 -6.66953746e-01 "
                  "-8.07139456e-02 1.21462273e-03 1.38129020e-02 2.04990334e-03 -6.02829862e-04"),
    (0.1, 2.1): ("1.26015449e+00 1.09766921e+00 -1.37825566e-01 1.00044499e+00 1.06556863e+00 4.08386586e-01 "
                 "5.27657163e-02 2.46931813e-02 1.17097440e+00 1.02380402e+00 1.00026762e+00",
                 "-2.65292976e-01 -1.17416949e-01 1.64830989e-01 -6.68880707e-04 5.47683693e-04 -4.16442509e-01 "
                 "-6.25092749e-02 9.70435110e-04 6.05163721e-03 1.09159393e-03 -5.14517550e-04"),
    (0.1, 2.2): ("1.17186492e+00 1.07449559e+00 -1.01370691e-01 1.00032893e+00 1.04652829e+00 2.69867514e-01 "
                 "3.53943457e-02 1.59127608e-02 1.11303214e+00 1.01421059e+00 1.00016190e+00",
                 "-1.78704967e-01 -9.62713062e-02 1.30384677e-01 -5.70577735e-04 3.80872194e-04 -2.80466302e-01 "
                 "-4.50529038e-02 7.64340771e-04 2.67172152e-03 4.11846777e-04 -3.96068790e-04"),
    (10.0, 2.05): ("4.33118215e+00 1.63680766e+00 -1.32224220e-01 1.05502155e+00 1.18733223e+00 3.32300457e+00 "
                   "3.86880774e-01 -6.18737760e-02 2.12864437e+00 1.40564694e+00 1.07583150e+00",
                   "-4.28619942e+00 -1.40881972e+00 2.39217341e-01 -7.40710076e-01 7.93737896e-01 -3.37389024e+00 "
                   "-4.31158963e-01 2.76358851e+00 1.38129041e+01 2.04990328e+00 -6.02829862e-01"),
    (10.0, 2.1): ("2.70696170e+00 1.42478206e+00 -6.97168462e-02 1.02793247e+00 1.08632204e+00 1.39033314e+00 "
                  "2.11714533e-01 -3.18276002e-02 1.43387361e+00 1.19944406e+00 1.04131116e+00",
                  "-2.65292847e+00 -1.17416949e+00 1.73243079e-01 -6.68880183e-01 5.47683693e-01 -1.44732530e+00 "
                  "-2.54614158e-01 1.77030712e+00 6.05163705e+00 1.09159390e+00 -5.14517550e-01"),
    (10.0, 2.2): ("1.86021607e+00 1.25510290e+00 -3.28470160e-02 1.01012885e+00 1.03024189e+00 5.32234914e-01 "
                  "9.59561186e-02 -1.24170700e-02 1.14050706e+00 1.07490938e+00 1.01560966e+00",
                  "-1.78704944e+00 -9.62713062e-01 1.28801321e-01 -5.70577731e-01 3.80872194e-01 -5.99287535e-01 "
                  "-1.35213748e-01 1.08602109e+00 2.67172142e+00 4.11846773e-01 -3.96068790e-01"),
}


def _wilson(lam, s_dash):
    row11, row12 = (np.array(row.split(), dtype=float) for row in WILSON[(lam, s_dash)])
    out = {}
    for k, name in enumerate(_COLS):
        out[name + "11"], out[name + "12"] = row11[k], row12[k]
    return out


# ---------------------------------------------------------------------------
# Independent exact solutions (NumPy)
# ---------------------------------------------------------------------------
def xa_bispherical(xi, lam):
    """Exact (X11A, X12A) from the Stimson-Jeffery bispherical stream function.

    Sphere 1 (radius 1, surface zeta = alpha > 0) translates along the line of
    centres at unit speed, sphere 2 (radius lam, zeta = -beta) is held fixed.
    psi = (cosh zeta - mu)^(-3/2) sum_n U_n(zeta) C_{n+1}^{-1/2}(mu) with
    U_n = A e^{k(zeta - alpha)} + B e^{-k(zeta + beta)} + C e^{m(zeta - alpha)}
    + D e^{-m(zeta + beta)}, k = n - 1/2, m = n + 3/2 (well conditioned), and
    psi = rho^2/2, d psi/d zeta = d(rho^2/2)/d zeta on the moving sphere, using
    rho^2/2 = c^2 (cosh zeta - mu)^(-3/2) sum_n n(n+1)/sqrt2 [e^{-k|zeta|}/(2k)
    - e^{-m|zeta|}/(2m)] C_{n+1}^{-1/2}(mu). The drag on each sphere is
    (2 sqrt2 pi/c) sum_n (A_n +- B_n + C_n +- D_n) in cosh/sinh coefficients.
    """
    a1, a2 = 1.0, lam
    r = (a1 + a2) * (1.0 + xi / 2.0)
    d1 = 0.5 * (r + (a1**2 - a2**2) / r)
    c = math.sqrt(d1**2 - a1**2)
    alpha, beta = math.asinh(c / a1), math.asinh(c / a2)
    n = np.arange(1, int(60.0 / min(alpha, beta)) + 50, dtype=float)
    k, m = n - 0.5, n + 1.5
    kn = n * (n + 1) / math.sqrt(2.0)
    ek, em = np.exp(-k * (alpha + beta)), np.exp(-m * (alpha + beta))
    one = np.ones_like(k)
    mat = np.stack([np.stack([one, ek, one, em], -1),
                    np.stack([k, -k * ek, m, -m * em], -1),
                    np.stack([ek, one, em, one], -1),
                    np.stack([k * ek, -k, m * em, -m], -1)], axis=1)
    rhs = np.zeros((len(n), 4))
    rhs[:, 0] = c**2 * kn * (np.exp(-k * alpha) / (2 * k) - np.exp(-m * alpha) / (2 * m))
    rhs[:, 1] = c**2 * kn * 0.5 * (np.exp(-m * alpha) - np.exp(-k * alpha))
    sol = np.linalg.solve(mat, rhs[..., None])[..., 0]
    f1 = 2.0 * np.sum(sol[:, 0] * np.exp(-k * alpha) + sol[:, 2] * np.exp(-m * alpha))
    f2 = 2.0 * np.sum(sol[:, 1] * np.exp(-k * beta) + sol[:, 3] * np.exp(-m * beta))
    scale = 2.0 * math.sqrt(2.0) * math.pi / c / (6.0 * math.pi * a1)
    return f1 * scale, f2 * scale


def xc_images(xi, lam, cycles=5000):
    """Exact (X11C, X12C) by Jeffery's rotlet images (sphere 1 radius 1 rotating).

    The image of an axial rotlet at distance h from the centre of a sphere of
    radius a is -(a/h)^3 times it at a^2/h. X11C = sum of the strengths inside
    sphere 1, X12C (= lam^3 X21C by reciprocity) = the sum inside sphere 2.
    Vectorised over xi (array)."""
    xi = np.asarray(xi, dtype=float)
    r = (1.0 + lam) * (1.0 + xi / 2.0)
    x = np.zeros_like(xi)
    strength = np.ones_like(xi)
    x11, x12 = np.ones_like(xi), np.zeros_like(xi)
    for _ in range(cycles):
        strength_2 = -strength * (lam / (r - x)) ** 3
        x12 += strength_2
        x = 1.0 / (r - lam**2 / (r - x))
        strength = -strength_2 * x**3
        x11 += strength
    return x11, x12


LAMS = [1.0, 1.4, 1.0 / 1.4]
XI_NEAR = np.logspace(-3, -1, 7)


# ---------------------------------------------------------------------------
# Part (a): scalar functions
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("lam, s_dash", sorted(WILSON))
def test_all_22_scalars_match_wilson_lamb_tables(lam, s_dash):
    ref = _wilson(lam, s_dash)
    got = lub.resistance_scalars(np.array(s_dash - 2.0), lam)
    assert set(got) == set(lub.SCALAR_NAMES) == set(ref)
    for name in lub.SCALAR_NAMES:
        assert float(got[name]) == pytest.approx(ref[name], rel=1e-2, abs=1e-7), name


def test_reference_solutions_reproduce_the_tables():
    """The NumPy references of this file agree with WILSON (and Stokes far away)."""
    for s_dash in (2.025, 2.1, 3.0):
        ref = _wilson(1.0, s_dash)
        x11a, x12a = xa_bispherical(s_dash - 2.0, 1.0)
        x11c, x12c = xc_images(np.array([s_dash - 2.0]), 1.0)
        assert x11a == pytest.approx(ref["XA11"], rel=2e-5) and x12a == pytest.approx(ref["XA12"], rel=2e-5)
        assert x11c[0] == pytest.approx(ref["XC11"], rel=1e-6) and x12c[0] == pytest.approx(ref["XC12"], rel=1e-5)
    # Far field: X11A -> 1, X12A -> -(3/2) a2/r (Stokeslet), lam = 1.4, r = 60.
    x11a, x12a = xa_bispherical(2 * 60.0 / 2.4 - 2.0, 1.4)
    assert x11a == pytest.approx(1.0, abs=2e-3) and x12a == pytest.approx(-1.5 * 1.4 / 60.0, rel=2e-3)


@pytest.mark.parametrize("lam", LAMS)
def test_xa_against_exact_bispherical_solution(lam):
    got = lub.resistance_scalars(XI_NEAR, lam)
    for i, xi in enumerate(XI_NEAR):
        x11a, x12a = xa_bispherical(xi, lam)
        assert float(got["XA11"][i]) == pytest.approx(x11a, rel=1e-3)
        assert float(got["XA12"][i]) == pytest.approx(x12a, rel=1e-3)


@pytest.mark.parametrize("lam", LAMS)
def test_xc_against_exact_rotlet_images(lam):
    got = lub.resistance_scalars(XI_NEAR, lam)
    x11c, x12c = xc_images(XI_NEAR, lam)
    np.testing.assert_allclose(got["XC11"], x11c, rtol=1e-3)
    np.testing.assert_allclose(got["XC12"], x12c, rtol=1e-3)


@pytest.mark.parametrize("lam", LAMS)
def test_xc_contact_values_jeffery_1915(lam):
    """X11C(0) = lam^3/(1+lam)^3 zeta(3, lam/(1+lam)), X12C(0) = -lam^3/(1+lam)^3 zeta(3)."""
    got = lub.resistance_scalars(np.array([1e-9]), lam)
    c = lam**3 / (1 + lam) ** 3
    assert float(got["XC11"][0]) == pytest.approx(c * zeta(3, lam / (1 + lam)), abs=1e-4)
    assert float(got["XC12"][0]) == pytest.approx(-c * zeta(3, 1.0), abs=1e-4)


def test_equal_sphere_near_field_constants_jeffrey_onishi():
    """F - (singular + xi ln xi terms) -> the published O(1) constants (lam = 1)."""
    xi = np.array([1e-7])
    got = lub.resistance_scalars(xi, 1.0)
    coef = lub.near_field_coefficients(1.0)
    published = {"XA11": 0.995419, "XA12": -0.350153, "YA11": 0.998317, "YA12": -0.273652,
                 "XC11": 7.0 / 8.0 * zeta(3, 1.0), "XC12": -zeta(3, 1.0) / 8.0}
    for name, value in published.items():
        c1, c2, c3 = coef[name]
        const = float(got[name][0]) - (c1 / xi[0] + (c2 + c3 * xi[0]) * math.log(1 / xi[0]))
        assert const == pytest.approx(value, abs=2e-4), name
    # The X11A form quoted in full: 1/(4 xi) + 9/40 ln(1/xi) + 0.995419 + 3/112 xi ln(1/xi).
    assert coef["XA11"] == pytest.approx((0.25, 9.0 / 40.0, 3.0 / 112.0), rel=1e-15)


def test_design_md_singular_coefficients():
    """g1, g2 as written in docs/physics.md, "Lubrication" (Jeffrey & Onishi 1984) at lam = 1.4."""
    lam = 1.4
    c = lub.near_field_coefficients(lam)
    assert c["XA11"][0] == pytest.approx(2 * lam**2 / (1 + lam) ** 3, rel=1e-14)
    assert c["XA11"][1] == pytest.approx(lam * (1 + 7 * lam + lam**2) / (5 * (1 + lam) ** 3), rel=1e-14)
    assert c["YA11"][1] == pytest.approx(4 * lam * (2 + lam + 2 * lam**2) / (15 * (1 + lam) ** 3), rel=1e-14)
    assert c["YB11"][1] == pytest.approx(-lam * (4 + lam) / (5 * (1 + lam) ** 2), rel=1e-14)
    assert c["YC11"][1] == pytest.approx(2 * lam / (5 * (1 + lam)), rel=1e-14)


@pytest.mark.parametrize("lam", [1.0, 1.4])
def test_exact_xa_has_design_md_singularity(lam):
    """Log-log slope of the exact X11A -> -1 and its ln(1/xi) coefficient -> g2."""
    g1 = 2 * lam**2 / (1 + lam) ** 3
    g2 = lam * (1 + 7 * lam + lam**2) / (5 * (1 + lam) ** 3)
    xi = np.array([1e-5, 1e-4])
    exact = np.array([xa_bispherical(x, lam)[0] for x in xi])
    slope = np.diff(np.log(exact)) / np.diff(np.log(xi))
    assert slope[0] == pytest.approx(-1.0, abs=2e-3)
    ln_coeff = -np.diff(exact - g1 / xi) / np.diff(np.log(xi))
    assert ln_coeff[0] == pytest.approx(g2, rel=2e-3)
    module = lub.resistance_scalars(xi, lam)["XA11"]
    np.testing.assert_allclose(module, exact, rtol=1e-6)


@pytest.mark.parametrize("lam", [1.0, 1.4])
def test_singular_parts_carry_all_of_the_divergence(lam):
    """Exact minus lubrication part tends to a constant: for every function."""
    xi = np.array([1e-5, 1e-4])
    exact = lub.resistance_scalars(xi, lam)
    sing = lub.lubrication_scalars(jnp.asarray(xi), lam)
    for name in lub.SCALAR_NAMES:
        rest = np.asarray(exact[name] - sing[name])
        assert abs(rest[1] - rest[0]) < 5e-3, name


def test_series_coefficients_approach_lubrication_asymptotics():
    """Twin-multipole b_k (J&O recurrences) minus c1 + 2 c2/k - 4 c3/(k(k+2))
    (closed-form lubrication coefficients) decays like k^-3 for all 22."""
    coef, parity, cs = lub._series_table(1.4)
    k = np.arange(coef.shape[0])
    for col, name in enumerate(lub.SCALAR_NAMES):
        sel = (k % 2 == parity[col]) & (k >= 40)
        kk = k[sel]
        c1, c2, c3 = cs[col]
        rem = coef[sel, col] - (c1 + 2 * c2 / kk - 4 * c3 / (kk * (kk + 2)))
        assert np.max(np.abs(rem) * kk**3) < 500.0, name
        assert abs(coef[sel, col][-1] - c1) < 0.02 + 2.5 * abs(c2) / kk[-1], name


@pytest.mark.parametrize("name, power", [("XA12", 1), ("YA12", 1), ("XC12", 3), ("YC12", 3),
                                         ("XM12", 3), ("YM12", 3), ("ZM12", 3)])
def test_reciprocity_between_lam_and_its_inverse(name, power):
    """A12 = A21^T etc. (reciprocal theorem): F12(lam) = lam^p F12(1/lam) in the a1 scaling."""
    lam = 1.4
    f = np.asarray(lub.resistance_scalars(XI_NEAR, lam)[name])
    g = np.asarray(lub.resistance_scalars(XI_NEAR, 1.0 / lam)[name])
    np.testing.assert_allclose(f, lam**power * g, rtol=2e-3, atol=4e-4)


def test_far_field_limit():
    """Isolated spheres (1 or 0) plus the Stokeslet coupling -(3/2, 3/4) a2/r of X12A, Y12A."""
    lam, xi = 1.4, 1e3
    r_over_a1 = (1 + lam) * (1 + xi / 2)
    got = lub.resistance_scalars(np.array([xi]), lam)
    stokeslet = {"XA12": -1.5 * lam / r_over_a1, "YA12": -0.75 * lam / r_over_a1}
    for name in lub.SCALAR_NAMES:
        if name in stokeslet:
            assert float(got[name][0]) == pytest.approx(stokeslet[name], rel=1e-3), name
        else:
            isolated = 1.0 if name in ("XA11", "YA11", "XC11", "YC11", "XM11", "YM11", "ZM11") else 0.0
            assert float(got[name][0]) == pytest.approx(isolated, abs=1e-5), name


def test_resistance_scalars_gradient_and_no_recompile():
    traces = []

    def f(xi):
        traces.append(1)
        return lub.resistance_scalars(xi, 1.4)["YB11"]

    jf = jax.jit(f)
    xi = jnp.array([1e-2, 0.05, 0.3])
    jf(xi)
    jf(xi * 1.5)
    assert len(traces) == 1
    check_grads(lambda x: lub.resistance_scalars(x, 1.4)["XG12"], (xi,), order=1, modes=["fwd", "rev"], eps=1e-6)
    # d X11A/d xi ~ -g1/xi^2 near contact.
    grad = jax.grad(lambda x: lub.resistance_scalars(x, 1.0)["XA11"])(1e-4)
    assert float(grad) == pytest.approx(-0.25 / 1e-8, rel=1e-2)


def test_resistance_scalars_rejects_bad_input():
    with pytest.raises(ValueError, match="lam"):
        lub.resistance_scalars(0.1, -1.0)
    with pytest.raises(ValueError, match="xi"):
        lub.resistance_scalars(np.array([0.1, 0.0]), 1.0)
    with pytest.raises(ValueError, match="lam"):
        jax.jit(lambda lam: lub.resistance_scalars(0.1, lam))(1.0)


# ---------------------------------------------------------------------------
# Part (b): lubrication pair blocks
# ---------------------------------------------------------------------------
def _unit(rng, n=None):
    v = rng.normal(size=(3,) if n is None else (n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _traceless_symmetric(rng):
    e = rng.normal(size=(3, 3))
    e = e + e.T
    return e - np.trace(e) / 3.0 * np.eye(3)


PAIRS = [(1.0, 1.0), (1.0, 1.4), (1.4, 1.0), (1.4, 1.4)]


def _pair(rng, a_i, a_j, xi):
    d = _unit(rng)
    return d * (a_i + a_j) * (1.0 + xi / 2.0), d


_pair_resistance = jax.jit(lub.pair_resistance)
_pair_apply = jax.jit(lub.pair_apply)
_pair_shear = jax.jit(lub.pair_shear_forcing)
_pair_stresslet = jax.jit(lub.pair_stresslet)


def _random_batch(seed=0, n=48):
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(PAIRS), n)
    a_i = np.array([PAIRS[k][0] for k in idx])
    a_j = np.array([PAIRS[k][1] for k in idx])
    xi = np.exp(rng.uniform(np.log(1e-4), np.log(0.6), n))
    d = _unit(rng, n)
    r = d * ((a_i + a_j) * (1 + xi / 2))[:, None]
    v = rng.normal(size=(n, 12))
    e = np.stack([_traceless_symmetric(rng) for _ in range(n)])
    return r, d, a_i, a_j, xi, v, e


def test_blocks_shapes_symmetry_and_positivity():
    r, _, a_i, a_j, _, _, _ = _random_batch()
    pr = _pair_resistance(r, a_i, a_j)
    n = r.shape[0]
    assert pr.fu.shape == (n, 12, 12) and pr.fe.shape == (n, 12, 3, 3)
    assert pr.su.shape == (n, 2, 3, 3, 12) and pr.se.shape == (n, 2, 3, 3, 3, 3)
    fu = np.asarray(pr.fu)
    np.testing.assert_array_equal(fu, np.swapaxes(fu, -1, -2))
    eig = np.linalg.eigvalsh(fu)
    assert np.all(eig >= -1e-12 * np.abs(eig).max(axis=-1, keepdims=True))
    # Stresslets are symmetric and traceless.
    su, se = np.asarray(pr.su), np.asarray(pr.se)
    np.testing.assert_allclose(su, np.swapaxes(su, 2, 3), atol=1e-12 * np.abs(su).max())
    np.testing.assert_allclose(np.trace(se, axis1=2, axis2=3), 0.0, atol=1e-12 * np.abs(se).max())


def test_matrix_free_equals_blocks():
    r, _, a_i, a_j, _, v, e = _random_batch(1)
    pr = _pair_resistance(r, a_i, a_j)
    vi, wi, vj, wj = v[:, :3], v[:, 3:6], v[:, 6:9], v[:, 9:]
    got = np.concatenate(_pair_apply(r, a_i, a_j, vi, wi, vj, wj), axis=-1)
    want = np.einsum("pkl,pl->pk", pr.fu, v)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    got = np.concatenate(_pair_shear(r, a_i, a_j, e), axis=-1)
    want = np.einsum("pkab,pab->pk", pr.fe, e)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    got = np.stack(_pair_stresslet(r, a_i, a_j, vi, wi, vj, wj, e), axis=1)
    want = -np.einsum("pqabl,pl->pqab", pr.su, v) + np.einsum("pqabcd,pcd->pqab", pr.se, e)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    # One pair at a time (vmappable, no batch coupling).
    one = _pair_resistance(r[3], a_i[3], a_j[3])
    np.testing.assert_allclose(one.fu, pr.fu[3], rtol=1e-11, atol=1e-12 * np.abs(pr.fu[3]).max())
    vm = jax.jit(jax.vmap(lub.pair_resistance))(r, a_i, a_j)
    np.testing.assert_allclose(vm.se, pr.se, rtol=1e-11, atol=1e-12 * np.abs(pr.se).max())


def _check_solver_blocks(pr, sb, v, e):
    tol = lambda x: dict(rtol=1e-12, atol=1e-12 * np.abs(x).max())  # noqa: E731
    np.testing.assert_allclose(sb.fu, pr.fu, **tol(pr.fu))
    want = np.einsum("pkab,pab->pk", pr.fe, e)
    np.testing.assert_allclose(sb.fe, want, **tol(want))
    want = np.einsum("pqabcd,pcd->pqab", pr.se, e)
    np.testing.assert_allclose(sb.se, want, **tol(want))
    want = np.einsum("pqabl,pl->pqab", pr.su, v)
    got = lub.solver_su_apply(sb.d, sb.su, v)
    np.testing.assert_allclose(got, want, **tol(want))


def test_solver_blocks_equal_the_full_tensors_contracted():
    """The solve's form (fe : E, se : E and su @ V without the full tensors) is
    the blocks' contraction, for the lubrication and for a scalar set with Z^M
    (the FCM correction's), at gaps 1e-4 .. 0.6 and both size ratios."""
    r, _, a_i, a_j, _, v, e = _random_batch(5)
    pr = _pair_resistance(r, a_i, a_j)
    d, ai, aj, f1, f2 = lub.pair_scalars(r, a_i, a_j)
    _check_solver_blocks(pr, jax.jit(lub.solver_blocks)(d, ai, aj, f1, f2, e), v, e)
    from jaxsusp import fcm_pair
    corr = fcm_pair.fcm_correction((1.0, 1.4), cutoff=0.5)
    d, ai, aj, f1, f2 = corr.pair_scalars(r, a_i, a_j)
    assert np.abs(np.asarray(f1["ZM11"] + f1["ZM12"])).max() > 1e-3    # the Z^M term is exercised
    _check_solver_blocks(corr.pair_resistance(r, a_i, a_j), lub.solver_blocks(d, ai, aj, f1, f2, e, eta=1.0), v, e)


def test_reciprocal_theorem_fe_su():
    """su = fe^T: V . (R_FE : E) = E : (R_SU V), also across the matrix-free paths."""
    r, _, a_i, a_j, _, v, e = _random_batch(2)
    pr = _pair_resistance(r, a_i, a_j)
    np.testing.assert_allclose(np.sum(pr.su, axis=1), np.moveaxis(pr.fe, 1, 3), rtol=1e-14)
    vi, wi, vj, wj = v[:, :3], v[:, 3:6], v[:, 6:9], v[:, 9:]
    work_e = np.sum(np.concatenate(_pair_shear(r, a_i, a_j, e), axis=-1) * v, axis=-1)
    s_i, s_j = _pair_stresslet(r, a_i, a_j, vi, wi, vj, wj, np.zeros_like(e))
    work_v = -np.einsum("pab,pab->p", np.asarray(s_i) + np.asarray(s_j), e)
    np.testing.assert_allclose(work_e, work_v, rtol=1e-10)


def test_momentum_conservation_and_rigid_motion():
    """Forces sum to zero; torques balance (a_i + a_j) d x F_j; rigid pair motion is free."""
    r, d, a_i, a_j, _, v, _ = _random_batch(3)
    pr = _pair_resistance(r, a_i, a_j)
    f = -np.einsum("pkl,pl->pk", pr.fu, v)
    scale = np.abs(f).max(axis=-1)
    np.testing.assert_allclose(f[:, 0:3] + f[:, 6:9], 0.0, atol=1e-12 * scale.max())
    arm = (a_i + a_j)[:, None] * d
    torque = f[:, 3:6] + f[:, 9:12] + np.cross(arm, f[:, 6:9])
    assert np.all(np.abs(torque).max(axis=-1) <= 1e-11 * scale)
    rng = np.random.default_rng(4)
    u, om = rng.normal(size=(len(d), 3)), rng.normal(size=(len(d), 3))
    rigid = np.concatenate([u, om, u + np.cross(om, arm), om], axis=-1)
    res = np.einsum("pkl,pl->pk", pr.fu, rigid)
    big = np.einsum("pkl,pl->pk", np.abs(pr.fu), np.abs(rigid)).max(axis=-1)
    assert np.all(np.abs(res).max(axis=-1) <= 1e-11 * big)


def test_straining_terms_are_the_affine_relative_motion():
    """R_FE:E = -R_FU V_aff, R_SE:E = -R_SU V_aff (V_aff = E.x at contact spacing), and
    the lubrication grand resistance is positive semi-definite."""
    r, d, a_i, a_j, xi, v, e = _random_batch(5)
    pr = _pair_resistance(r, a_i, a_j)
    zero = np.zeros_like(d)
    v_aff = np.concatenate([zero, zero, np.einsum("pab,pb->pa", e, (a_i + a_j)[:, None] * d), zero], -1)
    fe_e = np.einsum("pkab,pab->pk", pr.fe, e)
    np.testing.assert_allclose(fe_e, -np.einsum("pkl,pl->pk", pr.fu, v_aff), rtol=1e-10,
                               atol=1e-11 * np.abs(fe_e).max())
    se_e = np.einsum("pqabcd,pcd->pqab", pr.se, e)
    np.testing.assert_allclose(se_e, -np.einsum("pqabl,pl->pqab", pr.su, v_aff), rtol=1e-10,
                               atol=1e-11 * np.abs(se_e).max())
    dissipation = (np.einsum("pk,pkl,pl->p", v, pr.fu, v) - 2 * np.einsum("pk,pk->p", v, fe_e)
                   + np.einsum("pqab,pab->p", se_e, e))
    assert np.all(dissipation >= -1e-10 * np.einsum("pk,pkl,pl->p", v + v_aff, np.abs(pr.fu), v + v_aff))
    # Extension along the line of centres pulls the spheres together (resists separation).
    e_ext = np.einsum("pa,pb->pab", d, d) - np.eye(3) / 3.0
    f_ext = np.einsum("pkab,pab->pk", pr.fe, e_ext)
    pull = np.einsum("pk,pk->p", f_ext[:, 0:3], d)
    assert np.all(pull[xi < 0.5] > 0) and np.all(pull[xi >= 0.5] == 0)


def test_frame_invariance():
    rng = np.random.default_rng(6)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.linalg.det(q))                     # proper rotation
    big_q = np.kron(np.eye(4), q)
    for a_i, a_j in PAIRS:
        r, _ = _pair(rng, a_i, a_j, 0.01)
        pr, prq = _pair_resistance(r, a_i, a_j), _pair_resistance(q @ r, a_i, a_j)
        np.testing.assert_allclose(prq.fu, big_q @ pr.fu @ big_q.T, rtol=1e-10, atol=1e-10 * np.abs(pr.fu).max())
        fe_rot = np.einsum("mn,ka,lb,nab->mkl", big_q, q, q, pr.fe)
        np.testing.assert_allclose(prq.fe, fe_rot, rtol=1e-10, atol=1e-10 * np.abs(pr.fe).max())
        su_rot = np.einsum("ka,lb,mn,qabn->qklm", q, q, big_q, pr.su)
        np.testing.assert_allclose(prq.su, su_rot, rtol=1e-10, atol=1e-10 * np.abs(pr.su).max())
        se_rot = np.einsum("ia,jb,kc,ld,qabcd->qijkl", q, q, q, q, pr.se)
        np.testing.assert_allclose(prq.se, se_rot, rtol=1e-10, atol=1e-10 * np.abs(pr.se).max())


@pytest.mark.parametrize("a_i, a_j", [(1.0, 1.0), (1.0, 1.4)])
def test_squeeze_force_is_reynolds_lubrication(a_i, a_j):
    """Approach at relative speed U: F = 6 pi eta R*^2 U/s (1 + O(xi ln xi)), R* = a_i a_j/(a_i+a_j)."""
    rng = np.random.default_rng(7)
    eta, speed = 2.0, 0.3
    for s in (3e-4, 1e-3):                               # above the default floor xi = 1e-4
        xi = s / (0.5 * (a_i + a_j))
        r, d = _pair(rng, a_i, a_j, xi)
        f_i, _, f_j, _ = _pair_apply(r, a_i, a_j, 0.5 * speed * d, 0 * d, -0.5 * speed * d, 0 * d, eta=eta)
        force_i = -np.asarray(f_i)                        # lubrication force on i
        reduced = a_i * a_j / (a_i + a_j)
        reynolds = 6 * np.pi * eta * reduced**2 * speed / s
        assert np.dot(force_i, d) == pytest.approx(-reynolds, rel=10 * xi * math.log(1 / xi))
        assert np.linalg.norm(np.cross(force_i, d)) < 1e-10 * reynolds
        np.testing.assert_allclose(f_j, -np.asarray(f_i), rtol=1e-14)
        # Exactly the singular X^A terms: 6 pi eta a_i (X11A - X12A) U/2.
        sing = lub.lubrication_scalars(jnp.asarray(xi), a_j / a_i)
        want = 6 * np.pi * eta * a_i * float(sing["XA11"] - sing["XA12"]) * speed / 2
        assert np.dot(force_i, d) == pytest.approx(-want, rel=1e-9)


def test_taper_vanishes_c1_at_cutoff():
    a_i, a_j, cutoff, taper = 1.0, 1.4, 0.5, 0.5
    d = _unit(np.random.default_rng(8))

    def blocks(xi):
        pr = lub.pair_resistance(d * (a_i + a_j) * (1 + xi / 2), a_i, a_j, cutoff=cutoff, taper=taper)
        return jnp.concatenate([pr.fu.ravel(), pr.fe.ravel(), pr.su.ravel(), pr.se.ravel()])

    val = jax.jit(blocks)
    der = jax.jit(jax.jacfwd(blocks))
    scale = np.abs(np.asarray(der(0.375))).max()
    for xi in (cutoff + 1e-9, 0.7, 3.0):
        assert np.all(np.asarray(val(xi)) == 0.0) and np.all(np.asarray(der(xi)) == 0.0)
    assert np.abs(np.asarray(val(cutoff))).max() < 1e-20 * scale
    assert np.abs(np.asarray(der(cutoff))).max() < 1e-12 * scale
    for delta in (1e-3, 1e-5):
        assert np.abs(np.asarray(der(cutoff - delta))).max() < 10 * delta * scale
        assert np.abs(np.asarray(val(cutoff - delta))).max() < 10 * delta**2 * scale
    # Forward mode against central differences, inside the taper.
    h = 1e-6
    np.testing.assert_allclose(der(0.375), (val(0.375 + h) - val(0.375 - h)) / (2 * h), rtol=1e-5, atol=1e-6 * scale)
    start = (1 - taper) * cutoff                           # derivative continuous where the taper starts
    np.testing.assert_allclose(der(start - 1e-8), der(start + 1e-8), rtol=1e-5, atol=1e-6 * scale)
    assert np.abs(np.asarray(val(start - 1e-3))).min() >= 0.0
    # Below the taper the blocks are the untapered singular forms.
    xi = 0.1
    sing = lub.lubrication_scalars(jnp.asarray(xi), a_j / a_i)
    fu = np.asarray(lub.pair_resistance(d * (a_i + a_j) * (1 + xi / 2), a_i, a_j).fu)
    assert d @ fu[:3, :3] @ d == pytest.approx(6 * np.pi * a_i * float(sing["XA11"]), rel=1e-12)


def test_finite_gradients_at_small_zero_and_negative_gaps():
    a_i, a_j = 1.0, 1.4
    d = _unit(np.random.default_rng(9))
    hr = 5e-3

    def total(r, aj):
        pr = lub.pair_resistance(r, a_i, aj)
        return sum(jnp.sum(x**2) for x in pr)

    gaps = [0.2 * hr, 1e-12, 0.0, -0.05, 1e-4 * 1.2, 0.5 * 1.2, 0.25 * 1.2]
    rs = jnp.stack([d * (a_i + a_j + s) for s in gaps] + [jnp.zeros(3)])
    vals, (g_r, g_a) = jax.jit(jax.vmap(jax.value_and_grad(total, argnums=(0, 1)), in_axes=(0, None)))(rs, a_j)
    for out in (vals, g_r, g_a):
        assert np.all(np.isfinite(np.asarray(out)))
    # Overlap and contact are evaluated at the floor: no gap dependence there.
    np.testing.assert_allclose(vals[2], vals[3], rtol=1e-14)
    # Reverse mode against finite differences at ordinary gaps (one inside the taper).
    @jax.jit
    def blocks(r):
        pr = lub.pair_resistance(r, a_i, a_j)
        return jnp.concatenate([pr.fu.ravel(), pr.fe.ravel(), pr.su.ravel(), pr.se.ravel()])

    for s in (0.2 * hr, 0.05, 0.4):
        r0 = jnp.asarray(d * (a_i + a_j + s) + np.array([1e-3, -2e-3, 5e-4]))
        check_grads(blocks, (r0,), order=1, modes=["rev"], eps=1e-7)


def test_pair_resistance_does_not_recompile():
    traces = []

    def f(r, a_i, a_j):
        traces.append(1)
        return lub.pair_resistance(r, a_i, a_j)

    jf = jax.jit(f)
    r, _, a_i, a_j, _, _, _ = _random_batch(10, n=16)
    jf(r, a_i, a_j)
    jf(r * 1.01, a_j, a_i)
    assert len(traces) == 1


def test_pair_options_are_validated():
    r = jnp.array([2.01, 0.0, 0.0])
    with pytest.raises(ValueError, match="cutoff"):
        lub.pair_resistance(r, 1.0, 1.0, cutoff=1.5)
    with pytest.raises(ValueError, match="taper"):
        lub.pair_apply(r, 1.0, 1.0, r, r, r, r, taper=0.0)
    with pytest.raises(ValueError, match="xi_floor"):
        lub.pair_shear_forcing(r, 1.0, 1.0, jnp.zeros((3, 3)), xi_floor=0.2)
