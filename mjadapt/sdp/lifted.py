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

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL

from .bounds import COV_EPS_LADDER, output_bounds, preactivation_bounds, residual_scale, symbolic_bounds
from .network import ReluNet
from .quadratic import (UNSTABLE, Lift, OutputForm, ReluQC, stability, state_qc, state_scale, sym_outer,
                        unstable_bounds)
from .solve import (OK_STATUSES, Compiled, ProgramCache, SdpResult, Stopwatch, finite, guarded,
                    over_cov_ladder, variable)


class _ActionBox:
    """The action box as parameters (each step's search box, adapters.base.step_box), with the
    outer products the lifted box constraints need (a product of parameters is not DPP)."""

    def __init__(self, m: int):
        self.low, self.high = cp.Parameter(m, name="box_low"), cp.Parameter(m, name="box_high")
        self.ll = cp.Parameter((m, m), name="box_ll")
        self.uu = cp.Parameter((m, m), name="box_uu")
        self.lu = cp.Parameter((m, m), name="box_lu")

    def update(self, low: np.ndarray, high: np.ndarray) -> None:
        self.low.value, self.high.value = low, high
        self.ll.value, self.uu.value, self.lu.value = np.outer(low, low), np.outer(high, high), np.outer(low, high)

    def constraints(self, Paa, pa) -> list[cp.Constraint]:
        """ℓ ≤ a ≤ u and the lifted (a_i − ℓ_i)(a_j − ℓ_j), (u_i − a_i)(u_j − a_j), (a_i − ℓ_i)(u_j − a_j) ≥ 0."""
        m = self.low.shape[0]
        pc = cp.reshape(pa, (m, 1), order="C")
        l, u = cp.reshape(self.low, (1, m), order="C"), cp.reshape(self.high, (1, m), order="C")
        return [pa >= self.low, pa <= self.high,
                Paa - pc @ l - l.T @ pc.T + self.ll >= 0,
                Paa - pc @ u - u.T @ pc.T + self.uu >= 0,
                -Paa + pc @ u + l.T @ pc.T - self.lu >= 0]


class _LiftedProgram:
    def __init__(self, net: ReluNet, pattern, scale, state_mode: str, families, weighted: bool = False):
        with_state = state_mode == "set"
        lift = self.lift = Lift(net, pattern, with_state=with_state, with_action=True, state_scale=scale)
        self.relu = ReluQC(lift, families)
        self.out = OutputForm(lift)
        N, m = lift.N, net.n_action
        self.P, cons = variable((N, N), psd=True, name="P")
        p = self.p = self.P[:, lift.last]
        pa, Paa = p[lift.idx_a], self.P[np.ix_(lift.idx_a, lift.idx_a)]
        self.box = _ActionBox(m)
        cons += [self.P[lift.last, lift.last] == 1]
        cons += self.box.constraints(Paa, pa)
        cons += self.relu.lifted_constraints(self.P, p)
        if with_state:
            self.Qs = cp.Parameter((net.n_state + 1, net.n_state + 1), name="Qs")
            Ps = self.P[np.ix_(np.r_[lift.idx_s, lift.last], np.r_[lift.idx_s, lift.last])]
            cons.append(cp.sum(cp.multiply(self.Qs, Ps)) >= 0)
        # Objective scaled by 1/σ² (σ: residual scale) like Ω in the certificate.
        # action terms aᵀQa − 2qᵀa (trust region, action rate), scaled by 1/σ² too
        self.Q_s = cp.Parameter((m, m), name="action_form_scaled")  # Q/σ²
        self.wa_s = cp.Parameter(m, name="trust_anchor_scaled")  # q/σ²
        self.weighted = weighted   # residual weight W as a parameter (the path objective)
        form = self.out.weighted() if weighted else self.out.form(np.eye(net.n_out))
        obj = cp.trace(form @ self.P) + cp.trace(self.Q_s @ Paa) - 2 * self.wa_s @ pa
        self.problem = cp.Problem(cp.Minimize(obj), cons)
        self.compiled = Compiled(self.problem)


