"""Force Coupling Method (FCM) far field on a Lees-Edwards sheared periodic grid.

References: Maxey & Patel 2001 (Int. J. Multiphase Flow 27:1603), Lomholt &
Maxey 2003 (J. Comput. Phys. 184:381), Yeo & Maxey 2010 (J. Comput. Phys.
229:2401); docs/physics.md, "Far field (FCM)". Units: lengths in a1, viscosity eta0
(default 1), forces in any unit F; velocities come out in F/(eta0 a1).

Each particle n (centre Y, radius a) exerts on the fluid the force density
(Lomholt & Maxey 2003, eq. 2.1)

    f(x) = F Delta_M(x - Y) + G . grad Delta_D(x - Y),   G = S + 1/2 eps . T,

with Gaussian envelopes Delta_M of width sigma = a/sqrt(pi) (exact Stokes drag
6 pi eta a) and Delta_D of width sigma_D = a/(6 sqrt(pi))^(1/3) (exact rotlet
mobility 1/(8 pi eta a^3) and exact Einstein stresslet (20/3) pi eta a^3 E:
both follow from averaging with the same Delta_D). F, T are the force and
torque on the fluid (the external ones on the particle in a mobility problem),
S the stresslet (Batchelor's sign: S = (20/3) pi eta a^3 E_inf for a rigid
sphere in strain). The disturbance flow is the zero-mean periodic Stokes
solution, one real FFT round trip:

    u_hat(k) = (I - k k / k^2) f_hat(k) / (eta k^2),   k != 0.

Particle velocity, rotation and strain rate are Gaussian averages (eqs 2.4-2.6)

    U = int u Delta_M,  Omega = 1/2 int (curl u) Delta_D,
    E = 1/2 int (grad u + grad u^T) Delta_D,

evaluated by parts (-int u (x) grad Delta_D), so that interpolation is exactly
the adjoint of spreading: the discrete grand mobility [U; Omega; -E] = M [F; T; S]
is symmetric positive semi-definite to rounding, and the rigidity problem
M_SS S = E_inf + E(F, T) is solved by preconditioned conjugate gradients.

Lees-Edwards: the disturbance is periodic on the sheared lattice
(L, 0, 0), (s L, L, 0), (0, 0, L), s the strain offset folded to [-1/2, 1/2).
The grid is the oblique lattice x_ijk = ((i + s j) h, j h, k h), h = L / n,
whose DFT wave vectors are k = 2 pi / L (n1, n2 - s n1, n3); every Gaussian is
evaluated with the true Cartesian distance of a node to the particle centre,
taking the P nodes nearest the centre along each axis (per row j along x) with
unwrapped indices, i.e. at their minimum image since P <= n, and wrapping the
indices mod n to address the grid (node (i, j + n) is node (i, j) shifted by the
lattice vector (s L, L, 0)). Spreading and interpolation touch P^3 nodes per
particle, so one round trip costs O(N P^3 + n^3 log n). Given the particle
radii (``particle_radii``), each radius kind gets a window sized for its own
Gaussians (P = 9 and 11 for a 1:1.4 mixture at the far field's default,
against 11 and 13 before for both), and the P^3 weights are separable,
Delta = g_xy(i, j) g_z(k) (the x index of a row depends on j on the oblique
grid). The Gaussians of one configuration (FCMWindows: per kind, 4 N P^3
weights for interpolation and the separable factors for spreading) are built
once per solve and shared by all its round trips; spreading forms its values
from the factors and adds contiguous k slices (one scatter index per window
row), interpolation is a gather and one batched contraction.

Derivatives: everything is differentiable in positions, forces, torques, the
ambient flow and the strain offset; the rigidity solve carries an implicit-
function-theorem rule (one extra solve per tangent, forward or reverse mode).

Nyquist modes (|n_i| = n/2 for even n) are dropped: on the oblique grid their
wave vector is not the negative of their conjugate partner's, which would make
the operator non-symmetric; with a resolved Gaussian they carry ~exp(-pi^2
sigma_D^2/h^2) of the spectrum.

Resolution: the quadrature/aliasing error of a Gaussian of width sigma on a
grid of spacing h scales as exp(-pi^2 sigma^2 / h^2) (first alias at
|k| = 2 pi / h; measured: 3 exp(-pi^2 sigma_D^2 / h^2) for the rotational
mobility, 0.1 exp(-pi^2 sigma^2 / h^2) for the translational one). The sheared
grid shrinks the resolved zone by up to sqrt(1 + s^2) <= sqrt(5)/2.
``grid_for_accuracy`` turns a tolerance into n_grid with that rule applied to
sigma_D of the smallest particle, and ``support_half_width`` into the
truncation radius of the Gaussian windows.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "HASIMOTO_CONSTANT",
    "FCMGrid",
    "FCMInfo",
    "FCMResult",
    "FCMSolver",
    "FCMWindows",
    "monopole_width",
    "dipole_width",
    "fold_strain_offset",
    "simple_shear_gradient",
    "grid_for_accuracy",
    "support_half_width",
    "smooth_grid_size",
    "fcm_solver",
    "periodic_self_mobility",
    "stresslet_stress",
]

# Hasimoto 1959: point force in a simple cubic array, U 6 pi eta a / F =
# 1 - 2.837297 a/L + ...; universal for any compact regularisation.
HASIMOTO_CONSTANT = 2.8372974794806

_SQRT_PI = math.sqrt(math.pi)
_DIPOLE_FACTOR = (6.0 * _SQRT_PI) ** (1.0 / 3.0)

# Levi-Civita symbol, float so it contracts with float arrays.
_EPS = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_i, _j, _k] = 1.0
    _EPS[_i, _k, _j] = -1.0


def monopole_width(radius):
    """Gaussian width of the force monopole, sigma = a / sqrt(pi) (length).

    Gives the exact Stokes drag of an isolated sphere (Maxey & Patel 2001)."""
    return radius / _SQRT_PI


def dipole_width(radius):
    """Gaussian width of the dipole, sigma_D = a / (6 sqrt(pi))^(1/3) (length).

    Gives the exact rotational mobility 1/(8 pi eta a^3) and the exact Einstein
    stresslet (20/3) pi eta a^3 E of an isolated rigid sphere (Lomholt & Maxey
    2003, eq. 2.9)."""
    return radius / _DIPOLE_FACTOR


def fold_strain_offset(strain_offset):
    """Lees-Edwards offset s (image shift / L, dimensionless) folded to [-1/2, 1/2).

    s and s + m (m integer) describe the same sheared lattice; the folded one
    keeps the oblique grid closest to orthogonal (docs/numerics.md, "Lees-Edwards box")."""
    return strain_offset - jnp.floor(strain_offset + 0.5)


def simple_shear_gradient(shear_rate):
    """Velocity gradient G (3, 3) of simple shear u = shear_rate y e_x, u = G x.

    Rate of strain E = (G + G^T)/2, ambient rotation Omega = -shear_rate/2 e_z."""
    return jnp.zeros((3, 3)).at[0, 1].set(shear_rate)


# ----------------------------------------------------------------------------
# Grid and accuracy
# ----------------------------------------------------------------------------

# Sheared-grid loss of resolution at |s| = 1/2 (see module docstring).
_SHEAR_RESOLUTION_FACTOR = math.sqrt(1.25)

# Spreading: updates (rows, P, 3) added at (row, k_start) of a (n^2, K, 3) grid.
_SLICE_SCATTER = jax.lax.ScatterDimensionNumbers(
    update_window_dims=(1, 2), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0, 1))


def smooth_grid_size(n: int) -> int:
    """Smallest even n' >= n whose prime factors are 2, 3, 5 (fast FFT sizes)."""
    m = max(int(n), 2)
    while True:
        if m % 2 == 0:
            k = m
            for p in (2, 3, 5):
                while k % p == 0:
                    k //= p
            if k == 1:
                return m
        m += 1


