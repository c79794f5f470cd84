"""Tests of jaxsusp.fcm: the Force Coupling Method far field on a Lees-Edwards grid.

The grid solver is checked against references that share none of its code:
closed-form periodic corrections derived below, an exact Fourier-series
(lattice-sum) evaluation of the FCM operators on the sheared lattice, the
closed-form unbounded Gaussian-regularised Stokeslet, and the exact bispherical
two-sphere solutions (Stimson & Jeffery 1926; Maude 1961, Brenner 1961).

Derivations used (one Gaussian FCM sphere, radius a, in a periodic cube L, V = L^3):

* Translation. mu_t = (1/eta V) sum_{k != 0} (2/3) exp(-k^2 sigma^2) / k^2. Write
  exp(-k^2 sigma^2)/k^2 = 1/k^2 - h(k), h = (1 - exp(-k^2 sigma^2))/k^2 smooth with
  h(0) = sigma^2. The 1/k^2 part is the point-force lattice sum (Hasimoto 1959:
  -2.837297/(6 pi eta L), universal). By Poisson summation
  (1/V) sum_{k != 0} h - int h d^3k/(2 pi)^3 = -h(0)/V + O(exp(-L^2/4 sigma^2)),
  so mu_t 6 pi eta a = 1 - 2.837297 (a/L) + 4 pi a sigma^2 / L^3
                     = 1 - 2.837297 (a/L) + 4 (a/L)^3   (sigma^2 = a^2/pi),
  with no (a/L)^6 term (the rigid sphere has 4 pi/3 = 4.18879 and -27.36 (a/L)^6,
  Hasimoto 1959; Sangani & Acrivos 1982). No stresslet is induced: the strain at a sphere
  from its own cubic image lattice vanishes by inversion symmetry.
* Rotation. mu_r = (1/eta V) sum_{k != 0} (1/6) exp(-k^2 sigma_D^2), and
  (1/V) sum_{k != 0} exp(-k^2 sigma_D^2) - int = -1/V + O(exp(-L^2/4 sigma_D^2)), so
  mu_r 8 pi eta a^3 = 1 - (4 pi/3) (a/L)^3 = 1 - phi, i.e. c = 4 pi / 3.
* Stresslet in shear (dilute viscosity). With n = k L / 2 pi, e = n/|n| and
  Q(n) = (ex^2 + ey^2 - 4 ex^2 ey^2)/2 (angular mean 1/5, which alone gives
  the Einstein stresslet), the xy strain rate a stresslet S_xy
  induces on its own lattice is -(S_xy/eta)(1/V) sum_{k != 0} Q exp(-k^2 sigma_D^2),
  hence exactly (to O(exp(-L^2/4 sigma_D^2)))
  S_xy / ((20/3) pi eta a^3 E_xy) = 1 / (1 + 5 phi (C(eps) - 1/5)),
  C(eps) = sum_{n != 0} (Q(n) - 1/5) exp(-eps |n|^2), eps = 4 pi^2 sigma_D^2 / L^2.
  C(0) = 0.3716 (the point-stresslet lattice sum), so
  eta_S = 1 + 2.5 phi (1 - 0.858 phi + O(phi^(5/3))) for a simple cubic array
  sheared along its axes (the phi^(5/3) term is the Gaussian's finite size):
  Einstein's 2.5 phi as phi -> 0.
"""
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.special import erf
from jax.test_util import check_grads

from jaxsusp import fcm

_EPS = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_i, _j, _k] = 1.0
    _EPS[_i, _k, _j] = -1.0


@functools.lru_cache(maxsize=None)
def _solver(box_length, n_grid, radii_kinds=(1.0,), tol=1e-6, fold_strain=True,
            stresslet_tol=1e-10):
    return fcm.fcm_solver(box_length, n_grid, radii_kinds=radii_kinds, tol=tol,
                          fold_strain=fold_strain, stresslet_tol=stresslet_tol)


def _traceless_symmetric(m):
    m = 0.5 * (m + np.swapaxes(m, -1, -2))
    return m - np.trace(m, axis1=-2, axis2=-1)[..., None, None] * np.eye(3) / 3.0


def _basis5():
    """Orthonormal basis (5, 3, 3) of symmetric traceless matrices (jaxsusp.fcm_pair's)."""
    from jaxsusp.fcm_pair import BASIS5

    return BASIS5


