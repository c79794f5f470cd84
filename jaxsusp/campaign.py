"""Campaign files: a base scene plus axes, expanded into independent tasks.

A campaign is what a flow-curve calibration needs: the same scene at every
combination of a few values of phi, the reduced shear rate (or stress), the
friction law, N and the far-field flag, each run by several members
(independent packings). The file is TOML (examples/campaign_*.toml)::

    [campaign]
    members = 2                 # packings per point; member m has seed `seed + m`
    strain = 20.0               # strain of every task
    target_error = 0.05         # relative error of eta per task (optional)
    max_strain = 40.0           # extension budget per task (default: strain)
    min_transient = 1.0         # strain always discarded as start-up (default 1)
    seed = 1000                 # the same packings at every point (paired)
    step_tol = 0.01             # error-controlled step (optional; default: Scene's, 0.01; "rules": the step rules)

    [scene]                     # the base scene: any jaxsusp.Scene key
    phi = 0.45
    n_particles = 200
    reduced_shear_rate = 1.0
    mu = ["constant", 1.0]

    [axes]                      # every combination is a point
    phi = [0.40, 0.45, 0.50]
    mu = [0, 0.5, 1, "brizmer"] # numbers: constant laws; "brizmer": eq. 2.11 (0.27, 0.35)

Axes (:data:`AXES`): ``phi``, ``reduced_shear_rate`` (rate control) or
``reduced_stress`` (stress control, not both), ``mu`` (a number for a constant
law, ``"brizmer"`` or ``["brizmer", mu_inf, exponent]``, ``["constant", mu]``),
``n_particles`` and ``far_field``. A constant law mu = 0 runs frictionless
(``friction = false``: the tangential springs are not traced at all).

Expansion (:meth:`Campaign.tasks`) builds and validates every task's
:class:`~jaxsusp.Scene` before anything runs, so an impossible value (phi above
jamming, a box too small) is refused naming the point. A campaign's identity is
:meth:`Campaign.record` (everything that changes a result); a directory
written for one campaign refuses another (:func:`check_record`), so results of
two campaigns are never mixed.
"""
from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
from typing import Any, Mapping

from .scene import STEP_RULES, Scene, _as_float, _as_int, read_toml_file, stored_scene_keys
from .scene import _normalise_friction_spec as normalise_friction_spec  # the Scene's own law parser

__all__ = ["AXES", "Campaign", "CampaignError", "Task", "check_record", "law_label"]

#: Axes a campaign may vary, with the short tag each has in task names.
AXES = {
    "phi": "phi",
    "reduced_shear_rate": "G",
    "reduced_stress": "S",
    "mu": "mu",
    "n_particles": "N",
    "far_field": "ff",
}
_CAMPAIGN_KEYS = ("members", "strain", "target_error", "max_strain", "min_transient", "seed", "step_tol", "name")
#: Version of the campaign record (:meth:`Campaign.record`).
RECORD_VERSION = 1


class CampaignError(ValueError):
    """A campaign file or directory that cannot be used (the message names the problem)."""


def law_label(spec: tuple) -> str:
    """Short label of a friction-law spec: ``constant 0.5``, ``brizmer 0.27 0.35``."""
    return " ".join([spec[0]] + [f"{v:g}" for v in spec[1:]])


@dataclasses.dataclass(frozen=True)
class Task:
    """One run of a campaign: one member of one point.

    name: file stem of its run file (unique in the campaign); point: index of
    its point (:meth:`Campaign.points`); member: 0..members-1; coords: the
    point's axis values as written in the table (mu as its law label);
    scene: the validated Scene (strain = the campaign's, seed = seed + member).
    """

    name: str
    point: int
    member: int
    coords: tuple
    scene: Scene


