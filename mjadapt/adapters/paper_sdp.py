"""``paper-sdp``: Theorem 1 of the paper, exactly as written. Algorithm 1 is ``paper-sdp+cmp``.

Step 1 uses pi* (Algorithm 1's rule, part of this optimiser; it is not a
proposal, so ``+cmp`` leaves it alone). Afterwards the convex program of
Theorem 1 is solved over the predicted state set and a^c = U^-1 V is the
candidate. Known property (DESIGN §3, README): the relaxed action constraint
always admits a = 0, so a^c collapses towards 0; the benchmark reports what
the method does, it is not tuned. The program maximises log det Omega of the
certified residual ellipsoid, with no action objective: it cannot take the
action-rate penalty (``rate_penalty = False``), nor a horizon yet.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Decision, Objective, Optimiser, StepInput
from mjadapt.sdp.theorem1 import PaperSDP


class PaperSdpAdapter(Optimiser):
    id = "paper-sdp"
    max_horizon = 1
    rate_penalty = False

    def __init__(self, context, horizon: int = 1):
        super().__init__(context, horizon)
        self.program = PaperSDP(context.surrogates.relu_net, context.low, context.high,
                                delta=context.task.adapter.delta)

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        if step.k == 0:
            return Decision(step.policy_action, rule="Algorithm 1: step 1 uses pi*")
        mean, cov = step.sdp_state_set
        return sdp_decision(self.context, step, self.program.solve(mean, cov, self.context.rho,
                                                                   objective.target))


def sdp_decision(context, step: StepInput, res) -> Decision:
    """Shared tail of the SDP optimisers: failure -> pi* (counted), else the clipped candidate."""
    if not res.ok or res.action is None or not np.all(np.isfinite(res.action)):
        return Decision(step.policy_action, fallback=True, reason=f"solver: {res.status}",
                        solver_ms=res.solver_ms)
    return Decision(np.clip(np.asarray(res.action, float), context.low, context.high),
                    solver_ms=res.solver_ms)
