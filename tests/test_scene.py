"""Tests of jaxsusp.scene: paper defaults, exact phi, units, validation, TOML round trip."""
import dataclasses
import functools
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsusp.scene import DEFAULT_STEP_TOL, PHI_MAX, Scene

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def make(**kw):
    base = dict(phi=0.45, n_particles=300, mu=("constant", 1.0), reduced_shear_rate=1.0)
    base.update(kw)
    return Scene(**base)


def solid_fraction(scene):
    a = scene.radii()
    return np.sum(4.0 / 3.0 * np.pi * a**3) / scene.box_length**3


def test_defaults_are_the_papers_table_2():
    # Lobry et al. 2019, section 2.1 and Table 2: a2 = 1.4 a1, equal volume fractions,
    # hr/a1 = 5e-3, delta_c/hr = 5e-2, nu = 0.4; lubrication + contact + friction on.
    s = make()
    assert (s.size_ratio, s.small_fraction, s.hr, s.delta_c_over_hr, s.nu) == (1.4, 0.5, 5e-3, 5e-2, 0.4)
    assert s.lubrication and s.contact and s.friction
    assert s.delta_c == pytest.approx(2.5e-4, rel=1e-14)


@pytest.mark.parametrize("phi", [0.05, 0.3, 0.4, 0.45, 0.5, 0.56, PHI_MAX])
@pytest.mark.parametrize("n", [40, 57, 300, 3001])
def test_phi_exact_given_n(phi, n):
    s = make(phi=phi, n_particles=n)
    assert s.n_particles == n == s.n_small + s.n_large
    assert solid_fraction(s) == pytest.approx(phi, rel=1e-13)


@pytest.mark.parametrize("phi", [0.3, 0.45, 0.5])
@pytest.mark.parametrize("length", [9.0, 16.0, 25.0])
def test_phi_exact_given_box_and_adjustment_small(phi, length):
    s = make(phi=phi, n_particles=None, box_length=length)
    assert solid_fraction(s) == pytest.approx(phi, rel=1e-13)
    # Rounding each count by <= 1/2 changes the solid volume by <= (v1 + v2)/2.
    v_solid = phi * length**3
    bound = 0.5 * 4.0 / 3.0 * np.pi * (1.0 + 1.4**3) / v_solid / 3.0
    assert abs(s.box_length / length - 1.0) <= bound + 1e-14
    assert s.sized_by == "box_length"


def test_paper_box_holds_about_300_particles():
    # Section 2.1: L = 16 a1 "corresponding to approximately 300 particles for phi = 0.5".
    s = make(phi=0.5, n_particles=None, box_length=16.0)
    assert 280 <= s.n_particles <= 340
    assert s.box_length == pytest.approx(16.0, rel=3e-3)


@pytest.mark.parametrize("n", [50, 300, 3000])
def test_equal_volume_fractions_up_to_one_particle(n):
    s = make(n_particles=n)
    v1, v2 = 4.0 / 3.0 * np.pi, 4.0 / 3.0 * np.pi * 1.4**3
    total = s.n_small * v1 + s.n_large * v2
    # Moving one particle between species changes the small fraction by <= v2/total.
    assert abs(s.actual_small_fraction - 0.5) <= v2 / total
    # Number ratio of equal volume fractions: n_small / n_large = (a2/a1)^3 = 2.744.
    assert s.n_small / s.n_large == pytest.approx(1.4**3, rel=4.0 / s.n_large)


def test_monodisperse_limits():
    assert make(small_fraction=1.0).n_large == 0
    assert make(small_fraction=0.0).n_small == 0
    s = make(size_ratio=1.0)
    np.testing.assert_array_equal(s.radii(), np.ones(300))


def test_radii_small_first():
    s = make(n_particles=100)
    r = s.radii()
    assert r.shape == (100,) and r.dtype == np.float64
    np.testing.assert_array_equal(r[: s.n_small], 1.0)
    np.testing.assert_array_equal(r[s.n_small :], 1.4)


