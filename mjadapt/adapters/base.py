"""The one small interface every optimiser implements.

A method is a spec ``OPTIMISER[@H][~online][+cmp][+safe]`` (mjadapt/methods.py). The
optimiser part sees, at each step, the observed state, pi*'s action, the
predicted state set of Algorithm 1, the action box it may search
(:class:`SearchBox`, the same for every optimiser: :func:`step_box`) and an
:class:`Objective` whose horizon H and tracking kind (time or path) are
parameters, and proposes a candidate action. Horizon and the comparison
step (eq. 12) are composed around it generically in ``mjadapt.methods``; no
class per combination. Anything an optimiser needs beyond that (surrogates,
the live environment for the oracle) comes from the :class:`Context` built
once per run. Adding an optimiser is one file that subclasses
:class:`Optimiser` and one line in ``mjadapt/adapters/__init__.py``.
"""

from __future__ import annotations

import abc
import functools
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mjadapt.geometry import Polyline
from mjadapt.scenarios import scenario_module


@dataclass
class Context:
    """What a run shares between its methods (built once per run)."""

    task: Any
    policy: Any                # mjadapt.policy.Policy: pi* and tau_opt
    surrogates: Any = None     # mjadapt.surrogates.Surrogates, or None in the training env
    seed: int = 0
    safety: Any = None         # mjadapt.safety.world.SafetyKit of the task's [safety] table, or None
    # surrogates fitted at the deployment's true setting: the reference of the model-error
    # metrics (model_recovery_steps); None where the run has none
    reference: Any = None

    @property
    def low(self) -> np.ndarray:
        return np.asarray(self.task.episode.action_low, dtype=np.float64)

    @property
    def high(self) -> np.ndarray:
        return np.asarray(self.task.episode.action_high, dtype=np.float64)

    @functools.cached_property
    def rho(self) -> float:
        """Chi-square radius of the p-confidence ellipsoid in the SDP's state space (once per run)."""
        from scipy import stats  # lazy: ~1 s to import, and the CLI's spec checks import this module

        n = self.surrogates.relu_net.n_state
        return float(stats.chi2.ppf(self.task.adapter.probability, n))

    @functools.cached_property
    def path(self) -> "PathReference | None":
        """tau_opt's path (task ``tracking = "path"``), built once per run; None: time tracking."""
        if self.task.tracking.tracking != "path":
            return None
        module = scenario_module(self.task.scenario)
        return PathReference.of(np.asarray(self.policy.tau_opt, float), module.PATH_INDICES,
                                getattr(module, "HEADING_INDICES", ()),
                                self.task.tracking.path_progress_weight)



@dataclass
class StepInput:
    k: int
    state: np.ndarray                      # observed s_t
    policy_action: np.ndarray              # pi*(s_t)
    target: np.ndarray                     # tau_opt(t+1)
    state_set: tuple[np.ndarray, np.ndarray] | None   # (mean, covariance) of s_t (Algorithm 1)
    env: Any = None                        # the live environment (oracles only read a snapshot)
    future: np.ndarray | None = None       # tau_opt(t+1 .. t+H), for lookahead methods
    sdp_state_set: tuple[np.ndarray, np.ndarray] | None = None   # state_set in mu_NN's input
    #   space (embedded for the car), fitted once per step and shared by adapter and certificate
    prev_action: np.ndarray | None = None  # a_{t-1} as applied (None at the first step)
    box: "SearchBox | None" = None         # where the optimiser may search (Method.act sets it)