@dataclasses.dataclass(frozen=True)
class Campaign:
    """A parsed, validated campaign (see the module docstring).

    base: the base Scene; axes: ((name, (values...)), ...) in file order, mu
    values as friction-law specs; members, strain, target_error (None: no
    target), max_strain, min_transient, seed, name: as in ``[campaign]``.
    A ``step_tol`` of ``[campaign]`` is put in the base scene (Scene.step_tol),
    so every task scene carries it.
    """

    base: Scene
    axes: tuple
    members: int
    strain: float
    target_error: float | None
    max_strain: float
    min_transient: float
    seed: int
    name: str = ""

    @property
    def step_tol(self) -> float | str | None:
        """The tolerance of the error-controlled step (Scene.step_tol, docs/numerics.md):
        a number, "rules" (the step rules) or None (a fixed step)."""
        return self.base.step_tol

    # ------------------------------------------------------------- parsing
    @classmethod
    def from_toml(cls, path) -> "Campaign":
        """Read and validate a campaign file (errors name the file)."""
        path = os.fspath(path)
        if not os.path.exists(path):
            raise CampaignError(f"campaign file {path} does not exist")
        if os.path.isdir(path):
            raise CampaignError(f"campaign file {path} is a directory")
        try:
            d = read_toml_file(path)
        except ValueError as err:
            raise CampaignError(str(err)) from None
        try:
            return cls.from_dict(d)
        except CampaignError as err:
            raise CampaignError(f"{path}: {err}") from None

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Campaign":
        """Build from the parsed TOML: tables ``campaign``, ``scene``, ``axes``."""
        unknown = sorted(set(d) - {"campaign", "scene", "axes"})
        if unknown:
            raise CampaignError(f"unknown table(s) {unknown}; a campaign has [campaign], [scene] and [axes]")
        for table in ("campaign", "scene", "axes"):
            if table not in d:
                raise CampaignError(f"missing table [{table}]")
            if not isinstance(d[table], Mapping):
                raise CampaignError(f"[{table}] must be a table")
        c = dict(d["campaign"])
        bad = sorted(set(c) - set(_CAMPAIGN_KEYS))
        if bad:
            raise CampaignError(f"[campaign]: unknown key(s) {bad}; valid keys are {list(_CAMPAIGN_KEYS)}")
        for key in ("members", "strain"):
            if key not in c:
                raise CampaignError(f"[campaign]: missing key {key!r}")
        members = _integer("members", c["members"], 1)
        strain = _positive("strain", c["strain"])
        max_strain = _positive("max_strain", c.get("max_strain", strain))
        if max_strain < strain:
            raise CampaignError(f"[campaign]: max_strain = {max_strain:g} is below strain = {strain:g}")
        target = c.get("target_error")
        if target is not None:
            target = _positive("target_error", target)
            if target >= 1.0:
                raise CampaignError(f"[campaign]: target_error = {target:g} is a relative error: give e.g. 0.05")
        min_transient = _number("min_transient", c.get("min_transient", 1.0))
        if not 0.0 <= min_transient < strain:
            raise CampaignError(f"[campaign]: min_transient = {min_transient:g} must lie in [0, strain = {strain:g})")
        seed = _integer("seed", c.get("seed", 1000), 0)
        step_tol = c.get("step_tol")
        if step_tol is not None and step_tol != STEP_RULES:
            step_tol = _positive("step_tol", step_tol)
        name = c.get("name", "")
        if not isinstance(name, str):
            raise CampaignError(f"[campaign]: name must be a string, got {name!r}")

        axes = []
        for axis, values in d["axes"].items():
            if axis not in AXES:
                raise CampaignError(f"[axes]: unknown axis {axis!r}; axes are {list(AXES)}")
            if not isinstance(values, list):
                values = [values]
            if not values:
                raise CampaignError(f"[axes]: axis {axis!r} is empty; give at least one value")
            parsed = tuple(_axis_value(axis, v) for v in values)
            if len(set(parsed)) != len(parsed):
                raise CampaignError(f"[axes]: axis {axis!r} repeats a value: {values}")
            axes.append((axis, parsed))
        names = [a for a, _ in axes]
        if "reduced_shear_rate" in names and "reduced_stress" in names:
            raise CampaignError("[axes]: give reduced_shear_rate (rate control) or reduced_stress "
                                "(stress control), not both")

        base_d = dict(d["scene"])
        for key in ("strain", "seed"):
            if key in base_d:
                raise CampaignError(f"[scene]: {key} is set by [campaign] (strain, seed + member), not by the scene")
        # A quantity given only as an axis: the base takes its first value (every point replaces it).
        for axis, values in axes:
            if axis in base_d:
                continue
            if axis == "reduced_stress":
                if "reduced_shear_rate" not in base_d:
                    base_d.update(control="stress", reduced_stress=values[0])
            else:
                base_d[axis] = values[0]
        # The task scenes carry step_tol, so their run files resume with it.
        if step_tol is not None and base_d.setdefault("step_tol", step_tol) != step_tol:
            raise CampaignError(f"[campaign] step_tol = {step_tol!r} and [scene] step_tol = {base_d['step_tol']!r}: "
                                "give it once")
        try:
            base = Scene.from_dict({**base_d, "strain": strain, "seed": seed})
        except ValueError as err:
            raise CampaignError(f"[scene]: {err}") from None

        camp = cls(base, tuple(axes), members, strain, target, max_strain, min_transient, seed, name)
        camp.tasks()  # every scene validated now
        return camp

    # ----------------------------------------------------------- expansion
    def points(self) -> list[tuple]:
        """Every combination of the axes' values, ((axis, value), ...) per point."""
        names = [a for a, _ in self.axes]
        return [tuple(zip(names, combo)) for combo in itertools.product(*(v for _, v in self.axes))]

    def point_scene(self, point: tuple) -> Scene:
        """The base scene with a point's axis values (seed and strain the campaign's)."""
        changes: dict[str, Any] = {}
        for axis, value in point:
            if axis == "mu":
                changes["mu"] = value
                frictionless = value[0] == "constant" and value[1] == 0.0
                changes["friction"] = (not frictionless) and self.base.contact
            elif axis == "reduced_shear_rate":
                changes.update(control="rate", reduced_shear_rate=value, reduced_stress=None)
            elif axis == "reduced_stress":
                changes.update(control="stress", reduced_stress=value, reduced_shear_rate=None)
            else:
                changes[axis] = value
        try:
            return self.base.replace(**changes)
        except ValueError as err:
            raise CampaignError(f"point {_point_text(point)}: {err}") from None

    def tasks(self) -> list[Task]:
        """Every task, point by point, member by member (scenes validated)."""
        out, seen = [], {}
        for k, point in enumerate(self.points()):
            scene = self.point_scene(point)
            stem = "_".join(f"{AXES[a]}{_tag(v)}" for a, v in point) or "point"
            coords = tuple((a, law_label(v) if a == "mu" else v) for a, v in point)
            for m in range(self.members):
                name = f"{stem}_m{m}"
                if name in seen:
                    raise CampaignError(f"two tasks share the name {name!r} ({_point_text(point)})")
                seen[name] = True
                out.append(Task(name, k, m, coords, scene.replace(seed=self.seed + m)))
        return out

    # ------------------------------------------------------------- identity
    def record(self) -> dict:
        """Everything that decides the campaign's results, as JSON-ready values."""
        return {
            "version": RECORD_VERSION,
            "scene": _jsonable(self.base.to_dict()),
            "axes": [[a, [_jsonable(v) for v in vals]] for a, vals in self.axes],
            "members": self.members,
            "strain": self.strain,
            "target_error": self.target_error,
            "max_strain": self.max_strain,
            "min_transient": self.min_transient,
            "seed": self.seed,
            "step_tol": self.step_tol,
        }

    @classmethod
    def from_record(cls, record: Mapping, name: str = "") -> "Campaign":
        """The campaign of a :meth:`record` (as stored in a campaign directory's campaign.json)."""
        if record.get("version") != RECORD_VERSION:
            raise CampaignError(f"campaign record version {record.get('version')!r}: this jaxsusp reads "
                                f"version {RECORD_VERSION}")
        camp = {k: record[k] for k in ("members", "strain", "max_strain", "min_transient", "seed")}
        camp.update({k: record[k] for k in ("target_error", "step_tol") if record.get(k) is not None})
        if name:
            camp["name"] = name
        scene = {k: v for k, v in record["scene"].items() if k not in ("strain", "seed")}
        # A record written before the consistent step became the default keeps its step.
        scene = stored_scene_keys(scene)
        return cls.from_dict({"campaign": camp, "scene": scene, "axes": {a: v for a, v in record["axes"]}})

    def describe(self) -> str:
        n_pts = len(self.points())
        axes = "; ".join(f"{a}: {', '.join(law_label(v) if a == 'mu' else f'{v:g}' if isinstance(v, float) else str(v) for v in vals)}"
                         for a, vals in self.axes)
        tol = self.step_tol
        step = f", step_tol {tol:g}" if isinstance(tol, float) else (", step rules" if tol else ", fixed step")
        target = f", target error {self.target_error:g} (budget {self.max_strain:g} strain)" if self.target_error else ""
        return (f"campaign{' ' + self.name if self.name else ''}: {n_pts} points x {self.members} members = "
                f"{n_pts * self.members} tasks, {self.strain:g} strain each{target}{step}\n  axes {axes}")


