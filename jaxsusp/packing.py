"""Random overlap-free bidisperse packings for the initial state (paper section 2.1).

Random sequential addition stalls above phi ~ 0.35, so :func:`random_packing`
uses a soft-sphere quench instead: N centres are drawn uniformly in the cubic
periodic box [0, L)^3 with the exact radii of the scene, and the harmonic
overlap energy

    E = sum_{pairs} (1/2) max(0, r_i + r_j - |x_ij|)^2,   r_i = a_i + pad/2,

is minimised by FIRE (Bitzek et al., PRL 97, 170201, 2006, with the
half-step correction of Guenole et al., Comput. Mater. Sci. 175, 109584, 2020)
until every pair satisfies the required surface gap. Below the jamming
fraction of the padded spheres (~0.64 for a fast quench of the 1:1.4 mixture)
the minimum of E is zero, so the quench ends at an unjammed, overlap-free
state. The radii are never shrunk, so phi is exactly the scene's.

Guarantees: minimum surface gap s_ij = |x_ij| - a_i - a_j >= ``min_gap``
(default 2 hr, so that no asperity contact, s < hr, exists at t = 0); pads are
pad = min_gap + slack with slack = min_gap/2 + 1e-3 a1, and the quench stops
when every padded overlap is below slack/2. Documented maximum: phi = 0.60
(:data:`jaxsusp.scene.PHI_MAX`) with the default gap; measured, it converges
up to phi ~ 0.62 (N = 200 and 3000; padded fraction 0.633) and jams at 0.63, so
a padded volume fraction above :data:`PHI_PADDED_MAX` is refused up front.

Measured cost (2-core CPU): N = 300 at phi = 0.5 in ~0.05 s, N = 3000 at 0.5
in ~0.4 s, N = 200 at 0.6 in ~0.05 s, N = 3000 at 0.6 in ~0.9 s: a few hundred
FIRE steps.

This is one-off host-side preprocessing, not part of any differentiated path,
so it is written in NumPy with a SciPy periodic k-d tree for the pair search
(no per-N jit compile, no jax-md import). The result is deterministic for a
given seed. Like any quench, the state has an excess of near neighbours at
gaps close to ``min_gap``; it is forgotten after a few strain units of shear.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "PHI_PADDED_MAX",
    "random_packing",
    "validate_configuration",
    "minimum_gap",
]

#: Largest volume fraction of the *padded* spheres the quench is attempted at: above
#: ~0.64 (jamming of a fast quench) no overlap-free state is reachable this way.
PHI_PADDED_MAX = 0.635

# FIRE parameters (Bitzek et al. 2006, their recommended values); unit mass and
# stiffness, so the contact period is ~2 pi / sqrt(z) ~ 2 in these units.
_DT_START = 0.05
_DT_MAX = 0.5
_N_MIN = 5
_F_INC = 1.1
_F_DEC = 0.5
_ALPHA_START = 0.1
_F_ALPHA = 0.99
_MAX_MOVE = 0.1  # a1 per step: keeps the first, violently overlapping steps tame
_SKIN = 0.5  # a1, pair-list skin; rebuilt when any particle moved by skin/2


def random_packing(scene, seed=None, *, min_gap=None, max_steps=100_000):
    """Random overlap-free packing of the scene's bidisperse spheres.

    Args:
      scene: a :class:`jaxsusp.scene.Scene` (phi, counts, radii, box_length, hr, seed).
      seed: integer seed; None uses ``scene.seed``. Same seed -> same packing.
      min_gap: required minimum surface gap (a1); None = 2 * scene.hr.
      max_steps: FIRE step limit (a few hundred are used below phi = 0.6).
    Returns:
      positions: (N, 3) float64 in [0, L)^3 (a1, Cartesian, unsheared box).
      radii: (N,) float64, ``scene.radii()`` (small first).
    Raises:
      ValueError: min_gap < 0, or the padded volume fraction is above PHI_PADDED_MAX.
      RuntimeError: the quench did not converge within max_steps.
    """
    seed = scene.seed if seed is None else seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"random_packing: seed must be a non-negative integer, got {seed!r}")
    min_gap = 2.0 * scene.hr if min_gap is None else float(min_gap)
    if not (math.isfinite(min_gap) and min_gap >= 0.0):
        raise ValueError(f"random_packing: min_gap = {min_gap} must be finite and >= 0")
    radii = np.asarray(scene.radii(), dtype=np.float64)
    length = float(scene.box_length)
    n = radii.shape[0]

    slack = 0.5 * min_gap + 1e-3
    padded = radii + 0.5 * (min_gap + slack)
    phi_padded = float(np.sum(4.0 / 3.0 * np.pi * padded**3)) / length**3
    if phi_padded > PHI_PADDED_MAX:
        raise ValueError(
            f"random_packing: phi = {scene.phi} with min_gap = {min_gap} a1 means a padded volume "
            f"fraction {phi_padded:.4f} > {PHI_PADDED_MAX} (jamming of a quench): no overlap-free "
            "state is reachable; lower phi or min_gap")

    rng = np.random.default_rng(seed)
    x = rng.uniform(0.0, length, size=(n, 3))
    v = np.zeros_like(x)
    dt, alpha, n_positive = _DT_START, _ALPHA_START, 0
    cutoff = 2.0 * padded.max() + _SKIN
    i, j = _pairs(x, length, cutoff)
    x_ref = x.copy()
    converged = False
    for _ in range(max_steps):
        if np.max(np.abs(x - x_ref)) > 0.5 * _SKIN:
            i, j = _pairs(x, length, cutoff)
            x_ref = x.copy()
        force, max_overlap = _overlap_forces(x, padded, i, j, length)
        if max_overlap <= 0.5 * slack:
            converged = True
            break
        power = float(np.sum(force * v))
        if power >= 0.0:  # downhill (or at rest, as at the first step)
            v_norm = math.sqrt(float(np.sum(v * v)))
            f_norm = math.sqrt(float(np.sum(force * force)))
            if f_norm > 0.0:
                v = (1.0 - alpha) * v + alpha * (v_norm / f_norm) * force
            n_positive += 1
            if n_positive > _N_MIN:
                dt = min(dt * _F_INC, _DT_MAX)
                alpha *= _F_ALPHA
        else:
            # Uphill: step back half a step, stop and restart slower (Guenole et al. 2020).
            x = x - 0.5 * dt * v
            v = np.zeros_like(v)
            dt *= _F_DEC
            alpha, n_positive = _ALPHA_START, 0
        v = v + dt * force
        dx = dt * v
        largest = np.max(np.abs(dx))
        if largest > _MAX_MOVE:
            dx *= _MAX_MOVE / largest
        x = x + dx
    if not converged:
        raise RuntimeError(
            f"random_packing: no overlap-free state after {max_steps} FIRE steps at phi = "
            f"{scene.phi} (padded {phi_padded:.4f}, largest overlap {max_overlap:.3g} a1)")
    positions = _wrap(x, length)
    validate_configuration(positions, radii, length, min_gap=min_gap)
    return positions, radii


def minimum_gap(positions, radii, box_length) -> float:
    """Smallest surface gap |x_ij| - a_i - a_j over all pairs (periodic cubic box), a1.

    Pairs farther apart than 2 max(a) + 1 a1 are not examined; if none is closer,
    returns +inf.
    """
    positions, radii, box_length = _check_arrays(positions, radii, box_length, 1.0)
    i, j = _pairs(positions, box_length, 2.0 * radii.max() + 1.0)
    if i.size == 0:
        return math.inf
    return float(np.min(_gaps(positions, radii, i, j, box_length)))


def validate_configuration(positions, radii, box_length, min_gap=0.0):
    """Check a configuration in the periodic cubic box [0, L)^3; raise if pairs overlap.

    Args:
      positions: (N, 3) Cartesian centres (a1); wrapped into the box for the check.
      radii: (N,) radii > 0 (a1).
      box_length: L > 0 (a1), larger than 2 (2 max(a) + min_gap) (minimum image).
      min_gap: required surface gap (a1); pairs with |x_ij| - a_i - a_j < min_gap fail.
    Returns:
      The smallest gap found among pairs closer than 2 max(a) + min_gap (inf if none).
    Raises:
      ValueError: bad shapes or values, or overlapping pairs (indices and overlap
        min_gap - gap listed, worst first, at most 10 shown).
    """
    min_gap = float(min_gap)
    if not (math.isfinite(min_gap) and min_gap >= 0.0):
        raise ValueError(f"validate_configuration: min_gap = {min_gap} must be finite and >= 0")
    positions, radii, box_length = _check_arrays(positions, radii, box_length, min_gap)
    i, j = _pairs(positions, box_length, 2.0 * radii.max() + min_gap)
    if i.size == 0:
        return math.inf
    gaps = _gaps(positions, radii, i, j, box_length)
    bad = np.flatnonzero(gaps < min_gap)
    if bad.size:
        order = bad[np.argsort(gaps[bad])]
        shown = ", ".join(f"({i[k]}, {j[k]}): gap {gaps[k]:.6g}, overlap {min_gap - gaps[k]:.6g}"
                          for k in order[:10])
        more = f" and {bad.size - 10} more" if bad.size > 10 else ""
        raise ValueError(
            f"validate_configuration: {bad.size} pair(s) closer than min_gap = {min_gap} a1 "
            f"(pair (i, j): surface gap, overlap = min_gap - gap): {shown}{more}")
    return float(np.min(gaps))


# ---------------------------------------------------------------- helpers
def _check_arrays(positions, radii, box_length, min_gap):
    positions = np.asarray(positions, dtype=np.float64)
    radii = np.asarray(radii, dtype=np.float64)
    box_length = float(box_length)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise ValueError(f"positions must have shape (N, 3), got {positions.shape}")
    if radii.shape != (positions.shape[0],):
        raise ValueError(f"radii must have shape ({positions.shape[0]},), got {radii.shape}")
    if positions.shape[0] < 1:
        raise ValueError("empty configuration")
    if not np.all(np.isfinite(positions)):
        raise ValueError("positions contain NaN or inf")
    if not (np.all(np.isfinite(radii)) and np.all(radii > 0.0)):
        bad = np.flatnonzero(~(np.isfinite(radii) & (radii > 0.0)))
        raise ValueError(f"radii must be finite and > 0; bad indices {bad[:10].tolist()}")
    if not (math.isfinite(box_length) and box_length > 0.0):
        raise ValueError(f"box_length = {box_length} must be finite and > 0")
    reach = 2.0 * radii.max() + min_gap
    if not box_length > 2.0 * reach:
        raise ValueError(f"box_length = {box_length} is too small for the minimum image "
                         f"convention: it must exceed 2 (2 max(a) + min_gap) = {2 * reach}")
    return _wrap(positions, box_length), radii, box_length


def _wrap(x, length):
    x = np.mod(x, length)
    # np.mod can round a tiny negative up to exactly L.
    return np.where(x >= length, 0.0, x)


def _pairs(x, length, cutoff):
    """All pairs i < j with minimum-image distance < cutoff, lexicographically sorted."""
    tree = cKDTree(_wrap(x, length), boxsize=length)
    pairs = tree.query_pairs(cutoff, output_type="ndarray")
    if pairs.size == 0:
        return np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    pairs = np.sort(pairs, axis=1)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]  # deterministic order
    return pairs[:, 0], pairs[:, 1]


def _separations(x, i, j, length):
    d = x[j] - x[i]
    d -= length * np.rint(d / length)
    return d, np.sqrt(np.sum(d * d, axis=1))


def _gaps(x, radii, i, j, length):
    _, dist = _separations(x, i, j, length)
    return dist - radii[i] - radii[j]


def _overlap_forces(x, padded, i, j, length):
    """Harmonic overlap forces -dE/dx, (N, 3), and the largest overlap (a1)."""
    n = x.shape[0]
    d, dist = _separations(x, i, j, length)
    overlap = padded[i] + padded[j] - dist
    max_overlap = float(np.max(overlap)) if overlap.size else -math.inf
    # Coincident centres (probability zero) get a zero force this step.
    pushing = (overlap > 0.0) & (dist > 0.0)
    scale = np.where(pushing, overlap, 0.0) / np.where(pushing, dist, 1.0)
    f_pair = scale[:, None] * d  # force on j, along i -> j
    force = np.empty_like(x)
    for c in range(3):
        force[:, c] = np.bincount(j, f_pair[:, c], n) - np.bincount(i, f_pair[:, c], n)
    return force, max_overlap
