"""Lemma 2's programs: the LMI on one or more pieces of the state set, one Ω for all.

For s in E(μ_s, ρΣ) and a fixed action folded into the net, the residual
r = target − μ_NN(s, a) lies in {r : (r − c)ᵀΩ(r − c) ≤ 1} if
τ₁M_s + M_φ − M_out ⪯ 0 (the S-procedure on the state ellipsoid, the ReLU quadratic
constraints and the output form). A piece fixes the phases of some unstable neurons
(branching, see certificate.py); every piece shares Ω̃ and the state QC. The strategy
that chooses bounds, frames and pieces is :class:`~mjadapt.sdp.certificate.ReachCertifier`.
"""
from __future__ import annotations

import itertools

import cvxpy as cp
import numpy as np

from .direct import ConeProgram, SolverCache, reusable_settings, settings, sym_basis, sym_value
from .network import ReluNet
from .quadratic import BRANCHED, UNSTABLE, Lift, OutputForm, ReluQC, sym_embed
from .solve import Compiled, variable

# Smallest family set that matched the full set's log det on random nets (see ReluQC).
CERT_FAMILIES = ("lambda", "xcut", "dtri")
# Outward padding of a branched neuron's phase and bound functions, relative to its
# bound range (see LemmaPiece.update_phases): keeps them ≥ 0 under rounding.
PHASE_SLACK = 1e-6
PHASE_FLOOR = 1e-10   # and absolute, relative to 1 + |offset| (the offset's rounding)
BRANCH_PRODUCTS = "all"


def branch_pairs(m: int) -> list[tuple[int, int]]:
    """The products of a piece's 2m halfspace functions (phase, bound per branched neuron)."""
    if BRANCH_PRODUCTS == "phases":
        return [(2 * k, 2 * k + 1) for k in range(m)] + [(2 * i, 2 * j) for i, j in itertools.combinations(range(m), 2)]
    return list(itertools.combinations(range(2 * m), 2))


def phase_forms(lift: Lift, branched, phase, pairs, c_all, lo_all, hi_all) -> np.ndarray:
    """(pairs, N, N): the branch constraints' matrices from every neuron's offset and bounds,
    each normalised to max |entry| = 1 (see LemmaPiece.update_phases)."""
    e = lift.e
    f = []
    for j, sign in zip(branched, phase):
        v = lift.L_all[j] + c_all[j] * e
        pad = (PHASE_SLACK * (hi_all[j] - lo_all[j]) + PHASE_FLOOR * (1.0 + abs(c_all[j]))) * e
        f += ([v + pad, (hi_all[j] * e - v) + pad] if sign > 0
              else [pad - v, (v - lo_all[j] * e) + pad])   # phase, bound
    out = np.zeros((len(pairs), lift.N, lift.N))
    for i, (p, q) in enumerate(pairs):
        M = 0.5 * (np.outer(f[p], f[q]) + np.outer(f[q], f[p]))
        out[i] = M / max(float(np.abs(M).max()), 1e-300)
    return out


