"""The corrected convex adapter: Shor / moment relaxation of eq. (mainopt).

    minimise tr(CᵀC P) [+ w·(tr P_aa − 2 a_anchorᵀp_a + ‖a_anchor‖²)]
    over P ⪰ 0 on z = [u; a; x_U; 1], P_last,last = 1, p = P[:, last],
    s.t. the ReLU QCs on P (x ≥ 0, x ≥ y, diag(XPXᵀ) = diag(XPAᵀ), interval cuts),
         tr(M_s P) ≥ 0 (state_mode="set") or the observed state folded in ("observed"),
         ℓ ≤ p_a ≤ u and the lifted products (a_i − ℓ_i)(u_j − a_j) ≥ 0 etc.

The action is the a-block of p, clipped into the box. tr(CᵀC P) is a lower
bound of the best squared residual; it is tight when P is rank one.
One compiled program per stability pattern (quadratic.Lift); DPP within it.
"""
from __future__ import annotations

import cvxpy as cp
import numpy as np

from .bounds import COV_EPS_LADDER, preactivation_bounds, residual_scale
from .network import ReluNet
from .quadratic import UNSTABLE, Lift, OutputForm, ReluQC, stability, state_qc, state_scale, unstable_bounds
from .solve import Compiled, ProgramCache, SdpResult, finite, guarded, over_cov_ladder, variable


def _box_products(Paa, pa, low, high) -> list[cp.Constraint]:
    """Lifted (a_i − ℓ_i)(a_j − ℓ_j), (u_i − a_i)(u_j − a_j), (a_i − ℓ_i)(u_j − a_j) ≥ 0."""
    m = len(low)
    pc = cp.reshape(pa, (m, 1), order="C")
    l, u = low[None, :], high[None, :]
    return [Paa - pc @ l - l.T @ pc.T + low[:, None] * l >= 0,
            Paa - pc @ u - u.T @ pc.T + high[:, None] * u >= 0,
            -Paa + pc @ u + l.T @ pc.T - low[:, None] * u >= 0]


class _LiftedProgram:
    def __init__(self, net: ReluNet, pattern, scale, low, high, state_mode: str, families):
        with_state = state_mode == "set"
        lift = self.lift = Lift(net, pattern, with_state=with_state, with_action=True, state_scale=scale)
        self.relu = ReluQC(lift, families)
        self.out = OutputForm(lift)
        N, m = lift.N, net.n_action
        self.P, cons = variable((N, N), psd=True, name="P")
        p = self.p = self.P[:, lift.last]
        pa, Paa = p[lift.idx_a], self.P[np.ix_(lift.idx_a, lift.idx_a)]
        cons += [self.P[lift.last, lift.last] == 1, pa >= low, pa <= high]
        cons += _box_products(Paa, pa, low, high)
        cons += self.relu.lifted_constraints(self.P, p)
        if with_state:
            self.Qs = cp.Parameter((net.n_state + 1, net.n_state + 1), name="Qs")
            Ps = self.P[np.ix_(np.r_[lift.idx_s, lift.last], np.r_[lift.idx_s, lift.last])]
            cons.append(cp.sum(cp.multiply(self.Qs, Ps)) >= 0)
        # Objective scaled by 1/σ² (σ: residual scale) like Ω in the certificate.
        # action terms aᵀQa − 2qᵀa (trust region, action rate), scaled by 1/σ² too
        self.Q_s = cp.Parameter((m, m), name="action_form_scaled")  # Q/σ²
        self.wa_s = cp.Parameter(m, name="trust_anchor_scaled")  # q/σ²
        obj = (cp.trace(self.out.form(np.eye(net.n_out)) @ self.P)
               + cp.trace(self.Q_s @ Paa) - 2 * self.wa_s @ pa)
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        self.compiled = Compiled(self.problem)


