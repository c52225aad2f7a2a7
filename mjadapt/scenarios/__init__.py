"""Scenario registry and the two environment factories.

Each scenario lives in one module (like dm_control's suite domains); a task file names
its scenario, and these factories build either environment of it. A task file's
``scenario`` is a built-in id (:data:`SCENARIOS`) or the dotted path of any importable
module that defines :data:`REQUIRED` (``scenario = "mypkg.toy_scenario"``), so a new
scenario needs no edit of mjadapt.
"""

from __future__ import annotations

import importlib
import weakref
from types import ModuleType
from typing import Any

from mjadapt.cache import one_line
from mjadapt.schema import TaskError

#: Built-in scenario ids and their modules.
SCENARIOS = {"car": "mjadapt.scenarios.car", "linear-car": "mjadapt.scenarios.linear_car",
             "cruise": "mjadapt.scenarios.cruise"}
#: What every scenario module defines: the state layout, the three parameter tables of a
#: task file, the analytic training model and its cost, the MuJoCo model and its dm_control task.
REQUIRED = ("STATE_NAMES", "TrainingParams", "DeploymentParams", "ObjectiveParams", "TrainingModel",
            "policy_cost", "make_physics", "DeploymentTask")
ENVIRONMENTS = ("deployment", "training")
_KNOWN = f"known: {', '.join(SCENARIOS)}; or the dotted path of a scenario module"
#: Modules already checked for REQUIRED (the environments look their scenario up every step).
_COMPLETE: weakref.WeakSet[ModuleType] = weakref.WeakSet()


def scenario_module(name: str) -> ModuleType:
    """The module of scenario ``name`` (a built-in id or a module path); one-line TaskError
    if it does not import or lacks a :data:`REQUIRED` name."""
    path = SCENARIOS.get(name) if isinstance(name, str) else None
    if path is None:
        if not isinstance(name, str) or not all(part.isidentifier() for part in name.split(".")):
            raise TaskError(f"unknown scenario ({_KNOWN})")
        path = name
    try:
        module = importlib.import_module(path)
    except (ImportError, SyntaxError) as err:
        if isinstance(err, ModuleNotFoundError) and (err.name == path or path.startswith(f"{err.name}.")):
            raise TaskError(f"unknown scenario ({_KNOWN}; no module {err.name!r} is importable)") from None
        raise TaskError(f"scenario module {path!r} does not import: "
                        f"{err.__class__.__name__}: {one_line(err)}") from None
    if module not in _COMPLETE:
        missing = [n for n in REQUIRED if not hasattr(module, n)]
        if missing:
            raise TaskError(f"scenario module {path!r} lacks {', '.join(missing)} "
                            f"(a scenario module defines {', '.join(REQUIRED)})")
        _COMPLETE.add(module)
    return module


def training_model(task: Any):
    """The analytic training model of ``task`` (torch, batched)."""
    return scenario_module(task.scenario).TrainingModel(task, task.training)


def policy_observation(task: Any, params: Any):
    """pi*'s input as a function of task states (numpy or torch, (..., n) -> (..., k)).

    A scenario whose policy reads something other than state components (cruise: v_err
    from the set speed of ``params``' environment) defines ``policy_observation(task,
    params, states)``; otherwise pi* reads the task's ``policy_inputs``.
    """
    own = getattr(scenario_module(task.scenario), "policy_observation", None)
    if own is not None:
        return lambda states: own(task, params, states)
    idx = task.episode.policy_indices
    return lambda states: states[..., idx]


def policy_input_size(task: Any) -> int:
    """How many numbers pi* reads."""
    names = getattr(scenario_module(task.scenario), "POLICY_OBSERVATION", None)
    return len(names) if names is not None else len(task.episode.policy_indices)


def make_training_env(task: Any, seed: int = 0, steps: int | None = None):
    # lazy: base loads torch and MuJoCo, and the task loader (gym registration) imports this package
    from mjadapt.scenarios.base import AnalyticEnvironment

    return AnalyticEnvironment(task, training_model(task), seed=seed, steps=steps)


def make_deployment_env(task: Any, variant: str | None = None, seed: int = 0,
                        steps: int | None = None, params: Any = None):
    """The MuJoCo deployment environment of a variant (or of explicit ``params``)."""
    from mjadapt.scenarios.base import DeploymentEnvironment  # lazy: as in make_training_env

    module = scenario_module(task.scenario)
    params = params if params is not None else task.variant(variant).deployment
    physics = module.make_physics(task, params)
    n_sub = max(1, int(round(task.episode.dt / params.physics_timestep)))
    physics.model.opt.timestep = task.episode.dt / n_sub  # substeps tile the control step exactly
    return DeploymentEnvironment(physics, module.DeploymentTask(task, params, seed=seed),
                                 steps=steps or task.episode.steps, n_sub_steps=n_sub)


def make_env(task: Any, env: str = "deployment", variant: str | None = None, seed: int = 0,
             steps: int | None = None):
    if env == "training":
        return make_training_env(task, seed=seed, steps=steps)
    if env == "deployment":
        return make_deployment_env(task, variant, seed=seed, steps=steps)
    raise ValueError(f"unknown env {env!r} (known: {', '.join(ENVIRONMENTS)})")
