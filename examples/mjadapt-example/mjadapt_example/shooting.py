"""Random shooting: the simplest model-based planner (e.g. Nagabandi et al. 2018).

Draw ``SAMPLES`` actions uniformly in the action box, add pi*'s action and the previous
one, hold each for H steps through mu_NN (the objective of ``@H``) and keep the cheapest.
Seeded by (run seed, step), so a run repeats exactly.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters import Decision, Objective, Optimiser, StepInput


class RandomShooting(Optimiser):
    model = "mu"          # what the objective rolls through: the surrogate the SDPs use
    max_horizon = None    # any @H (a held action)
    SAMPLES = 256

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        rng = np.random.default_rng([self.context.seed, step.k])
        low, high = self.context.low, self.context.high
        anchors = [step.policy_action] + ([step.prev_action] if step.prev_action is not None else [])
        actions = np.vstack([rng.uniform(low, high, size=(self.SAMPLES, len(low))), *anchors])
        cost = objective.held(self.predictor(), actions)
        best = int(np.argmin(np.where(np.isfinite(cost), cost, np.inf)))
        return Decision(actions[best], info={"evaluations": len(actions)})
