"""What every scenario provides, and the two dm_env environments built on it.

A scenario module (``car.py``, ``linear_car.py``, ``cruise.py``) declares:

* ``STATE_NAMES``/``ACTION_NAMES`` and the parameter dataclasses
  ``TrainingParams``, ``DeploymentParams`` and ``ObjectiveParams``;
* ``TrainingModel`` (a :class:`TrainingModel`): the paper's analytic model in
  torch, batched and differentiable, used to train pi* and to roll out tau_opt;
* ``policy_cost(task, states, actions, extras)``: the objective pi* minimises;
  optionally ``stage_cost(task, state, action, next_state, last)``, its per-step term
  (default: ``policy_cost`` of the one-step rollout, see :func:`stage_cost`);
* ``make_physics(task, params)`` and ``DeploymentTask`` (a :class:`DeploymentTask`):
  the MuJoCo deployment model built from the MJCF file with ``dm_control.mjcf``.

Both environments expose the same observation dict: ``state`` (the task's
state vector, what tau_opt and the surrogates live in) plus scenario extras
(e.g. the cruise gap), and both can ``snapshot()``/``restore()`` for the
one-step-ahead oracle.

Both follow the dm_env contract (``dm_env.test_utils.EnvironmentTestMixin``):
``step()`` on a fresh environment or after a LAST step starts a new episode
(FIRST), an episode has exactly ``steps`` transitions, the specs never reset, and
the reward is the negative stage cost of the task's objective.
"""

from __future__ import annotations

import abc
import contextlib
import math
from typing import Any

import dm_env
import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.rl import control
from dm_env import specs

from mjadapt import lazy
from mjadapt.scenarios import schedule
from mjadapt.scenarios.registry import scenario_module

torch = lazy.module("torch")  # the training models' only: a MuJoCo-only use (a model check) never imports it

ENV_SEED_OFFSET = 1_000_003  # tau_opt uses the policy's reference seed; runs draw other noise


class TrainingModel(abc.ABC):
    """A batched, differentiable analytic model in torch.

    The model keeps a *full* internal state (e.g. both cars' positions for the
    cruise scenario) and maps it to the task's state vector with ``observe``.
    """

    full_dim: int
    noise_dim: int

    def __init__(self, task: Any, params: Any):
        self.task = task
        self.params = params
        self.dt = task.episode.dt

    @abc.abstractmethod
    def initial(self, batch: int, initial_state: torch.Tensor | None = None) -> torch.Tensor:
        """Full states (batch, full_dim) for the task's initial state."""

    @abc.abstractmethod
    def step(self, full: torch.Tensor, action: torch.Tensor, k: int,
             noise: torch.Tensor | None) -> torch.Tensor:
        """Next full state after step ``k`` with standard-normal ``noise`` (or none)."""

    @abc.abstractmethod
    def observe(self, full: torch.Tensor) -> torch.Tensor:
        """The task's state vector (batch, n) of full states."""

    def policy_observation(self, full: torch.Tensor) -> torch.Tensor:
        """pi*'s input (batch, k) of full states: the task's ``policy_inputs`` of the state
        unless the scenario computes an observation of its own (cruise: v_err)."""
        return self.observe(full)[:, self.task.episode.policy_indices]

    def extras(self, full: torch.Tensor, k: int) -> dict[str, torch.Tensor]:
        """Scenario quantities beside the state (e.g. gap, safe gap)."""
        return {}

    def sample_noise(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        return torch.randn(batch, self.noise_dim, generator=generator, dtype=torch.float64)


def zoh_matrices(lag: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order hold of [x, v, a] with x' = v, v' = a, a' = (u - a)/lag over ``dt``.

    The paper's linear car and each ACC car are this system (a first-order
    acceleration lag followed by two integrators)."""
    e = math.exp(-dt / lag)
    a13 = lag * (dt - lag * (1 - e))
    a23 = lag * (1 - e)
    A = np.array([[1, dt, a13], [0, 1, a23], [0, 0, e]])
    B = np.array([dt * dt / 2 - a13, dt - a23, 1 - e])
    return A, B


def stage_cost(task: Any, state: np.ndarray, action: np.ndarray, next_state: np.ndarray,
               last: bool = False) -> float:
    """The objective's cost of one transition (the environments' reward is its negative).

    A scenario may define its own ``stage_cost``; otherwise it is ``policy_cost`` of the
    one-step rollout (s_t, a_t, s_t+1): the running cost of that step. Terms on action
    changes (rates) are not per-transition and are left out.
    """
    module = scenario_module(task.scenario)
    own = getattr(module, "stage_cost", None)
    if own is not None:
        return float(own(task, state, action, next_state, last))
    states = torch.as_tensor(np.stack([state, next_state]), dtype=torch.float64)[None]
    actions = torch.as_tensor(np.asarray(action, dtype=np.float64).reshape(1, 1, -1))
    with torch.no_grad():
        return float(module.policy_cost(task, states, actions, None)[0])


def require_activation(model: Any, names: tuple[str, ...]) -> None:
    """ValueError unless each named actuator of the compiled MjModel has an activation
    (``dyntype="filter"``): the scenarios read a first-order lag's state from it."""
    lags = (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))
    for name in names:
        if int(model.actuator_dyntype[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)]) not in lags:
            raise ValueError(f'actuator {name!r} must have dyntype="filter" (its activation is the lagged '
                             f'acceleration)')