# ----------------------------------------------------------------------------
# Reference 1: FCM as an exact Fourier series on the sheared lattice (no grid).
# ----------------------------------------------------------------------------
class SpectralFCM:
    """FCM operators as lattice sums over k = 2 pi/L (n1, n2 - s n1, n3), |k| <= k_max.

    u_hat = P(k) f_hat / (eta k^2), f_hat_j = e^{-i k.Y_j} (F_j D_M + i G_j k D_D),
    D = exp(-k^2 sigma^2 / 2); Gaussian averages are sums of u_hat D e^{i k.Y} / V.
    """

    def __init__(self, positions, radii, box_length, strain_offset, eta=1.0):
        self.y = np.asarray(positions, float)
        self.a = np.asarray(radii, float)
        self.L, self.eta = float(box_length), eta
        sigma = self.a / math.sqrt(math.pi)
        sigma_d = self.a / (6.0 * math.sqrt(math.pi)) ** (1.0 / 3.0)
        k_max = 5.2 / sigma_d.min()  # exp(-k^2 sigma_D^2) < 2e-12 beyond
        m = int(math.ceil(k_max * self.L / (2 * math.pi))) + 1
        m2 = int(math.ceil(m * (1 + abs(strain_offset)))) + 1
        n1, n2, n3 = np.meshgrid(np.arange(-m, m + 1), np.arange(-m2, m2 + 1),
                                 np.arange(-m, m + 1), indexing="ij")
        k = 2 * math.pi / self.L * np.stack([n1, n2 - strain_offset * n1, n3], -1).reshape(-1, 3)
        k2 = np.sum(k**2, -1)
        keep = (k2 > 0) & (k2 <= k_max**2)
        self.k, self.k2 = k[keep], k2[keep]
        self.phase = np.exp(-1j * self.k @ self.y.T)  # (K, N)
        self.d_m = np.exp(-0.5 * self.k2[:, None] * sigma**2)
        self.d_d = np.exp(-0.5 * self.k2[:, None] * sigma_d**2)

    def apply(self, forces, torques, stresslets):
        """Batched grand mobility: (B, N, 3), (B, N, 3), (B, N, 3, 3) -> U, Omega, E."""
        g = stresslets + 0.5 * np.einsum("cdk,bnk->bncd", _EPS, torques)
        f_hat = (np.einsum("qn,bnc->bqc", self.phase * self.d_m, forces)
                 + 1j * np.einsum("qn,bncd,qd->bqc", self.phase * self.d_d, g, self.k,
                                  optimize=True))
        kf = np.einsum("qc,bqc->bq", self.k, f_hat) / self.k2
        u_hat = (f_hat - self.k[None] * kf[..., None]) / (self.eta * self.k2[None, :, None])
        back = np.conj(self.phase)
        volume = self.L**3
        velocity = np.einsum("qn,bqc->bnc", back * self.d_m, u_hat).real / volume
        grad = np.einsum("qn,qd,bqc->bndc", 1j * back * self.d_d, self.k, u_hat,
                         optimize=True).real / volume
        rotation = 0.5 * np.einsum("ijk,bnjk->bni", _EPS, grad)
        return velocity, rotation, 0.5 * (grad + np.swapaxes(grad, -1, -2))

    def rigid(self, forces, torques, velocity_gradient=np.zeros((3, 3))):
        """Rigid spheres (strain rate zero on each) by a dense solve; total U, Omega, S."""
        n = len(self.a)
        basis = _basis5()
        e_inf = _traceless_symmetric(velocity_gradient)
        _, _, e0 = self.apply(forces[None], torques[None], np.zeros((1, n, 3, 3)))
        rhs = np.einsum("bij,nij->nb", basis, e_inf[None] + e0[0]).ravel()
        if not hasattr(self, "_m_ss"):
            unit = np.zeros((5 * n, n, 3, 3))
            for col in range(5 * n):
                unit[col, col // 5] = basis[col % 5]
            _, _, e_cols = self.apply(np.zeros((5 * n, n, 3)), np.zeros((5 * n, n, 3)), unit)
            self._m_ss = -np.einsum("bij,cnij->nbc", basis, e_cols).reshape(5 * n, 5 * n)
        coeff = np.linalg.solve(self._m_ss, rhs).reshape(n, 5)
        stresslets = np.einsum("nb,bij->nij", coeff, basis)
        u, om, _ = self.apply(forces[None], torques[None], stresslets[None])
        omega_inf = 0.5 * np.einsum("ijk,kj->i", _EPS, velocity_gradient)
        return u[0] + self.y @ velocity_gradient.T, om[0] + omega_inf, stresslets


# ----------------------------------------------------------------------------
# Reference 2: unbounded FCM pair, closed-form Gaussian-regularised Stokeslet.
# ----------------------------------------------------------------------------
def _regularised_stokeslet(x, tau2):
    """Oseen tensor convolved with a Gaussian of variance tau2 (per axis), eta = 1.

    G = (delta lap - grad grad) Phi / (8 pi), Phi = |x| * Gaussian
      = (r + tau2/r) erf(r/sqrt(2 tau2)) + sqrt(2 tau2/pi) exp(-r^2/2 tau2);
    far field: Oseen + tau2 (delta - 3 e e) / (8 pi r^3)."""
    r = jnp.sqrt(jnp.sum(x * x))
    t = jnp.sqrt(tau2)
    g = erf(r / (jnp.sqrt(2.0) * t))
    p = jnp.sqrt(2.0 / jnp.pi) / t * jnp.exp(-r * r / (2.0 * tau2))
    d1 = (1.0 - tau2 / r**2) * g + tau2 / r * p  # Phi'
    d2 = 2.0 * tau2 / r**3 * g - 2.0 * tau2 / r**2 * p  # Phi''
    e = x / r
    return ((d2 + d1 / r) * jnp.eye(3) + (d1 / r - d2) * jnp.outer(e, e)) / (8.0 * jnp.pi)


_d_stokeslet = jax.jit(jax.jacfwd(_regularised_stokeslet))  # [a, c, d] = d_d G_ac
_dd_stokeslet = jax.jit(jax.jacfwd(jax.jacfwd(_regularised_stokeslet)))  # [a, c, d, b]
_regularised_stokeslet_jit = jax.jit(_regularised_stokeslet)


def _unbounded_rigid_pair(y, a, forces):
    """Two rigid FCM spheres in unbounded fluid: velocities (2, 3) for forces (2, 3).

    Gaussians convolve: the kernel between envelopes of variances v_i, v_j is the
    Stokeslet regularised with tau2 = v_i + v_j; the dipole kernels are its
    derivatives. Isolated-sphere stresslet self block 3/(20 pi a^3) (exact)."""
    var_m = a**2 / math.pi
    var_d = a**2 / (6.0 * math.sqrt(math.pi)) ** (2.0 / 3.0)
    basis = _basis5()

    def strain(i, f, g):  # <grad u>_i from particle j = 1 - i
        j = 1 - i
        x = jnp.asarray(y[i] - y[j])
        grad = (jnp.einsum("acb,c->ba", _d_stokeslet(x, var_d[i] + var_m[j]), f)
                + jnp.einsum("acdb,cd->ba", _dd_stokeslet(x, var_d[i] + var_d[j]), g))
        return 0.5 * (grad + grad.T)

    rhs = np.zeros(10)
    m_ss = np.zeros((10, 10))
    for i in range(2):
        j = 1 - i
        rhs[5 * i:5 * i + 5] = np.einsum("bkl,kl->b", basis, strain(i, forces[j], np.zeros((3, 3))))
        m_ss[5 * i:5 * i + 5, 5 * i:5 * i + 5] = 3.0 / (20.0 * math.pi * a[i] ** 3) * np.eye(5)
        for q in range(5):
            m_ss[5 * i:5 * i + 5, 5 * j + q] = -np.einsum(
                "bkl,kl->b", basis, strain(i, np.zeros(3), basis[q]))
    coeff = np.linalg.solve(m_ss, rhs).reshape(2, 5)
    s = np.einsum("nb,bkl->nkl", coeff, basis)
    out = []
    for i in range(2):
        j = 1 - i
        x = jnp.asarray(y[i] - y[j])
        u = (_regularised_stokeslet_jit(x, var_m[i] + var_m[j]) @ forces[j]
             + jnp.einsum("acd,cd->a", _d_stokeslet(x, var_m[i] + var_d[j]), s[j]))
        out.append(forces[i] / (6.0 * math.pi * a[i]) + np.asarray(u))
    return np.array(out)


# ----------------------------------------------------------------------------
# Reference 3: exact two equal spheres along their line of centres.
# ----------------------------------------------------------------------------
def _bispherical_drag(r, approaching):
    """Drag factor F / (6 pi eta a U) of two equal spheres (a = 1, centres r apart).

    Moving together: Stimson & Jeffery 1926. Approaching each other: Maude 1961,
    Brenner 1961. alpha = arccosh(r/2); terms decay like exp(-(2n+1) alpha)."""
    alpha = math.acosh(r / 2.0)
    n = np.arange(1, int(300.0 / alpha) + 1, dtype=float)
    sh = math.sinh(alpha)
    c = n * (n + 1) / ((2 * n - 1) * (2 * n + 3))
    if approaching:
        bracket = ((4 * np.cosh((n + 0.5) * alpha) ** 2 + (2 * n + 1) ** 2 * sh**2)
                   / (2 * np.sinh((2 * n + 1) * alpha) - (2 * n + 1) * math.sinh(2 * alpha)) - 1)
    else:
        bracket = 1 - ((4 * np.sinh((n + 0.5) * alpha) ** 2 - (2 * n + 1) ** 2 * sh**2)
                       / (2 * np.sinh((2 * n + 1) * alpha) + (2 * n + 1) * math.sinh(2 * alpha)))
    return 4.0 / 3.0 * sh * np.sum(c * bracket)


def _exact_x_functions(r):
    """Exact x11a, x12a (mobility / (1/6 pi eta a)) of two equal spheres."""
    together = 1.0 / _bispherical_drag(r, approaching=False)  # x11a + x12a
    opposite = 1.0 / _bispherical_drag(r, approaching=True)  # x11a - x12a
    return 0.5 * (together + opposite), 0.5 * (together - opposite)


def test_bispherical_reference_reproduces_far_field_series():
    # Guards the reference itself: x11a = 1 - 15/(4 r^4) + O(r^-6),
    # x12a = 3/(2r) - 1/r^3 + 75/(4 r^7) + ... (Batchelor 1976; Kim & Karrila 1991).
    for r in (10.0, 20.0):
        x11, x12 = _exact_x_functions(r)
        assert abs(x11 - (1 - 15 / (4 * r**4))) < 10 / r**6
        assert abs(x12 - (1.5 / r - 1 / r**3)) < 25 / r**7


# ----------------------------------------------------------------------------
# One sphere in a periodic cube
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("a, box_length, n_grid", [(1.0, 8.0, 32), (1.4, 10.0, 40)])
def test_periodic_self_mobility_matches_gaussian_hasimoto(a, box_length, n_grid):
    x = a / box_length
    mu_t, mu_r = fcm.periodic_self_mobility(a, box_length, n_grid)
    # Hasimoto 1959's universal a/L term plus the Gaussian's own +4 (a/L)^3
    # (module docstring); nothing else to O(exp(-L^2/4 sigma^2)).
    gaussian_t = 1 - fcm.HASIMOTO_CONSTANT * x + 4 * x**3
    assert mu_t == pytest.approx(gaussian_t, abs=1e-8)
    # The rigid-sphere series (4 pi/3 (a/L)^3 - 27.36 (a/L)^6) is measurably different.
    rigid_t = 1 - fcm.HASIMOTO_CONSTANT * x + 4 * math.pi / 3 * x**3 - 27.36 * x**6
    assert abs(mu_t - rigid_t) > 1e3 * 1e-8
    # Rotation: 1 - (4 pi / 3)(a/L)^3 exactly for the Gaussian rotlet.
    assert mu_r == pytest.approx(1 - 4 * math.pi / 3 * x**3, abs=1e-8)


def test_self_mobility_converges_spectrally_with_grid_spacing():
    box_length, x = 12.0, 1.0 / 12.0
    sigma, sigma_d = fcm.monopole_width(1.0), fcm.dipole_width(1.0)
    n_grids = np.array([24, 28, 32])
    err_t, err_r = [], []
    for n in n_grids:
        solver = _solver(box_length, int(n), tol=1e-10)
        y = jnp.array([[6.0, 6.0, 6.0]]) + jnp.array([[0.31, 0.17, 0.23]]) * solver.grid.h
        e = jnp.eye(3)[:1]
        zero = jnp.zeros((1, 3))
        res_t = solver.mobility(y, jnp.ones(1), e, zero, 0.0)
        res_r = solver.mobility(y, jnp.ones(1), zero, e, 0.0)
        err_t.append(abs(float(res_t.velocity[0, 0]) * 6 * math.pi
                         - (1 - fcm.HASIMOTO_CONSTANT * x + 4 * x**3)))
        err_r.append(abs(float(res_r.angular_velocity[0, 0]) * 8 * math.pi
                         - (1 - 4 * math.pi / 3 * x**3)))
    err_t, err_r = np.array(err_t), np.array(err_r)
    h = box_length / n_grids
    # Algebraic orders would give constant log-log slopes; spectral convergence
    # gives slopes that keep growing, far beyond any fixed order.
    slopes = np.diff(np.log(err_r)) / np.diff(np.log(h))
    assert np.all(np.diff(slopes) > 0) and slopes[-1] > 15
    # The aliasing error exp(-pi^2 sigma^2 / h^2): fit ln err against (sigma/h)^2.
    rate_r = np.polyfit((sigma_d / h) ** 2, np.log(err_r), 1)[0]
    assert rate_r == pytest.approx(-math.pi**2, rel=0.1)
    rate_t = np.polyfit((sigma / h) ** 2, np.log(err_t), 1)[0]
    assert rate_t == pytest.approx(-math.pi**2, rel=0.15)
    assert err_t[0] < 1e-6 and err_r[-1] < 1e-5


# ----------------------------------------------------------------------------
# Grid against the exact lattice sums, sheared lattice included
# ----------------------------------------------------------------------------
_Y3 = np.array([[1.3, 2.9, 7.7], [6.2, 8.1, 3.4], [10.1, 4.4, 9.6]])
_A3 = np.array([1.0, 1.4, 1.0])
_RNG = np.random.default_rng(7)
_F3 = _RNG.normal(size=(3, 3))
_T3 = _RNG.normal(size=(3, 3))
_S3 = _traceless_symmetric(_RNG.normal(size=(3, 3, 3)))


def _rel_err(a, b):
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("strain_offset", [0.0, 0.3, -0.5])
def test_grand_mobility_matches_lattice_sum_on_sheared_lattice(strain_offset):
    # tol = 1e-8 through grid_for_accuracy: the measured error must honour it.
    tol, box_length = 1e-8, 12.0
    n = fcm.grid_for_accuracy(1.0, box_length, tol)
    solver = _solver(box_length, n, (1.0, 1.4), tol)
    ref = SpectralFCM(_Y3, _A3, box_length, strain_offset)
    u, om, e = solver.apply(jnp.array(_Y3), jnp.array(_A3), jnp.array(_F3), jnp.array(_T3),
                            jnp.array(_S3), strain_offset)
    u_ref, om_ref, e_ref = ref.apply(_F3[None], _T3[None], _S3[None])
    assert _rel_err(u, u_ref[0]) < tol
    assert _rel_err(om, om_ref[0]) < tol
    assert _rel_err(e, e_ref[0]) < tol


def test_windows_wrapping_the_box_match_lattice_sum_and_prebuilt_windows_match_apply():
    # Centres within a node of the faces: every window wraps (the k slices of
    # spreading fold back across the box), on the sheared lattice.
    tol, box_length, s = 1e-8, 12.0, 0.3
    n = fcm.grid_for_accuracy(1.0, box_length, tol)
    solver = _solver(box_length, n, (1.0, 1.4), tol)
    y = np.array([[0.05, 11.97, 0.02], [11.9, 0.1, 11.95], [6.0, 6.1, 11.99]])
    ref = SpectralFCM(y, _A3, box_length, s)
    args = (jnp.array(_F3), jnp.array(_T3), jnp.array(_S3))
    u, om, e = solver.apply(jnp.array(y), jnp.array(_A3), *args, s)
    u_ref, om_ref, e_ref = ref.apply(_F3[None], _T3[None], _S3[None])
    assert _rel_err(u, u_ref[0]) < tol
    assert _rel_err(om, om_ref[0]) < tol
    assert _rel_err(e, e_ref[0]) < tol
    win = solver.windows(jnp.array(y), jnp.array(_A3), s)
    assert win.kinds[0].weights.shape == (3, 4, solver.grid.window**3)
    for got, want in zip(solver.apply_windows(win, *args), (u, om, e)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-14 * float(jnp.max(jnp.abs(want))))
    # Windows sized per radius kind: the small spheres' is narrower, the accuracy the same.
    per_kind = fcm.fcm_solver(box_length, n, radii_kinds=(1.0, 1.4), tol=tol, stresslet_tol=1e-10,
                              particle_radii=_A3)
    assert per_kind.grid.half_widths[0] < per_kind.grid.half_widths[1] == solver.grid.half_width
    u_k, om_k, e_k = per_kind.apply(jnp.array(y), jnp.array(_A3), *args, s)
    assert _rel_err(u_k, u_ref[0]) < tol
    assert _rel_err(om_k, om_ref[0]) < tol
    assert _rel_err(e_k, e_ref[0]) < tol


def test_single_precision_grid_matches_the_double_one():
    """precision="float32": spreading, FFTs and interpolation in single precision,
    the particles' moments in double. At the far field's accuracy (tol 1e-3,
    per-kind windows) it meets the lattice sum as the float64 grid does and
    differs from it by single-precision round-off only."""
    tol, box_length, s = 1e-3, 12.0, 0.3
    n = fcm.grid_for_accuracy(1.0, box_length, tol)
    y = jnp.array(_Y3)
    args = (jnp.array(_F3), jnp.array(_T3), jnp.array(_S3))
    solvers = {p: fcm.fcm_solver(box_length, n, radii_kinds=(1.0, 1.4), tol=tol, particle_radii=_A3, precision=p)
               for p in ("float64", "float32")}
    assert solvers["float32"].grid.precision == "float32"
    win = solvers["float32"].windows(y, jnp.array(_A3), s)
    assert all(w.weights.dtype == jnp.float32 and w.xy.dtype == jnp.float32 for w in win.kinds)
    assert solvers["float32"].spread(y, jnp.array(_A3), *args, s).dtype == jnp.float32
    ref = SpectralFCM(_Y3, _A3, box_length, s).apply(_F3[None], _T3[None], _S3[None])
    double = solvers["float64"].apply(y, jnp.array(_A3), *args, s)
    single = solvers["float32"].apply(y, jnp.array(_A3), *args, s)
    for got, want, r in zip(single, double, ref):
        assert got.dtype == jnp.float64
        assert _rel_err(got, r[0]) < tol
        diff = _rel_err(got, np.asarray(want))
        assert 1e-12 < diff < 1e-5, diff
    with pytest.raises(ValueError, match="precision"):
        fcm.fcm_solver(box_length, n, precision="float16")


def test_rigid_mobility_in_shear_matches_lattice_sum():
    tol, box_length, s = 1e-8, 12.0, 0.3
    solver = _solver(box_length, fcm.grid_for_accuracy(1.0, box_length, tol), (1.0, 1.4), tol)
    grad_u = np.array(fcm.simple_shear_gradient(0.7))
    res = solver.mobility(jnp.array(_Y3), jnp.array(_A3), jnp.array(_F3), jnp.array(_T3), s,
                          jnp.array(grad_u))
    u_ref, om_ref, s_ref = SpectralFCM(_Y3, _A3, box_length, s).rigid(_F3, _T3, grad_u)
    assert _rel_err(res.velocity, u_ref) < 10 * tol
    assert _rel_err(res.angular_velocity, om_ref) < 10 * tol
    assert _rel_err(res.stresslet, s_ref) < 10 * tol
    assert bool(res.info.converged) and float(res.info.residual) < 1e-10


def test_near_tie_positions_keep_weights_on_their_nodes():
    # x/h - s j landing (to rounding) half-way between two nodes: the node index
    # and the offset r must come from one rounding (a mismatch once moved a
    # node's weight to its neighbour under jit, a 1e-4 relative error here).
    box_length, n, s = 12.0, 48, 0.3
    solver = _solver(box_length, n, (1.0, 1.4), 1e-8)
    y = np.array([[2.1, 3.3, 1.7], [8.1 + 6 * s, 9.3, 7.7]])  # 8.4 - 0.3 * 13 = 4.5
    a = np.array([1.0, 1.4])
    u, om, e = solver.apply(jnp.array(y), jnp.array(a), jnp.array(_F3[:2]), jnp.array(_T3[:2]),
                            jnp.array(_S3[:2]), s)
    u_ref, om_ref, e_ref = SpectralFCM(y, a, box_length, s).apply(_F3[None, :2], _T3[None, :2],
                                                                  _S3[None, :2])
    assert _rel_err(u, u_ref[0]) < 1e-8
    assert _rel_err(om, om_ref[0]) < 1e-8
    assert _rel_err(e, e_ref[0]) < 1e-8


def test_grand_mobility_is_symmetric_positive_semidefinite():
    # Interpolation is the adjoint of spreading and the Stokes multiplier is
    # symmetric (Nyquist modes dropped), so [U; Omega; -E] = M [F; T; S] with M = M^T >= 0.
    solver = _solver(12.0, 48, (1.0, 1.4), 1e-8)
    y, a = jnp.array(_Y3[:2]), jnp.array(_A3[:2])
    basis = _basis5()
    cols = []
    for p in range(2):
        for c in range(11):
            f, t, s = np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3, 3))
            if c < 3:
                f[p, c] = 1.0
            elif c < 6:
                t[p, c - 3] = 1.0
            else:
                s[p] = basis[c - 6]
            cols.append((f, t, s))
    f, t, s = (jnp.array(np.stack(z)) for z in zip(*cols))
    u, om, e = jax.vmap(solver.apply, in_axes=(None, None, 0, 0, 0, None))(y, a, f, t, s, 0.37)
    e5 = -np.einsum("bkl,cnkl->cnb", basis, np.asarray(e))
    # m[source (particle, kind), observable (particle, kind)]: same ordering both ways
    m = np.concatenate([np.concatenate([np.asarray(u)[:, q], np.asarray(om)[:, q], e5[:, q]],
                                       axis=1) for q in range(2)], axis=1)
    assert np.max(np.abs(m - m.T)) < 1e-12 * np.max(np.abs(m))
    assert np.min(np.linalg.eigvalsh(0.5 * (m + m.T))) > -1e-12 * np.max(np.abs(m))


