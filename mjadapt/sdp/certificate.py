"""Certified residual reach set for a given action (Lemma 2, action fixed).

For s ∈ E(μ_s, ρΣ) and the action a the caller chose, find the largest-log-det
Ω with r = target − μ_NN(s, a) ∈ {r : (r − c)ᵀΩ(r − c) ≤ 1}. The action is
folded into the first-layer bias (a zero-size action set, exact), so Lemma 2
reads τ₁M_s + M_φ − M_out ⪯ 0. This is the ellipsoid the recordings show, for
any method.

Centre. ``centre="nominal"`` (default) fixes c = target − μ_NN(μ_s, a), the
residual of the state set's centre; ``"origin"`` is the paper's c = 0. Any fixed
c is sound (Lemma 2 with target − c), and the residual spread is far smaller
than its offset from 0, so the nominal centre is much tighter (measured in
/work/notes/certs.md): with c = 0 the ellipsoid must contain the origin's
direction of offset on both sides.

Conditioning. The only non-certifying term of the objective is a small trace
regulariser (it keeps log det bounded for flat reach sets). It is measured in
whitened output units: tr(Ω S) with S = ρ J Σ Jᵀ the image of the state set
under the net's Jacobian J at (μ_s, a), so it costs the same relative volume
on every task, whatever the physical scale of the state (no cap on any
semi-axis in physical units).
"""
from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from .bounds import COV_EPS_LADDER, preactivation_bounds, regularised_cov, residual_scale
from .network import ReluNet
from .quadratic import Lift, OutputForm, ReluQC, stability, state_qc, state_scale, sym_embed, unstable_bounds
from .solve import Compiled, ProgramCache, finite, guarded, over_cov_ladder, variable

# Smallest family set that matched the full set's log det on random nets (see ReluQC).
CERT_FAMILIES = ("lambda", "xcut", "dtri")
FLAT_FLOOR = 1e-3  # relative eigenvalue floor of the whitening shape (see linearised_image)


@dataclass
class CertResult:
    omega: np.ndarray | None  # residual set {r : rᵀ Ω r ≤ 1}
    status: str
    ok: bool
    solve_ms: float  # whole call: bounds, parameter updates, cvxpy, solver
    solver_ms: float  # Clarabel's own time
    reason: str = ""
    inflation: float = 0.0  # η ≥ 0 of the a-posteriori repair Ω ← Ω/(1+η) (see _LemmaProgram.violation)
    cov_eps: float = 0.0  # regularisation of Σ that succeeded (bounds.COV_EPS_LADDER)
    centre: np.ndarray | None = None  # c of {r : (r − c)ᵀΩ(r − c) ≤ 1}; None means 0


class _LemmaProgram:
    """Lemma 2 for one stability pattern (action folded into the offsets)."""

    def __init__(self, net: ReluNet, pattern: np.ndarray, scale: float, families, flat_reg: float):
        lift = self.lift = Lift(net, pattern, with_state=True, with_action=False, state_scale=scale)
        self.relu = ReluQC(lift, families)
        self.out = OutputForm(lift)
        n, k = net.n_state, net.n_out
        self.Qs = cp.Parameter((n + 1, n + 1), name="Qs")
        self.tau1, cons = variable(nonneg=True, name="tau1")
        self.omega_t, _ = variable((k, k), symmetric=True, name="Omega_scaled")
        self.mults = self.relu.multipliers()
        cons += self.relu.sign_constraints(self.mults)
        G = (np.outer(lift.e, lift.e) - sym_embed(self.tau1 * self.Qs, lift.E_s)
             - self.relu.matrix(self.mults))
        # regulariser in whitened units: tr(Ω̃ S̃) = tr(Ω S), S the linearised image shape
        self.shape_t = cp.Parameter((k, k), PSD=True, name="shape_scaled")
        obj = cp.log_det(self.omega_t) - flat_reg * cp.trace(self.omega_t @ self.shape_t)
        self.problem = cp.Problem(cp.Maximize(obj), [self.out.lmi(G, self.omega_t)] + cons)
        self.compiled = Compiled(self.problem)

    def violation(self, rho: float, cov: np.ndarray, hi: np.ndarray, d: np.ndarray) -> float:
        """A-posteriori check of the solver's point, made rigorous.

        With multipliers clipped to their cones the LMI matrix M (recomputed in
        numpy) satisfies zᵀMz ≥ λ_min‖z‖², so rᵀΩr ≤ 1 + η with
        η = max(0, −λ_min)·max‖z‖² over the state ellipsoid and the boxes
        x ∈ [0, u]. Ω/(1 + η) is then a valid certificate.
        """
        lift = self.lift
        tau = max(float(self.tau1.value), 0.0)
        M = (np.outer(lift.e, lift.e) - tau * sym_embed(self.Qs.value, lift.E_s)
             - self.relu.matrix_value(self.mults)
             - self.out.form_value(self.out.omega(self.omega_t.value), d))
        lam = np.linalg.eigvalsh(0.5 * (M + M.T))[0]
        z2 = 1.0 + rho * np.trace(cov) / lift.state_scale ** 2 + float(np.sum(hi ** 2))
        return max(0.0, -lam) * z2