def clip_action(task: Any, action: np.ndarray) -> np.ndarray:
    low = np.asarray(task.episode.action_low)
    high = np.asarray(task.episode.action_high)
    return np.clip(np.asarray(action, dtype=np.float64).reshape(low.shape), low, high)


def _state_specs(task: Any, extras: dict[str, Any]) -> dict[str, specs.Array]:
    n = len(task.episode.state_names)
    out = {"state": specs.Array((n,), np.float64, "state")}
    for key, value in extras.items():
        out[key] = specs.Array(np.shape(value), np.float64, key)
    return out


def _action_spec(task: Any) -> specs.BoundedArray:
    ep = task.episode
    return specs.BoundedArray((len(ep.action_names),), np.float64, np.asarray(ep.action_low),
                              np.asarray(ep.action_high), name=",".join(ep.action_names))


class AnalyticEnvironment(dm_env.Environment):
    """The training model behind the dm_env interface (one episode, numpy in/out)."""

    def __init__(self, task: Any, model: TrainingModel, seed: int = 0, steps: int | None = None):
        self.task = task
        self.model = model
        self.seed = seed
        self.steps = steps or task.episode.steps
        self.noise_enabled = True
        self._generator = torch.Generator()
        self._full: torch.Tensor | None = None
        self._k = 0
        self._reset_next_step = False
        self._spec = None

    @property
    def params(self) -> Any:
        """The training parameters this environment runs with."""
        return self.model.params

    def reset(self) -> dm_env.TimeStep:
        self._generator.manual_seed(ENV_SEED_OFFSET + self.seed)  # never the tau_opt noise stream
        self._full = self.model.initial(1)
        self._k = 0
        self._reset_next_step = False
        return dm_env.restart(self._observation())

    def step(self, action) -> dm_env.TimeStep:
        if self._full is None or self._reset_next_step:
            return self.reset()
        a = torch.as_tensor(clip_action(self.task, action), dtype=torch.float64)[None]
        noise = self.model.sample_noise(1, self._generator)
        if not self.noise_enabled:
            noise = torch.zeros_like(noise)
        prev = self._state if self.noise_enabled else None
        with torch.no_grad():
            self._full = self.model.step(self._full, a, self._k, noise)
        self._k += 1
        obs = self._observation()
        last = self._k >= self.steps
        reward = 0.0 if prev is None else -stage_cost(self.task, prev, a[0].numpy(), obs["state"], last)
        if last:
            self._reset_next_step = True
            return dm_env.truncation(reward, obs)
        return dm_env.transition(reward, obs)

    def _observation(self, full: torch.Tensor | None = None, k: int | None = None) -> dict[str, np.ndarray]:
        full = self._full if full is None else full
        k = self._k if k is None else k
        with torch.no_grad():
            obs = {"state": self.model.observe(full)[0].numpy().copy()}
            for key, value in self.model.extras(full, k).items():
                obs[key] = np.asarray(value[0].numpy(), dtype=np.float64)
        if full is self._full:
            self._state = obs["state"]
        return obs

    def observation_spec(self):
        if self._spec is None:  # from a scratch initial state: asking for specs never resets
            with torch.no_grad():
                scratch = self._observation(self.model.initial(1), 0)
            self._spec = _state_specs(self.task, {k: v for k, v in scratch.items() if k != "state"})
        return self._spec

    def action_spec(self):
        return _action_spec(self.task)

    @property
    def time(self) -> float:
        return self._k * self.task.episode.dt

    def snapshot(self) -> Any:
        return (self._full.clone(), self._k, self._generator.get_state())

    def restore(self, snap: Any) -> None:
        full, k, gen = snap
        self._full, self._k = full.clone(), k
        self._generator.set_state(gen)
        self._reset_next_step = False
        self._observation()  # the state the next reward starts from

    @contextlib.contextmanager
    def noise_free(self):
        """The oracles' probe mode: no process noise, and no reward (0.0; probes read states)."""
        old, self.noise_enabled = self.noise_enabled, False
        try:
            yield self
        finally:
            self.noise_enabled = old


