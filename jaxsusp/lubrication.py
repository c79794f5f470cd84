"""Two-sphere hydrodynamic resistance and the pairwise lubrication blocks.

Two rigid spheres, radii ``a1`` ("sphere 1", the pair's ``i``) and ``a2``
("sphere 2", the pair's ``j``), centres ``x1``, ``x2``, in Stokes flow of
viscosity ``eta``. ``d = (x2 - x1)/|x2 - x1|``, surface gap ``s = r - a1 - a2``,
``lam = a2/a1`` and the scaled gap ``xi = 2 s/(a1 + a2)`` (``s' = 2 + xi`` in
Jeffrey & Onishi's notation).

Part (a): the 22 exact scalar resistance functions
---------------------------------------------------
:func:`resistance_scalars` returns X11A, X12A, Y11A, Y12A, Y11B, Y12B, X11C,
X12C, Y11C, Y12C, X11G, X12G, Y11G, Y12G, Y11H, Y12H, X11M, X12M, Y11M, Y12M,
Z11M, Z12M (keys ``XA11``, ``XA12``, ...; see :data:`SCALAR_NAMES`), all of them
exact, for every ``xi > 0`` (contact to far field) and any ``lam`` (tested for
0.1 <= lam <= 10): relative error <~ 4e-4 wherever |F| > 0.1 for
0.7 <= lam <= 1.4 (<~ 2e-3 at lam = 0.1, 10), and absolute error <~ 4e-4 (in
the units below) for the weak couplings that pass through zero (Y12M, Y11H).

Normalisation (Kim & Karrila 1991 section 11.2, as in Townsend 2018): every
function, "11" and "12" alike, is scaled by sphere-1 quantities: A by
``6 pi eta a1``, B by ``4 pi eta a1^2``, C by ``8 pi eta a1^3``, G by
``4 pi eta a1^2``, H by ``8 pi eta a1^3``, M by ``(20/3) pi eta a1^3``, so that
the "11" functions of an isolated sphere are 1 (A, C, M) or 0 (B, G, H) and
X12A ~ -X11A near contact. Jeffrey & Onishi 1984 / Jeffrey 1992 scale the "12"
functions by ``3 pi eta (a1 + a2)``, ``2 pi eta (a1 + a2)^2``,
``pi eta (a1 + a2)^3`` (A; B, G; C, H) and ``(5/6) pi eta (a1 + a2)^3`` (M):
``X12A_here = (1 + lam)/2 X12A_JO``, ``Y12B_here = (1 + lam)^2/4 Y12B_JO``,
``Y12C_here = (1 + lam)^3/8 Y12C_JO`` and likewise.
The tensors (Kim & Karrila eqs 11.1-11.3, d from 1 to 2, normalisations above):

    A^(1b)_ij = X1bA d_i d_j + Y1bA (delta_ij - d_i d_j)
    B^(1b)_ij = Y1bB eps_ijk d_k
    C^(1b)_ij = X1bC d_i d_j + Y1bC (delta_ij - d_i d_j)
    G^(1b)_ijk = X1bG (d_i d_j - delta_ij/3) d_k + Y1bG (d_i delta_jk + d_j delta_ik - 2 d_i d_j d_k)
    H^(1b)_ijk = Y1bH (eps_ikl d_l d_j + eps_jkl d_l d_i)
    M^(1b)_ijkl = X1bM d0_ijkl + Y1bM d1_ijkl + Z1bM d2_ijkl

and the resistance form (forces, torques, stresslets ON the spheres)

    F_a = -A^(ab) V_b - Bt^(ab) W_b + Gt^(ab) : E,   Bt^(ab)_ij = B^(ba)_ji,  Gt^(ab)_ijk = G^(ba)_jki
    T_a = -B^(ab) V_b - C^(ab) W_b  + Ht^(ab) : E,   Ht^(ab)_ijk = H^(ba)_jki
    S_a = -G^(ab) V_b - H^(ab) W_b  + M^(ab) : E

(V = U - U_inf(x), W = Omega - Omega_inf, E the ambient rate of strain). The
blocks with sphere 2 in the first place follow by relabelling: lam -> 1/lam,
d -> -d, sphere-2 scales (so B, G change sign, A, C, H, M do not).

Method. Far field: the twin-multipole series of Jeffrey & Onishi 1984
(sections 3-7: X^A, Y^A, Y^B, Y^C; recurrences eqs 4.6-4.11 and 7.3-7.5) and
Jeffrey 1992 (G, H, M; eqs 58 and 73-76), with the corrections collected by
Townsend 2018 (his eqs 5-9, 18, 21, 29), i.e. ``F(xi) = sum_k b_k(lam) t^k``
over the even or odd ``k`` only, ``t = 2/s' = 2/(2 + xi)``; X^C from Jeffery's (1915) exact rotlet
images (an axial rotlet at distance h from the centre of a sphere of radius a
has the image ``-(a/h)^3`` times itself at ``a^2/h``), expanded in the same
powers. The ``b_k`` are computed once per ``lam`` in NumPy up to ``k = K_MAX``
(the ``P_npq`` recurrences themselves do not depend on ``lam`` and are
computed once). Near contact the series converges like ``t^k``, too slowly for
``xi ~ 1e-3``; the terms beyond ``K_MAX`` are replaced by their published
asymptotic form ``b_k ~ c1 + 2 c2/k - 4 c3/(k (k + 2))`` and summed in closed
form, where ``F = c1/xi + c2 ln(1/xi) + O(1) + c3 xi ln(1/xi) + O(xi)`` is the
near-field form (J&O 1984 eqs 3.17, 4.15-4.16, 5.6, 7.10 and section 6;
Jeffrey 1992 eqs 19b, 27b, 35b, 48b, 64b, 79b; Townsend 2018 eqs 10-46).
This is J&O's own construction of the O(1) constants (their A11X(lam), A12X(lam), ...) carried
through exactly, so the same formula is right at contact (the near-field form
with its constant and xi ln xi term), at xi ~ 0.1 (where the near-field form
alone is not, e.g. X12C is 4 % off at lam = 1) and in the far field. Its error
is the remainder of the asymptotic form beyond K_MAX = 120 (an oscillating
O(k^-3) sequence), measured against K = 200 and against the exact values of
the tests. The lam-independent recurrences take ~3 s once per process; each
new lam adds ~10 ms.

Part (b): lubrication blocks of the near-field velocity solve
--------------------------------------------------------------
:func:`pair_resistance` and the matrix-free :func:`pair_apply`,
:func:`pair_shear_forcing`, :func:`pair_stresslet` implement the LUBRICATION
part only: the singular terms ``c1/xi + c2 ln(1/xi)`` of each scalar function
(Sierou & Brady 2001; Mari et al. 2014), added on top of the isolated-sphere
drag ``6 pi eta a``, ``8 pi eta a^3`` and stresslet ``(20/3) pi eta a^3 E``.
X^C and Z^M have no singular part and contribute nothing. These terms depend
only on the relative rigid motion of the two surfaces: a rigid motion of the
pair gives no force, the pair's forces sum to zero, its torques balance
``(a1 + a2) d x F2`` exactly (angular momentum), and the straining terms equal
minus the response to the affine translations ``E . x`` (tested).

Blocks, with ``V = (U_i, Omega_i, U_j, Omega_j)`` minus the ambient flow:

* ``fu`` (..., 12, 12): ``R_FU``; the lubrication forces/torques on (i, j) are
  ``-fu @ V``. Symmetric, positive semi-definite.
* ``fe`` (..., 12, 3, 3): ``R_FE``; forces/torques ``fe : E`` (last two axes
  contracted with a symmetric, traceless E).
* ``su`` (..., 2, 3, 3, 12): ``R_SU``; stresslets on i (index 0) and j (1) are
  ``-su @ V``.
* ``se`` (..., 2, 3, 3, 3, 3): ``R_SE``; stresslets ``se : E``.

Lorentz reciprocity (the symmetry of the grand resistance matrix):
``fe[..., m, k, l] = su[..., 0, k, l, m] + su[..., 1, k, l, m]``.

``cutoff``, ``taper`` and ``xi_floor`` are static Python numbers (close over
them under ``jit``); ``r``, the radii and ``eta`` may be traced.

The gap is the actual one, ``s = |r| - a_i - a_j`` with ``r`` the minimum-image
``x_j - x_i`` supplied by the caller; ``xi = s/abar``, ``abar = (a_i + a_j)/2``.
The singular forms are multiplied by a C1 taper ``w(xi)`` (1 below
``(1 - taper) cutoff``, a cubic smoothstep to 0 at ``cutoff``, 0 beyond): the
blocks and their first derivatives vanish continuously at ``xi = cutoff``
(``cutoff`` is the gap cut-off in units of ``abar``; ``cutoff <= 1`` keeps
``ln(1/xi) >= 0`` so the blocks stay positive semi-definite). Rough particles
keep ``s > 0.2 hr ~ 1e-3``; numerically, ``xi`` below ``xi_floor`` (default
1e-4, under any physical gap) and overlaps ``s <= 0`` are evaluated at
``xi_floor`` (values frozen there, zero and finite gradient), and ``r = 0``
gives a finite (meaningless) block with finite gradients: such pairs must be
masked by the caller.

Units: any consistent ones; the simulator uses a1 = 1, eta0 = 1.

References: D. J. Jeffrey & Y. Onishi, J. Fluid Mech. 139, 261 (1984);
D. J. Jeffrey, Phys. Fluids A 4, 16 (1992); S. Kim & S. J. Karrila,
Microhydrodynamics (1991), ch. 11; A. K. Townsend, arXiv:1802.08226 (2018),
who also collects the corrections of Ichiki et al. (2013); G. B. Jeffery, Proc.
Lond. Math. Soc. 14, 327 (1915); A. Sierou & J. F. Brady, J. Fluid Mech. 448, 115
(2001); R. Mari, R. Seto, J. F. Morris & M. M. Denn, J. Rheol. 58, 1693 (2014).
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "SCALAR_NAMES",
    "K_MAX",
    "near_field_coefficients",
    "resistance_scalars",
    "lubrication_scalars",
    "PairResistance",
    "pair_resistance",
    "pair_apply",
    "pair_shear_forcing",
    "pair_stresslet",
    "pair_scalars",
    "SolverBlocks",
    "solver_blocks",
    "solver_su_apply",
    "taper_weight",
]

#: Keys of :func:`resistance_scalars`, in this order.
SCALAR_NAMES = (
    "XA11", "XA12", "YA11", "YA12", "YB11", "YB12", "XC11", "XC12", "YC11", "YC12",
    "XG11", "XG12", "YG11", "YG12", "YH11", "YH12",
    "XM11", "XM12", "YM11", "YM12", "ZM11", "ZM12",
)

#: Highest power of t = 2/(2 + xi) summed exactly (the rest by its asymptotic form).
K_MAX = 120

# Smallest xi at which resistance_scalars evaluates under tracing (concrete input
# must be > 0 and is checked).
_XI_TINY = 1e-12


# ---------------------------------------------------------------------------
# Near-field (lubrication-theory) coefficients
# ---------------------------------------------------------------------------

def near_field_coefficients(lam):
    """Singular coefficients of the 22 functions, ``F ~ c1/xi + c2 ln(1/xi) + c0 + c3 xi ln(1/xi)``.

    Closed forms in lam = a2/a1 from Jeffrey & Onishi 1984 (eqs 3.17, 4.15-4.16,
    5.6, 7.10, the X^C contact expansion of section 6) and Jeffrey 1992 (eqs
    19b, 27b, 35b, 48b, 64b, 79b), in this module's normalisation (as corrected
    and rescaled by Townsend 2018, eqs 10-46). E.g. g1 = 2 lam^2/(1 + lam)^3 and
    g2 = lam (1 + 7 lam + lam^2)/(5 (1 + lam)^3) for X11A (docs/physics.md, "Lubrication").

    Args:
      lam: size ratio a2/a1 (> 0), a Python float, NumPy or JAX array
        (traceable).
    Returns:
      dict name -> (c1, c2, c3), each with lam's shape; the O(1) constant c0 is
      not closed-form and is not returned.
    """
    l = lam
    d1, d2, d3 = 1 + l, (1 + l) ** 2, (1 + l) ** 3
    z = 0.0 * l
    xa = (2 * l**2 / d3, l * (1 + 7 * l + l**2) / (5 * d3),
          (1 + 18 * l - 29 * l**2 + 18 * l**3 + l**4) / (42 * d3))
    ya = (z, 4 * l * (2 + l + 2 * l**2) / (15 * d3),
          2 * (16 - 45 * l + 58 * l**2 - 45 * l**3 + 16 * l**4) / (375 * d3))
    yb = (z, -l * (4 + l) / (5 * d2), -(32 - 33 * l + 83 * l**2 + 43 * l**3) / (250 * d2))
    xc = (z, z, -l**2 / (4 * d1))
    yc11 = (z, 2 * l / (5 * d1), (8 + 6 * l + 33 * l**2) / (125 * d1))
    yc12 = (z, l**2 / (10 * d1), l * (43 - 24 * l + 43 * l**2) / (500 * d1))
    xg = (3 * l**2 / d3, 3 * (l + 12 * l**2 - 4 * l**3) / (10 * d3),
          (5 + 181 * l - 453 * l**2 + 566 * l**3 - 65 * l**4) / (140 * d3))
    yg = (z, (4 * l - l**2 + 7 * l**3) / (10 * d3),
          (32 - 179 * l + 532 * l**2 - 356 * l**3 + 221 * l**4) / (500 * d3))
    yh11 = (z, (2 * l - l**2) / (10 * d2), (16 - 61 * l + 180 * l**2 + 2 * l**3) / (500 * d2))
    yh12 = (z, (l**2 + 7 * l**3) / (20 * d2),
            (43 * l + 147 * l**2 - 185 * l**3 + 221 * l**4) / (1000 * d2))
    xm11 = (6 * l**2 / (5 * d3), 3 * (l + 17 * l**2 - 9 * l**3) / (25 * d3),
            (5 + 272 * l - 831 * l**2 + 1322 * l**3 - 415 * l**4) / (350 * d3))
    xm12 = (6 * l**3 / (5 * d3), 3 * (-4 * l**2 + 17 * l**3 - 4 * l**4) / (25 * d3),
            (-65 * l + 832 * l**2 - 1041 * l**3 + 832 * l**4 - 65 * l**5) / (350 * d3))
    ym11 = (z, 6 * (l - l**2 + 4 * l**3) / (25 * d3),
            (24 - 201 * l + 882 * l**2 - 1182 * l**3 + 591 * l**4) / (625 * d3))
    ym12 = (z, 3 * (7 * l**2 - 10 * l**3 + 7 * l**4) / (50 * d3),
            3 * l * (221 - 728 * l + 1902 * l**2 - 728 * l**3 + 221 * l**4) / (2500 * d3))
    zm = (z, z, -3 * (l**2 + l**4) / (10 * d3))

    def neg(c):
        return tuple(-x for x in c)

    return {
        "XA11": xa, "XA12": neg(xa), "YA11": ya, "YA12": neg(ya),
        "YB11": yb, "YB12": neg(yb), "XC11": xc, "XC12": neg(xc),
        "YC11": yc11, "YC12": yc12, "XG11": xg, "XG12": neg(xg),
        "YG11": yg, "YG12": neg(yg), "YH11": yh11, "YH12": yh12,
        "XM11": xm11, "XM12": xm12, "YM11": ym11, "YM12": ym12,
        "ZM11": zm, "ZM12": neg(zm),
    }


# ---------------------------------------------------------------------------
# Far-field series coefficients (NumPy, once per lam)
# ---------------------------------------------------------------------------

def _binomial_table(m):
    return np.array([[float(math.comb(n, k)) if k <= n else 0.0 for k in range(m)] for n in range(m)])


def _twin_multipole(kind, init, kmax):
    """The P_npq, Q_npq of the twin-multipole recurrences, for p + q <= kmax.

    kind: "X" (J&O 1984 section 3, as Townsend 2018 eqs 5-8; its n0 = 2 start
    for X^M from Ichiki et al. 2013), "Y" (J&O eqs 4.6-4.11, V as Townsend eq.
    18; Jeffrey 1992 eq. 58 for n0 = 2) or "Z" (Jeffrey 1992 eqs 73-76).
    init: "P1", "P2" (P_n00 = V_n00 = delta_{n,n0}) or "Q1" (Q_n00 = delta_{n1},
    the Y^C/Y^H family, J&O eqs 7.3-7.5).
    Computed by total order t = p + q (every term on the right has a lower
    order); only the entries that feed P_{1,2;pq}, Q_{1;pq} (n + t <= kmax + 2,
    n <= p + 1) are formed. Arrays are zero-padded so that the negative indices
    of the recurrences wrap into zeros.
    Returns (P, Q), each (n, kmax + 1, kmax + 1) indexed [n, p, q].
    """
    n_max = (kmax + 3) // 2 + 2
    # Indices run from -(n_max + 1) to kmax; the padding beyond kmax holds zeros.
    size = kmax + n_max + 3
    P = np.zeros((n_max, size, size))
    V = np.zeros_like(P)
    Q = np.zeros_like(P)
    P_flat, V_flat, Q_flat = P.reshape(-1), V.reshape(-1), Q.reshape(-1)     # views
    if init == "Q1":
        Q[1, 0, 0] = 1.0
    else:
        n0 = int(init[1])
        P[n0, 0, 0] = V[n0, 0, 0] = 1.0
    n = np.arange(n_max, dtype=float)[:, None]
    s = np.arange(n_max, dtype=float)[None, :]
    binom = _binomial_table(2 * n_max + 2)
    ni, si = np.arange(n_max)[:, None], np.arange(n_max)[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        if kind == "X":
            c = binom[ni + si, ni]
            ca = c * n * (2 * n + 1) * (2 * n * s - n - s + 2) / (2 * (n + 1) * (2 * s - 1) * (n + s))
            cb = -c * n * (2 * n - 1) / (2 * (n + 1))
            cv = -c * n * (4 * n**2 - 1) / (2 * (n + 1) * (2 * s + 1))
            cvv = -2 * n / ((n + 1) * (2 * n + 3)) * c
            cq = cqq = cqp = None
        elif kind == "Y":
            c = binom[ni + si, ni + 1]
            ca = c * (2 * n + 1) / (2 * (n + 1)) * (3 * (n + s) - (n * s + 1) * (2 * n * s - s - n + 2)) / (
                s * (n + s) * (2 * s - 1))
            cb = c * n * (2 * n - 1) / (2 * (n + 1))
            cv = c * n * (4 * n**2 - 1) / (2 * (n + 1) * (2 * s + 1))
            cvv = 2 * n / ((n + 1) * (2 * n + 3)) * c
            cq = -c * 2 * (4 * n**2 - 1) / (3 * (n + 1))
            cqq = c * s / (n + 1)
            cqp = -c * 3 / (2 * n * s * (n + 1))
        else:
            c = binom[ni + si, ni + 2]
            ca = c * (2 * n + 1) / (n + 1) * (
                n * s * (n + s - 2 * n * s - 2) - 4 * (2 * n * s - 4 * s - 4 * n + 2)) / (2 * s * (n + s) * (2 * s - 1))
            cb = c * n * (2 * n - 1) / (2 * (n + 1))
            cv = c * n * (2 * n + 1) * (2 * n - 1) / (2 * (n + 1) * (2 * s + 1))
            cvv = 2 * n / ((n + 1) * (2 * n + 3)) * c
            cq = -c * 2 * (2 * n + 1) * (2 * n - 1) / (n + 1)
            cqq = c * s / (n + 1)
            cqp = -c * 2 / (n * s * (n + 1))
    s_min = 2 if kind == "Z" else 1
    tables = [x for x in (ca, cb, cv, cvv, cq, cqq, cqp) if x is not None]
    for tab in tables:
        tab[~np.isfinite(tab)] = 0.0
        tab[0, :] = 0.0
        tab[:, :s_min] = 0.0
    for t in range(1, kmax + 1):
        nt = min(t + 1, kmax + 2 - t, n_max - 1)
        st = min(t, n_max - 1)
        # Triples (n, p, s) that can contribute: p >= n - 1 and s <= q = t - p.
        nn, p, ss = np.nonzero((np.arange(1, nt + 1)[:, None, None] - 1 <= np.arange(t + 1)[None, :, None])
                               & (np.arange(1, st + 1)[None, None, :] <= t - np.arange(t + 1)[None, :, None]))
        nn, ss = nn + 1, ss + 1
        q = t - p
        cell = (nn - 1) * (t + 1) + p

        def acc(weights):
            return np.bincount(cell, weights=weights, minlength=nt * (t + 1)).reshape(nt, t + 1)

        # Flat indices into the padded arrays; negative p, q wrap into the zero padding.
        base = ss * size
        i0 = (base + (q - ss) % size) * size
        i2 = (base + (q - ss - 2) % size) * size
        third = p - nn
        p_b = P_flat[i0 + (third - 1) % size]
        p_a = P_flat[i0 + (third + 1) % size]
        v_a = V_flat[i2 + (third + 1) % size]
        ns = nn * n_max + ss
        terms = ca.ravel()[ns] * p_a + cb.ravel()[ns] * p_b + cv.ravel()[ns] * v_a
        v_extra = cvv.ravel()[ns] * p_b
        if kind != "X":
            i1 = (base + (q - ss - 1) % size) * size
            terms = terms + cq.ravel()[ns] * Q_flat[i1 + (third + 1) % size]
            new_q = acc(cqq.ravel()[ns] * Q_flat[i1 + third % size]
                        + cqp.ravel()[ns] * P_flat[i0 + third % size])
        new_p = acc(terms)
        new_v = new_p + acc(v_extra)
        pp = np.arange(t + 1)
        P[1:nt + 1, pp, t - pp] = new_p
        V[1:nt + 1, pp, t - pp] = new_v
        if kind != "X":
            Q[1:nt + 1, pp, t - pp] = new_q
    return P[:, :kmax + 1, :kmax + 1], Q[:, :kmax + 1, :kmax + 1]


@functools.lru_cache(maxsize=None)
def _multipole_tables(kmax):
    """lam-independent P/Q slices that the f_k(lam) of the 18 multipole functions need."""
    x_p1, _ = _twin_multipole("X", "P1", kmax)
    x_p2, _ = _twin_multipole("X", "P2", kmax)
    y_p1, y_q1 = _twin_multipole("Y", "P1", kmax)
    c_p, c_q = _twin_multipole("Y", "Q1", kmax)
    m_p2, _ = _twin_multipole("Y", "P2", kmax)
    z_p2, _ = _twin_multipole("Z", "P2", kmax)
    return {
        "XA": x_p1[1], "XG": x_p1[2], "XM": x_p2[2],
        "YA": y_p1[1], "YB": y_q1[1], "YG": y_p1[2],
        "YC": c_q[1], "YH": c_p[2], "YM": m_p2[2], "ZM": z_p2[2],
    }


def _inverse_one_minus(h):
    """Power series of 1/(1 - h(u)), h(0) = 0, truncated to len(h) terms."""
    w = np.zeros(len(h))
    w[0] = 1.0
    for k in range(1, len(h)):
        w[k] = np.dot(h[1:k + 1], w[k - 1::-1])
    return w


def _xc_image_series(lam, kmax):
    """X11C, X12C as power series in u = a1/r from Jeffery's rotlet images.

    Sphere 1 (radius 1) rotates about the line of centres; its rotlet, of
    strength 1 at centre 1, is imaged alternately in sphere 2 (radius lam, at
    distance 1/u) and sphere 1 (image of strength -(a/h)^3 at a^2/h). X11C is the
    sum of the strengths inside sphere 1, X12C (= lam^3 X21C) the sum inside
    sphere 2. Each double reflection is O(u^6), so kmax/6 + 2 cycles are exact to
    order kmax.
    """
    m = kmax + 1

    def mul(a, b):
        return np.convolve(a, b)[:m]

    u = np.zeros(m)
    u[1] = 1.0
    pos = np.zeros(m)                       # image position, from centre 1
    strength = np.zeros(m)
    strength[0] = 1.0
    x11, x12 = strength.copy(), np.zeros(m)
    for _ in range(kmax // 6 + 2):
        f = lam * mul(u, _inverse_one_minus(mul(pos, u)))           # lam/(r - x)
        strength_2 = -mul(strength, mul(mul(f, f), f))
        x12 += strength_2
        g = mul(u, _inverse_one_minus(                               # 1/(r - lam^2/(r - x))
            lam**2 * mul(mul(u, u), _inverse_one_minus(mul(pos, u)))))
        strength = -mul(strength_2, mul(mul(g, g), g))
        pos = g
        x11 += strength
    return x11, x12


# (key, family table, prefactor, extra lam^(k mod 2), parity, sign); parity 0 = even k.
_SERIES_SPEC = (
    ("XA11", "XA", 1.0, False, 0, 1.0), ("XA12", "XA", 1.0, False, 1, -1.0),
    ("YA11", "YA", 1.0, False, 0, 1.0), ("YA12", "YA", 1.0, False, 1, -1.0),
    ("YB11", "YB", 2.0, False, 1, 1.0), ("YB12", "YB", 2.0, False, 0, -1.0),
    ("YC11", "YC", 1.0, True, 0, 1.0), ("YC12", "YC", 1.0, True, 1, 1.0),
    ("XG11", "XG", 0.75, False, 1, 1.0), ("XG12", "XG", 0.75, False, 0, -1.0),
    ("YG11", "YG", 0.75, False, 1, 1.0), ("YG12", "YG", 0.75, False, 0, -1.0),
    ("YH11", "YH", -0.375, True, 0, 1.0), ("YH12", "YH", -0.375, True, 1, 1.0),
    ("XM11", "XM", 1.0, True, 0, 1.0), ("XM12", "XM", 1.0, True, 1, 1.0),
    ("YM11", "YM", 1.0, True, 0, 1.0), ("YM12", "YM", 1.0, True, 1, 1.0),
    ("ZM11", "ZM", 1.0, True, 0, 1.0), ("ZM12", "ZM", 1.0, True, 1, -1.0),
)


@functools.lru_cache(maxsize=64)
def _series_table(lam, kmax=K_MAX):
    """Coefficients of F(xi) = sum_k b_k t^k, t = 2/(2 + xi), for the 22 functions.

    b_k = sign pref lam^(k mod 2 if flagged) sum_q P_{n,k-q,q} lam^q/(1 + lam)^k,
    i.e. 2^-k (1 + lam)^-k f_k(lam) with J&O's f_k (eq. 3.15 and analogues).
    Returns (coef (kmax + 1, 22) with the wrong-parity entries zeroed,
    parity (22,), near-field (c1, c2, c3) as (22, 3)).
    """
    tables = _multipole_tables(kmax)
    x, y = lam / (1.0 + lam), 1.0 / (1.0 + lam)
    k = np.arange(kmax + 1)
    # b_k = sum over the anti-diagonal p + q = k of P_pq x^q y^p.
    order = (k[:, None] + k[None, :]).ravel()
    weight = (y ** k[:, None] * x ** k[None, :]).ravel()
    series = {}
    for key, fam, pref, odd_lam, _, sign in _SERIES_SPEC:
        b = np.bincount(order, weights=tables[fam].ravel() * weight, minlength=2 * kmax + 1)[:kmax + 1]
        if odd_lam:
            b = b * lam ** (k % 2)
        series[key] = sign * pref * b
    x11c, x12c = _xc_image_series(lam, kmax)
    series["XC11"] = x11c * y**k
    series["XC12"] = x12c * y**k
    parity = {key: par for key, _, _, _, par, _ in _SERIES_SPEC}
    parity["XC11"], parity["XC12"] = 0, 1
    near = near_field_coefficients(float(lam))
    coef = np.zeros((kmax + 1, len(SCALAR_NAMES)))
    par = np.zeros(len(SCALAR_NAMES), dtype=int)
    cs = np.zeros((len(SCALAR_NAMES), 3))
    for col, key in enumerate(SCALAR_NAMES):
        par[col] = parity[key]
        coef[:, col] = np.where(k % 2 == par[col], series[key], 0.0)
        cs[col] = near[key]
    return coef, par, cs


def _check_lam(lam):
    if isinstance(lam, jax.core.Tracer):
        raise ValueError("resistance_scalars: lam must be a concrete number (the series "
                         "coefficients are computed in NumPy for each lam); close over it")
    lam = float(np.asarray(lam))
    if not (np.isfinite(lam) and lam > 0.0):
        raise ValueError(f"resistance_scalars: lam = a2/a1 = {lam} must be finite and > 0")
    return lam


def resistance_scalars(xi, lam):
    """The 22 exact two-sphere resistance functions at scaled gaps ``xi``.

    Args:
      xi: (...) scaled surface gap 2 s/(a1 + a2) > 0 (may be traced; under
        tracing values <= 1e-12 are evaluated at 1e-12).
      lam: a2/a1 > 0, a concrete Python/NumPy number (static).
    Returns:
      dict with the keys :data:`SCALAR_NAMES` -> arrays of xi's shape, in the
      normalisation of the module docstring (Kim & Karrila / Townsend 2018),
      exact to the accuracy stated there for every xi > 0; differentiable in xi.
      The first call computes the lam-independent recurrences (~3 s), each new
      lam its series (~10 ms); both are cached.
    Raises:
      ValueError: lam not a positive number, or concrete xi not > 0.
    """
    lam = _check_lam(lam)
    if not isinstance(xi, jax.core.Tracer):
        xi_np = np.asarray(xi, dtype=float)
        if not np.all(np.isfinite(xi_np)) or np.any(xi_np <= 0.0):
            raise ValueError("resistance_scalars: xi = 2 s/(a1 + a2) must be finite and > 0")
    coef, parity, cs = _series_table(lam)
    xi = jnp.asarray(xi, dtype=jnp.result_type(float))
    weights = cs * np.array([1.0, 2.0, -4.0])
    values = _sum_series(xi, jnp.asarray(coef, xi.dtype), jnp.asarray(weights, xi.dtype),
                         tuple(int(p) for p in parity))
    return {key: values[..., col] for col, key in enumerate(SCALAR_NAMES)}


@functools.partial(jax.jit, static_argnames=("parity",))
def _sum_series(xi, coef, weights, parity):
    """sum_{k<=kmax} b_k t^k + the closed-form asymptotic tail, (...,) -> (..., 22)."""
    xi = jnp.where(xi > _XI_TINY, xi, _XI_TINY)
    dtype = xi.dtype
    kmax = coef.shape[0] - 1
    t = 2.0 / (2.0 + xi)
    powers = t[..., None] ** jnp.arange(kmax + 1, dtype=dtype)         # (..., kmax+1)
    kk = np.arange(kmax + 1)
    harmonic = np.zeros((kmax + 1, 2))
    harmonic[2::2, 0] = 1.0 / kk[2::2]
    harmonic[1::2, 1] = 1.0 / kk[1::2]
    head = powers @ coef                                                # (..., 22)
    partial = powers @ jnp.asarray(harmonic, dtype)                     # (..., 2)
    # Tails beyond kmax, per parity (k1 = first omitted k):
    #   T0 = sum t^k, T1 = sum t^k/k, T2 = sum t^k/(k (k+2)) = (T1 (1 - t^-2) + t^(k1-2)/k1)/2,
    # with sum_{even k>=2} t^k/k = -ln(1 - t^2)/2 and sum_{odd k} t^k/k = atanh t.
    one_minus_t2 = xi * (4.0 + xi) / (2.0 + xi) ** 2
    full = jnp.stack([-0.5 * jnp.log(one_minus_t2), 0.5 * jnp.log((4.0 + xi) / xi)], axis=-1)
    k1 = np.array([kmax + 2, kmax + 1] if kmax % 2 == 0 else [kmax + 1, kmax + 2], dtype=float)
    tk1 = t[..., None] ** k1
    t0 = tk1 / one_minus_t2[..., None]
    t1 = full - partial
    t2 = 0.5 * (t1 * (-(xi * (4.0 + xi)) / 4.0)[..., None] + tk1 / (t[..., None] ** 2 * k1))
    tails = jnp.stack([t0, t1, t2], axis=-1)                            # (..., 2, 3)
    tail = jnp.sum(tails[..., np.array(parity), :] * weights, axis=-1)  # (..., 22)
    return head + tail


# ---------------------------------------------------------------------------
# Lubrication (singular) parts and the pair blocks
# ---------------------------------------------------------------------------

def lubrication_scalars(xi, lam):
    """Singular parts ``c1/xi + c2 ln(1/xi)`` of the 22 functions (zero for XC, ZM).

    Args:
      xi: (...) scaled gap > 0 (not guarded here).
      lam: a2/a1, broadcastable with xi, may be traced.
    Returns:
      dict name -> array, the lubrication part in this module's normalisation.
    """
    inv = 1.0 / xi
    log_inv = -jnp.log(xi)
    return {key: c1 * inv + c2 * log_inv for key, (c1, c2, _) in near_field_coefficients(lam).items()}


def taper_weight(xi, cutoff, taper):
    """C1 taper: 1 for xi <= (1 - taper) cutoff, smoothstep 1 - 3u^2 + 2u^3 to 0 at cutoff."""
    start = (1.0 - taper) * cutoff
    u = jnp.clip((xi - start) / (cutoff - start), 0.0, 1.0)
    return 1.0 - u * u * (3.0 - 2.0 * u)


class PairResistance(NamedTuple):
    """Lubrication resistance of one pair (leading batch axes ...).

    fu: (..., 12, 12) R_FU on (U_i, Omega_i, U_j, Omega_j); forces/torques -fu @ V.
    fe: (..., 12, 3, 3) R_FE; forces/torques fe : E.
    su: (..., 2, 3, 3, 12) R_SU; stresslets on (i, j) -su @ V.
    se: (..., 2, 3, 3, 3, 3) R_SE; stresslets se : E.
    """

    fu: jax.Array
    fe: jax.Array
    su: jax.Array
    se: jax.Array


def _check_options(cutoff, taper, xi_floor):
    if any(isinstance(x, jax.core.Tracer) for x in (cutoff, taper, xi_floor)):
        raise ValueError("lubrication cutoff, taper and xi_floor must be static Python numbers "
                         "(close over them instead of passing them through jit)")
    cutoff, taper, xi_floor = float(cutoff), float(taper), float(xi_floor)
    if not 0.0 < cutoff <= 1.0:
        raise ValueError(f"lubrication cutoff = {cutoff} (gap in units of the mean radius) must be "
                         "in (0, 1]: beyond xi = 1, ln(1/xi) < 0 and the blocks lose positivity")
    if not 0.0 < taper <= 1.0:
        raise ValueError(f"lubrication taper = {taper} (fraction of the cutoff) must be in (0, 1]")
    if not 0.0 < xi_floor < 0.1 * cutoff:
        raise ValueError(f"lubrication xi_floor = {xi_floor} must be in (0, cutoff/10)")
    return cutoff, taper, xi_floor


def _safe_norm(r):
    r2 = jnp.sum(r * r, axis=-1)
    ok = r2 > 0.0
    norm = jnp.where(ok, jnp.sqrt(jnp.where(ok, r2, 1.0)), 0.0)
    unit = r / jnp.where(ok, norm, 1.0)[..., None]
    return norm, unit


class _PairScalars(NamedTuple):
    d: jax.Array          # (..., 3) unit vector i -> j
    a_i: jax.Array
    a_j: jax.Array
    f1: dict              # tapered singular scalars, sphere i first (lam = a_j/a_i)
    f2: dict              # the same with sphere j first (lam = a_i/a_j)


def pair_gap(r, a_i, a_j):
    """(d, a_i, a_j, xi): unit vector i -> j (finite at r = 0), the radii broadcast
    to r.shape[:-1], and the scaled gap xi = s / ((a_i + a_j)/2)."""
    r = jnp.asarray(r)
    dtype = jnp.result_type(r, a_i, a_j, float)
    r = r.astype(dtype)
    batch = r.shape[:-1]
    a_i = jnp.broadcast_to(jnp.asarray(a_i, dtype), batch)
    a_j = jnp.broadcast_to(jnp.asarray(a_j, dtype), batch)
    norm, d = _safe_norm(r)
    return d, a_i, a_j, (norm - a_i - a_j) / (0.5 * (a_i + a_j))


def _pair_scalars(r, a_i, a_j, cutoff, taper, xi_floor):
    d, a_i, a_j, xi = pair_gap(r, a_i, a_j)
    w = taper_weight(xi, cutoff, taper)
    # Overlaps and tiny gaps are frozen at the floor: a where on the input is
    # enough, the forms being smooth there (the value and gradient stay finite).
    xi_eff = jnp.where(xi > xi_floor, xi, xi_floor)
    f1 = {key: w * val for key, val in lubrication_scalars(xi_eff, a_j / a_i).items()}
    f2 = {key: w * val for key, val in lubrication_scalars(xi_eff, a_i / a_j).items()}
    return _PairScalars(d, a_i, a_j, f1, f2)


_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0


def _g_tensor(x, y, d):
    """G_jki = x (d_j d_k - delta_jk/3) d_i + y (d_j delta_ki + d_k delta_ji - 2 d_j d_k d_i)."""
    eye = jnp.eye(3, dtype=d.dtype)
    dd = d[..., :, None] * d[..., None, :]
    dev = dd - eye / 3.0
    ddd = dd[..., :, :, None] * d[..., None, None, :]
    t1 = dev[..., :, :, None] * d[..., None, None, :]
    t2 = d[..., :, None, None] * eye[:, :] + d[..., None, :, None] * eye[:, None, :] - 2.0 * ddd
    return x[..., None, None, None] * t1 + y[..., None, None, None] * t2


def _h_tensor(y, d):
    """H_jki = y (eps_jil d_l d_k + eps_kil d_l d_j)."""
    e = jnp.einsum("jil,...l->...ji", jnp.asarray(_EPS, d.dtype), d)       # (..., j, i)
    t = e[..., :, None, :] * d[..., None, :, None] + e[..., None, :, :] * d[..., :, None, None]
    return y[..., None, None, None] * t


def _m_tensor(x, y, d, z=None):
    """x d0_ijkl + y d1_ijkl (+ z d2_ijkl) (Kim & Karrila 11.3; the Z^M term has no
    singular part: only full scalar sets, e.g. jaxsusp.fcm_pair's, carry it)."""
    eye = jnp.eye(3, dtype=d.dtype)
    dd = d[..., :, None] * d[..., None, :]
    dev = dd - eye / 3.0
    d0 = 1.5 * dev[..., :, :, None, None] * dev[..., None, None, :, :]
    dddd = dd[..., :, :, None, None] * dd[..., None, None, :, :]
    # d_i delta_jl d_k + d_j delta_il d_k + d_i delta_jk d_l + d_j delta_ik d_l
    mix = (jnp.einsum("...ik,jl->...ijkl", dd, eye) + jnp.einsum("...jk,il->...ijkl", dd, eye)
           + jnp.einsum("...il,jk->...ijkl", dd, eye) + jnp.einsum("...jl,ik->...ijkl", dd, eye))
    d1 = 0.5 * (mix - 4.0 * dddd)
    out = x[..., None, None, None, None] * d0 + y[..., None, None, None, None] * d1
    if z is None:
        return out
    ident = 0.5 * (jnp.einsum("ik,jl->ijkl", eye, eye) + jnp.einsum("il,jk->ijkl", eye, eye)) \
        - jnp.einsum("ij,kl->ijkl", eye, eye) / 3.0
    return out + z[..., None, None, None, None] * (ident - d0 - d1)


def _fu_block(d, a_i, a_j, f1, f2, eta):
    """R_FU (..., 12, 12) from the scalar functions (assemble_blocks' conventions)."""
    dtype = d.dtype
    eye = jnp.eye(3, dtype=dtype)
    dd = d[..., :, None] * d[..., None, :]
    perp = eye - dd
    skew = jnp.einsum("ijk,...k->...ij", jnp.asarray(_EPS, dtype), d)     # skew @ v = v x d
    pi_eta = jnp.pi * eta

    def sym(x, y, scale):
        return scale[..., None, None] * (x[..., None, None] * dd + y[..., None, None] * perp)

    def cross(y, scale):
        return (scale * y)[..., None, None] * skew

    a11 = sym(f1["XA11"], f1["YA11"], 6 * pi_eta * a_i)
    a12 = sym(f1["XA12"], f1["YA12"], 6 * pi_eta * a_i)
    a22 = sym(f2["XA11"], f2["YA11"], 6 * pi_eta * a_j)
    c11 = sym(f1["XC11"], f1["YC11"], 8 * pi_eta * a_i**3)
    c12 = sym(f1["XC12"], f1["YC12"], 8 * pi_eta * a_i**3)
    c22 = sym(f2["XC11"], f2["YC11"], 8 * pi_eta * a_j**3)
    b11 = cross(f1["YB11"], 4 * pi_eta * a_i**2)
    b12 = cross(f1["YB12"], 4 * pi_eta * a_i**2)
    b21 = -cross(f2["YB12"], 4 * pi_eta * a_j**2)       # sphere-2 blocks: d -> -d
    b22 = -cross(f2["YB11"], 4 * pi_eta * a_j**2)

    def tr(m):
        return jnp.swapaxes(m, -1, -2)

    # Rows (F_i, T_i, F_j, T_j), columns (U_i, Omega_i, U_j, Omega_j); A21 = A12^T
    # and C21 = C12^T by reciprocity (exact in the singular coefficients).
    row_fi = jnp.concatenate([a11, tr(b11), a12, tr(b21)], axis=-1)
    row_ti = jnp.concatenate([b11, c11, b12, c12], axis=-1)
    row_fj = jnp.concatenate([tr(a12), tr(b12), a22, tr(b22)], axis=-1)
    row_tj = jnp.concatenate([b21, tr(c12), b22, c22], axis=-1)
    return jnp.concatenate([row_fi, row_ti, row_fj, row_tj], axis=-2)


def assemble_blocks(d, a_i, a_j, f1, f2, eta=1.0) -> PairResistance:
    """Pair blocks (PairResistance conventions, module docstring) from scalar functions.

    Args:
      d: (..., 3) unit vector i -> j; a_i, a_j: (...) radii; eta: viscosity.
      f1: dict of the scalar functions (XA11, ..., XM12, YM12 and optionally
        ZM11, ZM12) with sphere i first (lam = a_j/a_i), Jeffrey & Onishi's
        normalisation; f2: the same with sphere j first (lam = a_i/a_j).
    A21 = A12^T, C21 = C12^T, fe from su by reciprocity, se = M11 + M12 per
    sphere (the pair sees one ambient strain).
    """
    fu = _fu_block(d, a_i, a_j, f1, f2, eta)
    pi_eta = jnp.pi * eta

    s4 = 4 * pi_eta
    s8 = 8 * pi_eta
    g11 = (s4 * a_i**2)[..., None, None, None] * _g_tensor(f1["XG11"], f1["YG11"], d)
    g12 = (s4 * a_i**2)[..., None, None, None] * _g_tensor(f1["XG12"], f1["YG12"], d)
    g21 = (s4 * a_j**2)[..., None, None, None] * _g_tensor(f2["XG12"], f2["YG12"], -d)
    g22 = (s4 * a_j**2)[..., None, None, None] * _g_tensor(f2["XG11"], f2["YG11"], -d)
    h11 = (s8 * a_i**3)[..., None, None, None] * _h_tensor(f1["YH11"], d)
    h12 = (s8 * a_i**3)[..., None, None, None] * _h_tensor(f1["YH12"], d)
    h21 = (s8 * a_j**3)[..., None, None, None] * _h_tensor(f2["YH12"], -d)
    h22 = (s8 * a_j**3)[..., None, None, None] * _h_tensor(f2["YH11"], -d)
    su_i = jnp.concatenate([g11, h11, g12, h12], axis=-1)               # (..., 3, 3, 12)
    su_j = jnp.concatenate([g21, h21, g22, h22], axis=-1)
    su = jnp.stack([su_i, su_j], axis=-4)
    fe = jnp.moveaxis(su_i + su_j, -1, -3)                              # reciprocity

    s20 = (20.0 / 3.0) * pi_eta
    zm = "ZM11" in f1
    se_i = (s20 * a_i**3)[..., None, None, None, None] * _m_tensor(
        f1["XM11"] + f1["XM12"], f1["YM11"] + f1["YM12"], d, f1["ZM11"] + f1["ZM12"] if zm else None)
    se_j = (s20 * a_j**3)[..., None, None, None, None] * _m_tensor(
        f2["XM11"] + f2["XM12"], f2["YM11"] + f2["YM12"], d, f2["ZM11"] + f2["ZM12"] if zm else None)
    se = jnp.stack([se_i, se_j], axis=-5)
    return PairResistance(fu=fu, fe=fe, su=su, se=se)


def pair_resistance(r, a_i, a_j, eta=1.0, cutoff=0.5, taper=0.5, xi_floor=1e-4) -> PairResistance:
    """Lubrication resistance blocks of the pairs (i, j).

    Args:
      r: (..., 3) x_j - x_i (minimum image, from the caller).
      a_i, a_j: radii, broadcastable to r.shape[:-1].
      eta: viscosity.
      cutoff: gap cut-off in units of the mean radius (a_i + a_j)/2, in (0, 1]
        (static); the blocks and their derivatives vanish at
        s = cutoff (a_i + a_j)/2. Default 0.5.
      taper: fraction of the cutoff over which the C1 smoothstep acts, (0, 1]
        (static). Default 0.5: full singular forms for xi <= 0.25, tapered on
        0.25 < xi < 0.5.
      xi_floor: scaled gaps below it (and overlaps) are evaluated at it
        (static). Default 1e-4, below the contact law's s > 0.2 hr ~ 1e-3.
    Returns:
      PairResistance(fu, fe, su, se), see the module docstring for the
      conventions; singular (lubrication) terms only.
    """
    cutoff, taper, xi_floor = _check_options(cutoff, taper, xi_floor)
    ps = _pair_scalars(r, a_i, a_j, cutoff, taper, xi_floor)
    d, a_i, a_j, f1, f2 = ps
    return assemble_blocks(d, a_i, a_j, f1, f2, eta)


def _dot(a, b):
    return jnp.sum(a * b, axis=-1, keepdims=True)


def pair_apply(r, a_i, a_j, v_i, w_i, v_j, w_j, eta=1.0, cutoff=0.5, taper=0.5, xi_floor=1e-4):
    """Matrix-free ``fu @ (v_i, w_i, v_j, w_j)``: the lubrication resistance applied.

    Args:
      r, a_i, a_j, eta, cutoff, taper, xi_floor: as :func:`pair_resistance`.
      v_i, w_i, v_j, w_j: (..., 3) disturbance velocities U - U_inf(x) and
        rotation rates Omega - Omega_inf of i and j.
    Returns:
      (F_i, T_i, F_j, T_j), each (..., 3): R_FU V; the lubrication forces and
      torques on the particles are their negatives.
    """
    cutoff, taper, xi_floor = _check_options(cutoff, taper, xi_floor)
    d, a_i, a_j, f1, f2 = _pair_scalars(r, a_i, a_j, cutoff, taper, xi_floor)
    pi_eta = jnp.pi * eta

    def sym(x, y, scale, v):
        vn = _dot(d, v) * d
        return (scale * x)[..., None] * vn + (scale * y)[..., None] * (v - vn)

    def cross(y, scale, v):                                              # B v = y scale (v x d)
        return (scale * y)[..., None] * jnp.cross(v, d)

    sa_i, sa_j = 6 * pi_eta * a_i, 6 * pi_eta * a_j
    sb_i, sb_j = 4 * pi_eta * a_i**2, 4 * pi_eta * a_j**2
    sc_i, sc_j = 8 * pi_eta * a_i**3, 8 * pi_eta * a_j**3
    # B^T v = -B v (antisymmetric); sphere-2 B blocks carry -d.
    f_i = (sym(f1["XA11"], f1["YA11"], sa_i, v_i) + sym(f1["XA12"], f1["YA12"], sa_i, v_j)
           - cross(f1["YB11"], sb_i, w_i) + cross(f2["YB12"], sb_j, w_j))
    t_i = (cross(f1["YB11"], sb_i, v_i) + cross(f1["YB12"], sb_i, v_j)
           + sym(f1["XC11"], f1["YC11"], sc_i, w_i) + sym(f1["XC12"], f1["YC12"], sc_i, w_j))
    f_j = (sym(f1["XA12"], f1["YA12"], sa_i, v_i) + sym(f2["XA11"], f2["YA11"], sa_j, v_j)
           - cross(f1["YB12"], sb_i, w_i) + cross(f2["YB11"], sb_j, w_j))
    t_j = (-cross(f2["YB12"], sb_j, v_i) - cross(f2["YB11"], sb_j, v_j)
           + sym(f1["XC12"], f1["YC12"], sc_i, w_i) + sym(f2["XC11"], f2["YC11"], sc_j, w_j))
    return f_i, t_i, f_j, t_j


def _g_dot_e(x, y, d, e):
    """G_jki E_jk for symmetric E: x (d.E.d - tr E/3) d + 2 y (E d - (d.E.d) d)."""
    ed = jnp.einsum("...ij,...j->...i", e, d)
    ded = _dot(d, ed)
    tr = jnp.trace(e, axis1=-2, axis2=-1)[..., None]
    return x[..., None] * (ded - tr / 3.0) * d + 2.0 * y[..., None] * (ed - ded * d)


def _shear_forcing(d, a_i, a_j, f1, f2, e, eta):
    """fe : E as (F_i, T_i, F_j, T_j), each (..., 3), from the scalar functions."""
    pi_eta = jnp.pi * eta
    sg_i, sg_j = 4 * pi_eta * a_i**2, 4 * pi_eta * a_j**2
    sh_i, sh_j = 8 * pi_eta * a_i**3, 8 * pi_eta * a_j**3
    # F_a = sum_b G^(ba) : E ; sphere-2 G carries -d (odd: a sign).
    f_i = sg_i[..., None] * _g_dot_e(f1["XG11"], f1["YG11"], d, e) \
        - sg_j[..., None] * _g_dot_e(f2["XG12"], f2["YG12"], d, e)
    f_j = sg_i[..., None] * _g_dot_e(f1["XG12"], f1["YG12"], d, e) \
        - sg_j[..., None] * _g_dot_e(f2["XG11"], f2["YG11"], d, e)
    # H_jki E_jk = 2 y d x (E d) (even in d).
    dxed = jnp.cross(d, jnp.einsum("...ij,...j->...i", e, d))
    t_i = 2.0 * (sh_i * f1["YH11"] + sh_j * f2["YH12"])[..., None] * dxed
    t_j = 2.0 * (sh_i * f1["YH12"] + sh_j * f2["YH11"])[..., None] * dxed
    return f_i, t_i, f_j, t_j


def _strain_stresslets(d, a_i, a_j, f1, f2, e, eta):
    """se : E, (..., 2, 3, 3): the stresslets on (i, j) of the ambient strain alone
    (with the Z^M term where the scalar set has one)."""
    eye = jnp.eye(3, dtype=d.dtype)
    dd = d[..., :, None] * d[..., None, :]
    dev = dd - eye / 3.0
    ed = jnp.einsum("...ij,...j->...i", e, d)
    ded = _dot(d, ed)[..., None]
    tr = jnp.trace(e, axis1=-2, axis2=-1)[..., None, None]
    outer = d[..., :, None] * ed[..., None, :]
    d0 = 1.5 * dev * (ded - tr / 3.0)                              # d0 : E
    d1 = outer + jnp.swapaxes(outer, -1, -2) - 2.0 * dd * ded     # d1 : E
    d2 = 0.5 * (e + jnp.swapaxes(e, -1, -2)) - eye * tr / 3.0 - d0 - d1
    s20 = (20.0 / 3.0) * jnp.pi * eta

    def m_dot_e(f, a):
        x, y = f["XM11"] + f["XM12"], f["YM11"] + f["YM12"]
        s = x[..., None, None] * d0 + y[..., None, None] * d1
        if "ZM11" in f:
            s = s + (f["ZM11"] + f["ZM12"])[..., None, None] * d2
        return (s20 * a**3)[..., None, None] * s

    return jnp.stack([m_dot_e(f1, a_i), m_dot_e(f2, a_j)], axis=-3)


def _su_scalars(a_i, a_j, f1, f2, eta):
    """R_SU in six scaled scalars per sphere, (..., 2, 6): for the stresslet on i
    (row 0) and on j (row 1), (x on v_i, x on v_j, y on v_i, y on v_j, h on w_i,
    h on w_j) of :func:`_su_apply`; the sign of sphere j's G (odd in d) is folded in."""
    pi_eta = jnp.pi * eta
    sg_i, sg_j = 4 * pi_eta * a_i**2, 4 * pi_eta * a_j**2
    sh_i, sh_j = 8 * pi_eta * a_i**3, 8 * pi_eta * a_j**3
    row_i = [sg_i * f1["XG11"], sg_i * f1["XG12"], sg_i * f1["YG11"], sg_i * f1["YG12"],
             sh_i * f1["YH11"], sh_i * f1["YH12"]]
    row_j = [-sg_j * f2["XG12"], -sg_j * f2["XG11"], -sg_j * f2["YG12"], -sg_j * f2["YG11"],
             sh_j * f2["YH12"], sh_j * f2["YH11"]]
    return jnp.stack([jnp.stack(row_i, axis=-1), jnp.stack(row_j, axis=-1)], axis=-2)


def _su_apply(d, su, v_i, w_i, v_j, w_j):
    """su @ V, (..., 2, 3, 3), from the scalars of :func:`_su_scalars`: per sphere,
    with vx = x_i v_i + x_j v_j, vy = y_i v_i + y_j v_j, wh = h_i w_i + h_j w_j and
    u = vy + wh x d, S = (d d - I/3)(d . vx) + d u + u d - 2 d d (d . vy)."""
    eye = jnp.eye(3, dtype=d.dtype)
    dd = d[..., :, None] * d[..., None, :]
    dev = dd - eye / 3.0
    out = []
    # One sphere at a time: broadcasting d's products over a sphere axis cost 4x.
    for q in range(2):
        c = su[..., q, :]
        vx = c[..., 0:1] * v_i + c[..., 1:2] * v_j
        vy = c[..., 2:3] * v_i + c[..., 3:4] * v_j
        wh = c[..., 4:5] * w_i + c[..., 5:6] * w_j
        u = vy + jnp.cross(wh, d)
        o = d[..., :, None] * u[..., None, :]
        out.append(dev * _dot(d, vx)[..., None] + o + jnp.swapaxes(o, -1, -2) - 2.0 * dd * _dot(d, vy)[..., None])
    return jnp.stack(out, axis=-3)


def pair_shear_forcing(r, a_i, a_j, e, eta=1.0, cutoff=0.5, taper=0.5, xi_floor=1e-4):
    """Matrix-free ``fe : E``: lubrication forces/torques on i, j from the rate of strain.

    Args:
      r, a_i, a_j, eta, cutoff, taper, xi_floor: as :func:`pair_resistance`.
      e: (..., 3, 3) or (3, 3) symmetric, traceless ambient rate of strain.
    Returns:
      (F_i, T_i, F_j, T_j), each (..., 3), at zero disturbance velocity.
    """
    cutoff, taper, xi_floor = _check_options(cutoff, taper, xi_floor)
    d, a_i, a_j, f1, f2 = _pair_scalars(r, a_i, a_j, cutoff, taper, xi_floor)
    e = jnp.broadcast_to(jnp.asarray(e, d.dtype), d.shape[:-1] + (3, 3))
    return _shear_forcing(d, a_i, a_j, f1, f2, e, eta)


def pair_stresslet(r, a_i, a_j, v_i, w_i, v_j, w_j, e, eta=1.0, cutoff=0.5, taper=0.5, xi_floor=1e-4):
    """Matrix-free lubrication stresslets ``-su @ V + se : E`` on i and j.

    Args:
      r, a_i, a_j, eta, cutoff, taper, xi_floor: as :func:`pair_resistance`.
      v_i, w_i, v_j, w_j: (..., 3) disturbance velocities and rotation rates.
      e: (..., 3, 3) or (3, 3) symmetric, traceless ambient rate of strain.
    Returns:
      (S_i, S_j), each (..., 3, 3), symmetric and traceless.
    """
    cutoff, taper, xi_floor = _check_options(cutoff, taper, xi_floor)
    d, a_i, a_j, f1, f2 = _pair_scalars(r, a_i, a_j, cutoff, taper, xi_floor)
    e = jnp.broadcast_to(jnp.asarray(e, d.dtype), d.shape[:-1] + (3, 3))
    s = _strain_stresslets(d, a_i, a_j, f1, f2, e, eta) \
        - _su_apply(d, _su_scalars(a_i, a_j, f1, f2, eta), v_i, w_i, v_j, w_j)
    return s[..., 0, :, :], s[..., 1, :, :]


# ---------------------------------------------------------------------------
# The velocity solve's form of the blocks
# ---------------------------------------------------------------------------

class SolverBlocks(NamedTuple):
    """A pair's resistance as the velocity solve uses it, for one ambient rate of
    strain E (leading batch axes ...; PairResistance's conventions).

    fu: (..., 12, 12) R_FU, as PairResistance.fu.
    fe: (..., 12) R_FE : E, the forces/torques on (i, j) at zero disturbance velocity.
    se: (..., 2, 3, 3) R_SE : E, the stresslets on (i, j) of the strain alone.
    d: (..., 3) unit vector i -> j.
    su: (..., 2, 6) R_SU in six scaled scalars per sphere; :func:`solver_su_apply`
      gives su @ V from them.

    The full R_FE, R_SU and R_SE tensors (108, 216 and 162 numbers per pair) are
    never formed: the solve needs them only contracted with the one E and the
    one V, and building them was most of the blocks' cost (the blocks of the
    LF-DEM scene took 2.34 / 1.37 ms with them, 0.88 / 0.76 ms without:
    benchmarks/step_cost_breakdown.py --tag before / after, docs/numerics.md
    "The velocity solve").
    Linear in the scalar functions, so a mask multiplies every field but ``d``.
    """

    fu: jax.Array
    fe: jax.Array
    se: jax.Array
    d: jax.Array
    su: jax.Array


def solver_blocks(d, a_i, a_j, f1, f2, e, eta=1.0) -> SolverBlocks:
    """SolverBlocks from the scalar functions (arguments as :func:`assemble_blocks`;
    e: (3, 3) or (..., 3, 3) symmetric, traceless rate of strain). Equal to
    assemble_blocks' fu, fe : E, se : E and su @ V to round-off (tested)."""
    e = jnp.broadcast_to(jnp.asarray(e, d.dtype), d.shape[:-1] + (3, 3))
    return SolverBlocks(
        fu=_fu_block(d, a_i, a_j, f1, f2, eta),
        fe=jnp.concatenate(_shear_forcing(d, a_i, a_j, f1, f2, e, eta), axis=-1),
        se=_strain_stresslets(d, a_i, a_j, f1, f2, e, eta),
        d=d,
        su=_su_scalars(a_i, a_j, f1, f2, eta),
    )


def solver_su_apply(d, su, v_pair):
    """su @ V of SolverBlocks (d, su), v_pair (..., 12) = (U_i, Omega_i, U_j, Omega_j)
    minus the ambient flow -> (..., 2, 3, 3) (the stresslets on i, j are its negatives)."""
    return _su_apply(d, su, v_pair[..., 0:3], v_pair[..., 3:6], v_pair[..., 6:9], v_pair[..., 9:12])


def pair_scalars(r, a_i, a_j, cutoff=0.5, taper=0.5, xi_floor=1e-4):
    """(d, a_i, a_j, f1, f2) of the lubrication blocks: unit vector i -> j, the
    radii broadcast, and the tapered singular scalars with sphere i first (f1)
    and sphere j first (f2); the input of :func:`assemble_blocks` and
    :func:`solver_blocks`. Arguments as :func:`pair_resistance`."""
    cutoff, taper, xi_floor = _check_options(cutoff, taper, xi_floor)
    return tuple(_pair_scalars(r, a_i, a_j, cutoff, taper, xi_floor))
