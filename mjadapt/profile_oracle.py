"""``sim-oracle``'s decision before and after #35, step by step on the same states.

    python -m mjadapt.profile TASK --oracle-search [--steps N] [--seed S] [--horizon H]

Runs one ``sim-oracle@H`` episode and, at every step, makes the decision three ways on the
same live state, in rotating order (so a shared machine's load falls on all three alike):

* ``before``: the reference path as it was: every mesh point rolled out (``grid_search``),
  the controls written per candidate and per step, no memo;
* ``dense``: the same meshes, each distinct candidate rolled out once (``memoised``) and a
  held action's controls written once where the task declares them step-independent;
* ``descent``: as ``dense``, each mesh's argmin by descent (``lattice_search``);
* ``serial``: as ``dense`` on a one-thread ``mujoco.rollout`` (threads lower wall time, not CPU:
  ``dense`` against ``serial`` is what the rollout threads buy on this machine now).

The episode applies ``before``'s action, so every variant is judged on the states the old
oracle visited; ``identical`` counts the steps whose action equals ``before``'s bit for bit.
Times: median and p95 of wall and process CPU ms per decision, and ratios to ``before``.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from mjadapt import envvars
from mjadapt import run as run_mod
from mjadapt.adapters import sim_oracle
from mjadapt.adapters.search import grid_search, lattice_search
from mjadapt.rollout import Rollout

VARIANTS = ("before", "dense", "descent", "serial")


def oracle_against_dense(task_id: str = "car", steps: int = 100, seed: int = 0, horizon: int = 10) -> dict:
    """{variant: {wall, cpu: {median, p95}, evaluations, identical, max_abs_diff}} plus the
    task's configured search, the rollout threads and the steps timed."""
    rec = {v: {"wall": [], "cpu": [], "evals": [], "same": [], "diff": []} for v in VARIANTS}
    orig = sim_oracle.SimOracleAdapter.propose
    configured = {}

    def propose(self, step, objective):
        ro = self._rollout(step.env)
        configured["search"] = self.context.task.adapter.oracle_search
        configured["threads"] = getattr(ro, "threads", None)
        points = max(11, self.context.task.adapter.grid_points // 5)
        args = (self.context.low, self.context.high, points)
        kw = {"refine_rounds": 2, "refine_points": 7, "max_points": 2_000}
        declared = ro.step_dependent if ro is not None else None
        out = {}
        serial = _serial_rollout(self, step.env, ro)
        n = len(VARIANTS)
        order = VARIANTS[step.k % n:] + VARIANTS[:step.k % n]
        for name in order:
            if ro is not None:
                ro.step_dependent = True if name == "before" else declared
            self._ro = serial if name == "serial" else ro
            cost = self.cost(step, objective)
            self._ro = ro
            if name == "before":
                cost = cost.__wrapped__ if hasattr(cost, "__wrapped__") else cost
            t0, c0 = time.perf_counter(), time.process_time()
            res = (lattice_search if name == "descent" else grid_search)(cost, *args, **kw)
            out[name] = (res, 1e3 * (time.perf_counter() - t0), 1e3 * (time.process_time() - c0))
        if ro is not None:
            ro.step_dependent = declared
        ref = out["before"][0].action
        for name, (res, wall, cpu) in out.items():
            r = rec[name]
            r["wall"].append(wall), r["cpu"].append(cpu), r["evals"].append(res.evaluations)
            r["same"].append(bool(np.array_equal(res.action, ref)))
            r["diff"].append(float(np.max(np.abs(res.action - ref))))
        return sim_oracle.Decision(ref, info={"evaluations": out["before"][0].evaluations})

    sim_oracle.SimOracleAdapter.propose = propose
    try:
        with tempfile.TemporaryDirectory() as tmp:
            run_mod.execute(task_id, methods=[f"sim-oracle@{horizon}"], steps=steps, seed=seed,
                            out=Path(tmp), record=False, progress=False)
    finally:
        sim_oracle.SimOracleAdapter.propose = orig
    stat = lambda v: {"median": float(np.median(v)), "p95": float(np.percentile(v, 95))}
    result = {name: {"wall": stat(r["wall"]), "cpu": stat(r["cpu"]),
                     "evaluations": float(np.median(r["evals"])), "identical": int(sum(r["same"])),
                     "max_abs_diff": float(max(r["diff"]))} for name, r in rec.items()}
    result.update(steps_timed=len(rec["before"]["wall"]), configured=configured.get("search"),
                  threads=configured.get("threads", envvars.rollout_threads()))
    return result


def _serial_rollout(adapter, env, ro):
    """A one-thread Rollout of the same env beside the adapter's (built once per env)."""
    if ro is None:
        return None
    if getattr(adapter, "_profile_serial_env", None) is not env:
        adapter._profile_serial = Rollout(env, threads=1)
        adapter._profile_serial_env = env
    return adapter._profile_serial


def markdown(command: str, task_id: str, r: dict, load: float) -> str:
    b = r["before"]
    lines = [f"`{command}` (load {load:.1f}, {r['steps_timed']} steps, rollout threads {r['threads']}; "
             f"the task's `oracle_search` = `{r['configured']}`)", "",
             "| variant | identical actions | max abs diff | evaluations | wall ms median (p95) | "
             "CPU ms median (p95) | wall × | CPU × |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name in VARIANTS:
        v = r[name]
        lines.append(f"| {name} | {v['identical']}/{r['steps_timed']} | {v['max_abs_diff']:.3g} | "
                     f"{v['evaluations']:.0f} | {v['wall']['median']:.2f} ({v['wall']['p95']:.2f}) | "
                     f"{v['cpu']['median']:.2f} ({v['cpu']['p95']:.2f}) | "
                     f"{v['wall']['median'] / b['wall']['median']:.3f} | "
                     f"{v['cpu']['median'] / b['cpu']['median']:.3f} |")
    return "\n".join(lines) + "\n"