class Physics(dm_mujoco.Physics):
    """dm_control Physics whose reset leaves every derived quantity current.

    dm_control's ``after_reset`` runs ``mj_forward`` with actuation disabled,
    which leaves ``actuator_velocity`` at 0; the legacy step then starts with
    ``mj_step2`` on that stale value, so on the first substep after a reset or a
    ``restore`` velocity-dependent actuators (the car's wheel servos: an 8.5 kN m
    kick, a 0.08 m/s bump) see a body at rest and a restored step differs from
    the original. Every scenario's Physics derives from this one.
    """

    def after_reset(self):
        self.forward()


class DeploymentTask(control.Task):
    """Shared MuJoCo task logic: clip the action, step, add the declared noise.

    Subclasses implement ``reset_physics``, ``apply_action`` (write controls),
    ``state`` (physics -> task state vector), ``add_noise`` and optionally
    ``extras``, ``update`` (task-side integrators) and ``get/set_task_state``.
    """

    #: Whether ``apply_action``'s controls depend on the control-step index ``k`` (e.g. a
    #: scripted lead car). False lets batched rollouts write one held action's controls once
    #: (:mod:`mjadapt.rollout`, which checks the claim on two steps); True is always correct.
    step_dependent_controls: bool = True

    def __init__(self, task: Any, params: Any, seed: int = 0):
        self.random = np.random.RandomState(seed)
        self.task = task
        self.declared = params      # with its schedule; ``params``: those in force (follow_schedule)
        self.params = params
        self.noise_enabled = True
        self.k = 0

    # -- scenario hooks -------------------------------------------------------------
    def reset_physics(self, physics) -> None:
        """Put the physics in the task's initial state."""
        raise NotImplementedError

    def apply_action(self, action: np.ndarray, physics) -> None:
        raise NotImplementedError

    def state(self, physics) -> np.ndarray:
        raise NotImplementedError

    def add_noise(self, physics) -> None:
        """Perturb the physics state with the declared process noise."""

    def apply_parameters(self, physics) -> None:
        """Write the scenario's SCHEDULABLE parameters of ``self.params`` into the built model
        (those it reads from ``self.params`` at every step need nothing here)."""

    def follow_schedule(self, physics) -> None:
        """Put the parameters scheduled for the current step in force, in the physics too
        (mjadapt.scenarios.schedule). Called by the live environment before each step and at
        reset, never by the oracles' look-ahead, which sees the physics as it is now."""
        if not getattr(self.declared, "schedule", ()):
            return
        now = schedule.at(self.declared, self.k * self.task.episode.dt)
        if now != self.params:
            self.params = now
            self.apply_parameters(physics)

    def extras(self, physics) -> dict[str, np.ndarray]:
        return {}

    def get_task_state(self) -> Any:
        return None

    def set_task_state(self, value: Any) -> None:
        pass

    # -- control.Task ---------------------------------------------------------------
    def initialize_episode(self, physics) -> None:
        self.k = 0
        self.follow_schedule(physics)
        self.reset_physics(physics)
        physics.forward()

    def before_step(self, action, physics) -> None:
        a = clip_action(self.task, action)
        self._transition = (np.asarray(self.state(physics), dtype=np.float64), a) if self.noise_enabled else None
        self.apply_action(a, physics)

    def after_step(self, physics) -> None:
        if self.noise_enabled:
            self.add_noise(physics)
            physics.forward()
        self.k += 1
        self.update(physics)

    def update(self, physics) -> None:
        """Task-side bookkeeping after each control step (default: nothing)."""

    def get_observation(self, physics) -> dict[str, np.ndarray]:
        obs = {"state": np.asarray(self.state(physics), dtype=np.float64)}
        obs.update({k: np.asarray(v, dtype=np.float64) for k, v in self.extras(physics).items()})
        return obs

    def get_reward(self, physics) -> float:
        """Negative stage cost of the step just taken (0.0 on a probe, see ``noise_free``)."""
        transition = getattr(self, "_transition", None)
        if transition is None:
            return 0.0
        prev, a = transition
        last = self.k >= getattr(self, "steps", float("inf"))
        return -stage_cost(self.task, prev, a, np.asarray(self.state(physics), dtype=np.float64), last)

    def action_spec(self, physics):
        return _action_spec(self.task)


