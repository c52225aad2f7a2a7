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

``lifted-sdp@H`` (hold) and ``lifted-sdp-seq@H`` (sequence, receding horizon)
run the same relaxation on mu_NN unrolled H times (mjadapt.sdp.unroll), with
the Objective's cost: hold ||tau_opt(t+H) - s_{t+H}||^2 + w||a - a_{t-1}||^2,
sequence (1/H) sum_k ||tau_opt(t+k) - s_{t+k}||^2 + w sum_k ||a_k - a_{k-1}||^2.
The action box is the step's search box (adapters.base.step_box: the task's
``action_box``, the whole box by default, and the slew-rate limit), in box
coordinates a = c + d·ã around the action box's centre. The state is the observed one. Each step's program is assembled
straight into Clarabel (no cvxpy compilation per stability pattern), with
symbolic pre-activation bounds, on a partition of the box into pieces of at most
SPLIT_UNSTABLE unstable neurons (sdp.lifted.solve_pieces: the min of the pieces'
relaxations is a valid, tighter lower bound; interior-point time grows steeply
with the moment matrix). The decision info carries the relaxation gap: the
objective at the extracted action minus that lower bound.
"""

from __future__ import annotations

import numpy as np

from mjadapt.adapters.base import Decision, Objective, Optimiser, StepInput, local_targets
from mjadapt.adapters.paper_sdp import sdp_decision
from mjadapt.schema import TaskError
from mjadapt.sdp.lifted import LiftedSDP, solve_pieces
from mjadapt.sdp.unroll import HorizonNets
from mjadapt.surrogates.nets import relu_hidden_sizes


def merged_anchor(terms: list[tuple[float, np.ndarray]]) -> tuple[float, np.ndarray | None]:
    """sum_i w_i ||a - c_i||^2 = W ||a - c||^2 + const with W = sum w_i, c = sum w_i c_i / W."""
    terms = [(float(w), np.asarray(c, float)) for w, c in terms if c is not None and w > 0]
    if not terms:
        return 0.0, None
    total = sum(w for w, _ in terms)
    return total, sum(w * c for w, c in terms) / total


#: The largest unrolled net (ReLU neurons: H x those of mu_NN) lifted-sdp@H takes: its box's
#: symbolic bounds alone cost ~1 s a step at ~3600 (car, H = 200: 4.4 s a decision at 7ac3af8), and
#: beyond it a run would spend minutes a step before the pieces are refused as too large.
MAX_UNROLLED_NEURONS = 4096


class LiftedSdpAdapter(Optimiser):
    id = "lifted-sdp"
    max_horizon = None

    @classmethod
    def check(cls, task, horizon: int) -> None:
        if horizon == 1 and not cls.sequence:
            return
        per_step = sum(relu_hidden_sizes(task))
        if horizon * per_step > MAX_UNROLLED_NEURONS:
            raise TaskError(f"method {cls.id}@{horizon}: mu_NN unrolled {horizon} times has "
                            f"{horizon * per_step} ReLU neurons (> {MAX_UNROLLED_NEURONS}); the lifted "
                            f"relaxation takes H <= {MAX_UNROLLED_NEURONS // per_step} for this task")

    def __init__(self, context, horizon: int = 1):
        super().__init__(context, horizon)
        spec = context.task.adapter
        if horizon > 1 or self.sequence:
            if spec.lifted_state != "observed":
                raise TaskError(f"{self.id}@{horizon}: needs [adapter] lifted_state = 'observed' "
                                f"(the unrolled program fixes the observed state)")
            self.horizon_program = HorizonLiftedSDP(context, "sequence" if self.sequence else "hold")
            return
        self.program = self._program()

    def _program(self) -> LiftedSDP:
        """The relaxation on the current mu_NN. The observed state's program is assembled
        straight into Clarabel (no compilation per stability pattern, with the interval bounds
        the compiled program used), which also lets online surrogates change its last layer
        every step; the state set's is a compiled cvxpy program, rebuilt when they do."""
        ctx, mode = self.context, self.context.task.adapter.lifted_state
        return LiftedSDP(ctx.surrogates.relu_net, ctx.low, ctx.high, state_mode=mode,
                         direct=mode == "observed", symbolic=False)

    def model_updated(self) -> None:
        if self.horizon > 1 or self.sequence:
            self.horizon_program.refresh()
        else:
            self.program = self._program()

    def propose(self, step: StepInput, objective: Objective) -> Decision:
        if self.horizon > 1 or self.sequence:
            return self.horizon_program.propose(step, objective, self.box(step))
        spec, sur = self.context.task.adapter, self.context.surrogates
        if spec.lifted_state == "observed":
            mean, cov = sur.embed(step.state[None])[0], None
        else:
            mean, cov = step.sdp_state_set
        weight, anchor = merged_anchor([(spec.trust_weight, step.policy_action),
                                        (objective.rate_weight, objective.prev_action)])
        targets, residual_weights = local_targets(objective, self.predictor(), step.state, step.policy_action)
        box = self.box(step)
        res = self.program.solve(mean, cov, self.context.rho, targets[-1], anchor=anchor, trust_weight=weight,
                                 weight=None if residual_weights is None else residual_weights[-1],
                                 box=(box.low, box.high))
        return sdp_decision(self.context, step, res, box)


