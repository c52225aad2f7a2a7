"""The one small interface every optimiser implements.

A method is a spec ``OPTIMISER[@H][~online][+cmp]`` (mjadapt/methods.py). The
optimiser part sees, at each step, the observed state, pi*'s action, the
predicted state set of Algorithm 1 and an :class:`Objective` whose horizon H
is a parameter, and proposes a candidate action. Horizon and the comparison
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
from scipy import stats


@dataclass
class Context:
    """What a run shares between its methods (built once per run)."""

    task: Any
    policy: Any                # mjadapt.policy.Policy: pi* and tau_opt
    surrogates: Any = None     # mjadapt.surrogates.Surrogates, or None in the training env
    seed: int = 0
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
        n = self.surrogates.relu_net.n_state
        return float(stats.chi2.ppf(self.task.adapter.probability, n))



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


@dataclass(frozen=True)
class Objective:
    """What every optimiser minimises at one step; its horizon is a parameter.

    Hold (one action held H steps, ``held`` / ``terminal``):
        J(a) = ||tau_opt(t+H) - f^H(s_t, a)||^2 + w ||a - a_{t-1}||^2.
    Sequence (H actions, receding horizon: apply the first, ``sequence``):
        J(a_1..a_H) = (1/H) sum_k ||tau_opt(t+k) - s_k||^2 + w sum_k ||a_k - a_{k-1}||^2.
    H = 1 is the paper's eq. (mainopt) (squared: same minimiser as the norm).
    A held sequence costs the same under both rate terms, so hold and sequence
    pay the same price for one change of action. ``w`` is the task's
    ``action_rate_weight``; it is 0 at the first step (no a_{t-1}). ``f`` is the
    optimiser's own model (mu_NN, mu*_NN or the simulator), never chosen here.
    """

    state: np.ndarray                  # s_t
    targets: np.ndarray                # (H, n): tau_opt(t+1 .. t+H), H as available
    prev_action: np.ndarray | None = None
    rate_weight: float = 0.0

    @property
    def horizon(self) -> int:
        return len(self.targets)

    @property
    def target(self) -> np.ndarray:
        """tau_opt(t+H), the hold objective's target."""
        return self.targets[-1]

    def rate(self, actions: np.ndarray) -> np.ndarray:
        """w ||a - a_{t-1}||^2 for a batch (B, m) of first actions."""
        actions = np.atleast_2d(actions)
        if self.prev_action is None or self.rate_weight == 0:
            return np.zeros(len(actions))
        return self.rate_weight * ((actions - self.prev_action) ** 2).sum(1)

    def terminal(self, final_states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Hold cost from the states reached after H held steps (for models that step themselves)."""
        return ((np.atleast_2d(final_states) - self.target) ** 2).sum(1) + self.rate(actions)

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
            track += ((s - self.targets[k]) ** 2).sum(1)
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

    def __init__(self, context: Context, horizon: int = 1):
        self.context = context
        self.horizon = horizon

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



def residual_norm(predict, state: np.ndarray, actions: np.ndarray, target: np.ndarray) -> np.ndarray:
    """||tau_opt(t+1) - f(s_t, a)|| for a batch of candidate actions (eq. mainopt, eq. 12)."""
    actions = np.atleast_2d(actions)
    s = np.broadcast_to(state, (actions.shape[0], state.shape[-1]))
    return np.linalg.norm(predict(s, actions) - target, axis=1)


def compare_with_policy(context: Context, step: StepInput, candidate: np.ndarray) -> tuple[np.ndarray, bool]:
    """Eq. (12): keep the candidate only if the deep surrogate says it tracks better than pi*.

    One step ahead against tau_opt(t+1), as in the paper, whatever the optimiser's horizon.
    """
    both = np.stack([np.asarray(step.policy_action, float), np.asarray(candidate, float)])
    err = residual_norm(context.surrogates.deep, step.state, both, step.target)
    use_candidate = bool(err[1] < err[0])
    return (both[1] if use_candidate else both[0]), use_candidate


class Timer:
    """Wall time of a block in milliseconds."""

    def __enter__(self):
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.ms = (time.perf_counter() - self.start) * 1e3
        return False
