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

from mjadapt.scenarios import scenario_tables, schedule
from mjadapt.scenarios.registry import module_name
from mjadapt.schema import TaskError, as_dict, build, show
from mjadapt.tasks.files import resolve_mjcf
from mjadapt.tasks.physics import check_physics
from mjadapt.tasks.specs import AdapterSpec, BenchSpec, EpisodeSpec, PolicySpec, SurrogateSpec, TrackingSpec

DEFAULT_VARIANT = "deploy"


@dataclass(frozen=True)
class Variant:
    """A named deployment setting: the deployment parameters it resolves to, and optionally
    run settings of the adapters (``--set objective.tracking=path``, ``--set
    adapter.action_box=full``; :data:`RUN_SETTINGS`). ``physics`` names the variant without
    them: its surrogates (run settings change no physics)."""

    name: str
    deployment: Any
    settings: tuple[tuple[str, Any], ...] = ()
    physics: str = ""

    def __post_init__(self):
        if not self.physics:
            object.__setattr__(self, "physics", self.name)

    @property
    def tracking(self) -> str | None:
        """The tracking kind this variant sets (None: the task file's)."""
        return dict(self.settings).get("tracking")


#: ``--set`` keys outside [deployment] that a variant may carry, key -> table: they change what
#: the adapters compute, not the physics, so the variant keeps its deployment's surrogates and
#: pi*. ``tracking``: the objective (time or path); ``action_box``: the box every optimiser searches.
RUN_SETTINGS = {"tracking": "objective", "action_box": "adapter"}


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
    safety: Any = None     # mjadapt.safety.spec.SafetySpec of the [safety] table, or None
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
            raise TaskError(f"unknown variant {show(base)} of task {show(self.id)} "
                            f"(known: {', '.join(self.variant_names)})")
        v = Variant(base, dataclasses.replace(self.deployment, **overrides))
        if pairs:
            sets = []
            for pair in pairs:
                key, eq, value = pair.partition("=")
                if not eq:
                    raise TaskError(f"variant {show(name)}: {show(pair)} is not key=value")
                table = RUN_SETTINGS.get(key, "deployment")
                sets.append(f"{table}.{key}={value}")
            v = self.derive(base, sets)
        return v

    def with_variant(self, variant: Variant) -> "Task":
        """This task as a run of ``variant`` computes it: its run settings applied."""
        task = self
        for key, value in variant.settings:
            if RUN_SETTINGS[key] == "objective":
                task = dataclasses.replace(task, tracking=dataclasses.replace(task.tracking, **{key: value}))
            else:
                task = dataclasses.replace(task, adapter=dataclasses.replace(task.adapter, **{key: value}))
        return task

    def derive(self, variant: str | None, sets: list[str]) -> Variant:
        """The variant with ``--set deployment.KEY=VALUE`` overrides (and the run settings of
        :data:`RUN_SETTINGS`) applied, validated like a ``[variants.NAME]`` table; named
        ``BASE+key=value+...`` (keys sorted, values canonical), a file-name-safe name that
        :meth:`variant` reads back, so caches key on it. Run settings change no physics:
        ``physics`` names the variant without them, whose surrogates the run uses (pi* and the
        surrogates do not depend on them)."""
        base = self.variant(variant)
        overrides: dict[str, Any] = {}
        settings = dict(base.settings)
        for item in sets:
            key, eq, raw = item.partition("=")
            table, dot, field_name = key.strip().partition(".")
            if not eq or not dot or not field_name:
                raise TaskError(f"--set {show(item)}: expected TABLE.KEY=VALUE, e.g. deployment.speed=5.4")
            if RUN_SETTINGS.get(field_name) == table:
                settings[field_name] = self._run_setting(table, field_name, _parse_value(raw.strip(), item))
                continue
            if table != "deployment":
                known = ", ".join(f"{t}.{k}" for k, t in RUN_SETTINGS.items())
                raise TaskError(f"--set {show(item)}: only deployment parameters and {known} can be set "
                                f"(they define a variant); edit a copy of the task file for [{table}]")
            if field_name == "mjcf":
                raise TaskError(f"--set {show(item)}: a variant changes parameters, not the model file")
            overrides[field_name] = _parse_value(raw.strip(), item)
        where = f"{self.path.name}: --set deployment"
        try:
            params = build(scenario_tables(self.scenario).DeploymentParams,
                           {**as_dict(base.deployment), **overrides}, where)
            check_physics(self.episode, params, where)
        except TaskError as err:  # "--set deployment speed = .." -> "--set deployment.speed = .."
            raise TaskError(str(err).replace(f"{where} ", f"{where}.", 1)) from None
        pairs = []
        for key in sorted(overrides):
            text = _canonical(getattr(params, key))
            if not _SAFE_VALUE.fullmatch(text):
                raise TaskError(f"--set deployment.{key}={show(overrides[key])}: values of a variant "
                                f"name may use only letters, digits and . _ -")
            pairs.append(f"{key}={text}")
        physics = OVERRIDE_SEP.join([base.physics, *pairs])
        own = self.with_variant(Variant(base.name, base.deployment))   # the task file's settings
        settings = {k: v for k, v in settings.items() if v != _run_value(own, k)}   # one name per run
        old = dict(base.settings)
        pairs += [f"{k}={_canonical(v)}" for k, v in settings.items() if old.get(k) != v]
        name = OVERRIDE_SEP.join([base.name, *sorted(pairs)])
        return Variant(name, params, tuple(sorted(settings.items())), physics)

    def _run_setting(self, table: str, key: str, value: Any) -> Any:
        """A run setting's value, validated like the task file's table (one-line TaskError)."""
        where = f"--set {table}"
        spec = self.tracking if table == "objective" else self.adapter
        try:
            built = build(type(spec), {**as_dict(spec), key: value}, where)
        except TaskError as err:   # "--set objective tracking = .." -> "--set objective.tracking = .."
            raise TaskError(str(err).replace(f"{where} ", f"{where}.", 1)) from None
        if key == "tracking":
            check_tracking(self.scenario, built.tracking, "--set objective.tracking")
        value = getattr(built, key)
        if not _SAFE_VALUE.fullmatch(_canonical(value)):
            raise TaskError(f"--set {table}.{key}={value!r}: values of a variant name may use only "
                            f"letters, digits and . _ -")
        return value

    def dynamics_variant(self, v: Variant) -> Variant:
        """The variant whose surrogates ``v`` uses: ``v`` without its events (deployment fields
        with metadata {"event": True}, e.g. the cruise lead's braking or a cut-in, back at their
        defaults). An event is what happens in an episode, not the dynamics a surrogate learns:
        a declared variant with those parameters if there is one (``lead-brakes`` ->
        ``deploy``), else ``v`` itself without its events."""
        events = [f for f in dataclasses.fields(v.deployment) if f.metadata.get("event")]
        if all(getattr(v.deployment, f.name) == f.default for f in events):
            return v
        plain = dataclasses.replace(v.deployment, **{f.name: f.default for f in events})
        for name, _ in self.variants:
            if self.variant(name).deployment == plain:
                return Variant(name, plain)
        return Variant(f"{v.name}-without-events", plain)

    def start_variant(self, v: Variant) -> Variant:
        """The variant a scheduled deployment starts from (mjadapt.scenarios.schedule): its
        surrogates are those a user could train before deployment. The declared variant with
        those parameters if there is one (``deploy`` for a schedule on the [deployment]
        table), else ``<name>-start``; ``v`` itself without a schedule."""
        if not getattr(v.deployment, "schedule", ()):
            return v
        params = schedule.start(v.deployment)
        for name, _ in self.variants:
            if self.variant(name).deployment == params:
                return Variant(name, params)
        return Variant(f"{v.name}-start", params)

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


def _run_value(task: "Task", key: str) -> Any:
    """The task's own value of a run setting (:data:`RUN_SETTINGS`)."""
    return getattr(task.tracking if RUN_SETTINGS[key] == "objective" else task.adapter, key)


def check_tracking(scenario: str, kind: str, where: str) -> None:
    """``tracking = "path"`` needs a scenario (an id or module path) with a path (``PATH_INDICES``):
    one line otherwise."""
    if kind == "path" and getattr(scenario_tables(scenario), "PATH_INDICES", None) is None:
        raise TaskError(f"{where} = 'path': scenario {module_name(scenario)!r} has no "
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


def _parse_value(raw: str, item: str = "") -> Any:
    """A ``--set`` value as TOML reads it (``5.4``, ``true``, ``[1, 2]``, ``"x"``); else the string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw
    except RecursionError:   # [[[[...]]]] thousands deep
        raise TaskError(f"--set {show(item)}: value nested too deeply") from None


def _canonical(value: Any) -> str:
    """The exact, file-name-safe text of a parameter value (shortest round-trip repr)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, tuple):
        return "_".join(_canonical(v) for v in value)
    return str(value)
