"""``sim-oracle``: greedy one-step tracking on the real MuJoCo model. It cheats.

For each candidate action the live environment is snapshotted, stepped once
without process noise, and restored; the action whose next state is closest
to tau_opt(t+1) wins (grid search with refinement). No surrogate can beat
this one-step-greedy limit except by luck, so it is the physical ceiling for
greedy tracking, not a method a real system could run. ``sim-oracle-lookahead``
holds each candidate for ``lookahead_steps`` steps (our extension, see base).
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Adapter, Decision, StepInput, Timer, lookahead_target
from mjadapt.adapters.search import grid_search


class SimOracleAdapter(Adapter):
    id = "sim-oracle"
    needs_surrogates = False
    needs_env = True
    lookahead = False

    def act(self, step: StepInput) -> Decision:
        env = step.env
        snap = env.snapshot()
        target, h = lookahead_target(step, self.context.task.adapter.lookahead_steps if self.lookahead else 1)

        def cost(actions: np.ndarray) -> np.ndarray:
            out = np.empty(len(actions))
            with env.noise_free():
                for i, a in enumerate(actions):
                    env.restore(snap)
                    for _ in range(h):
                        nxt = env.step(a).observation["state"]
                    out[i] = np.linalg.norm(nxt - target)
            env.restore(snap)
            return out

        points = max(11, self.context.task.adapter.grid_points // 5)
        with Timer() as t:
            res = grid_search(cost, self.context.low, self.context.high, points,
                              refine_rounds=2, refine_points=7, max_points=2_000)
        return Decision(res.action, solve_ms=t.ms, info={"evaluations": res.evaluations})


class SimOracleLookaheadAdapter(SimOracleAdapter):
    """Holds each candidate for ``lookahead_steps`` steps of the real physics (ours)."""

    id = "sim-oracle-lookahead"
    lookahead = True
