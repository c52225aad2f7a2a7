"""μ_NN unrolled over H steps as one plain ReLU net, so every program applies.

The H-step map s_t ↦ s_{t+H} (or ↦ [s_{t+1}; …; s_{t+H}]) is built by stacking
the folded one-step net H times. Quantities a later layer needs (the held
action, future actions of a sequence, finished intermediate states) are carried
through each hidden layer by two pass-through units, v = relu(v − c) − relu(c − v) + c,
exact for every v; with c below v's range (c = the action's lower bound, or
`floor` for states) both units are interval-stable, so the programs eliminate
them and they cost nothing (quadratic.Lift). Interval bounds then propagate
through the unrolled steps by the ordinary bounds.interval_bounds.

Forms:
  hold      input [s'; a], a held for all H steps (the analogue of grid@H)
  sequence  input [s'; a_1; …; a_H]
Outputs: "terminal" gives s_{t+H}; "all" stacks s_{t+1..t+H} (for a stage-sum objective).

The embedder. The car's μ_NN reads s' = M_p(s) (a tanh MLP) and predicts s in
the raw space, so step k ≥ 2 needs M_p(s_k), which no ReLU net computes
exactly. `embed = (A, b)` replaces M_p inside the unrolled net by the affine
map s ↦ A s + b (`affine_embedding`: least squares on the surrogate's held-out
states); step 1 still reads the exact M_p(s_t) the caller passes in. The
unrolled net is then exact for mu_NN∘(affine M_p); `embedding_error` measures
its distance to H true applications of μ_NN. Without an embedder it is exact.
"""
from __future__ import annotations

import numpy as np

from .network import ReluNet

FORMS = ("hold", "sequence")
OUTPUTS = ("terminal", "all")


class _Expr:
    """An affine function M x + v of the current layer's post-activations x."""

    def __init__(self, M: np.ndarray, v: np.ndarray):
        self.M, self.v = M, v

    def then(self, W: np.ndarray, b: np.ndarray) -> "_Expr":
        return _Expr(W @ self.M, W @ self.v + b)


