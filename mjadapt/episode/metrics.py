"""The metrics of one method's episode, measured against the real MuJoCo state.

Truth per step (Trace, filled by trace.py) and per run (:func:`metrics`):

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

* model error: ``model_error_first`` / ``_last`` is mu_NN's one-step error
  ||mu_NN(s_t, a_t) - s_{t+1}|| against the real MuJoCo state, mu_NN as it decided (an
  ``~online`` one before it learned that step), averaged over the first / last
  EDGE_FRACTION of the steps; ``reference_model_error_*`` the same for the surrogates
  fitted at the deployment's true setting (Context.reference), and
  ``model_recovery_steps`` the steps (from the start, or from the scheduled parameter
  change) until mu_NN's error over a RECOVERY_WINDOW-step window first falls within
  RECOVERY_FACTOR of the reference's over the same steps (null: no reference, or never:
  ``model_recovered`` says which).

A diverged episode (``diverged_at = k``) is measured over its finite steps before k.
"""

from __future__ import annotations

import numpy as np

from mjadapt.episode.records import CERT_OK, Trace
from mjadapt.geometry import distance_to_polyline
from mjadapt.safety.constraints import violation_metrics
from mjadapt.scenarios import scenario_module

#: Per-step numbers an optimiser may put in its decision info; metrics report their median.
STEP_STATS = ("relaxation_gap", "a_c_norm")
#: The model-error windows (module doc): the first and last 10 % of the steps, and
#: model_recovery_steps' 20-step window (one step's error is mostly process noise) and factor.
EDGE_FRACTION = 0.1
RECOVERY_WINDOW = 20
RECOVERY_FACTOR = 1.5

#: The world-set and safety fields (mjadapt.safety.world.WorldSets.summary), null where they do
#: not apply (no [safety] table, no surrogates).
SAFETY_FIELDS = ("world_reach_coverage", "world_reach_coverage_static", "world_reach_nominal",
                 "world_reach_radius_ratio", "world_online_far_updates", "world_tube_coverage", "world_tube_coverage_static",
                 "world_tube_nominal", "world_tube_horizon", "world_certified_coverage",
                 "world_constraint_tube_coverage", "world_constraint_tube_coverage_static",
                 "world_constraint_tube_radius_ratio", "safety_certified_steps", "safety_uncertified_steps", "safety_interventions",
                 "safety_outside_domain_steps",
                 "violations_while_certified", "violations_while_certified_rate", "safety_ms_median")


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


def model_metrics(trace: Trace) -> dict:
    """The model-error fields of the module doc and the online update's cost (null if n/a)."""
    out = dict.fromkeys(("model_error_first", "model_error_last", "reference_model_error_first",
                         "reference_model_error_last", "model_recovery_steps", "model_recovered"))
    out["online_update_ms_median"] = float(np.median(trace.update_ms)) if trace.update_ms else None
    e = trace.model_errors
    if not e or any(v is None for v in e):
        return out
    e = np.asarray(e, float)
    w = max(1, int(round(EDGE_FRACTION * len(e))))
    out["model_error_first"], out["model_error_last"] = float(e[:w].mean()), float(e[-w:].mean())
    r = trace.reference_errors
    if not r or any(v is None for v in r):
        return out
    r = np.asarray(r, float)
    out["reference_model_error_first"], out["reference_model_error_last"] = float(r[:w].mean()), float(r[-w:].mean())
    t0 = min(trace.change_step or 0, len(e) - 1)
    win = min(RECOVERY_WINDOW, len(e) - t0)
    out["model_recovered"] = False
    for t in range(t0, len(e) - win + 1):
        if e[t:t + win].mean() <= RECOVERY_FACTOR * r[t:t + win].mean():
            out["model_recovery_steps"], out["model_recovered"] = t - t0, True
            break
    return out


def metrics(task, trace: Trace, tau_opt: np.ndarray | None = None) -> dict:
    """The docs/design.md §2 metrics of one method's episode (null where they do not apply).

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
        # steps after the first scheduled parameter change (a non-stationary variant)
        "tracking_error_after_change": (float(err[trace.change_step:].mean())
                                        if trace.change_step is not None and err[trace.change_step:].size
                                        else None),
        "solve_ms_median": _percentile(trace.solve_ms, 50),
        "solve_ms_p95": _percentile(trace.solve_ms, 95),
        "solver_ms_median": _percentile(trace.solver_ms, 50),
        "fallback_steps": int(trace.fallbacks),
        "fallback_reasons": trace.fallback_reasons,
        "compare_kept_policy_steps": trace.kept_policy,
        **smoothness(task, trace.actions, trace.states, tau_opt),
        "action_rate_weight": trace.info.get("action_rate_weight"),
        **truth_metrics(trace),
        **model_metrics(trace),
        "min_gap_m": None,
        "collided": None,
        "safe_gap_violation_s": None,
        "budget_hit_steps": trace.info.get("budget_hit_steps"),
        "wall_s": trace.wall_s,
        "diverged_at": trace.diverged_at,
        "diverged_reason": trace.diverged_reason,
        **{f"{k}_median": float(np.median(v)) for k, v in trace.info.get("step_stats", {}).items() if v},
        **(trace.info.get("reach_h") or {}),
        **{k: None for k in SAFETY_FIELDS},
        **(trace.info.get("safety") or {}),
        **violation_metrics(task, trace.states),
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
