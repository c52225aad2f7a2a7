"""A loaded task and its variants: the declared ones, those derived by ``--set``, the
points of the shift sweep and maps; and the fingerprint that keys its cached artifacts."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mjadapt.scenarios import scenario_module
from mjadapt.schema import TaskError, as_dict, build
from mjadapt.tasks.files import resolve_mjcf
from mjadapt.tasks.specs import (TRACKING_KINDS, AdapterSpec, BenchSpec, EpisodeSpec, PolicySpec, SurrogateSpec,
                                 TrackingSpec)

DEFAULT_VARIANT = "deploy"


@dataclass(frozen=True)
class Variant:
    """A named deployment setting: the deployment parameters it resolves to, and optionally
    the adapters' tracking kind (``--set objective.tracking=path``). ``physics`` names the
    variant without the objective part: its surrogates (the objective changes no physics)."""

    name: str
    deployment: Any
    tracking: str | None = None
    physics: str = ""

    def __post_init__(self):
        if not self.physics:
            object.__setattr__(self, "physics", self.name)


#: ``--set`` keys outside [deployment] that a variant may carry: they change what the adapters
#: compute, not the physics, so the variant keeps its deployment's surrogates and pi*.
OBJECTIVE_KEYS = ("tracking",)


@dataclass(frozen=True)
class ShiftMap:
    """A two-parameter grid of deployment shifts (``[sweep.maps.NAME]``): x by y values."""

    name: str
    x: str
    y: str
    x_values: tuple[float, ...]
    y_values: tuple[float, ...]


@dataclass(frozen=True)
class Task:
    """A validated task file: its scenario's parameter tables and the generic ones."""

    id: str
    scenario: str
    title: str
    path: Path
    episode: EpisodeSpec
    training: Any
    deployment: Any
    objective: Any
    policy: PolicySpec
    surrogate: SurrogateSpec
    adapter: AdapterSpec
    variants: tuple[tuple[str, dict], ...]
    sweep: tuple[tuple[str, tuple[float, ...]], ...]
    raw: dict = field(repr=False, compare=False, hash=False)
    maps: tuple[ShiftMap, ...] = ()
    bench: BenchSpec = BenchSpec()
    tracking: TrackingSpec = TrackingSpec()

    @property
    def variant_names(self) -> list[str]:
        return [name for name, _ in self.variants]

    def variant(self, name: str | None = None) -> Variant:
        """A declared variant, or a derived one named ``BASE+key=value+...`` (see :meth:`derive`)."""
        name = name or DEFAULT_VARIANT
        base, *pairs = name.split(OVERRIDE_SEP)
        overrides = dict(self.variants).get(base)
        if overrides is None:
            raise TaskError(f"unknown variant {base!r} of task {self.id!r} "
                            f"(known: {', '.join(self.variant_names)})")
        v = Variant(base, dataclasses.replace(self.deployment, **overrides))
        if pairs:
            sets = []
            for pair in pairs:
                key, eq, value = pair.partition("=")
                if not eq:
                    raise TaskError(f"variant {name!r}: {pair!r} is not key=value")
                table = "objective" if key in OBJECTIVE_KEYS else "deployment"
                sets.append(f"{table}.{key}={value}")
            v = self.derive(base, sets)
        return v

    def with_variant(self, variant: Variant) -> "Task":
        """This task as a run of ``variant`` computes it: its tracking kind applied."""
        if variant.tracking is None or variant.tracking == self.tracking.tracking:
            return self
        return dataclasses.replace(self, tracking=dataclasses.replace(self.tracking, tracking=variant.tracking))

    def derive(self, variant: str | None, sets: list[str]) -> Variant:
        """The variant with ``--set deployment.KEY=VALUE`` overrides (and ``objective.tracking``)
        applied, validated like a ``[variants.NAME]`` table; named ``BASE+key=value+...`` (keys
        sorted, values canonical), a file-name-safe name that :meth:`variant` reads back, so
        caches key on it. The objective key changes no physics: ``physics`` names the variant
        without it, whose surrogates the run uses (pi* and the surrogates do not depend on it)."""
        base = self.variant(variant)
        overrides: dict[str, Any] = {}
        tracking = base.tracking      # None: the task file's
        for item in sets:
            key, eq, raw = item.partition("=")
            table, dot, field_name = key.strip().partition(".")
            if not eq or not dot or not field_name:
                raise TaskError(f"--set {item!r}: expected TABLE.KEY=VALUE, e.g. deployment.speed=5.4")
            if table == "objective" and field_name in OBJECTIVE_KEYS:
                tracking = str(_parse_value(raw.strip()))
                continue
            if table != "deployment":
                raise TaskError(f"--set {item!r}: only deployment parameters and objective.tracking can "
                                f"be set (they define a variant); edit a copy of the task file for [{table}]")
            if field_name == "mjcf":
                raise TaskError(f"--set {item!r}: a variant changes parameters, not the model file")
            overrides[field_name] = _parse_value(raw.strip())
        if tracking is not None and tracking != base.tracking:
            if tracking not in TRACKING_KINDS:
                raise TaskError(f"--set objective.tracking={tracking!r}: must be one of "
                                f"{', '.join(repr(k) for k in TRACKING_KINDS)}")
            check_tracking(scenario_module(self.scenario), tracking, "--set objective.tracking")
        where = f"{self.path.name}: --set deployment"
        try:
            params = build(scenario_module(self.scenario).DeploymentParams,
                           {**as_dict(base.deployment), **overrides}, where)
        except TaskError as err:  # "--set deployment speed = .." -> "--set deployment.speed = .."
            raise TaskError(str(err).replace(f"{where} ", f"{where}.", 1)) from None
        pairs = []
        for key in sorted(overrides):
            text = _canonical(getattr(params, key))
            if not _SAFE_VALUE.fullmatch(text):
                raise TaskError(f"--set deployment.{key}={overrides[key]!r}: values of a variant "
                                f"name may use only letters, digits and . _ -")
            pairs.append(f"{key}={text}")
        physics = OVERRIDE_SEP.join([base.physics, *pairs])
        if tracking != base.tracking:
            pairs.append(f"tracking={tracking}")
        name = OVERRIDE_SEP.join([base.name, *sorted(pairs)])
        return Variant(name, params, tracking, physics)

    def sweep_variant(self, parameter: str, value: float) -> Variant:
        """The default variant with one swept parameter set to ``value``."""
        base = self.variant(DEFAULT_VARIANT).deployment
        return Variant(f"sweep-{parameter}={value:g}", dataclasses.replace(base, **{parameter: value}))

    def point_variant(self, point: tuple[tuple[str, float], ...]) -> Variant:
        """The default variant with several parameters set (a point of a shift map)."""
        base = self.variant(DEFAULT_VARIANT).deployment
        name = "map-" + "-".join(f"{p}={v:g}" for p, v in point)
        return Variant(name, dataclasses.replace(base, **dict(point)))

    def fingerprint(self, *parts: Any) -> str:
        """Stable hash of the task id and the parts an artifact depends on (for caches)."""
        blob = json.dumps([self.id, [_fingerprint_fields(p) for p in parts]], sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def mjcf_path(self, name: str) -> Path:
        """This task's MJCF file ``name`` (see :func:`resolve_mjcf`)."""
        return resolve_mjcf(self.path, name)

    def describe(self, variant: str | None = None) -> dict:
        v = self.variant(variant)
        return {
            "task": self.id,
            "title": self.title,
            "path": str(self.path),
            "variant": v.name,
            "episode": as_dict(self.episode),
            "training": as_dict(self.training),
            "deployment": as_dict(v.deployment),
            "objective": {**as_dict(self.objective), **as_dict(self.with_variant(v).tracking)},
            "sweep": {k: list(vals) for k, vals in self.sweep},
        }


def check_tracking(scenario, kind: str, where: str) -> None:
    """``tracking = "path"`` needs a scenario with a path (``PATH_INDICES``): one line otherwise."""
    if kind == "path" and getattr(scenario, "PATH_INDICES", None) is None:
        raise TaskError(f"{where} = 'path': scenario {scenario.__name__.rsplit('.', 1)[-1]!r} has no "
                        f"path to follow (it declares no PATH_INDICES); use 'time'")


def _fingerprint_fields(obj: Any) -> Any:
    """What the fingerprint hashes of one part: a dataclass as its fields, except that fields
    declared with metadata {"late": True} (added after artifacts were shipped) are hashed only
    when one of them leaves its default, so existing artifacts keep their keys; else the part."""
    if dataclasses.is_dataclass(obj):
        out = as_dict(obj)
        late = [f for f in dataclasses.fields(obj) if f.metadata.get("late")]
        if late and all(getattr(obj, f.name) == f.default for f in late):
            for f in late:
                out.pop(f.name)
        return out
    return obj


#: Joins a base variant and its overrides in a derived variant's name.
OVERRIDE_SEP = "+"
_SAFE_VALUE = re.compile(r"[A-Za-z0-9._-]+")


def _parse_value(raw: str) -> Any:
    """A ``--set`` value as TOML reads it (``5.4``, ``true``, ``[1, 2]``, ``"x"``); else the string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw


def _canonical(value: Any) -> str:
    """The exact, file-name-safe text of a parameter value (shortest round-trip repr)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, tuple):
        return "_".join(_canonical(v) for v in value)
    return str(value)
