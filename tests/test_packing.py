"""Tests of jaxsusp.packing: overlap-free random packings with exact phi, and the validator."""
import time

import numpy as np
import pytest

from jaxsusp.packing import minimum_gap, random_packing, validate_configuration
from jaxsusp.scene import PHI_MAX, Scene


def scene(phi, n, **kw):
    return Scene(phi=phi, n_particles=n, mu=("constant", 1.0), reduced_shear_rate=1.0, **kw)


def brute_force_min_gap(x, a, length):
    d = x[None, :, :] - x[:, None, :]
    d -= length * np.rint(d / length)
    gap = np.sqrt(np.sum(d * d, -1)) - a[:, None] - a[None, :]
    np.fill_diagonal(gap, np.inf)
    return gap.min()


@pytest.mark.parametrize("phi, n, budget_s", [(0.5, 300, 5.0), (0.56, 200, 5.0), (PHI_MAX, 200, 5.0)])
def test_packing_is_overlap_free_with_exact_phi(phi, n, budget_s):
    s = scene(phi, n)
    t0 = time.perf_counter()
    x, a = random_packing(s)
    elapsed = time.perf_counter() - t0
    assert elapsed < budget_s
    assert x.shape == (n, 3) and x.dtype == np.float64
    assert np.all(x >= 0.0) and np.all(x < s.box_length)
    np.testing.assert_array_equal(a, s.radii())
    # phi exact: the radii are never shrunk, the box is the scene's.
    assert np.sum(4.0 / 3.0 * np.pi * a**3) / s.box_length**3 == pytest.approx(phi, rel=1e-13)
    # No asperity contact at t = 0: every surface gap >= the default margin 2 hr > hr.
    gap = brute_force_min_gap(x, a, s.box_length)
    assert gap >= 2.0 * s.hr
    assert minimum_gap(x, a, s.box_length) == pytest.approx(gap, rel=1e-12)


def test_large_packing_is_fast_and_homogeneous():
    s = scene(0.5, 3000)
    t0 = time.perf_counter()
    x, a = random_packing(s, seed=3)
    assert time.perf_counter() - t0 < 30.0
    assert validate_configuration(x, a, s.box_length, min_gap=2.0 * s.hr) >= 2.0 * s.hr
    # Homogeneous and well mixed: each of the 8 octants holds 1/8 of the solid volume
    # and of the small spheres. Dense packings fluctuate less than Poisson
    # (sqrt(375) ~ 5% per octant), so 15% is a loose bound.
    octant = (x // (0.5 * s.box_length)).astype(int) @ np.array([4, 2, 1])
    volume = np.bincount(octant, a**3, 8)
    np.testing.assert_allclose(volume / volume.mean(), 1.0, atol=0.15)
    small = np.bincount(octant, a == 1.0, 8)
    np.testing.assert_allclose(small / small.mean(), 1.0, atol=0.15)


def test_deterministic_from_seed():
    s = scene(0.45, 120, seed=7)
    x1, _ = random_packing(s)
    x2, _ = random_packing(s, seed=7)
    x3, _ = random_packing(s, seed=8)
    np.testing.assert_array_equal(x1, x2)
    assert not np.allclose(x1, x3)


def test_custom_min_gap_is_honoured():
    s = scene(0.5, 150)
    x, a = random_packing(s, min_gap=0.05)
    assert brute_force_min_gap(x, a, s.box_length) >= 0.05


def test_refuses_unreachable_density_and_reports_non_convergence():
    s = scene(PHI_MAX, 200)
    with pytest.raises(ValueError, match="padded volume fraction"):
        random_packing(s, min_gap=0.1)
    with pytest.raises(RuntimeError, match="no overlap-free state"):
        random_packing(s, max_steps=3)
    with pytest.raises(ValueError, match="min_gap"):
        random_packing(s, min_gap=-1.0)


def test_validate_finds_overlap_across_the_periodic_boundary():
    length = 10.0
    x = np.array([[0.2, 5.0, 5.0], [9.5, 5.0, 5.0], [5.0, 1.0, 5.0], [5.0, 4.5, 5.0]])
    a = np.array([1.0, 1.0, 1.0, 1.4])
    # Pair (0, 1) is 0.7 apart through the boundary: gap 0.7 - 2 = -1.3.
    with pytest.raises(ValueError, match=r"\(0, 1\): gap -1\.3, overlap 1\.3"):
        validate_configuration(x, a, length)
    # Pair (2, 3): distance 3.5, gap 1.1: fine at min_gap 1, flagged at min_gap 1.2.
    ok = np.delete(x, 1, 0), np.delete(a, 1)
    assert validate_configuration(*ok, length, min_gap=1.0) == pytest.approx(1.1, rel=1e-12)
    with pytest.raises(ValueError, match=r"\(1, 2\): gap 1\.1, overlap 0\.1"):
        validate_configuration(*ok, length, min_gap=1.2)


def test_validate_rejects_bad_input():
    x = np.zeros((3, 3))
    with pytest.raises(ValueError, match="shape"):
        validate_configuration(x[:, :2], np.ones(3), 10.0)
    with pytest.raises(ValueError, match="radii"):
        validate_configuration(x, np.ones(2), 10.0)
    with pytest.raises(ValueError, match="radii"):
        validate_configuration(x, np.array([1.0, 0.0, 1.0]), 10.0)
    with pytest.raises(ValueError, match="NaN"):
        validate_configuration(np.full((3, 3), np.nan), np.ones(3), 10.0)
    with pytest.raises(ValueError, match="minimum image"):
        validate_configuration(x, np.ones(3), 3.0)