def check_record(stored: Mapping, campaign: Campaign, where: str) -> None:
    """Refuse ``campaign`` if it differs from the record ``stored`` of directory ``where``."""
    stored, new = json.loads(json.dumps(stored)), json.loads(json.dumps(campaign.record()))
    if stored == new:
        return
    diffs = []
    for key in dict.fromkeys(list(stored) + list(new)):
        a, b = stored.get(key, "unset"), new.get(key, "unset")
        if key == "scene" and isinstance(a, Mapping) and isinstance(b, Mapping):
            for k in dict.fromkeys(list(a) + list(b)):
                if a.get(k, "unset") != b.get(k, "unset"):
                    diffs.append(f"scene.{k}: {a.get(k, 'unset')!r} there, {b.get(k, 'unset')!r} now")
        elif json.dumps(a) != json.dumps(b):
            diffs.append(f"{key}: {a!r} there, {b!r} now")
    raise CampaignError(
        f"{where} holds the results of another campaign ({'; '.join(diffs)}): the campaign file was changed "
        "after the campaign started. Nothing was run or overwritten. Write the changed campaign to a new "
        "--out directory, or restore the file")


# ---------------------------------------------------------------- helpers
def _point_text(point) -> str:
    return ", ".join(f"{a} = {law_label(v) if a == 'mu' else v}" for a, v in point) or "the base scene"


