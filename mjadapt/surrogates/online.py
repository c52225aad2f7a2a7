"""Online surrogates (``~online``): the nominal surrogates, updated from the deployment stream.

A user deploying pi* knows the simulator at the training parameters, not the shift, so an
online method starts from the surrogates of the task's ``nominal`` variant (MuJoCo at the
training parameters) and learns from the transitions (s_t, a_t, s_{t+1}) its own episode
produces. Each ``~online`` method gets its own copy (:meth:`OnlineSurrogates.start_from`);
the episode loop calls :meth:`OnlineSurrogates.learn` once per step, after the step's
state set was predicted and checked and before the next decision.

* mu_NN: recursive least squares on its last affine layer, the output layer and the
  linear skip taken as one linear map of fixed features phi = [h_L(x); x; 1] (h_L the
  last ReLU layer, x the normalised input). The embedder and the hidden layers never
  change, so the ReLU structure the certificate and the convex programs need is kept:
  the exported ReluNet carries x through pass-through units
  (``export_relu_net(input_offset=...)``), so an update changes its last layer alone.
* mu*_NN (the comparison step and Algorithm 1's state sets): the same on its last linear
  layer and its linear part, features psi = [V^T(h - h_mean); x; 1], h the last tanh
  layer reduced to its DEEP_FEATURES principal directions on the nominal data (200 tanh
  units are far too collinear for a 100-step memory).
* Sigma's calibration: kappa of the conformal state set moves every step with the
  observed miss (adaptive conformal inference, Gibbs & Candes 2021):
  log kappa += rate * (miss - (1 - p)), so that misses settle at 1 - p.

Both least-squares fits are :class:`ForgettingLeastSquares`: exponential forgetting
(memory 1/(1 - lambda) steps) with a prior that is never forgotten, the nominal weights,
weighted like ``online_prior_samples`` nominal transitions. Everything is deterministic
given the stream. Settings: ``[adapter] online_forgetting``, ``online_prior_samples``,
``online_conformal_rate``.

Known limit (docs/design.md §3.13): the correction is local to the stream; where a task's
objective multiplies a small model error by a large residual no action removes (cruise's
integral of v_err), the closed loop can be worse than the fixed surrogates' although the
one-step error on the stream is small.
"""

from __future__ import annotations

import copy
import time
from typing import ClassVar

import numpy as np
import torch
from scipy import stats

from mjadapt.sdp.network import ReluNet
from mjadapt.surrogates.model import Surrogates, _embed_np, _mlp_np, export_relu_net

#: Principal directions of mu*_NN's last tanh layer the online fit moves (see the module doc).
DEEP_FEATURES = 24
#: Nominal held-out transitions used for the prior and the principal directions (every k-th).
PRIOR_ROWS = 2000
#: Relative floor of the prior information (keeps R0 positive definite on dead features).
PRIOR_FLOOR = 1e-8


class ForgettingLeastSquares:
    """Recursive least squares with exponential forgetting and a prior that is not forgotten.

    Estimates a correction D (F x k) of a fixed model from features phi and the fixed
    model's residuals r:  min_D  sum_i lambda^(t-i) ||r_i - D^T phi_i||^2 + tr(D^T R0 D).
    Information form: R <- lambda R + (1 - lambda) R0 + phi phi^T, B <- lambda B + phi r^T,
    D = R^-1 B. R >= R0 at every step, so directions the stream does not excite stay at
    the prior (D = 0) instead of winding up, as plain forgetting RLS does there.
    """

    def __init__(self, R0: np.ndarray, n_out: int, forgetting: float):
        self.R0 = np.asarray(R0, float)
        self.lam = float(forgetting)
        self.R = self.R0.copy()
        self.B = np.zeros((len(self.R0), n_out))
        self.D = np.zeros_like(self.B)
        self.updates = 0

    def update(self, phi: np.ndarray, r: np.ndarray) -> np.ndarray:
        phi, r = np.asarray(phi, float), np.asarray(r, float)
        self.R = self.lam * self.R + (1.0 - self.lam) * self.R0 + np.outer(phi, phi)
        self.B = self.lam * self.B + np.outer(phi, r)
        self.D = np.linalg.solve(self.R, self.B)   # R >= R0 > 0; numpy: no wrapper overhead
        self.updates += 1
        return self.D


def _prior(features: np.ndarray, samples: float) -> np.ndarray:
    """R0 = samples * E[phi phi^T] over the nominal data, floored (PRIOR_FLOOR)."""
    M = features.T @ features / len(features)
    M = 0.5 * (M + M.T)
    return samples * M + PRIOR_FLOOR * max(np.trace(M) / len(M), 1e-300) * np.eye(len(M))


