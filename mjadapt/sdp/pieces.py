"""Lemma 2 on the net's linear pieces: the certifier's last resort on a loose step.

Where the relaxed (and branched) programs leave a certificate far larger than the
sampled image, every unstable neuron is branched: on each piece the net is affine,
r = F u + g for u in the unit ball (s = μ + L u, LLᵀ = ρΣ), cut by the piece's phase
halfspaces ℓ_i(u) ≥ 0. One outer ellipsoid {‖A r + b‖ ≤ 1} of all pieces' images is then
an S-procedure per piece, with no ReLU lifted:

    [[E − λ(1 − uᵀu) − Σ ν Q, Yᵀ], [Y, I]] ⪰ 0,   Y = [A F, A g + b],   λ, ν ≥ 0,

Q the products ℓ_i ℓ_j and ℓ_i ℓ̄_j of the halfspaces and their ball-side complements
ℓ̄_i = ‖h_i‖ − h_iᵀu (each ≥ 0 on the piece, so each product is). Cruise's worst step
(`sim-oracle@10`, t = 1400: 18 unstable neurons, 36 pieces) went from 2460 to 1.45 times the
residuals' volume in 5 s; the branched program there relaxes neurons it cannot split.

Sound whatever the solver returns: the LMIs are re-evaluated in numpy with the multipliers
clipped at 0, and Ω is divided by 1 + η, η = 2·max(0, −λ_min) (‖[u; 1]‖² ≤ 2 on the ball).
"""
from __future__ import annotations

import time
import warnings

import cvxpy as cp
import numpy as np

from .bounds import regularised_cov
from .network import ReluNet
from .quadratic import BRANCHED, UNSTABLE, stability
from .relaxation import piece_feasible

MAX_PIECES = 64          # pieces of one program (36 at cruise's worst step)
MAX_CHECKS = 4000        # feasibility LPs of the enumeration (674 there, 1.4 s)
HALFSPACE_PAD = 1e-9     # outward, after normalising each ℓ to ‖h‖ + |e| = 1: rounding
# Clarabel's default step (0.99) stalls on these programs at a 6 % gap; 0.9 converges
# (cruise's worst step: 57x → 1.45x the residuals' volume).
SOLVER_OPTS = {"max_step_fraction": 0.9, "accept_unknown": True}


def phase_pieces(net: ReluNet, pattern, chosen, lo, hi, mean, cov, rho, action,
                 max_pieces: float = np.inf, max_checks: float = np.inf) -> list[np.ndarray] | None:
    """Pattern codes of the pieces not provably empty when the neurons ``chosen`` are
    branched: depth first over their phases (in ``chosen``'s order), a partial assignment
    pruned once it is provably empty (its extensions are too), so ~pieces × depth checks
    instead of 2^m. None when the pieces exceed ``max_pieces`` or the checks ``max_checks``."""
    codes, stack, checks = [], [pattern.copy()], 0
    while stack:
        code = stack.pop()
        depth = int(np.sum(np.abs(code[chosen]) == BRANCHED))
        if depth:
            checks += 1
            if checks > max_checks:
                return None
            if not piece_feasible(net, code, lo, hi, mean, cov, rho, action):
                continue
        if depth == len(chosen):
            codes.append(code)
            if len(codes) > max_pieces:
                return None
            continue
        for sign in (-1, 1):
            child = code.copy()
            child[chosen[depth]] = sign * BRANCHED
            stack.append(child)
    return codes


def linear_pieces(net: ReluNet, bounds, mean, cov, rho, action) -> list[np.ndarray] | None:
    """Every piece with all unstable neurons branched (layer order), or None past
    MAX_PIECES or MAX_CHECKS."""
    lo = np.concatenate([b[0] for b in bounds])
    hi = np.concatenate([b[1] for b in bounds])
    pattern = stability(bounds)
    return phase_pieces(net, pattern, np.flatnonzero(pattern == UNSTABLE), lo, hi, mean, cov,
                        rho, action, MAX_PIECES, MAX_CHECKS)


def _affine(net: ReluNet, code, L, mean, action):
    """On the piece ``code``: the output as F u + o, and its halfspaces H u + e ≥ 0."""
    n = net.n_state
    Xu = np.vstack([L, np.zeros((net.n_action, n))])
    x0 = np.concatenate([mean, action])
    H, e, start = [], [], 0
    for w, b in zip(net.weights[:-1], net.biases[:-1]):
        Yu, y0 = w @ Xu, w @ x0 + b
        c = code[start:start + len(b)]
        for j in np.flatnonzero(np.abs(c) == BRANCHED):
            H.append(np.sign(c[j]) * Yu[j])
            e.append(np.sign(c[j]) * y0[j])
        on = (c > 0).astype(float)
        Xu, x0, start = on[:, None] * Yu, on * y0, start + len(b)
    H, e = np.reshape(H, (-1, n)), np.asarray(e)
    norm = np.linalg.norm(H, axis=1)
    keep = e < norm                      # the others hold on the whole ball
    scale = norm[keep] + np.abs(e[keep])
    return (net.weights[-1] @ Xu, net.weights[-1] @ x0 + net.biases[-1],
            H[keep] / scale[:, None], e[keep] / scale)