def test_units_rate_control():
    # Eq. 2.12 with a1 = eta0 = gammadot = 1: Gamma = 6 pi / Lc.
    for gamma in (3e-3, 0.1, 1.0, 3e2):
        s = make(reduced_shear_rate=gamma)
        assert 6.0 * math.pi / s.lc == pytest.approx(gamma, rel=1e-14)
        assert s.sigma_c == pytest.approx(1.0 / gamma, rel=1e-14)  # eq. 3.5
        assert s.target_stress is None


def test_units_stress_control():
    # Time unit with Lc = 6 pi: Sigma_c = 1 and Sigma_12 = eta_S Gamma (eq. 3.3).
    s = make(control="stress", reduced_shear_rate=None, reduced_stress=0.7)
    assert s.lc == pytest.approx(6.0 * math.pi, rel=1e-15)
    assert s.sigma_c == pytest.approx(1.0, rel=1e-15)
    assert s.target_stress == pytest.approx(0.7, rel=1e-15)


def test_friction_law_constant_and_brizmer():
    s = make(mu=("constant", 0.5))
    law = s.friction_law()
    np.testing.assert_allclose(np.asarray(law.mu(jnp.array([0.1, 10.0]), s.lc)), 0.5)
    # Brizmer law reference points (eq. 2.11 evaluated; docs/physics.md, "Friction laws"):
    # P/Lc = 1 -> 1.024, P/Lc = 1000 -> 0.2713.
    b = make(mu=("brizmer",))
    assert b.mu == ("brizmer", 0.27, 0.35)
    law = b.friction_law()
    mu = np.asarray(law.mu(jnp.array([1.0, 1000.0]) * b.lc, b.lc))
    np.testing.assert_allclose(mu, [1.024, 0.2713], atol=6e-4)


def test_mu_shorthand_number_is_constant_law():
    assert make(mu=2).mu == ("constant", 2.0)
    assert make(mu=float("inf")).mu == ("constant", math.inf)


def test_hashable_frozen_and_static_under_jit():
    s = make()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.phi = 0.5
    assert hash(s) == hash(make()) and s == make()
    traces = []

    @functools.partial(jax.jit, static_argnums=0)
    def f(scene, x):
        traces.append(1)
        y = x * scene.lc
        return y + 1.0 if scene.friction else y  # trace-time branch on a static flag

    x = jnp.ones(3)
    f(s, x)
    f(make(), x)  # equal scene, distinct object: no retrace
    assert len(traces) == 1
    np.testing.assert_allclose(f(s.replace(friction=False, mu=None), x), 6 * np.pi)
    assert len(traces) == 2


@pytest.mark.parametrize("changes, field", [
    (dict(phi=0.0), "phi"),
    (dict(phi=-0.1), "phi"),
    (dict(phi=0.64), "random close packing"),
    (dict(phi=PHI_MAX + 0.01), "random close packing"),
    (dict(phi=float("nan")), "phi"),
    (dict(n_particles=1), "n_particles"),
    (dict(n_particles=300.5), "n_particles"),
    (dict(n_particles=None), "exactly one"),
    (dict(box_length=16.0), "exactly one"),
    (dict(size_ratio=0.0), "size_ratio"),
    (dict(size_ratio=-1.4), "size_ratio"),
    (dict(size_ratio=0.8), "size_ratio"),
    (dict(small_fraction=1.5), "small_fraction"),
    (dict(hr=0.0), "hr"),
    (dict(hr=-5e-3), "hr"),
    (dict(hr=float("inf")), "hr"),
    (dict(delta_c_over_hr=0.0), "delta_c_over_hr"),
    (dict(delta_c_over_hr=0.8), "delta_c_over_hr"),
    (dict(nu=0.5), "nu"),
    (dict(mu=("coulomb", 1.0)), "unknown friction law"),
    (dict(mu=("constant",)), "mu missing"),
    (dict(mu=("constant", -1.0)), "mu"),
    (dict(mu=("constant", float("nan"))), "NaN"),
    (dict(mu=("brizmer", 0.27, 1.5)), "exponent"),
    (dict(mu=None), "mu"),
    (dict(control="strain"), "control"),
    (dict(reduced_shear_rate=None), "reduced_shear_rate"),
    (dict(reduced_shear_rate=0.0), "reduced_shear_rate"),
    (dict(reduced_stress=1.0), "reduced_stress"),
    (dict(control="stress"), "reduced"),
    (dict(contact=False), "contact"),
    (dict(lubrication=1), "lubrication"),
    (dict(lubrication_cutoff=0.0), "lubrication_cutoff"),
    (dict(integrator="rk4"), "integrator"),
    (dict(dt=0.0), "dt"),
    (dict(dt=0.1, output_every=0.01), "dt"),
    (dict(step_tol=0.0), "step_tol"),
    (dict(step_tol=1.5), "step_tol"),
    (dict(step_tol=float("nan")), "step_tol"),
    (dict(step_tol=0.01, dt=1e-4), "fixed step has no error control"),
    (dict(step_tol=0.01, integrator="euler"), "implicit integrator"),
    (dict(strain=-1.0), "strain"),
    (dict(output_every=2.0, strain=1.0), "output_every"),
    (dict(seed=-1), "seed"),
    (dict(n_particles=4), "too small"),
])
def test_validation_errors_name_the_field(changes, field):
    with pytest.raises(ValueError, match=field):
        make(**changes)


