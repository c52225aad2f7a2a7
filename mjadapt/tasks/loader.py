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

from mjadapt.safety.spec import parse_safety
from mjadapt.scenarios import scenario_tables
from mjadapt.schema import TaskError, build, check_name, show
from mjadapt.tasks.files import TASK_PATH_VAR, find_task_file, is_task_path, resolve_mjcf, task_ids
from mjadapt.tasks.model import DEFAULT_VARIANT, ShiftMap, Task, check_tracking
from mjadapt.tasks.physics import check_physics
from mjadapt.tasks.specs import AdapterSpec, BenchSpec, EpisodeSpec, PolicySpec, SurrogateSpec, TrackingSpec


def load_task(task_id: str | Path) -> Task:
    """A task by id (searched on :func:`task_path`) or by the path of a task file."""
    spec = str(task_id)
    if is_task_path(spec):
        path = Path(spec).expanduser()
        if not path.is_file():
            raise TaskError(f"{spec}: no such task file")
        return load_task_file(path)
    check_name("task", spec)
    path = find_task_file(spec)
    if path is not None:
        return load_task_file(path)
    raise TaskError(f"unknown task {show(spec)} (known: {', '.join(task_ids())}; "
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
    except RecursionError:   # arrays or inline tables nested thousands deep
        raise TaskError(f"{name}: not valid TOML: nested too deeply") from None

    known = {"id", "scenario", "title", "episode", "training", "deployment", "objective",
             "policy", "surrogate", "adapter", "bench", "variants", "sweep", "safety"}
    for key in data:
        if key not in known:
            raise TaskError(f"{name}: unknown key {show(key)} (known: {', '.join(sorted(known))})")
    for key in ("id", "scenario", "episode", "training", "deployment", "surrogate"):
        if key not in data:
            raise TaskError(f"{name}: missing field {show(key)}")
    task_id = data["id"]
    if isinstance(task_id, str):
        try:
            check_name("id", task_id)
        except TaskError as err:
            raise TaskError(f"{name}: {err}") from None
    if task_id != path.stem:
        raise TaskError(f"{name}: id = {show(task_id)}: must equal the file name {show(path.stem)}")
    if not isinstance(data.get("title", ""), str):
        raise TaskError(f"{name}: title = {show(data['title'])}: expected a string")
    try:
        scenario = scenario_tables(data["scenario"])
    except TaskError as err:
        raise TaskError(f"{name}: scenario = {show(data['scenario'])}: {err}") from None

    episode = build(EpisodeSpec, data["episode"], f"{name}: [episode]")
    if tuple(episode.state_names) != tuple(scenario.STATE_NAMES):
        raise TaskError(f"{name}: [episode] state_names = {show(list(episode.state_names))}: "
                        f"scenario {show(data['scenario'])} observes {show(list(scenario.STATE_NAMES))}")
    training = build(scenario.TrainingParams, data["training"], f"{name}: [training]")

    def deployment_params(table: dict, where: str):
        """Deployment parameters, each in its range and feasible at the control step."""
        params = build(scenario.DeploymentParams, table, where)
        check_physics(episode, params, where)
        return params

    deployment = deployment_params(data["deployment"], f"{name}: [deployment]")
    resolve_mjcf(path, deployment.mjcf)
    _check_schedule_times(f"{name}: [deployment]", deployment, episode)
    raw_objective = data.get("objective", {})
    if not isinstance(raw_objective, dict):
        raise TaskError(f"{name}: [objective] = {show(raw_objective)}: expected a table")
    tracking_keys = {f.name for f in dataclasses.fields(TrackingSpec)}
    tracking = build(TrackingSpec, {k: v for k, v in raw_objective.items() if k in tracking_keys},
                     f"{name}: [objective]")
    check_tracking(data["scenario"], tracking.tracking, f"{name}: [objective] tracking")
    objective = build(scenario.ObjectiveParams,
                      {k: v for k, v in raw_objective.items() if k not in tracking_keys},
                      f"{name}: [objective]")
    policy = build(PolicySpec, data.get("policy", {}), f"{name}: [policy]")
    surrogate = build(SurrogateSpec, data["surrogate"], f"{name}: [surrogate]")
    adapter = build(AdapterSpec, data.get("adapter", {}), f"{name}: [adapter]")
    bench = build(BenchSpec, data.get("bench", {}), f"{name}: [bench]")
    safety = None
    if "safety" in data:
        safety = parse_safety(name, data["safety"], episode.state_names, episode.action_low,
                              episode.action_high, has_road=hasattr(scenario, "safety_road"))

    raw_variants = data.get("variants", {})
    if not isinstance(raw_variants, dict):
        raise TaskError(f"{name}: variants = {show(raw_variants)}: expected tables [variants.NAME]")
    for required in (DEFAULT_VARIANT, "nominal"):
        if required not in raw_variants:
            raise TaskError(f"{name}: [variants]: missing variant {show(required)}")
    deployment_table = dict(data["deployment"])
    variants = []
    for vname, overrides in raw_variants.items():
        where = f"{name}: [variants.{vname}]"
        _check_table_name(name, "variants", "variant", vname)
        if not isinstance(overrides, dict):
            raise TaskError(f"{where} = {show(overrides)}: expected a table")
        if "mjcf" in overrides:
            raise TaskError(f"{where} mjcf: a variant changes parameters, not the model file")
        merged = deployment_params({**deployment_table, **overrides}, where)
        _check_schedule_times(where, merged, episode)
        changed = {k: getattr(merged, k) for k in overrides}
        variants.append((vname, changed))

    for vname in bench.safety_variants:
        if vname not in raw_variants:
            raise TaskError(f"{name}: [bench] safety_variants: {vname!r} is not a declared variant "
                            f"(known: {', '.join(raw_variants)})")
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
            raise TaskError(f"{where} = {show(values)}: expected a list of at least two numbers")
        for v in values:
            deployment_params({**deployment_table, param: v}, f"{where} value")
        sweep.append((param, tuple(float(v) for v in values)))
    maps = _shift_maps(name, raw_maps, dict(sweep), deployment_params, deployment_table)

    task = Task(id=task_id, scenario=data["scenario"], title=str(data.get("title", task_id)),
                path=path, episode=episode, training=training, deployment=deployment,
                objective=objective, policy=policy, surrogate=surrogate, adapter=adapter,
                variants=tuple(variants), sweep=tuple(sweep), raw=data, maps=maps, bench=bench,
                safety=safety, tracking=tracking)
    for field_name in ("variants", "option_variants"):
        for vname in getattr(bench, field_name):
            try:
                task.variant(vname)
            except TaskError as err:
                raise TaskError(f"{name}: [bench] {field_name}: {err}") from None
    return task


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


def _shift_maps(name: str, raw: Any, sweep: dict, deployment_params,
                deployment_table: dict) -> tuple[ShiftMap, ...]:
    """``[sweep.maps.NAME] x = "p", y = "q"`` (values: the [sweep] lists of p and q, or
    ``x_values`` / ``y_values``), checked like the one-parameter sweep."""
    if not isinstance(raw, dict):
        raise TaskError(f"{name}: [sweep] maps = {show(raw)}: expected tables [sweep.maps.NAME]")
    out = []
    for mname, spec in raw.items():
        where = f"{name}: [sweep.maps.{mname}]"
        _check_table_name(name, "sweep.maps", "map", mname)
        if not isinstance(spec, dict):
            raise TaskError(f"{where} = {show(spec)}: expected a table with x and y")
        unknown = set(spec) - {"x", "y", "x_values", "y_values"}
        if unknown:
            raise TaskError(f"{where}: unknown key {show(sorted(unknown)[0])} (known: x, x_values, y, y_values)")
        axes = []
        for axis in ("x", "y"):
            param = spec.get(axis)
            if param not in sweep:
                raise TaskError(f"{where} {axis} = {show(param)}: must name a swept parameter "
                                f"(known: {', '.join(sweep)})")
            values = spec.get(f"{axis}_values", list(sweep[param]))
            if not isinstance(values, list) or len(values) < 2 or not all(
                    isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
                raise TaskError(f"{where} {axis}_values = {show(values)}: expected a list of at least two numbers")
            for v in values:
                deployment_params({**deployment_table, param: v}, f"{where} {axis}_values")
            axes.append((param, tuple(sorted(float(v) for v in values))))
        if axes[0][0] == axes[1][0]:
            raise TaskError(f"{where}: x and y name the same parameter {show(axes[0][0])}")
        out.append(ShiftMap(mname, axes[0][0], axes[1][0], axes[0][1], axes[1][1]))
    return tuple(out)