class LemmaPiece:
    """Lemma 2's LMI for one piece of the state set, on a shared Ω̃ and state QC.

    ``code`` is the stability pattern, with ±BRANCHED for neurons whose phase the piece
    fixes: they are eliminated like stable neurons and their phase y ≥ 0 (or ≤ 0)
    enters as one more quadratic constraint, y(u − y) ≥ 0 (or (y − l)(−y) ≥ 0).
    """

    def __init__(self, net: ReluNet, code: np.ndarray, scale: float, families, omega_t, Qs,
                 shift=None, parametric: bool = False):
        code = np.asarray(code, np.int8)
        lift = self.lift = Lift(net, np.sign(code), with_state=True, with_action=False, state_scale=scale)
        self.pattern = lift.pattern
        self.branched = np.flatnonzero(np.abs(code) == BRANCHED)
        self.phase = np.sign(code[self.branched])
        self.relu = ReluQC(lift, families)
        self.out = OutputForm(lift, parametric)
        self.omega_t, self.Qs, N = omega_t, Qs, lift.N
        self.tau1, cons = variable(nonneg=True, name="tau1")
        self.mults = self.relu.multipliers()
        cons += self.relu.sign_constraints(self.mults)
        G = (np.outer(lift.e, lift.e) - sym_embed(self.tau1 * Qs, lift.E_s)
             - self.relu.matrix(self.mults))
        # every product of two of the branch's nonnegative linear functions (2 per neuron)
        self.pairs = branch_pairs(len(self.branched))
        self.phase_qc = [cp.Parameter((N, N), symmetric=True, name=f"phase{p}_{q}") for p, q in self.pairs]
        if self.phase_qc:
            self.nu, c_nu = variable(len(self.phase_qc), nonneg=True, name="nu_phase")
            cons += c_nu
            G = G - sum(self.nu[i] * P for i, P in enumerate(self.phase_qc))
        self.G, self.shift = G, shift
        if shift is None:       # fixed centre: G − CᵀΩ̃C/σ² ⪰ 0
            self.constraints = [self.out.lmi(G, omega_t)] + cons
        else:                   # free centre: ‖Ã C z/σ + b̃‖² ≤ zᵀGz, Ã = σΩ^½ (omega_t), b̃ = shift
            k = net.n_out
            M = omega_t @ self.out.scaled_C() + cp.reshape(shift, (k, 1), order="C") @ lift.e[None, :]
            self.constraints = [cp.bmat([[G, M.T], [M, np.eye(k)]]) >> 0] + cons

    def update_phases(self, c_all: np.ndarray, lo_all: np.ndarray, hi_all: np.ndarray) -> None:
        """The branch constraints' matrices from every neuron's offset and bounds.

        A neuron fixed active has y ∈ [0, u]: y ≥ 0 and u − y ≥ 0; fixed inactive,
        y ∈ [l, 0]: y − l ≥ 0 and −y ≥ 0 (y = vᵀz). On the piece every product of two
        such functions is ≥ 0: the own pair is the phase, the cross pairs tie the
        branched neurons' halfspaces together (RLT products), which the S-procedure
        cannot derive from the single pairs.

        Each function is padded by PHASE_SLACK (relative to its bound range, plus an
        absolute floor for the offset's rounding): where a neuron is constant on the
        piece and sits on its bound, y − l came out −10⁻²¹, and the product normalised
        to O(1) became a false constraint (linear car, certificates missing 99.9 % of
        their own set)."""
        for P, M in zip(self.phase_qc, phase_forms(self.lift, self.branched, self.phase, self.pairs,
                                                   c_all, lo_all, hi_all)):
            P.value = M

    def violation(self, rho: float, cov: np.ndarray, hi: np.ndarray, d: np.ndarray) -> float:
        """A-posteriori check of the solver's point, made rigorous.

        With multipliers clipped to their cones the LMI matrix M (recomputed in
        numpy) satisfies zᵀMz ≥ λ_min‖z‖², so rᵀΩr ≤ 1 + η with
        η = max(0, −λ_min)·max‖z‖² over the state ellipsoid and the boxes
        x ∈ [0, u]. Ω/(1 + η) is then a valid certificate.
        """
        lift = self.lift
        tau = max(float(self.tau1.value), 0.0)
        phases = sum((max(float(nu), 0.0) * P.value for nu, P in
                      zip(np.atleast_1d(self.nu.value) if self.phase_qc else [], self.phase_qc)),
                     np.zeros((lift.N, lift.N)))
        if self.shift is None:
            form = self.out.form_value(self.out.omega(self.omega_t.value), d)
        else:
            C = self.out.C0.copy()
            C[:, lift.last] += d
            Mz = self.omega_t.value @ C / self.out.scale + np.outer(self.shift.value, lift.e)
            form = Mz.T @ Mz
        M = (np.outer(lift.e, lift.e) - tau * sym_embed(self.Qs.value, lift.E_s)
             - self.relu.matrix_value(self.mults) - phases - form)
        lam = np.linalg.eigvalsh(0.5 * (M + M.T))[0]
        z2 = 1.0 + rho * np.trace(cov) / lift.state_scale ** 2 + float(np.sum(hi ** 2))
        return max(0.0, -lam) * z2