def _t(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x))


class OnlineSurrogates(Surrogates):
    """A per-method copy of the nominal surrogates that learns after every step (module doc).

    Built with :meth:`start_from`; ``relu_net`` is always the current mu_NN (its last
    layer replaced by each update), ``version`` counts the updates, so that whatever
    caches programs of the net (certifier, SDP adapters) knows when to rebuild them.
    """

    online: ClassVar[bool] = True

    @classmethod
    def start_from(cls, base: Surrogates, adapter) -> "OnlineSurrogates":
        """A fresh copy of ``base`` (the nominal surrogates) with the settings of ``adapter``
        (a task's AdapterSpec: probability and the ``online_*`` fields)."""
        models = [copy.deepcopy(m) for m in (base.mu_model, base.deep_model, base.sigma_model)]
        sur = cls(base.task_id, base.variant, base.key, *models, report=copy.deepcopy(base.report),
                  heldout=base.heldout)
        sur._start(adapter)
        return sur

    # -- set-up -----------------------------------------------------------------------------
    def _start(self, adapter) -> None:
        h = self.heldout
        step = max(1, len(h["states"]) // PRIOR_ROWS)
        S, A, S1 = (np.asarray(h[k], float)[::step] for k in ("states", "actions", "next_states"))
        lam, n0 = adapter.online_forgetting, adapter.online_prior_samples
        self.conformal_rate = adapter.online_conformal_rate
        self.miss_target = 1.0 - adapter.probability
        self.rho_state = float(stats.chi2.ppf(adapter.probability, self.n_state))
        mu, deep = self.mu_model, self.deep_model
        f = lambda t: t.detach().numpy().astype(np.float64).copy()
        # mu_NN: nominal last layer (fixed reference) and the input pass-through offsets
        self.mu0 = {"out": f(mu.out.weight), "bias": f(mu.out.bias),
                    "skip": f(mu.skip.weight) if mu.skip is not None else None}
        phi, x = self._mu_features(S, A, with_x=True)
        lo, hi = x.min(0), x.max(0)
        self.input_offset = lo - (hi - lo) - 1.0
        self.mu_ls = ForgettingLeastSquares(_prior(phi, n0), self.n_state, lam)
        # mu*_NN: nominal last layer and linear part, principal directions of its last tanh layer
        last = deep.net[-1]
        self.deep0 = {"out": f(last.weight), "bias": f(last.bias), "linear": f(deep.linear)}
        hd = self._deep_hidden(S, A)[0]
        self.h_mean = hd.mean(0)
        w, V = np.linalg.eigh(np.cov(hd - self.h_mean, rowvar=False))
        self.V = V[:, ::-1][:, :min(DEEP_FEATURES, V.shape[1])].copy()
        psi = self._deep_features(S, A)[0]
        self.deep_ls = ForgettingLeastSquares(_prior(psi, n0), self.n_state, lam)
        # writable numpy views of what an update writes (shared memory with the torch modules)
        view = lambda t: t.detach().numpy()
        self._w = {"out": view(mu.out.weight), "bias": view(mu.out.bias),
                   "skip": view(mu.skip.weight) if mu.skip is not None else None,
                   "deep_out": view(last.weight), "linear": view(deep.linear)}
        self._norm = {k: f(getattr(m, k)) for m, keys in ((mu, ("out_mean", "out_scale")),
                                                         (deep, ("d_mean", "d_std"))) for k in keys}
        self.version = 0
        self.update_ms: list[float] = []
        self.relu_net = export_relu_net(self.mu_model, input_offset=self.input_offset)
        self._hidden_layers = (self.relu_net.weights[:-1], self.relu_net.biases[:-1])

    # -- features ---------------------------------------------------------------------------
    def _mu_features(self, s, a, with_x: bool = False):
        """phi = [h_L; x; 1] of mu_NN's fixed layers (batched)."""
        v = self._view("mu")
        sp = _embed_np(v["embed"], s) if v["embed"] is not None else s
        x = (np.concatenate([sp, a], axis=-1) - v["in_mean"]) / v["in_std"]
        hl = x
        for w, b in v["hidden"]:
            hl = np.maximum(hl @ w + b, 0.0)
        parts = [hl] + ([x] if self.mu_model.skip is not None else []) + [np.ones((len(x), 1))]
        phi = np.concatenate(parts, axis=1)
        return (phi, x) if with_x else phi

    def _deep_hidden(self, s, a):
        """(last tanh layer h (float32 as in torch, as float64), normalised input x)."""
        v = self._view("deep")
        x = (np.concatenate([s, a], axis=-1) - v["in_mean"]) / v["in_std"]
        hl = _mlp_np(v["mlp"][:-1], x.astype(np.float32)).astype(np.float64)
        return hl, x

    def _deep_features(self, s, a):
        """(psi = [V^T(h - h_mean); x; 1], h, x)."""
        hl, x = self._deep_hidden(s, a)
        psi = np.concatenate([(hl - self.h_mean) @ self.V, x, np.ones((len(x), 1))], axis=1)
        return psi, hl, x

    # -- the update -------------------------------------------------------------------------
    def learn(self, s, a, s_next) -> float:
        """One transition of the live episode: recalibrate kappa on the set predicted for
        s_next (the current mu*_NN and Sigma), then refit both last layers; returns its
        wall time in ms."""
        t0 = time.perf_counter()
        s, a, s1 = (np.atleast_2d(np.asarray(z, float)) for z in (s, a, s_next))
        nm, w = self._norm, self._w
        # mu*_NN's features once: its current prediction (the state set's centre) and its fit
        psi, hl, x = self._deep_features(s, a)
        lin0 = self.deep0["linear"]
        fixed = x[0] @ lin0[:-1] + lin0[-1] + self.deep0["out"] @ hl[0] + self.deep0["bias"]
        # Sigma's calibration: did the real s_next leave the state set predicted for it?
        mean = s[0] + nm["d_mean"] + nm["d_std"] * (fixed + psi[0] @ self.deep_ls.D)
        cal = self.report["calibration"]
        D = np.asarray(cal["dimension_scale"])
        cov = cal["kappa"] * self.sigma(s, a)[0] * D[:, None] * D[None, :]
        e = s1[0] - mean
        miss = float(e @ np.linalg.solve(cov, e) > self.rho_state)
        cal["kappa"] = float(cal["kappa"] * np.exp(self.conformal_rate * (miss - self.miss_target)))
        # mu*_NN: the residual of its nominal last layer and linear part on the normalised change
        Dd = self.deep_ls.update(psi[0], ((s1[0] - s[0]) - nm["d_mean"]) / nm["d_std"] - fixed)
        k, nx = self.V.shape[1], x.shape[1]
        dW = (self.V @ Dd[:k]).T                                     # (n, hidden): on h itself
        w["deep_out"][...] = self.deep0["out"] + dW                  # float32, as trained
        w["linear"][...] = lin0
        w["linear"][:-1] += Dd[k:k + nx]
        w["linear"][-1] += Dd[-1] - dW @ self.h_mean
        # mu_NN: the residual of its nominal last layer (output layer + skip) on the normalised output
        phi = self._mu_features(s, a)[0]
        H = len(self.mu0["out"][0])
        y0 = self.mu0["out"] @ phi[:H] + self.mu0["bias"]
        if self.mu0["skip"] is not None:
            y0 = y0 + self.mu0["skip"] @ phi[H:-1]
        Dm = self.mu_ls.update(phi, (s1[0] - nm["out_mean"]) / nm["out_scale"] - y0)
        w["out"][...] = self.mu0["out"] + Dm[:H].T
        w["bias"][...] = self.mu0["bias"] + Dm[-1]
        if w["skip"] is not None:
            w["skip"][...] = self.mu0["skip"] + Dm[H:-1].T
        self.relu_net = self._current_relu_net()
        self.version += 1
        ms = (time.perf_counter() - t0) * 1e3
        self.update_ms.append(ms)
        return ms

    def _current_relu_net(self) -> ReluNet:
        """The exported net with its last layer from the current weights (the hidden layers never
        change): export_relu_net's output map, [out_scale W_out, G, -G] and its bias, G the skip."""
        w, nm = self._w, self._norm
        scale = nm["out_scale"][:, None]
        W, b = scale * w["out"], nm["out_mean"] + nm["out_scale"] * w["bias"]
        if w["skip"] is not None:
            G = scale * w["skip"]
            W, b = np.hstack([W, G, -G]), b + G @ self.input_offset
        Ws, bs = self._hidden_layers
        return ReluNet(Ws + (W,), bs + (b,), n_state=self.relu_net.n_state, n_action=self.relu_net.n_action)

    def state_vector(self) -> np.ndarray:
        """Everything the updates changed, flat (for determinism checks)."""
        return np.concatenate([self.mu_ls.D.ravel(), self.deep_ls.D.ravel(),
                               [self.report["calibration"]["kappa"]]])