def unroll(net: ReluNet, steps: int, form: str = "hold", outputs: str = "terminal",
           embed: tuple[np.ndarray, np.ndarray] | None = None,
           action_low: np.ndarray | None = None, floor: float = -1e4) -> ReluNet:
    """The H-step net; its n_action is m (hold) or H·m (sequence).

    action_low: offset of the action pass-through units (stable for a ≥ action_low);
    floor: offset of carried states (stable while every carried state exceeds it).
    """
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, not {form!r}")
    if outputs not in OUTPUTS:
        raise ValueError(f"outputs must be one of {OUTPUTS}, not {outputs!r}")
    if steps < 1:
        raise ValueError(f"steps must be >= 1, not {steps}")
    n_in, m, n_out = net.n_state, net.n_action, net.n_out
    if embed is None:
        if n_in != n_out:
            raise ValueError(f"net reads {n_in} states but predicts {n_out}: pass embed=(A, b)")
        A, b = np.eye(n_out), np.zeros(n_out)
    else:
        A, b = (np.asarray(x, float) for x in embed)
        if A.shape != (n_in, n_out) or b.shape != (n_in,):
            raise ValueError(f"embed must map R^{n_out} to R^{n_in}: got A {A.shape}, b {b.shape}")
    c_a = np.zeros(m) if action_low is None else np.asarray(action_low, float).reshape(m)
    n_actions = m if form == "hold" else steps * m
    d0 = n_in + n_actions
    eye = np.eye(d0)
    s_emb = _Expr(eye[:n_in], np.zeros(n_in))
    actions = [_Expr(eye[n_in + i * m: n_in + (i + 1) * m], np.zeros(m))
               for i in range(n_actions // m)]
    done: list[_Expr] = []  # finished intermediate states (outputs="all")
    Ws, bs = [], []
    L = len(net.weights) - 1

    for k in range(steps):
        a_k = actions[0 if form == "hold" else k]
        h = _Expr(np.hstack([s_emb.M.T, a_k.M.T]).T, np.concatenate([s_emb.v, a_k.v]))
        for l in range(L):
            # carried: actions a later step reads (hold: a, while a step is left) and finished states
            later = ([0] if k < steps - 1 else []) if form == "hold" else list(range(k + 1, len(actions)))
            carried = [(actions[j], c_a) for j in later] + [(e, np.full(n_out, floor)) for e in done]
            pre_W = [net.weights[l] @ h.M]
            pre_b = [net.weights[l] @ h.v + net.biases[l]]
            for e, c in carried:
                pre_W += [e.M, -e.M]
                pre_b += [e.v - c, c - e.v]
            W, bias = np.vstack(pre_W), np.concatenate(pre_b)
            Ws.append(W)
            bs.append(bias)
            width = W.shape[0]
            sel = np.eye(width)
            N = net.weights[l].shape[0]
            h = _Expr(sel[:N], np.zeros(N))
            start, new = N, []
            for e, c in carried:
                q = len(c)
                new.append(_Expr(sel[start:start + q] - sel[start + q:start + 2 * q], c.copy()))
                start += 2 * q
            for j, e in zip(later, new):
                actions[j] = e
            done = new[len(later):]
        s_next = h.then(net.weights[-1], net.biases[-1])  # s_{t+k+1}, raw
        if k < steps - 1:
            if outputs == "all":
                done.append(s_next)
            s_emb = s_next.then(A, b)
    final = done + [s_next] if outputs == "all" else [s_next]
    Ws.append(np.vstack([e.M for e in final]))
    bs.append(np.concatenate([e.v for e in final]))
    return ReluNet(tuple(Ws), tuple(bs), n_state=n_in, n_action=n_actions)


def iterate(net: ReluNet, s0: np.ndarray, actions: np.ndarray,
            embed: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Reference: H applications of the one-step net. s0 (B, n_in), actions (B, H, m) -> (B, H, n_out)."""
    s = np.atleast_2d(s0)
    out = []
    for k in range(actions.shape[1]):
        nxt = net.forward(s, actions[:, k])
        out.append(nxt)
        s = nxt if embed is None else nxt @ embed[0].T + embed[1]
    return np.stack(out, axis=1)


def affine_embedding(embedder, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) of the least-squares affine fit s ↦ A s + b to M_p on `states` (B, n)."""
    states = np.atleast_2d(np.asarray(states, float))
    Y = embedder(states)
    X = np.hstack([states, np.ones((len(states), 1))])
    coef, *_ = np.linalg.lstsq(X, Y, rcond=None)
    return coef[:-1].T.copy(), coef[-1].copy()


def recentre(net: ReluNet, centre_dims: int, scale: np.ndarray) -> ReluNet:
    """The net on [s'; c; ã] with a = c + scale ⊙ ã: the action box becomes ã ∈ [−1, 1]
    around a centre c the caller passes as extra (observed) state, so one compiled program
    serves every step's box. Exact: only the first layer's columns change."""
    W0, n = net.weights[0], net.n_state
    scale = np.broadcast_to(np.asarray(scale, float), (centre_dims,))
    Wa = W0[:, n:]
    W = np.hstack([W0[:, :n], Wa, Wa * scale[None, :]])
    return ReluNet((W,) + net.weights[1:], net.biases, n_state=n + centre_dims, n_action=centre_dims)


class HorizonNets:
    """Unrolled (and recentred) nets of one surrogate, built once per (H, form, outputs).

    The embedder's affine stand-in (steps ≥ 2, see the module doc) is fitted once on
    the surrogate's held-out states, or on `states` when given.
    """

    def __init__(self, surrogates, low, high, states: np.ndarray | None = None):
        self.sur = surrogates
        self.low, self.high = np.asarray(low, float), np.asarray(high, float)
        net = surrogates.relu_net
        self.embed = None
        if surrogates.embed_dim or net.n_state != net.n_out:
            pts = states if states is not None else surrogates.heldout.get("states")
            self.embed = affine_embedding(surrogates.embed, pts)
        self._nets: dict = {}

    def refresh(self) -> None:
        """The surrogate's mu_NN changed (online surrogates: its last layer): unroll it again.
        The embedder's affine stand-in is kept (online updates never touch the embedder)."""
        self._nets.clear()

    def net(self, steps: int, form: str = "hold", outputs: str = "terminal") -> ReluNet:
        key = (steps, form, outputs)
        if key not in self._nets:
            self._nets[key] = unroll(self.sur.relu_net, steps, form, outputs, self.embed, self.low)
        return self._nets[key]

    def box_net(self, steps: int, form: str, outputs: str, half: np.ndarray) -> ReluNet:
        key = (steps, form, outputs, "box", tuple(np.broadcast_to(half, self.low.shape)))
        if key not in self._nets:
            base = self.net(steps, form, outputs)
            reps = 1 if form == "hold" else steps
            self._nets[key] = recentre(base, base.n_action, np.tile(np.broadcast_to(half, self.low.shape), reps))
        return self._nets[key]

    def centre(self, action: np.ndarray, half: np.ndarray) -> np.ndarray:
        """A box of half-width `half` around `action`, shifted inside [low, high]."""
        half = np.broadcast_to(half, self.low.shape)
        return np.clip(action, self.low + half, self.high - half)