class LemmaProgram:
    """Lemma 2 for one or more pieces of the state set (rows of ``codes``), one Ω for all.

    Objective log det Ω̃ − flat_reg·tr(Ω̃ S̃), the regulariser in whitened units:
    tr(Ω̃ S̃) = tr(Ω S), S the linearised image shape.
    """

    def __init__(self, net: ReluNet, codes: np.ndarray, scale: float, families, flat_reg: float,
                 free_centre: bool = False, parametric: bool = False):
        codes = np.atleast_2d(np.asarray(codes, np.int8))
        n, k = net.n_state, net.n_out
        self.Qs = cp.Parameter((n + 1, n + 1), name="Qs")
        self.omega_t, _ = variable((k, k), symmetric=True, name="Omega_scaled")
        self.shift = cp.Variable(k, name="shift") if free_centre else None
        # parametric: the output map is a parameter (quadratic.OutputForm), for nets whose last
        # layer changes between solves (online surrogates)
        self.pieces = [LemmaPiece(net, c, scale, families, self.omega_t, self.Qs, self.shift, parametric)
                       for c in codes]
        self.lift = self.pieces[0].lift
        self.shape_t = cp.Parameter((k, k), PSD=True, name="shape_scaled")   # free: its square root
        # free centre: omega_t is Ã = σΩ^½ and shape_t S̃^½, so log det Ã − √flat_reg·tr(Ã S̃^½)
        # has the fixed program's optimum for a flat set (Ω̃ = S̃⁻¹/flat_reg): with flat_reg
        # itself the flat semi-axes fell to flat_reg² of the image's, too thin for float64
        reg = np.sqrt(flat_reg) if free_centre else flat_reg
        obj = cp.log_det(self.omega_t) - reg * cp.trace(self.omega_t @ self.shape_t)
        self.problem = cp.Problem(cp.Maximize(obj), [c for p in self.pieces for c in p.constraints])
        self.compiled = Compiled(self.problem)


class _DirectPiece:
    """One piece's layout for `DirectLemma` (the cvxpy-free twin of LemmaPiece)."""

    def __init__(self, net: ReluNet, code: np.ndarray, scale: float, families):
        code = np.asarray(code, np.int8)
        self.lift = Lift(net, np.sign(code), with_state=True, with_action=False, state_scale=scale)
        self.pattern = self.lift.pattern
        self.branched = np.flatnonzero(np.abs(code) == BRANCHED)
        self.phase = np.sign(code[self.branched])
        self.relu = ReluQC(self.lift, families, parameters=False)
        self.pairs = branch_pairs(len(self.branched))