def test_friction_off_needs_no_mu():
    s = make(friction=False, mu=None)
    assert s.mu is None
    with pytest.raises(ValueError, match="mu"):
        s.friction_law()


@pytest.mark.parametrize("kw", [
    dict(),
    dict(n_particles=None, box_length=16.0, mu=("brizmer", 0.27, 0.35)),
    dict(control="stress", reduced_shear_rate=None, reduced_stress=0.3, dt=1e-4,
         far_field=True, integrator="adaptive", mu=float("inf")),
    dict(phi=0.4, n_particles=None, box_length=11.37, size_ratio=1.2, small_fraction=0.3,
         hr=1e-2 / 3.0, seed=12345),
    dict(step_tol=0.01),
])
def test_toml_and_dict_round_trip(kw, tmp_path):
    s = make(**kw)
    assert Scene.from_dict(s.to_dict()) == s
    text = s.to_toml_string()
    assert Scene.from_toml_string(text) == s
    path = tmp_path / "scene.toml"
    path.write_text(text)
    t = Scene.from_toml(path)
    assert t == s and hash(t) == hash(s)
    assert t.n_small == s.n_small and t.box_length == s.box_length


def test_from_dict_unknown_keys_lists_valid_keys():
    d = make().to_dict()
    d["gamma"] = 1.0
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['gamma'\].*reduced_shear_rate"):
        Scene.from_dict(d)
    d = make().to_dict()
    del d["phi"]
    with pytest.raises(ValueError, match="phi"):
        Scene.from_dict(d)
    with pytest.raises(ValueError, match="invalid TOML"):
        Scene.from_toml_string("phi = = 3")


def test_replace_is_validated_and_rederives_sizes():
    s = make()
    t = s.replace(phi=0.5)
    assert t.n_particles == 300 and solid_fraction(t) == pytest.approx(0.5, rel=1e-13)
    assert t.box_length < s.box_length
    u = s.replace(box_length=20.0)
    assert u.sized_by == "box_length" and u.box_length == pytest.approx(20.0, rel=3e-3)
    assert u.replace(n_particles=100).n_particles == 100
    with pytest.raises(ValueError, match="hr"):
        s.replace(hr=-1.0)
    with pytest.raises(ValueError, match="unknown field"):
        s.replace(Gamma=2.0)