@dataclass(frozen=True)
class SearchBox:
    """The actions an optimiser may propose at one step, the same for every optimiser.

    ``low``/``high``: the first action's box, the task's ``[adapter] action_box`` (the
    bounds, or pi*(s_t) +- a fraction of the range) intersected with the slew-rate box
    a_{t-1} +- r dt of ``[episode] action_rate_limit``. A plan's later actions stay in
    ``plan_low``/``plan_high`` (the action box) and within ``rate`` (r dt) of the action
    before them (:meth:`clip_plans`). Where the two boxes do not meet, the rate box within
    the bounds wins: the actuator's limit is physical, the action box a search choice."""

    low: np.ndarray
    high: np.ndarray
    plan_low: np.ndarray
    plan_high: np.ndarray
    rate: np.ndarray | None = None         # max |a_k - a_{k-1}| per step (None: no limit)

    def clip(self, actions: np.ndarray) -> np.ndarray:
        """First actions (B, m) or (m,) into the first action's box."""
        return np.clip(actions, self.low, self.high)

    def clip_plans(self, plans: np.ndarray) -> np.ndarray:
        """Plans (B, H, m) into the box, sequentially rate-limited (a copy)."""
        plans = np.array(plans, dtype=float)
        plans[:, 0] = np.clip(plans[:, 0], self.low, self.high)
        plans[:, 1:] = np.clip(plans[:, 1:], self.plan_low, self.plan_high)
        if self.rate is not None:
            for k in range(1, plans.shape[1]):
                plans[:, k] = np.clip(plans[:, k], plans[:, k - 1] - self.rate, plans[:, k - 1] + self.rate)
        return plans


def step_box(context: "Context", step: StepInput) -> SearchBox:
    """The :class:`SearchBox` of this step (one helper for every optimiser, docs/design.md §3.9)."""
    low, high = context.low, context.high
    choice = context.task.adapter.action_box
    if choice == "full":
        lo, hi = low, high
    else:  # pi* +- f x range, shifted inside the bounds
        half = np.minimum(float(choice) * (high - low), (high - low) / 2)
        centre = np.clip(np.asarray(step.policy_action, float), low + half, high - half)
        lo, hi = centre - half, centre + half
    limit = context.task.episode.action_rate_limit
    rate = None
    first_lo, first_hi = lo, hi
    if limit:
        rate = np.asarray(limit, float) * context.task.episode.dt
        if step.prev_action is not None:
            prev = np.asarray(step.prev_action, float)
            r_lo, r_hi = np.maximum(low, prev - rate), np.minimum(high, prev + rate)
            meet = (np.maximum(lo, r_lo) <= np.minimum(hi, r_hi))
            first_lo = np.where(meet, np.maximum(lo, r_lo), r_lo)
            first_hi = np.where(meet, np.minimum(hi, r_hi), r_hi)
    return SearchBox(first_lo, first_hi, lo, hi, rate)


@dataclass(frozen=True)
class PathReference:
    """tau_opt as a path (``tracking = "path"``): its position polyline, its heading along it
    and the progress weight. Built once per run (:attr:`Context.path`)."""

    line: Polyline
    headings: np.ndarray               # (K, h) tau_opt's heading components at each vertex
    position: tuple[int, ...]          # state indices of the position
    heading: tuple[int, ...]           # state indices of the heading vector (may be empty)
    progress_weight: float

    @staticmethod
    def of(tau: np.ndarray, position, heading, progress_weight: float) -> "PathReference":
        return PathReference(Polyline(tau[:, list(position)]), tau[:, list(heading)], tuple(position),
                             tuple(heading), float(progress_weight))

    def terms(self, first_target: int, h: int) -> "PathTerms":
        """The path terms of an objective whose targets are tau_opt(first_target .. + h - 1)."""
        return PathTerms(self, self.line.arc[first_target: first_target + h])

    def heading_at(self, proj) -> np.ndarray:
        """tau_opt's heading at the nearest points (interpolated on their segment, unit length)."""
        i, u = proj.segment, proj.fraction[:, None]
        h = (1 - u) * self.headings[i] + u * self.headings[i + 1]
        return h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)


