"""The surrogates of one variant as one object: numpy forwards, sets, the exported ReluNet.

:class:`Surrogates` holds the three trained torch nets and what the adapters call
every step: mu_NN, mu*_NN and Sigma_NN as numpy functions, Algorithm 1's state sets
(Sigma_NN as trained or conformally calibrated), the embedder's sound image of a state
ellipsoid, and mu_NN as a plain :class:`~mjadapt.sdp.network.ReluNet` for the convex
programs. ``export_relu_net`` turns mu_NN's linear skip into 2n pass-through ReLU
units per hidden layer (v = relu(v - c) - relu(c - v) + c, with c below the data
range so both units are interval-stable), so the exported net is a plain ReLU MLP on
[s'; a] that equals the torch model exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from mjadapt.sdp.ellipsoids import minkowski_outer
from mjadapt.sdp.network import ReluNet
from mjadapt.surrogates.calibration import calibrate
from mjadapt.surrogates.nets import SIGMA_DIAG_FLOOR, DeepNet, Embedder, MuNet, SigmaNet


def export_relu_net(mu: "MuNet | Surrogates", input_offset: np.ndarray | None = None) -> ReluNet:
    """mu_NN as a plain ReLU MLP on [s'; a] with the normalisations folded in.

    A carried vector v (affine in the input) rides through 2·dim(v) pass-through units
    per hidden layer: first layer p = relu(v - c), q = relu(c - v), later layers
    identity, output += M (p - q + c). By default v = G x + g0 is the linear skip term
    in raw output units (M = I, c = pass_offset). With ``input_offset`` v is the
    normalised input x itself (c = input_offset, below x's data range) and M the skip's
    weights, so that the whole affine output map, skip included, is the last layer: the
    online surrogates (surrogates/online.py) update that layer alone.
    """
    if isinstance(mu, Surrogates):
        mu = mu.mu_model
    f = lambda t: t.detach().numpy().astype(np.float64)
    in_mean, in_std = f(mu.in_mean), f(mu.in_std)
    out_mean, out_scale = f(mu.out_mean), f(mu.out_scale)
    Ws = [f(l.weight) for l in mu.hidden] + [f(mu.out.weight)]
    bs = [f(l.bias) for l in mu.hidden] + [f(mu.out.bias)]
    W0 = Ws[0] / in_std[None, :]
    bs[0] = bs[0] - W0 @ in_mean
    Ws[0] = W0
    Ws[-1] = out_scale[:, None] * Ws[-1]
    bs[-1] = out_mean + out_scale * bs[-1]
    if mu.skip is not None:
        G = out_scale[:, None] * f(mu.skip.weight)             # on the normalised input x
        if input_offset is None:   # v = G x + g0 (raw output units), M = I
            P, p0, M, c = G / in_std[None, :], -(G / in_std[None, :]) @ in_mean, np.eye(mu.n), f(mu.pass_offset)
        else:                      # v = x = (u - in_mean) / in_std, M = G
            P, p0, M, c = np.diag(1.0 / in_std), -in_mean / in_std, G, np.asarray(input_offset, float)
        q = len(c)
        Ws[0] = np.vstack([Ws[0], P, -P])
        bs[0] = np.concatenate([bs[0], p0 - c, c - p0])
        for k in range(1, len(Ws) - 1):
            h_out, h_in = Ws[k].shape
            W = np.zeros((h_out + 2 * q, h_in + 2 * q))
            W[:h_out, :h_in] = Ws[k]
            W[h_out:, h_in:] = np.eye(2 * q)
            Ws[k] = W
            bs[k] = np.concatenate([bs[k], np.zeros(2 * q)])
        Ws[-1] = np.hstack([Ws[-1], M, -M])
        bs[-1] = bs[-1] + M @ c
    return ReluNet(tuple(Ws), tuple(bs), n_state=mu.n_in - mu.m, n_action=mu.m)


def _batched(fn):
    """Numpy in/out; 1-D inputs give an unbatched result."""
    def wrapper(self, s, a):
        s, a = np.asarray(s, dtype=np.float64), np.asarray(a, dtype=np.float64)
        single = s.ndim == 1
        s2 = np.atleast_2d(s)
        a2 = a.reshape(s2.shape[0], -1)
        out = fn(self, s2, a2)
        return out[0] if single else out
    wrapper.__doc__ = fn.__doc__
    wrapper.__name__ = fn.__name__
    return wrapper


# Numpy forwards of the small nets. The per-step searches call them with batches of 1–500,
# where torch's per-call overhead (and nn.Module attribute access, ~5 µs a tensor) dominated.
# `_views` holds zero-copy numpy views of a module's tensors, so in-place updates (copy_,
# load_state_dict, optimiser steps) are seen; replacing a tensor object needs
# Surrogates.refresh(). Tested equal to the torch forward in tests/test_speed.py.
def _v(t: torch.Tensor) -> np.ndarray:
    return t.detach().numpy()


def _mlp_views(seq) -> list:
    """nn.Sequential of Linear / Tanh / ReLU as [(W^T, b) | 'tanh' | 'relu']."""
    ops = []
    for layer in seq:
        if isinstance(layer, nn.Linear):
            ops.append((_v(layer.weight).T, _v(layer.bias)))
        elif isinstance(layer, (nn.Tanh, nn.ReLU)):
            ops.append("tanh" if isinstance(layer, nn.Tanh) else "relu")
        else:  # an architecture this mirror does not know: fail loudly, never silently differ
            raise TypeError(f"no numpy forward for {type(layer).__name__}")
    return ops


def _mlp_np(ops, x: np.ndarray) -> np.ndarray:
    for op in ops:
        if op == "tanh":
            x = np.tanh(x)
        elif op == "relu":
            x = np.maximum(x, 0.0)
        else:
            x = x @ op[0] + op[1]
    return x


def _views(model) -> dict:
    """Numpy views of one surrogate module's tensors, laid out for the forwards below."""
    if isinstance(model, Embedder):
        return {"mean": _v(model.s_mean), "std": _v(model.s_std), "lin": (_v(model.linear.weight).T,
                _v(model.linear.bias)), "mlp": _mlp_views(model.mlp)}
    names = [k for k in ("in_mean", "in_std", "out_mean", "out_scale", "d_mean", "d_std", "linear",
                         "scale", "var_floor", "rows", "cols") if k in model._buffers]
    out = {k: _v(model._buffers[k]) for k in names}
    if isinstance(model, MuNet):
        out["embed"] = _views(model.embedder) if model.embedder is not None else None
        out["hidden"] = [(_v(l.weight).T, _v(l.bias)) for l in model.hidden]
        out["out"] = (_v(model.out.weight).T, _v(model.out.bias))
        out["skip"] = _v(model.skip.weight).T if model.skip is not None else None
    else:
        out["mlp"] = _mlp_views(model.net)
        if isinstance(model, SigmaNet):
            out["diag"] = out["rows"] == out["cols"]
            out["eye"] = np.eye(model.n)
    return out


def _embed_np(v: dict, s: np.ndarray) -> np.ndarray:
    z = (s - v["mean"]) / v["std"]
    return z @ v["lin"][0] + v["lin"][1] + _mlp_np(v["mlp"], z)


def _mu_np(v: dict, s: np.ndarray, a: np.ndarray) -> np.ndarray:
    sp = _embed_np(v["embed"], s) if v["embed"] is not None else s
    x = (np.concatenate([sp, a], axis=-1) - v["in_mean"]) / v["in_std"]
    h = x
    for w, b in v["hidden"]:
        h = np.maximum(h @ w + b, 0.0)
    y = h @ v["out"][0] + v["out"][1]
    if v["skip"] is not None:
        y = y + x @ v["skip"]
    return v["out_mean"] + v["out_scale"] * y


def _deep_np(v: dict, s: np.ndarray, a: np.ndarray) -> np.ndarray:
    x = (np.concatenate([s, a], axis=-1) - v["in_mean"]) / v["in_std"]
    lin = v["linear"]
    net = _mlp_np(v["mlp"], x.astype(np.float32)).astype(np.float64)  # float32, as in torch
    return s + v["d_mean"] + v["d_std"] * (x @ lin[:-1] + lin[-1] + net)


def _sigma_np(v: dict, s: np.ndarray, a: np.ndarray) -> np.ndarray:
    x = (np.concatenate([s, a], axis=-1) - v["in_mean"]) / v["in_std"]
    raw = _mlp_np(v["mlp"], x)
    soft = np.where(raw > 20.0, raw, np.log1p(np.exp(np.minimum(raw, 20.0))))  # torch softplus
    vals = np.where(v["diag"], soft + SIGMA_DIAG_FLOOR, raw)
    eye = v["eye"]
    L = np.zeros(raw.shape[:-1] + eye.shape)
    L[..., v["rows"], v["cols"]] = vals
    D = v["scale"]
    return (L @ np.swapaxes(L, -1, -2)) * D[:, None] * D[None, :] + v["var_floor"] * eye


@dataclass
class Surrogates:
    """mu_NN (+ embedder), its folded ReluNet, Sigma_NN and the deep mu*_NN of one variant."""

    task_id: str
    variant: str
    key: str
    mu_model: MuNet
    deep_model: DeepNet
    sigma_model: SigmaNet
    report: dict
    heldout: dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    relu_net: ReluNet = field(init=False, repr=False)
    _np: dict = field(init=False, repr=False, compare=False, default_factory=dict)
    #: learns from the deployment stream (surrogates/online.py): the loop calls ``learn``
    online: ClassVar[bool] = False

    def __post_init__(self):
        self.relu_net = export_relu_net(self.mu_model)

    def refresh(self) -> None:
        """Re-read the modules' tensors for the numpy forwards (after replacing a tensor object;
        in-place updates are seen without it)."""
        self._np.clear()

    def _view(self, name: str) -> dict:
        v = self._np.get(name)
        if v is None:
            v = self._np[name] = _views(getattr(self, f"{name}_model"))
        return v

    @property
    def calibration(self) -> dict:
        """Split-conformal scales of Sigma_NN (see `calibrate`); computed once, kept in the report."""
        if "calibration" not in self.report:
            self.report["calibration"] = calibrate(self)
        return self.report["calibration"]

    def state_set(self, s, a, kind: str = "calibrated") -> tuple[np.ndarray, np.ndarray]:
        """Algorithm 1's set for s_{t+1}: (mu*_NN(s, a), Sigma) with Sigma_NN, or calibrated.

        kind "paper": Sigma_NN as trained (the paper); "calibrated": kappa D Sigma_NN D,
        so that E(mu*_NN, rho Sigma) holds the real next state with probability ~p.
        """
        mean, covs = self.state_sets(s, a)
        if kind not in covs:
            raise ValueError(f"state set kind {kind!r}: must be 'calibrated' or 'paper'")
        return mean, covs[kind]

    def state_sets(self, s, a) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Both kinds from one mu*_NN and one Sigma_NN evaluation: the per-step loop checks
        the real state against both, and the deep net is the costliest call of a step."""
        mean = self.deep(s, a)
        cov = self.sigma(s, a)
        cal = self.calibration
        D = np.asarray(cal["dimension_scale"])
        return mean, {"paper": cov, "calibrated": cal["kappa"] * cov * D[:, None] * D[None, :]}

    @property
    def n_state(self) -> int:
        return self.mu_model.n

    @property
    def embed_dim(self) -> int:
        return self.mu_model.embed_dim

    @_batched
    def mu(self, s, a):
        """mu_NN(s, a) -> s_{t+1} (original state space, through the embedder if any)."""
        return _mu_np(self._view("mu"), s, a)

    @_batched
    def deep(self, s, a):
        """mu*_NN(s, a) -> s_{t+1}."""
        return _deep_np(self._view("deep"), s, a)

    @_batched
    def sigma(self, s, a):
        """Sigma_NN(s, a) -> (B, n, n) covariance of s_{t+1}, positive definite."""
        return _sigma_np(self._view("sigma"), s, a)

    def embed(self, s) -> np.ndarray:
        """s' = M_p(s), the input state of relu_net (identity without an embedder)."""
        s = np.asarray(s, dtype=np.float64)
        if self.mu_model.embedder is None:
            return s.copy()
        out = _embed_np(self._view("mu")["embed"], np.atleast_2d(s))
        return out[0] if s.ndim == 1 else out

    def embedded_state_set(self, mean, cov, rho: float, rho_out: float | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
        """(mean', cov') with E(mean', rho_out cov') ⊇ M_p(E(mean, rho cov)), by construction.

        Without an embedder this is (mean, cov) itself. With one (a single tanh
        hidden layer, M_p(s) = P z + W2 tanh(W1 z + b1) + b2, z = (s - m)/d), the
        image is the first-order image E(M_p(mean), rho J cov Jᵀ) plus the Lagrange
        remainder, bounded per tanh unit j by
            |tanh(y) - tanh(y0) - tanh'(y0)(y - y0)| <= min(c r_j², |Δtanh|_max + tanh'(y0) r_j),
        c = max|tanh''|/2 = 2/(3√3), r_j = sqrt(rho w_jᵀ cov_z w_j) the exact half-range
        of the unit's pre-activation y over the ellipsoid; the remainder box
        (half-widths |W2| b) lies in the ellipsoid with semi-axes √k·h, and the
        Minkowski sum of two ellipsoids is outer-bounded by the min-trace
        (1 + 1/β)Q1 + (1 + β)Q2. The paper's Gaussian fit to pushed samples is not
        a bound (up to 20 % of the true image fell outside it).
        """
        mean, cov = np.asarray(mean, dtype=np.float64), np.asarray(cov, dtype=np.float64)
        emb = self.mu_model.embedder
        if emb is None:
            return mean.copy(), cov.copy()
        rho_out = rho if rho_out is None else rho_out
        f = lambda t: t.detach().numpy().astype(np.float64)
        lins = [l for l in emb.mlp if isinstance(l, nn.Linear)]
        if len(lins) != 2:
            raise ValueError("the embedder bound covers one tanh hidden layer (embed_hidden = [h])")
        d, m0 = f(emb.s_std), f(emb.s_mean)
        P, bP = f(emb.linear.weight), f(emb.linear.bias)
        W1, b1, W2, b2 = f(lins[0].weight), f(lins[0].bias), f(lins[1].weight), f(lins[1].bias)
        z0 = (mean - m0) / d
        cov_z = 0.5 * (cov + cov.T) / np.outer(d, d)
        y0 = W1 @ z0 + b1
        t0 = np.tanh(y0)
        slope = 1.0 - t0 ** 2
        r = np.sqrt(rho * np.einsum("ij,jk,ik->i", W1, cov_z, W1).clip(0.0))
        dt = np.maximum(np.abs(np.tanh(y0 + r) - t0), np.abs(np.tanh(y0 - r) - t0))
        rem = np.minimum(2.0 / (3.0 * np.sqrt(3.0)) * r ** 2, dt + slope * r)
        h = np.abs(W2) @ rem
        J = P + W2 @ (slope[:, None] * W1)
        centre = P @ z0 + bP + W2 @ t0 + b2
        Q1 = rho * J @ cov_z @ J.T
        Q1 = 0.5 * (Q1 + Q1.T)
        k = len(centre)
        Q = minkowski_outer(Q1, k * np.diag(h ** 2))
        Q = Q * (1.0 + 1e-9) + 1e-15 * max(np.trace(Q) / k, 1e-300) * np.eye(k)  # rounding margin
        return centre, Q / rho_out
