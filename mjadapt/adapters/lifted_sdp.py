"""``lifted-sdp``: the Shor / moment relaxation of eq. (mainopt), our corrected convex adapter.

Unlike Theorem 1 it minimises the squared residual itself over a lifted PSD
matrix P of z = [s; a; x; 1], with the ReLU equalities, interval-bound cuts
and the action box (and its lifted product). The action is the first-order
part of P. By default the state is the observed one (``lifted_state =
"observed"`` in the task file); ``"set"`` optimises over the predicted state
set as in Algorithm 1. Two convex quadratic terms in the action join the
residual: the trust region w_t ||a - pi*(s_t)||^2 (``trust_weight``) and the
action-rate penalty w_r ||a - a_{t-1}||^2 (``action_rate_weight``, as for every
optimiser). Their sum is (w_t + w_r) ||a - c||^2 + const with c the weighted
mean of the anchors, which is the program's one anchored term.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Decision, Objective, Optimiser, StepInput
from mjadapt.adapters.paper_sdp import sdp_decision
from mjadapt.sdp.lifted import LiftedSDP


def merged_anchor(terms: list[tuple[float, np.ndarray]]) -> tuple[float, np.ndarray | None]:
    """sum_i w_i ||a - c_i||^2 = W ||a - c||^2 + const with W = sum w_i, c = sum w_i c_i / W."""
    terms = [(float(w), np.asarray(c, float)) for w, c in terms if c is not None and w > 0]
    if not terms:
        return 0.0, None
    total = sum(w for w, _ in terms)
    return total, sum(w * c for w, c in terms) / total


class LiftedSdpAdapter(Optimiser):
    id = "lifted-sdp"
    max_horizon = 1

    def __init__(self, context, horizon: int = 1):
        super().__init__(context, horizon)
        spec = context.task.adapter
        self.program = LiftedSDP(context.surrogates.relu_net, context.low, context.high,
                                 state_mode=spec.lifted_state)

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        spec, sur = self.context.task.adapter, self.context.surrogates
        if spec.lifted_state == "observed":
            mean, cov = sur.embed(step.state[None])[0], None
        else:
            mean, cov = step.sdp_state_set
        weight, anchor = merged_anchor([(spec.trust_weight, step.policy_action),
                                        (objective.rate_weight, objective.prev_action)])
        res = self.program.solve(mean, cov, self.context.rho, objective.target,
                                 anchor=anchor, trust_weight=weight)
        return sdp_decision(self.context, step, res)