def _validate_tolerance(tol):
    if not (0.0 < tol < 1.0):
        raise ValueError(f"tol must lie in (0, 1), got {tol}")


def grid_for_accuracy(a_min: float, box_length: float, tol: float = 1e-6) -> int:
    """Number of grid points per side for a relative mobility error of about tol.

    Rule: h <= sigma_D(a_min) pi / (sqrt(ln(1/tol)) sqrt(5)/2) from the
    exp(-pi^2 sigma_D^2 / h^2) aliasing error, the sqrt(5)/2 covering the most
    sheared grid (|s| = 1/2); the result is rounded up to an even 2-3-5 smooth
    size. Measured errors are in benchmarks/fcm_error_vs_runtime.py.

    Args:
      a_min: smallest particle radius (length).
      box_length: cubic box side L (length).
      tol: target relative error of the self mobilities, in (0, 1).
    Returns:
      n_grid (int).
    """
    _validate_tolerance(tol)
    if a_min <= 0 or box_length <= 0:
        raise ValueError(f"a_min and box_length must be positive, got {a_min}, {box_length}")
    h_max = dipole_width(a_min) * math.pi / (
        math.sqrt(math.log(1.0 / tol)) * _SHEAR_RESOLUTION_FACTOR)
    return smooth_grid_size(math.ceil(box_length / h_max))


def support_half_width(a_max: float, h: float, tol: float = 1e-6) -> int:
    """Half width p (in nodes) of the Gaussian windows: P = 2 p + 1 nodes per side.

    The window (the nodes nearest the centre, +- p) covers at least (p - 1/2) h
    in every direction. The measured truncation error of the self mobilities
    is about 0.02 exp(-R^2 / (2 sigma^2)) for a covered half width R
    (benchmarks/fcm_error_vs_runtime.py), so R = sigma(a_max) sqrt(2 ln(0.1/tol)),
    sigma of the monopole (the wider Gaussian).
    """
    _validate_tolerance(tol)
    radius = monopole_width(a_max) * math.sqrt(2.0 * math.log(max(0.1 / tol, 1.0)))
    return int(math.ceil(radius / h + 0.5))