class ReachCertifier:
    """Lemma 2 per network; programs are compiled once per stability pattern.

    The objective is log det Ω̃ − flat_reg·tr(Ω S) (Ω̃ = σ²Ω, σ the largest
    semi-axis of the linearised image S): the small trace term keeps the program
    bounded when the reach set is flat (e.g. every neuron stable and fewer active
    paths than outputs), where log det is unbounded; any feasible point is a
    valid certificate, so this is sound. centre: "nominal" or "origin" (module doc).
    solver_opts: passed to Clarabel (e.g. {"max_iter": 1} to force a failure).
    """

    CENTRES = ("nominal", "origin")

    def __init__(self, net: ReluNet, solver_opts: dict | None = None,
                 flat_reg: float = 1e-4, families: tuple[str, ...] = CERT_FAMILIES,
                 max_programs: int = 256, centre: str = "nominal"):
        if centre not in self.CENTRES:
            raise ValueError(f"centre {centre!r}: must be one of {', '.join(self.CENTRES)}")
        self.net, self.solver_opts, self.centre = net, solver_opts, centre
        self.programs = ProgramCache(lambda pat, sc: _LemmaProgram(net, pat, sc, families, flat_reg),
                                     max_programs)
        self.last = None  # program of the latest call (for inspection/tests)

    @property
    def problem(self) -> cp.Problem | None:
        return self.last.problem if self.last is not None else None

    def certify(self, state_mean, state_cov, rho, action, target) -> CertResult:
        """Never raises: failures come back as ok=False with a reason."""
        return guarded(
            lambda: self._certify(np.asarray(state_mean, float).reshape(-1),
                                  np.atleast_2d(np.asarray(state_cov, float)), float(rho),
                                  np.atleast_1d(np.asarray(action, float)).reshape(-1),
                                  np.asarray(target, float).reshape(-1)),
            lambda why: CertResult(None, "exception", False, 0.0, float("nan"), why))

    def _certify(self, mean, cov, rho, action, target) -> CertResult:
        if not (finite(mean, cov, action, target) and np.isfinite(rho) and rho > 0):
            return CertResult(None, "bad_input", False, 0.0, float("nan"), "non-finite input")
        return over_cov_ladder(lambda c: self._attempt(mean, c, rho, action, target),
                               cov, COV_EPS_LADDER)

    def _attempt(self, mean, cov, rho, action, target) -> CertResult:
        bounds = preactivation_bounds(self.net, mean, cov, rho, action, action)
        pattern = stability(bounds)
        sbin, sc = state_scale(cov, rho)
        prog = self.last = self.programs.get(pattern, sbin, sc)
        c, d0 = prog.lift.offsets(mean, action)
        lo, hi = unstable_bounds(bounds, pattern)
        prog.relu.update(c, lo, hi)
        prog.Qs.value = state_qc(np.zeros_like(mean), cov / sc ** 2, rho, eps=0.0)
        centre = np.zeros_like(target)
        if self.centre == "nominal":  # certify r − c, c = target − μ_NN(μ_s, a)
            centre = target - self.net.forward(mean[None], action[None])[0]
        aim = target - centre
        shape = linearised_image(self.net, mean, cov, rho, action)
        scale = (float(np.sqrt(np.linalg.eigvalsh(shape)[-1])) if self.centre == "nominal"
                 else residual_scale(self.net, bounds, aim))
        prog.out.update(d0 - aim, scale)
        prog.shape_t.value = shape / scale ** 2
        out = prog.compiled.run(self.solver_opts)
        if not out.ok:
            return CertResult(None, out.status, False, 0.0, out.solver_ms, out.reason)
        om_t = prog.omega_t.value
        if not finite(om_t):
            return CertResult(None, out.status, False, 0.0, out.solver_ms, "non-finite Omega")
        om_t = 0.5 * (om_t + om_t.T)
        eig = np.linalg.eigvalsh(om_t)
        if eig[0] <= 0:
            return CertResult(None, out.status, False, 0.0, out.solver_ms,
                              f"Omega not positive definite (min eig {eig[0]:.3g})")
        eta = prog.violation(rho, cov, hi, d0 - aim)
        if not np.isfinite(eta) or eta > 1e-3:
            return CertResult(None, out.status, False, 0.0, out.solver_ms,
                              f"certificate LMI violated (eta={eta:.3g})")
        return CertResult(prog.out.omega(om_t) / (1.0 + eta), out.status, True, 0.0,
                          out.solver_ms, "", eta, centre=centre)