class DeploymentEnvironment(control.Environment):
    """dm_control Environment with snapshot/restore and a noise-free mode."""

    def __init__(self, physics, task: DeploymentTask, steps: int, n_sub_steps: int):
        super().__init__(physics, task, time_limit=float("inf"), n_sub_steps=n_sub_steps,
                         flat_observation=False)
        self.steps = steps
        task.steps = steps  # the task's reward adds terminal costs on the last step
        self._k = 0

    @property
    def params(self) -> Any:
        """The deployment parameters this environment runs with."""
        return self.task.params

    def reset(self) -> dm_env.TimeStep:
        self._k = 0
        return super().reset()

    def step(self, action) -> dm_env.TimeStep:
        if not self._reset_next_step:   # parameters scheduled for this step (schedule.py)
            self.task.follow_schedule(self.physics)
        ts = super().step(action)  # a fresh env or one past LAST resets here (FIRST)
        if ts.first():
            return ts
        self._k += 1
        if self._k >= self.steps:
            self._reset_next_step = True
            return dm_env.truncation(ts.reward, ts.observation)
        return ts

    def snapshot(self) -> Any:
        return (self.physics.get_state().copy(), self.physics.data.act.copy(),
                self.physics.data.time, self._k, self.task.k, self.task.get_task_state(),
                self.task.random.get_state())

    def restore(self, snap: Any) -> None:
        state, act, time, k, task_k, task_state, rng = snap
        with self.physics.reset_context():
            self.physics.set_state(state)
            self.physics.data.act[:] = act
            self.physics.data.time = time
        self._k, self.task.k = k, task_k
        self.task.set_task_state(task_state)
        self.task.random.set_state(rng)
        self._reset_next_step = False

    @contextlib.contextmanager
    def noise_free(self):
        """The oracles' probe mode: no process noise, and no reward (0.0; probes read states)."""
        old, self.task.noise_enabled = self.task.noise_enabled, False
        try:
            yield self
        finally:
            self.task.noise_enabled = old

    @property
    def time(self) -> float:
        return self._k * self.task.task.episode.dt
