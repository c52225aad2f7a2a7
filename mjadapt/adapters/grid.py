"""``grid``: the global minimiser of eq. (mainopt) on mu_NN by dense evaluation.

``grid_points`` per action dimension over the box (201 on [-0.5, 0.5] is a
5 mrad step), then three rounds of local refinement (each 5x finer): the
global minimiser to ~1e-5 of the box width for m <= 2 (for larger m the grid
is capped at 60k points). What the convex programs approximate, by brute force.
"""

from __future__ import annotations

from mjadapt.adapters.base import Adapter, Decision, StepInput, Timer, residual_norm
from mjadapt.adapters.search import grid_search


class GridAdapter(Adapter):
    id = "grid"

    def act(self, step: StepInput) -> Decision:
        mu = self.context.surrogates.mu
        with Timer() as t:
            res = grid_search(lambda a: residual_norm(mu, step.state, a, step.target),
                              self.context.low, self.context.high, self.context.task.adapter.grid_points)
        return Decision(res.action, solve_ms=t.ms, info={"evaluations": res.evaluations})
