"""``grid`` / ``grid-lookahead``: the global minimiser of eq. (mainopt) on mu_NN by dense evaluation.

``grid_points`` per action dimension over the box (201 on [-0.5, 0.5] is a
5 mrad step), then three rounds of local refinement (each 5x finer): the
global minimiser to ~1e-5 of the box width for m <= 2 (for larger m the grid
is capped at 60k points). What the convex programs approximate, by brute force.
``grid-lookahead`` (ours, not the paper's) holds each candidate for
``lookahead_steps`` steps through mu_NN and compares with tau_opt(t+H).
"""

from __future__ import annotations

from mjadapt.adapters.base import (Adapter, Decision, StepInput, Timer, held_action_residual,
                                   lookahead_target)
from mjadapt.adapters.search import grid_search


class GridAdapter(Adapter):
    id = "grid"
    lookahead = False

    def act(self, step: StepInput) -> Decision:
        spec, mu = self.context.task.adapter, self.context.surrogates.mu
        target, h = lookahead_target(step, spec.lookahead_steps if self.lookahead else 1)
        with Timer() as t:
            res = grid_search(lambda a: held_action_residual(mu, step.state, a, target, h),
                              self.context.low, self.context.high, spec.grid_points)
        return Decision(res.action, solve_ms=t.ms, info={"evaluations": res.evaluations})


class GridLookaheadAdapter(GridAdapter):
    id = "grid-lookahead"
    lookahead = True
