"""Cone programs written straight into Clarabel: no cvxpy between a step and the solver.

A program is a list of variable blocks and of constraint groups, each group an affine map
of x into one cone (s = b − A x ∈ K, Clarabel's form). The LMI groups take the matrices
of M(x) = M₀ + Σ_j x_j M_j and store svec(M) (Clarabel's PSD triangle: the upper triangle
column by column, off-diagonals × √2), so building a step's program is a few numpy
products; a new ReLU stability pattern or branch piece costs no compilation (cvxpy took
10–1500 ms to compile each, mjadapt.profile).

Reuse across steps (`SolverCache`): Clarabel is an interior-point solver and takes no
warm start, but `DefaultSolver.update` keeps its set-up (the KKT's symbolic factorisation,
equilibration structure) when the data keep their sparsity pattern. It refuses updates
while presolve, chordal decomposition or dropped structural zeros changed the problem, so
a reused solver runs with those off, and is reused only for the same pattern (A's
non-zeros: the same program structure nearly always has the same).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache

import clarabel
import numpy as np
import scipy.sparse as sp

# Clarabel's statuses in cvxpy's words (cvxpy's CLARABEL.STATUS_MAP), which the callers report.
STATUS = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate",
          "PrimalInfeasible": "infeasible", "AlmostPrimalInfeasible": "infeasible_inaccurate",
          "DualInfeasible": "unbounded", "AlmostDualInfeasible": "unbounded_inaccurate",
          "MaxIterations": "user_limit", "MaxTime": "user_limit",
          "NumericalError": "solver_error", "InsufficientProgress": "solver_error"}
OK = ("optimal", "optimal_inaccurate")
STALLED = ("InsufficientProgress", "MaxIterations", "MaxTime")


@lru_cache(maxsize=None)
def svec_indices(N: int):
    """(rows i, cols j, weights) of svec on an N×N matrix: i ≤ j, column by column.
    Cached and read-only: every program of every step asks for the same few sizes."""
    c, r = np.tril_indices(N)          # lower triangle by rows = upper triangle by columns
    return _frozen(c), _frozen(r), _frozen(np.where(r == c, 1.0, np.sqrt(2.0)))


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def svec(M: np.ndarray) -> np.ndarray:
    """svec over the last two axes (batched)."""
    i, j, w = svec_indices(M.shape[-1])
    return M[..., i, j] * w


@lru_cache(maxsize=None)
def sym_basis(k: int) -> np.ndarray:
    """(k(k+1)/2, k, k): a symmetric matrix's entries (i ≤ j, svec order) as free variables,
    S = Σ s_ij B_ij with S_ij = S_ji = s_ij (no √2: the variable is the entry itself).
    Cached and read-only."""
    i, j, _ = svec_indices(k)
    B = np.zeros((len(i), k, k))
    B[np.arange(len(i)), i, j] = 1.0
    B[np.arange(len(i)), j, i] = 1.0
    return _frozen(B)


@lru_cache(maxsize=None)
def _log_det_blocks(k: int):
    """svec'd coefficient blocks of [[D, Z], [Zᵀ, S]] for ConeProgram.log_det (cached per k):
    Z_ab (a ≤ b) at [a, k + b] and [k + b, a], D_aa = Z_aa; S's entries in the lower right."""
    nz = k * (k + 1) // 2
    i, j, _ = svec_indices(k)
    Bz = np.zeros((nz, 2 * k, 2 * k))
    for p, (a, b) in enumerate(zip(i, j)):
        Bz[p, a, k + b] = Bz[p, k + b, a] = 1.0
        if a == b:
            Bz[p, a, a] = 1.0
    Bs = np.zeros((nz, 2 * k, 2 * k))
    Bs[:, k:, k:] = sym_basis(k)
    return _frozen(svec(Bz)), _frozen(svec(Bs)), _frozen(svec(np.zeros((2 * k, 2 * k))))


