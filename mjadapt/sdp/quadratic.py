"""Quadratic constraints over the lifted vector z = [u; a; x_U; 1].

One description of every valid quadratic constraint (QC) serves both kinds of
program: the S-procedure programs (Lemma 2, Theorem 1) add Σ μ_j M_j, the
lifted (moment) SDP imposes tr(M_j P) ≥ 0.

Coordinates.
* u = (s − μ_s)/σ_s: the state block is centred and scaled, so the state set is
  Q_s(0, Σ/σ_s², ρ) (docs/design.md §3 formula with μ = 0) and μ_s only enters constant
  offsets. Large state means (car positions) and tiny covariances stay out of
  the solver data. σ_s (state_scale) is fixed per compiled program: a power of
  √10 near the largest semi-axis of the state set (see `state_scale`).
* The state block can be dropped (observed state), the action block too (action
  fixed); they are then folded into those offsets.
* x_U holds only the *unstable* neurons (pre-activation bounds straddle 0).
  Stable neurons are substituted exactly: x = y (l ≥ 0) or x = 0 (u ≤ 0). This
  is the "identity / zero" treatment of docs/design.md §3 done by elimination instead of
  multipliers: multipliers would have to grow without bound to pin a stable
  neuron (slow, inaccurate interior-point solves), and the eliminated program is
  smaller. The maps therefore depend on the stability *pattern*; the programs
  are compiled once per pattern (see solve.ProgramCache) and, within a pattern,
  everything that changes per step is a cp.Parameter (DPP).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
from scipy.stats import chi2

from .bounds import regularised_cov
from .network import ReluNet

ACTIVE, UNSTABLE, INACTIVE = 1, 0, -1
BRANCHED = 2   # ±BRANCHED: an unstable neuron whose phase a branch piece fixes (sign: the phase)


def chi2_radius(p: float, n: int) -> float:
    """ρ of Lemma 1: s ∈ E(μ, ρΣ) with probability p (the paper's Γ⁻¹ formula is garbled)."""
    return float(chi2.ppf(p, n))


def state_qc(mean: np.ndarray, cov: np.ndarray, rho: float, eps: float = 1e-9) -> np.ndarray:
    """Q_s with [s;1]ᵀQ_s[s;1] ≥ 0 ⇔ s ∈ E(mean, rho Σ), scaled to max |entry| = 1.

    The scaling is free: Q_s always multiplies a multiplier τ₁ ≥ 0 or sits in
    tr(Q_s P) ≥ 0. Σ is regularised (bounds.regularised_cov) before inverting.
    """
    mean = np.asarray(mean, float).reshape(-1)
    inv = np.linalg.inv(regularised_cov(cov, eps))
    inv = 0.5 * (inv + inv.T)
    g = inv @ mean
    q = np.block([[-inv, g[:, None]], [g[None, :], np.array([[rho - mean @ g]])]]) / rho
    return q / np.abs(q).max()


def state_scale(cov: np.ndarray, rho: float) -> tuple[int, float]:
    """(bin, σ_s): σ_s = 10^(bin/2) within a factor √10 of the largest box half-width."""
    half = np.sqrt(rho * max(float(np.max(np.diag(cov))), 1e-300))
    b = int(np.round(2 * np.log10(half)))
    return b, 10.0 ** (b / 2)


def stability(bounds: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Per-neuron pattern: ACTIVE (l ≥ 0), INACTIVE (u ≤ 0) or UNSTABLE."""
    lo = np.concatenate([b[0] for b in bounds])
    hi = np.concatenate([b[1] for b in bounds])
    return np.where(lo >= 0, ACTIVE, np.where(hi <= 0, INACTIVE, UNSTABLE)).astype(np.int8)


class Lift:
    """Layout and constant maps of z for one network, block choice, stability pattern
    and state scale (z's state block is u = (s − μ_s)/σ_s).

    Pre-activations of unstable neurons: y_U = L z + c; network output:
    μ_NN = C0 z + d0. The offsets (c, d0) are computed per step by `offsets`.
    """

    def __init__(self, net: ReluNet, pattern: np.ndarray, with_state: bool = True,
                 with_action: bool = True, state_scale: float = 1.0):
        self.net, self.pattern = net, np.asarray(pattern, np.int8)
        self.state_scale = state_scale
        self.with_state, self.with_action = with_state, with_action
        n, m = net.n_state, net.n_action
        self.ns, self.na = (n if with_state else 0), (m if with_action else 0)
        self.unstable = self.pattern == UNSTABLE
        self.H = int(self.unstable.sum())
        self.N = self.ns + self.na + self.H + 1
        self.last = self.N - 1
        self.idx_s = np.arange(self.ns)
        self.idx_a = self.ns + np.arange(self.na)
        self.idx_x = self.ns + self.na + np.arange(self.H)
        N = self.N
        # Linear part of every layer's pre-activation y_k = Lk z + ck, as in `offsets`.
        w0 = net.weights[0]
        Lk = np.zeros((w0.shape[0], N))
        if with_state:
            Lk[:, self.idx_s] = w0[:, :n] * state_scale
        if with_action:
            Lk[:, self.idx_a] = w0[:, n:]
        L_rows, start, ux, Sk = [], 0, 0, None
        for k, size in enumerate(net.hidden_sizes):
            pat = self.pattern[start:start + size]
            L_rows.append(Lk)
            Sk = np.zeros((size, N))  # x_k = Sk z + tk
            Sk[pat == ACTIVE] = Lk[pat == ACTIVE]
            iu = np.flatnonzero(pat == UNSTABLE)
            Sk[iu, self.idx_x[ux:ux + len(iu)]] = 1.0
            ux += len(iu)
            start += size
            Lk = net.weights[k + 1] @ Sk
        # every neuron's pre-activation row (stable ones too: branch constraints use them)
        self.L_all = np.vstack(L_rows) if L_rows else np.zeros((0, N))
        self.L = self.L_all[self.unstable]
        self.C0 = Lk  # after the loop: the output layer's linear part
        self.S_last = Sk  # x_L = S_last z + t_L: so C0 = W_L S_last for any last layer W_L
        self.X = np.zeros((self.H, N))
        self.X[np.arange(self.H), self.idx_x] = 1.0
        self.e = np.zeros(N)
        self.e[self.last] = 1.0
        self.E_s = self._selector(self.idx_s)  # z -> [u; 1]
        self.E_a = self._selector(self.idx_a)  # z -> [a; 1]

    def _selector(self, idx: np.ndarray) -> np.ndarray:
        e = np.zeros((len(idx) + 1, self.N))
        e[np.arange(len(idx)), idx] = 1.0
        e[-1, self.last] = 1.0
        return e

    def offsets(self, state_mean: np.ndarray, action: np.ndarray | None = None,
                net: ReluNet | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(c, d0): constants of y_U and of μ_NN, given the state mean (and fixed action).

        ``net``: a net with this lift's weights but other biases (the maps L, C0 do not
        depend on biases, so one compiled program serves both)."""
        c_all, d0 = self.all_offsets(state_mean, action, net)
        return c_all[self.unstable], d0

    def all_offsets(self, state_mean: np.ndarray, action: np.ndarray | None = None,
                    net: ReluNet | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Like `offsets`, with the constants of every neuron's pre-activation (y = L_all z + c)."""
        net = self.net if net is None else net
        n = net.n_state
        w0 = net.weights[0]
        ck = net.biases[0] + w0[:, :n] @ np.asarray(state_mean, float).reshape(-1)
        if not self.with_action:
            ck = ck + w0[:, n:] @ np.asarray(action, float).reshape(-1)
        c_rows, start = [], 0
        for k, size in enumerate(net.hidden_sizes):
            pat = self.pattern[start:start + size]
            c_rows.append(ck)
            tk = np.where(pat == ACTIVE, ck, 0.0)
            start += size
            ck = net.weights[k + 1] @ tk + net.biases[k + 1]
        return np.concatenate(c_rows), ck


@dataclass
class Family:
    """One QC per unstable neuron i:
    q_i(z) = Σ_t a_t,i (R_t z)_i (S_t z)_i + Σ_t b_t,i (T_t z)_i + c_i, q_i = 0 or q_i ≥ 0.
    R, S, T are constant; the coefficients are named vectors that ReluQC stores
    as rows of one cp.Parameter, so a multiplier meets one parameter row (DPP).
    """

    name: str
    equality: bool
    quad: list = field(default_factory=list)  # (R, S, coefficient name)
    lin: list = field(default_factory=list)  # (T, coefficient name)
    const: str | None = None

    def slots(self) -> list[str]:
        return [a for *_, a in self.quad] + [b for _, b in self.lin] + ([self.const] if self.const else [])

    def matrix(self, mu, par: list, lift: Lift, xp=cp):
        """Σ_i μ_i M_i (not symmetrised) for the S-procedure; par: one coefficient per slot.

        xp = cp builds the cvxpy expression (par: Parameters); xp = np evaluates
        it on values (par: arrays), for a-posteriori checks of a solution.
        """
        it = iter(par)
        terms = [R.T @ xp.diag(xp.multiply(next(it), mu)) @ S for R, S, _ in self.quad]
        ecol = lift.e[:, None]
        if self.lin:
            row = sum(xp.multiply(next(it), mu) @ T for T, _ in self.lin)
            terms.append(0.5 * ecol @ xp.reshape(row, (1, lift.N), order="C"))
            terms.append(0.5 * xp.reshape(row, (lift.N, 1), order="C") @ ecol.T)
        if self.const:
            terms.append(xp.sum(xp.multiply(next(it), mu)) * (ecol @ ecol.T))
        return sum(terms)

    def lifted(self, P: cp.Expression, p: cp.Expression, par: list) -> cp.Expression:
        """(tr(M_i P))_i: the QC evaluated on the moment matrix P (p = P[:, last])."""
        it = iter(par)
        terms = [cp.multiply(next(it), cp.sum(cp.multiply(R @ P, S), axis=1)) for R, S, _ in self.quad]
        terms += [cp.multiply(next(it), T @ p) for T, _ in self.lin]
        if self.const:
            terms.append(next(it))
        return sum(terms)


class ReluQC:
    """DeepSDP ReLU constraints on the unstable neurons, tightened by their bounds.

    For y ∈ [l, u], l < 0 < u, x = relu(y) ∈ [0, u], g = αy + β − x with the
    triangle's upper edge α = u/(u − l), β = −lu/(u − l):
      lambda  x(x − y) = 0 (free)      nu    x − y ≥ 0       eta   x ≥ 0
      tri     g ≥ 0                    xcut  x(u − x) ≥ 0    ycut  (y − l)(u − y) ≥ 0
      xtri    x·g ≥ 0                  dtri  (x − y)·g ≥ 0
    All are valid on the ReLU graph restricted to the bounds, so any subset is
    sound; `families` picks one (see CERT_FAMILIES in certificate.py).
    """

    ALL = ("lambda", "nu", "eta", "tri", "xcut", "ycut", "xtri", "dtri")

    def __init__(self, lift: Lift, families: tuple[str, ...] = ALL, parameters: bool = True):
        """parameters=False: only the families and `coefficients` (no cvxpy objects, for
        programs assembled without cvxpy)."""
        self.lift = lift
        H = lift.H
        X, L = lift.X, lift.L
        D = X - L
        fams = [
            Family("lambda", True, quad=[(X, D, "one")], lin=[(X, "negc")]),
            Family("nu", False, lin=[(D, "one")], const="negc"),
            Family("eta", False, lin=[(X, "one")]),
            Family("tri", False, lin=[(L, "alpha"), (X, "mone")], const="beta"),
            Family("xcut", False, quad=[(X, X, "mone")], lin=[(X, "hi")]),
            Family("ycut", False, quad=[(L, L, "mone")], lin=[(L, "q1")], const="q0"),
            Family("xtri", False, quad=[(X, L, "alpha"), (X, X, "mone")], lin=[(X, "beta")]),
            Family("dtri", False, quad=[(X, L, "alpha1"), (X, X, "mone"), (L, L, "negalpha")],
                   lin=[(X, "beta_c"), (L, "negbeta_ac")], const="negcbeta"),
        ]
        self.families = [f for f in fams if f.name in families] if H else []
        # One Parameter holds every coefficient row (setting values is cvxpy's per-call cost).
        self.slots = [k for f in self.families for k in f.slots()]
        if not parameters:
            return
        self.coef = cp.Parameter((max(len(self.slots), 1), max(H, 1)), name="relu_coef")
        rows = iter(range(len(self.slots)))
        self.par = [[self.coef[next(rows)] for _ in f.slots()] for f in self.families]

    def update(self, c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        """Parameter values from the offsets c and the unstable neurons' bounds."""
        if not self.families:
            return
        self.coef.value = self.coefficients(c, lo, hi)

    def coefficients(self, c: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(slots, H) coefficient rows from the offsets c and the unstable neurons' bounds."""
        alpha = hi / (hi - lo)
        bp = alpha * c - lo * hi / (hi - lo)  # g = α(Lz) + bp − x
        coef = {
            "one": np.ones_like(c), "mone": -np.ones_like(c), "negc": -c,
            "alpha": alpha, "beta": bp, "hi": hi,
            "q1": lo + hi - 2 * c, "q0": -(c - lo) * (c - hi),
            "alpha1": alpha + 1.0, "negalpha": -alpha, "beta_c": bp + c,
            "negbeta_ac": -bp - c * alpha, "negcbeta": -c * bp,
        }
        # Each QC may be scaled by any positive number (its multiplier absorbs it):
        # dividing by the neuron's squared bound keeps the solver data O(1).
        norm = 1.0 / np.maximum(hi - lo, 1e-12) ** 2
        return np.stack([coef[k] * norm for k in self.slots])

    def forms(self, coef: np.ndarray) -> list[tuple["Family", np.ndarray]]:
        """Per family, the (H, N, N) symmetric matrices M_i with q_i(z) = zᵀM_i z at the
        coefficient rows ``coef``: the lifted programs impose ⟨M_i, P⟩ (= or ≥) 0, the
        S-procedure ones subtract Σ μ_i M_i (the same matrices as `matrix`, symmetrised)."""
        lift, rows = self.lift, iter(coef)
        e = np.broadcast_to(lift.e, (lift.H, lift.N))
        out = []
        for f in self.families:
            M = np.zeros((lift.H, lift.N, lift.N))
            for R, S, _ in f.quad:
                M += next(rows)[:, None, None] * sym_outer(R, S)
            for T, _ in f.lin:
                M += next(rows)[:, None, None] * sym_outer(T, e)
            if f.const:
                M[:, lift.last, lift.last] += next(rows)
            out.append((f, M))
        return out

    def multipliers(self) -> list[cp.Variable]:
        """One multiplier vector per family (signs: `sign_constraints`)."""
        return [cp.Variable(self.lift.H, name=f"mu_{f.name}") for f in self.families]

    def sign_constraints(self, mults: list[cp.Variable]) -> list[cp.Constraint]:
        """Free multipliers for equalities, ≥ 0 for inequalities."""
        return [mu >= 0 for f, mu in zip(self.families, mults) if not f.equality]

    def matrix(self, mults: list[cp.Variable]) -> cp.Expression | float:
        """M_φ: zᵀM_φz ≥ 0 for every z consistent with the network and the bounds."""
        if not self.families:
            return 0.0
        m = sum(f.matrix(mu, ps, self.lift) for f, mu, ps in zip(self.families, mults, self.par))
        return 0.5 * (m + m.T)

    def matrix_value(self, mults: list[cp.Variable]) -> np.ndarray:
        """M_φ at the solver's multipliers, clipped to their sign constraints."""
        m = np.zeros((self.lift.N, self.lift.N))
        for f, mu, ps in zip(self.families, mults, self.par):
            v = mu.value if f.equality else np.maximum(mu.value, 0.0)
            m = m + f.matrix(v, [p.value for p in ps], self.lift, xp=np)  # p: slice of coef
        return 0.5 * (m + m.T)

    def lifted_constraints(self, P: cp.Expression, p: cp.Expression) -> list[cp.Constraint]:
        """The same QCs on a moment matrix: tr(M_i P) (=|≥) 0."""
        out = []
        for f, ps in zip(self.families, self.par):
            v = f.lifted(P, p, ps)
            out.append(v == 0 if f.equality else v >= 0)
        return out


def sym_outer(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Batched sym(u vᵀ) = (u vᵀ + v uᵀ)/2 for rows u, v (k, N) -> (k, N, N)."""
    o = u[:, :, None] * v[:, None, :]
    return 0.5 * (o + o.transpose(0, 2, 1))


def unstable_bounds(bounds: list[tuple[np.ndarray, np.ndarray]], pattern: np.ndarray):
    """(lo, hi) restricted to the unstable neurons, in z order."""
    lo = np.concatenate([b[0] for b in bounds])
    hi = np.concatenate([b[1] for b in bounds])
    u = pattern == UNSTABLE
    return lo[u], hi[u]


def sym_embed(block: cp.Expression, E: np.ndarray) -> cp.Expression:
    """Eᵀ B E: a quadratic form on a sub-vector of z, as a form on z."""
    return E.T @ block @ E


class OutputForm:
    """CᵀΩC for C z = μ_NN − target = −r (so −M_out = CᵀΩC − eeᵀ), linear in Ω and DPP.

    C = [C0 | d], d = d0 − target; parameter products are precomputed.
    Ω = Ω̃/σ² with σ the residual scale (bounds.residual_scale): the solver sees
    Ω̃ = O(1), which saves interior-point iterations.
    """

    def __init__(self, lift: Lift, parametric: bool = False):
        k = lift.net.n_out
        self.lift = lift
        self.inv_s2 = cp.Parameter(nonneg=True, name="inv_scale2")  # 1/σ²
        self.d_s = cp.Parameter(k, name="d_scaled")  # d/σ²
        self.dd_s = cp.Parameter((k, k), name="dd_scaled")  # ddᵀ/σ²
        self.inv_s = cp.Parameter(nonneg=True, name="inv_scale")  # 1/σ
        self.d_s1 = cp.Parameter(k, name="d_scaled1")  # d/σ
        self.scale = 1.0
        # parametric: C0 is a parameter too (C0/σ), set per solve from the net's current last
        # layer (set_output), so that one compiled program serves every last layer (online
        # surrogates); the LMI is then always the Schur form, the DPP one
        self.parametric = parametric
        self.C0 = lift.C0
        self.C0_s = cp.Parameter((k, lift.N), name="C0_scaled") if parametric else None

    def set_output(self, last_weights: np.ndarray) -> None:
        """Parametric forms: the output map of a net whose last layer is ``last_weights``
        (its hidden layers those of the lift's net); call before ``update``."""
        if not self.parametric:
            raise ValueError("set_output needs OutputForm(parametric=True)")
        self.C0 = np.asarray(last_weights, float) @ self.lift.S_last

    def scaled_C(self) -> cp.Expression:
        """C/σ = [C0 | d]/σ as an expression of the parameters."""
        k = self.lift.net.n_out
        C0 = self.C0_s if self.parametric else self.inv_s * self.lift.C0
        return C0 + cp.reshape(self.d_s1, (k, 1), order="C") @ self.lift.e[None, :]

    def update(self, d: np.ndarray, scale: float) -> None:
        self.scale = scale
        if self.parametric:
            self.C0_s.value = self.C0 / scale
        self.inv_s2.value = 1.0 / scale ** 2
        self.d_s.value = d / scale ** 2
        self.dd_s.value = np.outer(d, d) / scale ** 2
        self.inv_s.value = 1.0 / scale
        self.d_s1.value = d / scale

    SCHUR_FROM = 20  # unstable neurons; measured crossover on random nets

    def lmi(self, G: cp.Expression, omega_t: cp.Variable) -> cp.Constraint:
        """G − CᵀΩC ⪰ 0, directly (small programs) or as a Schur complement.

        [[G, (C/σ)ᵀΩ̃], [Ω̃C/σ, Ω̃]] ⪰ 0 is bigger, but C's coupling of all
        last-layer neurons moves into k extra rows: for one hidden layer the
        aggregate sparsity is an arrow (cliques {u, a, 1, r} ∪ {x_i}) that
        Clarabel's chordal decomposition splits; from SCHUR_FROM unstable neurons
        on it is faster (10× at 41), below it slower.
        """
        if self.lift.H < self.SCHUR_FROM and not self.parametric:
            return G - self.form(omega_t) >> 0
        CtO = self.scaled_C().T @ omega_t
        return cp.bmat([[G, CtO], [CtO.T, omega_t]]) >> 0

    def form(self, omega_t: cp.Variable) -> cp.Expression:
        lift, k = self.lift, self.lift.net.n_out
        e = lift.e[:, None]
        cross = lift.C0.T @ (omega_t @ cp.reshape(self.d_s, (k, 1), order="C"))  # C0ᵀΩd
        return (self.inv_s2 * (lift.C0.T @ omega_t @ lift.C0) + cross @ e.T + e @ cross.T
                + cp.trace(omega_t @ self.dd_s) * (e @ e.T))

    def omega(self, omega_t: np.ndarray) -> np.ndarray:
        return omega_t / self.scale ** 2

    def weighted(self) -> cp.Expression:
        """CᵀWC/σ² with the residual weight W a parameter (the path objective's local model),
        DPP: its parameters are W/σ², Wd/σ² and dᵀWd/σ² (set by :meth:`update_weight`)."""
        lift, k = self.lift, self.lift.net.n_out
        self.W_s = cp.Parameter((k, k), name="weight_scaled")
        self.Wd_s = cp.Parameter(k, name="weight_d_scaled")
        self.dWd_s = cp.Parameter(name="d_weight_d_scaled")
        e = lift.e[:, None]
        cross = lift.C0.T @ cp.reshape(self.Wd_s, (k, 1), order="C")
        return lift.C0.T @ self.W_s @ lift.C0 + cross @ e.T + e @ cross.T + self.dWd_s * (e @ e.T)

    def update_weight(self, weight: np.ndarray, d: np.ndarray, scale: float) -> None:
        self.W_s.value = weight / scale ** 2
        self.Wd_s.value = weight @ d / scale ** 2
        self.dWd_s.value = float(d @ weight @ d) / scale ** 2

    def form_value(self, omega: np.ndarray, d: np.ndarray) -> np.ndarray:
        """CᵀΩC computed directly from C = [C0 | d] (an independent check of `form`)."""
        C = self.C0.copy()
        C[:, self.lift.last] += d
        return C.T @ omega @ C