@dataclasses.dataclass(frozen=True)
class FCMGrid:
    """Static description of the FCM grid (all Python numbers).

    box_length: cubic box side L (length); n_grid: points per side n;
    half_width: the widest Gaussian window's half width p (P = 2p + 1 nodes
    per side); viscosity: eta; radius_range: (a_min, a_max) the grid was
    sized for; fold_strain: whether the strain offset is folded to [-1/2, 1/2);
    groups: the particle indices of each radius kind (tuples of ints), or
    (None,) for one group of all particles (the solver was not given the
    particle radii); half_widths: the window half width of each group (the
    largest radius's when groups is (None,)); precision: "float64", or
    "float32" for the grid's arithmetic (spreading, FFTs, interpolation; the
    particles' quantities stay float64).
    """

    box_length: float
    n_grid: int
    half_width: int
    viscosity: float
    radius_range: tuple[float, float]
    fold_strain: bool
    groups: tuple = (None,)
    half_widths: tuple = ()
    precision: str = "float64"

    def __post_init__(self):
        if not self.half_widths:
            object.__setattr__(self, "half_widths", (self.half_width,) * len(self.groups))

    @property
    def h(self) -> float:
        """Grid spacing L / n (length)."""
        return self.box_length / self.n_grid

    @property
    def window(self) -> int:
        """Nodes per side of each particle's Gaussian window, P = 2p + 1."""
        return 2 * self.half_width + 1

    @property
    def volume(self) -> float:
        """Box volume L^3 (the sheared cell has the same volume)."""
        return self.box_length**3


# ----------------------------------------------------------------------------
# Results
# ----------------------------------------------------------------------------


class FCMInfo(NamedTuple):
    """Convergence report of the stresslet (rigidity) iteration; traced scalars.

    iterations: conjugate-gradient iterations (one FFT round trip each).
    residual: the Gaussian-averaged strain rate left on the particles (ambient
      plus disturbance, traceless part, recomputed from the final flow; 2-norm
      over particles) relative to the natural scale sqrt(N |E_inf|^2 +
      sum |F_i / 6 pi eta a_i^2|^2 + sum |T_i / 8 pi eta a_i^3|^2) (0 when
      that vanishes). The iteration stops when it is below stresslet_tol.
    converged: the iteration stopped on its tolerance, not on max_iterations.
    fft_round_trips: FFT round trips in the call, iterations + 2.
    """

    iterations: jax.Array
    residual: jax.Array
    converged: jax.Array
    fft_round_trips: jax.Array


class FCMResult(NamedTuple):
    """Rigid-particle FCM mobility solution.

    velocity (N, 3): U_i, ambient flow G Y_i included.
    angular_velocity (N, 3): Omega_i, ambient rotation included.
    stresslet (N, 3, 3): S_i (symmetric, traceless); the particle-phase stress
      is sum_i S_i / V (``stresslet_stress``).
    info: FCMInfo.
    """

    velocity: jax.Array
    angular_velocity: jax.Array
    stresslet: jax.Array
    info: FCMInfo


class FCMSolver(NamedTuple):
    """Pure, jitted FCM functions bound to one grid (returned by ``fcm_solver``).

    Shapes: positions (N, 3), radii (N,), forces (N, 3), torques (N, 3),
    stresslets (N, 3, 3), grid fields (3, n, n, n) indexed (i, j, k) on the
    oblique grid, strain_offset a scalar.

    spread(positions, radii, forces, torques, stresslets, strain_offset)
        -> force density f on the grid (force / length^3).
    stokes(force_density, strain_offset) -> zero-mean disturbance velocity u.
    interpolate(velocity_field, positions, radii, strain_offset)
        -> (U (N, 3), Omega (N, 3), E (N, 3, 3)), Gaussian averages of u.
    apply(positions, radii, forces, torques, stresslets, strain_offset)
        -> (U, Omega, E): the grand mobility with given stresslets, one round
        trip, disturbance only (no ambient flow). Linear in (F, T, S);
        [U; Omega; -E] = M [F; T; S] with M symmetric positive semi-definite.
    mobility(positions, radii, forces, torques, strain_offset,
             velocity_gradient=None, stresslet_guess=None) -> FCMResult:
        rigid particles: stresslets such that every particle's averaged strain
        rate is zero in the ambient flow u_inf = G x (G traceless; with s != 0
        it must be the simple shear u = gammadot y e_x that advects the
        Lees-Edwards images). torques may be None. stresslet_guess: warm start
        (e.g. the previous step's stresslets). Velocities include the ambient
        flow at the centres; U - G Y, Omega - Omega_inf are the disturbance velocities V
        of the velocity solve (docs/physics.md, "Force balance").
    windows(positions, radii, strain_offset) -> FCMWindows: the Gaussian
        windows of one configuration (per radius kind: node indices, P^3 weights
        and their separable factors).
    apply_windows(windows, forces, torques, stresslets) -> (U, Omega, E): apply
        on prebuilt windows; an iterative solve at fixed positions builds the
        windows once and pays only the round trips (scatter, FFT, gather).
    grid: the FCMGrid.

    Radii must lie in the FCMGrid.radius_range the solver was built for (the
    windows are sized for the largest, the grid resolves the smallest); this is
    not checked inside jit.
    """

    spread: Callable
    stokes: Callable
    interpolate: Callable
    apply: Callable
    mobility: Callable
    windows: Callable
    apply_windows: Callable
    grid: FCMGrid


# ----------------------------------------------------------------------------
# Internals
# ----------------------------------------------------------------------------