def test_sheared_lattice_offsets_one_apart_give_the_same_flow():
    # s and s + 1 (and s = 1/2, -1/2) are the same lattice on different oblique
    # grids: unfolded, each has its own wave vectors, windows and aliasing.
    box_length = 12.0
    unfolded = _solver(box_length, 48, (1.0, 1.4), 1e-8, False)
    folded = _solver(box_length, 48, (1.0, 1.4), 1e-8, True)
    y, a, f, t = jnp.array(_Y3), jnp.array(_A3), jnp.array(_F3), jnp.array(_T3)
    grad_u = fcm.simple_shear_gradient(1.0)

    def run(solver, s):
        r = solver.mobility(y, a, f, t, s, grad_u)
        return np.concatenate([np.ravel(r.velocity), np.ravel(r.angular_velocity),
                               np.ravel(r.stresslet)])

    at_0, at_1 = run(unfolded, 0.0), run(unfolded, 1.0)
    # the s = 1 grid resolves less (its zone reaches |k| = pi/(sqrt(2) h) only)
    assert np.max(np.abs(at_0 - at_1)) < 1e-6 * np.max(np.abs(at_0))
    at_p, at_m = run(unfolded, 0.5), run(unfolded, -0.5)
    assert np.max(np.abs(at_p - at_m)) < 1e-9 * np.max(np.abs(at_p))
    # and the lattice at s = 1/2 is a different lattice from s = 0
    assert np.max(np.abs(at_p - at_0)) > 1e-4 * np.max(np.abs(at_0))
    # folding maps s = 1 onto s = 0 and s = 1/2 onto -1/2 (same grid, same numbers)
    np.testing.assert_allclose(run(folded, 1.0), at_0, rtol=0, atol=1e-12 * np.max(np.abs(at_0)))
    np.testing.assert_allclose(run(folded, 0.5), at_m, rtol=0, atol=1e-12 * np.max(np.abs(at_m)))


