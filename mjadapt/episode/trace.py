"""The trace accumulator: an observer that turns one episode's records into a Trace.

Besides collecting states, actions, errors and decision times it scores every
completed step against the real state (metrics.py says what each check means):
whether s_{t+1} lies in Algorithm 1's state set (the kind in use and the other) and
whether the real residual tau_opt(t+1) - s_{t+1} lies in the step's certificate.
A step that diverged still counts its decision (fallback, budget, self-check), not
its state; a diverged start (k = 0) keeps no state at all.
"""

from __future__ import annotations

import numpy as np

from mjadapt.episode.metrics import STEP_STATS, error_scale
from mjadapt.episode.records import EpisodeEnd, Observer, StepRecord, Trace
from mjadapt.methods import MethodSpec
from mjadapt.sdp.ellipsoids import ellipsoid_form

#: The per-step check lists of a Trace, in its field order.
CHECKS = ("in_state_set", "in_other_state_set", "cert_status", "in_reach_set", "soundness_outside",
          "volume_ratio")


class TraceBuilder(Observer):
    """Accumulates a method's episode; :attr:`trace` is its Trace after ``on_end``."""

    def __init__(self, spec: MethodSpec, tau: np.ndarray, action_dim: int,
                 rate_weight: float | None, state_set_kind: str | None, change_step: int | None = None):
        self.spec, self.tau, self.m = spec, tau, action_dim
        self.rate_weight, self.kind = rate_weight, state_set_kind
        self.scale = error_scale(tau)
        self.states, self.actions, self.errors, self.nerrors = [], [], [], []
        self.extras: dict[str, list] = {}
        self.solve_ms, self.solver_ms, self.self_check = [], [], []
        self.checks: dict[str, list] = {name: [] for name in CHECKS}
        self.fallbacks, self.reasons, self.budget_hits = 0, {}, None
        self.kept = 0 if spec.compare else None
        self.step_stats: dict[str, list[float]] = {}
        self.model_errors, self.reference_errors, self.update_ms = [], [], []
        self.change_step = change_step
        self.n_state = 0
        self.trace: Trace | None = None

    def on_step(self, r: StepRecord) -> None:
        if r.k == 0:
            self.n_state = len(r.state)
            self.extras = {k: [] for k, v in r.observation.items() if k not in ("state", "body_pose")}
            self._observe(r)
            return
        self._count(r)
        if r.completed:
            self.solve_ms.append(r.decision.solve_ms)
            self.solver_ms.append(r.decision.solver_ms)
            self.actions.append(r.action)
            self._observe(r)
            self._check(r)
            self.model_errors.append(r.model_error)
            self.reference_errors.append(r.reference_error)
        if r.update_ms is not None:
            self.update_ms.append(r.update_ms)

    def _observe(self, r: StepRecord) -> None:
        self.states.append(r.state)
        self.errors.append(r.error)
        self.nerrors.append(float(np.linalg.norm((r.target - r.state) / self.scale)))
        for key in self.extras:
            self.extras[key].append(np.asarray(r.observation[key], float))

    def _count(self, r: StepRecord) -> None:
        """The decision's part: counted whether or not its step reached a state."""
        d = r.decision
        if d.fallback:
            self.fallbacks += 1
            key = d.reason or "unspecified failure"
            self.reasons[key] = self.reasons.get(key, 0) + 1
        elif d.kept_policy:
            self.kept += 1
        if "budget_hit" in d.info:  # time-budgeted methods: how often the cap cut the search
            self.budget_hits = (self.budget_hits or 0) + bool(d.info["budget_hit"])
        for name in STEP_STATS:
            if name in d.info:
                self.step_stats.setdefault(name, []).append(float(d.info[name]))
        if r.cert is not None and r.cert["self_check"] is not None:
            self.self_check.append(r.cert["self_check"])

    def _check(self, r: StepRecord) -> None:
        """Step t's truth: s_{t+1} in the state sets, the real residual in the certificate."""
        c, cert = self.checks, r.cert
        in_use = other = None
        if r.state_set is not None:
            mean, cov = r.state_set
            in_use = _inside(r.state, mean, r.rho * cov)
            other = _inside(r.state, mean, r.rho * r.other_cov)
        c["in_state_set"].append(in_use)
        c["in_other_state_set"].append(other)
        c["cert_status"].append(None if cert is None else cert["status"])
        inside = outside = ratio = None
        if cert is not None and cert["omega"] is not None:
            r_real = np.asarray(r.target, float) - r.state
            inside = bool(ellipsoid_form(r_real, cert["omega"], cert["centre"])[0] <= 1.0 + 1e-9)
            outside, ratio = cert["outside"], cert["volume_ratio"]
        c["in_reach_set"].append(inside)
        c["soundness_outside"].append(outside)
        c["volume_ratio"].append(ratio)

    def on_end(self, end: EpisodeEnd) -> None:
        states, errors = self.states, self.errors
        if end.diverged_at == 0:  # nothing finite to keep: the initial state itself
            states, errors = [], []
        n_states, n_actions = len(states), len(self.actions)
        spec = self.spec
        self.trace = Trace(
            spec.text, np.array(states).reshape(n_states, -1) if states else np.zeros((0, self.n_state)),
            np.array(self.actions).reshape(n_actions, self.m), np.array(errors), self.solve_ms,
            self.solver_ms, self.fallbacks, self.reasons, self.self_check,
            {key: np.array(v[:n_states]) for key, v in self.extras.items()}, end.wall_s,
            {"budget_hit_steps": self.budget_hits, "action_rate_weight": self.rate_weight,
             "step_stats": self.step_stats, "reach_h": end.reach_h, "safety": end.safety},
            components=spec.components, kept_policy=self.kept, diverged_at=end.diverged_at,
            diverged_reason=end.diverged_reason, normalized_errors=np.array(self.nerrors[:n_states]),
            state_set_kind=self.kind, model_errors=self.model_errors[:n_actions],
            reference_errors=self.reference_errors[:n_actions], update_ms=self.update_ms,
            change_step=self.change_step, **{key: v[:n_actions] for key, v in self.checks.items()})


def _inside(x, mean, shape) -> bool:
    """x in {y : (y - mean)' shape^-1 (y - mean) <= 1}."""
    d = np.asarray(x, float) - mean
    return bool(d @ np.linalg.solve(shape, d) <= 1.0)
