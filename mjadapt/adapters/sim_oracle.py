"""``sim-oracle``: greedy tracking on the real MuJoCo model. It cheats.

Each candidate action is held for H steps (``@H``) on the real MuJoCo model
from the live environment's current state, without process noise, all
candidates of a search round at once through ``mujoco.rollout``
(:mod:`mjadapt.rollout`; the live env is not touched); the candidate with the lowest objective wins (grid search with
refinement). No surrogate can beat this greedy limit except by luck, so it is
the physical ceiling for greedy tracking at that horizon, not a method a real
system could run. The old ``sim-oracle-lookahead`` is ``sim-oracle@10``.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Decision, Objective, Optimiser, StepInput
from mjadapt.adapters.search import grid_search
from mjadapt.rollout import Rollout, StateDependentControls


class SimOracleAdapter(Optimiser):
    id = "sim-oracle"
    model = "sim"
    needs_surrogates = False
    needs_env = True
    batched = True  # False: step the live env candidate by candidate (the reference path)

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        env = step.env
        ro = self._rollout(env) if self.batched and hasattr(env, "physics") else None
        if ro is not None:  # batched through mujoco.rollout (mjadapt.rollout)
            last = [objective.horizon - 1]

            def cost(actions: np.ndarray) -> np.ndarray:
                held = np.repeat(actions[:, None, :], objective.horizon, axis=1)
                return objective.terminal(ro.next_states(held, steps=last)[:, -1], actions)
        else:
            cost = stepping_cost(env, objective, len(step.state))

        points = max(11, self.context.task.adapter.grid_points // 5)
        box = self.box(step)
        res = grid_search(cost, box.low, box.high, points,
                          refine_rounds=2, refine_points=7, max_points=2_000)
        return Decision(res.action, info={"evaluations": res.evaluations})

    def _rollout(self, env):
        """One Rollout per live env (a run gives each method a fresh env)."""
        if getattr(self, "_ro_env", None) is not env:
            if getattr(self, "_ro", None) is not None:
                self._ro.close()
            try:
                self._ro = Rollout(env)
            except StateDependentControls:  # step the env instead
                self._ro = None
            self._ro_env = env
        return self._ro


def stepping_cost(env, objective: Objective, n: int):
    """The same cost by stepping the live env candidate by candidate (snapshot/restore)."""
    snap = env.snapshot()

    def cost(actions: np.ndarray) -> np.ndarray:
        finals = np.empty((len(actions), n))
        with env.noise_free():
            for i, a in enumerate(actions):
                env.restore(snap)
                for _ in range(objective.horizon):
                    finals[i] = env.step(a).observation["state"]
        env.restore(snap)
        return objective.terminal(finals, actions)

    return cost