class DirectLemma:
    """`LemmaProgram` assembled straight into Clarabel for each call (sdp.direct): the same
    variables, constraints and objective, so a new pattern or piece set compiles nothing.

    Per piece: τ₁ ≥ 0, one multiplier per unstable neuron and ReLU family, ν ≥ 0 per branch
    product; shared Ω̃ (and the free centre's shift). `violation` re-evaluates each piece's
    LMI in numpy at the clipped multipliers, as LemmaPiece.violation does.
    """

    def __init__(self, net: ReluNet, codes: np.ndarray, scale: float, families, flat_reg: float,
                 free_centre: bool = False):
        self.pieces = [_DirectPiece(net, c, scale, families) for c in np.atleast_2d(np.asarray(codes, np.int8))]
        self.lift = self.pieces[0].lift
        self.free, self.k = free_centre, net.n_out
        self.reg = np.sqrt(flat_reg) if free_centre else flat_reg
        self.solvers = SolverCache()
        self.values = None

    def run(self, Qs, shape_t, scale, data, opts, salvage: bool):
        """data: per piece (c_all, lo_all, hi_all, d); returns (Solution, Ω̃ or None, shift or None)."""
        k, prog = self.k, ConeProgram()
        om = prog.var(k * (k + 1) // 2)
        shift = prog.var(k) if self.free else None
        B = sym_basis(k)
        self._built = []
        for piece, (c_all, lo_all, hi_all, d) in zip(self.pieces, data):
            lift, u = piece.lift, piece.pattern == UNSTABLE
            N, ee = lift.N, np.outer(lift.e, lift.e)
            S = sym_embed(Qs, lift.E_s)
            forms = piece.relu.forms(piece.relu.coefficients(c_all[u], lo_all[u], hi_all[u])) if piece.relu.families else []
            phases = phase_forms(lift, piece.branched, piece.phase, piece.pairs, c_all, lo_all, hi_all)
            tau = prog.var(1)
            mults = [(f, prog.var(lift.H), M) for f, M in forms]
            nu = prog.var(len(phases))
            G = [(tau, -S[None])] + [(c, -M) for _, c, M in mults] + ([(nu, -phases)] if len(phases) else [])
            C = lift.C0.copy()
            C[:, lift.last] += d
            pad = lambda M: np.pad(M, ((0, 0), (0, k), (0, k)))
            if self.free:          # [[G, Mᵀ], [M, I]] ⪰ 0, M = Ã C/σ + b̃ eᵀ
                Om = np.zeros((len(B), N + k, N + k))
                Om[:, N:, :N] = np.einsum("pab,bi->pai", B, C) / scale
                Sh = np.zeros((k, N + k, N + k))
                Sh[np.arange(k), N + np.arange(k), lift.last] = 1.0
                for X in (Om, Sh):
                    X[:, :N, N:] = X[:, N:, :N].transpose(0, 2, 1)
                const = pad(ee[None])[0]
                const[N:, N:] = np.eye(k)
                prog.lmi([(c, pad(M)) for c, M in G] + [(om, Om), (shift, Sh)], const)
            elif lift.H < OutputForm.SCHUR_FROM:   # G − CᵀΩ̃C/σ² ⪰ 0
                prog.lmi(G + [(om, -np.einsum("ai,pab,bj->pij", C, B, C) / scale ** 2)], ee)
            else:                                 # [[G, CᵀΩ̃/σ], [Ω̃C/σ, Ω̃]] ⪰ 0
                Om = np.zeros((len(B), N + k, N + k))
                Om[:, :N, N:] = np.einsum("ai,pab->pib", C, B) / scale
                Om[:, N:, :N] = Om[:, :N, N:].transpose(0, 2, 1)
                Om[:, N:, N:] = B
                prog.lmi([(c, pad(M)) for c, M in G] + [(om, Om)], pad(ee[None])[0])
            signed = [tau, nu] + [c for f, c, _ in mults if not f.equality]
            cols = np.concatenate(signed)
            prog.linear("nonneg", [(cols, np.eye(len(cols)))], 0.0, len(cols))
            self._built.append((piece, S, mults, phases, C, hi_all[u], tau, nu))
        prog.log_det(om, k)
        if self.reg:
            prog.minimise(om, self.reg * np.einsum("pab,ab->p", B, shape_t))
        large = self.free or any(piece.lift.H >= OutputForm.SCHUR_FROM for piece in self.pieces) or len(self.pieces) > 1
        sol = prog.solve(reusable_settings(large, **(opts or {})), self.solvers)
        if not sol.ok and not large:   # the reusable settings can stall where the defaults solve
            again = prog.solve(settings(**(opts or {})))
            sol = again if again.ok else sol
        keep = sol.ok or (salvage and sol.stalled and np.all(np.isfinite(sol.x)))
        self.values = sol.x if keep else None
        if not keep:
            return sol, None, None
        return sol, sym_value(sol.x[om], k), (sol.x[shift] if self.free else None)

    def violation(self, rho: float, cov: np.ndarray, scale: float) -> float:
        """max over pieces of η (LemmaPiece.violation) at the last run's point."""
        x, k = self.values, self.k
        om = sym_value(x[:k * (k + 1) // 2], k)
        shift = x[k * (k + 1) // 2:k * (k + 1) // 2 + k] if self.free else None
        eta = 0.0
        for piece, S, mults, phases, C, hi, tau, nu in self._built:
            lift = piece.lift
            M = np.outer(lift.e, lift.e) - max(float(x[tau][0]), 0.0) * S
            for f, c, F in mults:
                mu = x[c] if f.equality else np.maximum(x[c], 0.0)
                M -= np.einsum("i,ipq->pq", mu, F)
            if len(phases):
                M -= np.einsum("i,ipq->pq", np.maximum(x[nu], 0.0), phases)
            if shift is None:
                M -= C.T @ (om / scale ** 2) @ C
            else:
                Mz = om @ C / scale + np.outer(shift, lift.e)
                M -= Mz.T @ Mz
            lam = np.linalg.eigvalsh(0.5 * (M + M.T))[0]
            z2 = 1.0 + rho * np.trace(cov) / lift.state_scale ** 2 + float(np.sum(hi ** 2))
            eta = max(eta, max(0.0, -lam) * z2)
        return eta