# ----------------------------------------------------------------------------
# Two spheres against the exact two-sphere mobility
# ----------------------------------------------------------------------------
def test_pair_mobility_matches_exact_two_sphere_values():
    """FCM (rigid, periodic grid, images removed) against exact two-sphere mobilities.

    Images are removed consistently: grid - (lattice-sum FCM - unbounded FCM),
    the two references being the same Gaussian model, periodic and unbounded.
    Tolerance 2e-3 on the mobility functions (units 1/(6 pi eta a)): FCM's own
    modelling error, chiefly the r^-3 term of x12a, y12a (Gaussian 3/pi and
    3/2pi against 1 and 1/2 for rigid spheres, i.e. 4.5e-2/r^3) and the induced
    multipoles beyond the stresslet missing from x11a (about 1.3e-3 at r = 4a).
    """
    # Removing the images exactly lets the box be small (r = 8a > L/2 included).
    box_length, n = 12.0, 36
    solver = _solver(box_length, n, (1.0,), 1e-6)
    centre = np.full(3, box_length / 2) + np.array([0.13, 0.27, 0.41])
    for r in (4.0, 6.0, 8.0):
        y = np.stack([centre - [r / 2, 0, 0], centre + [r / 2, 0, 0]])
        lattice = SpectralFCM(y, np.ones(2), box_length, 0.0)
        funcs, funcs_monopole = {}, {}
        for d, name in ((0, "x"), (1, "y")):
            f = np.zeros((2, 3))
            f[0, d] = 1.0
            grid_u = np.asarray(solver.mobility(jnp.array(y), jnp.ones(2), jnp.array(f),
                                                jnp.zeros((2, 3)), 0.0).velocity)
            periodic_u = lattice.rigid(f, np.zeros((2, 3)))[0]
            unbounded_u = _unbounded_rigid_pair(y, np.ones(2), f)
            # the grid is the lattice sum to the grid tolerance
            assert np.max(np.abs(grid_u - periodic_u)) < 1e-7
            u = (grid_u - periodic_u + unbounded_u) * 6 * math.pi
            funcs[name + "11"], funcs[name + "12"] = u[0, d], u[1, d]
            # without the rigidity stresslets (monopoles only), for contrast
            grid_m = np.asarray(solver.apply(jnp.array(y), jnp.ones(2), jnp.array(f),
                                             jnp.zeros((2, 3)), jnp.zeros((2, 3, 3)), 0.0)[0])
            periodic_m = lattice.apply(f[None], np.zeros((1, 2, 3)), np.zeros((1, 2, 3, 3)))[0][0]
            funcs_monopole[name + "11"] = (grid_m - periodic_m)[0, d] * 6 * math.pi + 1.0
        x11, x12 = _exact_x_functions(r)
        assert funcs["x11"] == pytest.approx(x11, abs=2e-3)
        assert funcs["x12"] == pytest.approx(x12, abs=2e-3)
        # perpendicular: y11a = 1 - 17/(16 r^6) + O(r^-8), y12a = 3/(4r) + 1/(2r^3)
        # + O(r^-7) (method of reflections; Kim & Karrila 1991, ch. 8)
        assert funcs["y11"] == pytest.approx(1 - 17 / (16 * r**6), abs=2e-3)
        assert funcs["y12"] == pytest.approx(0.75 / r + 0.5 / r**3, abs=2e-3)
        if r == 4.0:
            # the stresslets carry the -15/(4 r^4) reflection of x11a: without
            # them the error is ten times larger
            assert abs(funcs_monopole["x11"] - x11) > 5 * abs(funcs["x11"] - x11)


