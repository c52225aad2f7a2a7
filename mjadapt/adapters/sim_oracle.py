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
from mjadapt.adapters.search import grid_search, lattice_search
from mjadapt.rollout import Rollout, StateDependentControls


class SimOracleAdapter(Optimiser):
    id = "sim-oracle"
    model = "sim"
    needs_surrogates = False
    needs_env = True
    batched = True  # False: step the live env candidate by candidate (the reference path)

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        dense = self.context.task.adapter.oracle_search == "dense"
        box = self.box(step)
        res = self.search(self.cost(step, objective), box.low, box.high, dense=dense)
        return Decision(res.action, info={"evaluations": res.evaluations})

    def cost(self, step: StepInput, objective: Objective):
        """The objective of a batch of held candidates (B, m) -> (B,) on the real model."""
        env = step.env
        ro = self._rollout(env) if self.batched and hasattr(env, "physics") else None
        if ro is None:
            return stepping_cost(env, objective, len(step.state))
        last = [objective.horizon - 1]   # batched through mujoco.rollout (mjadapt.rollout)

        def cost(actions: np.ndarray) -> np.ndarray:
            held = np.repeat(actions[:, None, :], objective.horizon, axis=1)
            return objective.terminal(ro.next_states(held, steps=last)[:, -1], actions)
        return memoised(cost)

    def search(self, cost, low, high, dense: bool = False):
        """The grid of ``grid_points // 5`` per dimension and two 7-point refinements, each
        mesh's argmin found exhaustively (``dense``) or by descent (:func:`lattice_search`,
        ~2.5x fewer rollouts; the task's ``oracle_search``). Both give the same action wherever
        each round's cost is unimodal on its mesh, true of the smooth contact-free linear car
        and cruise, not of the car's tyre contacts (dozens of local minima 0.005 rad apart):
        ``python -m mjadapt.profile TASK --oracle-search`` compares them step by step."""
        points = max(11, self.context.task.adapter.grid_points // 5)
        find = grid_search if dense else lattice_search
        return find(cost, low, high, points, refine_rounds=2, refine_points=7, max_points=2_000)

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


def memoised(cost):
    """``cost`` evaluating each distinct candidate (bit pattern) once per decision.

    A refinement mesh's ends and centre are often the very floats of the mesh before
    (~5 of the car's 54 candidates); a candidate's rollout is independent of the batch it
    is in, so the costs, and the search, are unchanged."""
    seen: dict[bytes, float] = {}

    def f(actions: np.ndarray) -> np.ndarray:
        actions = np.ascontiguousarray(actions, dtype=np.float64)
        keys = [a.tobytes() for a in actions]
        first: dict[bytes, int] = {}
        for i, k in enumerate(keys):
            if k not in seen:
                first.setdefault(k, i)
        new = list(first.values())
        if new:
            for i, c in zip(new, np.asarray(cost(actions[new]), dtype=np.float64)):
                seen[keys[i]] = float(c)
        return np.array([seen[k] for k in keys])

    f.__wrapped__ = cost
    return f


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