def jacobian(net: ReluNet, state: np.ndarray, action: np.ndarray) -> np.ndarray:
    """∂μ_NN/∂s at (state, action): the product of the active linear pieces there."""
    ys = net.preactivations(state[None], action[None])
    J = net.weights[0][:, :net.n_state]
    for w, y in zip(net.weights[1:], ys):
        J = w @ ((y[0] > 0)[:, None] * J)
    return J


def linearised_image(net: ReluNet, mean, cov, rho, action) -> np.ndarray:
    """S = ρ J Σ Jᵀ + FLAT_FLOOR·λ_max(S)·I: the shape of the reach set to first order.

    Only used to measure the regulariser in O(1) units. The floor bounds the
    program where the image is flat (rank J < outputs): there the certificate's
    semi-axes stop at ~sqrt(flat_reg·FLAT_FLOOR) of the largest one (scale-free).
    """
    J = jacobian(net, np.asarray(mean, float), np.atleast_1d(np.asarray(action, float)))
    S = rho * J @ regularised_cov(cov) @ J.T
    S = 0.5 * (S + S.T)
    k = S.shape[0]
    floor = FLAT_FLOOR * max(float(np.linalg.eigvalsh(S)[-1]), 1e-300)
    return S + floor * np.eye(k)


def sample_ellipsoid(mean, cov, rho, n_samples, rng: np.random.Generator) -> np.ndarray:
    """Uniform samples in E(mean, rho Σ) (Σ regularised as in the programs)."""
    mean = np.asarray(mean, float).reshape(-1)
    n = mean.size
    chol = np.linalg.cholesky(regularised_cov(cov))
    g = rng.normal(size=(n_samples, n))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    u = g * rng.uniform(size=(n_samples, 1)) ** (1.0 / n)
    return mean + np.sqrt(rho) * u @ chol.T


def sample_surface(mean, cov, rho, n_samples, rng: np.random.Generator) -> np.ndarray:
    """Uniform directions on the boundary of E(mean, rho Σ): where residuals are extreme."""
    mean = np.asarray(mean, float).reshape(-1)
    chol = np.linalg.cholesky(regularised_cov(cov))
    g = rng.normal(size=(n_samples, mean.size))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    return mean + np.sqrt(rho) * g @ chol.T


def ellipsoid_form(r: np.ndarray, omega: np.ndarray, centre=None) -> np.ndarray:
    """(r − c)ᵀΩ(r − c) per row of r."""
    d = np.atleast_2d(r) - (0.0 if centre is None else np.asarray(centre, float))
    return np.einsum("bi,ij,bj->b", d, omega, d)


def coverage(net: ReluNet, state_mean, state_cov, rho, action, target, omega,
             n_samples: int = 2000, rng: np.random.Generator | None = None,
             tol: float = 1e-6, centre=None) -> float:
    """Fraction of sampled residuals with (r − c)ᵀΩ(r − c) ≤ 1 + tol; 1.0 for a correct certificate."""
    if omega is None:
        return float("nan")
    rng = rng if rng is not None else np.random.default_rng(0)
    s = sample_ellipsoid(state_mean, state_cov, rho, n_samples, rng)
    a = np.broadcast_to(np.atleast_1d(np.asarray(action, float)), (n_samples, net.n_action))
    r = np.asarray(target, float).reshape(-1) - net.forward(s, a)
    return float(np.mean(ellipsoid_form(r, omega, centre) <= 1.0 + tol))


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
