"""The paper's convex adapter (Theorem 1), implemented as written.

    maximise log det Ω  over Ω ≻ 0, τ₁, τ₂ ≥ 0, U ≻ 0, V, M_φ multipliers
    s.t. −τ₁M_s − E₂ᵀ[[−U, V], [Vᵀ, τ₂]]E₂ − M_φ + M_out ⪰ 0,
         Uℓ ≤ V ≤ Uu,  tr(U)·δ ≤ τ₂;          action a^c = U⁻¹V.

Measured property (docs/design.md §3), expected and tested, not "fixed": dropping
−VᵀU⁻¹V (Appendix C) turns the action constraint into −aᵀUa + 2aᵀV + τ₂ ≥ 0,
which holds at a = 0 for every feasible point. The certified action set always
contains a = 0 and a^c collapses towards 0.

Implementation notes (equivalent reformulations, not changes):
* M_out = −CᵀΩC + eeᵀ is written linearly in Ω (quadratic.OutputForm) and Ω
  is scaled by the residual scale; U ⪰ 0 stands for U ≻ 0 (a singular U is
  reported as a failure).
* Stable neurons are eliminated exactly (quadratic.Lift), one compiled program
  per stability pattern; M_φ is the bound-tightened DeepSDP constraint.
"""
from __future__ import annotations

import cvxpy as cp
import numpy as np

from .bounds import COV_EPS_LADDER, preactivation_bounds, residual_scale
from .lemma2 import CERT_FAMILIES
from .network import ReluNet
from .quadratic import Lift, OutputForm, ReluQC, stability, state_qc, state_scale, sym_embed, unstable_bounds
from .solve import Compiled, ProgramCache, SdpResult, finite, guarded, over_cov_ladder, variable


class _Theorem1Program:
    def __init__(self, net: ReluNet, pattern, scale, delta, families, convex_concave: bool,
                 flat_reg: float):
        lift = self.lift = Lift(net, pattern, with_state=True, with_action=True, state_scale=scale)
        self.relu = ReluQC(lift, families)
        self.out = OutputForm(lift)
        n, m, k = net.n_state, net.n_action, net.n_out
        self.Qs = cp.Parameter((n + 1, n + 1), name="Qs")
        self.tau1, cons = variable(nonneg=True, name="tau1")
        self.tau2, c2 = variable(nonneg=True, name="tau2")
        self.U, c3 = variable((m, m), psd=True, name="U")
        self.V, _ = variable(m, name="V")
        self.omega_t, _ = variable((k, k), symmetric=True, name="Omega_scaled")
        self.mults = self.relu.multipliers()
        cons += c2 + c3 + self.relu.sign_constraints(self.mults)
        Vc = cp.reshape(self.V, (m, 1), order="C")
        act = cp.bmat([[-self.U, Vc], [Vc.T, cp.reshape(self.tau2, (1, 1), order="C")]])
        ee = np.outer(lift.e, lift.e)
        G = (-sym_embed(self.tau1 * self.Qs, lift.E_s) - sym_embed(act, lift.E_a)
             - self.relu.matrix(self.mults) + ee)
        if convex_concave:
            # VᵀU⁻¹V ≥ 2μᵀV − μᵀUμ: restoring the dropped term by its linearisation at μ
            # keeps the condition sufficient (convex_concave_iterations).
            self.mu = cp.Parameter(m, name="mu_k")
            self.mumu = cp.Parameter((m, m), name="mu_k_outer")
            self.mu.value, self.mumu.value = np.zeros(m), np.zeros((m, m))
            G = G + (2 * self.mu @ self.V - cp.trace(self.mumu @ self.U)) * ee
        # the step's action box as parameters (adapters.base.step_box): U ℓ is DPP (U a variable)
        self.low, self.high = cp.Parameter(m, name="box_low"), cp.Parameter(m, name="box_high")
        cons += [self.out.lmi(G, self.omega_t), self.U @ self.low <= self.V, self.V <= self.U @ self.high,
                cp.trace(self.U) * delta <= self.tau2]
        obj = cp.log_det(self.omega_t) - flat_reg * cp.trace(self.omega_t) if flat_reg else cp.log_det(self.omega_t)
        self.problem = cp.Problem(cp.Maximize(obj), cons)
        self.compiled = Compiled(self.problem)


