"""FCM's own two-sphere resistance and the lubrication correction of the FCM scene.

The far field of the FCM scene (jaxsusp.farfield) already contains a smooth,
bounded pair interaction; the near-field correction that is added to it is
(Yeo & Maxey 2010, J. Comput. Phys. 229:2401, section 3; Dance & Maxey 2003)

    R_corr(pair) = R_exact_2body(r) - R_FCM_2body(r),

both grand resistance matrices of an ISOLATED pair in UNBOUNDED fluid, so that
FCM + correction is the exact two-sphere resistance for a pair on its own.

Part (a): R_FCM_2body, FCM's pair in unbounded fluid
----------------------------------------------------
The unknowns of the coupled solve (farfield.py) are per particle the force and
torque (monopole, dipole G = S + 1/2 eps . T) and the stresslet S fixed by
rigidity, exactly those of jaxsusp.fcm: envelopes Delta_M (sigma = a/sqrt(pi))
and Delta_D (sigma_D = a/(6 sqrt(pi))^(1/3)), velocity U = <u>_M, rotation
Omega = 1/2 <curl u>_D, strain rate E = <sym grad u>_D. Two Gaussians of
variances s_i^2, s_j^2 convolve to one of variance Sigma^2 = s_i^2 + s_j^2, so
every block between particles i (receiving) and j (source) is a derivative of
the Gaussian-regularised Stokeslet (Fourier transform exp(-k^2 Sigma^2/2)
(I - k k/k^2)/(eta k^2)) at r = x_i - x_j:

    G_ac(r) = (delta_ac lap - d_a d_c) Phi(r) / (8 pi eta),
    Phi = |x| * Gaussian = (r + Sigma^2/r) erf(r/(sqrt2 Sigma))
                           + Sigma sqrt(2/pi) exp(-r^2/(2 Sigma^2)),
    lap Phi = 2 erf(r/(sqrt2 Sigma))/r                       (Maxey & Patel 2001)

    U_a   <- F_c:    G_ac          (Sigma^2 = s_M,i^2 + s_M,j^2)
    U_a   <- G_cd:   d_d G_ac      (s_M,i^2 + s_D,j^2)
    d_b u_a <- F_c:  d_b G_ac      (s_D,i^2 + s_M,j^2)
    d_b u_a <- G_cd: d_b d_d G_ac  (s_D,i^2 + s_D,j^2)

(spreading G . grad Delta_D and averaging by parts give the derivatives their
signs). The Cartesian derivatives of the radial Phi are closed forms: with
F_0 = f, F_(k+1) = (1/r) dF_k/dr (so d_a F_k = x_a F_(k+1)),
d_a d_b f = delta_ab F_1 + x_a x_b F_2, and likewise to fourth order
(_radial_derivatives; the F_k of Phi and of lap Phi are below, derived with
sympy and checked in tests/test_fcm.py against automatic differentiation
of the same kernel and against a 1-D radial Fourier integral). Self blocks
(r = 0), from the Fourier integrals: U/F = 1/(6 pi eta a), Omega/T =
1/(8 pi eta a^3), -E/S = 1/((20/3) pi eta a^3) on the traceless symmetric
tensors (the choice of sigma, sigma_D), no self coupling between them.

The pair grand mobility [U; Omega; -E] = M [F; T; S] (22 x 22, stresslet and
strain rate in an orthonormal basis of the 5 traceless symmetric matrices) is
symmetric; its inverse R gives, rigidity imposed (-E = E_inf),
F_h = -R_VV V - R_VE E_inf, S_h = R_EV V + R_EE E_inf, i.e. in the notation of
jaxsusp.lubrication R_FU = R_VV, R_FE = -R_VE, R_SU = -R_EV, R_SE = R_EE; the
22 scalar functions (X11A, ..., Z12M, lubrication's normalisation) are read off
with d = e_z (fcm_pair_scalars). Far away they tend to the Oseen /
Rotne-Prager forms with a^2/3 replaced by sigma^2 = a^2/pi (tested).

Part (b): the correction
------------------------
R_exact_2body: lubrication.resistance_scalars (twin multipoles, exact at every
gap). Correction scalars C(xi) = exact - FCM for all 22 functions, split as
C = c1/xi + c2 ln(1/xi) (lubrication.lubrication_scalars) + Q(xi), the smooth
remainder Q tabulated at model build time (NumPy, outside jit) on a uniform
grid in ln xi from xi_floor to the cut-off, for each ordered pair of radii
kinds (lam = a_j/a_i), as a C2 natural cubic spline in ln xi; evaluated in jit
by a gather and a cubic. C is multiplied by the same C1 taper as the
lubrication blocks (lubrication.taper_weight), zero at the cut-off, and
xi <= xi_floor (overlaps) is frozen at xi_floor: values and derivatives are
finite everywhere. The blocks have the shapes and conventions of
lubrication.pair_resistance (PairResistance fu, fe, su, se), with Z^M and X^C
included (they have no singular part but do differ between FCM and the exact
pair).

References: M. R. Maxey & B. K. Patel, Int. J. Multiphase Flow 27, 1603 (2001);
S. Lomholt & M. R. Maxey, J. Comput. Phys. 184, 381 (2003); K. Yeo &
M. R. Maxey, J. Comput. Phys. 229, 2401 (2010); D. J. Jeffrey & Y. Onishi,
J. Fluid Mech. 139, 261 (1984); S. Kim & S. J. Karrila, Microhydrodynamics (1991).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import CubicSpline as _CubicSpline
from scipy.special import erf as _erf

from . import lubrication as _lub

__all__ = [
    "BASIS5",
    "regularised_stokeslet",
    "pair_grand_mobility",
    "pair_grand_resistance",
    "fcm_pair_scalars",
    "correction_scalars",
    "FCMCorrection",
    "fcm_correction",
]

_SQRT_PI = math.sqrt(math.pi)
_SQRT2_PI = math.sqrt(2.0 / math.pi)
_NAMES = _lub.SCALAR_NAMES

_EPS = _lub._EPS  # Levi-Civita symbol (numpy)


def _basis5():
    out = []
    for i, j in ((0, 1), (0, 2), (1, 2)):
        m = np.zeros((3, 3))
        m[i, j] = m[j, i] = 1.0 / math.sqrt(2.0)
        out.append(m)
    out.append(np.diag([1.0, -1.0, 0.0]) / math.sqrt(2.0))
    out.append(np.diag([1.0, 1.0, -2.0]) / math.sqrt(6.0))
    return np.array(out)


#: Orthonormal basis (5, 3, 3) of the traceless symmetric matrices (e : e = 1).
BASIS5 = _basis5()


def _widths(a):
    """Monopole and dipole variances sigma^2, sigma_D^2 of radius a (jaxsusp.fcm)."""
    return a * a / math.pi, a * a / (6.0 * _SQRT_PI) ** (2.0 / 3.0)


def _radial_phi(r, s2):
    """F_1..F_4 of Phi and F_0..F_2 of lap Phi (F_(k+1) = F_k'/r), r > 0, Sigma^2 = s2."""
    s = np.sqrt(s2)
    e = _erf(r / (math.sqrt(2.0) * s))
    g = _SQRT2_PI * np.exp(-r * r / (2.0 * s2))        # sqrt(2/pi) exp(-r^2/2 Sigma^2)
    r2 = r * r
    f1 = e * (1.0 / r - s2 / r**3) + s * g / r2
    f2 = e * (3.0 * s2 / r**5 - 1.0 / r**3) - 3.0 * s * g / r**4
    f3 = e * (3.0 / r**5 - 15.0 * s2 / r**7) + g * (15.0 * s / r**6 + 2.0 / (s * r**4))
    f4 = e * (105.0 * s2 / r**9 - 15.0 / r**7) - g * (105.0 * s / r**8 + 20.0 / (s * r**6)
                                                      + 2.0 / (s**3 * r**4))
    p0 = 2.0 * e / r
    p1 = -2.0 * e / r**3 + 2.0 * g / (s * r2)
    p2 = 6.0 * e / r**5 - g * (6.0 / (s * r**4) + 2.0 / (s**3 * r2))
    return f1, f2, f3, f4, p0, p1, p2


def regularised_stokeslet(x, s2, eta=1.0):
    """Gaussian-regularised Stokeslet and its first two derivatives (NumPy, |x| > 0).

    Args:
      x: (..., 3) separation (receiver minus source); s2: Sigma^2 (scalar or (...)).
    Returns:
      (G, dG, ddG): G[..., a, c], dG[..., a, c, d] = d_d G_ac,
      ddG[..., a, c, b, d] = d_b d_d G_ac (symmetric in b, d).
    """
    x = np.asarray(x, float)
    r = np.sqrt(np.sum(x * x, -1))
    f1, f2, f3, f4, p0, p1, p2 = (np.asarray(v)[..., None, None] for v in _radial_phi(r, s2))
    eye = np.eye(3)
    xx = x[..., :, None] * x[..., None, :]
    hess = eye * f1 + xx * f2                                          # d_a d_c Phi
    g = (eye * p0 - hess) / (8.0 * math.pi * eta)
    # d_a d_c d_d Phi = (delta_ac x_d + delta_ad x_c + delta_cd x_a) F2 + x_a x_c x_d F3
    xd = x[..., None, None, :]
    d3 = (eye[:, :, None] * x[..., None, None, :] + eye[:, None, :] * x[..., None, :, None]
          + eye[None, :, :] * x[..., :, None, None]) * f2[..., None] + xx[..., None] * xd * f3[..., None]
    dg = (eye[:, :, None] * xd * p1[..., None] - d3) / (8.0 * math.pi * eta)
    # d^4_acbd Phi = (3 delta delta) F2 + (6 delta x x) F3 + x x x x F4
    dd_ = np.einsum("ac,bd->acbd", eye, eye) + np.einsum("ab,cd->acbd", eye, eye) + np.einsum("ad,cb->acbd", eye, eye)
    dxx = (np.einsum("ac,...bd->...acbd", eye, xx) + np.einsum("ab,...cd->...acbd", eye, xx)
           + np.einsum("ad,...cb->...acbd", eye, xx) + np.einsum("cb,...ad->...acbd", eye, xx)
           + np.einsum("cd,...ab->...acbd", eye, xx) + np.einsum("bd,...ac->...acbd", eye, xx))
    xxxx = np.einsum("...ac,...bd->...acbd", xx, xx)
    d4 = dd_ * f2[..., None, None] + dxx * f3[..., None, None] + xxxx * f4[..., None, None]
    lap_hess = np.einsum("ac,...bd->...acbd", eye, eye * p1 + xx * p2)  # delta_ac d_b d_d lap Phi
    ddg = (lap_hess - d4) / (8.0 * math.pi * eta)
    return g, dg, ddg


# Source dipole of (T, S) columns, G_cd = 1/2 eps_cdk T_k + sum_m s_m e^m_cd: (3, 3, 8).
_SOURCE = np.concatenate([0.5 * _EPS, np.moveaxis(BASIS5, 0, -1)], axis=-1)
# Receiver rows (Omega, -E) from grad[b, a] = <d_b u_a>: Omega_p = 1/2 eps_pba, -E_m = -e^m_ab: (8, 3, 3).
_RECEIVER = np.concatenate([0.5 * _EPS, -BASIS5], axis=0)


def _cross_block(x, a_recv, a_src, eta):
    """(..., 11, 11) mobility block: rows (U, Omega, -E) of the receiver, columns
    (F, T, S) of the source, x = x_recv - x_src (|x| > 0)."""
    vm_r, vd_r = _widths(a_recv)
    vm_s, vd_s = _widths(a_src)
    g_mm = regularised_stokeslet(x, vm_r + vm_s, eta)[0]
    dg_md = regularised_stokeslet(x, vm_r + vd_s, eta)[1]
    dg_dm = regularised_stokeslet(x, vd_r + vm_s, eta)[1]
    ddg_dd = regularised_stokeslet(x, vd_r + vd_s, eta)[2]
    uf = g_mm
    ud = np.einsum("...acd,cdq->...aq", dg_md, _SOURCE)
    df = np.einsum("pba,...acb->...pc", _RECEIVER, dg_dm)
    dd = np.einsum("pba,...acbd,cdq->...pq", _RECEIVER, ddg_dd, _SOURCE)
    top = np.concatenate([uf, ud], -1)
    bottom = np.concatenate([df, dd], -1)
    return np.concatenate([top, bottom], -2)


def _self_block(a, eta):
    return np.diag([1.0 / (6 * math.pi * eta * a)] * 3 + [1.0 / (8 * math.pi * eta * a**3)] * 3
                   + [3.0 / (20 * math.pi * eta * a**3)] * 5)


def pair_grand_mobility(r, a1, a2, eta=1.0):
    """FCM grand mobility of two spheres in unbounded fluid (NumPy, |r| > 0).

    Args:
      r: (..., 3) x2 - x1; a1, a2: radii (floats).
    Returns:
      (..., 22, 22): rows (U1, Omega1, -E1, U2, Omega2, -E2), columns
      (F1, T1, S1, F2, T2, S2), stresslet/strain in the basis BASIS5.
    """
    r = np.asarray(r, float)
    batch = r.shape[:-1]
    m12 = _cross_block(-r, a1, a2, eta)          # receiver 1, source 2: x1 - x2 = -r
    m21 = _cross_block(r, a2, a1, eta)
    m11 = np.broadcast_to(_self_block(a1, eta), batch + (11, 11))
    m22 = np.broadcast_to(_self_block(a2, eta), batch + (11, 11))
    return np.concatenate([np.concatenate([m11, m12], -1), np.concatenate([m21, m22], -1)], -2)


def pair_grand_resistance(r, a1, a2, eta=1.0):
    """Inverse of pair_grand_mobility, symmetrised: [F; T; S] on the fluid from [V; E_inf]."""
    m = pair_grand_mobility(r, a1, a2, eta)
    m = 0.5 * (m + np.swapaxes(m, -1, -2))
    res = np.linalg.inv(m)
    return 0.5 * (res + np.swapaxes(res, -1, -2))


def _m_basis(d):
    """K&K d0, d1, d2 (3, 3, 3, 3) for a unit vector d (NumPy)."""
    eye = np.eye(3)
    dd = np.outer(d, d)
    dev = dd - eye / 3.0
    d0 = 1.5 * np.einsum("ij,kl->ijkl", dev, dev)
    mix = (np.einsum("ik,jl->ijkl", dd, eye) + np.einsum("jk,il->ijkl", dd, eye)
           + np.einsum("il,jk->ijkl", dd, eye) + np.einsum("jl,ik->ijkl", dd, eye))
    dddd = np.einsum("ij,kl->ijkl", dd, dd)
    d1 = 0.5 * (mix - 4.0 * dddd)
    ident = 0.5 * (np.einsum("ik,jl->ijkl", eye, eye) + np.einsum("il,jk->ijkl", eye, eye)) \
        - np.einsum("ij,kl->ijkl", eye, eye) / 3.0
    d2 = ident - d0 - d1
    return d0, d1, d2


def fcm_pair_scalars(xi, lam, eta=1.0):
    """The 22 scalar functions of FCM's own two-sphere resistance (NumPy).

    Args:
      xi: (n,) scaled gaps 2 s/(a1 + a2) (> -2: any separation > 0);
      lam: a2/a1 (a1 = 1).
    Returns:
      dict SCALAR_NAMES -> (n,), in lubrication's normalisation (sphere-1
      scales 6 pi eta a1, 4 pi eta a1^2, 8 pi eta a1^3, (20/3) pi eta a1^3),
      sphere 1 first, d from 1 to 2.
    """
    xi = np.atleast_1d(np.asarray(xi, float))
    a1, a2 = 1.0, float(lam)
    r = (a1 + a2) * (1.0 + 0.5 * xi)
    rv = np.zeros(xi.shape + (3,))
    rv[..., 2] = r
    res = pair_grand_resistance(rv, a1, a2, eta)
    v1, w1, e1 = slice(0, 3), slice(3, 6), slice(6, 11)
    v2, w2, e2 = slice(11, 14), slice(14, 17), slice(17, 22)
    sa, sb, sc = 6 * math.pi * eta, 4 * math.pi * eta, 8 * math.pi * eta
    sg, sh, sm = 4 * math.pi * eta, 8 * math.pi * eta, (20.0 / 3.0) * math.pi * eta
    out = {}
    for tag, vb, wb, eb in (("11", v1, w1, e1), ("12", v2, w2, e2)):
        a = res[..., v1, vb]
        out["XA" + tag] = a[..., 2, 2] / sa
        out["YA" + tag] = a[..., 0, 0] / sa
        b = res[..., w1, vb]                       # T1 from U_b: B_ij = YB eps_ijk d_k
        out["YB" + tag] = b[..., 0, 1] / sb
        c = res[..., w1, wb]
        out["XC" + tag] = c[..., 2, 2] / sc
        out["YC" + tag] = c[..., 0, 0] / sc
        # R_SU = -R_EV: G[jk, i] stresslet on 1 from U_b; H from Omega_b.
        gt = -np.einsum("mjk,...mi->...jki", BASIS5, res[..., e1, vb])
        out["XG" + tag] = 1.5 * gt[..., 2, 2, 2] / sg
        out["YG" + tag] = gt[..., 0, 2, 0] / sg
        ht = -np.einsum("mjk,...mi->...jki", BASIS5, res[..., e1, wb])
        out["YH" + tag] = ht[..., 0, 2, 1] / sh
        mt = np.einsum("mij,...mn,nkl->...ijkl", BASIS5, res[..., e1, eb], BASIS5)
        for name, basis in zip(("XM", "YM", "ZM"), _m_basis(np.array([0.0, 0.0, 1.0]))):
            out[name + tag] = np.einsum("...ijkl,ijkl->...", mt, basis) / np.sum(basis * basis) / sm
    return {key: out[key] for key in _NAMES}


def correction_scalars(xi, lam):
    """Exact minus FCM two-sphere scalars (NumPy), untapered: dict -> (n,)."""
    xi = np.atleast_1d(np.asarray(xi, float))
    ex = _lub.resistance_scalars(jnp.asarray(xi), float(lam))
    fc = fcm_pair_scalars(xi, lam)
    return {key: np.asarray(ex[key]) - fc[key] for key in _NAMES}


# ---------------------------------------------------------------------------
# Tabulated correction (build time) and its jit evaluation
# ---------------------------------------------------------------------------

def _natural_spline(u, y):
    """Natural cubic spline through (u, y) on a grid: (n-1, 4, m) coefficients
    c0 + c1 t + c2 t^2 + c3 t^3, t = u - u_k."""
    c = _CubicSpline(u, y, bc_type="natural", axis=0).c  # (4, n-1, m), highest power first
    return np.moveaxis(c[::-1], 0, 1)


@functools.lru_cache(maxsize=32)
def _remainder_table(lam, xi_floor, xi_max, per_decade):
    """Q = exact - singular - FCM on a uniform ln xi grid: (u0, h, coefficients (n-1, 4, 22))."""
    u0, u1 = math.log(xi_floor), math.log(xi_max)
    n = max(int(math.ceil((u1 - u0) / math.log(10.0) * per_decade)) + 1, 4)
    u = np.linspace(u0, u1, n)
    xi = np.exp(u)
    corr = correction_scalars(xi, lam)
    sing = _lub.lubrication_scalars(xi, lam)
    q = np.stack([corr[key] - np.asarray(sing[key]) for key in _NAMES], axis=-1)
    return u0, u[1] - u[0], _natural_spline(u, q)


@dataclasses.dataclass(frozen=True)
class FCMCorrection:
    """Tabulated correction R_exact_2body - R_FCM_2body of a scene (see fcm_correction).

    kinds: radii kinds (sorted); cutoff, taper, xi_floor: as lubrication.pair_resistance.
    u0, h: ln xi of the first node and the spacing; coef: (K, K, n-1, 4, 22)
    spline of the remainder Q, [kind of sphere 1, kind of sphere 2].
    pair_resistance(r, a_i, a_j, eta=1) -> lubrication.PairResistance (jit-able).
    scalars(xi, a_i, a_j) -> dict, the tapered correction scalars, sphere i first.
    pair_scalars(r, a_i, a_j) -> (d, a_i, a_j, f1, f2): the input of
      lubrication.solver_blocks (the near-field operator's form).
    """

    kinds: tuple
    cutoff: float
    taper: float
    xi_floor: float
    u0: float
    h: float
    coef: np.ndarray
    pair_resistance: Callable
    scalars: Callable
    pair_scalars: Callable


def fcm_correction(radii_kinds, cutoff=0.5, taper=0.5, xi_floor=1e-4, per_decade=24) -> FCMCorrection:
    """Build the FCM-scene lubrication correction for the given radii kinds.

    Args:
      radii_kinds: the distinct particle radii of the scene.
      cutoff, taper, xi_floor: as lubrication.pair_resistance (static).
      per_decade: table nodes per decade of xi (the spline of the smooth
        remainder is then accurate to ~1e-6 of the scalars).
    Tables are built in NumPy (~0.1 s per ordered pair of kinds after the
    lam-independent recurrences of lubrication, ~3 s once per process).
    """
    cutoff, taper, xi_floor = _lub._check_options(cutoff, taper, xi_floor)
    kinds = tuple(sorted(float(k) for k in np.unique(np.asarray(radii_kinds, float))))
    tables = []
    for ai in kinds:
        row = []
        for aj in kinds:
            u0, h, c = _remainder_table(aj / ai, xi_floor, cutoff, int(per_decade))
            row.append(c)
        tables.append(row)
    coef = np.array(tables)
    kinds_arr = np.array(kinds)
    u_max = math.log(cutoff)

    def _kind(a):
        return jnp.argmin(jnp.abs(a[..., None] - jnp.asarray(kinds_arr, a.dtype)), axis=-1)

    def _spline(xi, ki, kj, c):
        u = jnp.clip(jnp.log(xi), u0, u_max)
        idx = jnp.clip(jnp.floor((u - u0) / h).astype(jnp.int32), 0, c.shape[2] - 1)
        t = (u - (u0 + idx * h))[..., None]
        cc = c[ki, kj, idx]                                             # (..., 4, 22)
        return cc[..., 0, :] + t * (cc[..., 1, :] + t * (cc[..., 2, :] + t * cc[..., 3, :]))

    def scalars_pair(xi, a_i, a_j):
        c = jnp.asarray(coef, xi.dtype)
        ki, kj = _kind(a_i), _kind(a_j)
        w = _lub.taper_weight(xi, cutoff, taper)
        xi_eff = jnp.where(xi > xi_floor, xi, xi_floor)
        out = []
        for k1, k2, lam in ((ki, kj, a_j / a_i), (kj, ki, a_i / a_j)):
            q = _spline(xi_eff, k1, k2, c)
            sing = _lub.lubrication_scalars(xi_eff, lam)
            out.append({key: w * (sing[key] + q[..., col]) for col, key in enumerate(_NAMES)})
        return out

    def scalars(xi, a_i, a_j):
        xi = jnp.asarray(xi, jnp.result_type(float))
        a_i = jnp.broadcast_to(jnp.asarray(a_i, xi.dtype), xi.shape)
        a_j = jnp.broadcast_to(jnp.asarray(a_j, xi.dtype), xi.shape)
        return scalars_pair(xi, a_i, a_j)[0]

    def pair_scalars(r, a_i, a_j):
        d, a_i, a_j, xi = _lub.pair_gap(r, a_i, a_j)
        f1, f2 = scalars_pair(xi, a_i, a_j)
        return d, a_i, a_j, f1, f2

    def pair_resistance(r, a_i, a_j, eta=1.0):
        return _lub.assemble_blocks(*pair_scalars(r, a_i, a_j), eta)

    return FCMCorrection(kinds, cutoff, taper, xi_floor, u0, h, coef, pair_resistance, scalars, pair_scalars)
