"""How good the surrogates are, and the calibration that makes Sigma_NN's sets cover.

``evaluate``: held-out accuracy of mu_NN, mu*_NN (against persistence) and Sigma_NN
(against the mean training covariance), and Sigma_NN's positive definiteness.

``calibrate``: Sigma_NN as trained is fitted to the process noise alone, so
E(mu*_NN, rho Sigma_NN) misses mu*_NN's own error. Split-conformal calibration on
held-out rollouts of pi* (``conformal_scales``) rescales it per state dimension and
by one scalar, so that the set holds the real next MuJoCo state with probability ~p
on data like the calibration data.

Both take the variant's :class:`~mjadapt.surrogates.model.Surrogates` (``sur``);
they only call its forwards and read its held-out data.
"""

from __future__ import annotations

import numpy as np
from scipy import stats as sps

from mjadapt.surrogates.data import ALL_KINDS, CHUNK_STEPS, action_bounds

CALIBRATION_KINDS = ("policy",)   # held-out rollouts of pi* itself: the closed loop of Algorithm 1
CALIBRATION_MIN = 40              # fewer held-out rows of those kinds: calibrate on all kinds
CALIBRATION_PROBABILITY = 0.9   # the tasks' [adapter] probability; recomputed if a task differs


def _rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(err ** 2))) if err.size else float("nan")


def _per_state(names, err: np.ndarray) -> dict:
    return {name: float(np.sqrt(np.mean(err[:, i] ** 2))) for i, name in enumerate(names)} if len(err) else {}


def evaluate(task, sur, samples: int = 1000, seed: int = 0) -> dict:
    """Held-out accuracy of the three surrogates (docs/design.md §2 fields)."""
    names = list(task.episode.state_names)
    h = sur.heldout
    S, A, S1 = h["states"], h["actions"], h["next_states"]
    persist = S1 - S
    cS, cA, C, cM = h["cov_states"], h["cov_actions"], h["covs"], h["cov_means"]
    K = int(sur.report.get("data", {}).get("covariance_samples", 0) or 0)
    out = {}
    for name, fn in (("mu", sur.mu), ("deep", sur.deep)):
        err = fn(S, A) - S1 if len(S) else np.zeros((0, len(names)))
        out[name] = {"heldout_rmse": _rmse(err), "persistence_rmse": _rmse(persist),
                     "ratio": _rmse(err) / max(_rmse(persist), 1e-300),
                     "heldout_rmse_per_state": _per_state(names, err),
                     "persistence_rmse_per_state": _per_state(names, persist),
                     "heldout_samples": int(len(S))}
        if len(cM) and K > 1:
            # against the mean of k noisy draws from the same state: mostly the model's own error
            out[name]["mean_rmse"] = _rmse(fn(cS, cA) - cM)
            out[name]["mean_persistence_rmse"] = _rmse(cM - cS)
            out[name]["mean_noise_rmse"] = float(np.sqrt(np.einsum("kii->", C) / (len(C) * C.shape[1]) / K))
    # Sigma: error of the covariance entries; the baseline is the mean training covariance.
    base = h["cov_train_mean"]
    if len(C):
        pred = sur.sigma(cS, cA)
        rel = np.linalg.norm(pred - C, axis=(1, 2)) / np.maximum(np.linalg.norm(C, axis=(1, 2)), 1e-300)
        rel_b = np.linalg.norm(base - C, axis=(1, 2)) / np.maximum(np.linalg.norm(C, axis=(1, 2)), 1e-300)
        d = np.einsum("kii->ki", pred)
        noise = (pred ** 2 + d[:, :, None] * d[:, None, :]) / max(K - 1, 1)
        sig = {"heldout_rmse": _rmse(pred - C), "persistence_rmse": _rmse(base - C),
               "heldout_rel_frobenius": float(rel.mean()), "baseline_rel_frobenius": float(rel_b.mean()),
               "sampling_noise_rmse": float(np.sqrt(noise.mean())) if K > 1 else None,
               "heldout_samples": int(len(C))}
    else:
        sig = {"heldout_rmse": None, "persistence_rmse": None, "heldout_samples": 0}
    sig["note"] = ("heldout_rmse: RMSE of the entries of Sigma_NN minus the held-out sample "
                   "covariances; persistence_rmse: the same for the constant mean training "
                   "covariance; sampling_noise_rmse: the RMSE a perfect model would show, from the "
                   "sample-covariance variance (S_ij^2 + S_ii S_jj)/(k-1) with Sigma_NN as truth")
    # positive definiteness on random inputs in the data box
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(sur.report["data"]["state_low"]), np.asarray(sur.report["data"]["state_high"])
    alow, ahigh = action_bounds(task)
    pad = 0.1 * (hi - lo)
    rs = rng.uniform(lo - pad, hi + pad, size=(samples, len(lo)))
    ra = rng.uniform(alow, ahigh, size=(samples, len(alow)))
    eig = np.linalg.eigvalsh(sur.sigma(rs, ra))
    sig["min_eigenvalue_random_inputs"] = float(eig.min())
    sig["max_eigenvalue_random_inputs"] = float(eig.max())
    sig["positive_definite_random_inputs"] = bool(eig.min() > 0)
    out["sigma"] = sig
    return out