def _products(H, e) -> np.ndarray:
    """(#products, (n+1)²): vᵀQv = ℓ_a(u)·ℓ_b(u) for v = [u; 1], ℓ ∈ {ℓ_i, ℓ̄_i}, padded."""
    lin = np.hstack([H, (e + HALFSPACE_PAD)[:, None]])
    upp = np.hstack([-H, (np.linalg.norm(H, axis=1) + HALFSPACE_PAD)[:, None]])
    m = len(lin)
    pairs = [(lin[i], upp[i]) for i in range(m)]
    pairs += [(lin[i], lin[j]) for i in range(m) for j in range(i + 1, m)]
    pairs += [(lin[i], upp[j]) for i in range(m) for j in range(m) if i != j]
    if not pairs:
        return np.zeros((0, (H.shape[1] + 1) ** 2))
    return np.stack([(0.5 * (np.outer(a, b) + np.outer(b, a))).reshape(-1) for a, b in pairs])


def certify_pieces(net: ReluNet, bounds, mean, cov, rho, action, target, solver_opts=None):
    """(Ω, centre, η, pieces, solver_ms) of {(r − c)ᵀΩ(r − c) ≤ 1} over every linear piece,
    or None when the pieces are too many or the solve gives no usable point."""
    codes = linear_pieces(net, bounds, mean, cov, rho, action)
    if not codes:
        return None
    n, k = net.n_state, net.n_out
    L = np.linalg.cholesky(rho * regularised_cov(cov))
    # residuals about the nominal one, r − c₀ = μ(mean) − μ(s): keeps b O(1) in the frame
    nominal = net.forward(mean[None], action[None])[0]
    E = np.zeros((n + 1, n + 1))
    E[n, n] = 1.0
    D = np.eye(n + 1)
    D[n, n] = -1.0                      # vᵀDv = uᵀu − 1
    A, b = cp.Variable((k, k), PSD=True), cp.Variable(k)
    pieces, constraints = [], []
    for code in codes:
        Fo, o, H, e = _affine(net, code, L, mean, action)
        F, g = -Fo, nominal - o
        Q = _products(H, e)
        lam, nu = cp.Variable(nonneg=True), (cp.Variable(len(Q), nonneg=True) if len(Q) else None)
        M = E + lam * D
        if nu is not None:
            M = M - cp.reshape(Q.T @ nu, (n + 1, n + 1), order="C")
        Y = cp.hstack([A @ F, cp.reshape(A @ g + b, (k, 1), order="C")])
        constraints.append(cp.bmat([[M, Y.T], [Y, np.eye(k)]]) >> 0)
        pieces.append((F, g, Q, lam, nu))
    problem = cp.Problem(cp.Maximize(cp.log_det(A)), constraints)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            problem.solve(solver=cp.CLARABEL, **{**SOLVER_OPTS, **(solver_opts or {})})
    except Exception:   # solver errors: the caller keeps its certificate
        return None
    solver_ms = 1e3 * (time.perf_counter() - t0)
    if A.value is None or b.value is None or not np.all(np.isfinite(A.value)):
        return None
    Av, bv = 0.5 * (A.value + A.value.T), b.value
    if np.linalg.eigvalsh(Av)[0] <= 0:
        return None
    lam_min = np.inf
    for F, g, Q, lam, nu in pieces:   # the LMI again, in numpy, multipliers clipped at 0
        M = E + max(float(lam.value), 0.0) * D
        if nu is not None:
            M = M - (Q.T @ np.clip(nu.value, 0.0, None)).reshape(n + 1, n + 1)
        Y = np.hstack([Av @ F, (Av @ g + bv)[:, None]])
        lam_min = min(lam_min, float(np.linalg.eigvalsh(M - Y.T @ Y)[0]))
    eta = 2.0 * max(0.0, -lam_min)
    if not np.isfinite(eta) or eta > 1.0:
        return None
    omega = Av @ Av / (1.0 + eta)
    centre = (target - nominal) - np.linalg.solve(Av, bv)
    return 0.5 * (omega + omega.T), centre, eta, len(codes), solver_ms