# ----------------------------------------------------------------------------
# Shear flow
# ----------------------------------------------------------------------------
@pytest.mark.parametrize("strain_offset", [0.0, 0.3])
def test_force_free_spheres_in_shear_follow_the_flow(strain_offset):
    gammadot, box_length = 0.8, 12.0
    solver = _solver(box_length, 48, (1.0, 1.4), 1e-8)
    grad_u = fcm.simple_shear_gradient(gammadot)
    # A body-centred pair of unequal spheres: every sphere is a centre of
    # inversion of the whole periodic suspension, so it moves with the ambient flow.
    y = jnp.array([[2.1, 3.3, 1.7], [8.1 + 6.0 * strain_offset, 9.3, 7.7]])
    a = jnp.array([1.0, 1.4])
    zero = jnp.zeros((2, 3))
    res = solver.mobility(y, a, zero, zero, strain_offset, grad_u)
    np.testing.assert_allclose(res.velocity, y @ grad_u.T, rtol=0, atol=1e-7 * gammadot)
    if strain_offset == 0.0:
        # a cubic cell also keeps the rotation at the vorticity rate, -gammadot/2 e_z
        np.testing.assert_allclose(res.angular_velocity, [[0, 0, -gammadot / 2]] * 2,
                                   rtol=0, atol=1e-7 * gammadot)
    # in general (sheared cell) the rotation carries an O(phi) lattice term: lattice sum
    ref = SpectralFCM(np.asarray(y), np.asarray(a), box_length, strain_offset)
    u_ref, om_ref, s_ref = ref.rigid(np.zeros((2, 3)), np.zeros((2, 3)), np.asarray(grad_u))
    np.testing.assert_allclose(res.angular_velocity, om_ref, rtol=0, atol=1e-7 * gammadot)
    np.testing.assert_allclose(res.stresslet, s_ref, rtol=0, atol=1e-7 * np.max(np.abs(s_ref)))