class PaperSDP:
    """Theorem 1 per network and action box; compiled once per stability pattern.

    delta: the paper's small lower bound on the action set's size (tr(U)δ ≤ τ₂).
    solver_opts go to Clarabel. flat_reg > 0 subtracts flat_reg·tr(Ω̃) from the
    objective (as ReachCertifier does) to keep flat reach sets bounded; the
    default 0 is the program as written, which is then unbounded (ok=False).
    """

    def __init__(self, net: ReluNet, low, high, delta: float = 1e-4,
                 solver_opts: dict | None = None, families: tuple[str, ...] = CERT_FAMILIES,
                 convex_concave: bool = False, flat_reg: float = 0.0, max_programs: int = 256):
        self.net, self.solver_opts = net, solver_opts
        self.low = np.atleast_1d(np.asarray(low, float))
        self.high = np.atleast_1d(np.asarray(high, float))
        self.programs = ProgramCache(
            lambda pat, sc: _Theorem1Program(net, pat, sc, delta, families, convex_concave, flat_reg),
            max_programs)
        self.last = None

    @property
    def problem(self) -> cp.Problem | None:
        return self.last.problem if self.last is not None else None

    def solve(self, state_mean, state_cov, rho, target, linearise_at=None, box=None) -> SdpResult:
        """a^c = U⁻¹V and the certified Ω; never raises (ok=False with a reason).

        linearise_at: μ_k of the convex–concave experiment (needs convex_concave=True).
        box: (low, high) of this step's action box (None: the program's own).
        """
        low, high = (self.low, self.high) if box is None else (np.atleast_1d(np.asarray(b, float)) for b in box)
        return guarded(
            lambda: self._solve(np.asarray(state_mean, float).reshape(-1),
                                np.atleast_2d(np.asarray(state_cov, float)), float(rho),
                                np.asarray(target, float).reshape(-1), linearise_at, low, high),
            lambda why: SdpResult(None, None, "exception", False, 0.0, float("nan"), why))

    def _solve(self, mean, cov, rho, target, mu, low, high) -> SdpResult:
        if not (finite(mean, cov, target, low, high) and np.isfinite(rho) and rho > 0):
            return SdpResult(None, None, "bad_input", False, 0.0, float("nan"), "non-finite input")
        return over_cov_ladder(lambda c: self._attempt(mean, c, rho, target, mu, low, high), cov,
                               COV_EPS_LADDER)

    def _attempt(self, mean, cov, rho, target, mu, low, high) -> SdpResult:
        bounds = preactivation_bounds(self.net, mean, cov, rho, low, high)
        pattern = stability(bounds)
        sbin, sc = state_scale(cov, rho)
        prog = self.last = self.programs.get(pattern, sbin, sc)
        c, d0 = prog.lift.offsets(mean)
        prog.relu.update(c, *unstable_bounds(bounds, pattern))
        prog.Qs.value = state_qc(np.zeros_like(mean), cov / sc ** 2, rho, eps=0.0)
        prog.low.value, prog.high.value = low, high
        prog.out.update(d0 - target, residual_scale(self.net, bounds, target))
        if mu is not None:
            mu = np.atleast_1d(np.asarray(mu, float))
            prog.mu.value, prog.mumu.value = mu, np.outer(mu, mu)
        out = prog.compiled.run(self.solver_opts)
        fail = lambda why: SdpResult(None, None, out.status, False, 0.0, out.solver_ms, why)
        if not out.ok:
            return fail(out.reason)
        U, V, om_t = prog.U.value, prog.V.value, prog.omega_t.value
        tau2 = float(prog.tau2.value)
        if not finite(U, V, om_t, tau2):
            return fail("non-finite solution")
        U = 0.5 * (U + U.T)
        if np.linalg.eigvalsh(U)[0] <= 1e-12 * max(1.0, np.abs(U).max()):
            return fail("U singular: a^c = U⁻¹V undefined")
        action = np.linalg.solve(U, V)
        if not finite(action):
            return fail("non-finite action")
        omega = prog.out.omega(0.5 * (om_t + om_t.T))
        extra = {"U": U, "V": V, "tau1": float(prog.tau1.value), "tau2": tau2,
                 # the relaxed action set is {a : −aᵀUa + 2aᵀV + τ₂ ≥ 0}; at a = 0 it reads τ₂ ≥ 0
                 "zero_action_margin": tau2,
                 # Uℓ ≤ V ≤ Uu bounds U⁻¹V to the box only for diagonal U (always for m = 1)
                 "in_box": bool(np.all(action >= low - 1e-9) and np.all(action <= high + 1e-9)),
                 "log_det_omega": float(np.linalg.slogdet(omega)[1])}
        return SdpResult(action, omega, out.status, True, 0.0, out.solver_ms, "", extra)


def convex_concave_iterations(net: ReluNet, low, high, delta, state_mean, state_cov, rho,
                              target, k: int = 5, solver_opts: dict | None = None,
                              flat_reg: float = 1e-4) -> list[SdpResult]:
    """Experiment for the report: restore −VᵀU⁻¹V by convex–concave iterations.

    Iteration 0 is Theorem 1 itself (μ₀ = 0); iteration j+1 linearises
    VᵀU⁻¹V ≥ 2μ_jᵀV − μ_jᵀUμ_j at μ_j = a^c_j. The old centre stays inside each
    new action set, so the action can only drift; docs/design.md §3 measured < 0.01 per step.
    flat_reg keeps the linearised programs bounded (they get unbounded more often).
    """
    sdp = PaperSDP(net, low, high, delta, solver_opts=solver_opts, convex_concave=True,
                   flat_reg=flat_reg)
    results, mu = [], np.zeros(net.n_action)
    for _ in range(k + 1):
        res = sdp.solve(state_mean, state_cov, rho, target, linearise_at=mu)
        results.append(res)
        if not res.ok:
            break
        mu = res.action
    return results
