"""Task files (``tasks/*.toml``) loaded into frozen, validated dataclasses.

A task file declares one scenario: the analytic training model, the MuJoCo
deployment model and its named variants, the episode (time step, horizon,
bounds, initial state), a sweep range for the shifted parameters, and the
settings of the policy, the surrogates, the adapters and the bench. Scenario-specific
tables (``training``, ``deployment``, ``objective``) are validated by the
dataclasses the scenario module declares; everything else is generic.
"""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any

from mjadapt.scenarios import scenario_module
from mjadapt.schema import TaskError, build, check_name
from mjadapt.tasks.files import TASK_PATH_VAR, is_task_path, resolve_mjcf, task_ids, task_path
from mjadapt.tasks.model import DEFAULT_VARIANT, ShiftMap, Task
from mjadapt.tasks.specs import AdapterSpec, BenchSpec, EpisodeSpec, PolicySpec, SurrogateSpec


def load_task(task_id: str | Path) -> Task:
    """A task by id (searched on :func:`task_path`) or by the path of a task file."""
    spec = str(task_id)
    if is_task_path(spec):
        path = Path(spec).expanduser()
        if not path.is_file():
            raise TaskError(f"{spec}: no such task file")
        return load_task_file(path)
    check_name("task", spec)
    for folder in task_path():
        path = folder / f"{spec}.toml"
        if path.is_file():
            return load_task_file(path)
    raise TaskError(f"unknown task {spec!r} (known: {', '.join(task_ids())}; "
                    f"or give a task file's path, or add its folder to ${TASK_PATH_VAR})")


