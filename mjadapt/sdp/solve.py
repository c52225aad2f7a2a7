"""Solving compiled cvxpy programs with Clarabel: guarded, timed, and fast.

`Compiled.run` solves through the problem's parametric cone program (cvxpy's
DPP compilation) without cvxpy on the per-solve path: `ConeData` turns cvxpy's
parameter -> data tensor into one fixed sparsity pattern of Clarabel's
(q, A, b), assembled once per program, so a solve is one sparse mat-vec, a
Clarabel call and a copy of x into the variables. That skips cvxpy's per-call
chain inversion and its CSC rebuilding (measured in mjadapt.profile).
Variables must carry no attributes (use `variable`), so that they map 1:1 onto
Clarabel's x; anything unexpected falls back to `problem.solve`.
tests/test_speed.py checks the direct path against `problem.solve`.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from cvxpy.lin_ops.lin_op import CONSTANT_ID
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL, dims_to_solver_cones

from .bounds import regularised_cov

OK_STATUSES = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


@dataclass
class SdpResult:
    """Outcome of an action-selecting program (PaperSDP, LiftedSDP)."""

    action: np.ndarray | None
    omega: np.ndarray | None  # certified residual set {rᵀΩr ≤ 1}, when the program has one
    status: str
    ok: bool
    solve_ms: float  # whole call
    solver_ms: float  # Clarabel's own time
    reason: str = ""
    extra: dict = field(default_factory=dict)


@dataclass
class Outcome:
    status: str
    ok: bool
    solver_ms: float
    reason: str
    salvaged: bool = False  # not ok, but the solver's last point was stored (see Compiled.run)


def run(problem: cp.Problem, solver_opts: dict | None) -> Outcome:
    """Solve with Clarabel. ok only for optimal(_inaccurate); the caller checks values."""
    try:
        with warnings.catch_warnings():  # "solution may be inaccurate": reported via status
            warnings.simplefilter("ignore")
            problem.solve(solver=cp.CLARABEL, ignore_dpp=False, **(solver_opts or {}))
    except Exception as exc:  # solver errors, numerical failures, bad options
        return Outcome("exception", False, float("nan"), f"{type(exc).__name__}: {exc}")
    stats = problem.solver_stats
    solver_ms = 1e3 * stats.solve_time if stats is not None and stats.solve_time is not None else float("nan")
    status = str(problem.status)
    if status not in OK_STATUSES:
        return Outcome(status, False, solver_ms, f"solver status {status}")
    return Outcome(status, True, solver_ms, "")


class _FastParameter(cp.Parameter):
    """A compiled program's Parameter: setting a value checks shape, finiteness and sign only.

    cvxpy's own setter (projection onto the attributes, tolerance checks) cost 40–150 µs a
    value, several per solve (mjadapt.profile); Compiled switches its program's parameters
    to this class once they are compiled.
    """

    @property
    def value(self):
        return self._value

    @value.setter
    def value(self, val) -> None:
        if val is None:
            self._value = None
            return
        arr = np.asarray(val, dtype=np.float64)
        if arr.shape != self.shape:
            if arr.size != 1 or self.shape != ():
                raise ValueError(f"Invalid dimensions {arr.shape} for Parameter {self.name()} "
                                 f"of shape {self.shape}")
            arr = arr.reshape(())
        if self.attributes["nonneg"] and np.any(arr < 0):
            raise ValueError(f"Parameter {self.name()} value must be nonnegative")
        self._value = arr


def _fast_parameters(problem: cp.Problem) -> None:
    for p in problem.parameters():
        if type(p) is cp.Parameter and not any(
                v for k, v in p.attributes.items() if k != "nonneg" and v):
            p.__class__ = _FastParameter


class ConeData:
    """Clarabel's (q, A, b) of a DPP cone program as a fixed sparse map of the parameters.

    cvxpy's tensors map the parameter vector θ (values stacked column-major, then
    a constant 1) to vec([A | b]) (column-major, m × (n+1)) and to [q; d]. The
    rows of the A tensor that can be non-zero for some θ fix A's CSC pattern once;
    per solve, data = T θ. Clarabel reads Ax + s = b, s ∈ K, so A is negated.
    """

    def __init__(self, prog):
        self.params = [(prog.id_to_param[pid], col, prog.param_id_to_size[pid])
                       for pid, col in prog.param_id_to_col.items() if pid in prog.id_to_param]
        self.n_theta = prog.total_param_size + 1
        self.const_col = prog.param_id_to_col[CONSTANT_ID]
        n, m = prog.x.size, prog.constr_size
        T = sp.csr_matrix(prog.A)
        rows = np.flatnonzero(np.diff(T.indptr))  # flat indices i + m·j that can be non-zero
        cols, ii = rows // m, rows % m
        in_A = cols < n
        self.T_A = -T[rows[in_A]]  # CSC order: column-major flat index = CSC order
        self.A_indices = ii[in_A].astype(np.int64)
        self.A_indptr = np.concatenate([[0], np.cumsum(np.bincount(cols[in_A], minlength=n))]).astype(np.int64)
        self.T_b = T[rows[~in_A]]
        self.b_rows = ii[~in_A]
        self.shape = (m, n)
        self.T_q = sp.csr_matrix(prog.q)[:n]

    def theta(self) -> np.ndarray:
        th = np.zeros(self.n_theta)
        for p, col, size in self.params:
            th[col:col + size] = np.asarray(p.value, float).reshape(-1, order="F")
        th[self.const_col] = 1.0
        return th

    def data(self):
        th = self.theta()
        A = sp.csc_matrix((self.T_A @ th, self.A_indices, self.A_indptr), shape=self.shape)
        b = np.zeros(self.shape[0])
        b[self.b_rows] = self.T_b @ th
        return self.T_q @ th, A, b


class Compiled:
    """A DPP problem plus its compiled cone program (built on the first run)."""

    def __init__(self, problem: cp.Problem):
        self.problem = problem
        self._prog = None
        self.fast = True  # False after an unexpected structure: use problem.solve

    def _compile(self) -> None:
        data, _, _ = self.problem.get_problem_data(cp.CLARABEL)
        prog = data[cp.settings.PARAM_PROB]
        leaves = self.problem.variables()
        if prog.P is not None or any(v.id not in prog.var_id_to_col for v in leaves):
            self.fast = False
            return
        self._prog, self._leaves = prog, leaves
        self._cones = dims_to_solver_cones(prog.cone_dims)
        self._P = sp.csc_matrix((prog.x.size, prog.x.size))
        self._cols = [(v, prog.var_id_to_col[v.id], v.size, v.shape) for v in leaves]
        _fast_parameters(self.problem)
        self._settings = {}
        try:
            self._direct = ConeData(prog)
        except Exception:  # cvxpy's tensor layout changed: canonicalise through cvxpy
            self._direct = None

    def run(self, solver_opts: dict | None, salvage: bool = False) -> Outcome:
        """salvage: on a stalled solve (insufficient progress, iteration limit) store the
        last point anyway, for callers that verify it themselves (the reach certificate's
        a-posteriori check makes any point sound)."""
        if self.fast:
            try:
                if self._prog is None:
                    self._compile()
                if self.fast:
                    return self._run_fast(solver_opts or {}, salvage)
            except Exception:  # cvxpy internals changed: keep working, slower
                self.fast = False
        return run(self.problem, solver_opts)

    def _run_fast(self, opts: dict, salvage: bool = False) -> Outcome:
        P, q, A, b = self._data()
        try:
            sol = self._solve(P, q, A, b, opts)
        except Exception as exc:  # bad options, solver panics
            return Outcome("exception", False, float("nan"), f"{type(exc).__name__}: {exc}")
        status = CLARABEL.STATUS_MAP.get(str(sol.status), cp.SOLVER_ERROR)
        solver_ms = 1e3 * sol.solve_time
        if status not in OK_STATUSES:
            stalled = str(sol.status) in ("InsufficientProgress", "MaxIterations", "MaxTime")
            if salvage and stalled and np.all(np.isfinite(sol.x)):
                self._extract(np.asarray(sol.x))
                return Outcome(status, False, solver_ms, f"solver status {status}", salvaged=True)
            return Outcome(status, False, solver_ms, f"solver status {status}")
        self._extract(np.asarray(sol.x))
        return Outcome(status, True, solver_ms, "")

    def _data(self):
        """Clarabel's (P, q, A, b) at the current parameter values."""
        if self._direct is not None:
            return (self._P, *self._direct.data())
        return (self._P, *self.cvxpy_data())

    def cvxpy_data(self):
        """(q, A, b) through cvxpy's own apply_parameters (the reference for ConeData)."""
        q, _, A, b = self._prog.apply_parameters()
        return q, sp.csc_matrix(-A), b

    def _solve(self, P, q, A, b, opts: dict):
        key = repr(sorted(opts.items()))
        settings = self._settings.get(key)
        if settings is None:
            settings = self._settings[key] = CLARABEL.parse_solver_opts(False, opts)
        return clarabel.DefaultSolver(P, q, A, b, self._cones, settings).solve()

    def _extract(self, x: np.ndarray) -> None:
        for v, col, size, shape in self._cols:
            # save_value: the values come from the solver, cvxpy's validation is per-call cost
            v.save_value(np.reshape(x[col:col + size], shape, order="F"))


