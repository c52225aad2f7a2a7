"""Gymnasium view of both environments of every task: ``gymnasium.make("mjadapt/car-deploy-v0")``.

Ids: ``mjadapt/<task>-<variant>-v0`` is the MuJoCo deployment environment of a variant;
``mjadapt/<task>-training-v0`` is the analytic training model (it has no variants).
Registration (on ``import mjadapt``) reads only the task files' ids and variant names,
so it imports neither torch nor MuJoCo; they load when an environment is made.

A thin native wrapper of the dm_env environments (shimmy's DmControlCompatibilityV0
expects a dm_control composer/control environment and the training model is neither):
observations are a Dict of float64 Boxes (``state`` plus the scenario's extras), the
reward is the negative stage cost of the task's objective, episodes end by truncation
at the task horizon (``max_episode_steps`` is not used: the environment counts itself).
``info["cost"]`` is the sum of the safety constraints' indicator costs of the new state
(Safety-Gymnasium's cost signal; ``info["costs"]`` per constraint, see :func:`constraint_costs`).

``gymnasium.make_vec(id, num_envs=N)`` is gymnasium's SyncVectorEnv of N such
environments (``vectorization_mode="async"``: one process each), autoreset mode
NEXT_STEP, declared in the vector env's ``metadata["autoreset_mode"]``: the step after a
truncation returns the reset observation with reward 0 and cost 0. No native vector
entry point: the MuJoCo physics steps per environment anyway, and batching the reward's
torch call (about 30 % of a car step, measured) is all a native one could save.
"""

from __future__ import annotations

import tomllib
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from mjadapt.scenarios import make_env, scenario_module
from mjadapt.tasks import load_task, task_files

NAMESPACE = "mjadapt"
TRAINING = "training"


def env_id(task_id: str, variant: str | None) -> str:
    """``mjadapt/<task>-<variant>-v0``; ``variant=None`` names the training environment."""
    return f"{NAMESPACE}/{task_id}-{variant or TRAINING}-v0"


def registered_ids() -> dict[str, dict]:
    """Every id with the keyword arguments of :class:`MjadaptEnv` (from the task files only)."""
    ids: dict[str, dict] = {}
    for path in task_files():
        try:
            variants = list(tomllib.loads(path.read_text()).get("variants", {}))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
            continue  # a broken task file is reported when it is used, not on import
        ids[env_id(path.stem, None)] = {"task": str(path), "env": "training"}
        for v in variants:
            ids[env_id(path.stem, v)] = {"task": str(path), "env": "deployment", "variant": v}
    return ids


def register_all() -> list[str]:
    """Register every task x variant x environment with gymnasium (idempotent)."""
    done = []
    for gid, kwargs in registered_ids().items():
        if gid not in gymnasium.registry:
            gymnasium.register(id=gid, entry_point="mjadapt.gym:MjadaptEnv", kwargs=kwargs,
                               disable_env_checker=False)
        done.append(gid)
    return done


def _box(spec) -> spaces.Box:
    shape = tuple(spec.shape)
    return spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float64)


def constraint_costs(task, observation: dict) -> dict[str, float]:
    """Cost of each safety constraint at an observation (1.0 violated, 0.0 not).

    From the task's declared constraints when it has them (``task.safety.costs``, the
    ``[safety]`` table), else from the scenario's own ``constraint_costs(task, observation)``
    (cruise: collision and the safe distance, from the gap), else none."""
    declared = getattr(getattr(task, "safety", None), "costs", None)
    if declared is not None:
        return {k: float(v) for k, v in declared(observation).items()}
    own = getattr(scenario_module(task.scenario), "constraint_costs", None)
    return {} if own is None else {k: float(v) for k, v in own(task, observation).items()}


class MjadaptEnv(gymnasium.Env):
    """One mjadapt environment (deployment variant or training model) as a gymnasium.Env."""

    metadata = {"render_modes": [], "autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, task: str, env: str = "deployment", variant: str | None = None,
                 steps: int | None = None, render_mode: str | None = None):
        self.task = load_task(task)
        self._env = make_env(self.task, env, variant, seed=0, steps=steps)
        obs_spec = self._env.observation_spec()
        self.observation_space = spaces.Dict({k: _box(s) for k, s in obs_spec.items()})
        a = self._env.action_spec()
        self.action_space = spaces.Box(np.asarray(a.minimum, np.float64), np.asarray(a.maximum, np.float64),
                                       shape=tuple(a.shape), dtype=np.float64)
        self.render_mode = render_mode

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        # each episode's process noise: from ``seed``, else drawn from the seeded np_random
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(2 ** 31 - 1))
        if hasattr(self._env, "physics"):  # MuJoCo deployment: the task's noise stream
            self._env.task.random = np.random.RandomState(episode_seed)
        else:  # analytic training model: reset() seeds its generator from .seed
            self._env.seed = episode_seed
        ts = self._env.reset()
        return self._obs(ts.observation), self._info(ts.observation)

    def step(self, action):
        ts = self._env.step(np.asarray(action, dtype=np.float64))
        if ts.first():   # dm_env restarted: stepped before reset() or past the episode's end
            raise gymnasium.error.ResetNeeded("the episode has ended (or not begun): call reset() "
                                              "before step()")
        truncated = bool(ts.last() and ts.discount != 0.0)
        terminated = bool(ts.last() and ts.discount == 0.0)
        return self._obs(ts.observation), float(ts.reward), terminated, truncated, self._info(ts.observation)

    def _info(self, observation: dict) -> dict:
        """The constraints' costs of the state just returned (also at reset, so a vector env's
        autoreset step carries them too)."""
        costs = constraint_costs(self.task, observation)
        return {"cost": float(sum(costs.values())), "costs": costs}

    def _obs(self, observation: dict) -> dict[str, np.ndarray]:
        return {k: np.asarray(observation[k], dtype=np.float64).reshape(self.observation_space[k].shape)
                for k in self.observation_space.spaces}

    @property
    def dm_env(self):
        """The wrapped dm_env environment (snapshot/restore, noise_free)."""
        return self._env
