"""The per-step loop (Algorithm 1, generalised to any method).

Every method of a run shares the task, variant, seed and tau_opt. At each step
the loop asks the method for an action, applies it in the environment, certifies
the residual reach set of the applied action (Lemma 2, certify.py) where
surrogates exist, and propagates the state set of Algorithm 1 with the deep
surrogate and Sigma_NN (calibrated by default, see ``[adapter] state_set``).
Where the task declares ``[safety]``, the method's world sets (mjadapt.safety.world)
score the world reach set and tubes of every applied action against the real state,
and ``+safe`` filters the action before it is applied. What it sees goes to observers as records (records.py): the trace accumulator
(trace.py) always, the recording (display.py) when there is one.

A non-finite state, action or tracking error (or a MuJoCo PhysicsError) ends
that method's episode as *diverged* at step k: the trace keeps the finite
steps before k, ``metrics`` reports ``diverged_at = k``, the recording marks
the step, and the run goes on with the next method.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Sequence

import numpy as np
from dm_control.rl.control import PhysicsError
from scipy import stats
from tqdm.auto import tqdm

from mjadapt.adapters.base import Context, Decision, StepInput
from mjadapt.episode.certify import StepCertifier
from mjadapt.episode.records import CERT_OK, EpisodeEnd, Event, Observer, StepRecord, Trace
from mjadapt.episode.trace import TraceBuilder
from mjadapt.methods import Method, MethodSpec
from mjadapt.safety.world import WorldSets
from mjadapt.scenarios import schedule
from mjadapt.scenarios.base import clip_action

Divergence = tuple[int, str]   # (step, reason)


def run_method(context: Context, spec: MethodSpec, env, steps: int, *, certifier=None,
               observers: Sequence[Observer] = (), progress: bool | str = False,
               budget_ms: float | None = None) -> Trace:
    """One method's episode of ``steps`` steps in ``env`` (fresh: it is reset here).

    certifier: a ReachCertifier of this method alone (None: no certificates);
    observers: get every record besides the trace accumulator (e.g. the recording's
    :class:`~mjadapt.episode.display.RecordingObserver`); progress: a bar (a string
    names it); budget_ms: the measured budget of an optimiser with ``budget_from``
    (see :class:`mjadapt.methods.Method`).
    """
    # pi* reads its observation in this environment (cruise: v_err with its own v_set)
    context = dataclasses.replace(context, policy=context.policy.for_environment(context.task, env.params))
    kit = context.safety
    world = None
    if kit is not None and kit.tubes is not None and context.surrogates is not None:
        world = WorldSets(kit, context.surrogates, context.low, context.high, steps, safe=spec.safe)
    method = Method(context, spec, budget_ms=budget_ms, world=world)
    method.reset()
    kind = getattr(context.task.adapter, "state_set", "calibrated")
    trace = TraceBuilder(spec, context.policy.tau_opt, len(context.task.episode.action_names),
                         method.rate_weight, kind if context.surrogates is not None else None,
                         schedule.first_change_step(env.params, context.task.episode.dt))
    episode = _Episode(context, method, env, kind, certifier, [trace, *observers])
    diverged = episode.start()
    t_start = time.perf_counter()
    desc = progress if isinstance(progress, str) else spec.text  # run.execute passes "method i/N ..."
    bar = tqdm(range(steps), desc=desc, disable=not progress or diverged is not None, leave=False,
               mininterval=1.0)
    for k in bar:
        if diverged is not None:
            break
        diverged = episode.step(k)
    bar.close()
    episode.end(diverged, time.perf_counter() - t_start)
    return trace.trace


class _Episode:
    """What one method's episode carries from step to step: s_t, its state set, a_{t-1}."""

    def __init__(self, context: Context, method: Method, env, kind: str, certifier,
                 observers: list[Observer]):
        self.context, self.method, self.env, self.observers = context, method, env, observers
        self.task, self.name = context.task, method.spec.text
        self.tau = context.policy.tau_opt
        self.sur = context.surrogates
        self.kind = kind
        self.other = "paper" if kind == "calibrated" else "calibrated"
        self.certs = StepCertifier(context, method.spec, certifier)
        self.world = method.world
        self.violating: set[str] = set()     # hard constraints the current state violates
        self.state_set = None            # Algorithm 1's (mean, Sigma) for the current state
        self.prev_action = None

    def start(self) -> Divergence | None:
        """Reset the environment and record s_0 (with a state set around it)."""
        obs = self.env.reset().observation
        s = self.s = np.asarray(obs["state"], dtype=np.float64)
        self.rho_state = float(stats.chi2.ppf(self.task.adapter.probability, s.shape[0]))
        if self.sur is not None:  # s_1 is observed: a set around it with the surrogate's spread
            _, cov0 = self.sur.state_set(s[None], self.context.policy(s)[None], self.kind)
            self.state_set = (s.copy(), cov0[0])
        self._emit(StepRecord(self.name, 0, s, obs, self.tau[0], float(np.linalg.norm(self.tau[0] - s)),
                              state_set=self.state_set, rho=self.rho_state))
        return _non_finite("state", s, 0)

    def step(self, k: int) -> Divergence | None:
        """Decide a_k at s_k, certify it, apply it, observe s_{k+1}; the divergence if any."""
        s = self.s
        pa = np.asarray(self.context.policy(s), dtype=np.float64)
        sdp_set = self._sdp_state_set()
        decision = self._decide(k, s, pa, sdp_set)
        a = np.asarray(decision.action, dtype=np.float64).reshape(pa.shape)
        if not np.all(np.isfinite(a)):
            a, decision.fallback, decision.reason = pa, True, "non-finite action"
        diverged = _non_finite("action (pi* as well)", a, k)
        if diverged is not None:
            return diverged
        a = clip_action(self.task, a)
        if decision.fallback or decision.kept_policy:  # k + 1: the row showing it
            self._event(k + 1, "fallback" if decision.fallback else "kept_policy",
                        decision.reason or "eq. (12) chose pi* over the candidate")
        cert = self.certs.step(k, self.state_set, sdp_set, self.rho_state, a, decision, self.tau)
        if cert is not None and cert["status"] != CERT_OK:
            self._event(k + 1, "certificate_failure", f"reach SDP (Lemma 2) failed: {cert['status']}")
        world = self._world(k, s, a, decision, cert)
        record = StepRecord(self.name, k + 1, None, target=self.tau[k + 1], action=a, policy_action=pa,
                            decision=decision, cert=cert, rho=self.rho_state, world=world)
        return self._apply(k, record)

    def _world(self, k: int, s, a, decision: Decision, cert) -> dict | None:
        """The world sets of the applied action (and +safe's intervention as an event)."""
        if self.world is None:
            return None
        info = decision.info.get("safety")
        if info is not None and info["intervened"]:
            how = "certified" if info["certified"] else "nothing certified: backup"
            self._event(k + 1, "safety_intervention" if info["certified"] else "safety_uncertified",
                        f"+safe replaced {np.round(info['proposal'], 4).tolist()} by "
                        f"{np.round(a, 4).tolist()} ({how})")
        reach = cert["reach"] if cert is not None and cert.get("reach") is not None else None
        self.world.decided(k, s, a, reach)
        return self.world.last

    def _sdp_state_set(self):
        """The state set in mu_NN's input space (embedded for the car), once per step."""
        if self.sur is None:
            return None
        try:  # an ill-conditioned state set must not end the episode: no SDP input this step
            return self.sur.embedded_state_set(*self.state_set, self.rho_state, self.context.rho)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError):
            return None

    def _decide(self, k: int, s, pa, sdp_set) -> Decision:
        spec = self.method.spec
        step = StepInput(k, s, pa, self.tau[k + 1], self.state_set, self.env if self.method.needs_env else None,
                         future=self.tau[k + 1: k + 1 + spec.horizon], sdp_state_set=sdp_set,
                         prev_action=self.prev_action)
        try:
            return self.method.act(step)
        except Exception as err:  # a method bug must not end the episode: count it, use pi*
            return Decision(pa, fallback=True, reason=f"{err.__class__.__name__}: {err}")

    def _apply(self, k: int, record: StepRecord) -> Divergence | None:
        """Step the environment with the record's action; Algorithm 1's next state set."""
        a, prev_s = record.action, self.s
        try:
            obs = self.env.step(a).observation
        except PhysicsError as err:  # MuJoCo's own divergence check (bad qacc, bad ctrl)
            self._emit(record)
            return k + 1, f"PhysicsError: {str(err).splitlines()[0]}"
        s = np.asarray(obs["state"], dtype=np.float64)
        error = float(np.linalg.norm(self.tau[k + 1] - s))
        diverged = _non_finite("state", s, k + 1) or _non_finite("tracking error", error, k + 1)
        if diverged is not None:
            self._emit(record)
            return diverged
        self.certs.arrive(k + 1, s)
        if self.world is not None:
            violated = set(self.world.arrived(k + 1, s))
            for name in sorted(violated - self.violating):
                self._event(k + 1, "constraint_violation", f"the real state violates the hard constraint {name!r}")
            self.violating = violated
        if self.sur is not None:  # Algorithm 1: next state set from the deep surrogate and Sigma
            mean, covs = self.sur.state_sets(prev_s[None], a[None])
            self.state_set = (mean[0], covs[self.kind][0])
            record.state_set, record.other_cov = self.state_set, covs[self.other][0]
            record.model_error = float(np.linalg.norm(self.sur.mu(prev_s, a) - s))
            if self.context.reference is not None:
                record.reference_error = float(np.linalg.norm(self.context.reference.mu(prev_s, a) - s))
            if getattr(self.sur, "online", False):   # after the step's predictions were made and checked
                record.update_ms = self._learn(prev_s, a, s)
        record.state, record.observation, record.error = s, obs, error
        self.s, self.prev_action = s, a
        self._emit(record)
        return None

    def _learn(self, s, a, s_next) -> float:
        """~online: the surrogates learn the transition; whatever holds programs of the old net
        (the optimiser, the certifier) rebuilds. Its wall time (ms)."""
        start = time.perf_counter()
        self.sur.learn(s, a, s_next)
        self.method.model_updated()
        self.certs.model_updated()
        return (time.perf_counter() - start) * 1e3

    def end(self, diverged: Divergence | None, wall_s: float) -> None:
        if diverged is not None:
            self._event(diverged[0], "diverged", diverged[1])
        at, why = diverged if diverged is not None else (None, None)
        end = EpisodeEnd(self.name, at, why, wall_s, self.certs.summary(),
                         None if self.world is None else self.world.summary())
        for o in self.observers:
            o.on_end(end)

    def _emit(self, record: StepRecord) -> None:
        for o in self.observers:
            o.on_step(record)

    def _event(self, k: int, kind: str, text: str) -> None:
        event = Event(self.name, k, kind, text)
        for o in self.observers:
            o.on_event(event)


def _non_finite(what: str, value, k: int) -> Divergence | None:
    """(k, reason) if ``value`` holds NaN/inf, else None."""
    if np.all(np.isfinite(value)):
        return None
    return k, f"non-finite {what} at step {k}"
