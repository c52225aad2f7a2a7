"""The net's triangle (LP) relaxation over the state ellipsoid, written straight into Clarabel.

Variables v = [s; x_1; …; x_{L−1}] (the state and every hidden layer's output), the
action fixed. Constraints: s ∈ E(μ, ρΣ) (one second-order cone), every pre-activation
within its bounds, stable or phase-fixed neurons exact, unstable ones in their
triangle x ≥ 0, x ≥ y, x ≤ u(y − l)/(u − l); each with a small outward slack, so the
relaxation contains every true (s, x) pair. Two uses:

* `piece_feasible`: a branch piece is dropped only when its relaxation is infeasible.
* `lp_bounds`: each unstable neuron's pre-activation minimised and maximised over the
  relaxation, layer by layer. Interval and symbolic bounds lose the correlations between
  neurons; the LP keeps them, so fewer neurons stay unstable and the Lemma 2 programs
  relax less (cruise's worst one-step certificate: 20 → 18 unstable; the 10-step unrolled
  cruise net: 240 → 12, at 20 s).
  A bound is taken from the dual, by weak duality with every residual accounted for, so
  it is valid whatever the solver's accuracy: an inaccurate solve only gives a looser bound.
"""
from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from .bounds import ellipsoid_box, regularised_cov
from .network import ReluNet
from .quadratic import BRANCHED, UNSTABLE, stability

# Outward slack of every relaxed constraint, relative to its bound range (see module doc).
RELAX_SLACK = 1e-6


@dataclass
class _Relaxation:
    A: sp.csc_matrix      # b − A v ∈ cones
    b: np.ndarray
    cones: list
    dims: tuple           # sizes of the zero, nonnegative and second-order cones
    Y: list               # per hidden layer, pre-activations y = Y v + y0
    y0: list
    radius: np.ndarray    # |v_i| ≤ radius_i on the relaxation (for the dual bound)


def _relaxation(net: ReluNet, code, lo, hi, mean, cov, rho, action) -> _Relaxation:
    n = net.n_state
    sizes = list(net.hidden_sizes)
    nv = n + sum(sizes)
    eq_A, eq_b, in_A, in_b, Ys, y0s = [], [], [], [], [], []
    X = np.zeros((n + action.size, nv))       # the layer input as X v + x0
    X[:n, :n] = np.eye(n)
    x0 = np.concatenate([np.zeros(n), action])
    col, start = n, 0
    for w, b, m in zip(net.weights[:-1], net.biases[:-1], sizes):
        Y, y0 = w @ X, w @ x0 + b
        Ys.append(Y)
        y0s.append(y0)
        c, l, u = code[start:start + m], lo[start:start + m], hi[start:start + m]
        tol = RELAX_SLACK * (np.abs(l) + np.abs(u)) + 1e-12
        Xk = np.zeros((m, nv))
        Xk[:, col:col + m] = np.eye(m)
        in_A += [-Y, Y]
        in_b += [y0 - l + tol, u + tol - y0]
        on, off, free = c > 0, c < 0, c == UNSTABLE
        eq_A += [Xk[on] - Y[on], Xk[off]]
        eq_b += [y0[on], np.zeros(int(off.sum()))]
        if free.any():
            alpha = (u[free] / (u[free] - l[free]))[:, None]
            in_A += [-Xk[free], Y[free] - Xk[free], Xk[free] - alpha * Y[free]]
            in_b += [np.zeros(int(free.sum())), -y0[free] + tol[free],
                     alpha[:, 0] * (y0[free] - l[free]) + tol[free]]
        for sign in (1, -1):
            mask = c == sign * BRANCHED
            in_A.append(-sign * Y[mask])
            in_b.append(sign * y0[mask] + tol[mask])
        X, x0, col, start = Xk, np.zeros(m), col + m, start + m
    # ‖F⁻¹(s − mean)‖ ≤ √ρ as (t, w) = b − A v ∈ SOC with t = √ρ, w = F⁻¹(s − mean)
    reg = regularised_cov(cov)
    Fi = np.linalg.inv(np.linalg.cholesky(reg))
    soc_A = np.zeros((n + 1, nv))
    soc_A[1:, :n] = -Fi
    radius_s = np.sqrt(rho) * (1 + RELAX_SLACK)
    soc_b = np.concatenate([[radius_s], -Fi @ mean])
    A_eq, A_in = np.vstack(eq_A), np.vstack(in_A)
    s_lo, s_hi = ellipsoid_box(mean, reg, radius_s ** 2)
    x_rad = np.maximum(np.abs(lo), np.abs(hi)) * (1 + 10 * RELAX_SLACK) + 1e-11   # x ∈ [0, u] and slack
    radius = np.concatenate([np.maximum(np.abs(s_lo), np.abs(s_hi)), x_rad])
    dims = (A_eq.shape[0], A_in.shape[0], n + 1)
    return _Relaxation(sp.csc_matrix(np.vstack([A_eq, A_in, soc_A])),
                       np.concatenate([np.concatenate(eq_b), np.concatenate(in_b), soc_b]),
                       [clarabel.ZeroConeT(dims[0]), clarabel.NonnegativeConeT(dims[1]),
                        clarabel.SecondOrderConeT(dims[2])], dims, Ys, y0s, radius)


