"""Where a run's time goes, per component and method, as a markdown table.

    python -m mjadapt.profile [TASK] [--method M]... [--steps N] [--record] [--out FILE.md]
    python -m mjadapt.profile car --theorem1 [--steps N]   # paper-sdp+cmp against a naive Theorem 1
    python -m mjadapt.profile car --oracle-search [--steps N] [--seed S]   # sim-oracle before/after
    python -m mjadapt.profile car --mppi-peer [--steps N] [--seed S]   # mppi@10 against pytorch-mppi

Runs ``mjadapt run`` in-process with timers wrapped around the components of
the per-step loop (program build, bounds, parameter update, cvxpy's
canonicalisation, Clarabel, extraction, certificate, surrogate calls, MuJoCo
stepping, recording). Times are inclusive (a row's calls may contain another
row's), in ms per control step; `calls` is per step. Wall time, so on a shared
machine compare rows of one table rather than tables of different runs.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mjadapt import run as run_mod
from mjadapt import surrogates as sm
from mjadapt.adapters import sim_oracle
from mjadapt.cache import atomic_write_text
from mjadapt.sdp import solve
from mjadapt.sdp.theorem1 import PaperSDP
from mjadapt.sdp.timing import SDP_COMPONENTS, Timers, instrumented

# (label, module, attribute path): wrapped for the duration of a profile (sdp.timing). Names
# a module imports (`from .bounds import preactivation_bounds`) are wrapped there.
COMPONENTS = SDP_COMPONENTS + [
    ("certificate Monte-Carlo coverage", "mjadapt.episode.certify", "coverage"),
    ("surrogate mu", "mjadapt.surrogates", "Surrogates.mu"),
    ("surrogate deep", "mjadapt.surrogates", "Surrogates.deep"),
    ("surrogate sigma", "mjadapt.surrogates", "Surrogates.sigma"),
    ("surrogate embed", "mjadapt.surrogates", "Surrogates.embed"),
    ("embedded state set (2000 samples)", "mjadapt.surrogates", "Surrogates.embedded_state_set"),
    ("pi* (policy)", "mjadapt.policy", "Policy.__call__"),
    ("MuJoCo step (env.step, every call)", "mjadapt.scenarios.base", "DeploymentEnvironment.step"),
    ("snapshot/restore", "mjadapt.scenarios.base", "DeploymentEnvironment.snapshot"),
    ("snapshot/restore", "mjadapt.scenarios.base", "DeploymentEnvironment.restore"),
    ("batched rollout (mujoco.rollout)", "mjadapt.rollout", "Rollout.next_states"),
    ("recording (log_step)", "mjadapt.recording", "Recorder.log_step"),
    ("decision (Method.act)", "mjadapt.methods", "Method.act"),
]


def profile_run(task_id: str, methods: list[str], steps: int, record: bool = False, seed: int = 0):
    """{method: {label: (ms per step, calls per step)}} plus the decision-time medians."""
    timers = Timers()
    rows: dict[str, dict] = {}
    orig = run_mod.run_method

    def run_method(context, spec, env, n, **kwargs):
        timers.reset()
        t0, c0 = time.perf_counter(), time.process_time()
        trace = orig(context, spec, env, n, **kwargs)
        wall, cpu = 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0)
        solve = [v for v in trace.solve_ms if v is not None]
        solver = [v for v in trace.solver_ms if v is not None]
        table = {label: (timers.ms[label] / n, timers.calls[label] / n, timers.cpu_ms[label] / n)
                 for label in timers.ms}
        table["decision (metrics.json solve_ms)"] = (sum(solve) / n, len(solve) / n, None)
        table["  of which the solver's own time (solver_ms)"] = (sum(solver) / n, len(solver) / n, None)
        table["whole step (episode wall / steps)"] = (wall / n, 1.0, cpu / n)
        cert = "certificate total (Lemma 2)"
        rows[spec.text] = {"table": table,
                        "solve_ms_median": float(_median(solve)) if solve else None,
                        "decision_cpu_ms": _cpu_median(timers, "decision (Method.act)"),
                        "certificate_ms": _per_call(timers, cert, "ms"),
                        "certificate_cpu_ms": _cpu_median(timers, cert)}
        return trace

    with tempfile.TemporaryDirectory() as tmp, instrumented(timers, COMPONENTS):
        run_mod.run_method = run_method
        try:
            run_mod.execute(task_id, methods=methods, steps=steps, seed=seed, out=Path(tmp),
                            record=record, progress=False)
        finally:
            run_mod.run_method = orig
    return rows


def _per_call(timers: Timers, label: str, kind: str):
    calls = timers.calls.get(label, 0)
    return getattr(timers, kind)[label] / calls if calls else None


def _cpu_median(timers: Timers, label: str):
    v = timers.cpu_samples.get(label)
    return float(_median(v)) if v else None


def _median(x):
    return np.median(x)


def markdown(task_id: str, steps: int, rows: dict, command: str) -> str:
    methods = list(rows)
    labels = list(dict.fromkeys(l for r in rows.values() for l in r["table"]))
    order = {l: i for i, l in enumerate([c[0] for c in COMPONENTS])}
    tail = [l for l in labels if l not in order]
    labels = sorted((l for l in labels if l in order), key=order.get) + tail
    out = [f"# Profile of one `{task_id}` run ({steps} steps)", "",
           f"`{command}` on {platform.node()} ({os.cpu_count()} cores, load "
           f"{os.getloadavg()[0]:.1f}), {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.", "",
           "Cells: wall ms / CPU ms (this process, `time.process_time`) per control step, "
           "then (calls per step). Inclusive: a row may contain others (the certificate total "
           "contains its bounds, parameter update, cone data, Clarabel and extraction rows; the "
           "cone-data/Clarabel rows sum the adapter's and the certificate's programs). On a "
           "shared machine wall includes waiting for a core; CPU does not.", "",
           "| component | " + " | ".join(f"`{m}`" for m in methods) + " |",
           "|---|" + "---:|" * len(methods)]
    for label in labels:
        cells = []
        for m in methods:
            v = rows[m]["table"].get(label)
            if v is None or v[1] == 0:
                cells.append("")
            else:
                cpu = "" if v[2] is None else f" / {v[2]:.3f}"
                cells.append(f"{v[0]:.3f}{cpu} ({v[1]:.3g})")
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    out.append("| decision median (metrics.json solve_ms_median) | " + " | ".join(
        "" if rows[m]["solve_ms_median"] is None else f"{rows[m]['solve_ms_median']:.3f}"
        for m in methods) + " |")
    return "\n".join(out) + "\n"


@contextlib.contextmanager
def legacy():
    """The per-step paths before issue #16, for side-by-side measurements (--ab): torch
    forwards of the small nets, cvxpy's apply_parameters + validated variable values, and the
    sim-oracle stepping the live env candidate by candidate."""
    def torch_fn(model_attr):
        def f(self, s, a):
            s, a = np.asarray(s, dtype=np.float64), np.asarray(a, dtype=np.float64)
            single = s.ndim == 1
            s2 = np.atleast_2d(s)
            with torch.no_grad():
                out = getattr(self, model_attr)(sm.to_tensor(s2), sm.to_tensor(a.reshape(s2.shape[0], -1))).numpy()
            return out[0] if single else out
        return f

    def embed(self, s):
        s = np.asarray(s, dtype=np.float64)
        if self.mu_model.embedder is None:
            return s.copy()
        with torch.no_grad():
            out = self.mu_model.embed(sm.to_tensor(np.atleast_2d(s))).numpy()
        return out[0] if s.ndim == 1 else out

    def no_direct(self, prog):
        raise RuntimeError("legacy: canonicalise through cvxpy")

    def extract(self, x):
        for v, col, size, shape in self._cols:
            v.value = np.reshape(x[col:col + size], shape, order="F")

    patches = [(sm.Surrogates, "mu", torch_fn("mu_model")), (sm.Surrogates, "deep", torch_fn("deep_model")),
               (sm.Surrogates, "sigma", torch_fn("sigma_model")), (sm.Surrogates, "embed", embed),
               (solve.ConeData, "__init__", no_direct), (solve.Compiled, "_extract", extract),
               (solve, "_fast_parameters", lambda problem: None),
               (sim_oracle.SimOracleAdapter, "batched", False)]
    saved = [(o, k, vars(o)[k]) for o, k, _ in patches]
    for o, k, v in patches:
        setattr(o, k, v)
    try:
        yield
    finally:
        for o, k, v in saved:
            setattr(o, k, v)


def ab_table(task_id: str, methods: list[str], steps: int, repeats: int = 2) -> str:
    """Before (legacy) / after, interleaved per method (B A A B ...), medians over repeats."""
    keys = ("solve_ms_median", "decision_cpu_ms", "certificate_ms", "certificate_cpu_ms")
    res = {m: {mode: {k: [] for k in keys} for mode in ("before", "after")} for m in methods}
    for r in range(repeats):
        for m in methods:
            for mode in (("before", "after") if r % 2 == 0 else ("after", "before")):
                with legacy() if mode == "before" else contextlib.nullcontext():
                    row = profile_run(task_id, [m], steps)[m]
                for k in keys:
                    if row[k] is not None:
                        res[m][mode][k].append(row[k])
    med = lambda v: float(np.median(v)) if v else None
    out = ["Medians per call over the run's steps (then the median over repeats); wall includes "
           "the wait for a core on a shared machine, CPU is this process's time.", "",
           f"| method | decision wall ms before → after (×) | decision CPU ms before → after (×) "
           f"| certificate wall ms (mean) before → after | certificate CPU ms before → after |",
           "|---|---|---|---|---|"]
    for m in methods:
        cells = []
        for wall, cpu in (("solve_ms_median", "decision_cpu_ms"), ("certificate_ms", "certificate_cpu_ms")):
            for k in (wall, cpu):
                b, a = med(res[m]["before"][k]), med(res[m]["after"][k])
                ratio = f" ({b / a:.1f}×)" if b and a and k in ("solve_ms_median", "decision_cpu_ms") else ""
                cells.append("—" if b is None or a is None else f"{b:.2f} → {a:.2f}{ratio}")
        out.append(f"| `{m}` | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


class _ProblemSolve:
    """cvxpy's own parametrised solve, ``problem.solve`` on the DPP program (what a cvxpy user
    writes): the naive reference's per-step path."""

    def __init__(self, problem):
        self.problem = problem

    def run(self, opts, salvage: bool = False):
        return solve.run(self.problem, opts)


