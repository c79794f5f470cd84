"""Lees-Edwards box and neighbour lists: pairs against brute force at every tilt,
folding, forced rebuilds on tilt, and pair-keyed data carried across rebuilds."""
import itertools

import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp import neighbours as nb


def _brute_pairs(u, radii, L, s, cutoff):
    """All pairs (i<j) with a minimum-image centre distance < cutoff, over 27 images."""
    x = np.asarray(nb.to_cartesian(jnp.asarray(u), L, s))
    B = np.asarray(nb.box_matrix(L, s))
    shifts = np.array([B @ np.array(c, float) for c in itertools.product((-1, 0, 1), repeat=3)])
    d = x[None, :, None, :] - x[:, None, None, :] + shifts[None, None, :, :]
    dmin = np.sqrt((d**2).sum(-1)).min(-1)
    i, j = np.nonzero(np.triu(dmin < cutoff, k=1))
    return {(int(a), int(b)) for a, b in zip(i, j)}


def _listed(u, radii, L, s, idx, cutoff):
    g = nb.pair_geometry(jnp.asarray(u), jnp.asarray(radii), idx, L, s, jnp.inf)
    keep = np.asarray((g.i != g.j) & (g.dist < cutoff))
    return {(int(a), int(b)) for a, b, k in zip(np.asarray(g.i), np.asarray(g.j), keep) if k}


@pytest.fixture(scope="module", params=[(120, 9.0), (250, 14.0)], ids=["N120", "N250-cells"])
def config(request):
    """N = 250 in L = 14 uses jax-md's cell list and is where its Sparse formats
    scramble pairs under x64 (see neighbours.py)."""
    rng = np.random.default_rng(3)
    n, L = request.param
    u = rng.random((n, 3))
    radii = np.ones(n)
    return u, radii, L


@pytest.mark.parametrize("s", [0.0, 0.31, -0.5, 0.4999])
def test_pairs_match_brute_force_at_every_tilt(config, s):
    u, radii, L = config
    cutoff = 2.6
    fns = nb.neighbour_fns(L, cutoff, skin=0.3)
    nbrs = fns.allocate(jnp.asarray(u), s)
    assert not nb.list_errors(nbrs)["overflow"]
    assert not nb.list_errors(nbrs)["cell_size_too_small"]
    assert _listed(u, radii, L, s, nb.pairs(nbrs), cutoff) == _brute_pairs(u, radii, L, s, cutoff)


def test_minimum_image_distance_is_minimal(config):
    u, radii, L = config
    s = 0.45
    fns = nb.neighbour_fns(L, 2.6, skin=0.3)
    nbrs = fns.allocate(jnp.asarray(u), s)
    g = nb.pair_geometry(jnp.asarray(u), jnp.asarray(radii), nb.pairs(nbrs), L, s, jnp.inf)
    x = np.asarray(nb.to_cartesian(jnp.asarray(u), L, s))
    B = np.asarray(nb.box_matrix(L, s))
    real = np.asarray(g.i != g.j)
    for p in np.nonzero(real)[0][:50]:
        i, j = int(g.i[p]), int(g.j[p])
        best = min(np.linalg.norm(x[j] - x[i] + B @ np.array(c, float)) for c in itertools.product((-1, 0, 1), repeat=3))
        assert abs(float(g.dist[p]) - best) < 1e-12


def test_folding_preserves_cartesian_lattice(config):
    u, _, L = config
    for offset in (0.5, 0.73, -0.61, 2.2):
        s, uf = nb.fold_strain(jnp.asarray(offset), jnp.asarray(u))
        assert -0.5 <= float(s) < 0.5
        x0 = np.asarray(nb.to_cartesian(jnp.asarray(u), L, offset))
        x1 = np.asarray(nb.to_cartesian(uf, L, s))
        # Same points modulo the lattice vectors (L, 0, 0), (sL, L, 0), (0, 0, L).
        d = x1 - x0
        d[:, 0] -= L * np.round(d[:, 0] / L)
        assert np.max(np.abs(d)) < 1e-9


def test_rebuild_forced_by_tilt(config):
    """jax-md rebuilds on fractional motion only; a tilt change alone must rebuild too."""
    u, radii, L = config
    cutoff = 2.6
    fns = nb.neighbour_fns(L, cutoff, skin=0.3)
    uj = jnp.asarray(u)
    nbrs = fns.allocate(uj, 0.0)
    # Particles move a little (well inside the skin): no rebuild without tilt.
    u2 = jnp.mod(uj + 1e-4, 1.0)
    same = fns.update(u2, 0.01, nbrs, 0.01)
    assert np.array_equal(np.asarray(same.reference_position), np.asarray(uj))
    # The same small motion with a larger tilt change: a forced rebuild at u2,
    # and the pairs are right at the new tilt.
    new = fns.update(u2, 0.2, nbrs, 0.2)
    assert np.array_equal(np.asarray(new.reference_position), np.asarray(u2))
    assert _listed(np.asarray(u2), radii, L, 0.2, nb.pairs(new), cutoff) == _brute_pairs(np.asarray(u2), radii, L, 0.2, cutoff)


def test_remap_pair_data_follows_the_pair():
    n = 5
    old = jnp.array([[0, 1, 2, n, n], [1, 3, 4, n, n]])
    new = jnp.array([[2, 0, 0, n, n, n], [4, 1, 4, n, n, n]])
    data = jnp.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [9.0, 9, 9], [9.0, 9, 9]])
    out = np.asarray(nb.remap_pair_data(old, new, data, n))
    assert out[0, 0] == 3.0  # pair (2, 4)
    assert out[1, 0] == 1.0  # pair (0, 1)
    assert np.all(out[2] == 0)  # (0, 4) is new
    assert np.all(out[3:] == 0)  # padding
