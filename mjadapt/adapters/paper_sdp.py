"""``paper-sdp``: Theorem 1 of the paper, exactly as written, inside Algorithm 1.

Step 1 uses pi* (Algorithm 1). Afterwards the convex program of Theorem 1 is
solved over the predicted state set, a^c = U^-1 V, and the comparison step
(eq. 12) keeps a^c only if the deep surrogate predicts it tracks tau_opt
better than pi*. Known property (DESIGN §3, README): the relaxed action
constraint always admits a = 0, so a^c collapses towards 0; the benchmark
reports what the method does, it is not tuned.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Adapter, Decision, StepInput, compare_with_policy
from mjadapt.sdp.theorem1 import PaperSDP


class PaperSdpAdapter(Adapter):
    id = "paper-sdp"

    def __init__(self, context):
        super().__init__(context)
        self.program = PaperSDP(context.surrogates.relu_net, context.low, context.high,
                                delta=context.task.adapter.delta)

    def act(self, step: StepInput) -> Decision:
        if step.k == 0:
            return Decision(step.policy_action, fallback=True, reason="Algorithm 1: step 1 uses pi*")
        mean, cov = step.sdp_state_set
        res = self.program.solve(mean, cov, self.context.rho, step.target)
        return finish(self.context, step, res)


def finish(context, step: StepInput, res) -> Decision:
    """Shared tail of the SDP adapters: failure -> pi*, else the comparison step (eq. 12)."""
    if not res.ok or res.action is None or not np.all(np.isfinite(res.action)):
        reason = f"solver: {res.status}" if not res.ok or res.action is None else "non-finite action"
        return Decision(step.policy_action, fallback=True, reason=reason,
                        solve_ms=res.solve_ms, solver_ms=res.solver_ms)
    candidate = np.clip(np.asarray(res.action, float), context.low, context.high)
    action, used = compare_with_policy(context, step, candidate)
    return Decision(action, fallback=not used, reason=None if used else "comparison chose pi*",
                    solve_ms=res.solve_ms, solver_ms=res.solver_ms,
                    info={"candidate": candidate})