class LiftedSDP:
    """Moment relaxation per network and action box.

    state_mode: "set" optimises over the state ellipsoid as well (the relaxation
    of the paper's setting), "observed" fixes the state at state_mean.
    """

    def __init__(self, net: ReluNet, low, high, state_mode: str = "observed",
                 solver_opts: dict | None = None, families: tuple[str, ...] = ReluQC.ALL,
                 max_programs: int = 256, max_union: int | None = None):
        """max_union: reuse a compiled program whose pattern covers this step's (its
        unstable set ⊇ ours, the rest equal), growing the last pattern by union up to
        max_union unstable neurons before starting afresh. Sound: a stable neuron
        treated as unstable gets bounds widened to straddle 0 (still valid bounds).
        Trades a slightly larger program for far fewer compilations (unrolled nets,
        whose pattern changes almost every step). None: one program per exact pattern."""
        if state_mode not in ("set", "observed"):
            raise ValueError(f"state_mode must be 'set' or 'observed', not {state_mode!r}")
        self.net, self.state_mode, self.solver_opts = net, state_mode, solver_opts
        self.low = np.atleast_1d(np.asarray(low, float))
        self.high = np.atleast_1d(np.asarray(high, float))
        self.programs = ProgramCache(
            lambda pat, sc: _LiftedProgram(net, pat, sc, self.low, self.high, state_mode, families),
            max_programs)
        self.last = None
        self.max_union, self._unions = max_union, []

    @property
    def problem(self) -> cp.Problem | None:
        return self.last.problem if self.last is not None else None

    def _cover(self, pattern: np.ndarray) -> np.ndarray:
        if self.max_union is None:
            return pattern
        for P in reversed(self._unions):
            if np.all((P == UNSTABLE) | (P == pattern)):
                return P
        merged = pattern
        if self._unions:
            last = self._unions[-1]
            merged = np.where(last == pattern, pattern, UNSTABLE).astype(np.int8)
            if int((merged == UNSTABLE).sum()) > self.max_union:
                merged = pattern
        self._unions = (self._unions + [merged])[-8:]
        return merged

    def solve(self, state_mean, state_cov=None, rho: float = 1.0, target=None,
              anchor=None, trust_weight: float = 0.0, action_form=None) -> SdpResult:
        """Relaxed residual minimiser; never raises (ok=False with a reason).

        The action terms are trust_weight·‖a − anchor‖², or, given action_form = (Q, q),
        aᵀQa − 2qᵀa (Q ⪰ 0: e.g. the action-rate penalty of a sequence).
        """
        n, m = self.net.n_state, self.net.n_action
        w = float(trust_weight)
        if action_form is None:
            anchor = np.zeros(m) if anchor is None else np.atleast_1d(np.asarray(anchor, float))
            action_form = (w * np.eye(m), w * anchor)
        Q, q = (np.asarray(x, float) for x in action_form)
        return guarded(
            lambda: self._solve(
                np.asarray(state_mean, float).reshape(-1),
                np.zeros((n, n)) if state_cov is None else np.atleast_2d(np.asarray(state_cov, float)),
                float(rho), np.asarray(target, float).reshape(-1), Q.reshape(m, m), q.reshape(m), w),
            lambda why: SdpResult(None, None, "exception", False, 0.0, float("nan"), why))

    def _solve(self, mean, cov, rho, target, Q, q, w) -> SdpResult:
        if not (finite(mean, cov, target, Q, q) and np.isfinite(rho) and rho > 0 and np.isfinite(w) and w >= 0):
            return SdpResult(None, None, "bad_input", False, 0.0, float("nan"), "non-finite input")
        if self.state_mode == "observed":
            return self._attempt(mean, cov, rho, target, Q, q)
        return over_cov_ladder(lambda c: self._attempt(mean, c, rho, target, Q, q),
                               cov, COV_EPS_LADDER)

    def _attempt(self, mean, cov, rho, target, Q, q) -> SdpResult:
        observed = self.state_mode == "observed"
        bounds = preactivation_bounds(self.net, mean, np.zeros_like(cov) if observed else cov,
                                      rho, self.low, self.high)
        pattern = self._cover(stability(bounds))
        sbin, sc = (0, 1.0) if observed else state_scale(cov, rho)
        prog = self.last = self.programs.get(pattern, sbin, sc)
        c, d0 = prog.lift.offsets(mean)
        lo, hi = unstable_bounds(bounds, pattern)
        pad = 1e-3 * np.maximum(hi - lo, 1e-9)   # covered-but-stable neurons: straddle 0
        prog.relu.update(c, np.minimum(lo, -pad), np.maximum(hi, pad))
        if not observed:
            prog.Qs.value = state_qc(np.zeros_like(mean), cov / sc ** 2, rho, eps=0.0)
        scale = residual_scale(self.net, bounds, target)
        prog.out.update(d0 - target, scale)
        prog.Q_s.value = Q / scale ** 2
        prog.wa_s.value = q / scale ** 2
        out = prog.compiled.run(self.solver_opts)
        fail = lambda why: SdpResult(None, None, out.status, False, 0.0, out.solver_ms, why)
        if not out.ok:
            return fail(out.reason)
        P = prog.P.value
        if not finite(P):
            return fail("non-finite solution")
        p = P[:, prog.lift.last]
        raw = p[prog.lift.idx_a]
        action = np.clip(raw, self.low, self.high)
        eig = np.linalg.eigvalsh(0.5 * (P + P.T))
        CtC = prog.out.form_value(np.eye(self.net.n_out), d0 - target)
        Paa = P[np.ix_(prog.lift.idx_a, prog.lift.idx_a)]
        extra = {"raw_action": raw,
                 "relaxed_residual2": float(np.sum(CtC * P)),  # lower bound of min ‖r‖²
                 # lower bound of min ‖r‖² + aᵀQa − 2qᵀa (the whole objective, Q ⪰ 0)
                 "relaxed_objective": float(np.sum(CtC * P) + np.sum(Q * Paa) - 2 * q @ raw),
                 "rank1_ratio": float(eig[-2] / eig[-1]) if len(eig) > 1 else 0.0}
        if not observed:
            extra["relaxed_state"] = mean + sc * p[prog.lift.idx_s]
        return SdpResult(action, None, out.status, True, 0.0, out.solver_ms, "", extra)