def sym_value(x: np.ndarray, k: int) -> np.ndarray:
    """The symmetric matrix whose entries (sym_basis order) are x."""
    i, j, _ = svec_indices(k)
    S = np.zeros((k, k))
    S[i, j] = x
    S[j, i] = x
    return S


@dataclass
class Solution:
    status: str          # cvxpy's words (STATUS)
    raw: str             # Clarabel's
    ok: bool
    stalled: bool        # stopped short (InsufficientProgress, MaxIterations, MaxTime)
    x: np.ndarray
    solver_ms: float
    iterations: int


class ConeProgram:
    """min qᵀx over blocks of x, s.t. groups s = b − A x in Clarabel's cones (in order added)."""

    def __init__(self):
        self.n = 0
        self.q: dict[int, float] = {}
        self.groups = []      # (kind, dim, cols (index array), block (m × len(cols)), b (m))

    def var(self, size: int) -> np.ndarray:
        idx = np.arange(self.n, self.n + size)
        self.n += size
        return idx

    def minimise(self, cols, coef) -> None:
        for c, v in zip(np.atleast_1d(cols), np.atleast_1d(np.asarray(coef, float))):
            self.q[int(c)] = self.q.get(int(c), 0.0) + float(v)

    def _group(self, kind, dim, terms, const, m):
        cols = np.unique(np.concatenate([np.asarray(c, np.int64) for c, _ in terms])) if terms else \
            np.zeros(0, np.int64)
        block = np.zeros((m, len(cols)))
        for c, rows in terms:   # rows: (len(c), m), the coefficients of each variable
            block[:, np.searchsorted(cols, c)] -= np.asarray(rows, float).T
        b = np.empty(m)
        b[:] = const
        self.groups.append((kind, dim, cols, block, b))

    def linear(self, kind: str, terms, const, m: int) -> None:
        """m rows const + Σ coef·x ∈ kind ('zero' or 'nonneg'): terms = [(cols, (len(cols), m))]."""
        self._group(kind, m, terms, const, m)

    def soc(self, terms, const, m: int) -> None:
        """(t; w) = const + Σ coef·x with ‖w‖ ≤ t (m rows, the first is t)."""
        self._group("soc", m, terms, const, m)

    def exp(self, terms, const) -> None:
        """(u, v, w) = const + Σ coef·x with v·exp(u/v) ≤ w."""
        self._group("exp", 3, terms, const, 3)

    def lmi(self, terms, const: np.ndarray) -> None:
        """M₀ + Σ_j x_j M_j ⪰ 0: terms = [(cols, (len(cols), N, N) matrices)], const M₀ (N×N)."""
        N = const.shape[0]
        self._group("psd", N, [(c, svec(np.asarray(M, float))) for c, M in terms], svec(const),
                    N * (N + 1) // 2)

    def log_det(self, cols: np.ndarray, k: int) -> None:
        """Maximise log det S for S the symmetric matrix of the variables ``cols`` (sym_basis
        order), as cvxpy canonicalises log_det: [[D, Z], [Zᵀ, S]] ⪰ 0 with Z upper triangular,
        D = diag(Z), and t_i ≤ log Z_ii (exponential cones); the objective gains −Σ t_i."""
        nz = k * (k + 1) // 2
        z, t = self.var(nz), self.var(k)
        i, j, _ = svec_indices(k)
        Bz, Bs, zero = _log_det_blocks(k)
        self._group("psd", 2 * k, [(z, Bz), (cols, Bs)], zero, len(zero))
        diag = z[np.flatnonzero(i == j)]
        for a in range(k):                          # (t_a, 1, Z_aa) ∈ K_exp
            self.exp([(t[a:a + 1], np.array([[1.0, 0.0, 0.0]])), (diag[a:a + 1], np.array([[0.0, 0.0, 1.0]]))],
                     np.array([0.0, 1.0, 0.0]))
        self.minimise(t, -np.ones(k))

    def data(self):
        """(P, q, A, b, cones, key): Clarabel's data; key names the sparsity pattern."""
        rows, cols, vals, b, cones, r0 = [], [], [], [], [], 0
        for kind, dim, c, block, const in self.groups:
            rr, cc = np.nonzero(block)       # explicit zeros would cost fill in the factorisation
            rows.append(rr + r0)
            cols.append(c[cc])
            vals.append(block[rr, cc])
            b.append(const)
            cones.append(_cone(kind, dim))
            r0 += block.shape[0]
        A = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(r0, self.n)) if rows else sp.csc_matrix((0, self.n))
        A.sum_duplicates()
        q = np.zeros(self.n)
        for c, v in self.q.items():
            q[c] = v
        key = (self.n, tuple((k, d) for k, d, *_ in self.groups), A.indptr.tobytes(), A.indices.tobytes())
        return sp.csc_matrix((self.n, self.n)), q, A, np.concatenate(b) if b else np.zeros(0), cones, key

    def solve(self, settings, cache: "SolverCache | None" = None) -> Solution:
        P, q, A, b, cones, key = self.data()
        t0 = time.perf_counter()
        if cache is not None:
            sol = cache.solve(key, P, q, A, b, cones, settings)
        else:
            sol = _clarabel(P, q, A, b, cones, settings)
        raw = str(sol.status)
        status = STATUS.get(raw, "solver_error")
        ms = 1e3 * sol.solve_time if sol.solve_time else 1e3 * (time.perf_counter() - t0)
        return Solution(status, raw, status in OK, raw in STALLED, np.asarray(sol.x, float), ms,
                        int(sol.iterations))


