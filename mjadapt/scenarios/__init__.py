"""Scenario registry and the two environment factories.

Each scenario lives in one module (like dm_control's suite domains); a task file names
its scenario, and these factories build either environment of it. A task file's
``scenario`` is a built-in id (:data:`SCENARIOS`) or the dotted path of any importable
module that defines :data:`REQUIRED` (``scenario = "mypkg.toy_scenario"``), so a new
scenario needs no edit of mjadapt.
"""

from __future__ import annotations

from typing import Any

from mjadapt.scenarios.registry import ENVIRONMENTS, REQUIRED, SCENARIOS, scenario_module, scenario_tables

__all__ = ["ENVIRONMENTS", "REQUIRED", "SCENARIOS", "scenario_module", "scenario_tables", "training_model",
           "policy_observation",
           "policy_input_size", "make_training_env", "make_deployment_env", "make_env"]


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