class KindWindows(NamedTuple):
    """Gaussian windows of the particles of one radius kind (N_k of them), P = 2p + 1
    nodes per side with p sized for that radius (FCMGrid.half_widths).

    index (N_k, P^3) int32: flat grid index of each window node, row-major over
      (i, j, k); the nodes run over (dj, di, dk), the x index of a row
      depending on the row j (oblique grid).
    rows (N_k, P^2) int32: the (i, j) rows i n + j of the window, over (dj, di).
    k_start (N_k,) int32: first k node of the window (mod n); along k a window is
      P consecutive nodes, so spreading adds contiguous slices (one scatter
      index per row instead of per node).
    weights (N_k, 4, P^3): Delta_M and r_d Delta_D / sigma_D^2 (d = x, y, z;
      r = node - centre, Cartesian) at the nodes, for interpolation
      (U_c = h^3 sum Delta_M u_c, <d_d u_c> = h^3 sum r_d Delta_D u_c / sigma_D^2).
    xy (N_k, 4, P^2), z (N_k, 3, P): the same Gaussians in separable form,
      weights = xy[t] (x) z[(0, 1, 1, 2)[t]]: xy holds Delta_M's and
      Delta_D / sigma_D^2's (x, y) factor, the latter times r_x and r_y; z holds
      Delta_M's and Delta_D's z factor and r_z times the latter. Spreading
      builds its P^3 values from these (a quarter of the memory traffic).
    """

    index: jax.Array
    rows: jax.Array
    k_start: jax.Array
    weights: jax.Array
    xy: jax.Array
    z: jax.Array


class FCMWindows(NamedTuple):
    """Per-particle Gaussian windows on the oblique grid at fixed positions.

    What every FFT round trip at one configuration shares: built once by
    FCMSolver.windows and reused across the iterations of a solve.

    kinds: tuple of KindWindows, one per radius group of the solver
      (FCMGrid.groups; one group of all particles when the solver was not given
      the particle radii).
    strain: the (folded) strain offset s of the lattice.
    """

    kinds: tuple
    strain: jax.Array


def _traceless_symmetric(x):
    """Projection of (..., 3, 3) onto symmetric traceless matrices."""
    sym = 0.5 * (x + jnp.swapaxes(x, -1, -2))
    trace = jnp.trace(sym, axis1=-2, axis2=-1)
    return sym - trace[..., None, None] * jnp.eye(3) / 3.0


def _vdot(a, b):
    return jnp.sum(a * b)


def _strain_scale(radii, forces, torques, e_inf, strain_rates, eta=1.0):
    """sqrt(N |E_inf|^2 + sum |F/(6 pi eta a^2)|^2 + sum |T/(8 pi eta a^3)|^2 + |E|^2)."""
    a = radii[:, None]
    scale2 = (forces.shape[0] * _vdot(e_inf, e_inf)
              + jnp.sum((forces / (6.0 * math.pi * eta * a**2)) ** 2)
              + jnp.sum((torques / (8.0 * math.pi * eta * a**3)) ** 2)
              + jnp.sum(jnp.asarray(strain_rates) ** 2))
    return jnp.sqrt(scale2)


