"""Lemma 2 on the net's linear pieces: the certifier's last resort on a loose step.

Where the relaxed (and branched) programs leave a certificate far larger than the
sampled image, every unstable neuron is branched: on each piece the net is affine in the
state, s = μ + L u (LLᵀ = ρΣ, ‖u‖ ≤ 1), and the piece is the ball cut by its phase
halfspaces ℓ_i(u) ≥ 0. Each piece is written in the coordinates z of its own ellipsoid
u = c + R z, ‖z‖ ≤ 1 (deep cuts, _piece_frame), where r = F z + g. One outer ellipsoid
{‖A r + b‖ ≤ 1} of all pieces' images is then an S-procedure per piece, no ReLU lifted:

    [[E − λ(1 − zᵀz) − λ_u(1 − uᵀu) − Σ ν Q − S, Yᵀ], [Y, I]] ⪰ 0,   Y = [A F, A g + b],

λ, λ_u, ν ≥ 0; Q the products ℓ_i ℓ_j and ℓ_i ℓ̄_j of the halfspaces and their ball-side
complements ℓ̄_i = ‖h_i‖ − h_iᵀu (each ≥ 0 on the piece, so each product is); S the
second-order-cone RLT products ℓ_i·(t_i − q_iᵀz), ‖q_i‖ ≤ t_i free (Burer & Anstreicher).

Why the piece's own frame: a sliver piece written on the whole ball needs huge multipliers
to keep its extrapolated affine map inside Ω, and Clarabel stalled far from the optimum
(the bench's cruise map `cem@10` at v_set 34.5 / lag 0.65: a worst step of 2.53 on the
ball, 1.53 in the pieces' frames; `sim-oracle@10`: 2460 before this module).

Sound whatever the solver returns: the LMIs are re-evaluated in numpy with the multipliers
clipped into their cones, and Ω is divided by 1 + η, η = 2·max(0, −λ_min) (‖[z; 1]‖² ≤ 2).
"""
from __future__ import annotations

import time
import warnings

import cvxpy as cp
import numpy as np

from .bounds import psd_sqrt, regularised_cov
from .direct import ConeProgram, settings, sym_basis, sym_value
from .network import ReluNet
from .quadratic import BRANCHED, UNSTABLE, stability, sym_outer
from .relaxation import piece_feasible

MAX_PIECES = 64          # pieces of one program (36 at cruise's worst step)
MAX_CHECKS = 4000        # feasibility LPs of the enumeration (674 there, 1.4 s)
HALFSPACE_PAD = 1e-9     # outward, after normalising each ℓ to ‖h‖ + |e| = 1: rounding
FRAME_PASSES = 20        # deep-cut passes over a piece's halfspaces (_piece_frame)
DEEP_CUT_MIN = 0.01      # a cut shallower than −1/n + this shrinks the ellipsoid too little
FRAME_INFLATE = 1e-9     # the piece's ellipsoid, outward: rounding of the cuts
# Clarabel's default step (0.99) stalls on these programs; 0.9 converges further.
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


def _piece_frame(H, e) -> tuple[np.ndarray, np.ndarray]:
    """(c, R): an ellipsoid {c + R z : ‖z‖ ≤ 1} holding the piece, the unit ball cut by
    {Hu + e ≥ 0}: deep cuts of the ellipsoid method, each sound (the new ellipsoid holds
    the old one's part on the kept side), inflated against rounding.

    Why: see the module doc. In its own ellipsoid's coordinates every piece is round and
    the program converges."""
    n = H.shape[1]
    c, P = np.zeros(n), np.eye(n)
    for _ in range(FRAME_PASSES):
        cut = False
        for h, off in zip(H, e + HALFSPACE_PAD):      # keep the side −hᵀu ≤ off
            Pg = -P @ h
            s = float(np.sqrt(max(-h @ Pg, 0.0)))
            if s <= 0:
                continue
            alpha = (-h @ c - off) / s                 # depth of the cut, in (−1/n, 1) to act
            if not -1.0 / n + DEEP_CUT_MIN < alpha < 1.0:
                continue
            bt = Pg / s
            c = c - (1 + n * alpha) / (n + 1) * bt
            P = (n * n * (1 - alpha * alpha) / (n * n - 1)
                 * (P - 2 * (1 + n * alpha) / ((n + 1) * (1 + alpha)) * np.outer(bt, bt)))
            P, cut = 0.5 * (P + P.T), True
        if not cut:
            break
    return c, psd_sqrt(P * (1.0 + FRAME_INFLATE))


