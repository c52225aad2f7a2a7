"""The surrogate networks in torch: the embedder M_p, mu_NN, mu*_NN and Sigma_NN.

* ``MuNet`` (mu_NN): a small ReLU MLP predicting s_{t+1}, the network the convex
  programs see. With ``embed_dim > 0`` (the car) an ``Embedder`` M_p feeds it
  [M_p(s); a]. A linear skip from its normalised input to its output carries the
  bulk of the map (the per-step change is tiny next to the state itself; see
  :mod:`mjadapt.surrogates.fit`).
* ``SigmaNet`` (Sigma_NN): an MLP on [s; a] giving a Cholesky factor (softplus
  diagonal + floor), Sigma = D L L^T D + floor I.
* ``DeepNet`` (mu*_NN): the deep tanh MLP of the comparison step (eq. 12), predicting
  the normalised change s_{t+1} - s_t on top of a fixed least-squares linear part.

``architecture`` is the one description of their sizes: artifacts store it and are
rebuilt from it by ``build_models``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

SIGMA_DIAG_FLOOR = 1e-3       # on the normalised Cholesky diagonal


def to_tensor(x) -> torch.Tensor:
    """A float64 tensor copy of ``x`` (inputs may be read-only numpy views)."""
    return torch.as_tensor(np.array(x, dtype=np.float64))


class Embedder(nn.Module):
    """M_p(s) = P z + tanh-MLP(z), z = (s - mean)/std; starts as the identity on z."""

    def __init__(self, n: int, dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.register_buffer("s_mean", torch.zeros(n, dtype=torch.float64))
        self.register_buffer("s_std", torch.ones(n, dtype=torch.float64))
        self.linear = nn.Linear(n, dim, bias=True).double()
        layers, width = [], n
        for h in hidden:
            layers += [nn.Linear(width, h).double(), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, dim).double())
        self.mlp = nn.Sequential(*layers)
        with torch.no_grad():
            k = min(n, dim)
            self.linear.weight.zero_()
            self.linear.weight[:k, :k] = torch.eye(k, dtype=torch.float64)
            self.linear.bias.zero_()
            self.mlp[-1].weight.mul_(0.01)
            self.mlp[-1].bias.zero_()

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        z = (s - self.s_mean) / self.s_std
        return self.linear(z) + self.mlp(z)


class MuNet(nn.Module):
    """mu_NN: ReLU MLP (+ linear skip) on normalised [s'; a], affine output -> s_{t+1}."""

    def __init__(self, n: int, m: int, hidden: tuple[int, ...], embed_dim: int = 0,
                 embed_hidden: tuple[int, ...] = (32,), skip: bool = True):
        super().__init__()
        self.n, self.m, self.embed_dim = n, m, embed_dim
        self.embedder = Embedder(n, embed_dim, tuple(embed_hidden)) if embed_dim > 0 else None
        n_in = (embed_dim or n) + m
        self.n_in = n_in
        for name, size in (("in_mean", n_in), ("in_std", n_in), ("out_mean", n), ("out_scale", n),
                           ("pass_offset", n)):
            init = torch.ones if name in ("in_std", "out_scale") else torch.zeros
            self.register_buffer(name, init(size, dtype=torch.float64))
        layers, width = [], n_in
        for h in hidden:
            layers.append(nn.Linear(width, h).double())
            width = h
        self.hidden = nn.ModuleList(layers)
        self.out = nn.Linear(width, n).double()
        self.skip = nn.Linear(n_in, n, bias=False).double() if skip else None

    @property
    def sizes(self) -> list[int]:
        return [self.n_in] + [lin.out_features for lin in self.hidden] + [self.n]

    def embed(self, s: torch.Tensor) -> torch.Tensor:
        return self.embedder(s) if self.embedder is not None else s

    def normalised_input(self, sp: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (torch.cat([sp, a], dim=-1) - self.in_mean) / self.in_std

    def normalised_from_embedded(self, sp: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = self.normalised_input(sp, a)
        h = x
        for lin in self.hidden:
            h = torch.relu(lin(h))
        y = self.out(h)
        return y + self.skip(x) if self.skip is not None else y

    def from_embedded(self, sp: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.out_mean + self.out_scale * self.normalised_from_embedded(sp, a)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.from_embedded(self.embed(s), a)


class DeepNet(nn.Module):
    """mu*_NN: s + d_mean + d_std * (linear(x) + deep tanh MLP(x)), x = normalised [s; a].

    The linear part is the least-squares fit of the normalised change s_{t+1} - s_t (fixed);
    the tanh MLP (float32) learns what is left.
    """

    def __init__(self, n: int, m: int, hidden: tuple[int, ...]):
        super().__init__()
        self.n, self.m = n, m
        for name, size in (("in_mean", n + m), ("in_std", n + m), ("d_mean", n), ("d_std", n)):
            init = torch.ones if name.endswith("std") else torch.zeros
            self.register_buffer(name, init(size, dtype=torch.float64))
        self.register_buffer("linear", torch.zeros(n + m + 1, n, dtype=torch.float64))
        layers, width = [], n + m
        for h in hidden:
            lin = nn.Linear(width, h)
            nn.init.xavier_normal_(lin.weight, gain=nn.init.calculate_gain("tanh"))
            nn.init.zeros_(lin.bias)
            layers += [lin, nn.Tanh()]
            width = h
        last = nn.Linear(width, n)
        nn.init.xavier_normal_(last.weight, gain=0.1)
        nn.init.zeros_(last.bias)
        layers.append(last)
        self.net = nn.Sequential(*layers)   # float32

    @property
    def sizes(self) -> list[int]:
        return [self.n + self.m] + [l.out_features for l in self.net if isinstance(l, nn.Linear)]

    def features(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (torch.cat([s, a], dim=-1) - self.in_mean) / self.in_std

    def linear_part(self, x: torch.Tensor) -> torch.Tensor:
        return x @ self.linear[:-1] + self.linear[-1]

    def normalised(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = self.features(s, a)
        return self.linear_part(x) + self.net(x.float()).double()

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return s + self.d_mean + self.d_std * self.normalised(s, a)


class SigmaNet(nn.Module):
    """Sigma_NN: Sigma = D L L^T D + floor I, L lower triangular with a softplus diagonal."""

    def __init__(self, n: int, m: int, hidden: tuple[int, ...]):
        super().__init__()
        self.n, self.m = n, m
        for name, size in (("in_mean", n + m), ("in_std", n + m), ("scale", n), ("var_floor", 1)):
            init = torch.ones if name in ("in_std", "scale") else torch.zeros
            self.register_buffer(name, init(size, dtype=torch.float64))
        layers, width = [], n + m
        for h in hidden:
            layers += [nn.Linear(width, h).double(), nn.Tanh()]
            width = h
        n_tri = n * (n + 1) // 2
        last = nn.Linear(width, n_tri).double()
        rows, cols = torch.tril_indices(n, n)
        self.register_buffer("rows", rows, persistent=False)
        self.register_buffer("cols", cols, persistent=False)
        with torch.no_grad():   # start at L = I (unit normalised variances, no correlation)
            last.weight.mul_(0.01)
            last.bias.zero_()
            diag = rows == cols
            last.bias[diag] = math.log(math.expm1(1.0 - SIGMA_DIAG_FLOOR))
        layers.append(last)
        self.net = nn.Sequential(*layers)

    @property
    def sizes(self) -> list[int]:
        return [self.n + self.m] + [l.out_features for l in self.net if isinstance(l, nn.Linear)]

    def cholesky_normalised(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = (torch.cat([s, a], dim=-1) - self.in_mean) / self.in_std
        raw = self.net(x)
        diag = self.rows == self.cols
        vals = torch.where(diag, nn.functional.softplus(raw) + SIGMA_DIAG_FLOOR, raw)
        L = torch.zeros(*raw.shape[:-1], self.n, self.n, dtype=raw.dtype)
        L[..., self.rows, self.cols] = vals
        return L

    def normalised(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        L = self.cholesky_normalised(s, a)
        return L @ L.transpose(-1, -2)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        D = self.scale
        eye = torch.eye(self.n, dtype=torch.float64)
        return self.normalised(s, a) * D[:, None] * D[None, :] + self.var_floor * eye


def architecture(task, n: int, m: int, skip: bool) -> dict:
    """The sizes of the three nets for a task's [surrogate] spec (stored with each artifact)."""
    sp = task.surrogate
    return {"n": n, "m": m, "mu_hidden": list(sp.mu_hidden), "embed_dim": sp.embed_dim,
            "embed_hidden": list(sp.embed_hidden), "skip": skip, "deep_hidden": list(sp.deep_hidden),
            "sigma_hidden": list(sp.sigma_hidden)}


def relu_hidden_sizes(task) -> list[int]:
    """mu_NN's hidden layer sizes as the SDPs see it, from the task's [surrogate] spec alone: the
    ReluNet export carries 2n pass-through units of the linear skip in every layer, n the
    (embedded) state dimension (store.train's ``exported_sizes``)."""
    sp = task.surrogate
    n = sp.embed_dim or len(task.episode.state_names)
    return [h + 2 * n for h in sp.mu_hidden]


def build_models(arch: dict) -> tuple[MuNet, DeepNet, SigmaNet]:
    """Untrained nets of an ``architecture`` (weights to be loaded or fitted)."""
    n, m = arch["n"], arch["m"]
    mu = MuNet(n, m, tuple(arch["mu_hidden"]), arch["embed_dim"], tuple(arch["embed_hidden"]),
               skip=arch["skip"])
    return mu, DeepNet(n, m, tuple(arch["deep_hidden"])), SigmaNet(n, m, tuple(arch["sigma_hidden"]))
