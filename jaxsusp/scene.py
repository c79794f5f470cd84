"""Scene: the immutable configuration of one simulation (Lobry et al. 2019, Table 2).

A :class:`Scene` is a frozen, hashable dataclass of Python values (float, int,
str, bool, tuple or None): what a user writes in a TOML file. It is three things
(docs/architecture.md "Data flow"):

* :attr:`Scene.structure` (:class:`Structure`): what decides the compiled
  program (particle counts and box, physics flags, integrator, fixed step); it
  is the compilation key of :func:`jaxsusp.simulate.make_simulation`, and its
  flags decide at trace time what is traced at all (a term a scene does not
  use is neither traced nor computed; docs/numerics.md "What is traced");
* :meth:`Scene.params`: the physical values (Lc from Gamma, delta_c, hr, nu,
  the friction law, the imposed stress) as traced, differentiable
  :class:`jaxsusp.state.Params`;
* :attr:`Scene.protocol` (:class:`Protocol`): strain, output cadences and seed.

Units (simulator units, docs/physics.md "Units"): length a1 = 1 (small
radius), viscosity eta0 = 1.

* Rate control (``control = "rate"``): time unit 1/gammadot, so gammadot = 1,
  force unit eta0 a1^2 gammadot and stress unit eta0 gammadot. The reduced shear
  rate Gamma = 6 pi eta0 a1^2 gammadot / Lc (eq. 2.12) then fixes the critical
  load, ``lc = 6 pi / Gamma``, and the contact stress scale
  Sigma_c = Lc / (6 pi a1^2) = 1 / Gamma (eq. 3.5).
* Stress control (``control = "stress"``): the shear rate is an unknown, so the
  time unit t0 is chosen with Lc = 6 pi eta0 a1^2 / t0, i.e. ``lc = 6 pi``,
  Sigma_c = 1 and the imposed shear stress Sigma_12 equals the reduced stress
  ``reduced_stress`` = Sigma_12 / Sigma_c = eta_S Gamma (eq. 3.3). In these
  units the instantaneous shear rate *is* the reduced shear rate Gamma.

Geometry: bidisperse spheres a1 = 1 and a2 = ``size_ratio``; ``small_fraction``
is the part of phi carried by the small spheres (1/2 in the paper: equal volume
fractions). Give exactly one of ``n_particles`` or ``box_length``:

* ``n_particles``: counts n_small = round(N w), w = f R^3 / (f R^3 + 1 - f), and
  L = (V_particles / phi)^(1/3), so phi is exact;
* ``box_length``: counts rounded from the requested L, then L adjusted (by less
  than a few 1e-3 relative for a few hundred particles) so that phi is exact;
  the adjustment is logged (logger ``jaxsusp.scene``) and shown by
  :meth:`Scene.describe`.

After construction both ``n_particles`` and ``box_length`` hold the resolved
values; ``sized_by`` records which one was given (it is what :meth:`to_dict`
writes back and what :meth:`replace` keeps). Use :meth:`Scene.replace`, not
``dataclasses.replace``, to change the sizing input.

Friction: the field ``mu`` is the friction-law spec, a tuple
``("constant", mu)`` or ``("brizmer", mu_inf, exponent)`` (eq. 2.11; ``("brizmer",)``
means the paper's 0.27, 0.35); a bare number is shorthand for a constant law.
The boolean ``friction`` is the physics flag (tangential forces traced or not).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import numbers
import tomllib
from typing import Any, Mapping

import numpy as np

__all__ = [
    "Scene",
    "Structure",
    "Protocol",
    "PHI_RCP",
    "PHI_MAX",
    "FRICTION_LAWS",
    "DEFAULT_STEP_TOL",
    "STEP_RULES",
]

_log = logging.getLogger(__name__)

#: Random close packing of the 1:1.4 bidisperse mixture (~0.64): no scene at or above it.
PHI_RCP = 0.64
#: Largest phi the packer (:func:`jaxsusp.packing.random_packing`) is documented to
#: reach with its default gap margin (it converges up to ~0.62 at N = 200-3000).
PHI_MAX = 0.60

#: Scene.step_tol of the implicit integrator's automatic step when none is given
#: (docs/numerics.md "Error-controlled step").
DEFAULT_STEP_TOL = 0.01
#: Scene.step_tol naming the automatic step's rules without error control.
STEP_RULES = "rules"

#: Friction-law kinds and the names of their parameters (in spec order).
FRICTION_LAWS = {
    "constant": ("mu",),
    "brizmer": ("mu_inf", "exponent"),
}
_BRIZMER_PAPER = (0.27, 0.35)  # eq. 2.11 (Brizmer et al. 2007)

_CONTROLS = ("rate", "stress")
_INTEGRATORS = ("implicit", "euler", "adaptive")
_SIZED_BY = ("n_particles", "box_length")


def _sphere_volume(a):
    return 4.0 / 3.0 * math.pi * a**3


@dataclasses.dataclass(frozen=True)
class Structure:
    """What decides the compiled program of a scene: shapes, flags and numerical scheme.

    Two scenes with equal structures share one compiled simulation
    (:func:`jaxsusp.simulate.make_simulation`); they may differ in every
    physical value (Gamma or the imposed stress, delta_c/hr, nu, the friction
    coefficients, which enter as traced :class:`jaxsusp.state.Params`), in phi
    only through the box, and in the run protocol (:class:`Protocol`).

    Attributes: n_small, n_large (counts of a1 = 1 and a2 = size_ratio spheres),
    box_length (a1), hr (roughness, a1: the asperity range 2 hr sizes the
    neighbour list without lubrication), the physics flags, the resolved
    lubrication cut-off, control ("rate" or "stress"), integrator, dt (fixed
    step in strain, or None), step_tol (error-controlled implicit step, or
    None: the step rules, a fixed step or another integrator), consistent_step
    (Scene.consistent_step), rtol/atol (adaptive), friction_kind (the kind of
    the friction law: its pytree structure; None without a law).
    """

    n_small: int
    n_large: int
    size_ratio: float
    box_length: float
    hr: float
    lubrication: bool
    contact: bool
    friction: bool
    far_field: bool
    lubrication_cutoff: float
    control: str
    integrator: str
    dt: float | None
    rtol: float
    atol: float
    friction_kind: str | None
    step_tol: float | None = None
    consistent_step: bool = False

    @property
    def n_particles(self) -> int:
        return self.n_small + self.n_large

    def radii(self) -> np.ndarray:
        """Particle radii, shape (N,), float64, in a1: n_small ones then n_large size_ratio."""
        return np.concatenate([np.full(self.n_small, 1.0), np.full(self.n_large, self.size_ratio)])


@dataclasses.dataclass(frozen=True)
class Protocol:
    """The run protocol of a scene (nothing here is compiled).

    strain: total strain; output_every, checkpoint_every, snapshot_every:
    intervals in strain (time-series rows, resumable checkpoints, snapshots of
    the positions); seed: seed of the initial packing.
    """

    strain: float
    output_every: float
    checkpoint_every: float
    snapshot_every: float
    seed: int


@dataclasses.dataclass(frozen=True)
class Scene:
    """Configuration of one simulation; see the module docstring for units.

    Attributes (lengths in a1, strains dimensionless):
      phi: total solid volume fraction, 0 < phi <= PHI_MAX.
      n_particles: total number of particles N (>= 2); or derived from box_length.
      box_length: cubic box edge L (a1); or derived from n_particles.
      size_ratio: a2 / a1 >= 1 (1.4 in the paper).
      small_fraction: fraction of phi carried by the small spheres, in [0, 1].
      hr: asperity height (roughness), contact when the gap s < hr (5e-3).
      delta_c_over_hr: critical asperity deflection delta_c / hr, in (0, 0.8)
        (5e-2 in the paper; the wall of eq. 2.8's extension sits at 0.8 hr).
      nu: Poisson ratio of the asperities, in (-1, 1/2) (0.4); beta = 0.174 + 0.08 nu.
      mu: friction-law spec, ("constant", mu) or ("brizmer", mu_inf, exponent); required
        when friction is True.
      control: "rate" (imposed Gamma) or "stress" (imposed Sigma_12 / Sigma_c).
      reduced_shear_rate: Gamma of eq. 2.12, required iff control == "rate".
      reduced_stress: eta_S Gamma = Sigma_12 / Sigma_c (eq. 3.3), required iff
        control == "stress".
      lubrication, contact, friction, far_field: physics flags (trace-time
        switches). friction requires contact.
      lubrication_cutoff: lubrication acts for gaps below this, in units of the
        pair mean radius (a_i + a_j)/2. None (default): 0.5, or 1.0 with the
        far field (``resolved_lubrication_cutoff``). With far_field, the FCM
        correction (exact pair minus FCM's pair) acts below it and FCM alone
        beyond: 1.0 keeps the squeeze resistance within 1 % of the exact one
        up to gap 0.5 and 2.5 % up to 1, where 0.5 leaves a 9 % dip at gaps
        0.4-0.5 (FCM's own pair is low there; tests/test_farfield.py), for
        5-16 % more time per step (N = 100-300; benchmarks/README.md).
      integrator: "implicit" (default: step with the contact springs treated by
        linearised backward Euler, stable at any stiffness), "euler" (explicit,
        step bounded by the contact stiffness) or "adaptive" (diffrax Tsit5).
      dt: fixed step in strain units; None = automatic. A fixed step is taken as
        given: no gap bound, no rejection at the wall, no error control (for
        references and the fits' windows; docs/numerics.md "Time integration").
      step_tol: the tolerance of the error-controlled implicit step
        (docs/numerics.md "Error-controlled step"): each step's defect against
        the contact law and the squeeze resistance is held at step_tol of the
        shear stress. Omitted (None): DEFAULT_STEP_TOL = 0.01 with the implicit
        integrator and the automatic step, else no error control (a fixed dt
        or another integrator has none). "rules": the automatic step's rules
        only (strain, gap and compression bounds; no error estimate). With the
        consistent step (below), 0.01 keeps eta and <mu> within 1 % of a
        converged step at Gamma 0.01-100 (Brizmer law and constant mu), at
        1.0-1.6x the rules' steps (benchmarks/results/step_convergence_trapezoid.md);
        the rules alone are 1-4 % off at Gamma 100. Each value compiles its own program.
      consistent_step: the implicit step's linearisation follows the load
        (True, default): tangential forces grow with the normal load over the
        step (sticking springs through kt(delta), sliding ones through the
        Coulomb limit mu(Fn) Fn; a non-symmetric solve) and lubrication is taken
        at the warm start's predicted midpoint of the step (docs/numerics.md
        "Consistent implicit step"). False: lubrication at the start of the
        step and the sliding force pinned at its start-of-step value (a
        symmetric solve, CG), first order in the load. Implicit integrator only
        (ignored by the others).
      rtol, atol: tolerances of the adaptive integrator.
      strain: total strain of the run.
      output_every, checkpoint_every, snapshot_every: intervals in strain.
      seed: integer seed (initial packing and any randomness), 0 <= seed < 2^63.
      sized_by: "n_particles" or "box_length", set at construction (leave empty).
      n_small, n_large: derived particle counts.
    """

    phi: float
    n_particles: int | None = None
    box_length: float | None = None
    size_ratio: float = 1.4
    small_fraction: float = 0.5
    hr: float = 5e-3
    delta_c_over_hr: float = 5e-2
    nu: float = 0.4
    mu: tuple | None = None
    control: str = "rate"
    reduced_shear_rate: float | None = None
    reduced_stress: float | None = None
    lubrication: bool = True
    contact: bool = True
    friction: bool = True
    far_field: bool = False
    lubrication_cutoff: float | None = None
    integrator: str = "implicit"
    dt: float | None = None
    step_tol: float | str | None = None
    consistent_step: bool = True
    rtol: float = 1e-4
    atol: float = 1e-8
    strain: float = 1.0
    output_every: float = 0.01
    checkpoint_every: float = 1.0
    snapshot_every: float = 1.0
    seed: int = 0
    sized_by: str = dataclasses.field(default="", repr=False)
    n_small: int = dataclasses.field(init=False)
    n_large: int = dataclasses.field(init=False)

    # ------------------------------------------------------------------ build
    def __post_init__(self):
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731

        for name in ("phi", "size_ratio", "small_fraction", "hr", "delta_c_over_hr", "nu",
                     "rtol", "atol", "strain", "output_every",
                     "checkpoint_every", "snapshot_every"):
            set_(name, _as_float(name, getattr(self, name)))
        for name in ("box_length", "reduced_shear_rate", "reduced_stress", "dt", "lubrication_cutoff"):
            value = getattr(self, name)
            set_(name, None if value is None else _as_float(name, value))
        if self.step_tol != STEP_RULES:
            set_("step_tol", None if self.step_tol is None else _as_float("step_tol", self.step_tol))
        for name in ("lubrication", "contact", "friction", "far_field", "consistent_step"):
            set_(name, _as_bool(name, getattr(self, name)))
        for name in ("control", "integrator", "sized_by"):
            value = getattr(self, name)
            if not isinstance(value, str):
                raise ValueError(f"Scene.{name} must be a string, got {value!r}")
        set_("seed", _as_int("seed", self.seed))
        if self.n_particles is not None:
            set_("n_particles", _as_int("n_particles", self.n_particles))
        set_("mu", _normalise_friction_spec(self.mu))

        self._validate_scalars()
        self._resolve_size()
        self._validate_geometry()

    def _validate_scalars(self):
        if not 0.0 < self.phi < PHI_RCP:
            raise ValueError(
                f"Scene.phi = {self.phi} must lie in (0, {PHI_RCP})"
                + (": phi above random close packing" if self.phi >= PHI_RCP else ""))
        if self.phi > PHI_MAX:
            raise ValueError(
                f"Scene.phi = {self.phi}: phi above random close packing as reached by the "
                f"packer (documented maximum PHI_MAX = {PHI_MAX}); jaxsusp.packing cannot build "
                "an overlap-free initial state there")
        if not self.size_ratio >= 1.0:
            raise ValueError(
                f"Scene.size_ratio = {self.size_ratio} must be >= 1 (a1 = 1 is the SMALL radius, "
                "a2 = size_ratio; zero or negative radii are meaningless)")
        if not 0.0 <= self.small_fraction <= 1.0:
            raise ValueError(f"Scene.small_fraction = {self.small_fraction} must lie in [0, 1]")
        if not self.hr > 0.0:
            raise ValueError(f"Scene.hr = {self.hr} (roughness, a1) must be > 0")
        if not self.hr < 0.5:
            raise ValueError(f"Scene.hr = {self.hr} (roughness, a1) must be < 0.5 (asperities "
                             "much smaller than the particles)")
        if not 0.0 < self.delta_c_over_hr < 0.8:
            raise ValueError(
                f"Scene.delta_c_over_hr = {self.delta_c_over_hr} must lie in (0, 0.8): the "
                "asperity wall sits at delta = 0.8 hr")
        if not -1.0 < self.nu < 0.5:
            raise ValueError(f"Scene.nu = {self.nu} (Poisson ratio) must lie in (-1, 0.5)")
        if self.control not in _CONTROLS:
            raise ValueError(f"Scene.control = {self.control!r} must be one of {_CONTROLS}")
        if self.control == "rate":
            if self.reduced_shear_rate is None:
                raise ValueError("Scene.control = 'rate' needs reduced_shear_rate (Gamma, eq. 2.12)")
            if self.reduced_stress is not None:
                raise ValueError("Scene.reduced_stress is given but control = 'rate'; "
                                 "give reduced_shear_rate only, or set control = 'stress'")
            if not self.reduced_shear_rate > 0.0:
                raise ValueError(f"Scene.reduced_shear_rate = {self.reduced_shear_rate} must be > 0")
        else:
            if self.reduced_stress is None:
                raise ValueError("Scene.control = 'stress' needs reduced_stress "
                                 "(eta_S Gamma = Sigma_12 / Sigma_c, eq. 3.3)")
            if self.reduced_shear_rate is not None:
                raise ValueError("Scene.reduced_shear_rate is given but control = 'stress'; "
                                 "give reduced_stress only, or set control = 'rate'")
            if not self.reduced_stress > 0.0:
                raise ValueError(f"Scene.reduced_stress = {self.reduced_stress} must be > 0")
        if self.friction and not self.contact:
            raise ValueError("Scene.friction = True requires contact = True (friction acts at contacts)")
        if self.friction and self.mu is None:
            raise ValueError("Scene.friction = True but Scene.mu (the friction law) is missing; "
                             "give e.g. mu = ('constant', 1.0) or ('brizmer', 0.27, 0.35)")
        if self.lubrication_cutoff is not None and not self.lubrication_cutoff > 0.0:
            raise ValueError(f"Scene.lubrication_cutoff = {self.lubrication_cutoff} must be > 0")
        if self.integrator not in _INTEGRATORS:
            raise ValueError(f"Scene.integrator = {self.integrator!r} must be one of {_INTEGRATORS}")
        for name in ("rtol", "atol", "strain", "output_every", "checkpoint_every", "snapshot_every"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"Scene.{name} = {getattr(self, name)} must be > 0")
        if self.output_every > self.strain:
            raise ValueError(f"Scene.output_every = {self.output_every} exceeds the total "
                             f"strain = {self.strain}: no output would be written")
        if self.dt is not None:
            if not self.dt > 0.0:
                raise ValueError(f"Scene.dt = {self.dt} must be > 0 (or omitted: automatic)")
            if self.dt > self.output_every:
                raise ValueError(f"Scene.dt = {self.dt} exceeds output_every = {self.output_every}")
        automatic = self.integrator == "implicit" and self.dt is None
        if self.step_tol is None and automatic:
            object.__setattr__(self, "step_tol", DEFAULT_STEP_TOL)
        if self.step_tol == STEP_RULES:
            if not automatic:
                raise ValueError(f"Scene.step_tol = {STEP_RULES!r} names the implicit integrator's automatic step; "
                                 f"integrator = {self.integrator!r}, dt = {self.dt} (omit step_tol)")
        elif self.step_tol is not None:
            if not 0.0 < self.step_tol < 1.0:
                raise ValueError(f"Scene.step_tol = {self.step_tol} must lie in (0, 1): the step's error as a "
                                 f"fraction of the shear stress (e.g. 0.01), {STEP_RULES!r} (the step rules), "
                                 "or omitted (the default)")
            if self.integrator != "implicit":
                raise ValueError(f"Scene.step_tol is the implicit integrator's error control; "
                                 f"integrator = {self.integrator!r} (omit step_tol, or use 'implicit')")
            if self.dt is not None:
                raise ValueError(f"Scene.step_tol = {self.step_tol} and Scene.dt = {self.dt}: a fixed step "
                                 "has no error control; give one of them")
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"Scene.seed = {self.seed} must lie in [0, 2^63)")

    def _resolve_size(self):
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        if self.sized_by == "":
            given = [name for name in _SIZED_BY if getattr(self, name) is not None]
            if len(given) != 1:
                raise ValueError("Scene: give exactly one of n_particles or box_length, got "
                                 + (" and ".join(given) if given else "neither"))
            set_("sized_by", given[0])
        elif self.sized_by not in _SIZED_BY:
            raise ValueError(f"Scene.sized_by = {self.sized_by!r} must be one of {_SIZED_BY} "
                             "(or empty: set at construction)")
        elif getattr(self, self.sized_by) is None:
            raise ValueError(f"Scene.sized_by = {self.sized_by!r} but {self.sized_by} is None")

        v1, v2 = _sphere_volume(1.0), _sphere_volume(self.size_ratio)
        f = self.small_fraction
        if self.sized_by == "n_particles":
            n = self.n_particles
            if n < 2:
                raise ValueError(f"Scene.n_particles = {n} must be >= 2")
            w = f * self.size_ratio**3 / (f * self.size_ratio**3 + (1.0 - f))  # number fraction
            n_small = int(round(n * w))
            n_large = n - n_small
        else:
            length = self.box_length
            if not length > 0.0:
                raise ValueError(f"Scene.box_length = {length} must be > 0")
            n_small, n_large = _counts_for_box(length, self.phi, f, v1, v2)
            if n_small + n_large < 2:
                raise ValueError(f"Scene.box_length = {length} holds {n_small + n_large} "
                                 f"particle(s) at phi = {self.phi}; need >= 2")
        volume = n_small * v1 + n_large * v2
        exact_length = (volume / self.phi) ** (1.0 / 3.0)
        if self.sized_by == "box_length" and abs(exact_length - self.box_length) > 1e-12 * exact_length:
            _log.info("box_length adjusted from %r to %r a1 so that phi = %r is exact with "
                      "%d small + %d large particles", self.box_length, exact_length, self.phi,
                      n_small, n_large)
        set_("n_small", n_small)
        set_("n_large", n_large)
        set_("n_particles", n_small + n_large)
        set_("box_length", float(exact_length))

    def _validate_geometry(self):
        # Minimum image: a pair interaction (contact and lubrication) must not see two
        # images of one particle.
        a2 = self.size_ratio if self.n_large > 0 else 1.0
        reach = 2.0 * a2 * (1.0 + 0.5 * self.resolved_lubrication_cutoff)
        if not self.box_length > 2.0 * reach:
            raise ValueError(
                f"Scene: box_length = {self.box_length:.4g} a1 is too small for the minimum "
                f"image convention; it must exceed 2 x the pair range {reach:.4g} a1 "
                f"(lubrication cut-off {self.resolved_lubrication_cutoff:g}): use more "
                "particles" + (" or a smaller lubrication_cutoff (the far-field default "
                               "is 1.0)" if self.far_field else ""))

    # -------------------------------------------------------------- derived
    def radii(self) -> np.ndarray:
        """Particle radii, shape (N,), float64, in a1: n_small ones then n_large size_ratio."""
        return self.structure.radii()

    @property
    def structure(self) -> Structure:
        """The compile-deciding part of the scene (the compilation key)."""
        return Structure(
            n_small=self.n_small, n_large=self.n_large, size_ratio=self.size_ratio,
            box_length=self.box_length, hr=self.hr, lubrication=self.lubrication, contact=self.contact,
            friction=self.friction, far_field=self.far_field,
            lubrication_cutoff=self.resolved_lubrication_cutoff, control=self.control,
            integrator=self.integrator, dt=self.dt, rtol=self.rtol, atol=self.atol,
            friction_kind=None if self.mu is None else self.mu[0],
            step_tol=None if self.step_tol == STEP_RULES else self.step_tol,
            consistent_step=self.consistent_step and self.integrator == "implicit")

    @property
    def protocol(self) -> Protocol:
        """The run protocol: strain, output cadences and seed."""
        return Protocol(self.strain, self.output_every, self.checkpoint_every, self.snapshot_every, self.seed)

    def params(self):
        """The scene's physical values as traced :class:`jaxsusp.state.Params`
        (simulator units: Lc = 6 pi / Gamma under rate control, 6 pi under stress
        control, where ``stress`` is the imposed reduced stress; gammadot = 1).
        Without a friction law: constant mu = 0."""
        import jax.numpy as jnp  # lazy: keeps scene import light

        from jaxsusp import friction as _friction
        from jaxsusp.state import Params

        stress = self.target_stress if self.control == "stress" else 0.0
        return Params(
            lc=jnp.asarray(self.lc, float),
            delta_c=jnp.asarray(self.delta_c, float),
            hr=jnp.asarray(self.hr, float),
            nu=jnp.asarray(self.nu, float),
            friction_law=self.friction_law() if self.mu is not None else _friction.constant(0.0),
            gammadot=jnp.asarray(1.0, float),
            stress=jnp.asarray(stress, float),
        )

    @property
    def lc(self) -> float:
        """Critical load Lc (eq. 2.4) in simulator force units.

        Rate control: 6 pi / Gamma (force unit eta0 a1^2 gammadot). Stress control:
        6 pi (time unit chosen so; see the module docstring).
        """
        if self.control == "rate":
            return 6.0 * math.pi / self.reduced_shear_rate
        return 6.0 * math.pi

    @property
    def sigma_c(self) -> float:
        """Contact stress scale Sigma_c = Lc / (6 pi a1^2) (eq. 3.5): 1/Gamma or 1."""
        return self.lc / (6.0 * math.pi)

    @property
    def target_stress(self) -> float | None:
        """Imposed shear stress Sigma_12 (simulator units) under stress control, else None."""
        if self.control == "stress":
            return self.reduced_stress * self.sigma_c
        return None

    @property
    def delta_c(self) -> float:
        """Critical asperity deflection delta_c = delta_c_over_hr * hr (a1)."""
        return self.delta_c_over_hr * self.hr

    @property
    def volume(self) -> float:
        """Box volume L^3 (a1^3)."""
        return self.box_length**3

    @property
    def actual_small_fraction(self) -> float:
        """Fraction of phi carried by the small spheres after rounding the counts."""
        v1 = self.n_small * _sphere_volume(1.0)
        return v1 / (v1 + self.n_large * _sphere_volume(self.size_ratio))

    def friction_law(self):
        """The :class:`jaxsusp.friction.FrictionLaw` of the spec ``mu``."""
        if self.mu is None:
            raise ValueError("Scene.mu is not set: this scene has no friction law")
        from jaxsusp import friction as _friction  # lazy: keeps scene import light

        kind, *params = self.mu
        if kind == "constant":
            return _friction.constant(params[0])
        return _friction.brizmer_law(params[0], params[1])

    def describe(self) -> str:
        """A short human-readable summary, including the derived sizes."""
        size = (f"N = {self.n_particles} ({self.n_small} small a1 = 1, {self.n_large} large "
                f"a2 = {self.size_ratio}), L = {self.box_length:.10g} a1")
        if self.sized_by == "box_length":
            size += " (counts rounded from the given box, L adjusted so that phi is exact)"
        drive = (f"Gamma = {self.reduced_shear_rate}" if self.control == "rate"
                 else f"Sigma12/Sigma_c = {self.reduced_stress}")
        flags = ", ".join(name for name in ("lubrication", "contact", "friction", "far_field")
                          if getattr(self, name)) or "none"
        return (f"Scene: phi = {self.phi}, {size}\n"
                f"  roughness hr = {self.hr}, delta_c/hr = {self.delta_c_over_hr}, "
                f"nu = {self.nu}, mu = {self.mu}\n"
                f"  {self.control} control, {drive}, Lc = {self.lc:.6g}\n"
                f"  physics: {flags}; integrator {self.integrator}, strain {self.strain}")

    # --------------------------------------------------------- dict / TOML
    @classmethod
    def input_keys(cls) -> tuple[str, ...]:
        """Keys accepted by :meth:`from_dict` (the init fields except ``sized_by``)."""
        return tuple(f.name for f in dataclasses.fields(cls) if f.init and f.name != "sized_by")

    def to_dict(self) -> dict[str, Any]:
        """The scene's inputs: every set field, the size given as it was (n_particles or
        box_length, not both), None fields left out. ``from_dict(to_dict())`` == self."""
        out = {}
        for name in self.input_keys():
            if name in _SIZED_BY and name != self.sized_by:
                continue
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Scene":
        """Build a scene from a flat mapping (e.g. parsed TOML); unknown keys -> ValueError."""
        if not isinstance(d, Mapping):
            raise ValueError(f"Scene.from_dict expects a mapping, got {type(d).__name__}")
        valid = cls.input_keys()
        unknown = sorted(set(d) - set(valid))
        if unknown:
            raise ValueError(f"Scene: unknown key(s) {unknown}; valid keys are {list(valid)}")
        if "phi" not in d:
            raise ValueError("Scene: missing required key 'phi'")
        return cls(**dict(d))

    @classmethod
    def from_toml_string(cls, text: str) -> "Scene":
        """Parse a flat TOML document (see :meth:`to_toml_string`); a leading UTF-8 BOM is ignored."""
        return cls.from_dict(_parse_toml(text))

    @classmethod
    def from_stored_toml_string(cls, text: str) -> "Scene":
        """:meth:`from_stored` of a TOML document (a run file's ``scene_toml``)."""
        return cls.from_stored(_parse_toml(text))

    @classmethod
    def from_toml(cls, path) -> "Scene":
        """Read a scene file (flat TOML, keys as :meth:`input_keys`)."""
        return cls.from_dict(read_toml_file(path, "Scene: "))

    @classmethod
    def from_stored(cls, d: Mapping[str, Any]) -> "Scene":
        """A scene as a run file or a campaign record stored it (:meth:`to_dict`).

        Written before the consistent step became the default (2026-12-18), a
        stored scene has no ``consistent_step`` key, and it ran without the
        consistent step and, with the implicit automatic step and no
        ``step_tol``, with the step rules. Read so, it keeps meaning what it ran
        (a resume with today's defaults is then refused as another scene, not
        silently mixed). A scene that has the key is read as it is.
        """
        return cls.from_dict(stored_scene_keys(d))

    @property
    def resolved_lubrication_cutoff(self) -> float:
        """The lubrication cut-off in use (gap over mean radius): the field, or by
        default 0.5 (1.0 with the far field, see the class docstring)."""
        if self.lubrication_cutoff is not None:
            return self.lubrication_cutoff
        return 1.0 if self.far_field else 0.5

    def to_toml_string(self) -> str:
        """Flat TOML of :meth:`to_dict`, floats written exactly (repr); derived sizes as comments."""
        lines = [f"# jaxsusp scene; derived: n_small = {self.n_small}, n_large = {self.n_large}, "
                 f"box_length = {self.box_length!r}"]
        lines += [f"{key} = {_toml_value(value)}" for key, value in self.to_dict().items()]
        return "\n".join(lines) + "\n"

    def replace(self, **changes) -> "Scene":
        """A new validated scene with ``changes`` applied.

        Giving n_particles (box_length) alone switches the sizing to it; the other is
        derived again, as are counts and L after a change of phi or the mixture.
        Changing dt or integrator without step_tol resets step_tol to the new
        step's default.
        """
        valid = self.input_keys()
        unknown = sorted(set(changes) - set(valid))
        if unknown:
            raise ValueError(f"Scene.replace: unknown field(s) {unknown}; valid are {list(valid)}")
        base = self.to_dict()
        if "n_particles" in changes and "box_length" not in changes:
            base.pop("box_length", None)
        if "box_length" in changes and "n_particles" not in changes:
            base.pop("n_particles", None)
        if "step_tol" not in changes and ("dt" in changes or "integrator" in changes):
            # A new step kind takes its own default error control (none for a fixed
            # step or another integrator), not the old one's.
            base.pop("step_tol", None)
        base.update(changes)
        return type(self).from_dict(base)


# ---------------------------------------------------------------- helpers
def stored_scene_keys(d: Mapping[str, Any]) -> dict:
    """The keys of a stored scene (Scene.from_stored) with what a scene stored before
    the consistent step became the default ran: consistent_step False, and the step
    rules where it had the implicit automatic step and no step_tol."""
    d = dict(d)
    if "consistent_step" not in d:
        d["consistent_step"] = False
        if d.get("integrator", "implicit") == "implicit" and d.get("dt") is None:
            d.setdefault("step_tol", STEP_RULES)
    return d


def _parse_toml(text: str) -> dict:
    if text.startswith("\ufeff"):
        text = text[1:]
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"Scene: invalid TOML: {err}") from err


def read_toml_file(path, what: str = "") -> dict:
    """Parse a TOML file; a UTF-8 byte-order mark (editors on Windows write one) is
    accepted. ValueError names ``what`` and the file for text that is not UTF-8 or not TOML."""
    with open(path, "rb") as fh:
        data = fh.read()
    try:
        return tomllib.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError as err:
        raise ValueError(f"{what}{path} is not UTF-8 text: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{what}invalid TOML in {path}: {err}") from err


def _counts_for_box(length, phi, f, v1, v2):
    """Particle counts for a requested box: rounded, unless the box is already exact.

    If L is (to 1e-12) the exact box of some counts within +-2 of the rounded targets
    (e.g. a scene written by :meth:`Scene.to_dict`), those counts are kept, which
    makes from_dict(to_dict()) an identity.
    """
    solid = phi * length**3
    target = (f * solid / v1, (1.0 - f) * solid / v2)
    rounded = tuple(int(round(t)) for t in target)
    best, best_dist = None, math.inf
    for ds in range(-2, 3):
        for dl in range(-2, 3):
            ns, nl = rounded[0] + ds, rounded[1] + dl
            if ns < 0 or nl < 0 or ns + nl == 0:
                continue
            exact = ((ns * v1 + nl * v2) / phi) ** (1.0 / 3.0)
            dist = abs(ns - target[0]) + abs(nl - target[1])
            if abs(exact - length) <= 1e-12 * length and dist < best_dist:
                best, best_dist = (ns, nl), dist
    return best if best is not None else rounded


def _normalise_friction_spec(spec):
    if spec is None:
        return None
    if isinstance(spec, numbers.Real) and not isinstance(spec, bool):
        spec = ("constant", spec)
    if isinstance(spec, (list, tuple)) and len(spec) >= 1 and isinstance(spec[0], str):
        kind, params = spec[0], list(spec[1:])
    else:
        raise ValueError(
            f"Scene.mu = {spec!r}: expected a friction-law spec such as ('constant', 1.0) or "
            f"('brizmer', 0.27, 0.35) (known kinds: {list(FRICTION_LAWS)}), or a number")
    if kind not in FRICTION_LAWS:
        raise ValueError(f"Scene.mu: unknown friction law kind {kind!r}; "
                         f"known kinds are {list(FRICTION_LAWS)}")
    names = FRICTION_LAWS[kind]
    if kind == "brizmer" and not params:
        params = list(_BRIZMER_PAPER)
    if len(params) != len(names):
        raise ValueError(f"Scene.mu: friction law {kind!r} takes parameters {names}, got "
                         f"{len(params)} value(s) {params}" + (" (mu missing)" if not params else ""))
    values = []
    for name, value in zip(names, params):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(f"Scene.mu: {kind} parameter {name} must be a number, got {value!r}")
        value = float(value)
        if math.isnan(value):
            raise ValueError(f"Scene.mu: {kind} parameter {name} is NaN")
        values.append(value)
    if kind == "constant" and not values[0] >= 0.0:
        raise ValueError(f"Scene.mu: constant friction coefficient {values[0]} must be >= 0 "
                         "(inf allowed: no sliding)")
    if kind == "brizmer":
        mu_inf, exponent = values
        if not (0.0 < mu_inf < math.inf):
            raise ValueError(f"Scene.mu: brizmer mu_inf = {mu_inf} must be finite and > 0")
        if not 0.0 < exponent < 1.0:
            raise ValueError(f"Scene.mu: brizmer exponent = {exponent} must lie in (0, 1)")
    return (kind, *values)


def _as_float(name, value, owner: str = "Scene.") -> float:
    """A finite float of a number (not a bool); ValueError names ``owner + name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise ValueError(f"{owner}{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{owner}{name} = {value} must be finite (NaN/inf not allowed)")
    return value


def _as_int(name, value, owner: str = "Scene.") -> int:
    """An int of an integer (not a bool); ValueError names ``owner + name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise ValueError(f"{owner}{name} must be an integer, got {value!r}")
    return int(value)


def _as_bool(name, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"Scene.{name} must be true or false, got {value!r}")
    return bool(value)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string for plain ASCII names
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} to TOML")
