"""``paper-sdp``: Theorem 1 of the paper, exactly as written. Algorithm 1 is ``paper-sdp+cmp``.

Step 1 uses pi* (Algorithm 1's rule, part of this optimiser; it is not a
proposal, so ``+cmp`` leaves it alone). Afterwards the convex program of
Theorem 1 is solved over the predicted state set and a^c = U^-1 V is the
candidate. Known property (docs/design.md §3, README): the relaxed action constraint
always admits a = 0, so a^c collapses towards 0; the benchmark reports what
the method does, it is not tuned. The program maximises log det Omega of the
certified residual ellipsoid, with no action objective: it cannot take the
action-rate penalty (``rate_penalty = False``).

``paper-sdp@H``: Theorem 1 on mu_NN unrolled H times with the action held
(mjadapt.sdp.unroll; target tau_opt(t+H)), over the whole action box as in
the paper. The construction carries over unchanged (the unrolled net is one
ReLU net on [s'; a]), and so does the degeneracy: -a'Ua + 2a'V + tau2 >= 0
still holds at a = 0. The decision info carries |a^c| (``a_c_norm``).
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Decision, Objective, Optimiser, SearchBox, StepInput, local_targets
from mjadapt.sdp.theorem1 import PaperSDP
from mjadapt.sdp.unroll import HorizonNets


class PaperSdpAdapter(Optimiser):
    id = "paper-sdp"
    max_horizon = None
    rate_penalty = False

    def __init__(self, context, horizon: int = 1):
        super().__init__(context, horizon)
        self.programs: dict[int, PaperSDP] = {}
        self.nets = None
        if horizon > 1:
            self.nets = HorizonNets(context.surrogates, context.low, context.high)
        self.program = self.program_for(horizon)

    def model_updated(self) -> None:
        """Theorem 1's programs are compiled on the net: online, every step recompiles them."""
        self.programs = {}
        if self.nets is not None:
            self.nets.refresh()

    def program_for(self, h: int) -> PaperSDP:
        """Theorem 1 on the h-step hold net (h < H only in the episode's last steps)."""
        if h not in self.programs:
            net = self.context.surrogates.relu_net if h == 1 else self.nets.net(h, "hold")
            self.programs[h] = PaperSDP(net, self.context.low, self.context.high,
                                        delta=self.context.task.adapter.delta)
        return self.programs[h]

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        if step.k == 0:
            return Decision(step.policy_action, rule="Algorithm 1: step 1 uses pi*")
        mean, cov = step.sdp_state_set
        # the path objective enters through its target: log det Omega is invariant under an
        # invertible residual weighting W = L'L (log det L'Omega L = log det Omega + const)
        targets, _ = local_targets(objective, self.predictor(), step.state, step.policy_action)
        box = self.box(step)
        res = self.program_for(objective.horizon).solve(mean, cov, self.context.rho, targets[-1],
                                                        box=(box.low, box.high))
        decision = sdp_decision(self.context, step, res, box)
        if res.ok and res.action is not None:
            decision.info["a_c_norm"] = float(np.linalg.norm(res.action))
        return decision


def sdp_decision(context, step: StepInput, res, box: SearchBox | None = None) -> Decision:
    """Shared tail of the SDP optimisers: failure -> pi* (counted), else the candidate clipped
    into the step's box (the bounds without one)."""
    if not res.ok or res.action is None or not np.all(np.isfinite(res.action)):
        reason = f"solver: {res.status}" if not res.ok or res.action is None else "non-finite action"
        return Decision(step.policy_action, fallback=True, reason=reason, solver_ms=res.solver_ms)
    low, high = (context.low, context.high) if box is None else (box.low, box.high)
    return Decision(np.clip(np.asarray(res.action, float), low, high), solver_ms=res.solver_ms)
