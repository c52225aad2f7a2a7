"""The per-step loop (Algorithm 1, generalised to any adapter) and its metrics.

Every method of a run shares the task, variant, seed and tau_opt. At each
step the loop asks the adapter for an action, applies it in the environment,
certifies the residual reach set of the applied action (Lemma 2) where
surrogates exist, and propagates the state set of Algorithm 1 with the deep
surrogate and Sigma_NN (calibrated by default, see ``[adapter] state_set``).

Truth is measured against the real MuJoCo state, per step (Trace) and per run
(metrics):

* state set: E(mu*_NN(s_t, a_t), rho Sigma(s_t, a_t)), rho = chi2.ppf(p, n), is the
  set Algorithm 1 predicts for s_{t+1}; ``state_set_coverage`` is the fraction of
  steps whose real s_{t+1} lies in it (nominal p), for the set in use and, beside
  it, for the other kind (calibrated / the paper's Sigma_NN).
* reach set: the certificate of step t bounds r = tau_opt(t+1) - mu_NN(s, a_t) for
  every s in the state set of s_t: (r - c)'Omega(r - c) <= 1. Its real counterpart
  is the real residual r_real = tau_opt(t+1) - s_{t+1}, i.e. the check is whether
  the real next state lies in the reach set as displayed, {tau_opt(t+1) - r}
  (centre tau_opt(t+1) - c). The certificate bounds the surrogate's prediction,
  not the process noise or the surrogate's error, so this can be below 1: it is
  the honest figure. ``reach_coverage`` is the fraction of certified steps inside.
* ``certificate_self_check``: Monte-Carlo samples of the SDP's own input set
  through the same folded net (a solver check, 1.0 up to tolerance);
  ``certificate_soundness_outside``: samples of the TRUE state set pushed through
  the full pipeline (embedder, mu_NN) that fall outside Omega (0 if sound end to end);
  ``certificate_volume_ratio``: certified volume over the minimum-volume ellipsoid
  of the residuals of TIGHTNESS_SAMPLES surface states (1 is perfectly tight); ``certificate_failures``: certified
  steps whose SDP failed, by reason (never dropped; per-step flags in the Trace).

A non-finite state, action or tracking error (or a MuJoCo PhysicsError) ends
that method's episode as *diverged* at step k: the trace keeps the finite
steps before k, ``metrics`` reports ``diverged_at = k``, the recording marks
the step, and the run goes on with the next method.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
from dm_control.rl.control import PhysicsError
from scipy import stats
from tqdm.auto import tqdm

from mjadapt.adapters import Context, Decision, StepInput
from mjadapt.methods import MethodSpec, build
from mjadapt.scenarios.base import clip_action


CERT_OK = "ok"   # Trace.cert_status of a step whose certificate succeeded
# Surface samples of the true state set behind the tightness ratio (and the soundness
# count): the minimum-volume ellipsoid of 256 residuals in 7-D is ~1.5x too small, which
# made a certificate within 2x of the 20 000-sample figure read as 3x.
TIGHTNESS_SAMPLES = 2000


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


def error_scale(tau: np.ndarray) -> np.ndarray:
    """Per-component scale of tracking_error_normalized: the range of tau_opt in it.

    Fixed per task (tau_opt is deterministic), in the state's own units, so an
    error of 1 means "as large as the reference's whole excursion in that
    component"; no component (e.g. the unbounded cruise int v_err) dominates
    the norm by its units. Components constant along tau_opt fall back to
    1e-3 of the largest range.
    """
    span = np.ptp(np.asarray(tau, float), axis=0)
    return np.maximum(span, 1e-3 * max(float(span.max()), 1e-12))


def run_method(context: Context, method: str | MethodSpec, env, steps: int, recorder=None,
               certifier=None, progress: bool | str = False) -> Trace:
    task = context.task
    # pi* reads its observation in this environment (cruise: v_err with its own v_set)
    context = dataclasses.replace(context, policy=context.policy.for_environment(task, env.params))
    adapter = build(context, method)
    spec = adapter.spec
    method = spec.text
    adapter.reset()
    tau = context.policy.tau_opt
    scale = error_scale(tau)
    sur = context.surrogates
    rng = np.random.default_rng(context.seed)
    kind = getattr(task.adapter, "state_set", "calibrated")
    other = "paper" if kind == "calibrated" else "calibrated"

    ts = env.reset()
    obs = ts.observation
    s = np.asarray(obs["state"], dtype=np.float64)
    states, actions, errors = [s], [], [float(np.linalg.norm(tau[0] - s))]
    nerrors = [float(np.linalg.norm((tau[0] - s) / scale))]
    extras = {k: [np.asarray(v, float)] for k, v in obs.items() if k not in ("state", "body_pose")}
    solve_ms, solver_ms, self_check = [], [], []
    checks = {"in_state_set": [], "in_other_state_set": [], "cert_status": [], "in_reach_set": [],
              "soundness_outside": [], "volume_ratio": []}
    fallbacks, reasons, budget_hits = 0, {}, None
    kept = 0 if spec.compare else None
    state_set = None
    rho_state = float(stats.chi2.ppf(task.adapter.probability, s.shape[0]))
    if sur is not None:  # s_1 is observed: a set around it with the surrogate's spread
        _, cov0 = sur.state_set(s[None], context.policy(s)[None], kind)
        state_set = (s.copy(), cov0[0])
    if recorder is not None:
        recorder.log_step(method, 0, s, None, errors[0], body_pose=_pose(obs), extras=_scalars(obs),
                          state_set=_confidence(state_set, rho_state))
    step_stats: dict[str, list[float]] = {}
    reach_h = HorizonReach(context, spec, certifier, rng)
    t_start = time.perf_counter()
    diverged = _non_finite("state", s, 0)
    desc = progress if isinstance(progress, str) else method  # run.execute passes "method i/N ..."
    bar = tqdm(range(steps), desc=desc, disable=not progress or diverged is not None, leave=False,
               mininterval=1.0)
    for k in bar:
        if diverged is not None:
            break
        pa = np.asarray(context.policy(s), dtype=np.float64)
        sdp_set = None
        if sur is not None:
            try:  # an ill-conditioned state set must not end the episode: no SDP input this step
                sdp_set = sur.embedded_state_set(*state_set, rho_state, context.rho)
            except (np.linalg.LinAlgError, ValueError, FloatingPointError):
                sdp_set = None
        step = StepInput(k, s, pa, tau[k + 1], state_set, env if adapter.needs_env else None,
                         future=tau[k + 1: k + 1 + spec.horizon], sdp_state_set=sdp_set,
                         prev_action=actions[-1] if actions else None)
        try:
            decision = adapter.act(step)
        except Exception as err:  # a method bug must not end the episode: count it, use pi*
            decision = Decision(pa, fallback=True, reason=f"{err.__class__.__name__}: {err}")
        a = np.asarray(decision.action, dtype=np.float64).reshape(pa.shape)
        if not np.all(np.isfinite(a)):
            a, decision.fallback, decision.reason = pa, True, "non-finite action"
        diverged = _non_finite("action (pi* as well)", a, k)
        if diverged is not None:
            break
        a = clip_action(task, a)
        if recorder is not None and (decision.fallback or decision.kept_policy):  # k + 1: the row showing it
            recorder.log_event(method, k + 1, "fallback" if decision.fallback else "kept_policy",
                               decision.reason or "eq. (12) chose pi* over the candidate")
        if decision.fallback:
            fallbacks += 1
            key = decision.reason or "unspecified failure"
            reasons[key] = reasons.get(key, 0) + 1
        elif decision.kept_policy:
            kept += 1
        solve_ms.append(decision.solve_ms)
        solver_ms.append(decision.solver_ms)
        if "budget_hit" in decision.info:  # time-budgeted methods: how often the cap cut the search
            budget_hits = (budget_hits or 0) + bool(decision.info["budget_hit"])
        for name in STEP_STATS:
            if name in decision.info:
                step_stats.setdefault(name, []).append(float(decision.info[name]))
        reach_h.start(k, sdp_set, a, decision, tau)

        cert = None
        if certifier is not None and sdp_set is not None and k % task.adapter.certify_every == 0:
            try:
                cert = _certify(context, certifier, state_set, sdp_set, rho_state, a, tau[k + 1], rng)
            except (np.linalg.LinAlgError, ValueError, FloatingPointError) as err:
                cert = {**_NO_CERT, "status": f"exception: {err.__class__.__name__}: {err}"}
            if cert["status"] != CERT_OK and recorder is not None:
                recorder.log_event(method, k + 1, "certificate_failure",
                                   f"reach SDP (Lemma 2) failed: {cert['status']}")
            if cert["self_check"] is not None:
                self_check.append(cert["self_check"])

        prev_s = s
        try:
            ts = env.step(a)
        except PhysicsError as err:  # MuJoCo's own divergence check (bad qacc, bad ctrl)
            diverged = (k + 1, f"PhysicsError: {str(err).splitlines()[0]}")
            break
        obs = ts.observation
        s = np.asarray(obs["state"], dtype=np.float64)
        error = float(np.linalg.norm(tau[k + 1] - s))
        diverged = _non_finite("state", s, k + 1) or _non_finite("tracking error", error, k + 1)
        if diverged is not None:
            break
        states.append(s)
        actions.append(a)
        errors.append(error)
        nerrors.append(float(np.linalg.norm((tau[k + 1] - s) / scale)))
        reach_h.arrive(k + 1, s)
        for key in extras:
            extras[key].append(np.asarray(obs[key], float))
        _check_step(checks, cert, tau[k + 1], s)
        if sur is not None:  # Algorithm 1: next state set from the deep surrogate and Sigma
            mean, covs = sur.state_sets(prev_s[None], a[None])
            cov, cov_other = covs[kind], covs[other]
            state_set = (mean[0], cov[0])
            checks["in_state_set"][-1] = _inside(s, mean[0], rho_state * cov[0])
            checks["in_other_state_set"][-1] = _inside(s, mean[0], rho_state * cov_other[0])
        if recorder is not None:
            recorder.log_step(method, k + 1, s, a, errors[-1], solve_ms=decision.solve_ms,
                              state_set=_confidence(state_set, rho_state),
                              reach_set=None if cert is None else cert["reach"],
                              body_pose=_pose(obs), extras=_scalars(obs), policy_action=pa)
    bar.close()
    if diverged is not None:
        if diverged[0] == 0:  # nothing finite to keep: the initial state itself
            states, errors = [], []
        del solve_ms[len(actions):], solver_ms[len(actions):]
        if recorder is not None:
            recorder.log_event(method, diverged[0], "diverged", diverged[1])
    n_states = len(states)
    m = len(task.episode.action_names)
    return Trace(method, np.array(states).reshape(n_states, -1) if states else np.zeros((0, len(s))),
                 np.array(actions).reshape(len(actions), m), np.array(errors), solve_ms, solver_ms,
                 fallbacks, reasons, self_check,
                 {key: np.array(v[:n_states]) for key, v in extras.items()},
                 time.perf_counter() - t_start,
                 {"budget_hit_steps": budget_hits, "action_rate_weight": adapter.rate_weight,
                  "step_stats": step_stats, "reach_h": reach_h.summary()},
                 components=spec.components, kept_policy=kept,
                 diverged_at=None if diverged is None else diverged[0],
                 diverged_reason=None if diverged is None else diverged[1],
                 normalized_errors=np.array(nerrors[:n_states]),
                 state_set_kind=kind if sur is not None else None,
                 **{key: v[:len(actions)] for key, v in checks.items()})


def _inside(x, mean, shape) -> bool:
    """x in {y : (y - mean)' shape^-1 (y - mean) <= 1}."""
    d = np.asarray(x, float) - mean
    return bool(d @ np.linalg.solve(shape, d) <= 1.0)


def _check_step(checks: dict, cert: dict | None, target, s_next) -> None:
    """Append step t's entries (the state-set ones are filled in by the caller)."""
    from mjadapt.sdp.certificate import ellipsoid_form

    checks["in_state_set"].append(None)
    checks["in_other_state_set"].append(None)
    checks["cert_status"].append(None if cert is None else cert["status"])
    inside = outside = ratio = None
    if cert is not None and cert["omega"] is not None:
        r_real = np.asarray(target, float) - s_next
        inside = bool(ellipsoid_form(r_real, cert["omega"], cert["centre"])[0] <= 1.0 + 1e-9)
        outside, ratio = cert["outside"], cert["volume_ratio"]
    checks["in_reach_set"].append(inside)
    checks["soundness_outside"].append(outside)
    checks["volume_ratio"].append(ratio)


def _non_finite(what: str, value, k: int) -> tuple[int, str] | None:
    """(k, reason) if ``value`` holds NaN/inf, else None."""
    if np.all(np.isfinite(value)):
        return None
    return k, f"non-finite {what} at step {k}"


#: Per-step numbers an optimiser may put in its decision info; metrics report their median.
STEP_STATS = ("relaxation_gap", "a_c_norm")


class HorizonReach:
    """H-step reach certificate of the SDP methods with a horizon, every H steps.

    Lemma 2 on mu_NN unrolled H times with the chosen action(s) folded in (held action,
    or the sequence's plan): the certified ellipsoid of the residual tau_opt(t+H) - s_{t+H}
    for s_t in the embedded state set; real coverage is whether the MuJoCo state at t+H
    lies in it. Within 1e-9 the same unrolled net as lifted-sdp@H (sdp.unroll).
    """

    METHODS = ("lifted-sdp", "lifted-sdp-seq", "paper-sdp")

    def __init__(self, context, spec, certifier, rng):
        self.on = (certifier is not None and spec.horizon > 1 and spec.optimiser in self.METHODS)
        self.h, self.context, self.rng = spec.horizon, context, rng
        self.pending, self.hits, self.volumes, self.failed = {}, [], [], 0
        if self.on:
            from mjadapt.sdp.certificate import ReachCertifier
            from mjadapt.sdp.unroll import HorizonNets

            self.nets = HorizonNets(context.surrogates, context.low, context.high)
            self.form = "sequence" if spec.optimiser == "lifted-sdp-seq" else "hold"
            # Single relaxed program, interval and symbolic bounds: on the unrolled net
            # (H × the hidden layers) branching ran a search of LPs and big compiles every H
            # steps (the cruise roster > 2 h), and LP bounds cost 20-30 s per certificate.
            self.certifier = ReachCertifier(self.nets.net(self.h, self.form), branch=0, lp_bounds=False)

    def start(self, k, sdp_set, action, decision, tau) -> None:
        if not self.on or k % self.h or sdp_set is None or k + self.h >= len(tau):
            return
        plan = decision.info.get("plan")
        if self.form == "hold":
            folded = action
        elif plan is not None and len(plan) == self.h:
            folded = np.concatenate([action, np.asarray(plan, float)[1:].reshape(-1)])
        else:
            return
        target = tau[k + self.h]
        res = self.certifier.certify(sdp_set[0], sdp_set[1], self.context.rho, folded, target)
        if not res.ok:
            self.failed += 1
            return
        centre = np.zeros_like(target) if res.centre is None else res.centre
        self.pending[k + self.h] = (target - centre, res.omega)   # {r: (r - c)' Omega (r - c) <= 1}
        self.volumes.append(-0.5 * float(np.linalg.slogdet(res.omega)[1]))

    def arrive(self, k, state) -> None:
        if k in self.pending:
            target, omega = self.pending.pop(k)
            r = target - state
            self.hits.append(float(r @ omega @ r <= 1.0))

    def summary(self) -> dict | None:
        if not self.on:
            return None
        return {"reach_h_coverage": float(np.mean(self.hits)) if self.hits else None,
                "reach_h_certified": len(self.hits), "reach_h_failed": self.failed,
                # log volume of the certified residual ellipsoid, up to the unit ball's constant
                "reach_h_log_volume_median": float(np.median(self.volumes)) if self.volumes else None}


def _confidence(state_set, rho: float):
    """The p-confidence ellipsoid E(mu, rho Sigma) of a Gaussian state set, for display."""
    return None if state_set is None else (state_set[0], rho * state_set[1])


def _pose(obs: dict):
    pose = obs.get("body_pose")
    if pose is None:
        return None
    return np.asarray(pose[:3]), np.asarray(pose[3:7])


def _scalars(obs: dict) -> dict[str, float] | None:
    out = {k: float(v) for k, v in obs.items() if k not in ("state", "body_pose") and np.ndim(v) == 0}
    return out or None


_NO_CERT = {"status": None, "omega": None, "centre": None, "reach": None, "self_check": None,
            "outside": None, "volume_ratio": None}


def _certify(context: Context, certifier, state_set, sdp_set, rho_state, action, target, rng) -> dict:
    """Lemma 2 for the applied action, checked three ways (see the module doc).

    Returns status (CERT_OK or the failure reason), omega and centre of the residual
    set, the reach set for display (a next-state ellipsoid centred on tau_opt(t+1) - c),
    the self-check, the end-to-end outside count and the volume ratio.
    """
    from mjadapt.sdp.certificate import (coverage, ellipsoid_form, sample_ellipsoid, sample_surface,
                                         volume_ratio)

    sur = context.surrogates
    mean, cov = sdp_set
    res = certifier.certify(mean, cov, context.rho, action, target)
    out = {"status": CERT_OK, "omega": None, "centre": None, "reach": None, "self_check": None,
           "outside": None, "volume_ratio": None}
    if not res.ok:
        out["status"] = f"{res.status}: {res.reason}" if res.reason else str(res.status)
        return out
    centre = np.zeros_like(target) if res.centre is None else res.centre
    n_mc = context.task.adapter.coverage_samples
    out.update(omega=res.omega, centre=centre,
               reach=(np.asarray(target) - centre, np.linalg.inv(res.omega)),
               self_check=coverage(sur.relu_net, mean, cov, context.rho, action, target, res.omega,
                                   n_mc, rng, centre=centre))
    # the truth: the state set itself (not the SDP's input set), through embedder and mu_NN
    s_mean, s_cov = state_set
    mu = lambda states: sur.mu(states, np.broadcast_to(action, (len(states), len(action))))
    surface = np.vstack([sample_surface(s_mean, s_cov, rho_state, TIGHTNESS_SAMPLES, rng),
                         _extreme_states(mu, s_mean, s_cov, rho_state, res.omega, TIGHTNESS_SAMPLES, rng)])
    pts = np.vstack([surface, sample_ellipsoid(s_mean, s_cov, rho_state, n_mc, rng)])
    r = np.asarray(target, float) - mu(pts)
    out["outside"] = int(np.sum(ellipsoid_form(r, res.omega, centre) > 1.0 + 1e-6))
    # tightness from the surface images (the extreme residuals; interior points only slow
    # Khachiyan down, they are inside the hull for the near-linear maps of a step)
    out["volume_ratio"] = volume_ratio(res.omega, r[:len(surface)])
    return out


def _extreme_states(mu, mean, cov, rho, omega, n: int, rng) -> np.ndarray:
    """States of E(mean, ρΣ) whose images reach furthest in n random output directions
    (to first order: s = mean ± √ρ ΣJᵀu/‖·‖, J by finite differences of the whole
    pipeline), so the residuals' minimum-volume ellipsoid sees the image's extremes:
    uniform surface samples alone miss them in 7-D and make the ratio read high."""
    mean = np.asarray(mean, float)
    half = np.sqrt(rho * np.clip(np.diag(cov), 0.0, None))
    h = np.maximum(1e-6 * half, 1e-12 * np.maximum(np.abs(mean), 1.0))
    base = mu(mean[None])[0]
    J = ((mu(mean[None] + np.diag(h)) - base) / h[:, None]).T          # ∂μ/∂s, (k, n)
    w, V = np.linalg.eigh(0.5 * (omega + omega.T))
    dirs = rng.normal(size=(n // 2, len(w))) @ (V / np.sqrt(np.clip(w, 1e-300, None))).T   # Ω-round
    uJ = dirs @ J
    g = uJ @ cov                                                        # ΣJᵀu per row
    norm = np.sqrt(np.clip(np.einsum("bi,bi->b", g, uJ), 1e-300, None))
    step = np.sqrt(rho) * g / norm[:, None]
    return np.vstack([mean + step, mean - step])


def _percentile(values: list[float | None], q: float) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.percentile(vals, q)) if vals else None


def _fraction(flags) -> float | None:
    vals = [bool(f) for f in flags if f is not None]
    return float(np.mean(vals)) if vals else None


def truth_metrics(trace: Trace) -> dict:
    """State-set and certificate checks against the real state (module doc); null if n/a."""
    status = [c for c in trace.cert_status if c is not None]
    failures = {}
    for c in status:
        if c != CERT_OK:
            key = c.split(":")[0]
            failures[key] = failures.get(key, 0) + 1
    ratios = [v for v in trace.volume_ratio if v is not None]
    outside = [v for v in trace.soundness_outside if v is not None]
    in_use, other = _fraction(trace.in_state_set), _fraction(trace.in_other_state_set)
    calibrated = trace.state_set_kind != "paper"
    return {
        "state_set": trace.state_set_kind,
        "state_set_coverage": in_use,
        "state_set_coverage_calibrated": in_use if calibrated else other,
        "state_set_coverage_uncalibrated": other if calibrated else in_use,
        "reach_coverage": _fraction(trace.in_reach_set),
        "certificate_self_check": float(np.mean(trace.self_check)) if trace.self_check else None,
        "certificate_self_check_min": float(np.min(trace.self_check)) if trace.self_check else None,
        "certified_steps": len(status) if status else None,
        "certificate_failures": sum(failures.values()) if status else None,
        "certificate_failure_reasons": failures if status else None,
        "certificate_volume_ratio": float(np.median(ratios)) if ratios else None,
        "certificate_volume_ratio_max": float(np.max(ratios)) if ratios else None,
        "certificate_soundness_outside": int(np.sum(outside)) if outside else None,
    }


def metrics(task, trace: Trace, tau_opt: np.ndarray | None = None) -> dict:
    """The DESIGN §2 metrics of one method's episode (null where they do not apply).

    ``tau_opt`` (the reference the run tracked) gives ``path_error_mean`` on
    path-following tasks; without it that field is null. A diverged episode is
    measured over its finite steps before ``diverged_at``.
    """
    err = trace.errors[1:]
    some = err.size > 0
    out = {
        "method": trace.method,
        "components": dict(trace.components),
        "tracking_error_mean": float(err.mean()) if some else None,
        "tracking_error_max": float(err.max()) if some else None,
        "tracking_error_final": float(err[-1]) if some else None,
        "tracking_error_normalized": (float(trace.normalized_errors[1:].mean())
                                      if trace.normalized_errors is not None and some else None),
        "solve_ms_median": _percentile(trace.solve_ms, 50),
        "solve_ms_p95": _percentile(trace.solve_ms, 95),
        "solver_ms_median": _percentile(trace.solver_ms, 50),
        "fallback_steps": int(trace.fallbacks),
        "fallback_reasons": trace.fallback_reasons,
        "compare_kept_policy_steps": trace.kept_policy,
        **smoothness(task, trace.actions, trace.states, tau_opt),
        "action_rate_weight": trace.info.get("action_rate_weight"),
        **truth_metrics(trace),
        "min_gap_m": None,
        "collided": None,
        "safe_gap_violation_s": None,
        "budget_hit_steps": trace.info.get("budget_hit_steps"),
        "wall_s": trace.wall_s,
        "diverged_at": trace.diverged_at,
        "diverged_reason": trace.diverged_reason,
        **{f"{k}_median": float(np.median(v)) for k, v in trace.info.get("step_stats", {}).items() if v},
        **(trace.info.get("reach_h") or {}),
    }
    if "gap" in trace.extras and trace.extras["gap"].size:
        gap = trace.extras["gap"]
        out["min_gap_m"] = float(gap.min())
        out["collided"] = bool((gap <= 0).any())
        if "safe_gap" in trace.extras:
            out["safe_gap_violation_s"] = float((gap < trace.extras["safe_gap"]).sum() * task.episode.dt)
    return out


#: Fraction of the action range within which a component counts as at its bound.
SATURATION_TOLERANCE = 1e-3


def smoothness(task, actions: np.ndarray, states: np.ndarray, tau_opt: np.ndarray | None) -> dict:
    """Would a driver accept it? Time-indexed tracking can be won by chattering, so report
    ``action_total_variation`` (sum_t ||a_t - a_{t-1}||), ``action_saturation`` (fraction of
    steps with some component at a bound) and, for tasks that follow a path,
    ``path_error_mean`` (distance of the position to tau_opt's path, not its time-indexed point)."""
    from mjadapt.scenarios import scenario_module

    a = np.asarray(actions, float).reshape(len(actions), len(task.episode.action_names))
    low, high = np.asarray(task.episode.action_low, float), np.asarray(task.episode.action_high, float)
    tol = SATURATION_TOLERANCE * (high - low)
    at_bound = ((a <= low + tol) | (a >= high - tol)).any(1)
    out = {"action_total_variation": float(np.linalg.norm(np.diff(a, axis=0), axis=1).sum()),
           "action_saturation": float(at_bound.mean()) if len(a) else None,
           "path_error_mean": None}
    idx = getattr(scenario_module(task.scenario), "PATH_INDICES", None)
    if idx is not None and tau_opt is not None and len(states) > 1:
        pts = np.asarray(states, float)[1:, list(idx)]
        out["path_error_mean"] = float(distance_to_polyline(pts, np.asarray(tau_opt)[:, list(idx)]).mean())
    return out


def distance_to_polyline(points: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Euclidean distance of each point (N, d) to the polyline through ``vertices`` (K, d)."""
    if len(vertices) == 1:
        return np.linalg.norm(points - vertices[0], axis=1)
    a, b = vertices[:-1], vertices[1:]
    ab = b - a
    den = np.maximum((ab ** 2).sum(1), 1e-300)
    t = np.clip(((points[:, None, :] - a[None]) * ab[None]).sum(2) / den[None], 0.0, 1.0)
    nearest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - nearest, axis=2).min(1)