def variable(shape=(), *, nonneg: bool = False, symmetric: bool = False, psd: bool = False,
             name: str | None = None) -> tuple[cp.Expression, list[cp.Constraint]]:
    """An attribute-free variable (see Compiled) and the constraints its attribute meant.

    symmetric/psd: an n×n expression built from its n(n+1)/2 free entries.
    """
    if not (symmetric or psd):
        v = cp.Variable(shape, name=name)
        return v, ([v >= 0] if nonneg else [])
    n = shape[0]
    iu = np.triu_indices(n)
    dup = np.zeros((n * n, len(iu[0])))
    for k, (i, j) in enumerate(zip(*iu)):
        dup[i + n * j, k] = dup[j + n * i, k] = 1.0  # column-major positions of (i,j), (j,i)
    w = cp.Variable(len(iu[0]), name=name)
    M = cp.reshape(dup @ w, (n, n), order="F")
    return M, ([M >> 0] if psd else [])


def finite(*arrays) -> bool:
    return all(a is not None and np.all(np.isfinite(a)) for a in arrays)


class Stopwatch:
    """Wall time of a whole call in ms, including parameter updates."""

    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.ms = 1e3 * (time.perf_counter() - self.t0)
        return False


class ProgramCache:
    """Compiled programs keyed by stability pattern and state-scale bin (LRU).

    Each program is DPP and compiled on its first solve; later calls with the
    same pattern only update parameter values. `builds` counts compilations so
    benchmarks can report how often a new pattern appeared.
    """

    def __init__(self, factory, max_size: int = 256, parent: "ProgramCache | None" = None):
        self.factory, self.max_size, self.parent = factory, max_size, parent
        self._progs: dict[tuple[bytes, int], object] = {}
        self.builds = 0   # compilations here and in the caches whose parent this is

    def reset(self, factory, keep: bool = False) -> None:
        """Build new programs with ``factory``; ``keep``: the compiled ones stay valid."""
        self.factory = factory
        if not keep:
            self._progs.clear()

    def get(self, pattern: np.ndarray, scale_bin: int = 0, scale: float = 1.0, **options):
        """options: passed to the factory and part of the key (e.g. a program variant)."""
        key = (np.asarray(pattern, np.int8).tobytes(), scale_bin, tuple(sorted(options.items())))
        prog = self._progs.pop(key, None)
        if prog is None:
            prog = self.build(pattern, scale, **options)
            if len(self._progs) >= self.max_size:
                self._progs.pop(next(iter(self._progs)))
        self._progs[key] = prog  # most recent last
        return prog

    def build(self, pattern: np.ndarray, scale: float, **options):
        cache = self
        while cache is not None:
            cache.builds += 1
            cache = cache.parent
        return self.factory(pattern, scale, **options)

    def __len__(self) -> int:
        return len(self._progs)


def guarded(fn, failure):
    """Run fn() -> result with .solve_ms; exceptions become failure(reason). Never raises."""
    with Stopwatch() as sw:
        try:
            res = fn()
        except Exception as exc:  # bad inputs, singular data, solver crashes
            res = failure(f"{type(exc).__name__}: {exc}")
    res.solve_ms = sw.ms
    return res


def over_cov_ladder(attempt, cov: np.ndarray, ladder):
    """Try attempt(regularised Σ) with growing regularisation until one is ok.

    A nearly flat Σ makes Σ⁻¹ (the solver data) badly scaled; a larger floor
    only enlarges the state set, so every success stays sound. Records the eps
    used and the summed solver time.
    """
    solver_ms = 0.0
    for eps in ladder:
        res = attempt(regularised_cov(cov, eps))
        solver_ms += res.solver_ms if np.isfinite(res.solver_ms) else 0.0
        if res.ok:
            break
    res.solver_ms = solver_ms
    if hasattr(res, "cov_eps"):
        res.cov_eps = eps
    else:
        res.extra["cov_eps"] = eps
    return res
