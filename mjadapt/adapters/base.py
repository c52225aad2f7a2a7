"""The one small interface every adapter implements.

An adapter sees, at each step, the observed state, pi*'s action, the target
tau_opt(t+1) and the predicted state set of Algorithm 1, and returns the
action to apply. Anything it needs beyond that (surrogates, the live
environment for the oracle) comes from the :class:`Context` built once per run.
Adding a method is one file that subclasses :class:`Adapter` and registers its
id in ``mjadapt/adapters/__init__.py``.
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
    measured: dict = field(default_factory=dict)   # e.g. paper-sdp solve-time p95, for budgets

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


@dataclass
class Decision:
    action: np.ndarray
    fallback: bool = False                 # the method's own action was not used
    reason: str | None = None
    solve_ms: float | None = None          # the whole call
    solver_ms: float | None = None         # the solver's own time, where there is one
    info: dict = field(default_factory=dict)


class Adapter(abc.ABC):
    id: str = ""
    needs_surrogates: bool = True
    needs_env: bool = False

    def __init__(self, context: Context):
        self.context = context

    def reset(self) -> None:
        """Start of an episode (state kept between steps is cleared here)."""

    @abc.abstractmethod
    def act(self, step: StepInput) -> Decision:
        """The action for this step."""


def residual_norm(predict, state: np.ndarray, actions: np.ndarray, target: np.ndarray) -> np.ndarray:
    """||tau_opt(t+1) - f(s_t, a)|| for a batch of candidate actions (eq. mainopt)."""
    return held_action_residual(predict, state, actions, target, 1)


def held_action_residual(predict, state: np.ndarray, actions: np.ndarray, target: np.ndarray,
                         steps: int) -> np.ndarray:
    """||tau_opt(t+H) - f^H(s_t, a)||: each candidate held for H steps through the model f.

    With H = 1 this is eq. (mainopt). H > 1 is our extension: for the car a
    steering command moves the position only after several 0.01 s steps, so a
    one-step residual cannot see lateral error at all.
    """
    actions = np.atleast_2d(actions)
    s = np.broadcast_to(state, (actions.shape[0], state.shape[-1]))
    for _ in range(steps):
        s = predict(s, actions)
    return np.linalg.norm(s - target, axis=1)


def lookahead_target(step: "StepInput", steps: int) -> tuple[np.ndarray, int]:
    """The target tau_opt(t+H) and the H actually available before the horizon ends."""
    if step.future is None or steps <= 1:
        return step.target, 1
    h = min(steps, len(step.future))
    return step.future[h - 1], h


def compare_with_policy(context: Context, step: StepInput, candidate: np.ndarray) -> tuple[np.ndarray, bool]:
    """Eq. (12): keep the candidate only if the deep surrogate says it tracks better than pi*."""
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
