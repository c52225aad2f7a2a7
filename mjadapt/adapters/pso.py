"""``pso`` / ``pso-deep`` / ``pso-p95``: particle swarm on the objective (eq. mainopt at @1).

``pso`` searches over mu_NN (the surrogate the SDPs use), ``pso-deep`` over the
deep surrogate mu*_NN. The per-step wall-time cap is the paper's 0.027 s
(``pso_budget_s``); ``pso-p95`` caps it at the measured p95 solve time of
``paper-sdp`` in the same run (the runner measures it and passes ``budget_ms``; without a
paper-sdp run it keeps the paper's cap). A fixed iteration count keeps runs
deterministic; steps that hit the cap are counted in the method's info.
pi*(s_t) is one of the initial particles, so PSO never does worse than pi* on
its own objective. ``@H`` holds each particle H steps through the model.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Decision, Objective, Optimiser, StepInput
from mjadapt.adapters.search import particle_swarm


class PsoAdapter(Optimiser):
    id = "pso"
    model = "mu"

    def budget_s(self) -> float:
        return self.context.task.adapter.pso_budget_s

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        spec = self.context.task.adapter
        predict, box = self.predictor(), self.box(step)
        rng = np.random.default_rng([self.context.seed, step.k])
        res = particle_swarm(lambda a: objective.held(predict, a), box.low, box.high, rng,
                             particles=spec.pso_particles, iterations=spec.pso_iterations,
                             budget_s=self.budget_s(), seed_points=step.policy_action)
        return Decision(res.action, info={"iterations": res.iterations, "budget_hit": res.budget_hit})


class PsoDeepAdapter(PsoAdapter):
    id = "pso-deep"
    model = "deep"


class PsoMeasuredBudgetAdapter(PsoAdapter):
    id = "pso-p95"
    budget_from = "paper-sdp"

    def __init__(self, context, horizon: int = 1, budget_ms: float | None = None):
        super().__init__(context, horizon)
        self.budget_ms = budget_ms     # paper-sdp's p95 decision time in this run, if it ran

    def budget_s(self) -> float:
        return self.context.task.adapter.pso_budget_s if self.budget_ms is None else self.budget_ms / 1e3
