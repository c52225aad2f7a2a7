"""Solve-time distribution of the three programs versus network size.

    python -m mjadapt.sdp.scaling [--repeats N] [--json OUT] [--widths 8 16 32 64] [--depths 1 2 3]

Random nets [n+m, width×depth, n] with n = 4, m = 1; each repeat perturbs the
state mean slightly (consecutive steps of an episode). The first call of a
network compiles its program and is reported apart (first_ms); later calls
that met a new stability pattern compile again and are counted in `builds`.
Per-component medians of the steady-state calls (the timers of
mjadapt.sdp.timing): interval bounds, parameter update, cone data (ConeData),
Clarabel (setup + solve) and extraction; `other` is the rest of the call
(checks, a-posteriori repair, the Σ ladder's extra attempts).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from .certificate import ReachCertifier
from .lifted import LiftedSDP
from .network import random_relu_net
from .quadratic import chi2_radius
from .theorem1 import PaperSDP
from .timing import Timers, instrumented

N_STATE, N_ACTION = 4, 1


def _case_stream(net, rng, repeats, sigma):
    mean0 = rng.normal(size=N_STATE)
    a_true = rng.uniform(-1, 1, size=N_ACTION)
    target = net.forward(mean0[None], a_true[None])[0] + 0.01 * rng.normal(size=net.n_out)
    cov = sigma ** 2 * np.eye(N_STATE)
    for _ in range(repeats + 1):
        yield mean0 + 1e-3 * rng.normal(size=N_STATE), cov, a_true, target


def _methods(net, low, high):
    cert, paper, lifted = ReachCertifier(net), PaperSDP(net, low, high), LiftedSDP(net, low, high)
    rho = chi2_radius(0.95, N_STATE)
    return {
        "certificate": (cert, lambda m, c, a, t: cert.certify(m, c, rho, a, t)),
        "paper-sdp": (paper, lambda m, c, a, t: paper.solve(m, c, rho, t)),
        "lifted-sdp": (lifted, lambda m, c, a, t: lifted.solve(m, c, rho, t)),
    }


def _p(x, q):
    return float(np.percentile(x, q)) if len(x) else float("nan")


COMPONENTS = {"bounds_ms": "interval bounds",
              "update_ms": "parameter update (offsets, QC coefficients, Q_s)",
              "data_ms": "cone data: apply_parameters + CSC",
              "clarabel_ms": "Clarabel (setup + solve)",
              "extract_ms": "extraction (x -> variables)"}


def scaling_table(repeats: int = 20, widths=(8, 16, 32, 64), depths=(1, 2, 3), seed: int = 0,
                  sigma: float = 0.05) -> list[dict]:
    """One row per (method, width, depth): whole-call and solver-only ms (median, p95)."""
    timers = Timers()
    with instrumented(timers):
        return _table(timers, repeats, widths, depths, seed, sigma)


def _table(timers, repeats, widths, depths, seed, sigma) -> list[dict]:
    configs = [(w, 1) for w in widths] + [(8, d) for d in depths if d != 1 or 8 not in widths]
    rows = []
    low, high = -np.ones(N_ACTION), np.ones(N_ACTION)
    for width, depth in configs:
        rng = np.random.default_rng(seed + 1000 * width + depth)
        net = random_relu_net(rng, [N_STATE + N_ACTION] + [width] * depth + [N_STATE], N_STATE)
        cases = list(_case_stream(net, rng, repeats, sigma))
        for name, (obj, call) in _methods(net, low, high).items():
            first = call(*cases[0])
            total, solver, cpu, unstable, ok = [], [], [], [], []
            parts = {k: [] for k in COMPONENTS}
            for case in cases[1:]:
                builds = obj.programs.builds
                timers.reset()
                t0 = time.process_time()
                res = call(*case)
                t1 = time.process_time()
                ok.append(res.ok)
                unstable.append(obj.last.lift.H)
                if obj.programs.builds == builds:  # steady state: no compilation in this call
                    total.append(res.solve_ms)
                    solver.append(res.solver_ms)
                    cpu.append(1e3 * (t1 - t0))
                    for k, label in COMPONENTS.items():
                        parts[k].append(timers.ms.get(label, 0.0))
            rows.append({
                "method": name, "width": width, "depth": depth, "hidden": width * depth,
                "first_ms": first.solve_ms, "median_ms": _p(total, 50), "p95_ms": _p(total, 95),
                "solver_median_ms": _p(solver, 50), "solver_p95_ms": _p(solver, 95),
                "cpu_median_ms": _p(cpu, 50),  # process CPU time: robust on a shared machine
                "ok_rate": float(np.mean(ok)), "unstable_median": float(np.median(unstable)),
                "builds": obj.programs.builds, "n_timed": len(total),
                **{k: _p(v, 50) for k, v in parts.items()},
            })
            rows[-1]["other_ms"] = rows[-1]["median_ms"] - sum(rows[-1][k] for k in COMPONENTS)
    return rows


def _print(rows) -> None:
    head = ("method", "width", "depth", "unst", "first", "median", "p95", "solver_med", "solver_p95",
            "cpu_med", "ok", "builds", "bounds", "update", "data", "clarabel", "extract", "other")
    print("all times in ms; first = first call incl. compilation; unst = unstable neurons (median);"
          " bounds..other: per-component medians of the steady-state calls")
    fmt = ("{:<12} {:>5} {:>5} {:>5} {:>8} {:>8} {:>8} {:>10} {:>10} {:>8} {:>5} {:>6}"
           " {:>7} {:>7} {:>7} {:>8} {:>7} {:>7}")
    print(fmt.format(*head))
    num = ("{:<12} {:>5} {:>5} {:>5.0f} {:>8.1f} {:>8.2f} {:>8.2f} {:>10.2f} {:>10.2f} {:>8.2f} {:>5.2f} {:>6}"
           " {:>7.3f} {:>7.3f} {:>7.3f} {:>8.3f} {:>7.3f} {:>7.3f}")
    for r in rows:
        print(num.format(
            r["method"], r["width"], r["depth"], r["unstable_median"], r["first_ms"], r["median_ms"],
            r["p95_ms"], r["solver_median_ms"], r["solver_p95_ms"], r["cpu_median_ms"], r["ok_rate"],
            r["builds"], *(r[k] for k in (*COMPONENTS, "other_ms"))))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--json", type=str, default=None, help="write the rows to this file")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--widths", type=int, nargs="+", default=[8, 16, 32, 64])
    ap.add_argument("--depths", type=int, nargs="+", default=[1, 2, 3])
    args = ap.parse_args(argv)
    rows = scaling_table(args.repeats, args.widths, args.depths, args.seed)
    _print(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