def _clarabel(P, q, A, b, cones, settings):
    return clarabel.DefaultSolver(P, q, A, b, cones, settings).solve()


def _cone(kind: str, dim: int):
    if kind == "zero":
        return clarabel.ZeroConeT(dim)
    if kind == "nonneg":
        return clarabel.NonnegativeConeT(dim)
    if kind == "soc":
        return clarabel.SecondOrderConeT(dim)
    if kind == "exp":
        return clarabel.ExponentialConeT()
    return clarabel.PSDTriangleConeT(dim)


def settings(**opts) -> clarabel.DefaultSettings:
    """Clarabel's settings, quiet and single-threaded (measured 1.5–2× faster than its two
    threads on the 2-core machine), updated by ``opts``."""
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.max_threads = 1
    for k, v in opts.items():
        if not hasattr(s, k):
            raise ValueError(f"unknown Clarabel setting {k!r}")
        setattr(s, k, v)
    return s


# Settings under which Clarabel accepts data updates (SolverCache): for the small LMIs of the
# car-sized programs, where chordal decomposition has nothing to split, measured 0.82x the
# fresh solver's time on the car's Theorem 1 steps (profile --theorem1 inputs).
REUSABLE = {"presolve_enable": False, "chordal_decomposition_enable": False}


def reusable_settings(large: bool, **opts) -> clarabel.DefaultSettings:
    """Settings of a program solved step after step: updatable unless ``large`` (an LMI
    that chordal decomposition splits, e.g. the Schur form's arrow; OutputForm.lmi)."""
    return settings(**({} if large else REUSABLE), **opts)


class SolverCache:
    """The last Clarabel solver per sparsity pattern, updated in place when it allows it."""

    def __init__(self, max_size: int = 16):
        self.max_size = max_size
        self._solvers: dict = {}
        self.reused = self.built = 0

    def solve(self, key, P, q, A, b, cones, settings):
        solver = self._solvers.pop(key, None)
        if solver is not None and solver.is_data_update_allowed():
            solver.update(q=q, A=A, b=b)
            self.reused += 1
        else:
            solver = clarabel.DefaultSolver(P, q, A, b, cones, settings)
            self.built += 1
        if len(self._solvers) >= self.max_size:
            self._solvers.pop(next(iter(self._solvers)))
        self._solvers[key] = solver
        return solver.solve()
