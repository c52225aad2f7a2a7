"""``none``: pi* unchanged, the unadapted baseline."""

from __future__ import annotations

from mjadapt.adapters.base import Adapter, Decision, StepInput


class NoAdaptation(Adapter):
    id = "none"
    needs_surrogates = False

    def act(self, step: StepInput) -> Decision:
        return Decision(step.policy_action)
