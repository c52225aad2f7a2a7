"""``grid``: the global minimiser of the objective on mu_NN by dense evaluation.

``grid_points`` per action dimension over the step's search box (201 on [-0.5, 0.5] is a
5 mrad step), then three rounds of local refinement (each 5x finer): the
global minimiser to ~1e-5 of the box width for m <= 2 (for larger m the grid
is capped at 60k points). What the convex programs approximate, by brute force.
``grid@H`` (ours, not the paper's) holds each candidate H steps through mu_NN
and scores it against tau_opt(t+H) (the old ``grid-lookahead`` is ``grid@10``).
"""

from __future__ import annotations

from mjadapt.adapters.base import Decision, Objective, Optimiser, StepInput
from mjadapt.adapters.search import grid_search


class GridAdapter(Optimiser):
    id = "grid"

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        predict, box = self.predictor(), self.box(step)
        res = grid_search(lambda a: objective.held(predict, a), box.low, box.high,
                          self.context.task.adapter.grid_points)
        return Decision(res.action, info={"evaluations": res.evaluations})