class LiftedSdpSeqAdapter(LiftedSdpAdapter):
    """H actions, terminal-and-stage cost of the Objective's sequence form; applies the first."""

    id = "lifted-sdp-seq"
    sequence = True


#: The action box is split into pieces until each has at most SPLIT_UNSTABLE unstable
#: neurons (at most MAX_PIECES pieces; sdp.lifted.solve_pieces): on the car's 10-step net
#: the whole box leaves 16-37 unstable, a 30 x 30 moment matrix takes ~200 ms.
SPLIT_UNSTABLE, MAX_PIECES = 8, 16
#: After this many consecutive steps whose box was refused as too large (> 30 unstable
#: neurons in a piece), the steps fall back at once (counted as "solver: too_large") until
#: the horizon has halved (near the episode's end it shrinks by one a step; a program's
#: size grows with it): each refusal costs seconds of bound computations. Measured on
#: lifted-sdp@100 (linear car, 100 steps): 219 s and 66 refused steps before, 30 s and 77 after.
GIVE_UP_AFTER = 3


class HorizonLiftedSDP:
    """The lifted relaxation on the unrolled net, in box coordinates a = c + d·ã, ã ∈ [-1, 1]."""

    def __init__(self, context, form: str):
        self.context, self.form = context, form
        low, high = context.low, context.high
        choice = context.task.adapter.action_box      # the half-width of every step's action box
        self.half = (high - low) / 2 if choice == "full" else np.minimum(float(choice) * (high - low),
                                                                        (high - low) / 2)
        self.nets = HorizonNets(context.surrogates, low, high)
        self.programs: dict[int, LiftedSDP] = {}
        self.refused_in_a_row = 0    # one instance per episode (a Method per run_method)
        self.skip_above: int | None = None   # horizons above this fall back at once (GIVE_UP_AFTER)

    def refresh(self) -> None:
        """The surrogates learned: unroll the current mu_NN again (direct programs compile nothing)."""
        self.nets.refresh()
        self.programs = {}

    def program(self, h: int) -> LiftedSDP:
        if h not in self.programs:
            outputs = "all" if self.form == "sequence" else "terminal"
            net = self.nets.box_net(h, self.form, outputs, self.half)
            # direct: the unrolled net's stability pattern changes almost every step, and a
            # cvxpy compilation per pattern cost more than the solve (lifted10.md)
            self.programs[h] = LiftedSDP(net, -np.ones(net.n_action), np.ones(net.n_action),
                                         state_mode="observed", direct=True)
        return self.programs[h]

    def propose(self, step: StepInput, objective: Objective, box) -> Decision:
        ctx, sur = self.context, self.context.surrogates
        h, m = objective.horizon, len(ctx.low)
        if self.skip_above is not None and h > self.skip_above:
            return Decision(step.policy_action, fallback=True, reason="solver: too_large", solver_ms=0.0,
                            info={"given_up": True})
        reps = 1 if self.form == "hold" else h
        prog = self.program(h)
        centre = 0.5 * (box.plan_low + box.plan_high)     # the action box (every step's half-width)
        c, d = np.tile(centre, reps), np.tile(self.half, reps)
        # the first action's box (rate limit included) in box coordinates; later actions: [-1, 1]
        lo_t, hi_t = -np.ones(reps * m), np.ones(reps * m)
        lo_t[:m], hi_t[:m] = (box.low - centre) / self.half, (box.high - centre) / self.half
        targets, weights = local_targets(objective, sur.mu, step.state, step.policy_action)
        if self.form == "hold":
            target, scale = targets[-1], 1.0
            W = None if weights is None else weights[-1]
        else:  # (1/h) sum_k ||.||^2: the program minimises h times the Objective
            target, scale = targets.reshape(-1), float(h)
            W = None if weights is None else _block_diagonal(weights)
        Q, q = action_form(objective, m, reps, scale, ctx.task.adapter.trust_weight, step.policy_action)
        # in box coordinates: aᵀQa − 2qᵀa = ãᵀ(DQD)ã − 2 ãᵀD(q − Qc) + const
        Qt, qt = d[:, None] * Q * d[None, :], d * (q - Q @ c)
        state = np.concatenate([sur.embed(step.state[None])[0], c])
        res = solve_pieces(prog, state, target, (Qt, qt), SPLIT_UNSTABLE, MAX_PIECES, weight=W,
                           box=(lo_t, hi_t))
        self.refused_in_a_row = self.refused_in_a_row + 1 if res.status == "too_large" else 0
        if self.refused_in_a_row >= GIVE_UP_AFTER:
            self.skip_above, self.refused_in_a_row = h // 2, 0
        decision = sdp_decision(ctx, step, _first(res, c, d, m), box)
        if res.ok and res.action is not None:
            at = np.asarray(res.action, float)
            r = prog.net.forward(state[None], at[None])[0] - target
            value = float((r @ r if W is None else r @ W @ r) + at @ Qt @ at - 2 * qt @ at)
            if np.isfinite(res.extra["relaxed_objective"]):   # NaN: a piece failed, no bound
                decision.info["relaxation_gap"] = value - res.extra["relaxed_objective"]
            decision.info["relaxed_objective"] = res.extra["relaxed_objective"]
            decision.info["rank1_ratio"] = res.extra["rank1_ratio"]
            decision.info["box_pieces"] = res.extra["pieces"]
            decision.info["plan"] = (c + d * at).reshape(reps, m)
        return decision


