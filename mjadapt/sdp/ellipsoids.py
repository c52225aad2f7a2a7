"""Ellipsoids E(mean, ρΣ) = {s : (s − mean)ᵀ(ρΣ)⁻¹(s − mean) ≤ 1} and residual sets
{r : (r − c)ᵀΩ(r − c) ≤ 1}: samplers, the quadratic form, the minimum-volume enclosing
ellipsoid and the volume ratio a certificate's tightness is measured by.

Scenario-free and net-free: the certificate (certificate.py) and the episode's truth
checks (mjadapt.episode) both measure with these.
"""
from __future__ import annotations

import numpy as np


def cov_factor(cov) -> np.ndarray:
    """F with F Fᵀ = Σ exactly (eigenvalues below 0 from rounding clipped): the samplers
    draw from the set itself, not from a regularised, larger one."""
    w, V = np.linalg.eigh(0.5 * (np.atleast_2d(cov) + np.atleast_2d(cov).T))
    return V * np.sqrt(np.clip(w, 0.0, None))


def sample_ellipsoid(mean, cov, rho, n_samples, rng: np.random.Generator) -> np.ndarray:
    """Uniform samples in E(mean, rho Σ)."""
    mean = np.asarray(mean, float).reshape(-1)
    n = mean.size
    g = rng.normal(size=(n_samples, n))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    u = g * rng.uniform(size=(n_samples, 1)) ** (1.0 / n)
    return mean + np.sqrt(rho) * u @ cov_factor(cov).T


def sample_surface(mean, cov, rho, n_samples, rng: np.random.Generator) -> np.ndarray:
    """Uniform directions on the boundary of E(mean, rho Σ): where residuals are extreme."""
    mean = np.asarray(mean, float).reshape(-1)
    g = rng.normal(size=(n_samples, mean.size))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    return mean + np.sqrt(rho) * g @ cov_factor(cov).T


def minkowski_outer(Q1: np.ndarray, Q2: np.ndarray) -> np.ndarray:
    """Shape of the minimum-trace outer ellipsoid of E(c1, Q1) + E(c2, Q2) (Minkowski sum;
    centre c1 + c2): (1 + 1/β)Q1 + (1 + β)Q2 with β = √(tr Q1 / tr Q2). Every such β gives an
    outer ellipsoid (x = x1 + x2 and the convexity of the quadratic form); this one has the
    least trace. Q2 = 0 gives Q1."""
    Q1, Q2 = np.asarray(Q1, float), np.asarray(Q2, float)
    t2 = np.trace(Q2)
    if not t2 > 0:
        return Q1.copy()
    beta = np.sqrt(max(np.trace(Q1), 1e-300) / t2)
    return (1.0 + 1.0 / beta) * Q1 + (1.0 + beta) * Q2


def ellipsoid_form(r: np.ndarray, omega: np.ndarray, centre=None) -> np.ndarray:
    """(r − c)ᵀΩ(r − c) per row of r."""
    d = np.atleast_2d(r) - (0.0 if centre is None else np.asarray(centre, float))
    return np.einsum("bi,ij,bj->b", d, omega, d)



def min_volume_ellipsoid(points: np.ndarray, tol: float = 1e-3, max_iter: int = 5000
                         ) -> tuple[np.ndarray, np.ndarray] | None:
    """Minimum-volume enclosing ellipsoid {x : (x − c)ᵀA(x − c) ≤ 1} (Khachiyan's algorithm).

    The points are whitened by their own covariance first (fast, scale-free
    convergence); the result is shrunk-to-fit so it contains every point exactly,
    and is within a factor (1 + tol)^(d/2) of the optimal volume. None when the
    points do not span their space (zero volume).
    """
    P = np.asarray(points, float)
    N, d = P.shape
    if N <= d:
        return None
    mu = P.mean(0)
    w, V = np.linalg.eigh(np.cov(P, rowvar=False).reshape(d, d))
    if w[0] <= 1e-12 * max(w[-1], 1e-300):
        return None
    T = V / np.sqrt(w)                      # whitening: y = (x − mu) T
    Y = (P - mu) @ T
    Q = np.hstack([Y, np.ones((N, 1))])
    u = np.full(N, 1.0 / N)
    for _ in range(max_iter):
        X = Q.T @ (u[:, None] * Q)
        M = np.einsum("ij,jk,ik->i", Q, np.linalg.inv(X), Q)
        j = int(np.argmax(M))
        step = (M[j] - d - 1.0) / ((d + 1.0) * (M[j] - 1.0))
        if step < tol:
            break
        u *= 1.0 - step
        u[j] += step
    c = u @ Y
    A = np.linalg.inv((Y.T * u) @ Y - np.outer(c, c)) / d
    A /= max(ellipsoid_form(Y, A, c).max(), 1e-300)   # contain every point exactly
    # back to x: y − c = (x − x_c) T with x_c = mu + c T⁻¹
    centre = mu + np.linalg.solve(T.T, c)
    return centre, T @ A @ T.T


def volume_ratio(omega: np.ndarray, points: np.ndarray) -> float | None:
    """vol{rᵀΩr ≤ 1 (any centre)} / vol(MVEE of the points): 1 is perfectly tight."""
    fit = min_volume_ellipsoid(points)
    if fit is None or omega is None:
        return None
    _, A = fit
    return float(np.exp(0.5 * (np.linalg.slogdet(A)[1] - np.linalg.slogdet(omega)[1])))