def test_example_scenes_load():
    rate = Scene.from_toml(EXAMPLES / "small_rate.toml")
    assert rate.control == "rate" and 50 <= rate.n_particles <= 100 and rate.phi == 0.40
    assert rate.mu == ("constant", 1.0) and rate.reduced_shear_rate == 1.0
    stress = Scene.from_toml(EXAMPLES / "small_stress.toml")
    assert stress.control == "stress" and stress.mu[0] == "brizmer"
    paper = Scene.from_toml(EXAMPLES / "paper_phi045_brizmer.toml")
    assert paper.phi == 0.45 and paper.mu == ("brizmer", 0.27, 0.35) and paper.strain == 40.0
    assert paper.box_length == pytest.approx(16.0, rel=3e-3) and 280 <= paper.n_particles <= 320


def test_lubrication_cutoff_default_follows_the_far_field_switch():
    near = Scene(0.4, n_particles=100, mu=("constant", 0.5), reduced_shear_rate=1.0)
    assert near.lubrication_cutoff is None and near.resolved_lubrication_cutoff == 0.5
    far = near.replace(far_field=True)
    assert far.resolved_lubrication_cutoff == 1.0
    assert "lubrication_cutoff" not in far.to_dict()
    assert Scene.from_dict(far.to_dict()) == far
    fixed = far.replace(lubrication_cutoff=0.5)
    assert fixed.resolved_lubrication_cutoff == 0.5
    assert Scene.from_dict(fixed.to_dict()).resolved_lubrication_cutoff == 0.5
    # The far-field default widens the pair reach: a box fine at 0.5 can be too small.
    with pytest.raises(ValueError, match="box_length"):
        Scene(0.3, n_particles=20, mu=("constant", 0.5), reduced_shear_rate=1.0, far_field=True)


def test_step_tol_is_part_of_the_structure():
    """The error control compiles its own program: its tolerance is in the key."""
    a = make(step_tol="rules")
    b = a.replace(step_tol=0.02)
    assert a.structure.step_tol is None and b.structure.step_tol == 0.02
    assert a.structure != b.structure and b.structure == a.replace(step_tol=0.02).structure
    assert b.replace(step_tol="rules").structure == a.structure
    # Omitted: 0.01 with the automatic implicit step; none with a fixed step or another integrator.
    assert make().step_tol == DEFAULT_STEP_TOL == 0.01
    fixed = make().replace(dt=1e-4)
    assert fixed.step_tol is None and fixed.structure.step_tol is None
    assert fixed.replace(dt=None).step_tol == 0.01
    assert make(integrator="euler").step_tol is None and not make(integrator="euler").structure.consistent_step
    # "rules" survives the file round trip (an omitted step_tol would come back as 0.01).
    assert Scene.from_toml_string(a.to_toml_string()).step_tol == "rules"
    with pytest.raises(ValueError, match="rules"):
        make(dt=1e-4, step_tol="rules")
    with pytest.raises(ValueError, match="step_tol"):
        make(step_tol="fast")


def test_a_scene_stored_before_the_consistent_default_keeps_its_step():
    """Run files and campaign records written before 2026-12-18 have neither
    consistent_step nor (with the step rules) step_tol: read back, they mean the
    step they ran, not today's default; a scene stored since is read as it is."""
    new = make()
    assert Scene.from_stored(new.to_dict()) == new
    old = {k: v for k, v in new.to_dict().items() if k not in ("consistent_step", "step_tol")}
    legacy = Scene.from_stored(old)
    assert legacy.step_tol == "rules" and legacy.consistent_step is False
    assert Scene.from_dict(old) == new  # a scene file without them takes the defaults
    tol = Scene.from_stored(dict(old, step_tol=0.02))
    assert tol.step_tol == 0.02 and tol.consistent_step is False
    fixed = Scene.from_stored(dict(old, dt=1e-4))
    assert fixed.step_tol is None and fixed.dt == 1e-4
    assert Scene.from_stored_toml_string(legacy.to_toml_string()) == legacy


def test_consistent_step_is_part_of_the_structure():
    a = make()
    assert a.consistent_step and a.structure.consistent_step
    b = a.replace(consistent_step=False)
    assert not b.structure.consistent_step and a.structure != b.structure
    assert Scene.from_toml_string(b.to_toml_string()).consistent_step is False
