"""``sim-oracle``: greedy tracking on the real MuJoCo model. It cheats.

For each candidate action the live environment is snapshotted, stepped
without process noise (H steps holding the candidate under ``@H``), and
restored; the candidate with the lowest objective wins (grid search with
refinement). No surrogate can beat this greedy limit except by luck, so it is
the physical ceiling for greedy tracking at that horizon, not a method a real
system could run. The old ``sim-oracle-lookahead`` is ``sim-oracle@10``.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Decision, Objective, Optimiser, StepInput
from mjadapt.adapters.search import grid_search


class SimOracleAdapter(Optimiser):
    id = "sim-oracle"
    model = "sim"
    needs_surrogates = False
    needs_env = True

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        env = step.env
        snap = env.snapshot()

        def cost(actions: np.ndarray) -> np.ndarray:
            finals = np.empty((len(actions), len(step.state)))
            with env.noise_free():
                for i, a in enumerate(actions):
                    env.restore(snap)
                    for _ in range(objective.horizon):
                        finals[i] = env.step(a).observation["state"]
            env.restore(snap)
            return objective.terminal(finals, actions)

        points = max(11, self.context.task.adapter.grid_points // 5)
        res = grid_search(cost, self.context.low, self.context.high, points,
                          refine_rounds=2, refine_points=7, max_points=2_000)
        return Decision(res.action, info={"evaluations": res.evaluations})