def _unit_rows(rows: np.ndarray) -> np.ndarray:
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def _products(lin, upp) -> np.ndarray:
    """(#products, (n+1)²): vᵀQv = ℓ_a(v)·ℓ_b(v) for the rows ℓ ∈ {lin_i, upp_i} (each ≥ 0
    on the piece): ℓ_i ℓ̄_i, ℓ_i ℓ_j and ℓ_i ℓ̄_j."""
    m = len(lin)
    pairs = [(lin[i], upp[i]) for i in range(m)]
    pairs += [(lin[i], lin[j]) for i in range(m) for j in range(i + 1, m)]
    pairs += [(lin[i], upp[j]) for i in range(m) for j in range(m) if i != j]
    if not pairs:
        return np.zeros((0, lin.shape[1] ** 2))
    return np.stack([(0.5 * (np.outer(a, b) + np.outer(b, a))).reshape(-1) for a, b in pairs])


def _soc_term(lin, W):
    """Σ_i sym(lin_i w_iᵀ): vᵀ(·)v = Σ_i ℓ_i·(t_i − q_iᵀz) for v = [z; 1], w_i = [−q_i; t_i],
    each product ≥ 0 on the piece when ‖q_i‖ ≤ t_i (its ellipsoid ‖z‖ ≤ 1 gives t_i ≥ q_iᵀz)."""
    P = lin.T @ W
    return 0.5 * (P + P.T)


def certify_pieces(net: ReluNet, bounds, mean, cov, rho, action, target, solver_opts=None,
                   direct: bool = True):
    """(Ω, centre, η, pieces, solver_ms) of {(r − c)ᵀΩ(r − c) ≤ 1} over every linear piece,
    or None when the pieces are too many or the solve gives no usable point.

    direct: the program assembled straight into Clarabel (no compilation); False: through
    cvxpy (the reference)."""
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
    D[n, n] = -1.0                      # vᵀDv = zᵀz − 1: the piece's own ellipsoid
    pieces = []
    for code in codes:
        Fo, o, H, e = _affine(net, code, L, mean, action)
        c, R = _piece_frame(H, e)
        T = np.block([[R, c[:, None]], [np.zeros((1, n)), np.ones((1, 1))]])   # [u; 1] = T [z; 1]
        F, g = -Fo @ R, nominal - o - Fo @ c
        # ℓ_i and ℓ̄_i as rows on [z; 1] (positive scaling keeps each sign)
        lin = _unit_rows(np.hstack([H, (e + HALFSPACE_PAD)[:, None]]) @ T)
        upp = _unit_rows(np.hstack([-H, (np.linalg.norm(H, axis=1) + HALFSPACE_PAD)[:, None]]) @ T)
        ball = T.T @ -D @ T                  # vᵀ(·)v = 1 − uᵀu, in z
        ball = ball / np.abs(ball).max()
        pieces.append((F, g, ball, _products(lin, upp).reshape(-1, n + 1, n + 1), lin))
    t0 = time.perf_counter()
    found = (_solve_direct if direct else _solve_cvxpy)(pieces, E, D, n, k, {**SOLVER_OPTS, **(solver_opts or {})})
    solver_ms = 1e3 * (time.perf_counter() - t0)
    if found is None:
        return None
    Av, bv, mults = found
    if not (np.all(np.isfinite(Av)) and np.all(np.isfinite(bv))):
        return None
    Av = 0.5 * (Av + Av.T)
    if np.linalg.eigvalsh(Av)[0] <= 0:
        return None
    lam_min = np.inf
    # the LMIs again, in numpy, with the multipliers clipped into their cones
    for (F, g, ball, Q, lin), (lam, lam_u, nu, q, t) in zip(pieces, mults):
        M = E + max(float(lam), 0.0) * D - max(float(lam_u), 0.0) * ball
        if len(Q):
            M = M - np.einsum("j,jab->ab", np.clip(nu, 0.0, None), Q)
        if len(lin):
            tv = np.clip(t, 0.0, None)
            qn = np.linalg.norm(q, axis=1)
            qv = q * np.minimum(1.0, tv / np.maximum(qn, 1e-300))[:, None]
            M = M - _soc_term(lin, np.hstack([-qv, tv[:, None]]))
        Y = np.hstack([Av @ F, (Av @ g + bv)[:, None]])
        lam_min = min(lam_min, float(np.linalg.eigvalsh(M - Y.T @ Y)[0]))
    eta = 2.0 * max(0.0, -lam_min)
    if not np.isfinite(eta) or eta > 1.0:
        return None
    omega = Av @ Av / (1.0 + eta)
    centre = (target - nominal) - np.linalg.solve(Av, bv)
    return 0.5 * (omega + omega.T), centre, eta, len(codes), solver_ms