def _solver(rel: _Relaxation, q: np.ndarray):
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    nv = rel.A.shape[1]
    return clarabel.DefaultSolver(sp.csc_matrix((nv, nv)), q, rel.A, rel.b, rel.cones, settings)


def piece_feasible(net: ReluNet, code, lo, hi, mean, cov, rho, action) -> bool:
    """False only when the piece (pattern ``code``) is provably empty: its relaxation is
    infeasible for Clarabel. Anything else, solver trouble included, keeps the piece."""
    rel = _relaxation(net, code, lo, hi, mean, cov, rho, action)
    try:
        sol = _solver(rel, np.zeros(rel.A.shape[1])).solve()
    except Exception:   # an unsolved relaxation proves nothing: keep the piece
        return True
    return str(sol.status) != "PrimalInfeasible"


def _dual_bound(rel: _Relaxation, q: np.ndarray, z: np.ndarray) -> float:
    """A valid lower bound on min qᵀv over the relaxation from any dual point z.

    With z projected onto the dual cones, qᵀv = (q + Aᵀz)ᵀv − bᵀz + zᵀ(b − Av) ≥
    −‖(q + Aᵀz)∘radius‖₁ − bᵀz for every feasible v (weak duality, residual included),
    less a relative 10⁻⁹ of the terms' magnitudes for the rounding of these sums."""
    z = np.array(z, float)
    n_eq, n_in, _ = rel.dims
    z[n_eq:n_eq + n_in] = np.maximum(z[n_eq:n_eq + n_in], 0.0)   # nonnegative cone
    t = n_eq + n_in                                             # second-order cone (self-dual)
    z[t] = max(z[t], float(np.linalg.norm(z[t + 1:])))
    resid = q + rel.A.T @ z
    size = np.abs(rel.b) @ np.abs(z) + (abs(rel.A).T @ np.abs(z) + np.abs(q)) @ rel.radius
    return float(-rel.b @ z - np.abs(resid) @ rel.radius - 1e-9 * size)


def lp_bounds(net: ReluNet, bounds, mean, cov, rho, action) -> list[tuple[np.ndarray, np.ndarray]]:
    """``bounds`` tightened by the LP relaxation, layer by layer from the second (the first
    layer's bounds are already exact over the ellipsoid). Each unstable neuron's bounds are
    replaced by the dual bounds of min/max y when tighter; every bound stays valid."""
    out = [(np.array(l, float), np.array(u, float)) for l, u in bounds]
    for k in range(1, len(out)):
        lo = np.concatenate([b[0] for b in out])
        hi = np.concatenate([b[1] for b in out])
        code = stability(out)
        l, u = out[k]
        unstable = np.flatnonzero((l < 0) & (u > 0))
        if not unstable.size:
            continue
        rel = _relaxation(net, code, lo, hi, mean, cov, rho, action)
        solver = None
        for j in unstable:
            for sign in (1.0, -1.0):   # min y (a lower bound), then min −y (an upper bound)
                q = sign * rel.Y[k][j]
                try:
                    if solver is None or not solver.is_data_update_allowed():
                        solver = _solver(rel, q)
                    else:
                        solver.update(q=q)
                    sol = solver.solve()
                except Exception:   # no bound from this solve: keep the old one
                    solver = None
                    continue
                if str(sol.status) == "PrimalInfeasible":   # cannot happen for a valid set
                    continue
                bound = sign * (_dual_bound(rel, q, sol.z) + sign * rel.y0[k][j])
                if sign > 0:
                    l[j] = max(l[j], bound)
                else:
                    u[j] = min(u[j], bound)
    return out