def naive_theorem1(net, low, high, delta: float, families=None) -> PaperSDP:
    """Benchmark-only reference: Theorem 1 as a DPP-parameterised cvxpy program (the same
    program as PaperSDP(direct=False), one per stability pattern, compiled on its first
    solve) solved each step by cvxpy's ``problem.solve`` with Clarabel."""
    kw = {} if families is None else {"families": families}
    sdp = PaperSDP(net, low, high, delta=delta, direct=False, **kw)
    build = sdp.programs.factory

    def factory(pattern, scale):
        prog = build(pattern, scale)
        prog.compiled = _ProblemSolve(prog.problem)
        return prog

    sdp.programs.factory = factory
    return sdp


def theorem1_against_naive(task_id: str = "car", steps: int = 100, seed: int = 0,
                           method: str = "paper-sdp+cmp") -> dict:
    """``method``'s decision times in an episode beside the naive Theorem 1 (naive_theorem1)
    on the same step's inputs, timed right after each decision in the same process (the
    naive solve is outside the decision's timer). Medians and p95 in ms (wall, and process
    CPU: robust on a shared machine), and their ratios."""
    from mjadapt import methods as methods_mod
    from mjadapt.sdp import theorem1 as t1

    calls, naive = [], {}
    times = {k: [] for k in ("decision", "theorem1", "clarabel", "naive", "decision_cpu", "naive_cpu")}
    orig_solve, orig_act = t1.PaperSDP.solve, methods_mod.Method.act

    def solve_hook(self, *args, **kwargs):
        res = orig_solve(self, *args, **kwargs)
        if not getattr(self, "_naive", False):
            calls.append((self, args, kwargs, res))
        return res

    def act_hook(self, step):
        calls.clear()
        c0 = time.process_time()
        d = orig_act(self, step)
        cpu = 1e3 * (time.process_time() - c0)
        if calls and d.solve_ms is not None:
            sdp, args, kwargs, res = calls[-1]
            ref = naive.get(id(sdp))
            if ref is None:
                ref = naive[id(sdp)] = naive_theorem1(sdp.net, sdp.low, sdp.high, sdp.delta, sdp.families)
                ref._naive = True
            t0, c0 = time.perf_counter(), time.process_time()
            orig_solve(ref, *args, **kwargs)
            times["naive"].append(1e3 * (time.perf_counter() - t0))
            times["naive_cpu"].append(1e3 * (time.process_time() - c0))
            times["decision"].append(d.solve_ms)
            times["decision_cpu"].append(cpu)
            times["theorem1"].append(res.solve_ms)
            times["clarabel"].append(res.solver_ms)   # the interior-point solve alone
        return d

    t1.PaperSDP.solve, methods_mod.Method.act = solve_hook, act_hook
    try:
        with tempfile.TemporaryDirectory() as tmp:
            run_mod.execute(task_id, methods=[method], steps=steps, seed=seed, out=Path(tmp),
                            record=False, progress=False)
    finally:
        t1.PaperSDP.solve, methods_mod.Method.act = orig_solve, orig_act
    skip = min(5, len(times["naive"]) // 4)   # the first solves compile the naive programs
    out = {k: {"median": float(np.median(v[skip:])), "p95": float(np.percentile(v[skip:], 95))}
           for k, v in times.items() if len(v) > skip}
    out["ratio_decision_over_naive"] = out["decision"]["median"] / out["naive"]["median"]
    out["ratio_theorem1_over_naive"] = out["theorem1"]["median"] / out["naive"]["median"]
    # both paths hand Clarabel the same program: its solve time alone bounds the ratio from below
    out["ratio_clarabel_over_naive"] = out["clarabel"]["median"] / out["naive"]["median"]
    out["ratio_decision_over_naive_cpu"] = out["decision_cpu"]["median"] / out["naive_cpu"]["median"]
    out["steps_timed"] = len(times["naive"]) - skip
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("task", nargs="?", default="car")
    ap.add_argument("--method", action="append", default=None)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--record", action="store_true", help="also write (and time) the recording")
    ap.add_argument("--out", default=None, help="write the markdown table here")
    ap.add_argument("--ab", type=int, default=0, metavar="R",
                    help="instead: before/after table, R interleaved repeats per method")
    ap.add_argument("--theorem1", action="store_true",
                    help="instead: paper-sdp+cmp's decision time against a naive cvxpy Theorem 1")
    ap.add_argument("--oracle-search", action="store_true",
                    help="instead: sim-oracle's decision before/after, step by step (mjadapt.profile_oracle)")
    ap.add_argument("--mppi-peer", action="store_true",
                    help="instead: mppi@H against pytorch-mppi on the same states (mjadapt.profile_peer)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--horizon", type=int, default=10, help="with --oracle-search / --mppi-peer: H")
    args = ap.parse_args(argv)
    methods = args.method or ["paper-sdp", "lifted-sdp", "grid", "pso"]
    command = "python -m mjadapt.profile " + " ".join(argv or sys.argv[1:])
    if args.mppi_peer:
        from mjadapt import profile_peer   # needs the optional pytorch-mppi (the `peer` extra)

        try:
            r = profile_peer.mppi_against_peer(args.task, args.steps, args.seed, args.horizon)
        except ImportError as err:
            print(f"mjadapt.profile: {err}", file=sys.stderr)
            return 2
        text = profile_peer.markdown(command, args.task, r, os.getloadavg()[0])
    elif args.oracle_search:
        from mjadapt import profile_oracle

        r = profile_oracle.oracle_against_dense(args.task, args.steps, args.seed, args.horizon)
        text = profile_oracle.markdown(command, args.task, r, os.getloadavg()[0])
    elif args.theorem1:
        r = theorem1_against_naive(args.task, args.steps, method=(args.method or ["paper-sdp+cmp"])[0])
        rows = [f"| {k} | {v['median']:.2f} | {v['p95']:.2f} |" for k, v in r.items() if isinstance(v, dict)]
        text = (f"`{command}` (load {os.getloadavg()[0]:.1f}, {r['steps_timed']} steps timed)\n\n"
                "| ms | median | p95 |\n|---|---:|---:|\n" + "\n".join(rows) + "\n\n"
                f"decision / naive Theorem 1: {r['ratio_decision_over_naive']:.3f}x; "
                f"Theorem 1 alone / naive: {r['ratio_theorem1_over_naive']:.3f}x; "
                f"Clarabel's solve alone / naive (the floor of any path to the same program): "
                f"{r['ratio_clarabel_over_naive']:.3f}x; "
                f"decision / naive in process CPU time: {r['ratio_decision_over_naive_cpu']:.3f}x\n")
    elif args.ab:
        text = (f"`{command}` ({args.steps} steps, load {os.getloadavg()[0]:.1f})\n\n"
                + ab_table(args.task, methods, args.steps, args.ab))
    else:
        rows = profile_run(args.task, methods, args.steps, record=args.record)
        text = markdown(args.task, args.steps, rows, command)
    if args.out:
        atomic_write_text(Path(args.out), text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