def _make_operators(grid: FCMGrid):
    """The spreading, Stokes and interpolation operators of one grid (unjitted)."""
    n, h, eta = grid.n_grid, grid.h, grid.viscosity
    p_max = max(grid.half_widths)
    cell_volume = h**3  # the oblique cell has unit shear determinant
    groups = tuple(None if g is None else np.asarray(g, dtype=np.int32) for g in grid.groups)
    if len(groups) == 1 and groups[0] is None:
        order = None
    else:
        # Results come out kind by kind; this puts them back in particle order.
        order = np.argsort(np.concatenate(groups)).astype(np.int32)

    def take(x, g):
        return x if g is None else x[g]

    # Integer wave numbers of the rfftn layout (axis 0: i, 1: j, 2: k).
    n1 = np.fft.fftfreq(n, 1.0 / n)[:, None, None]
    n2 = np.fft.fftfreq(n, 1.0 / n)[None, :, None]
    n3 = np.fft.rfftfreq(n, 1.0 / n)[None, None, :]
    keep = np.ones((n, n, n // 2 + 1), dtype=bool)
    if n % 2 == 0:
        keep &= (np.abs(n1) != n // 2) & (np.abs(n2) != n // 2) & (n3 != n // 2)
    keep[0, 0, 0] = False  # zero mean flow: no net force on the periodic box
    keep = jnp.asarray(keep)
    n1, n2, n3 = (jnp.asarray(v) for v in (n1, n2, n3))
    two_pi_over_l = 2.0 * math.pi / grid.box_length
    # The grid's arithmetic type; the particles' moments come back as float64.
    wdt = jnp.float32 if grid.precision == "float32" else jnp.float64

    def strain(strain_offset):
        s = jnp.asarray(strain_offset, dtype=jnp.float64)
        return fold_strain_offset(s) if grid.fold_strain else s

    def nearest(v):
        # The integer node indices are materialised once (optimization_barrier):
        # XLA may otherwise recompute the rounding in two fusions, rounding a
        # near-tie differently for the index and for the offset r, which puts
        # a node's weight on its neighbour.
        return jax.lax.optimization_barrier(jnp.floor(v + 0.5).astype(jnp.int32))

    def kind_windows(positions, radii, s, p) -> KindWindows:
        int_offsets = jnp.arange(-p, p + 1, dtype=jnp.int32)
        m = positions.shape[0]
        x, y, z = positions[:, 0], positions[:, 1], positions[:, 2]
        j = nearest(y / h)[:, None] + int_offsets  # (N, P) rows
        k = nearest(z / h)[:, None] + int_offsets
        # Nearest node along x of each row j of the oblique grid.
        i = nearest(x[:, None] / h - s * j)[:, :, None] + int_offsets  # (N, Pj, Pi)
        fi, fj, fk = (v.astype(positions.dtype) for v in (i, j, k))
        rx = (fi + s * fj[:, :, None]) * h - x[:, None, None]  # (N, Pj, Pi)
        ry = fj * h - y[:, None]  # (N, Pj)
        rz = fk * h - z[:, None]  # (N, Pk)
        ii, jj, kk = jnp.mod(i, n), jnp.mod(j, n), jnp.mod(k, n)
        index = (ii[:, :, :, None] * n + jj[:, :, None, None]) * n + kk[:, None, None, :]

        def factors(width):
            # Separable: Delta = gxy[j, i] gz[k] (normalised); gxy (N, Pj, Pi), gz (N, Pk).
            w2 = 2.0 * width**2
            gx = jnp.exp(-(rx**2) / w2[:, None, None])
            gy = jnp.exp(-(ry**2) / w2[:, None]) * (math.pi * w2[:, None]) ** -1.5
            return gx * gy[:, :, None], jnp.exp(-(rz**2) / w2[:, None])

        sigma_d = dipole_width(radii)
        gxy_m, gz_m = factors(monopole_width(radii))
        gxy_d, gz_d = factors(sigma_d)
        # G . grad Delta_D = -(G r) Delta_D / sigma_D^2: the factors hold r Delta_D / sigma_D^2.
        gxy_d = gxy_d / sigma_d[:, None, None] ** 2
        xy = jnp.stack([gxy_m, rx * gxy_d, ry[:, :, None] * gxy_d, gxy_d], axis=1)  # (N, 4, Pj, Pi)
        zf = jnp.stack([gz_m, gz_d, rz * gz_d], axis=1)  # (N, 3, Pk)
        weights = xy[:, :, :, :, None] * zf[:, (0, 1, 1, 2), None, None, :]
        rows = ii * n + jj[:, :, None]
        return KindWindows(index.reshape(m, -1), rows.reshape(m, -1), kk[:, 0], weights.reshape(m, 4, -1).astype(wdt),
                           xy.reshape(m, 4, -1).astype(wdt), zf.astype(wdt))

    def windows(positions, radii, s) -> FCMWindows:
        return FCMWindows(tuple(kind_windows(take(positions, g), take(radii, g), s, p)
                                for g, p in zip(groups, grid.half_widths)), s)

    def spread_w(win: FCMWindows, forces, torques, stresslets):
        g_all = stresslets + 0.5 * jnp.einsum("cdk,nk->ncd", _EPS, torques)
        padded = jnp.zeros((n * n, n + 2 * p_max, 3), dtype=wdt)
        for grp, w in zip(groups, win.kinds):
            f, g = take(forces, grp).astype(wdt), take(g_all, grp).astype(wdt)
            xy, zf = w.xy, w.z
            # values[r, k, c] = xy_M F_c z_M - (xy_x g_c0 + xy_y g_c1) z_D - xy_D g_c2 (r_z z_D):
            # the fused outer products are ~4x faster than XLA's CPU batched small matmul.
            a_m = xy[:, 0, :, None] * f[:, None, :]
            a_d = -(xy[:, 1, :, None] * g[:, None, :, 0] + xy[:, 2, :, None] * g[:, None, :, 1])
            a_z = -xy[:, 3, :, None] * g[:, None, :, 2]
            values = (a_m[:, :, None, :] * zf[:, 0, None, :, None] + a_d[:, :, None, :] * zf[:, 1, None, :, None]
                      + a_z[:, :, None, :] * zf[:, 2, None, :, None])  # (N_k, P^2, P, 3)
            p_nodes = zf.shape[-1]
            # Added as (P, 3) slices along k of a k-padded grid whose overhang is
            # folded back (periodic in k).
            starts = jnp.stack([w.rows.reshape(-1), jnp.repeat(w.k_start, w.rows.shape[1])], axis=-1)
            padded = jax.lax.scatter_add(
                padded, starts, values.reshape(-1, p_nodes, 3), _SLICE_SCATTER,
                indices_are_sorted=False, unique_indices=False,
                mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)
        field = padded[:, :n].at[:, : 2 * p_max].add(padded[:, n:])
        return jnp.moveaxis(field, -1, 0).reshape(3, n, n, n)

    def interpolate_w(win: FCMWindows, velocity_field):
        flat = velocity_field.reshape(3, n**3).T
        moments = []
        for w in win.kinds:
            u = flat[w.index]  # (N_k, P^3, 3)
            moments.append(cell_volume * jnp.einsum("ntw,nwc->ntc", w.weights, u))  # (N_k, 4, 3)
        m = jnp.concatenate(moments, axis=0) if len(moments) > 1 else moments[0]
        m = m.astype(jnp.float64)
        if order is not None:
            m = m[order]
        velocity = m[:, 0]
        grad = m[:, 1:]  # (N, d, c) = <d_d u_c>
        rotation = 0.5 * jnp.einsum("ijk,njk->ni", _EPS, grad)
        strain_rate = 0.5 * (grad + jnp.swapaxes(grad, 1, 2))
        return velocity, rotation, strain_rate

    def stokes(force_density, s):
        f_hat = jnp.fft.rfftn(force_density, axes=(1, 2, 3))
        kx = two_pi_over_l * n1
        ky = two_pi_over_l * (n2 - s * n1)
        kz = two_pi_over_l * n3
        kx, ky, kz = (v.astype(wdt) for v in jnp.broadcast_arrays(kx, ky, kz))
        k2 = kx**2 + ky**2 + kz**2
        # double where: k = 0 (and dropped Nyquist modes) never divide.
        k2_safe = jnp.where(keep, k2, 1.0)
        k_dot_f = (kx * f_hat[0] + ky * f_hat[1] + kz * f_hat[2]) / k2_safe
        scale = jnp.where(keep, 1.0 / (eta * k2_safe), 0.0).astype(wdt)
        u_hat = jnp.stack([
            (f_hat[0] - kx * k_dot_f) * scale,
            (f_hat[1] - ky * k_dot_f) * scale,
            (f_hat[2] - kz * k_dot_f) * scale,
        ])
        return jnp.fft.irfftn(u_hat, s=(n, n, n), axes=(1, 2, 3))

    return strain, windows, spread_w, interpolate_w, stokes


def _pcg(matvec, b, precondition, rtol, atol, max_iterations):
    """Preconditioned CG for symmetric positive-definite matvec; (x, iterations).

    Stops when the residual 2-norm |r| <= rtol |b| + atol; b = 0 returns x = 0
    at once."""
    threshold = (rtol * jnp.sqrt(_vdot(b, b)) + atol) ** 2
    x = jnp.zeros_like(b)
    r = b
    z = precondition(r)
    rz = _vdot(r, z)

    def cond(state):
        _, r, _, _, it = state
        return (it < max_iterations) & (_vdot(r, r) > threshold)

    def body(state):
        x, r, d, rz, it = state
        ad = matvec(d)
        alpha = rz / _vdot(d, ad)
        x = x + alpha * d
        r = r - alpha * ad
        z = precondition(r)
        rz_new = _vdot(r, z)
        d = z + (rz_new / rz) * d
        return x, r, d, rz_new, it + 1

    x, r, _, _, it = jax.lax.while_loop(cond, body, (x, r, z, rz, jnp.int32(0)))
    return x, it


# ----------------------------------------------------------------------------
# Public factory
# ----------------------------------------------------------------------------


def fcm_solver(
    box_length: float,
    n_grid: int | None = None,
    *,
    radii_kinds=(1.0,),
    tol: float = 1e-6,
    viscosity: float = 1.0,
    stresslet_tol: float = 1e-6,
    max_iterations: int = 200,
    fold_strain: bool = True,
    window_tol: float | None = None,
    particle_radii=None,
    precision: str = "float64",
) -> FCMSolver:
    """Build the FCM far-field functions for a cubic Lees-Edwards box.

    Args:
      box_length: box side L (length, a1 units inside the simulator).
      n_grid: grid points per side; None: ``grid_for_accuracy(min(radii_kinds),
        box_length, tol)``.
      radii_kinds: the particle radii that will be used (sets the window for the
        largest; radii passed later must not exceed max(radii_kinds), and the
        grid resolves min(radii_kinds)).
      tol: Gaussian accuracy target: the window truncation radius and, when
        n_grid is None, the grid spacing.
      viscosity: eta (eta0 = 1 inside the simulator).
      stresslet_tol: target of FCMInfo.residual for the rigidity iteration.
      max_iterations: cap on conjugate-gradient iterations (static).
      fold_strain: fold the strain offset to [-1/2, 1/2) (keep True; False only
        to test that the oblique grid of s and of s + 1 describe the same flow).
      window_tol: truncation target of the Gaussian windows (None: tol), see
        ``support_half_width``.
      particle_radii: None, or the (N,) radii the solver will be called with
        (concrete): each radius kind then gets a window sized for itself
        rather than for the largest (in a 1:1.4 mixture the small spheres' P^3
        is 0.55x the large ones'); the radii passed later must be these.
      precision: "float64", or "float32": the grid's arithmetic (spreading,
        FFTs, interpolation) in single precision, the particles' forces and
        moments in double (FCMGrid.precision).
    Returns:
      FCMSolver of jitted pure functions.
    Raises:
      ValueError: non-positive sizes, float32 mode, a tolerance outside (0, 1),
        or a Gaussian window of more nodes than the grid has per side.
    """
    if not jax.config.read("jax_enable_x64"):
        raise ValueError("jaxsusp.fcm needs float64: jax.config.update('jax_enable_x64', True)")
    radii_kinds = tuple(float(a) for a in np.atleast_1d(radii_kinds))
    if box_length <= 0 or viscosity <= 0 or min(radii_kinds) <= 0:
        raise ValueError(
            f"box_length, viscosity and radii must be positive, got {box_length}, "
            f"{viscosity}, {radii_kinds}")
    _validate_tolerance(tol)
    _validate_tolerance(stresslet_tol)
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be >= 1, got {max_iterations}")
    a_min, a_max = min(radii_kinds), max(radii_kinds)
    if n_grid is None:
        n_grid = grid_for_accuracy(a_min, box_length, tol)
    if int(n_grid) != n_grid or n_grid < 8:
        raise ValueError(f"n_grid must be an integer >= 8, got {n_grid}")
    n_grid = int(n_grid)
    h = box_length / n_grid
    w_tol = tol if window_tol is None else window_tol
    _validate_tolerance(w_tol)
    half_width = support_half_width(a_max, h, w_tol)
    groups, half_widths = (None,), (half_width,)
    if particle_radii is not None:
        r = np.asarray(particle_radii, dtype=float)
        if r.ndim != 1 or r.size < 1 or np.any(r <= 0) or r.min() < a_min or r.max() > a_max:
            raise ValueError(f"particle_radii must be a 1-D array of positive radii within "
                             f"radii_kinds {radii_kinds}")
        kinds = np.unique(r)
        groups = tuple(tuple(int(i) for i in np.nonzero(r == a)[0]) for a in kinds)
        half_widths = tuple(support_half_width(float(a), h, w_tol) for a in kinds)
    # A window of P <= n nodes holds each node once, at its per-axis minimum
    # image offset (|offset| <= p h < L/2).
    if 2 * half_width + 1 > n_grid:
        raise ValueError(
            f"Gaussian window of {2 * half_width + 1} nodes per side does not fit "
            f"n_grid = {n_grid} (box L = {box_length}): use a larger box or a "
            f"looser tol")
    if precision not in ("float64", "float32"):
        raise ValueError(f"precision = {precision!r} must be 'float64' or 'float32'")
    grid = FCMGrid(float(box_length), n_grid, half_width, float(viscosity),
                   (a_min, a_max), bool(fold_strain), groups, half_widths, precision)
    strain, make_windows, spread_w, interpolate_w, stokes_s = _make_operators(grid)
    eta = grid.viscosity

    def windows(positions, radii, strain_offset):
        return make_windows(positions, radii, strain(strain_offset))

    def spread(positions, radii, forces, torques, stresslets, strain_offset):
        return spread_w(windows(positions, radii, strain_offset), forces, torques, stresslets)

    def stokes(force_density, strain_offset):
        return stokes_s(force_density, strain(strain_offset))

    def interpolate(velocity_field, positions, radii, strain_offset):
        return interpolate_w(windows(positions, radii, strain_offset), velocity_field)

    def round_trip(win, f, t, stress):
        return interpolate_w(win, stokes_s(spread_w(win, f, t, stress), win.strain))

    def apply(positions, radii, forces, torques, stresslets, strain_offset):
        return round_trip(windows(positions, radii, strain_offset), forces, torques, stresslets)

    def strain_left(positions, radii, forces, torques, s, e_inf, stresslets):
        """Averaged strain rate on the particles, ambient included (traceless)."""
        e = round_trip(make_windows(positions, radii, s), forces, torques, stresslets)[2]
        return _traceless_symmetric(e_inf[None] + e)

    def m_ss_operator(positions, radii, s):
        """S -> -E(S), the rigidity block; projected on both sides it is symmetric
        on all of R^(N x 3 x 3) and positive definite on the traceless symmetric part."""
        win = make_windows(positions, radii, s)
        zeros3 = jnp.zeros(radii.shape + (3,), dtype=positions.dtype)

        def m_ss(stress):
            stress = _traceless_symmetric(stress)
            return -_traceless_symmetric(round_trip(win, zeros3, zeros3, stress)[2])

        return m_ss

    def precondition_for(radii):
        # Isolated-sphere inverse (20/3) pi eta a^3: exact for a dilute phase.
        einstein = (20.0 / 3.0) * math.pi * eta * radii**3
        return lambda r: einstein[:, None, None] * r

    @jax.custom_jvp
    def rigid_stresslets(positions, radii, forces, torques, s, e_inf, guess):
        """Stresslets with zero averaged strain rate on every particle; (S, iterations).

        Primal: conjugate gradients from the guess, stopped on the strain rate
        left, |E| <= stresslet_tol * scale / 2 (absolute, so a good warm start
        costs no iteration; the 1/2 covers the drift of the recurrence residual
        from the true one). Derivatives: implicit function theorem (rule below)."""
        r0 = strain_left(positions, radii, forces, torques, s, e_inf, guess)
        # Natural strain-rate scale: the ambient strain and the surface strain
        # rates F/(6 pi eta a^2), T/(8 pi eta a^3) of each particle (|r0| for a
        # guess with no forcing at all). A right-hand side that vanishes by
        # symmetry (one sphere in a cubic box) is then not chased into rounding.
        scale = _strain_scale(radii, forces, torques, e_inf, 0.0, eta)
        scale = jnp.where(scale > 0, scale, jnp.sqrt(_vdot(r0, r0)))
        correction, iterations = _pcg(m_ss_operator(positions, radii, s), r0,
                                      precondition_for(radii), 0.0,
                                      0.5 * stresslet_tol * scale, max_iterations)
        return guess + correction, iterations

    @rigid_stresslets.defjvp
    def _rigid_stresslets_jvp(primals, tangents):
        positions, radii, forces, torques, s, e_inf, guess = primals
        stresslets, iterations = rigid_stresslets(*primals)
        # E_left(S(theta), theta) = 0  =>  M_SS dS = d_theta E_left (at fixed S);
        # the converged S does not depend on the guess (its tangent is dropped).
        _, e_dot = jax.jvp(lambda *theta: strain_left(*theta, stresslets),
                           primals[:6], tangents[:6])
        precondition = precondition_for(radii)

        def solve(matvec, b):
            # Relative stop keeps the tangent linear in the input tangent;
            # projecting b makes this the pseudo-inverse (cotangents in reverse
            # mode may carry antisymmetric or trace parts, the null space).
            b = _traceless_symmetric(b)
            return _pcg(matvec, b, precondition, stresslet_tol, 0.0, max_iterations)[0]

        stresslets_dot = jax.lax.custom_linear_solve(
            m_ss_operator(positions, radii, s), e_dot, solve, symmetric=True)
        return (stresslets, iterations), (stresslets_dot, np.zeros((), jax.dtypes.float0))

    def mobility(positions, radii, forces, torques, strain_offset,
                 velocity_gradient=None, stresslet_guess=None):
        s = strain(strain_offset)
        if torques is None:
            torques = jnp.zeros_like(forces)
        if velocity_gradient is None:
            velocity_gradient = jnp.zeros((3, 3), dtype=forces.dtype)
        e_inf = _traceless_symmetric(velocity_gradient)
        omega_inf = 0.5 * jnp.einsum("ijk,kj->i", _EPS, velocity_gradient)
        guess = (jnp.zeros((forces.shape[0], 3, 3), dtype=forces.dtype)
                 if stresslet_guess is None else _traceless_symmetric(stresslet_guess))
        stresslets, iterations = rigid_stresslets(positions, radii, forces, torques, s,
                                                  e_inf, guess)
        u, omega, e_final = round_trip(make_windows(positions, radii, s), forces, torques, stresslets)
        left = jax.lax.stop_gradient(_traceless_symmetric(e_inf[None] + e_final))
        scale = jax.lax.stop_gradient(_strain_scale(radii, forces, torques, e_inf, 0.0, eta))
        safe_scale = jnp.where(scale > 0, scale, 1.0)
        residual = jnp.where(scale > 0, jnp.sqrt(_vdot(left, left)) / safe_scale, 0.0)
        info = FCMInfo(iterations=iterations,
                       residual=residual,
                       converged=iterations < max_iterations,
                       fft_round_trips=iterations + 2)
        velocity = u + positions @ velocity_gradient.T
        angular_velocity = omega + omega_inf[None]
        return FCMResult(velocity, angular_velocity, stresslets, info)

    return FCMSolver(
        spread=jax.jit(spread),
        stokes=jax.jit(stokes),
        interpolate=jax.jit(interpolate),
        apply=jax.jit(apply),
        mobility=jax.jit(mobility),
        windows=jax.jit(windows),
        apply_windows=jax.jit(round_trip),
        grid=grid,
    )


def periodic_self_mobility(a: float, box_length: float, n_grid: int, *,
                           tol: float = 1e-6, viscosity: float = 1.0):
    """Self mobilities of one FCM sphere in a periodic cube, over their Stokes values.

    Returns (mu_t 6 pi eta a, mu_r 8 pi eta a^3) (dimensionless), the diagonal
    of the 3x3 blocks averaged over the three axes. For a Gaussian monopole the
    periodic lattice gives exactly (to exp(-L^2 / 4 sigma^2))
    mu_t 6 pi eta a = 1 - 2.837297 a/L + 4 (a/L)^3 and
    mu_r 8 pi eta a^3 = 1 - (4 pi / 3) (a/L)^3 (see tests/test_fcm.py);
    the distance to those is the grid (and window, set by tol) error.
    """
    solver = fcm_solver(box_length, n_grid, radii_kinds=(a,), tol=tol,
                        viscosity=viscosity, stresslet_tol=1e-10)
    # An off-node centre, so the value is not flattered by grid symmetry.
    position = jnp.full((1, 3), 0.5 * box_length) + jnp.array([[0.31, 0.17, 0.23]]) * solver.grid.h
    radii = jnp.array([a])
    eye = jnp.eye(3)[:, None, :]
    zero = jnp.zeros((1, 3))
    mu_t = sum(solver.mobility(position, radii, eye[i], zero, 0.0).velocity[0, i]
               for i in range(3)) / 3.0
    mu_r = sum(solver.mobility(position, radii, zero, eye[i], 0.0).angular_velocity[0, i]
               for i in range(3)) / 3.0
    return (float(mu_t * 6.0 * math.pi * viscosity * a),
            float(mu_r * 8.0 * math.pi * viscosity * a**3))


def stresslet_stress(stresslets, box_volume):
    """Particle-phase stress (1/V) sum_i S_i (3, 3), stress units (Batchelor 1970).

    The bulk stress is 2 eta E_inf + this (plus contact stresslets elsewhere)."""
    return jnp.sum(stresslets, axis=0) / box_volume