def load_task_file(path: Path) -> Task:
    """The task in the file at ``path``, validated (every error a one-line TaskError)."""
    path = Path(path)
    name = path.name
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise TaskError(f"{name}: cannot read: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise TaskError(f"{name}: not valid TOML: {err}") from None

    known = {"id", "scenario", "title", "episode", "training", "deployment", "objective",
             "policy", "surrogate", "adapter", "bench", "variants", "sweep"}
    for key in data:
        if key not in known:
            raise TaskError(f"{name}: unknown key {key!r} (known: {', '.join(sorted(known))})")
    for key in ("id", "scenario", "episode", "training", "deployment", "surrogate"):
        if key not in data:
            raise TaskError(f"{name}: missing field {key!r}")
    task_id = data["id"]
    if isinstance(task_id, str):
        try:
            check_name("id", task_id)
        except TaskError as err:
            raise TaskError(f"{name}: {err}") from None
    if task_id != path.stem:
        raise TaskError(f"{name}: id = {task_id!r}: must equal the file name {path.stem!r}")
    try:
        scenario = scenario_module(data["scenario"])
    except TaskError as err:
        raise TaskError(f"{name}: scenario = {data['scenario']!r}: {err}") from None

    episode = build(EpisodeSpec, data["episode"], f"{name}: [episode]")
    if tuple(episode.state_names) != tuple(scenario.STATE_NAMES):
        raise TaskError(f"{name}: [episode] state_names = {list(episode.state_names)!r}: "
                        f"scenario {data['scenario']!r} observes {list(scenario.STATE_NAMES)!r}")
    training = build(scenario.TrainingParams, data["training"], f"{name}: [training]")
    deployment = build(scenario.DeploymentParams, data["deployment"], f"{name}: [deployment]")
    resolve_mjcf(path, deployment.mjcf)
    _check_schedule_times(f"{name}: [deployment]", deployment, episode)
    if getattr(deployment, "physics_timestep", 0) > episode.dt:
        raise TaskError(f"{name}: [deployment] physics_timestep = {deployment.physics_timestep!r}: "
                        f"must be <= the control step [episode] dt = {episode.dt!r}")
    objective = build(scenario.ObjectiveParams, data.get("objective", {}), f"{name}: [objective]")
    policy = build(PolicySpec, data.get("policy", {}), f"{name}: [policy]")
    surrogate = build(SurrogateSpec, data["surrogate"], f"{name}: [surrogate]")
    adapter = build(AdapterSpec, data.get("adapter", {}), f"{name}: [adapter]")
    bench = build(BenchSpec, data.get("bench", {}), f"{name}: [bench]")

    raw_variants = data.get("variants", {})
    if not isinstance(raw_variants, dict):
        raise TaskError(f"{name}: variants = {raw_variants!r}: expected tables [variants.NAME]")
    for required in (DEFAULT_VARIANT, "nominal"):
        if required not in raw_variants:
            raise TaskError(f"{name}: [variants]: missing variant {required!r}")
    deployment_table = dict(data["deployment"])
    variants = []
    for vname, overrides in raw_variants.items():
        where = f"{name}: [variants.{vname}]"
        _check_table_name(name, "variants", "variant", vname)
        if not isinstance(overrides, dict):
            raise TaskError(f"{where} = {overrides!r}: expected a table")
        if "mjcf" in overrides:
            raise TaskError(f"{where} mjcf: a variant changes parameters, not the model file")
        merged = build(scenario.DeploymentParams, {**deployment_table, **overrides}, where)
        _check_schedule_times(where, merged, episode)
        changed = {k: getattr(merged, k) for k in overrides}
        variants.append((vname, changed))

    raw_sweep, raw_maps = data.get("sweep", {}), {}
    if isinstance(raw_sweep, dict):   # [sweep.maps.NAME]: two-parameter grids, parsed below
        raw_maps = raw_sweep.get("maps", {})
        raw_sweep = {k: v for k, v in raw_sweep.items() if k != "maps"}
    if not isinstance(raw_sweep, dict) or not raw_sweep:
        raise TaskError(f"{name}: [sweep]: declare at least one swept deployment parameter")
    sweep = []
    numeric = {f.name for f in dataclasses.fields(scenario.DeploymentParams) if f.type in ("float", float)}
    for param, values in raw_sweep.items():
        where = f"{name}: [sweep] {param}"
        if param not in numeric:
            raise TaskError(f"{where}: not a numeric deployment parameter (known: {', '.join(sorted(numeric))})")
        if not isinstance(values, list) or len(values) < 2 or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            raise TaskError(f"{where} = {values!r}: expected a list of at least two numbers")
        for v in values:
            build(scenario.DeploymentParams, {**deployment_table, param: v}, f"{where} value")
        sweep.append((param, tuple(float(v) for v in values)))
    maps = _shift_maps(name, raw_maps, dict(sweep), scenario, deployment_table)

    return Task(id=task_id, scenario=data["scenario"], title=str(data.get("title", task_id)),
                path=path, episode=episode, training=training, deployment=deployment,
                objective=objective, policy=policy, surrogate=surrogate, adapter=adapter,
                variants=tuple(variants), sweep=tuple(sweep), raw=data, maps=maps, bench=bench)


def _check_schedule_times(where: str, params, episode) -> None:
    """Every scheduled change falls inside the episode (mjadapt.scenarios.schedule)."""
    end = episode.steps * episode.dt
    for i, change in enumerate(getattr(params, "schedule", ())):
        if change.time_s >= end:
            raise TaskError(f"{where} schedule[{i}] time_s = {change.time_s!r}: must be before the "
                            f"episode's end ({episode.steps} steps of {episode.dt:g} s = {end:g} s)")


def _check_table_name(file: str, table: str, kind: str, value: str) -> None:
    """A name declared as a table key (a variant, a map) follows the one name pattern."""
    try:
        check_name(kind, value)
    except TaskError as err:
        raise TaskError(f"{file}: [{table}]: {err}") from None


def _shift_maps(name: str, raw: Any, sweep: dict, scenario, deployment_table: dict) -> tuple[ShiftMap, ...]:
    """``[sweep.maps.NAME] x = "p", y = "q"`` (values: the [sweep] lists of p and q, or
    ``x_values`` / ``y_values``), checked like the one-parameter sweep."""
    if not isinstance(raw, dict):
        raise TaskError(f"{name}: [sweep] maps = {raw!r}: expected tables [sweep.maps.NAME]")
    out = []
    for mname, spec in raw.items():
        where = f"{name}: [sweep.maps.{mname}]"
        _check_table_name(name, "sweep.maps", "map", mname)
        if not isinstance(spec, dict):
            raise TaskError(f"{where} = {spec!r}: expected a table with x and y")
        unknown = set(spec) - {"x", "y", "x_values", "y_values"}
        if unknown:
            raise TaskError(f"{where}: unknown key {sorted(unknown)[0]!r} (known: x, x_values, y, y_values)")
        axes = []
        for axis in ("x", "y"):
            param = spec.get(axis)
            if param not in sweep:
                raise TaskError(f"{where} {axis} = {param!r}: must name a swept parameter "
                                f"(known: {', '.join(sweep)})")
            values = spec.get(f"{axis}_values", list(sweep[param]))
            if not isinstance(values, list) or len(values) < 2 or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
                raise TaskError(f"{where} {axis}_values = {values!r}: expected a list of at least two numbers")
            for v in values:
                build(scenario.DeploymentParams, {**deployment_table, param: v}, f"{where} {axis}_values")
            axes.append((param, tuple(sorted(float(v) for v in values))))
        if axes[0][0] == axes[1][0]:
            raise TaskError(f"{where}: x and y name the same parameter {axes[0][0]!r}")
        out.append(ShiftMap(mname, axes[0][0], axes[1][0], axes[0][1], axes[1][1]))
    return tuple(out)
