"""``none``: pi* unchanged, the unadapted baseline (no horizon, nothing to compare)."""

from __future__ import annotations

from mjadapt.adapters.base import Decision, Objective, Optimiser, StepInput


class NoAdaptation(Optimiser):
    id = "none"
    model = None
    max_horizon = 1
    comparable = False
    rate_penalty = False
    timed = False
    needs_surrogates = False
    searches = False

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        return Decision(step.policy_action)
