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
from .direct import ConeProgram, SolverCache, reusable_settings, settings, sym_basis, sym_value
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


class _DirectTheorem1:
    """The program of `_Theorem1Program` for one step, assembled straight into Clarabel
    (sdp.direct): the same variables, constraints and objective, no cvxpy.

    Variables: τ₁, τ₂, U (its entries), V, Ω̃ (its entries), one multiplier per unstable neuron
    and ReLU family; the LMI is M₀ + Σ x_j M_j ⪰ 0 with the M_j written out below (direct
    form below OutputForm.SCHUR_FROM unstable neurons, its Schur complement from there on).
    """

    def __init__(self, lift: Lift, families, delta, flat_reg: float):
        self.lift, self.relu = lift, ReluQC(lift, families, parameters=False)
        self.delta, self.flat_reg = delta, flat_reg
        # the step-independent blocks, built once per layout (each step only re-weights them)
        m, E_a = lift.net.n_action, lift.E_a
        self.ee = np.outer(lift.e, lift.e)
        BU = sym_basis(m)
        pad = np.zeros((len(BU), m + 1, m + 1))
        pad[:, :m, :m] = BU
        self.U_terms = np.einsum("ai,pab,bj->pij", E_a, pad, E_a)       # −E_aᵀ[[−U, ·], ·]E_a: +U
        Vm = np.zeros((m, m + 1, m + 1))
        Vm[np.arange(m), np.arange(m), m] = Vm[np.arange(m), m, np.arange(m)] = 1.0
        self.V_terms = -np.einsum("ai,pab,bj->pij", E_a, Vm, E_a)

    def build(self, Qs, coef, d, frame, low, high, mu=None) -> tuple[ConeProgram, dict]:
        """frame: B⁻¹ (k×k) of the output's frame r = B r̃, Ω = B⁻ᵀΩ̃B⁻¹ (σ⁻¹I: the residual scale);
        low, high: the step's action box."""
        lift, m, k = self.lift, self.lift.net.n_action, self.lift.net.n_out
        N = lift.N
        prog = ConeProgram()
        v = {"tau1": prog.var(1), "tau2": prog.var(1), "U": prog.var(m * (m + 1) // 2), "V": prog.var(m),
             "om": prog.var(k * (k + 1) // 2)}
        forms = self.relu.forms(coef) if self.relu.families else []
        mults = [(f, prog.var(lift.H), M) for f, M in forms]
        ee, BU, U_terms, V_terms = self.ee, sym_basis(m), self.U_terms, self.V_terms
        if mu is not None:   # convex–concave: + (2μᵀV − tr(μμᵀU)) eeᵀ
            V_terms = V_terms + 2 * mu[:, None, None] * ee
            U_terms = U_terms - np.einsum("ab,pab->p", np.outer(mu, mu), BU)[:, None, None] * ee
        G_terms = [(v["tau1"], -sym_embed(Qs, lift.E_s)[None]), (v["tau2"], -ee[None]),
                   (v["U"], U_terms), (v["V"], V_terms)] + [(c, -M) for _, c, M in mults]
        C = lift.C0.copy()
        C[:, lift.last] += d
        C = frame @ C
        Bom = sym_basis(k)
        if lift.H < OutputForm.SCHUR_FROM:   # G − CᵀΩ̃C/σ² ⪰ 0
            prog.lmi(G_terms + [(v["om"], -np.einsum("ai,pab,bj->pij", C, Bom, C))], ee)
        else:                                # [[G, CᵀΩ̃/σ], [Ω̃C/σ, Ω̃]] ⪰ 0
            big = lambda M: np.pad(M, ((0, 0), (0, k), (0, k)))
            Om = np.zeros((len(Bom), N + k, N + k))
            Om[:, :N, N:] = np.einsum("ai,pab->pib", C, Bom)
            Om[:, N:, :N] = Om[:, :N, N:].transpose(0, 2, 1)
            Om[:, N:, N:] = Bom
            prog.lmi([(c, big(M)) for c, M in G_terms] + [(v["om"], Om)], big(ee[None])[0])
        one = lambda x: np.ones((len(x), 1))
        prog.linear("nonneg", [(v["tau1"], one(v["tau1"])), (v["tau2"], one(v["tau2"]))], 0.0, 2)
        ineq = [(c, np.eye(lift.H)) for f, c, _ in mults if not f.equality]
        for c, I in ineq:
            prog.linear("nonneg", [(c, I)], 0.0, lift.H)
        # Uℓ ≤ V ≤ Uu and tr(U)δ ≤ τ₂
        Ul, Uh = np.einsum("pab,b->pa", BU, low), np.einsum("pab,b->pa", BU, high)
        prog.linear("nonneg", [(v["V"], np.eye(m)), (v["U"], -Ul)], 0.0, m)
        prog.linear("nonneg", [(v["V"], -np.eye(m)), (v["U"], Uh)], 0.0, m)
        trU = np.einsum("paa->p", BU)[:, None]
        prog.linear("nonneg", [(v["tau2"], np.ones((1, 1))), (v["U"], -self.delta * trU)], 0.0, 1)
        if m == 1:                           # U ⪰ 0
            prog.linear("nonneg", [(v["U"], np.ones((1, 1)))], 0.0, 1)
        else:
            prog.lmi([(v["U"], BU)], np.zeros((m, m)))
        prog.log_det(v["om"], k)
        if self.flat_reg:
            prog.minimise(v["om"], self.flat_reg * np.einsum("paa->p", Bom))
        return prog, v


class PaperSDP:
    """Theorem 1 per network and action box.

    delta: the paper's small lower bound on the action set's size (tr(U)δ ≤ τ₂).
    solver_opts go to Clarabel. flat_reg > 0 subtracts flat_reg·tr(Ω̃) from the
    objective (as ReachCertifier does) to keep flat reach sets bounded; the
    default 0 is the program as written, which is then unbounded (ok=False).
    direct: each step's program assembled straight into Clarabel (`_DirectTheorem1`, the
    default); False: the DPP cvxpy program compiled once per stability pattern (the
    reference the direct one is tested against).
    """

    def __init__(self, net: ReluNet, low, high, delta: float = 1e-4,
                 solver_opts: dict | None = None, families: tuple[str, ...] = CERT_FAMILIES,
                 convex_concave: bool = False, flat_reg: float = 0.0, max_programs: int = 256,
                 direct: bool = True):
        self.net, self.solver_opts, self.direct, self.convex_concave = net, solver_opts, direct, convex_concave
        self.delta, self.families = delta, families
        self.low = np.atleast_1d(np.asarray(low, float))
        self.high = np.atleast_1d(np.asarray(high, float))
        self.programs = ProgramCache(
            lambda pat, sc: _Theorem1Program(net, pat, sc, delta, families, convex_concave, flat_reg),
            max_programs)
        # direct programs: their layouts (Lift, families) per pattern; building one is no compilation
        self.layouts = ProgramCache(
            lambda pat, sc: _DirectTheorem1(Lift(net, pat, with_state=True, with_action=True, state_scale=sc),
                                            families, delta, flat_reg),
            max_programs)
        self._settings = {}   # per LMI size class (direct.reusable_settings)
        self.solvers = SolverCache()
        self.last = None

    @property
    def problem(self) -> cp.Problem | None:
        return getattr(self.last, "problem", None)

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
        mu = None if mu is None else np.atleast_1d(np.asarray(mu, float))
        Qs = state_qc(np.zeros_like(mean), cov / sc ** 2, rho, eps=0.0)
        scale = residual_scale(self.net, bounds, target)
        if self.direct:
            if mu is not None and not self.convex_concave:
                raise ValueError("linearise_at needs convex_concave=True")
            frame = np.eye(self.net.n_out) / scale   # Ω̃ = σ²Ω, as the compiled program
            return self._attempt_direct(self.layouts.get(pattern, sbin, sc), mean, bounds, pattern, Qs,
                                        target, frame, mu, low, high)
        prog = self.last = self.programs.get(pattern, sbin, sc)
        c, d0 = prog.lift.offsets(mean)
        prog.relu.update(c, *unstable_bounds(bounds, pattern))
        prog.Qs.value = Qs
        prog.low.value, prog.high.value = low, high
        prog.out.update(d0 - target, scale)
        if mu is not None:
            prog.mu.value, prog.mumu.value = mu, np.outer(mu, mu)
        out = prog.compiled.run(self.solver_opts)
        if not out.ok:
            return SdpResult(None, None, out.status, False, 0.0, out.solver_ms, out.reason)
        return self._result(prog.U.value, prog.V.value, prog.omega_t.value, prog.tau1.value, prog.tau2.value,
                            np.eye(self.net.n_out) / scale, out.status, out.solver_ms, low, high)

    def _attempt_direct(self, layout, mean, bounds, pattern, Qs, target, frame, mu, low, high) -> SdpResult:
        self.last = layout
        lift, m, k = layout.lift, self.net.n_action, self.net.n_out
        c, d0 = lift.offsets(mean)
        coef = layout.relu.coefficients(c, *unstable_bounds(bounds, pattern)) if layout.relu.families else None
        prog, v = layout.build(Qs, coef, d0 - target, frame, low, high, mu)
        large = lift.H >= OutputForm.SCHUR_FROM
        if large not in self._settings:
            self._settings[large] = reusable_settings(large, **(self.solver_opts or {}))
        sol = prog.solve(self._settings[large], self.solvers)
        if not sol.ok and not large:   # the reusable settings can stall where the defaults solve
            again = prog.solve(settings(**(self.solver_opts or {})))
            sol = again if again.ok else sol
        if not sol.ok:
            return SdpResult(None, None, sol.status, False, 0.0, sol.solver_ms, f"solver status {sol.status}")
        x = sol.x
        return self._result(sym_value(x[v["U"]], m), x[v["V"]], sym_value(x[v["om"]], k), x[v["tau1"]][0],
                            x[v["tau2"]][0], frame, sol.status, sol.solver_ms, low, high)

    def _result(self, U, V, om_t, tau1, tau2, frame, status, solver_ms, low, high) -> SdpResult:
        """a^c = U⁻¹V and Ω = B⁻ᵀΩ̃B⁻¹ (frame = B⁻¹) from the solver's values, or the failure
        that prevents them."""
        fail = lambda why: SdpResult(None, None, status, False, 0.0, solver_ms, why)
        tau2 = float(tau2)
        if not finite(U, V, om_t, tau2):
            return fail("non-finite solution")
        U = 0.5 * (U + U.T)
        if np.linalg.eigvalsh(U)[0] <= 1e-12 * max(1.0, np.abs(U).max()):
            return fail("U singular: a^c = U⁻¹V undefined")
        action = np.linalg.solve(U, V)
        if not finite(action):
            return fail("non-finite action")
        omega = frame.T @ (0.5 * (om_t + om_t.T)) @ frame
        omega = 0.5 * (omega + omega.T)
        extra = {"U": U, "V": V, "tau1": float(tau1), "tau2": tau2,
                 # the relaxed action set is {a : −aᵀUa + 2aᵀV + τ₂ ≥ 0}; at a = 0 it reads τ₂ ≥ 0
                 "zero_action_margin": tau2,
                 # Uℓ ≤ V ≤ Uu bounds U⁻¹V to the box only for diagonal U (always for m = 1)
                 "in_box": bool(np.all(action >= low - 1e-9) and np.all(action <= high + 1e-9)),
                 "log_det_omega": float(np.linalg.slogdet(omega)[1])}
        return SdpResult(action, omega, status, True, 0.0, solver_ms, "", extra)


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