def _lattice_stresslet_sum(eps):
    """C(eps) = sum_{n != 0} (Q(n) - 1/5) exp(-eps n^2) over Z^3 (module docstring)."""
    m = int(math.ceil(math.sqrt(40.0 / eps)))
    r = np.arange(-m, m + 1)
    nx, ny, nz = np.meshgrid(r, r, r, indexing="ij", sparse=True)
    n2 = (nx**2 + ny**2 + nz**2).astype(float)
    n2[m, m, m] = 1.0  # excluded below
    q = 0.5 * (nx**2 + ny**2 - 4.0 * nx**2 * ny**2 / n2) / n2 - 0.2
    w = q * np.exp(-eps * n2)
    w[m, m, m] = 0.0
    return float(np.sum(w))


def test_dilute_suspension_stresslet_is_einstein_with_lattice_correction():
    """Rigidity stresslet of one sphere per periodic cube in simple shear.

    Compared against (i) the exact lattice result of the module docstring,
    S_xy / S_Einstein = 1 / (1 + 5 phi (C(eps) - 1/5)), and (ii) Einstein's
    eta_S = 1 + 2.5 phi, recovered as phi -> 0 with the simple-cubic correction
    -0.858 phi (C(0) = 0.3716)."""
    gammadot = 1.0
    grad_u = fcm.simple_shear_gradient(gammadot)
    sigma_d = fcm.dipole_width(1.0)
    deviations, phis = [], []
    for box_length, n, radii in ((8.0, 32, (1.0,)), (12.0, 48, (1.0, 1.4))):
        solver = _solver(box_length, n, radii, 1e-8 if box_length == 12.0 else 1e-6)
        y = jnp.array([[0.3, 0.2, 0.1]]) * box_length
        zero = jnp.zeros((1, 3))
        res = solver.mobility(y, jnp.ones(1), zero, zero, 0.0, grad_u)
        phi = 4 * math.pi / 3 / box_length**3
        s_einstein = 20 / 3 * math.pi * gammadot / 2
        ratio = float(res.stresslet[0, 0, 1]) / s_einstein
        c = _lattice_stresslet_sum(4 * math.pi**2 * sigma_d**2 / box_length**2)
        assert ratio == pytest.approx(1 / (1 + 5 * phi * (c - 0.2)), abs=1e-8)
        stress = fcm.stresslet_stress(res.stresslet, box_length**3)
        eta_s = 1 + float(stress[0, 1]) / gammadot
        deviations.append((eta_s - 1) / (2.5 * phi) - 1)
        phis.append(phi)
    # Einstein: (eta_S - 1)/(2.5 phi) -> 1, the remainder b1 phi + b2 phi^(5/3):
    # b1 = 1 - 5 C(0) from the point-stresslet lattice sum (Richardson in eps),
    # b2 phi^(5/3) the Gaussian's finite size (sigma_D^2/L^2 relative to b1 phi).
    deviations, phis = np.array(deviations), np.array(phis)
    assert np.all(np.abs(deviations) < 1.2 * phis)
    b1, b2 = np.linalg.solve(np.stack([phis, phis ** (5 / 3)], 1), deviations)
    c1, c2 = _lattice_stresslet_sum(0.02), _lattice_stresslet_sum(0.01)
    c0 = 2 * c2 - c1
    assert c0 == pytest.approx(0.3716, abs=5e-4)
    assert b1 == pytest.approx(1 - 5 * c0, abs=0.03)
    assert 0 < b2 < 5


# ----------------------------------------------------------------------------
# The stresslet (rigidity) iteration
# ----------------------------------------------------------------------------
def _dilute_configuration(n_particles, box_length, seed):
    """Random non-overlapping spheres (radii 1 and 1.4) by rejection, gap >= 0.2."""
    rng = np.random.default_rng(seed)
    radii = np.where(np.arange(n_particles) % 2 == 0, 1.0, 1.4)
    pos = []
    while len(pos) < n_particles:
        p = rng.uniform(0, box_length, 3)
        ok = True
        for q, aq in zip(pos, radii):
            d = p - q
            d -= box_length * np.round(d / box_length)
            if np.linalg.norm(d) < radii[len(pos)] + aq + 0.2:
                ok = False
                break
        if ok:
            pos.append(p)
    return np.array(pos), radii


def test_stresslet_iteration_converges_and_reports():
    box_length = 10.0
    solver = _solver(box_length, 32, (1.0, 1.4), 1e-4, True, 1e-8)
    y, a = _dilute_configuration(24, box_length, seed=3)  # phi = 0.19
    rng = np.random.default_rng(4)
    f, t = jnp.array(rng.normal(size=(24, 3))), jnp.array(rng.normal(size=(24, 3)))
    grad_u = fcm.simple_shear_gradient(1.0)
    y, a = jnp.array(y), jnp.array(a)
    res = solver.mobility(y, a, f, t, 0.2, grad_u)
    info = res.info
    assert bool(info.converged)
    assert 3 <= int(info.iterations) < 100
    assert int(info.fft_round_trips) == int(info.iterations) + 2
    assert float(info.residual) < 1e-8
    # independent check of rigidity: the strain rate the returned stresslets leave
    # (traceless part: the trace of the averaged strain is the grid's own
    # divergence error, ~tol, and is no part of the rigidity condition)
    _, _, e = solver.apply(y, a, f, t, res.stresslet, 0.2)
    left = _traceless_symmetric(np.asarray(e) + np.asarray(0.5 * (grad_u + grad_u.T)))
    a_col = np.asarray(a)[:, None]
    e_scale = np.sqrt(24 * 0.5 + np.sum((np.asarray(f) / (6 * np.pi * a_col**2)) ** 2)
                      + np.sum((np.asarray(t) / (8 * np.pi * a_col**3)) ** 2))
    assert np.linalg.norm(left) / e_scale < 2e-8
    # stresslets are symmetric and traceless
    s = np.asarray(res.stresslet)
    np.testing.assert_allclose(s, _traceless_symmetric(s), atol=1e-14)
    # warm start from the converged stresslets: no iteration needed, same answer
    warm = solver.mobility(y, a, f, t, 0.2, grad_u, stresslet_guess=res.stresslet)
    assert int(warm.info.iterations) == 0
    np.testing.assert_allclose(warm.velocity, res.velocity, atol=1e-8)
    # stresslet_stress is (1/V) sum S
    np.testing.assert_allclose(fcm.stresslet_stress(res.stresslet, box_length**3),
                               s.sum(0) / box_length**3, rtol=1e-14)


