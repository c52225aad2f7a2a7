"""Folded ReLU MLP: the only network form the convex programs understand.

Input/output normalisation must already be folded into the first and last
layers (docs/design.md §3), so every program sees x0 = [s; a] -> affine -> ReLU ... -> affine.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ReluNet:
    """ReLU hidden layers, affine last layer; input is [s; a] with s first."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    n_state: int
    n_action: int

    def __post_init__(self):
        ws = tuple(np.asarray(w, dtype=float) for w in self.weights)
        bs = tuple(np.asarray(b, dtype=float).reshape(-1) for b in self.biases)
        if len(ws) != len(bs) or len(ws) < 2:
            raise ValueError("need >= 1 hidden layer and matching weights/biases")
        if ws[0].shape[1] != self.n_state + self.n_action:
            raise ValueError(f"first layer takes {ws[0].shape[1]} inputs, "
                             f"expected n_state + n_action = {self.n_state + self.n_action}")
        for k, (w, b) in enumerate(zip(ws, bs)):
            if w.shape[0] != b.shape[0] or (k and w.shape[1] != ws[k - 1].shape[0]):
                raise ValueError(f"layer {k}: inconsistent shapes {w.shape}, {b.shape}")
        object.__setattr__(self, "weights", ws)
        object.__setattr__(self, "biases", bs)

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        return tuple(w.shape[0] for w in self.weights[:-1])

    @property
    def n_out(self) -> int:
        return self.weights[-1].shape[0]

    def hidden(self, s: np.ndarray, a: np.ndarray) -> list[np.ndarray]:
        """Post-activations x_1..x_L, each (B, N_k); used for sampling checks."""
        x = np.concatenate([np.atleast_2d(s), np.atleast_2d(a)], axis=1)
        out = []
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            x = np.maximum(x @ w.T + b, 0.0)
            out.append(x)
        return out

    def preactivations(self, s: np.ndarray, a: np.ndarray) -> list[np.ndarray]:
        """Pre-activations y_1..y_L, each (B, N_k)."""
        x = np.concatenate([np.atleast_2d(s), np.atleast_2d(a)], axis=1)
        out = []
        for w, b in zip(self.weights[:-1], self.biases[:-1]):
            y = x @ w.T + b
            out.append(y)
            x = np.maximum(y, 0.0)
        return out

    def forward(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Batched mean prediction: s (B, n), a (B, m) -> (B, n_out)."""
        x = self.hidden(s, a)[-1]
        return x @ self.weights[-1].T + self.biases[-1]


def random_relu_net(rng: np.random.Generator, sizes=(5, 8, 4), n_state: int = 4,
                    scale: float = 1.0) -> ReluNet:
    """He-initialised random net for tests and benchmarks; sizes[0] = n + m."""
    sizes = list(sizes)
    ws, bs = [], []
    for k in range(len(sizes) - 1):
        ws.append(scale * rng.normal(size=(sizes[k + 1], sizes[k])) * np.sqrt(2.0 / sizes[k]))
        bs.append(0.1 * rng.normal(size=sizes[k + 1]))
    return ReluNet(tuple(ws), tuple(bs), n_state=n_state, n_action=sizes[0] - n_state)
