"""Pre-activation interval bounds: they tighten the ReLU quadratic constraint.

Neurons whose bounds do not straddle 0 are stable (identity or zero); the
others get interval cuts. Bounds must be *valid* for every input in the sets,
otherwise certificates become unsound.
"""
from __future__ import annotations

import numpy as np

from .network import ReluNet


COV_EPS = 1e-9
# Retried in order when a solve fails: a nearly flat Σ makes Σ⁻¹ (and the solver data)
# badly scaled; a larger floor only enlarges the state set, so it stays sound.
COV_EPS_LADDER = (COV_EPS, 1e-6, 1e-4)


def regularised_cov(cov: np.ndarray, eps: float = COV_EPS) -> np.ndarray:
    """Symmetrise and add eps·max(diag Σ)·I so Σ⁻¹ exists for (near-)singular Σ.

    The added term only enlarges the state set, so certificates stay sound.
    """
    cov = np.atleast_2d(np.asarray(cov, dtype=float))
    cov = 0.5 * (cov + cov.T)
    scale = max(float(np.max(np.diag(cov))), 1e-300)
    return cov + eps * scale * np.eye(cov.shape[0])


def ellipsoid_box(mean: np.ndarray, cov: np.ndarray, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """Tightest axis-aligned box around E(mean, rho Σ): mean ± sqrt(rho diag Σ)."""
    half = np.sqrt(rho * np.clip(np.diag(cov), 0.0, None))
    return mean - half, mean + half


def interval_bounds(net: ReluNet, x_low: np.ndarray, x_high: np.ndarray,
                    first: tuple[np.ndarray, np.ndarray] | None = None
                    ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Interval arithmetic on a box [x_low, x_high] of x0 = [s; a].

    `first` may replace the first layer's bounds by tighter valid ones.
    Returns [(l_k, u_k)] for the pre-activations y_1..y_L.
    """
    lo, hi = np.asarray(x_low, float), np.asarray(x_high, float)
    out = []
    for k, (w, b) in enumerate(zip(net.weights[:-1], net.biases[:-1])):
        if k == 0 and first is not None:
            yl, yu = first
        else:
            c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
            yc, yr = w @ c + b, np.abs(w) @ r
            yl, yu = yc - yr, yc + yr
        out.append((yl, yu))
        lo, hi = np.maximum(yl, 0.0), np.maximum(yu, 0.0)
    return out


def preactivation_bounds(net: ReluNet, state_mean: np.ndarray, state_cov: np.ndarray,
                         rho: float, a_low: np.ndarray, a_high: np.ndarray
                         ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Bounds for s ∈ E(mean, rho Σ), a ∈ [a_low, a_high].

    Layer 1 uses the ellipsoid's exact support function (wᵀμ ± sqrt(rho wᵀΣw))
    instead of its bounding box; deeper layers use interval arithmetic.
    """
    n = net.n_state
    s_lo, s_hi = ellipsoid_box(state_mean, state_cov, rho)
    w0, b0 = net.weights[0], net.biases[0]
    ws, wa = w0[:, :n], w0[:, n:]
    a_c, a_r = 0.5 * (a_low + a_high), 0.5 * (a_high - a_low)
    centre = ws @ state_mean + wa @ a_c + b0
    radius = np.sqrt(rho * np.einsum("ij,jk,ik->i", ws, state_cov, ws).clip(0.0)) + np.abs(wa) @ a_r
    first = (centre - radius, centre + radius)
    x_lo = np.concatenate([s_lo, np.asarray(a_low, float)])
    x_hi = np.concatenate([s_hi, np.asarray(a_high, float)])
    return interval_bounds(net, x_lo, x_hi, first=first)


def output_bounds(net: ReluNet, bounds: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Interval image of the affine output layer, given the last pre-activation bounds."""
    lo, hi = np.maximum(bounds[-1][0], 0.0), np.maximum(bounds[-1][1], 0.0)
    w, b = net.weights[-1], net.biases[-1]
    c, r = w @ (0.5 * (lo + hi)) + b, np.abs(w) @ (0.5 * (hi - lo))
    return c - r, c + r


def residual_scale(net: ReluNet, bounds, target: np.ndarray) -> float:
    """Typical size of r = target − μ_NN over the input sets: used only to scale programs."""
    lo, hi = output_bounds(net, bounds)
    s = np.linalg.norm(0.5 * (lo + hi) - target) + np.linalg.norm(0.5 * (hi - lo))
    return float(max(s, 1e-12))


def symbolic_bounds(net: ReluNet, x_low: np.ndarray, x_high: np.ndarray
                    ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Pre-activation bounds on a box of x0 = [s; a] by linear bounds in the input
    (symbolic intervals, as in DeepPoly without back-substitution), intersected with
    interval arithmetic. Each neuron keeps a lower and an upper affine function of x0;
    an unstable ReLU is bounded above by its triangle's upper edge and below by λy
    (λ ∈ {0, 1}). Sound like `interval_bounds`, and much tighter on deep (unrolled) nets,
    where interval arithmetic loses every input correlation at every layer.
    """
    lo, hi = np.asarray(x_low, float), np.asarray(x_high, float)
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
    # only the inputs that vary carry a column (an observed state has none): the same bounds
    # bit for bit (zero columns add exact zeros), a fraction of the work
    R = np.diag(r)[:, r > 0] if np.any(r > 0) else np.zeros((len(r), 1))
    return _symbolic(net, c, R, 0, lo, hi)


def psd_sqrt(S: np.ndarray) -> np.ndarray:
    """The symmetric square root of a positive semidefinite S."""
    w, V = np.linalg.eigh(0.5 * (S + S.T))
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def symbolic_bounds_ellipsoid(net: ReluNet, state_mean: np.ndarray, state_cov: np.ndarray,
                              rho: float, a_low: np.ndarray, a_high: np.ndarray
                              ) -> list[tuple[np.ndarray, np.ndarray]]:
    """`symbolic_bounds` for s ∈ E(mean, rho Σ), a ∈ [a_low, a_high]: the state enters as
    s = mean + F t with ‖t‖ ≤ 1 (F Fᵀ = rho Σ), so an affine form's range over the state
    is its coefficients' 2-norm (the support function), not their 1-norm over a box."""
    mean = np.asarray(state_mean, float).reshape(-1)
    w, V = np.linalg.eigh(0.5 * (state_cov + np.transpose(state_cov)))
    F = V * np.sqrt(rho * np.clip(w, 0.0, None))
    a_lo, a_hi = np.asarray(a_low, float).reshape(-1), np.asarray(a_high, float).reshape(-1)
    n, m = mean.size, a_lo.size
    R = np.zeros((n + m, n + m))
    R[:n, :n], R[n:, n:] = F, np.diag(0.5 * (a_hi - a_lo))
    half = np.sqrt(np.sum(F ** 2, axis=1))            # the ellipsoid's bounding box
    return _symbolic(net, np.r_[mean, 0.5 * (a_lo + a_hi)], R, n,
                     np.r_[mean - half, a_lo], np.r_[mean + half, a_hi])


def _symbolic(net: ReluNet, c: np.ndarray, R: np.ndarray, n_ball: int, lo: np.ndarray, hi: np.ndarray):
    """The recursion of `symbolic_bounds` for x0 = c + R t, t's first ``n_ball`` entries in
    the unit ball and the rest in [−1, 1]; [lo, hi] bounds x0 for the interval part."""
    def spread(A):   # max over t of A t
        box = np.abs(A[:, n_ball:]).sum(1)
        return np.linalg.norm(A[:, :n_ball], axis=1) + box if n_ball else box

    Al = Au = R                     # post-activation bounds: A t + b
    bl = bu = c
    plo, phi = lo, hi               # concrete post-activation bounds (interval arithmetic)
    out = []
    for w, b in zip(net.weights[:-1], net.biases[:-1]):
        wp, wn = np.maximum(w, 0.0), np.minimum(w, 0.0)
        yAl, ybl = wp @ Al + wn @ Au, wp @ bl + wn @ bu + b
        yAu, ybu = wp @ Au + wn @ Al, wp @ bu + wn @ bl + b
        ic, ir = w @ (0.5 * (plo + phi)) + b, np.abs(w) @ (0.5 * (phi - plo))
        yl = np.maximum(ybl - spread(yAl), ic - ir)
        yu = np.minimum(ybu + spread(yAu), ic + ir)
        out.append((yl, yu))
        unstable = (yl < 0) & (yu > 0)
        s = np.where(unstable, yu / np.where(unstable, yu - yl, 1.0), (yl >= 0).astype(float))
        lam = np.where(unstable, (yu > -yl).astype(float), (yl >= 0).astype(float))
        Au, bu = s[:, None] * yAu, s * ybu - np.where(unstable, s * yl, 0.0)
        Al, bl = lam[:, None] * yAl, lam * ybl
        plo, phi = np.maximum(yl, 0.0), np.maximum(yu, 0.0)
    return out


def ellipsoid_bounds(net: ReluNet, state_mean: np.ndarray, state_cov: np.ndarray, rho: float,
                     action: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The tighter of `preactivation_bounds` and `symbolic_bounds_ellipsoid`, neuron by
    neuron, for s ∈ E(mean, rho Σ) and one fixed action (the certificate's input set)."""
    return [(np.maximum(l1, l2), np.minimum(u1, u2)) for (l1, u1), (l2, u2) in
            zip(preactivation_bounds(net, state_mean, state_cov, rho, action, action),
                symbolic_bounds_ellipsoid(net, state_mean, state_cov, rho, action, action))]