def _block_diagonal(blocks: np.ndarray) -> np.ndarray:
    """(h, n, n) -> (h n, h n) block-diagonal (the stacked outputs of the sequence net)."""
    h, n, _ = blocks.shape
    out = np.zeros((h * n, h * n))
    for k in range(h):
        out[k * n:(k + 1) * n, k * n:(k + 1) * n] = blocks[k]
    return out


def _first(res, c, d, m):
    """The result with its box-coordinate action mapped back and cut to the first action."""
    if res.ok and res.action is not None:
        res = type(res)(**{**res.__dict__, "action": (c + d * np.asarray(res.action, float))[:m]})
    return res


def action_form(objective: Objective, m: int, reps: int, scale: float, trust_weight: float,
                policy_action) -> tuple[np.ndarray, np.ndarray]:
    """(Q, q) of the action terms on the stacked actions: rate w·||a_1 - a_{t-1}||^2
    (+ w·sum ||a_{k+1} - a_k||^2 for a sequence), all times `scale`, and the trust term on a_1."""
    w = objective.rate_weight * scale
    D = np.eye(reps) - np.eye(reps, k=-1)         # rows: a_1 - a_0, a_2 - a_1, ...
    Q = np.kron(D.T @ D, np.eye(m)) * w
    q = np.zeros(reps * m)
    if objective.prev_action is not None and w > 0:
        q[:m] = w * np.asarray(objective.prev_action, float)
    else:
        Q[:m, :m] -= w * np.eye(m)                 # no a_{t-1}: no first rate term
    if trust_weight > 0:
        Q[:m, :m] += trust_weight * scale * np.eye(m)
        q[:m] += trust_weight * scale * np.asarray(policy_action, float)
    return Q, q
