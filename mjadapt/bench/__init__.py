"""``mjadapt bench``: every task x variant x method x seed, a shift sweep, two-dimensional
shift maps and the SDP scaling curve, written as tables (README.md), CSV files and plots.

The package follows the bench's seams: :mod:`~mjadapt.bench.jobs` (jobs, config keys,
resume), :mod:`~mjadapt.bench.work` (what a worker does), :mod:`~mjadapt.bench.backends`
(where it runs: this process, a process pool, Ray), :mod:`~mjadapt.bench.tables` and
:mod:`~mjadapt.bench.report` (CSV, tables, readings, plots, README) and
:mod:`~mjadapt.bench.maps` (the shift maps' ratios and heatmaps).

Layout of ``out/``::

    runs/<task>-<variant>-s<seed>/                  one run.execute call: all methods share tau_opt
    runs/<task>-sweep-<param>=<value>-s0/           the same at one shift-sweep value
    runs/<task>-map-<x>=<vx>-<y>=<vy>[-retrained]-s<seed>/   one shift-map point
    scaling.json              rows of mjadapt.sdp.scaling.scaling_table (cached by its config)
    summary.csv, sweep.csv, maps.csv, README.md, bench_status.json, plots/*.png

**Resuming.** A run folder counts as finished iff its ``bench_config.json`` holds the
run's config key and the SHA-256 of the files beside it (:func:`is_finished`); anything
else is deleted and run again, whichever backend ran it. Code changes of adapters do
not change the key: pass ``fresh=True`` (or delete ``out/runs``) after changing a
method; every ``bench_config.json`` records the git commit and ``code_sha``.

**Order of work.** pi* of each task, then the surrogates of each variant or retrained map
point (in parallel), then the runs, longest first (the last measured wall time of the
same run, else an estimate), then the scaling table alone. Runs only read the cache:
nothing shared is trained twice. Each run is deterministic given its seed, except
methods with a wall-clock budget (``pso*``).

**Shifts.** Surrogates are trained per variant. The one-parameter sweep and the maps
use the surrogates of ``deploy`` for the fixed methods: the MuJoCo deployment (and so
``sim-oracle``) uses the shifted values, the learned adapters face a model mismatch;
``~online`` methods beside them start from ``nominal``'s and learn. ``retrain`` adds,
beside those runs, the fixed map methods on surrogates trained at every map point (and
makes them the model-error reference of the other runs at that point).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Iterable

from tqdm.auto import tqdm

from mjadapt import cache, envvars, outputs
from mjadapt.bench import backends, work
from mjadapt.bench.backends import BACKENDS, make_backend
from mjadapt.bench.jobs import MAP_METHODS, ORACLES, SWEEP_METHODS, Job, Plan, config_key, is_finished, order, plan
from mjadapt.bench.report import write_report
from mjadapt.bench.readings import reading
from mjadapt.bench.tables import aggregate, first_collisions, fmt, load_rows, markdown_table
from mjadapt.bench.work import code_hash, read_trajectories, run_job, write_trajectories
from mjadapt.policy import resolve_source, user_policy_key
from mjadapt.schema import TaskError
from mjadapt.tasks import load_task, task_ids

SCALING_QUICK = dict(repeats=3, widths=(8, 16, 32), depths=(1, 2), seed=0)
SCALING_FULL = dict(repeats=20, widths=(8, 16, 32, 64), depths=(1, 2, 3), seed=0)


def bench(tasks: list[str] | None = None, methods: list[str] | None = None,
          seeds: int | Iterable[int] | None = None, quick: bool = False, out: Path = Path("results"),
          jobs: int | None = None, progress: bool = True, *, variants: list[str] | None = None,
          steps: int | dict | None = None, sweep: bool = True, sweep_methods: list[str] | None = None,
          maps: bool = True, map_methods: list[str] | None = None, map_seeds=None, retrain: bool = False,
          scaling: bool | dict = True, record_first_seed: bool = False, fresh: bool = False,
          backend: str = "local", address: str | None = None, policy: str | None = None,
          compare_with: Path | None = None) -> Path:
    """Run (or resume) the benchmark into ``out`` and write its tables and plots; returns ``out``.

    tasks/methods: ids (default: all tasks; every available method). seeds: a count K
    (seeds 0..K-1), a list, ``"files"`` (each task's ``[bench] seeds``, also quick; the default
    without quick; quick 1), or a dict
    {task id: count or list, "*": the others}. quick: one seed, short horizons (each task's
    ``[bench] quick_steps``), a 2-value sweep, the 4 corners of one map and a small scaling table.
    jobs: parallel workers of the local backend (default os.cpu_count(); 1 = in this
    process). variants: default ["deploy"]. steps: override the horizon (int, or
    {task: int}). maps: run the tasks' ``[sweep.maps]`` with ``none`` + map_methods
    (default MAP_METHODS) over map_seeds (default: seeds); retrain: also run the fixed map
    methods on surrogates trained at every map point, beside those on deploy's. scaling: False, True, or a dict of
    scaling_table arguments. record_first_seed: a recording.rrd for the first seed of
    each task. fresh: discard finished runs. backend: "local" or "ray" (address: a Ray
    cluster; default a local Ray instance of ``jobs`` CPUs). policy: a user's pi* for every
    run (``--policy``: a TorchScript or torch.save'd module file, or module.path:callable).
    compare_with: a finished bench folder whose rows go beside these in the tables
    (:mod:`mjadapt.bench.compare`); needs ``methods``, and runs no sweep, map or scaling table.
    """
    t_start = time.perf_counter()
    envvars.check()
    backends.check(backend, address)
    if policy is not None:   # at the door: the file or module must be there (one line if not)
        policy = resolve_source(policy).text
        for t in tasks or task_ids():
            user_policy_key(load_task(t), resolve_source(policy))
    if compare_with is not None:
        if not methods:
            raise TaskError("--compare-with runs only your --method specs beside the reference's rows: "
                            "name at least one")
        if not (Path(compare_with) / "summary.csv").is_file():
            raise TaskError(f"--compare-with {compare_with}: no summary.csv there (a bench folder, e.g. results)")
        sweep, maps, scaling = False, False, False
    out = Path(out)
    outputs.check_folder(out, "bench")
    # the whole plan is validated (tasks, models, methods) before anything is made or deleted
    p = plan(tasks, methods, seeds, quick, variants, steps, sweep, sweep_methods, record_first_seed,
             maps, map_methods, map_seeds, retrain, policy)
    with outputs.claim(out, "bench"):
        return _run_plan(out, p, quick, jobs, progress, scaling, fresh, backend, address, t_start, compare_with)


def estimate_bench(tasks: list[str] | None = None, methods: list[str] | None = None,
                   seeds=None, quick: bool = False, jobs: int | None = None, retrain: bool = False,
                   cost_from: Path = Path("results"), policy: str | None = None) -> str:
    """What ``bench`` with these arguments would run and how long it would take
    (:mod:`mjadapt.bench.estimate`): per-step costs measured in ``cost_from``, runs nothing."""
    from mjadapt.bench import estimate as est

    p = plan(tasks, methods, seeds, quick, retrain=retrain, policy=policy)
    costs = est.StepCosts.from_folder(Path(cost_from))
    scaling = est.scaling_seconds(Path(cost_from), SCALING_QUICK if quick else SCALING_FULL)
    return "\n".join([
        est.estimate(p, costs, _workers(jobs)).text(),
        f"  costs per step from {costs.source or 'no finished bench there: the rough default table'}",
        "  then the scaling table: " + ("not measured for this configuration" if scaling is None
                                         else f"{est.duration(scaling)} (measured)")])


def _workers(jobs: int | None) -> int:
    """The local backend's worker count: --jobs, else one per core."""
    return max(1, jobs or os.cpu_count() or 1)


def _predicted(pending: list[Job], out: Path, jobs) -> str:
    """The pending runs' predicted wall time, from this folder's earlier costs or ./results'."""
    from mjadapt.bench import estimate as est

    folder = out if (out / "summary.csv").is_file() else Path("results")
    costs = est.StepCosts.from_folder(folder)
    e = est.estimate(Plan(main=pending, sweep=[], methods=[], skipped_methods={}), costs, _workers(jobs))
    return (f"{e.runs} runs to go, predicted {est.duration(e.wall_s)} wall "
            f"(costs per step from {costs.source or 'the rough default table'})")


def _run_plan(out: Path, p: Plan, quick: bool, jobs, progress: bool, scaling, fresh: bool, backend: str,
              address, t_start: float, compare_with) -> Path:
    """The planned runs into ``out`` (claimed), then the scaling table and the report."""
    runs_dir = out / "runs"
    if fresh:
        shutil.rmtree(runs_dir, ignore_errors=True)
        (out / "scaling.json").unlink(missing_ok=True)
    runs_dir.mkdir(parents=True, exist_ok=True)
    for m, why in p.skipped_methods.items():
        print(f"mjadapt bench: method {m!r} skipped: it does not import ({why})", file=sys.stderr)
    pending = order([j for j in p.jobs if not is_finished(runs_dir / j.name, j.key)], runs_dir)
    reused = len(p.jobs) - len(pending)
    if progress and reused:
        print(f"bench: {reused} of {len(p.jobs)} runs already finished in {runs_dir}; resuming")
    if progress and pending:
        print(f"bench: {_predicted(pending, out, jobs)}")

    scaling_conf = None
    if scaling:
        scaling_conf = dict(scaling) if isinstance(scaling, dict) else dict(SCALING_QUICK if quick else SCALING_FULL)
    scaling_path = out / "scaling.json"
    scaling_key = config_key({"scaling": scaling_conf, "code": work.sdp_source_hash()}) if scaling_conf else None
    need_scaling = scaling_conf is not None and not _scaling_cached(scaling_path, scaling_key)

    ncores = os.cpu_count() or 1
    workers = max(1, min(jobs or ncores, max(1, len(pending))))
    results, scaling_result = {}, None
    if pending or need_scaling:
        be = make_backend(backend, workers, address, quiet=not progress)
        try:
            workers = be.workers
            results = _dispatch(be, pending, runs_dir, progress)
            if need_scaling:   # alone, so other runs do not disturb its timings
                scaling_result = [r for _, r in be.map(work.scaling, [scaling_conf])][0]
        finally:
            be.close()
    if scaling_result is not None:
        if "error" in scaling_result:
            scaling_result = {"key": scaling_key, "config": scaling_conf, "error": scaling_result["error"]}
        else:
            scaling_result = {"key": scaling_key, "config": scaling_conf, **scaling_result}
            cache.atomic_write_json(scaling_path, scaling_result)
    elif scaling_conf is not None:
        scaling_result = json.loads(scaling_path.read_text())

    failures = {name: r for name, r in results.items() if not r["ok"]}
    for name, r in failures.items():
        print(f"mjadapt bench: run {name} failed: {r['error']}", file=sys.stderr)
    status = {
        "quick": quick, "jobs": workers, "cores": ncores, "git": work.git_revision(),
        "backend": backend, "address": address,
        "wall_s": time.perf_counter() - t_start, "runs_total": len(p.jobs),
        "runs_executed": len(pending), "runs_reused": reused,
        "run_wall_s": {name: r["wall_s"] for name, r in results.items()},
        "failures": {name: {"error": r["error"], "traceback": r.get("traceback")} for name, r in failures.items()},
        "skipped_methods": p.skipped_methods, "methods": p.methods, "notes": p.notes,
    }
    write_report(out, p, status, scaling_result, t_start, compare_with)
    cache.atomic_write_json(out / "bench_status.json", status)
    return out


def _scaling_cached(path: Path, key: str) -> bool:
    try:
        data = json.loads(Path(path).read_text())
        return data.get("key") == key and isinstance(data.get("rows"), list)
    except (OSError, ValueError, AttributeError, RecursionError):
        return False


def _dispatch(be, pending: list[Job], runs_dir: Path, progress: bool) -> dict[str, dict]:
    """Train what the pending runs share (pi*, then surrogates), then run them. name -> result."""
    results: dict[str, dict] = {}
    ship = not be.shares_files
    policy = pending[0].policy if pending else None   # one pi* per bench (``--policy``)
    by_task: dict[str, list[Job]] = {}
    for j in pending:
        by_task.setdefault(j.task, []).append(j)
    tasks = {t: load_task(t) for t in by_task}
    needs = {t: list(dict.fromkeys(v for j in js for v in _unit_variants(j, tasks[t])))
             for t, js in by_task.items()}
    broken: dict[tuple[str, object], str] = {}   # (task, variant or None: pi*) -> error

    def train(units: list[dict]) -> None:
        units = [{**u, "policy": policy} for u in units]
        shared = _shared([(u["task"], []) for u in units], policy) if ship else None
        for unit, r in be.map(work.train, units, shared):
            if not r.get("ok"):
                for v in unit.get("variants") or [None]:
                    broken[(unit["task"], v)] = r.get("error", "unknown error")
            elif ship:
                work.install_files(r.get("files"))

    state = {t: work.trained(t, needs[t], policy) for t in by_task}
    if progress and any(not pol or not all(sur) for pol, sur in state.values()):
        print("bench: training pi* and surrogates that are not cached yet", file=sys.stderr)
    train([{"task": t, "ship": ship} for t, (pol, _) in state.items() if not pol])
    train([{"task": t, "variants": [v], "ship": ship, "needs": _needs(t, [], policy)}
           for t, (pol, sur) in state.items() if (t, None) not in broken
           for v, ok in zip(needs[t], sur) if not ok])

    runnable = []
    for j in pending:
        err = broken.get((j.task, None)) or next(
            (broken[(j.task, v)] for v in _unit_variants(j, tasks[j.task]) if (j.task, v) in broken), None)
        if err is not None:
            results[j.name] = {"name": j.name, "ok": False, "wall_s": 0.0,
                               "error": f"training {j.task} failed: {err}"}
        else:
            runnable.append(j)
    items = [{"job": j, "runs_dir": None if ship else str(runs_dir), "concurrency": be.workers,
              "needs": _needs(j.task, _unit_variants(j, tasks[j.task]), policy) if ship else []}
             for j in runnable]
    shared = _shared([(j.task, _unit_variants(j, tasks[j.task])) for j in runnable], policy) if ship else None
    bar = tqdm(total=len(runnable), desc="bench runs", unit="run", disable=not progress or not runnable,
               dynamic_ncols=True)
    try:
        for item, r in be.map(work.run, items, shared):
            name = item["job"].name
            files = r.pop("files", None)
            if files:
                work.store_files(runs_dir / name, files)
            results[name] = {"name": name, **r}
            bar.update(1)
            bar.set_postfix_str(name)
    finally:
        bar.close()
    return results


def _unit_variants(job: Job, task) -> list:
    """What a job's surrogates are keyed by, in a picklable form: variant names or map points
    (its own, ``nominal`` for ~online methods, the reference point; Job.surrogate_variants)."""
    return [job.grid if getattr(v, "name", "").startswith("map-") else v for v in job.surrogate_variants(task)]


def _needs(task_id: str, variants: list, policy: str | None = None) -> list[str]:
    return work.artifact_files(task_id, variants, policy)


def _shared(pairs: list[tuple[str, list]], policy: str | None = None) -> dict[str, bytes]:
    """The cache files these (task, surrogate variants) read, each once."""
    rels: dict[str, None] = {}
    for task_id, variants in pairs:
        rels.update(dict.fromkeys(_needs(task_id, variants, policy)))
    return work.read_files(rels)


__all__ = ["bench", "plan", "Plan", "Job", "run_job", "is_finished", "config_key", "write_trajectories",
           "read_trajectories", "load_rows", "aggregate", "first_collisions", "markdown_table", "reading", "fmt",
           "write_report", "code_hash", "SWEEP_METHODS", "MAP_METHODS", "ORACLES", "BACKENDS"]
