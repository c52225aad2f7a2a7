"""What the episode loop tells its observers, and what one method's episode produced.

The loop (loop.py) emits, per method: a :class:`StepRecord` for the initial
observation (k = 0) and for every step whose action was applied (k >= 1; ``state``
is None when that step diverged), an :class:`Event` for each decision worth marking
(a fallback, eq. (12) keeping pi*, a failed certificate, the divergence) and one
:class:`EpisodeEnd`. Observers implement :class:`Observer`: the trace accumulator
(trace.py, which builds the :class:`Trace` the metrics read) is one, the recording
(display.py) another.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mjadapt.adapters.base import Decision

CERT_OK = "ok"   # Trace.cert_status of a step whose certificate succeeded


@dataclass
class StepRecord:
    """One step as the loop saw it.

    k = 0: the initial observation s_0 (no action). k >= 1: the step from s_{k-1}
    under the applied action a_{k-1}, decided at s_{k-1}; ``state`` is None when that
    step diverged (the environment raised or returned a non-finite state): its
    decision and certificate still count, its state does not.
    """

    method: str                                   # the resolved spec
    k: int
    state: np.ndarray | None                      # s_k
    observation: dict | None = None               # the environment's observation of s_k
    target: np.ndarray | None = None              # tau_opt(k)
    error: float | None = None                    # ||tau_opt(k) - s_k||
    action: np.ndarray | None = None              # a_{k-1} as applied (clipped to the box)
    policy_action: np.ndarray | None = None       # pi*(s_{k-1})
    decision: Decision | None = None              # the method's decision at s_{k-1}
    cert: dict | None = None                      # Lemma 2 for a_{k-1} (certify.certify_step); None: not certified
    state_set: tuple[np.ndarray, np.ndarray] | None = None   # Algorithm 1's (mean, Sigma) for s_k
    other_cov: np.ndarray | None = None           # Sigma of the other kind (calibrated / paper's) for s_k
    rho: float | None = None                      # chi2 radius of the state set's p-confidence ellipsoid
    world: dict | None = None                     # the world sets of a_{k-1} (safety.world.WorldSets.last)
    model_error: float | None = None              # ||mu_NN(s_{k-1}, a_{k-1}) - s_k||, mu_NN as it decided
    reference_error: float | None = None          # the same for the reference surrogates (Context.reference)
    update_ms: float | None = None                # ~online: the update after this step (learn + rebuilds)

    @property
    def completed(self) -> bool:
        """The step reached a state (False: it diverged on the way)."""
        return self.state is not None

    @property
    def confidence(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The p-confidence ellipsoid E(mu, rho Sigma) of the state set, for display."""
        return None if self.state_set is None else (self.state_set[0], self.rho * self.state_set[1])


@dataclass(frozen=True)
class Event:
    """A decision worth marking, at timeline step ``k`` (the row showing its action).

    kind: "fallback", "kept_policy", "certificate_failure", "diverged", "safety_intervention",
    "safety_uncertified" or "constraint_violation"."""

    method: str
    k: int
    kind: str
    text: str


@dataclass(frozen=True)
class EpisodeEnd:
    """How a method's episode ended."""

    method: str
    diverged_at: int | None           # step of the first non-finite state/action/cost
    diverged_reason: str | None
    wall_s: float                     # the loop's wall time (after setup)
    reach_h: dict | None = None       # the H-step certificates' summary (certify.HorizonReach)
    safety: dict | None = None        # the world sets' summary (safety.world.WorldSets.summary)


class Observer:
    """Receives one method's episode as it runs; override what you need (all no-ops)."""

    def on_step(self, record: StepRecord) -> None:
        """A step (k = 0: the initial observation); in order, once per k."""

    def on_event(self, event: Event) -> None:
        """A marked decision, emitted when it happens (before its step's record)."""

    def on_end(self, end: EpisodeEnd) -> None:
        """The episode is over (after its last record and events)."""


@dataclass
class Trace:
    """Everything one method's episode produced (arrays over steps)."""

    method: str                        # the resolved spec
    states: np.ndarray                 # (T+1, n)
    actions: np.ndarray                # (T, m)
    errors: np.ndarray                 # (T+1,) ||tau_opt(t) - s_t||
    solve_ms: list[float | None]
    solver_ms: list[float | None]
    fallbacks: int                     # failures only (solver, exception, non-finite action)
    fallback_reasons: dict[str, int]
    self_check: list[float]            # per certified ok step: MC fraction inside (solver check)
    extras: dict[str, np.ndarray]      # (T+1,) per scenario extra (gap, safe_gap, ...)
    wall_s: float
    info: dict = field(default_factory=dict)
    components: dict = field(default_factory=dict)
    kept_policy: int | None = None     # +cmp: steps where eq. (12) chose pi* (None without +cmp)
    diverged_at: int | None = None     # step of the first non-finite state/action/cost
    diverged_reason: str | None = None
    # per step t (length T); None where it does not apply
    in_state_set: list[bool | None] = field(default_factory=list)        # s_{t+1} in the set in use
    in_other_state_set: list[bool | None] = field(default_factory=list)  # ... in the other kind
    cert_status: list[str | None] = field(default_factory=list)   # None: not certified; CERT_OK; reason
    in_reach_set: list[bool | None] = field(default_factory=list)  # real residual inside Omega
    soundness_outside: list[int | None] = field(default_factory=list)  # true-set samples outside
    volume_ratio: list[float | None] = field(default_factory=list)
    normalized_errors: np.ndarray | None = None   # (T+1,) ||(tau_opt(t) - s_t) / scale||
    state_set_kind: str | None = None
    model_errors: list[float | None] = field(default_factory=list)      # per step t: mu_NN's one-step error
    reference_errors: list[float | None] = field(default_factory=list)  # ... of the reference surrogates
    update_ms: list[float] = field(default_factory=list)                # ~online: per update
    change_step: int | None = None     # first step after a scheduled parameter change (None: no schedule)