def _tag(value) -> str:
    if isinstance(value, tuple):  # a friction law
        if value[0] == "constant":
            return f"{value[1]:g}"
        if value == ("brizmer", 0.27, 0.35):
            return "brizmer"
        return "-".join([value[0]] + [f"{v:g}" for v in value[1:]])
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value


def _axis_value(axis: str, value):
    what = f"[axes]: {axis} value {value!r}"
    if axis == "mu":
        if isinstance(value, str):
            value = (value,)
        elif isinstance(value, list):
            value = tuple(value)
        elif isinstance(value, bool):
            raise CampaignError(f"{what}: expected a number, 'brizmer' or a law spec such as ['brizmer', 0.27, 0.35]")
        try:
            return normalise_friction_spec(value)
        except ValueError as err:
            raise CampaignError(f"{what}: {err}") from None
    if axis == "far_field":
        if not isinstance(value, bool):
            raise CampaignError(f"{what}: expected true or false")
        return value
    if axis == "n_particles":
        return _integer(f"{axis} value", value, 2, where="[axes]")
    number = _number(f"{axis} value", value, where="[axes]")
    if not number > 0:
        raise CampaignError(f"{what}: must be > 0")
    return number


def _number(name, value, where="[campaign]") -> float:
    try:
        return _as_float(name, value, owner=f"{where}: ")
    except ValueError as err:
        raise CampaignError(str(err)) from None


def _positive(name, value) -> float:
    value = _number(name, value)
    if not value > 0:
        raise CampaignError(f"[campaign]: {name} = {value:g} must be > 0")
    return value


def _integer(name, value, lowest, where="[campaign]") -> int:
    try:
        value = _as_int(name, value, owner=f"{where}: ")
    except ValueError as err:
        raise CampaignError(str(err)) from None
    if value < lowest:
        raise CampaignError(f"{where}: {name} = {value} must be >= {lowest}")
    return int(value)
