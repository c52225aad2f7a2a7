"""Solving compiled cvxpy programs with Clarabel: guarded, timed, and fast.

`Compiled.run` solves through the problem's cached parametric cone program
(cvxpy's DPP compilation): apply the parameter values, call Clarabel, copy x
into the variables. That skips cvxpy's per-call chain inversion (about 0.5–0.7
ms CPU of a 2–4 ms call on the car-sized programs). Variables must carry no
attributes (use `variable`), so that they map 1:1 onto Clarabel's x; anything
unexpected falls back to `problem.solve`.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp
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

    def run(self, solver_opts: dict | None) -> Outcome:
        if self.fast:
            try:
                if self._prog is None:
                    self._compile()
                if self.fast:
                    return self._run_fast(solver_opts or {})
            except Exception:  # cvxpy internals changed: keep working, slower
                self.fast = False
        return run(self.problem, solver_opts)

    def _run_fast(self, opts: dict) -> Outcome:
        P, q, A, b = self._data()
        try:
            sol = self._solve(P, q, A, b, opts)
        except Exception as exc:  # bad options, solver panics
            return Outcome("exception", False, float("nan"), f"{type(exc).__name__}: {exc}")
        status = CLARABEL.STATUS_MAP.get(str(sol.status), cp.SOLVER_ERROR)
        solver_ms = 1e3 * sol.solve_time
        if status not in OK_STATUSES:
            return Outcome(status, False, solver_ms, f"solver status {status}")
        self._extract(np.asarray(sol.x))
        return Outcome(status, True, solver_ms, "")

    def _data(self):
        """Clarabel's (P, q, A, b) at the current parameter values (cvxpy canonicalisation)."""
        q, _, A, b = self._prog.apply_parameters()
        return self._P, q, sp.csc_matrix(-A), b

    def _solve(self, P, q, A, b, opts: dict):
        settings = CLARABEL.parse_solver_opts(False, opts)
        return clarabel.DefaultSolver(P, q, A, b, self._cones, settings).solve()

    def _extract(self, x: np.ndarray) -> None:
        for v in self._leaves:
            col = self._prog.var_id_to_col[v.id]
            v.value = np.reshape(x[col:col + v.size], v.shape, order="F")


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

    def __init__(self, factory, max_size: int = 256):
        self.factory, self.max_size = factory, max_size
        self._progs: dict[tuple[bytes, int], object] = {}
        self.builds = 0

    def get(self, pattern: np.ndarray, scale_bin: int = 0, scale: float = 1.0):
        key = (np.asarray(pattern, np.int8).tobytes(), scale_bin)
        prog = self._progs.pop(key, None)
        if prog is None:
            prog = self.build(pattern, scale)
            if len(self._progs) >= self.max_size:
                self._progs.pop(next(iter(self._progs)))
        self._progs[key] = prog  # most recent last
        return prog

    def build(self, pattern: np.ndarray, scale: float):
        self.builds += 1
        return self.factory(pattern, scale)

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