def conformal_scales(errors: np.ndarray, covs: np.ndarray, p: float, fold: np.ndarray) -> dict:
    """Split-conformal calibration of Gaussian sets E(0, rho_p Sigma) for the errors e.

    On the calibration rows (``fold``): per state dimension D_i = RMS of e_i / sqrt(Sigma_ii)
    (the model error is very different per component, and a single scalar would inflate
    the well-predicted ones to cover the worst), then one scalar kappa = the
    ceil((N+1)p)/N empirical quantile of the Mahalanobis radius e'(D Sigma D)^-1 e over rho_p.
    Split conformal: for exchangeable data the other rows' coverage of
    E(0, rho_p kappa D Sigma D) is >= p (and < p + 1/(N+1)). Coverage before and after
    is measured on the rows outside ``fold``.
    """
    e, C = np.asarray(errors, float), np.asarray(covs, float)
    n = e.shape[1]
    rho = float(sps.chi2.ppf(p, n))
    cal, test = np.asarray(fold, bool), ~np.asarray(fold, bool)
    diag = np.einsum("kii->ki", C)
    D = np.sqrt(np.mean(e[cal] ** 2 / diag[cal], axis=0))
    D = np.where(np.isfinite(D) & (D > 0), D, 1.0)
    Cd = C * D[None, :, None] * D[None, None, :]
    d2 = np.einsum("ki,ki->k", e, np.linalg.solve(Cd, e[..., None])[..., 0])
    d2_paper = np.einsum("ki,ki->k", e, np.linalg.solve(C, e[..., None])[..., 0])
    N = int(cal.sum())
    level = min(1.0, np.ceil((N + 1) * p) / N)
    kappa = float(np.quantile(d2[cal], level, method="higher") / rho)
    return {"probability": p, "rho": rho, "dimension_scale": D.tolist(), "kappa": kappa,
            "calibration_samples": N, "test_samples": int(test.sum()),
            "coverage_before": float(np.mean(d2_paper[test] <= rho)) if test.any() else None,
            "coverage_after": float(np.mean(d2[test] <= kappa * rho)) if test.any() else None,
            "method": "split conformal on held-out deployment transitions: errors s_{t+1} - "
                      "mu*_NN(s_t, a_t), per-dimension RMS scale D then one Mahalanobis "
                      "quantile kappa; Sigma = kappa D Sigma_NN D"}


def calibrate(sur, p: float = CALIBRATION_PROBABILITY) -> dict:
    """Calibrate Sigma_NN around mu*_NN on held-out transitions (alternate 10-step chunks).

    The errors are against the real next MuJoCo state, so the calibrated set covers
    mu*_NN's own error as well as the process noise. Conformal coverage holds for
    data like the calibration data, so it uses the held-out rollouts of pi* itself
    (CALIBRATION_KINDS), the closed loop Algorithm 1 starts from; the coverage of the
    other data kinds (exploration noise, tau_opt tracking, random actions) is reported
    beside it, per kind, and it differs: the set is calibrated, not universal.
    """
    h = sur.heldout
    S, A, S1 = h["states"], h["actions"], h["next_states"]
    kind = np.asarray(h.get("kind", np.full(len(S), -1)))
    use = np.isin(kind, [ALL_KINDS.index(k) for k in CALIBRATION_KINDS])
    on = list(CALIBRATION_KINDS)
    if use.sum() < CALIBRATION_MIN:
        use, on = np.ones(len(S), bool), "all held-out kinds"
    if use.sum() < 20:
        raise ValueError(f"{sur.task_id}: too few held-out transitions ({len(S)}) to calibrate Sigma_NN")
    err, cov = S1 - sur.deep(S, A), sur.sigma(S, A)
    idx = np.flatnonzero(use)
    fold = (np.arange(len(idx)) // CHUNK_STEPS) % 2 == 0
    out = conformal_scales(err[idx], cov[idx], p, fold)
    out["calibrated_on"] = on
    D = np.asarray(out["dimension_scale"])
    cal = out["kappa"] * cov * D[None, :, None] * D[None, None, :]
    d2 = np.einsum("ki,ki->k", err, np.linalg.solve(cal, err[..., None])[..., 0])
    d2p = np.einsum("ki,ki->k", err, np.linalg.solve(cov, err[..., None])[..., 0])
    out["coverage_by_kind"] = {
        k: {"rows": int((kind == i).sum()), "before": float(np.mean(d2p[kind == i] <= out["rho"])),
            "after": float(np.mean(d2[kind == i] <= out["rho"]))}
        for i, k in enumerate(ALL_KINDS) if (kind == i).any()}
    return out