def test_no_recompilation_on_second_call():
    solver = _solver(10.0, 32, (1.0, 1.4), 1e-4, True, 1e-8)
    y, a = _dilute_configuration(24, 10.0, seed=3)
    f = np.ones((24, 3))
    grad_u = fcm.simple_shear_gradient(1.0)
    solver.mobility(jnp.array(y), jnp.array(a), jnp.array(f), jnp.zeros((24, 3)), 0.1, grad_u)
    size = solver.mobility._cache_size()
    # new positions, forces, torques, strain offset (across the fold) and shear rate
    solver.mobility(jnp.array(y + 0.3), jnp.array(a), jnp.array(-f), jnp.ones((24, 3)), 0.7,
                    2.0 * grad_u)
    assert solver.mobility._cache_size() == size


# ----------------------------------------------------------------------------
# Gradients
# ----------------------------------------------------------------------------
_GRAD_SOLVER = dict(box_length=8.0, n_grid=24, radii_kinds=(1.0, 1.4), tol=1e-4,
                    fold_strain=True, stresslet_tol=1e-11)


def _differentiable_outputs(y, f, grad_u, s):
    """All outputs of the rigid mobility as one vector (one jvp / vjp compile)."""
    solver = _solver(**_GRAD_SOLVER)
    a = jnp.array([1.0, 1.4, 1.0])[: y.shape[0]]
    t = 0.5 * jnp.roll(f, 1, axis=1)  # torques too, vanishing with the forces
    r = solver.mobility(y, a, f, t, s, grad_u)
    return jnp.concatenate([r.velocity.ravel(), r.angular_velocity.ravel(),
                            r.stresslet.ravel(), r.info.residual[None]])


def test_gradients_match_finite_differences():
    y = jnp.array([[1.1, 2.2, 3.3], [4.4, 1.3, 5.2], [6.1, 6.2, 1.7]])
    f = jnp.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.3], [0.0, 0.0, -1.0]])
    grad_u = fcm.simple_shear_gradient(1.0)
    # Forward mode (the inverse problem's) and reverse mode through the
    # implicit-function-theorem rule of the rigidity solve, in positions,
    # forces, ambient flow and the Lees-Edwards strain offset. (residual is
    # reported without gradient: its entry is constant to the checks.)
    check_grads(lambda y, f, g, s: _differentiable_outputs(y, f, g, s)[:-1],
                (y, f, grad_u, 0.23), order=1, modes=("fwd", "rev"),
                eps=1e-5, atol=1e-4, rtol=1e-4)


def test_gradients_finite_at_singular_points():
    # No forcing at all (zero right-hand side, zero residual scale) with a
    # sphere exactly on a node, at the folding point s = -1/2: the k = 0 mode,
    # the residual division and the rigidity solve are all guarded.
    y = jnp.array([[2.0, 2.0, 2.0], [5.0, 5.0, 6.0], [3.0, 6.5, 5.5]])
    zero = jnp.zeros((3, 3))

    def total(y, f, g, s):
        return jnp.sum(_differentiable_outputs(y, f, g, s) ** 2)

    grads = jax.grad(total, argnums=(0, 1, 2, 3))(y, zero, zero, -0.5)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in grads)
    out, tangent = jax.jvp(lambda y, f, g, s: _differentiable_outputs(y, f, g, s),
                           (y, zero, zero, -0.5), (y, zero, zero.at[0, 1].set(1.0), 1.0))
    assert np.all(np.isfinite(np.asarray(out))) and np.all(np.isfinite(np.asarray(tangent)))
    # with no forcing nothing moves, and a unit shear tangent gives the Einstein
    # response to first order
    assert np.max(np.abs(np.asarray(out))) == 0.0
    assert np.max(np.abs(np.asarray(tangent))) > 0.1


# ----------------------------------------------------------------------------
# API edges
# ----------------------------------------------------------------------------
def test_grid_for_accuracy_and_widths():
    assert fcm.monopole_width(1.0) == pytest.approx(1 / math.sqrt(math.pi))
    assert fcm.dipole_width(1.0) == pytest.approx((6 * math.sqrt(math.pi)) ** (-1 / 3))
    n3, n6 = fcm.grid_for_accuracy(1.0, 16.0, 1e-3), fcm.grid_for_accuracy(1.0, 16.0, 1e-6)
    assert n3 < n6 and n3 % 2 == 0 and n6 % 2 == 0
    assert fcm.fold_strain_offset(0.5) == pytest.approx(-0.5)
    assert fcm.fold_strain_offset(1.25) == pytest.approx(0.25)
    assert fcm.fold_strain_offset(-0.5) == pytest.approx(-0.5)


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="positive"):
        fcm.fcm_solver(-1.0, 32)
    with pytest.raises(ValueError, match="n_grid"):
        fcm.fcm_solver(10.0, 4)
    with pytest.raises(ValueError, match="tol"):
        fcm.fcm_solver(10.0, 32, tol=2.0)
    with pytest.raises(ValueError, match="window"):
        fcm.fcm_solver(4.0, 12, radii_kinds=(1.4,), tol=1e-10)
    with pytest.raises(ValueError, match="positive"):
        fcm.grid_for_accuracy(0.0, 10.0)


# ----------------------------------------------------------------------------
# FCM's own pair in unbounded fluid (jaxsusp.fcm_pair), the part of the pair
# resistance that the FCM scene's lubrication correction subtracts
# (docs/physics.md, "Far field (FCM)")
# ----------------------------------------------------------------------------
def _fourier_stokeslet(x, tau2):
    """Reference 4: G from its 1-D radial Fourier integral (no closed form used):
    G = (1/2 pi^2) int exp(-k^2 tau2/2) [(j0 - j1/kr) delta + j2 e e] dk (eta = 1)."""
    from scipy.integrate import quad
    from scipy.special import spherical_jn

    r = float(np.linalg.norm(x))
    e = np.asarray(x) / r
    upper = 12.0 / math.sqrt(tau2)

    def integral(fn):
        return quad(lambda k: math.exp(-0.5 * k * k * tau2) * fn(k * r), 0.0, upper,
                    limit=400, epsabs=1e-13, epsrel=1e-12)[0]

    iso = integral(lambda q: spherical_jn(0, q) - spherical_jn(1, q) / q)
    aniso = integral(lambda q: spherical_jn(2, q))
    return (iso * np.eye(3) + aniso * np.outer(e, e)) / (2.0 * math.pi**2)


def test_unbounded_pair_kernel_matches_autodiff_and_fourier_integral():
    """fcm_pair.regularised_stokeslet (closed-form radial derivatives) against
    automatic differentiation of Reference 2 and the radial Fourier integral."""
    from jaxsusp import fcm_pair

    for x, tau2 in ((np.array([0.7, -1.1, 1.9]), 0.55), (np.array([2.2, 0.3, 0.1]), 0.318),
                    (np.array([0.0, 0.0, 2.01]), 0.42)):
        g, dg, ddg = fcm_pair.regularised_stokeslet(x, tau2)
        xj = jnp.asarray(x)
        np.testing.assert_allclose(g, _regularised_stokeslet_jit(xj, tau2), rtol=0, atol=1e-15)
        np.testing.assert_allclose(dg, _d_stokeslet(xj, tau2), rtol=0, atol=1e-15)
        np.testing.assert_allclose(ddg, np.swapaxes(np.asarray(_dd_stokeslet(xj, tau2)), 2, 3),
                                   rtol=0, atol=1e-15)
        np.testing.assert_allclose(g, _fourier_stokeslet(x, tau2), rtol=0, atol=1e-10)


