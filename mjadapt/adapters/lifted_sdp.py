"""``lifted-sdp``: the Shor / moment relaxation of eq. (mainopt), our corrected convex adapter.

Unlike Theorem 1 it minimises the residual itself over a lifted PSD matrix
P of z = [s; a; x; 1], with the ReLU equalities, interval-bound cuts and the
action box (and its lifted product). The action is the first-order part of
P. By default the state is the observed one (``lifted_state = "observed"``
in the task file); ``"set"`` optimises over the predicted state set as in
Algorithm 1. An optional trust-region weight pulls the action towards pi*.
The comparison step (eq. 12) is applied as for ``paper-sdp``.
"""

from __future__ import annotations

from mjadapt.adapters.base import Adapter, StepInput
from mjadapt.adapters.paper_sdp import finish
from mjadapt.sdp.lifted import LiftedSDP


class LiftedSdpAdapter(Adapter):
    id = "lifted-sdp"

    def __init__(self, context):
        super().__init__(context)
        spec = context.task.adapter
        self.program = LiftedSDP(context.surrogates.relu_net, context.low, context.high,
                                 state_mode=spec.lifted_state)

    def act(self, step: StepInput):
        spec, sur = self.context.task.adapter, self.context.surrogates
        if spec.lifted_state == "observed":
            mean, cov = sur.embed(step.state[None])[0], None
        else:
            mean, cov = step.sdp_state_set
        res = self.program.solve(mean, cov, self.context.rho, step.target,
                                 anchor=step.policy_action, trust_weight=spec.trust_weight)
        return finish(self.context, step, res)