def _solve_direct(pieces, E, D, n, k, opts):
    """The pieces' program in Clarabel's form (sdp.direct); (A, b, per-piece multipliers) or None.

    Per piece the LMI [[M, Yᵀ], [Y, I]] ⪰ 0 is M₀ + Σ x_j M_j with the x_j: λ, λ_u, ν, the
    entries of q and t, and the shared A (its entries) and b."""
    prog = ConeProgram()
    nA = k * (k + 1) // 2
    A, b = prog.var(nA), prog.var(k)
    BA = sym_basis(k)
    S = n + 1 + k
    top = lambda X: np.pad(X, ((0, 0), (0, k), (0, k)))        # an (n+1)-block into the LMI
    const = top((E)[None])[0]
    const[n + 1:, n + 1:] = np.eye(k)
    handles = []
    for F, g, ball, Q, lin in pieces:
        lam, lam_u, nu = prog.var(1), prog.var(1), prog.var(len(Q))
        r = len(lin)
        q, t = prog.var(r * n), prog.var(r)
        terms = [(lam, top(D[None])), (lam_u, top(-ball[None]))]
        if len(Q):
            terms.append((nu, top(-Q)))
        if r:
            eye = np.eye(n + 1)
            # −soc_term(lin, [−q, t]): q_{i,c} enters as +sym(lin_i e_cᵀ), t_i as −sym(lin_i e_nᵀ)
            Mq = np.stack([sym_outer(lin[i:i + 1], eye[c:c + 1])[0] for i in range(r) for c in range(n)])
            Mt = -sym_outer(lin, np.repeat(eye[n:n + 1], r, 0))
            terms += [(q, top(Mq)), (t, top(Mt))]
        Ya = np.zeros((nA, S, S))        # Y = [A F, A g + b] in the lower-left block
        Ya[:, n + 1:, :n] = np.einsum("pab,bi->pai", BA, F)
        Ya[:, n + 1:, n] = np.einsum("pab,b->pa", BA, g)
        Yb = np.zeros((k, S, S))
        Yb[np.arange(k), n + 1 + np.arange(k), n] = 1.0
        for X in (Ya, Yb):
            X[:, :n + 1, n + 1:] = X[:, n + 1:, :n + 1].transpose(0, 2, 1)
        prog.lmi(terms + [(A, Ya), (b, Yb)], const)
        signed = np.concatenate([lam, lam_u, nu, t])
        prog.linear("nonneg", [(signed, np.eye(len(signed)))], 0.0, len(signed))
        for i in range(r):                # ‖q_i‖ ≤ t_i
            rows = np.zeros((n, n + 1))
            rows[:, 1:] = np.eye(n)
            prog.soc([(t[i:i + 1], np.eye(n + 1)[:1]), (q[i * n:(i + 1) * n], rows)], np.zeros(n + 1), n + 1)
        handles.append((lam, lam_u, nu, q, t, r))
    prog.log_det(A, k)
    opts = {key: v for key, v in opts.items() if key != "accept_unknown"}   # any point is checked
    sol = prog.solve(settings(**opts))
    x = sol.x
    if not np.all(np.isfinite(x)):
        return None
    mults = [(x[lam][0], x[lam_u][0], x[nu], x[q].reshape(r, n), x[t]) for lam, lam_u, nu, q, t, r in handles]
    return sym_value(x[A], k), x[b], mults


def _solve_cvxpy(pieces, E, D, n, k, opts):
    """The same program through cvxpy (the reference of _solve_direct)."""
    A, b = cp.Variable((k, k), PSD=True), cp.Variable(k)
    constraints, handles = [], []
    for F, g, ball, Q, lin in pieces:
        lam, lam_u = cp.Variable(nonneg=True), cp.Variable(nonneg=True)
        nu = cp.Variable(len(Q), nonneg=True) if len(Q) else None
        M = E + lam * D - lam_u * ball
        if nu is not None:
            M = M - cp.reshape(Q.reshape(len(Q), -1).T @ nu, (n + 1, n + 1), order="C")
        q = t = None
        if len(lin):
            q, t = cp.Variable((len(lin), n)), cp.Variable(len(lin), nonneg=True)
            constraints.append(cp.norm(q, 2, axis=1) <= t)
            M = M - _soc_term(lin, cp.hstack([-q, cp.reshape(t, (len(lin), 1), order="C")]))
        Y = cp.hstack([A @ F, cp.reshape(A @ g + b, (k, 1), order="C")])
        constraints.append(cp.bmat([[M, Y.T], [Y, np.eye(k)]]) >> 0)
        handles.append((lam, lam_u, nu, q, t, len(lin)))
    problem = cp.Problem(cp.Maximize(cp.log_det(A)), constraints)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            problem.solve(solver=cp.CLARABEL, **opts)
    except Exception:   # solver errors: the caller keeps its certificate
        return None
    if A.value is None or b.value is None:
        return None
    val = lambda v, shape: np.zeros(shape) if v is None else np.asarray(v.value, float).reshape(shape)
    mults = [(float(lam.value), float(lam_u.value), val(nu, (0,)) if nu is None else np.asarray(nu.value, float),
              val(q, (r, n)), val(t, (r,))) for lam, lam_u, nu, q, t, r in handles]
    return A.value, b.value, mults