def test_unbounded_pair_self_and_far_field_limits():
    """Self limit: for equal spheres the cross block at r -> 0 is the FCM self
    mobility (same Gaussians), 1/(6 pi a), 1/(8 pi a^3), 3/(20 pi a^3) on the
    diagonal, no self coupling (Richardson extrapolation in r^2 of the even
    part of the closed form). Far field: Oseen + sigma-regularised Rotne-Prager term
    (sigma_1^2 + sigma_2^2)(I - 3ee)/(8 pi r^3) (a^2/3 -> a^2/pi), the rotlet
    couplings T x r/(8 pi r^3) and (3ee - I)/(16 pi r^3)."""
    from jaxsusp import fcm_pair

    a = 1.3
    x = np.array([0.3, -0.4, 0.5]) / math.sqrt(0.5)
    # even part in r (the odd couplings are O(r)), extrapolated in r^2
    near = [0.5 * (fcm_pair._cross_block(h * x, a, a, 1.0) + fcm_pair._cross_block(-h * x, a, a, 1.0))
            for h in (0.1, 0.2)]
    limit = (4.0 * near[0] - near[1]) / 3.0
    self_block = fcm_pair._self_block(a, 1.0)
    np.testing.assert_allclose(limit, self_block, rtol=0, atol=2e-4 * np.max(self_block))
    assert self_block[0, 0] == pytest.approx(1 / (6 * math.pi * a))
    assert self_block[3, 3] == pytest.approx(1 / (8 * math.pi * a**3))
    assert self_block[6, 6] == pytest.approx(3 / (20 * math.pi * a**3))

    a1, a2 = 1.0, 0.6
    e = np.array([0.36, -0.48, 0.8])
    for r in (15.0, 30.0):
        m = fcm_pair.pair_grand_mobility(r * e, a1, a2)
        x = -r * e                                            # x1 - x2, block (1, 2)
        ee = np.outer(e, e)
        sig2 = (a1**2 + a2**2) / math.pi
        oseen = ((np.eye(3) + ee) / r + sig2 * (np.eye(3) - 3 * ee) / r**3) / (8 * math.pi)
        np.testing.assert_allclose(m[0:3, 11:14], oseen, rtol=0, atol=1e-12)
        ut = np.einsum("akc,c->ak", _EPS, x) / (8 * math.pi * r**3)   # U1 = T2 x x/(8 pi r^3)
        np.testing.assert_allclose(m[0:3, 14:17], ut, rtol=0, atol=1e-12)
        om = (3 * ee - np.eye(3)) / (16 * math.pi * r**3)
        np.testing.assert_allclose(m[3:6, 14:17], om, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m, m.T, rtol=0, atol=1e-15)


def test_unbounded_pair_resistance_tends_to_exact_two_sphere_functions():
    """All 22 scalar functions of FCM's pair resistance (signs, normalisation,
    conventions of jaxsusp.lubrication) approach the exact ones far apart, and
    differ near contact (bounded: no lubrication singularity)."""
    from jaxsusp import fcm_pair, lubrication

    for lam in (1.0, 0.5, 2.0):
        xi = np.array([20.0, 1e-3])
        f = fcm_pair.fcm_pair_scalars(xi, lam)
        ex = lubrication.resistance_scalars(jnp.asarray(xi), lam)
        for key in lubrication.SCALAR_NAMES:
            far_f, far_e = f[key][0], float(ex[key][0])
            scale = 1.0 if key[-2:] == "11" and key[0] != "Y" or key in ("YA11", "YC11", "YM11") else abs(far_e)
            assert abs(far_f - far_e) < 0.05 * scale + 1e-9, (lam, key, far_f, far_e)
        assert f["XA11"][1] - f["XA12"][1] < 0.02 * float(ex["XA11"][1] - ex["XA12"][1])


def test_unbounded_pair_mobility_matches_periodic_grid_with_images_removed():
    """The 22 x 22 FCM pair grand mobility of jaxsusp.fcm_pair against the
    periodic FCM grid solver (jaxsusp.fcm). The images change the pair block
    (1, 2) by the change of the self block (1, 1) (the periodic self part,
    removed) plus a remainder O(r^2/L^3) (O(r/L^3) in the dipole couplings),
    measured to scale as L^-3 and removed by Richardson extrapolation from
    L = 16 and 24; what is left is the grid error and O(L^-5)."""
    from jaxsusp import fcm_pair

    a = 1.0
    e = np.array([0.36, -0.48, 0.8])
    basis = _basis5()
    rows = (slice(0, 3), slice(3, 6), slice(6, 11))

    def pair_block(box_length, r):
        solver = fcm.fcm_solver(box_length, None, radii_kinds=(a,), tol=1e-5)
        centre = np.full(3, 0.5 * box_length) + np.array([0.11, 0.23, 0.07])
        y = jnp.asarray(np.stack([centre - 0.5 * r * e, centre + 0.5 * r * e]))

        def column(c):
            f = jnp.stack([c[0:3], c[11:14]])
            t = jnp.stack([c[3:6], c[14:17]])
            s = jnp.stack([jnp.einsum("m,mij->ij", c[6:11], basis), jnp.einsum("m,mij->ij", c[17:22], basis)])
            u, om, strain = solver.apply(y, jnp.full(2, a), f, t, s, 0.0)
            me = -jnp.einsum("mij,nij->nm", basis, strain)
            return jnp.concatenate([u[0], om[0], me[0], u[1], om[1], me[1]])

        grid = np.asarray(jax.vmap(column)(jnp.asarray(np.eye(22)))).T
        np.testing.assert_allclose(grid, grid.T, rtol=0, atol=1e-15)
        images = grid[:11, :11] - fcm_pair._self_block(a, 1.0)
        return grid[:11, 11:] - images, grid[:11, 11:]

    for r in (2.2, 3.0):
        unbounded = fcm_pair.pair_grand_mobility(r * e, a, a)[:11, 11:]
        (p16, raw16), (p24, _) = pair_block(16.0, r), pair_block(24.0, r)
        extrapolated = (24.0**3 * p24 - 16.0**3 * p16) / (24.0**3 - 16.0**3)
        for i in rows:
            for j in rows:
                scale = np.abs(unbounded[i, j]).max()
                err16 = np.abs(p16[i, j] - unbounded[i, j]).max() / scale
                err = np.abs(extrapolated[i, j] - unbounded[i, j]).max() / scale
                assert err < 2e-3 and err < 0.35 * err16 + 2e-4, (r, i, j, err, err16)
        # the raw pair block is far off: the self-part removal is what makes this a check
        assert np.abs(raw16 - unbounded)[:3, :3].max() > 0.2 * np.abs(unbounded[:3, :3]).max()