def moment_families(families: tuple[str, ...]) -> tuple[str, ...]:
    """The ReLU families less those the others imply on a moment matrix (P ⪰ 0, P_11 = 1):
    with λ (P_xx = P_xy) xtri reads (−l/(u − l))·(u p_x − P_xx) ≥ 0, which is xcut; and
    xcut's u p_x ≥ P_xx ≥ p_x² gives η's p_x ≥ 0. The same feasible set, so the same
    relaxation, with a quarter fewer constraint rows (interior-point time grows with their
    square)."""
    drop = set()
    if "xcut" in families:
        drop.add("eta")
        if "lambda" in families:
            drop.add("xtri")
    return tuple(f for f in families if f not in drop)


class _DirectProgram:
    """The observed-state program of `_LiftedProgram`, assembled straight into Clarabel's
    (q, A, b) for one step: no cvxpy, so a new stability pattern costs nothing to "compile".

    Every constraint is written as ⟨M, P⟩ (= or ≥) 0 with its constant on the P_last,last = 1
    entry, and x = svec(P) (Clarabel's PSD triangle: upper triangle column by column,
    off-diagonals ×√2), so ⟨M, P⟩ = svec(M)·x. Same constraints, same objective as the cvxpy
    program (tests/test_unroll.py compares the optima); used by the H-step adapters, whose
    pattern changes almost every step.
    """

    def __init__(self, net: ReluNet, pattern, low, high, families, implied: bool = False):
        """implied: keep the families the others imply (`moment_families`)."""
        self.lift = lift = Lift(net, pattern, with_state=False, with_action=True)
        self.relu = ReluQC(lift, families if implied else moment_families(families), parameters=False)
        N = lift.N
        c, r = np.tril_indices(N)
        self.iu, self.ju = r, c  # (i ≤ j), column-major upper triangle
        self.w = np.where(r == c, 1.0, np.sqrt(2.0))
        e = lift.e[None]
        ea = np.eye(N)[lift.idx_a]
        v = ea - low[:, None] * e        # v·z = a − ℓ
        u = high[:, None] * e - ea       # u·z = u − a
        m = len(low)
        ii, jj = np.repeat(np.arange(m), m), np.tile(np.arange(m), m)
        # pa ≥ ℓ, pa ≤ u and the lifted box products, as in _ActionBox.constraints
        self.box = np.concatenate([sym_outer(v, np.repeat(e, m, 0)), sym_outer(u, np.repeat(e, m, 0)),
                                   sym_outer(v[ii], v[jj]), sym_outer(u[ii], u[jj]), sym_outer(v[ii], u[jj])])

    def svec(self, M: np.ndarray) -> np.ndarray:
        return M[..., self.iu, self.ju] * self.w

    def relu_forms(self, coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(equality forms, inequality forms) of the ReLU families at the coefficient rows."""
        lift, eq, ineq = self.lift, [], []
        for f, M in self.relu.forms(coef):
            (eq if f.equality else ineq).append(M)
        empty = np.zeros((0, lift.N, lift.N))
        return (np.concatenate(eq) if eq else empty), (np.concatenate(ineq) if ineq else empty)

    def solve(self, coef: np.ndarray, objective: np.ndarray, settings):
        """Clarabel on min ⟨objective, P⟩ s.t. the constraints; returns (status, ms, P or None)."""
        lift = self.lift
        eq, ineq = self.relu_forms(coef)
        one = np.zeros((1, lift.N, lift.N))
        one[0, lift.last, lift.last] = 1.0
        n = len(self.iu)
        A = np.vstack([self.svec(one), self.svec(eq), -self.svec(self.box), -self.svec(ineq)])
        b = np.zeros(len(A) + n)
        b[0] = 1.0
        A = sp.vstack([sp.csc_matrix(A), -sp.identity(n, format="csc")], format="csc")
        cones = [clarabel.ZeroConeT(1 + len(eq)), clarabel.NonnegativeConeT(len(self.box) + len(ineq)),
                 clarabel.PSDTriangleConeT(lift.N)]
        sol = clarabel.DefaultSolver(sp.csc_matrix((n, n)), self.svec(objective), A, b, cones,
                                     settings).solve()
        status = CLARABEL.STATUS_MAP.get(str(sol.status), cp.SOLVER_ERROR)
        if status not in OK_STATUSES:
            return status, 1e3 * sol.solve_time, None
        x = np.asarray(sol.x) / self.w
        P = np.zeros((lift.N, lift.N))
        P[self.iu, self.ju] = x
        P[self.ju, self.iu] = x
        return status, 1e3 * sol.solve_time, P


class LiftedSDP:
    """Moment relaxation per network and action box.

    state_mode: "set" optimises over the state ellipsoid as well (the relaxation
    of the paper's setting), "observed" fixes the state at state_mean.
    """

    def __init__(self, net: ReluNet, low, high, state_mode: str = "observed",
                 solver_opts: dict | None = None, families: tuple[str, ...] = ReluQC.ALL,
                 max_programs: int = 256, max_union: int | None = None, direct: bool = False,
                 symbolic: bool = True):
        """max_union: reuse a compiled program whose pattern covers this step's (its
        unstable set ⊇ ours, the rest equal), growing the last pattern by union up to
        max_union unstable neurons before starting afresh. Sound: a stable neuron
        treated as unstable gets bounds widened to straddle 0 (still valid bounds).
        Trades a slightly larger program for far fewer compilations (unrolled nets,
        whose pattern changes almost every step). None: one program per exact pattern.
        direct: assemble each step's program straight into Clarabel (`_DirectProgram`,
        observed state only): no compilation, the exact pattern every step (max_union unused);
        with symbolic=True its bounds are `symbolic_bounds` (tighter than the cvxpy path's)."""
        if state_mode not in ("set", "observed"):
            raise ValueError(f"state_mode must be 'set' or 'observed', not {state_mode!r}")
        if direct and state_mode != "observed":
            raise ValueError("direct=True needs state_mode='observed'")
        self.direct, self.families, self.symbolic = direct, families, symbolic
        # one thread: measured 1.5-2x faster than Clarabel's default 2 on the 2-core machine
        self._settings = CLARABEL.parse_solver_opts(False, {"max_threads": 1, **(solver_opts or {})})
        self.net, self.state_mode, self.solver_opts = net, state_mode, solver_opts
        self.low = np.atleast_1d(np.asarray(low, float))
        self.high = np.atleast_1d(np.asarray(high, float))
        self.programs = ProgramCache(
            lambda pat, sc, **options: _LiftedProgram(net, pat, sc, state_mode, families, **options),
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
              anchor=None, trust_weight: float = 0.0, action_form=None, bounds=None, weight=None,
              box=None) -> SdpResult:
        """Relaxed residual minimiser; never raises (ok=False with a reason).

        The action terms are trust_weight·‖a − anchor‖², or, given action_form = (Q, q),
        aᵀQa − 2qᵀa (Q ⪰ 0: e.g. the action-rate penalty of a sequence). bounds: the
        symbolic pre-activation bounds at this state and box when the caller has them
        (direct, symbolic programs only; `box_pieces` computes them). weight: W ⪰ 0 of the
        residual (μ_NN − target)ᵀW(μ_NN − target) (the path objective's local model; None:
        the plain squared residual). box: (low, high) of this step's search box (None: the
        program's own box).
        """
        n, m = self.net.n_state, self.net.n_action
        w = float(trust_weight)
        if action_form is None:
            anchor = np.zeros(m) if anchor is None else np.atleast_1d(np.asarray(anchor, float))
            action_form = (w * np.eye(m), w * anchor)
        Q, q = (np.asarray(x, float) for x in action_form)
        low, high = (self.low, self.high) if box is None else (np.atleast_1d(np.asarray(b, float)) for b in box)
        W = None if weight is None else np.atleast_2d(np.asarray(weight, float))
        return guarded(
            lambda: self._solve(
                np.asarray(state_mean, float).reshape(-1),
                np.zeros((n, n)) if state_cov is None else np.atleast_2d(np.asarray(state_cov, float)),
                float(rho), np.asarray(target, float).reshape(-1), Q.reshape(m, m), q.reshape(m), w, bounds,
                W, low, high),
            lambda why: SdpResult(None, None, "exception", False, 0.0, float("nan"), why))

    def _solve(self, mean, cov, rho, target, Q, q, w, bounds, W, low, high) -> SdpResult:
        if not (finite(mean, cov, target, Q, q, low, high) and np.isfinite(rho) and rho > 0
                and np.isfinite(w) and w >= 0 and (W is None or finite(W))):
            return SdpResult(None, None, "bad_input", False, 0.0, float("nan"), "non-finite input")
        if self.state_mode == "observed":
            return self._attempt(mean, cov, rho, target, Q, q, bounds, W, low, high)
        return over_cov_ladder(lambda c: self._attempt(mean, c, rho, target, Q, q, None, W, low, high),
                               cov, COV_EPS_LADDER)

    def _attempt(self, mean, cov, rho, target, Q, q, bounds, W, low, high) -> SdpResult:
        observed = self.state_mode == "observed"
        if self.direct and self.symbolic:   # tighter, and cheap for the observed state's small input box
            if bounds is None:
                bounds = symbolic_bounds(self.net, np.r_[mean, low], np.r_[mean, high])
            return self._attempt_direct(mean, bounds, target, Q, q, W, low, high)
        bounds = preactivation_bounds(self.net, mean, np.zeros_like(cov) if observed else cov,
                                      rho, low, high)
        if self.direct:
            return self._attempt_direct(mean, bounds, target, Q, q, W, low, high)
        pattern = self._cover(stability(bounds))
        sbin, sc = (0, 1.0) if observed else state_scale(cov, rho)
        options = {"weighted": True} if W is not None else {}
        prog = self.last = self.programs.get(pattern, sbin, sc, **options)
        c, d0 = prog.lift.offsets(mean)
        lo, hi = unstable_bounds(bounds, pattern)
        pad = 1e-3 * np.maximum(hi - lo, 1e-9)   # covered-but-stable neurons: straddle 0
        prog.relu.update(c, np.minimum(lo, -pad), np.maximum(hi, pad))
        prog.box.update(low, high)
        if not observed:
            prog.Qs.value = state_qc(np.zeros_like(mean), cov / sc ** 2, rho, eps=0.0)
        scale = residual_scale(self.net, bounds, target)
        prog.out.update(d0 - target, scale)
        if W is not None:
            prog.out.update_weight(W, d0 - target, scale)
        prog.Q_s.value = Q / scale ** 2
        prog.wa_s.value = q / scale ** 2
        out = prog.compiled.run(self.solver_opts)
        fail = lambda why: SdpResult(None, None, out.status, False, 0.0, out.solver_ms, why)
        if not out.ok:
            return fail(out.reason)
        P = prog.P.value
        if not finite(P):
            return fail("non-finite solution")
        CtC = prog.out.form_value(np.eye(self.net.n_out) if W is None else W, d0 - target)
        res = self._result(P, prog.lift, CtC, Q, q, out.status, out.solver_ms, low, high)
        if not observed:
            res.extra["relaxed_state"] = mean + sc * P[prog.lift.idx_s, prog.lift.last]
        return res

    def _attempt_direct(self, mean, bounds, target, Q, q, W, low, high) -> SdpResult:
        """Without the implied families first; a failed solve is retried with them (the
        redundant rows sometimes steady the interior-point method)."""
        res = self._attempt_direct_with(mean, bounds, target, Q, q, W, low, high, implied=False)
        if res.ok:
            return res
        again = self._attempt_direct_with(mean, bounds, target, Q, q, W, low, high, implied=True)
        again.solver_ms += res.solver_ms if np.isfinite(res.solver_ms) else 0.0
        return again

    def _attempt_direct_with(self, mean, bounds, target, Q, q, W, low, high, implied: bool) -> SdpResult:
        pattern = stability(bounds)
        prog = self.last = _DirectProgram(self.net, pattern, low, high, self.families, implied)
        lift = prog.lift
        c, d0 = lift.offsets(mean)
        lo, hi = unstable_bounds(bounds, pattern)
        coef = prog.relu.coefficients(c, lo, hi) if prog.relu.families else np.zeros((0, 0))
        scale = residual_scale(self.net, bounds, target)
        C = lift.C0.copy()
        C[:, lift.last] += d0 - target
        CtC = C.T @ C if W is None else C.T @ W @ C
        obj = CtC / scale ** 2  # the objective scaled by 1/σ² as in _LiftedProgram
        ia = lift.idx_a
        obj[np.ix_(ia, ia)] += Q / scale ** 2
        obj[ia, lift.last] -= q / scale ** 2
        obj[lift.last, ia] -= q / scale ** 2
        status, solver_ms, P = prog.solve(coef, obj, self._settings)
        if P is None or not finite(P):
            why = f"solver status {status}" if P is None else "non-finite solution"
            return SdpResult(None, None, status, False, 0.0, solver_ms, why)
        return self._result(P, lift, CtC, Q, q, status, solver_ms, low, high)

    def _result(self, P, lift, CtC, Q, q, status, solver_ms, low, high) -> SdpResult:
        """The action (a-block of p, clipped), the relaxation's bounds and P's rank-one ratio."""
        p = P[:, lift.last]
        raw = p[lift.idx_a]
        action = np.clip(raw, low, high)
        eig = np.linalg.eigvalsh(0.5 * (P + P.T))
        Paa = P[np.ix_(lift.idx_a, lift.idx_a)]
        extra = {"raw_action": raw,
                 "relaxed_residual2": float(np.sum(CtC * P)),  # lower bound of min ‖r‖²
                 # lower bound of min ‖r‖² + aᵀQa − 2qᵀa (the whole objective, Q ⪰ 0)
                 "relaxed_objective": float(np.sum(CtC * P) + np.sum(Q * Paa) - 2 * q @ raw),
                 "rank1_ratio": float(eig[-2] / eig[-1]) if len(eig) > 1 else 0.0}
        return SdpResult(action, None, status, True, 0.0, solver_ms, "", extra)


def box_pieces(net: ReluNet, state: np.ndarray, low: np.ndarray, high: np.ndarray,
               max_unstable: int, max_pieces: int,
               give_up_above: int | None = None) -> list[tuple[np.ndarray, np.ndarray, int, list]]:
    """(low, high, unstable neurons, symbolic bounds) of a partition of the action box
    [low, high]: the piece whose bounds leave the most neurons unstable is bisected along its
    widest side while it has more than max_unstable of them, up to max_pieces pieces
    (observed state). The bounds are each piece's own, for its program. give_up_above: stop
    early once more pieces exceed it than splits are left (each would need one more): the
    final partition would still hold such a piece (the caller refuses it either way)."""
    def count(lo, hi):
        b = symbolic_bounds(net, np.r_[state, lo], np.r_[state, hi])
        return int((stability(b) == UNSTABLE).sum()), lo, hi, b

    out = [count(low, high)]
    while len(out) < max_pieces:
        if give_up_above is not None and sum(n > give_up_above for n, *_ in out) > max_pieces - len(out):
            break
        i = max(range(len(out)), key=lambda j: out[j][0])
        n, lo, hi, _ = out[i]
        if n <= max_unstable:
            break
        k = int(np.argmax(hi - lo))
        mid = 0.5 * (lo[k] + hi[k])
        hi1, lo2 = hi.copy(), lo.copy()
        hi1[k], lo2[k] = mid, mid
        out[i:i + 1] = [count(lo, hi1), count(lo2, hi)]
    return [(lo, hi, n, b) for n, lo, hi, b in out]


def floor_on_piece(net: ReluNet, bounds, lo, hi, target, Q, q, weight=None) -> float:
    """A lower bound of ‖μ(a) − target‖² (or (μ − target)ᵀW(μ − target) ≥ λ_min(W)‖μ − target‖²)
    + aᵀQa − 2qᵀa over the piece [lo, hi], from the output's interval (bounds.output_bounds)
    and the action terms' box minimum (aᵀQa by its least eigenvalue times max ‖a‖²; 0 for
    Q ⪰ 0, and the linear term's box minimum)."""
    olo, ohi = output_bounds(net, bounds)
    miss = np.maximum(0.0, np.maximum(olo - target, target - ohi))
    if weight is not None:
        miss = miss * np.sqrt(max(float(np.linalg.eigvalsh(0.5 * (weight + weight.T))[0]), 0.0))
    lam = float(np.linalg.eigvalsh(0.5 * (Q + Q.T))[0]) if Q.size else 0.0
    quad = min(lam, 0.0) * float(np.sum(np.maximum(lo ** 2, hi ** 2)))
    return float(miss @ miss) + quad + float(np.sum(np.minimum(-2 * q * lo, -2 * q * hi)))


def solve_pieces(prog: LiftedSDP, state, target, action_form, max_unstable: int = 8,
                 max_pieces: int = 16, refuse_above: int = 30, weight=None, box=None) -> SdpResult:
    """The relaxation on each piece of a partition of the action box (`box_pieces`): ``box``
    (low, high), or prog's own; the residual weighted by ``weight`` when given.

    min over pieces of their lower bounds is a lower bound of the whole box's objective
    (each piece's relaxation is valid on it), and a tighter one; the interior-point cost
    of a piece falls steeply with its unstable neurons (a 29 x 29 moment matrix: ~200 ms,
    three of ~10 x 10: ~15 ms). The action is the extracted one with the lowest objective
    (net output and action terms); relaxed_objective is the min over pieces, NaN when a
    piece failed (no valid bound then). Direct (observed-state) programs only. A piece still
    above refuse_above unstable neurons is not solved (its moment matrix would take
    seconds and gigabytes): the result is then a failure, and the caller falls back.

    Pruned, not changed: the pieces are solved in the order of a cheap lower bound of
    their objective (`floor_on_piece`), and a piece whose floor is above the best objective
    found so far is skipped. Its extracted action could not have won (its objective is at
    least the floor), and the min over the solved pieces stays a valid bound of the whole
    box (the piece holding the best action has a relaxation bound at most the best
    objective, below the skipped pieces' floors), never looser than with every piece: the
    same action, a bound as tight or tighter, fewer programs (``pieces_solved``).
    """
    Q, q = (np.asarray(x, float) for x in action_form)
    state, target = np.asarray(state, float).reshape(-1), np.asarray(target, float).reshape(-1)
    W = None if weight is None else np.asarray(weight, float)
    low, high = (prog.low, prog.high) if box is None else (np.asarray(b, float) for b in box)
    best, best_value, bound, solver_ms, first, failed = None, np.inf, np.inf, 0.0, None, False
    parts = box_pieces(prog.net, state, low, high, max_unstable, max_pieces, refuse_above)
    worst = max(n for _, _, n, _ in parts)
    if worst > refuse_above:
        return SdpResult(None, None, "too_large", False, 0.0, 0.0,
                         f"{worst} unstable neurons in a piece of the box (> {refuse_above})",
                         {"pieces": len(parts)})
    floors = [floor_on_piece(prog.net, b, lo, hi, target, Q, q, W) for lo, hi, _, b in parts]
    solved = 0
    with Stopwatch() as sw:
        for i in np.argsort(floors, kind="stable"):
            lo, hi, _, b = parts[i]
            if floors[i] > best_value:
                continue
            res = prog.solve(state, None, 1.0, target, action_form=(Q, q), bounds=b, weight=W, box=(lo, hi))
            solved += 1
            first = first or res
            solver_ms += res.solver_ms if np.isfinite(res.solver_ms) else 0.0
            if not res.ok or res.action is None:
                failed = True
                continue
            bound = min(bound, res.extra["relaxed_objective"])
            a = np.asarray(res.action, float)
            r = prog.net.forward(state[None], a[None])[0] - target
            value = float((r @ r if W is None else r @ W @ r) + a @ Q @ a - 2 * q @ a)
            if value < best_value:
                best, best_value = res, value
    out = best if best is not None else first
    out.extra = {**out.extra, "relaxed_objective": np.nan if failed else float(bound), "pieces": len(parts),
                 "pieces_solved": solved, "objective_at_action": best_value}
    out.solver_ms, out.solve_ms = solver_ms, sw.ms
    return out