@dataclass(frozen=True)
class PathTerms:
    """The path objective's stage cost at the targets tau_opt(t+1 .. t+H):

        ||p - q(p)||^2 + ||h - h_tau(q(p))||^2 + w_p (sigma(q(p)) - sigma_tau(t+k))^2

    with q(p) the nearest point of the position p on tau_opt's path, h the state's heading
    vector, h_tau tau_opt's heading there (its tangent), sigma the arc length along the
    path and w_p the task's ``path_progress_weight``. The first two are the time objective's
    position and heading terms with the time index replaced by the nearest point, so a
    car ahead of or behind tau_opt(t) is not pulled back onto it by weaving; the third keeps
    it moving with tau_opt (the only term on the speed of car2)."""

    ref: PathReference
    arc_targets: np.ndarray            # (H,) arc length of tau_opt(t+1 .. t+H)

    def cost(self, states: np.ndarray, k: int) -> np.ndarray:
        ref = self.ref
        states = np.atleast_2d(states)
        proj = ref.line.project(states[:, list(ref.position)])
        c = proj.distance ** 2 + ref.progress_weight * (proj.arc - self.arc_targets[k]) ** 2
        if ref.heading:
            c = c + ((states[:, list(ref.heading)] - ref.heading_at(proj)) ** 2).sum(1)
        return c

    def local_model(self, state: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(target, weight) of the quadratic model (s - target)' W (s - target) of the stage
        cost around ``state`` (n,): the position error on the normal of the nearest point's
        segment, w_p on its tangent (target shifted to tau_opt(t+k)'s arc length), the
        heading against tau_opt's there; other components weigh 0."""
        ref, n = self.ref, len(state)
        proj = ref.line.project(np.asarray(state, float)[None, list(ref.position)])
        tangent = ref.line.direction[proj.segment[0]]
        target, weight = np.array(state, dtype=float), np.zeros((n, n))
        pos = list(ref.position)
        target[pos] = proj.nearest[0] + (self.arc_targets[k] - proj.arc[0]) * tangent
        tt = np.outer(tangent, tangent)
        weight[np.ix_(pos, pos)] = np.eye(len(pos)) - tt + ref.progress_weight * tt
        if ref.heading:
            hd = list(ref.heading)
            target[hd] = ref.heading_at(proj)[0]
            weight[np.ix_(hd, hd)] = np.eye(len(hd))
        return target, weight

    def first(self) -> "PathTerms":
        return PathTerms(self.ref, self.arc_targets[:1])


@dataclass
class Decision:
    action: np.ndarray
    fallback: bool = False                 # failed (solver status, exception, non-finite): pi* used
    reason: str | None = None              # why it fell back (counted by reason)
    solve_ms: float | None = None          # the whole decision (optimiser + comparison)
    solver_ms: float | None = None         # the solver's own time, where there is one
    info: dict = field(default_factory=dict)
    kept_policy: bool = False              # +cmp: eq. (12) chose pi* (a decision, not a failure)
    rule: str | None = None                # the optimiser's own rule chose the action (e.g.
    #   Algorithm 1's step 1 uses pi*); not a proposal, so +cmp leaves it alone


def checked_decision(d: Any, policy_action: np.ndarray) -> Decision:
    """An optimiser's proposal as the method path needs it, or a counted fallback to pi*.

    Not a :class:`Decision`, an action that is not numeric, of another size than pi*'s, or
    non-finite: the step falls back (with the reason), before ``+cmp`` could mistake a bad
    candidate for a decision to keep pi*. Plug-ins are held to this like the built-ins."""
    pa = np.asarray(policy_action, dtype=np.float64)
    if not isinstance(d, Decision):
        return Decision(pa, fallback=True, reason=f"propose returned {type(d).__name__}, not a Decision")
    if d.fallback:
        return d
    try:
        a = np.asarray(d.action, dtype=np.float64)
    except (TypeError, ValueError):
        return _failed(d, pa, f"action {type(d.action).__name__} is not numeric")
    if a.size != pa.size:
        return _failed(d, pa, f"action of shape {a.shape}, expected {pa.shape}")
    if not np.all(np.isfinite(a)):
        return _failed(d, pa, "non-finite action")
    d.action = a.reshape(pa.shape)
    return d


def _failed(d: Decision, pa: np.ndarray, reason: str) -> Decision:
    d.action, d.fallback, d.reason = pa, True, reason
    return d


@dataclass(frozen=True)
class Objective:
    """What every optimiser minimises at one step; its horizon and tracking kind are parameters.

    Hold (one action held H steps, ``held`` / ``terminal``):
        J(a) = c_H(f^H(s_t, a)) + w ||a - a_{t-1}||^2.
    Sequence (H actions, receding horizon: apply the first, ``sequence``):
        J(a_1..a_H) = (1/H) sum_k c_k(s_k) + w sum_k ||a_k - a_{k-1}||^2.
    The stage cost c_k is ||tau_opt(t+k) - s||^2 (time tracking; H = 1 is the paper's eq.
    mainopt, squared: same minimiser as the norm) or the path objective of
    :class:`PathTerms` (``path``). A held sequence costs the same under both rate terms, so
    hold and sequence pay the same price for one change of action. ``w`` is the task's
    ``action_rate_weight``; it is 0 at the first step (no a_{t-1}). ``f`` is the optimiser's
    own model (mu_NN, mu*_NN or the simulator), never chosen here.
    """

    state: np.ndarray                  # s_t
    targets: np.ndarray                # (H, n): tau_opt(t+1 .. t+H), H as available
    prev_action: np.ndarray | None = None
    rate_weight: float = 0.0
    path: PathTerms | None = None      # tracking = "path": the path objective's terms

    @property
    def horizon(self) -> int:
        return len(self.targets)

    @property
    def target(self) -> np.ndarray:
        """tau_opt(t+H), the hold objective's target."""
        return self.targets[-1]

    def first_step(self) -> "Objective":
        """The same objective one step ahead (eq. 12 scores with it)."""
        return Objective(self.state, self.targets[:1], self.prev_action, self.rate_weight,
                         None if self.path is None else self.path.first())

    def stage(self, states: np.ndarray, k: int) -> np.ndarray:
        """Tracking cost c_k of states (B, n) reached after k + 1 steps."""
        if self.path is not None:
            return self.path.cost(states, k)
        return ((np.atleast_2d(states) - self.targets[k]) ** 2).sum(1)

    def local_model(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(targets (H, n), weights (H, n, n) or None) of a quadratic model of the stage costs
        around predicted states (H, n), for the convex programs that minimise a weighted
        residual to a target: time tracking is exactly (tau_opt(t+k), I) (None: unweighted);
        the path objective its local model (:meth:`PathTerms.local_model`)."""
        if self.path is None:
            return self.targets, None
        pairs = [self.path.local_model(s, k) for k, s in enumerate(np.atleast_2d(states)[: self.horizon])]
        return np.stack([t for t, _ in pairs]), np.stack([w for _, w in pairs])

    def rate(self, actions: np.ndarray) -> np.ndarray:
        """w ||a - a_{t-1}||^2 for a batch (B, m) of first actions."""
        actions = np.atleast_2d(actions)
        if self.prev_action is None or self.rate_weight == 0:
            return np.zeros(len(actions))
        return self.rate_weight * ((actions - self.prev_action) ** 2).sum(1)

    def terminal(self, final_states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Hold cost from the states reached after H held steps (for models that step themselves)."""
        return self.stage(final_states, self.horizon - 1) + self.rate(actions)

    def held(self, predict, actions: np.ndarray) -> np.ndarray:
        """Hold cost of each candidate (B, m), rolled H steps through ``predict``."""
        actions = np.atleast_2d(actions)
        s = np.broadcast_to(self.state, (len(actions), len(self.state)))
        for _ in range(self.horizon):
            s = predict(s, actions)
        return self.terminal(s, actions)

    def sequence(self, predict, plans: np.ndarray) -> np.ndarray:
        """Sequence cost of each plan (B, H', m); only its first H (available) actions count."""
        plans = np.asarray(plans, float)
        B, h = len(plans), self.horizon
        s = np.broadcast_to(self.state, (B, len(self.state)))
        track = np.zeros(B)
        for k in range(h):
            s = predict(s, plans[:, k])
            track += self.stage(s, k)
        cost = track / h + self.rate(plans[:, 0])
        if self.rate_weight and h > 1:
            cost += self.rate_weight * (np.diff(plans[:, :h], axis=1) ** 2).sum((1, 2))
        return cost


class Optimiser(abc.ABC):
    """Proposes a candidate action for an :class:`Objective`.

    Class attributes declare what the optimiser can honour, so that the spec
    parser can reject what it cannot (one line, no silent downgrade):
    ``model``: what its objective rolls through ("mu", "deep", "sim", None);
    ``max_horizon``: the largest H it honours (None: any); ``sequence``: H is
    the length of an action sequence (receding horizon) rather than a hold;
    ``comparable``: whether ``+cmp`` means anything for it;
    ``rate_penalty``: whether it adds the action-rate term to its objective;
    ``budget_from``: the optimiser whose measured decision times (p95, same run) cap
    this one's (the runner measures it first and passes ``budget_ms``; None: no such cap).
    """

    id: str = ""
    model: str | None = "mu"
    max_horizon: int | None = None
    sequence: bool = False
    comparable: bool = True
    rate_penalty: bool = True
    timed: bool = True                 # its decision time is reported (``none`` decides nothing)
    needs_surrogates: bool = True
    needs_env: bool = False
    budget_from: str | None = None
    searches: bool = True              # proposes from the SearchBox (``none`` proposes pi* itself)

    def __init__(self, context: Context, horizon: int = 1):
        self.context = context
        self.horizon = horizon

    @classmethod
    def check(cls, task, horizon: int) -> None:
        """At the door, before anything loads or trains: a one-line TaskError if this optimiser
        cannot run at ``horizon`` on ``task`` (default: it can)."""

    def reset(self) -> None:
        """Start of an episode (state kept between steps is cleared here)."""

    def model_updated(self) -> None:
        """The surrogates learned from the last step (``~online``, once per step). Optimisers
        that call the surrogates' forwards see the new weights already; those that built
        programs on ``relu_net`` rebuild them here, so they never decide on a stale net."""

    @abc.abstractmethod
    def propose(self, step: StepInput, objective: Objective) -> Decision:
        """A candidate for this step (``fallback=True`` with a reason when it failed)."""

    def predictor(self):
        """The batched model ``f(s, a) -> s'`` named by ``model`` (surrogate models only)."""
        return getattr(self.context.surrogates, self.model)

    def box(self, step: StepInput) -> SearchBox:
        """The step's search box (set by Method.act; computed here for a bare StepInput)."""
        return step.box if step.box is not None else step_box(self.context, step)



def local_targets(objective: Objective, predict, state: np.ndarray,
                  policy_action: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(targets (H, n), weights (H, n, n) or None) for the convex programs, which minimise a
    (weighted) squared residual to a target: the time objective's own targets, or the path
    objective's local model around pi*'s action held H steps through ``predict`` (the
    optimiser's model): the nearest path point to pi*'s predicted position, weighted on the
    normal, w_p on the tangent, the heading (:meth:`PathTerms.local_model`)."""
    if objective.path is None:
        return objective.targets, None
    s, states = np.asarray(state, float)[None], []
    a = np.asarray(policy_action, float)[None]
    for _ in range(objective.horizon):
        s = predict(s, a)
        states.append(s[0])
    return objective.local_model(np.stack(states))


def residual_norm(predict, state: np.ndarray, actions: np.ndarray, target: np.ndarray) -> np.ndarray:
    """||tau_opt(t+1) - f(s_t, a)|| for a batch of candidate actions (eq. mainopt, eq. 12)."""
    actions = np.atleast_2d(actions)
    s = np.broadcast_to(state, (actions.shape[0], state.shape[-1]))
    return np.linalg.norm(predict(s, actions) - target, axis=1)


def compare_with_policy(context: Context, step: StepInput, candidate: np.ndarray,
                        objective: Objective | None = None) -> tuple[np.ndarray, bool]:
    """Eq. (12): keep the candidate only if the deep surrogate says it scores better than pi*.

    One step ahead through mu*_NN, as in the paper, whatever the optimiser's horizon, scored
    with the optimiser's own objective one step ahead (its tracking kind and action-rate
    term: ``objective.first_step()``), so +cmp cannot undo the declared smoothness. pi*'s
    action is taken as the step's search box allows it. Without ``objective``: the paper's
    ||tau_opt(t+1) - mu*_NN(s_t, a)|| (no rate term).
    """
    box = step.box if step.box is not None else step_box(context, step)
    both = np.stack([box.clip(np.asarray(step.policy_action, float)), np.asarray(candidate, float)])
    one = (objective.first_step() if objective is not None
           else Objective(np.asarray(step.state, float), np.asarray(step.target, float)[None]))
    cost = one.held(context.surrogates.deep, both)
    use_candidate = bool(cost[1] < cost[0])
    return (both[1] if use_candidate else both[0]), use_candidate


class Timer:
    """Wall time of a block in milliseconds."""

    def __enter__(self):
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.ms = (time.perf_counter() - self.start) * 1e3
        return False
