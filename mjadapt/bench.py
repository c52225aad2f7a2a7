"""``mjadapt bench``: every task x variant x method x seed, a shift sweep and the
SDP scaling curve, written as tables (README.md), CSV files and plots.

Layout of ``out/``::

    runs/<task>-<variant>-s<seed>/              one run.execute call: all methods share tau_opt
    runs/<task>-sweep-<param>=<value>-s0/       the same at one shift-sweep value
        metrics.json          written by run.execute (atomically)
        trajectories.npz      tau_opt and every method's states, actions, errors, solve times
        bench_config.json     written LAST: the run's config key + hashes of the two files above
    scaling.json              rows of mjadapt.sdp.scaling.scaling_table (cached by its config)
    summary.csv, sweep.csv, README.md, bench_status.json, plots/*.png

**Resuming.** A run folder counts as finished iff its ``bench_config.json`` holds
the run's config key (task-file fingerprint, variant and deployment parameters,
methods, seed, steps, and the keys of the cached policy and surrogates) and the
SHA-256 of the ``metrics.json`` and ``trajectories.npz`` beside it. Anything else
(missing, partial, corrupted, stale) is deleted and run again. Code changes of
adapters do not change the key: pass ``fresh=True`` (or delete ``out/runs``) after
changing a method; every ``bench_config.json`` records the git commit and a hash of
the package sources (``code_sha``) it ran with.

**Parallelism.** Independent runs go to a ``ProcessPoolExecutor`` (spawn, one torch
thread per worker). Training (pi*, surrogates) happens once per task in a worker
before that task's runs are submitted, so concurrent runs only read the cache.
``jobs=1`` runs everything in this process. Each run is deterministic given its
seed, except methods with a wall-clock budget (``pso*``), whose iteration count
depends on machine load.

**Shift sweep.** Surrogates are trained per variant; sweep values use the surrogates
of the ``deploy`` variant (training one set per value would cost about a minute of
data collection and fitting per value and task). The MuJoCo deployment model (and
so ``sim-oracle``) uses the swept value; the learned adapters face a model mismatch
away from the deploy value - that is what the sweep measures.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import hashlib
import io
import json
import multiprocessing
import os
import shutil
import subprocess
import sys
import time
import traceback
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable

from mjadapt import cache
from mjadapt.schema import TaskError, as_dict
from mjadapt.tasks import DEFAULT_VARIANT, ROOT, load_task, task_ids

BENCH_VERSION = 1
DEFAULT_SEEDS = 3
#: Quick-mode horizons (steps): short, but long enough for every method to act.
QUICK_STEPS = {"car": 150, "linear-car": 60, "cruise": 400}
QUICK_STEPS_DEFAULT = 60
#: Methods of the shift sweep (those available and requested).
SWEEP_METHODS = ("none", "grid", "lifted-sdp", "grid@10")
#: Methods that read the real deployment model: physical limits, not adapters.
ORACLES = ("sim-oracle", "sim-oracle+cmp", "sim-oracle@10", "sim-oracle@10+cmp")
#: The paper's collision time without adaptation (s), for the reading of the tables.
PAPER_COLLISION_S = {"cruise": 183.0}
SCALING_QUICK = dict(repeats=3, widths=(8, 16, 32), depths=(1, 2), seed=0)
SCALING_FULL = dict(repeats=20, widths=(8, 16, 32, 64), depths=(1, 2, 3), seed=0)

RUN_FILES = ("metrics.json", "trajectories.npz")
CONFIG_FILE = "bench_config.json"


# --------------------------------------------------------------------------- jobs

@dataclass(frozen=True)
class Job:
    """One (task, variant or sweep value, seed) run with all its methods."""

    task: str
    variant: str                      # the variant (its surrogates; its parameters unless swept)
    seed: int
    steps: int
    methods: tuple[str, ...]
    sweep: tuple[str, float] | None = None   # (parameter, value) of a sweep run
    record: bool = False
    key: str = ""

    @property
    def name(self) -> str:
        if self.sweep is not None:
            return f"{self.task}-sweep-{self.sweep[0]}={self.sweep[1]:g}-s{self.seed}"
        return f"{self.task}-{self.variant}-s{self.seed}"

    @property
    def label(self) -> str:
        """The variant column of the CSV files."""
        return self.variant if self.sweep is None else f"sweep-{self.sweep[0]}={self.sweep[1]:g}"

    def params(self, task):
        """Explicit deployment parameters (sweep runs), or None: the variant's own."""
        if self.sweep is None:
            return None
        return task.sweep_variant(*self.sweep).deployment

    def config(self, task) -> dict:
        params = self.params(task)
        deployment = params if params is not None else task.variant(self.variant).deployment
        return {"bench_version": BENCH_VERSION, "task": self.task,
                "task_fingerprint": task.fingerprint(task.raw), "variant": self.variant,
                "deployment": as_dict(deployment),
                "sweep": list(self.sweep) if self.sweep else None,
                "methods": sorted(self.methods), "seed": self.seed, "steps": self.steps,
                "artifacts": _artifact_keys(task, self.variant)}


def _artifact_keys(task, variant: str) -> dict:
    """Keys of the cached pi* and surrogates (they embed the training code versions)."""
    out = {}
    try:
        from mjadapt.policy import policy_key
        out["policy"] = policy_key(task)
        from mjadapt.surrogates import surrogate_key
        out["surrogates"] = surrogate_key(task, variant)
    except Exception as err:  # a broken module: the run will fail and say why
        out["error"] = f"{err.__class__.__name__}: {err}"
    return out


def config_key(config: dict) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()[:20]


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def is_finished(folder: Path, key: str) -> bool:
    """True iff ``folder`` holds a complete run of config ``key`` (see the module doc)."""
    folder = Path(folder)
    try:
        conf = json.loads((folder / CONFIG_FILE).read_text())
        if conf.get("key") != key:
            return False
        for name in RUN_FILES:
            if conf.get("sha256", {}).get(name) != _sha256(folder / name):
                return False
        metrics = json.loads((folder / "metrics.json").read_text())
        return sorted(r["method"] for r in metrics["runs"]) == sorted(conf["config"]["methods"])
    except (OSError, ValueError, KeyError, TypeError):
        return False


# --------------------------------------------------------------------------- trajectories

def write_trajectories(path: Path, tau_opt, traces: Iterable, dt: float, state_names) -> None:
    """tau_opt and each method's arrays, as ``<method>:states`` etc., atomically."""
    import numpy as np

    traces = list(traces)
    arrays = {"tau_opt": np.asarray(tau_opt, float), "dt": np.float64(dt),
              "state_names": np.array(list(state_names)),
              "methods": np.array([t.method for t in traces])}
    for t in traces:
        arrays[f"{t.method}:states"] = np.asarray(t.states, float)
        arrays[f"{t.method}:actions"] = np.asarray(t.actions, float)
        arrays[f"{t.method}:errors"] = np.asarray(t.errors, float)
        arrays[f"{t.method}:solve_ms"] = np.array([np.nan if v is None else v for v in t.solve_ms], float)
        for k, v in t.extras.items():
            arrays[f"{t.method}:extra:{k}"] = np.asarray(v, float)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    cache.atomic_write_bytes(path, buf.getvalue())


def read_trajectories(path: Path) -> dict:
    """{"tau_opt", "dt", "state_names", "methods": {m: {"states", "actions", "errors",
    "solve_ms", "extras": {...}}}} from a ``trajectories.npz``."""
    import numpy as np

    with np.load(path, allow_pickle=False) as data:
        out = {"tau_opt": data["tau_opt"], "dt": float(data["dt"]),
               "state_names": [str(s) for s in data["state_names"]], "methods": {}}
        for m in method_order(str(s) for s in data["methods"]):
            out["methods"][m] = {k: data[f"{m}:{k}"] for k in ("states", "actions", "errors", "solve_ms")}
            prefix = f"{m}:extra:"
            out["methods"][m]["extras"] = {k[len(prefix):]: data[k] for k in data.files if k.startswith(prefix)}
    return out


# --------------------------------------------------------------------------- one run (worker side)

def _init_worker(quiet: bool) -> None:
    os.environ.setdefault("MUJOCO_GL", "disable")
    import torch

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    if quiet:
        warnings.simplefilter("ignore")


def _prepare(task_id: str, variants: tuple[str, ...]) -> dict:
    """Train (or load) pi* and the surrogates of each variant, so runs only read caches."""
    from mjadapt import policy as policy_mod
    from mjadapt import surrogates as sur_mod

    t0 = time.perf_counter()
    task = load_task(task_id)
    pi = policy_mod.load_or_train(task, progress=False)
    for v in variants:
        sur_mod.load_or_train(task, v, pi, progress=False)
    return {"task": task_id, "wall_s": time.perf_counter() - t0}


def _trained(task_id: str, variants: Iterable[str]) -> bool:
    """Whether pi* and the surrogates of every variant are already in the cache."""
    try:
        from mjadapt import surrogates as sur_mod
        from mjadapt.policy import policy_key

        task = load_task(task_id)
        if cache.load_any("policy", task.id, "training", policy_key(task)) is None:
            return False
        return all(cache.load_any(sur_mod.KIND, task.id, v, sur_mod.surrogate_key(task, v)) is not None
                   for v in variants)
    except Exception:  # noqa: BLE001 - let the prepare job report it
        return False


def _execute(job: Job, task, folder: Path, on_trace) -> dict:
    """run.execute with the job's deployment params and a per-method trace callback."""
    from mjadapt import run

    _, result = run.execute(job.task, job.variant, "deployment", list(job.methods), job.seed,
                            job.steps, folder, record=job.record, progress=False,
                            on_trace=on_trace, params=job.params(task))
    return result


def run_job(job: Job, runs_dir: Path, concurrency: int = 1) -> dict:
    """Run one job into ``runs_dir/<job.name>`` from scratch; bench_config.json goes last.

    concurrency: how many runs shared the machine (recorded: it inflates solve times)."""
    from mjadapt import policy as policy_mod

    folder = Path(runs_dir) / job.name
    t0 = time.perf_counter()
    code_start = code_hash()
    try:
        if folder.exists():
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        task = load_task(job.task)
        config = job.config(task)
        traces = []
        _execute(job, task, folder, traces.append)
        tau = policy_mod.load_or_train(task, progress=False).tau_opt[: job.steps + 1]
        write_trajectories(folder / "trajectories.npz", tau, traces, task.episode.dt,
                           task.episode.state_names)
        wall = time.perf_counter() - t0
        if code_hash() != code_start:
            code_start = None   # the sources changed while the run ran: provenance unknown
        cache.atomic_write_json(folder / CONFIG_FILE, {
            "key": job.key, "config": config, "job": asdict(job), "wall_s": wall,
            "concurrency": concurrency, "cores": os.cpu_count(),
            "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "git": _git_revision(),
            "code_sha": code_start,
            "sha256": {name: _sha256(folder / name) for name in RUN_FILES}})
        return {"name": job.name, "ok": True, "wall_s": wall}
    except Exception as err:
        tb = traceback.format_exc(limit=6)
        return {"name": job.name, "ok": False, "wall_s": time.perf_counter() - t0,
                "error": f"{err.__class__.__name__}: {err}", "traceback": tb}


def _run_job_in_worker(job: Job, runs_dir: str, concurrency: int) -> dict:
    return run_job(job, Path(runs_dir), concurrency)


def _scaling_job(config: dict) -> dict:
    from mjadapt.sdp.scaling import scaling_table

    t0 = time.perf_counter()
    rows = scaling_table(config["repeats"], tuple(config["widths"]), tuple(config["depths"]),
                         config["seed"])
    return {"rows": rows, "wall_s": time.perf_counter() - t0}


def code_hash() -> str:
    """SHA-256 of the package sources that shape a run (all but bench.py and plots.py):
    recorded per run, so a change of code between runs can be seen."""
    pkg = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(pkg.rglob("*.py")):
        if path.name in ("bench.py", "plots.py") and path.parent == pkg:
            continue
        h.update(path.relative_to(pkg).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def _git_revision() -> str | None:
    try:
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (rev + ("-dirty" if dirty else "")) or None
    except (OSError, subprocess.SubprocessError):
        return None


# --------------------------------------------------------------------------- planning

@dataclass
class Plan:
    main: list[Job]
    sweep: list[Job]
    methods: list[str]
    skipped_methods: dict[str, str]
    notes: list[str] = field(default_factory=list)


def _methods(methods: list[str] | None) -> tuple[list[str], dict[str, str]]:
    """Requested methods (must all work), or every available method that imports."""
    from mjadapt.adapters import adapter_class, available_methods
    from mjadapt.run import resolve_methods

    if methods:
        return resolve_methods(list(methods)), {}
    ok, skipped = [], {}
    for m in available_methods():
        try:
            adapter_class(m)
            ok.append(m)
        except Exception as err:  # noqa: BLE001 - a broken module must not stop the bench
            skipped[m] = f"{err.__class__.__name__}: {err}"
    return resolve_methods(ok), skipped


def _seed_list(seeds: int | Iterable[int] | None, quick: bool) -> list[int]:
    if seeds is None:
        return [0] if quick else list(range(DEFAULT_SEEDS))
    if isinstance(seeds, int):
        if seeds < 1:
            raise TaskError(f"--seeds {seeds}: must be >= 1")
        return list(range(seeds))
    return sorted({int(s) for s in seeds})


def _steps_for(task, quick: bool, steps: int | dict | None) -> int:
    horizon = task.episode.steps
    if isinstance(steps, dict):
        steps = steps.get(task.id)
    if steps is None:
        steps = QUICK_STEPS.get(task.id, QUICK_STEPS_DEFAULT) if quick else horizon
    if steps < 1:
        raise TaskError(f"{task.id}: steps {steps}: must be >= 1")
    return int(min(steps, horizon))  # never past the task horizon (tau_opt ends there)


def plan(tasks=None, methods=None, seeds=None, quick=False, variants=None, steps=None,
         sweep=True, sweep_methods=None, record_first_seed=False) -> Plan:
    task_list = [load_task(t) for t in (tasks or task_ids())]
    mlist, skipped = _methods(methods)
    seed_list = _seed_list(seeds, quick)
    main, sweep_jobs, notes = [], [], []
    for task in task_list:
        n = _steps_for(task, quick, steps)
        for vname in variants or [DEFAULT_VARIANT]:
            task.variant(vname)  # validates
            for i, s in enumerate(seed_list):
                main.append(Job(task.id, vname, s, n, tuple(mlist), record=record_first_seed and i == 0))
    if sweep:
        wanted = sweep_methods or [m for m in SWEEP_METHODS if m in mlist]
        wanted = [m for m in mlist if m in wanted]
        swept = [t for t in task_list if t.sweep]
        if quick and swept:  # the cheapest task: fewest quick steps
            swept = [min(swept, key=lambda t: _steps_for(t, quick, steps))]
        for task in swept:
            n = _steps_for(task, quick, steps)
            params = task.sweep[:1] if quick else task.sweep
            for param, values in params:
                vals = (values[0], values[-1]) if quick else values
                for value in vals:
                    sweep_jobs.append(Job(task.id, DEFAULT_VARIANT, 0, n, tuple(wanted),
                                          sweep=(param, float(value))))
        if quick and swept:
            p, vals = swept[0].sweep[0]
            notes.append(f"Quick mode: the shift sweep covers only `{swept[0].id}` / `{p}` at its two "
                         f"extreme values ({vals[0]:g}, {vals[-1]:g}); run without --quick for all.")
    else:
        notes.append("The shift sweep was not run (sweep disabled).")
    keyed = []
    for job_list in (main, sweep_jobs):
        out = []
        for job in job_list:
            task = next(t for t in task_list if t.id == job.task)
            out.append(Job(**{**asdict(job), "methods": tuple(job.methods),
                              "sweep": tuple(job.sweep) if job.sweep else None,
                              "key": config_key(job.config(task))}))
        keyed.append(out)
    return Plan(keyed[0], keyed[1], mlist, skipped, notes)


# --------------------------------------------------------------------------- the bench

def bench(tasks: list[str] | None = None, methods: list[str] | None = None,
          seeds: int | Iterable[int] | None = None, quick: bool = False, out: Path = Path("results"),
          jobs: int | None = None, progress: bool = True, *, variants: list[str] | None = None,
          steps: int | dict | None = None, sweep: bool = True, sweep_methods: list[str] | None = None,
          scaling: bool | dict = True, record_first_seed: bool = False, fresh: bool = False) -> Path:
    """Run (or resume) the benchmark into ``out`` and write its tables and plots; returns ``out``.

    tasks/methods: ids (default: all tasks; every available method). seeds: a count K
    (seeds 0..K-1) or a list (default 3, quick 1). quick: one seed, short horizons
    (QUICK_STEPS), a 2-value sweep and a small scaling table, all methods. jobs: parallel
    workers (default os.cpu_count(); 1 = in this process). variants: default ["deploy"].
    steps: override the horizon (int, or {task: int}). scaling: False, True, or a dict of
    scaling_table arguments. record_first_seed: a recording.rrd for the first seed of each
    task (needs run.execute with ``on_trace``). fresh: discard finished runs.
    """
    t_start = time.perf_counter()
    out = Path(out)
    runs_dir = out / "runs"
    if fresh:
        shutil.rmtree(runs_dir, ignore_errors=True)
        (out / "scaling.json").unlink(missing_ok=True)
    runs_dir.mkdir(parents=True, exist_ok=True)
    p = plan(tasks, methods, seeds, quick, variants, steps, sweep, sweep_methods, record_first_seed)
    for m, why in p.skipped_methods.items():
        print(f"mjadapt bench: method {m!r} skipped: it does not import ({why})", file=sys.stderr)
    all_jobs = p.main + p.sweep
    pending = [j for j in all_jobs if not is_finished(runs_dir / j.name, j.key)]
    pending.sort(key=lambda j: -j.steps * len(j.methods))
    reused = len(all_jobs) - len(pending)
    if progress and reused:
        print(f"bench: {reused} of {len(all_jobs)} runs already finished in {runs_dir}; resuming")

    scaling_conf = None
    if scaling:
        scaling_conf = dict(scaling) if isinstance(scaling, dict) else dict(SCALING_QUICK if quick else SCALING_FULL)
    scaling_path = out / "scaling.json"
    scaling_key = config_key({"scaling": scaling_conf, "code": _sdp_source_hash()}) if scaling_conf else None
    need_scaling = scaling_conf is not None and not _scaling_cached(scaling_path, scaling_key)

    ncores = os.cpu_count() or 1
    workers = max(1, min(jobs or ncores, max(1, len(pending))))
    results = _dispatch(pending, runs_dir, workers, progress, scaling_conf if need_scaling else None)
    scaling_result = results.pop("__scaling__", None)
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
        "quick": quick, "jobs": workers, "cores": ncores, "git": _git_revision(),
        "wall_s": time.perf_counter() - t_start, "runs_total": len(all_jobs),
        "runs_executed": len(pending), "runs_reused": reused,
        "run_wall_s": {name: r["wall_s"] for name, r in results.items()},
        "failures": {name: {"error": r["error"], "traceback": r.get("traceback")} for name, r in failures.items()},
        "skipped_methods": p.skipped_methods, "methods": p.methods, "notes": p.notes,
    }
    write_report(out, p, status, scaling_result, t_start)
    cache.atomic_write_json(out / "bench_status.json", status)
    return out


def _scaling_cached(path: Path, key: str) -> bool:
    try:
        data = json.loads(Path(path).read_text())
        return data.get("key") == key and isinstance(data.get("rows"), list)
    except (OSError, ValueError):
        return False


def _sdp_source_hash() -> str:
    h = hashlib.sha256()
    for path in sorted((Path(__file__).resolve().parent / "sdp").glob("*.py")):
        h.update(path.name.encode() + path.read_bytes())
    return h.hexdigest()[:16]


def _dispatch(pending: list[Job], runs_dir: Path, workers: int, progress: bool,
              scaling_conf: dict | None) -> dict[str, dict]:
    """Prepare each task once, then its runs; the scaling table last, alone. name -> result."""
    from tqdm.auto import tqdm

    results: dict[str, dict] = {}
    by_task: dict[str, list[Job]] = {}
    for j in pending:
        by_task.setdefault(j.task, []).append(j)
    bar = tqdm(total=len(pending), desc="bench runs", unit="run", disable=not progress or not pending,
               dynamic_ncols=True)

    def prepare_failed(task_id: str, error: str) -> None:
        for j in by_task[task_id]:
            results[j.name] = {"name": j.name, "ok": False, "wall_s": 0.0,
                               "error": f"training {task_id} failed: {error}"}
            bar.update(1)

    variants = {t: tuple(sorted({j.variant for j in js})) for t, js in by_task.items()}
    trained = {t: _trained(t, variants[t]) for t in by_task}
    if workers == 1:
        import torch

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        quiet = warnings.catch_warnings()
        quiet.__enter__()
        if not progress:
            warnings.simplefilter("ignore")
        try:
            for task_id, task_jobs in by_task.items():
                if not trained[task_id]:
                    bar.set_postfix_str(f"training {task_id}")
                    try:
                        _prepare(task_id, variants[task_id])
                    except Exception as err:  # noqa: BLE001
                        prepare_failed(task_id, f"{err.__class__.__name__}: {err}")
                        continue
                for j in task_jobs:
                    bar.set_postfix_str(j.name)
                    results[j.name] = run_job(j, runs_dir)
                    bar.update(1)
            if scaling_conf is not None:
                bar.set_postfix_str("scaling table")
                results["__scaling__"] = _safe_scaling(scaling_conf)
        finally:
            quiet.__exit__(None, None, None)
            torch.set_num_threads(threads)
            bar.close()
        return results

    ctx = multiprocessing.get_context("spawn")
    ex = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                initargs=(not progress,))
    try:
        futures: dict[cf.Future, tuple[str, Any]] = {}
        for task_id in by_task:  # training first: it gates that task's runs
            if not trained[task_id]:
                futures[ex.submit(_prepare, task_id, variants[task_id])] = ("prepare", task_id)
        for task_id in by_task:
            if trained[task_id]:
                for j in by_task[task_id]:
                    futures[ex.submit(_run_job_in_worker, j, str(runs_dir), workers)] = ("run", j)
        while futures:
            done, _ = cf.wait(list(futures), return_when=cf.FIRST_COMPLETED)
            for f in done:
                kind, what = futures.pop(f)
                if kind == "prepare":
                    try:
                        f.result()
                    except Exception as err:  # noqa: BLE001
                        prepare_failed(what, f"{err.__class__.__name__}: {err}")
                        continue
                    for j in by_task[what]:
                        futures[ex.submit(_run_job_in_worker, j, str(runs_dir), workers)] = ("run", j)
                else:
                    try:
                        results[what.name] = f.result()
                    except Exception as err:  # noqa: BLE001 - e.g. a worker died
                        results[what.name] = {"name": what.name, "ok": False, "wall_s": 0.0,
                                              "error": f"{err.__class__.__name__}: {err}"}
                    bar.update(1)
                    bar.set_postfix_str(what.name)
        bar.close()
        if scaling_conf is not None:  # alone, so other runs do not disturb its timings
            try:
                results["__scaling__"] = ex.submit(_safe_scaling, scaling_conf).result()
            except Exception as err:  # noqa: BLE001
                results["__scaling__"] = {"error": f"{err.__class__.__name__}: {err}"}
    except BaseException:
        # Ctrl-C (or a bug here): stop our own workers now; unfinished runs have no
        # bench_config.json, so the next invocation re-runs them.
        bar.close()
        workers_ = list(getattr(ex, "_processes", {}).values())
        ex.shutdown(wait=False, cancel_futures=True)
        for proc in workers_:
            if proc.is_alive():
                proc.terminate()
        raise
    ex.shutdown(wait=True)
    return results


def _safe_scaling(conf: dict) -> dict:
    try:
        return _scaling_job(conf)
    except Exception as err:  # noqa: BLE001 - the colleague's module may be missing
        return {"error": f"{err.__class__.__name__}: {err}"}


# --------------------------------------------------------------------------- tables

LOWER, HIGHER, NEAR_ONE = "lower", "higher", "near-one"


def load_rows(runs_dir: Path, jobs: Iterable[Job]) -> list[dict]:
    """One row per finished run x method: task, variant, seed, steps (+ sweep), then metrics."""
    rows = []
    for j in jobs:
        folder = Path(runs_dir) / j.name
        if not is_finished(folder, j.key):
            continue
        result = json.loads((folder / "metrics.json").read_text())
        lead = {"task": j.task, "variant": j.label, "seed": j.seed, "steps": result["steps"]}
        if j.sweep is not None:
            lead.update(surrogate_variant=j.variant, parameter=j.sweep[0], value=j.sweep[1])
        for r in result["runs"]:
            rows.append({**lead, **r, "run": j.name})
    return rows


def _csv_value(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (dict, list)):
        return json.dumps(v, sort_keys=True)
    return str(v)


def write_csv(path: Path, rows: list[dict]) -> None:
    columns = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([_csv_value(r.get(c)) for c in columns])
    cache.atomic_write_text(path, buf.getvalue())


def _vals(rows, key):
    return [r[key] for r in rows if r.get(key) is not None]


def aggregate(rows: list[dict]) -> list[dict]:
    """Per method over seeds (rows of one task and variant), in the order methods appear.

    tracking error: mean and sample std of the per-seed means; max error, min gap and
    lowest coverage: the worst seed; collisions: seeds that collided; gap < D_safe,
    fallbacks, coverage: means; solve ms: median of the per-seed medians and the
    largest per-seed p95.
    """
    import numpy as np

    out = []
    for m in method_order(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == m]
        err = _vals(rs, "tracking_error_mean")
        pick = {
            "tracking_error_max": max, "min_gap_m": min, "safe_gap_violation_s": np.mean,
            "solve_ms_median": np.median, "solve_ms_p95": max, "fallback_steps": np.mean,
            "certificate_coverage": np.mean, "certificate_coverage_min": min,
        }
        agg = {"method": m, "seeds": len(rs), "steps": rs[0]["steps"],
               "tracking_error_mean": float(np.mean(err)) if err else None,
               "tracking_error_std": float(np.std(err, ddof=1)) if len(err) > 1 else None}
        for key, fn in pick.items():
            v = _vals(rs, key)
            agg[key] = float(fn(v)) if v else None
        col = _vals(rs, "collided")
        agg["collisions"] = int(sum(bool(c) for c in col)) if col else None
        out.append(agg)
    return out


def method_order(methods: Iterable[str]) -> list[str]:
    """Distinct methods in registry order (``none`` first), unknown ids after them."""
    from mjadapt.adapters import METHODS

    rank = {m: i for i, m in enumerate(METHODS)}
    seen = list(dict.fromkeys(methods))
    return sorted(seen, key=lambda m: (rank.get(m, len(rank)), seen.index(m)))


def fmt(x: Any) -> str:
    """How numbers appear in the tables (4 significant digits; '—' for null)."""
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    return f"{x:.4g}"


def _best(values: list, better: str) -> set[int]:
    """Indices of the best values (ties included); empty when all values are equal."""
    idx = [i for i, v in enumerate(values) if v is not None]
    if len(idx) < 2 or len({values[i] for i in idx}) == 1:
        return set()
    score = {LOWER: lambda v: v, HIGHER: lambda v: -v, NEAR_ONE: lambda v: abs(v - 1.0)}[better]
    top = min(score(values[i]) for i in idx)
    return {i for i in idx if score(values[i]) <= top + 1e-12 * max(1.0, abs(top))}


def task_columns(agg: list[dict]) -> list[tuple[str, str, str | None]]:
    """(header, key, better) of a task table; cruise columns only where they apply."""
    steps = agg[0]["steps"] if agg else 0
    cols = [("method", "method", None),
            ("tracking error (mean ± std)", "tracking_error_mean", LOWER),
            ("max error", "tracking_error_max", LOWER)]
    if any(a["min_gap_m"] is not None for a in agg):
        cols += [("min gap (m)", "min_gap_m", HIGHER), ("collisions (seeds)", "collisions", LOWER),
                 ("gap < D_safe (s)", "safe_gap_violation_s", LOWER)]
    cols += [("solve ms median", "solve_ms_median", LOWER), ("solve ms p95", "solve_ms_p95", LOWER),
             (f"fallbacks (of {steps} steps)", "fallback_steps", LOWER),
             ("certificate coverage", "certificate_coverage", NEAR_ONE)]
    return cols


def _cell(a: dict, key: str) -> str:
    if key == "method":
        return f"`{a['method']}`"
    if key == "tracking_error_mean" and a["tracking_error_std"] is not None:
        return f"{fmt(a[key])} ± {fmt(a['tracking_error_std'])}"
    if key == "collisions" and a[key] is not None:
        return f"{a[key]}/{a['seeds']}"
    if key == "certificate_coverage" and a[key] is not None and a["certificate_coverage_min"] is not None \
            and fmt(a["certificate_coverage_min"]) != fmt(a[key]):
        return f"{fmt(a[key])} (min {fmt(a['certificate_coverage_min'])})"
    return fmt(a[key])


def markdown_table(agg: list[dict]) -> str:
    cols = task_columns(agg)
    lines = ["| " + " | ".join(h for h, _, _ in cols) + " |",
             "|" + "|".join(":---" if k == "method" else "---:" for _, k, _ in cols) + "|"]
    best = {k: _best([a[k] for a in agg], b) for _, k, b in cols if b}
    for i, a in enumerate(agg):
        cells = []
        for _, k, b in cols:
            c = _cell(a, k)
            cells.append(f"**{c}**" if b and i in best[k] else c)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def first_collisions(runs_dir: Path, jobs: Iterable[Job]) -> dict[str, float]:
    """Earliest time (s, over seeds) at which each method's gap reached 0, from trajectories."""
    import numpy as np

    out: dict[str, float] = {}
    for j in jobs:
        path = Path(runs_dir) / j.name / "trajectories.npz"
        if not is_finished(path.parent, j.key):
            continue
        tr = read_trajectories(path)
        for m, d in tr["methods"].items():
            gap = d["extras"].get("gap")
            if gap is not None and (gap <= 0).any():
                t = float(np.argmax(gap <= 0) * tr["dt"])
                out[m] = min(out.get(m, t), t)
    return out


def reading(agg: list[dict], task, steps: int, collisions_at: dict[str, float] | None = None) -> list[str]:
    """Plain-language facts computed from the aggregated table (no canned claims)."""
    by = {a["method"]: a for a in agg}
    scored = [a for a in agg if a["tracking_error_mean"] is not None]
    if not scored:
        return ["No finished runs."]
    out = []
    best = min(scored, key=lambda a: a["tracking_error_mean"])
    out.append(f"`{best['method']}` tracks τ_opt best: mean tracking error {fmt(best['tracking_error_mean'])}.")
    if best["method"] in ORACLES:
        adapters = [a for a in scored if a["method"] not in ORACLES]
        if adapters:
            b2 = min(adapters, key=lambda a: a["tracking_error_mean"])
            if b2["method"] == "none":
                out.append(f"`{best['method']}` reads the real MuJoCo model (an oracle); no method on the "
                           f"learned surrogates beats `none` ({fmt(b2['tracking_error_mean'])}).")
            else:
                out.append(f"`{best['method']}` reads the real MuJoCo model (an oracle); the best method on "
                           f"the learned surrogates is `{b2['method']}` ({fmt(b2['tracking_error_mean'])}).")
    elif best["method"] == "none" and len(scored) > 1:
        out.append("No adaptation method improves on π* unchanged here.")
    none = by.get("none")
    if none and none["tracking_error_mean"]:
        ratios = sorted((a["tracking_error_mean"] / none["tracking_error_mean"], a["method"])
                        for a in scored if a["method"] != "none")
        if ratios:
            out.append("Mean tracking error relative to `none` (π* unchanged, "
                       f"{fmt(none['tracking_error_mean'])}): "
                       + ", ".join(f"`{m}` {r:.3g}×" for r, m in ratios) + ".")
        paper = by.get("paper-sdp")
        if paper and paper["tracking_error_mean"] is not None:
            d = (paper["tracking_error_mean"] - none["tracking_error_mean"]) / none["tracking_error_mean"]
            if abs(d) < 0.01:
                verdict = "does not change the tracking error of `none` (difference below 1 %)"
            elif d < 0:
                verdict = f"improves on `none` by {-100 * d:.3g} %"
            else:
                verdict = f"is worse than `none` by {100 * d:.3g} %"
            spread = [x for x in (paper["tracking_error_std"], none["tracking_error_std"]) if x is not None]
            if spread:
                gap = abs(paper["tracking_error_mean"] - none["tracking_error_mean"])
                verdict += (" — more than" if gap > max(spread) else " — within") + " the spread over seeds"
            fb = paper["fallback_steps"]
            tail = "" if fb is None else (f"; its comparison step kept π* (or its solver failed) in "
                                          f"{fmt(fb)} of {steps} steps on average")
            out.append(f"`paper-sdp` {verdict}{tail}.")
    if any(a["collisions"] is not None for a in agg):
        n = agg[0]["seeds"]
        hit = [a["method"] for a in agg if a["collisions"]]
        safe = [a["method"] for a in agg if a["collisions"] == 0]
        when = collisions_at or {}
        if none and none["collisions"]:
            out.append(f"`none` collided with the lead car in {none['collisions']} of {n} seeds"
                       + (f" (first at t = {when['none']:g} s)" if "none" in when else "")
                       + "; collision-free in every seed: "
                       + (", ".join(f"`{m}`" for m in safe) or "no method") + ".")
            others = [m for m in hit if m != "none"]
            if others:
                out.append("Also collided: " + ", ".join(
                    f"`{m}`" + (f" (t = {when[m]:g} s)" if m in when else "") for m in others) + ".")
        elif hit:
            out.append("Collisions in some seed: " + ", ".join(
                f"`{m}`" + (f" (t = {when[m]:g} s)" if m in when else "") for m in hit) + ".")
        else:
            out.append(f"No method collided in this horizon ({steps} steps = {steps * task.episode.dt:g} s); "
                       f"smallest gap {fmt(min(a['min_gap_m'] for a in agg if a['min_gap_m'] is not None))} m.")
        paper_t = PAPER_COLLISION_S.get(task.id)
        if paper_t is not None and steps * task.episode.dt < paper_t:
            out.append(f"The horizon ({steps * task.episode.dt:g} s) ends before the paper's collision "
                       f"without adaptation (t = {paper_t:g} s), so collisions cannot be compared with it here.")
        elif paper_t is not None:
            out.append(f"(The paper reports a collision without adaptation at t = {paper_t:g} s.)")
    cov = [(a["certificate_coverage_min"], a["method"]) for a in agg if a["certificate_coverage_min"] is not None]
    if cov:
        low, m = min(cov)
        if low >= 1.0:
            out.append("Certificate coverage is 1 at every certified step of every run, as a sound "
                       "reach certificate requires.")
        elif low >= 0.99:
            out.append(f"Certificate coverage is ≥ {fmt(low)} at every certified step (lowest: `{m}`): "
                       "1 up to Monte-Carlo and solver tolerance.")
        else:
            out.append(f"**Certificate coverage falls to {fmt(low)}** (`{m}`): some Monte-Carlo samples left "
                       "the certified ellipsoid; the certificate is wrong there.")
    timed = [(a["solve_ms_median"], a["method"]) for a in agg if a["solve_ms_median"] is not None]
    if len(timed) > 1:
        (lo, mlo), (hi, mhi) = min(timed), max(timed)
        out.append(f"Per-step decision time (median): fastest `{mlo}` {fmt(lo)} ms, slowest `{mhi}` {fmt(hi)} ms.")
    if steps < task.episode.steps:
        out.append(f"Horizon shortened to {steps} of {task.episode.steps} steps "
                   f"({steps * task.episode.dt:g} s of {task.episode.steps * task.episode.dt:g} s).")
    return out


# --------------------------------------------------------------------------- the report

def write_report(out: Path, p: Plan, status: dict, scaling_result: dict | None,
                 t_start: float | None = None) -> None:
    """summary.csv, sweep.csv, plots/ and README.md from the finished run folders."""
    runs_dir = out / "runs"
    main_rows = load_rows(runs_dir, p.main)
    sweep_rows = load_rows(runs_dir, p.sweep)
    write_csv(out / "summary.csv", main_rows)
    if p.sweep:
        write_csv(out / "sweep.csv", sweep_rows)
    figures, plot_errors = _make_plots(out, p, main_rows, sweep_rows, scaling_result)
    if t_start is not None:
        status["wall_s"] = time.perf_counter() - t_start
    text = _readme(out, p, status, main_rows, sweep_rows, scaling_result, figures, plot_errors)
    cache.atomic_write_text(out / "README.md", text)


def _make_plots(out, p, main_rows, sweep_rows, scaling_result):
    figures: dict[str, list[tuple[str, str]]] = {}
    errors: list[str] = []
    try:
        from mjadapt import plots
    except Exception as err:  # noqa: BLE001
        return figures, [f"plots unavailable: {err.__class__.__name__}: {err}"]
    pdir = out / "plots"
    pdir.mkdir(parents=True, exist_ok=True)

    def attempt(group: str, title: str, fn, *args):
        try:
            path = fn(*args)
            if path is not None:
                figures.setdefault(group, []).append((title, Path(path).relative_to(out).as_posix()))
        except Exception as err:  # noqa: BLE001 - a broken plot must not lose the tables
            errors.append(f"{title}: {err.__class__.__name__}: {err}")

    for (tid, variant), jobs in _group_main(p).items():
        task = load_task(tid)
        trajs = {}
        for j in jobs:
            if is_finished(out / "runs" / j.name, j.key):
                trajs[j.seed] = read_trajectories(out / "runs" / j.name / "trajectories.npz")
        if not trajs:
            continue
        group = f"{tid}/{variant}"
        stem = f"{tid}-{variant}"
        first = trajs[min(trajs)]
        attempt(group, f"τ_opt and trajectories (seed {min(trajs)})", plots.trajectories,
                pdir / f"{stem}-trajectories.png", task, first)
        if task.scenario == "cruise":
            attempt(group, f"gap and relative speed with D_safe (seed {min(trajs)})", plots.cruise_gap,
                    pdir / f"{stem}-gap.png", task, first)
        attempt(group, "tracking error over time", plots.tracking_error, pdir / f"{stem}-error.png", task, trajs)
        attempt(group, "per-step solve time", plots.solve_times, pdir / f"{stem}-solve-ms.png", task, trajs)
    for (tid, param), rows in _group_sweep(sweep_rows).items():
        task = load_task(tid)
        attempt(f"sweep {tid}/{param}", f"tracking error vs {param}", plots.sweep,
                pdir / f"sweep-{tid}-{param}.png", task, param, rows,
                getattr(task.variant(DEFAULT_VARIANT).deployment, param))
    if scaling_result and scaling_result.get("rows"):
        attempt("scaling", "SDP solve time vs network size", plots.scaling, pdir / "scaling.png",
                scaling_result["rows"])
    return figures, errors


def _group_main(p: Plan) -> dict[tuple[str, str], list[Job]]:
    groups: dict[tuple[str, str], list[Job]] = {}
    for j in p.main:
        groups.setdefault((j.task, j.variant), []).append(j)
    return groups


def _group_sweep(rows: list[dict]) -> dict[tuple[str, str], list[dict]]:
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["task"], r["parameter"]), []).append(r)
    return groups


def _finished_runs_info(runs_dir: Path, jobs: Iterable[Job]) -> tuple[float, int]:
    """Summed wall time of the finished runs and the largest concurrency they ran at."""
    total, conc = 0.0, 1
    for j in jobs:
        try:
            conf = json.loads((runs_dir / j.name / CONFIG_FILE).read_text())
            total += float(conf["wall_s"])
            conc = max(conc, int(conf.get("concurrency", 1)))
        except (OSError, ValueError, KeyError, TypeError):
            pass
    return total, conc


def _readme(out, p, status, main_rows, sweep_rows, scaling_result, figures, plot_errors) -> str:
    L: list[str] = []
    mode = "quick" if status["quick"] else "full"
    seeds = sorted({j.seed for j in p.main})
    compute_s, concurrency = _finished_runs_info(out / "runs", p.main + p.sweep)
    L += ["# mjadapt benchmark results", "",
          f"`mjadapt bench{' --quick' if status['quick'] else ''}` ({mode} mode), written "
          f"{time.strftime('%Y-%m-%d %H:%M')}, code at git `{status.get('git') or 'unknown'}`.", "",
          f"* Tasks: {', '.join(f'`{t}`' for t in dict.fromkeys(j.task for j in p.main))}; "
          f"variants: {', '.join(f'`{v}`' for v in dict.fromkeys(j.variant for j in p.main))}; "
          f"seeds: {', '.join(map(str, seeds))}.",
          f"* Methods: {', '.join(f'`{m}`' for m in method_order(p.methods))}.",
          f"* Wall time of this invocation: {status['wall_s']:.0f} s on {status['cores']} cores with "
          f"{status['jobs']} parallel run(s); {status['runs_executed']} run(s) executed, "
          f"{status['runs_reused']} reused from an earlier invocation. Compute time of all "
          f"{status['runs_total']} runs in this folder: {compute_s:.0f} s.",
          f"* Solve times are wall-clock per step, measured while up to {concurrency} runs shared "
          f"{status['cores']} cores: contention inflates them. `pso*` methods have a wall-clock "
          "budget, so their results depend on load; every other method is deterministic given the seed.",
          "* Tracking error at step t is ‖τ_opt(t) − s_t‖₂ over the task's state vector (DESIGN §2), "
          "averaged over the episode; **bold** marks the best value of a column (none when all are equal).",
          "* Per-run data: `summary.csv` (one row per run × method, every metrics field), "
          "`runs/*/metrics.json`, `runs/*/trajectories.npz`.", ""]
    for note in p.notes:
        L.append(f"> {note}")
        L.append("")
    if p.skipped_methods:
        L += ["**Methods skipped because they do not import in this checkout:**", ""]
        L += [f"* `{m}`: {why}" for m, why in p.skipped_methods.items()] + [""]
    if status["failures"]:
        L += ["**Failed runs (not in the tables):**", ""]
        L += [f"* `{n}`: {f['error']}" for n, f in status["failures"].items()] + [""]
    if plot_errors:
        L += ["**Plots that failed:**", ""] + [f"* {e}" for e in plot_errors] + [""]

    for (tid, variant), jobs in _group_main(p).items():
        task = load_task(tid)
        rows = [r for r in main_rows if r["task"] == tid and r["variant"] == variant]
        steps = jobs[0].steps
        L += [f"## `{tid}` — {task.title}", "",
              f"Variant `{variant}`, {steps} steps of {task.episode.dt:g} s, "
              f"{len({r['seed'] for r in rows})} seed(s).", ""]
        if not rows:
            L += ["No finished runs.", ""]
            continue
        agg = aggregate(rows)
        L += [markdown_table(agg), "",
              "Mean ± std over seeds of the per-run mean error; max error, min gap: worst seed; "
              "gap < D_safe, fallbacks, coverage: mean over seeds (coverage: fraction of Monte-Carlo "
              "samples inside the certified reach ellipsoid); solve ms: median of per-seed medians, "
              "largest per-seed p95.", ""]
        hits = first_collisions(out / "runs", jobs) if any(a["collisions"] for a in agg) else {}
        L += ["**Reading.** " + " ".join(reading(agg, task, steps, hits)), ""]
        for title, rel in figures.get(f"{tid}/{variant}", []):
            L.append(f"* [{title}]({rel})")
        L.append("")

    L += ["## Shift sweep", ""]
    if not p.sweep:
        L += ["Not run (quick mode without a sweep, or sweep disabled).", ""]
    else:
        L += ["Each value changes one deployment parameter of the `deploy` variant (seed 0). "
              "**The surrogates stay those trained on the `deploy` variant**, so away from the deploy "
              "value the surrogate-based adapters face a model mismatch (that is the point: how does "
              "adaptation degrade when the learned model is wrong?); the MuJoCo environment, and hence "
              "`sim-oracle`, uses the swept value. Cells: mean tracking error; bold: best per row. "
              "All rows in `sweep.csv`.", ""]
        for (tid, param), rows in _group_sweep(sweep_rows).items():
            task = load_task(tid)
            dv = getattr(task.variant(DEFAULT_VARIANT).deployment, param)
            methods = method_order(r["method"] for r in rows)
            values = sorted({r["value"] for r in rows})
            L += [f"### `{tid}`: `{param}` (deploy value {dv:g})", "",
                  "| " + param + " | " + " | ".join(f"`{m}`" for m in methods) + " |",
                  "|---:|" + "---:|" * len(methods)]
            best_at = {}
            for v in values:
                errs = [next((r["tracking_error_mean"] for r in rows if r["value"] == v and r["method"] == m),
                             None) for m in methods]
                b = _best(errs, LOWER)
                cells = [f"**{fmt(e)}**" if i in b else fmt(e) for i, e in enumerate(errs)]
                L.append(f"| {v:g}{' (deploy)' if v == dv else ''} | " + " | ".join(cells) + " |")
                scored = [(e, m) for e, m in zip(errs, methods) if e is not None]
                if scored:
                    best_at[v] = min(scored)[1]
            L.append("")
            if best_at:
                L += ["**Reading.** Best method per value: "
                      + ", ".join(f"{v:g}: `{m}`" for v, m in best_at.items()) + ".", ""]
                for m in methods:
                    pts = sorted((r["value"], r["tracking_error_mean"]) for r in rows if r["method"] == m)
                    if len(pts) > 1:
                        lo, hi = min(pts, key=lambda t: t[1]), max(pts, key=lambda t: t[1])
                        L.append(f"* `{m}`: error {fmt(lo[1])} at {param} = {lo[0]:g} to {fmt(hi[1])} "
                                 f"at {hi[0]:g}.")
                L.append("")
            for title, rel in figures.get(f"sweep {tid}/{param}", []):
                L.append(f"* [{title}]({rel})")
            L.append("")

    L += ["## SDP solve time versus network size", ""]
    if not scaling_result:
        L += ["Not run.", ""]
    elif scaling_result.get("error"):
        L += [f"Not available: {scaling_result['error']}", ""]
    else:
        rows = scaling_result["rows"]
        conf = scaling_result["config"]
        L += [f"`mjadapt.sdp.scaling.scaling_table(repeats={conf['repeats']}, widths={tuple(conf['widths'])}, "
              f"depths={tuple(conf['depths'])}, seed={conf['seed']})`: random ReLU nets [5, width × depth, 4], "
              "measured alone (no other run in parallel) in "
              f"{scaling_result.get('wall_s', float('nan')):.0f} s. ms per call after the first "
              "(first_ms: the call that compiles the program).", "",
              "| method | width | depth | median ms | p95 ms | solver median ms | first ms | ok rate | timed calls |",
              "|:---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in rows:
            L.append(f"| `{r['method']}` | {r['width']} | {r['depth']} | {fmt(r.get('median_ms'))} | "
                     f"{fmt(r.get('p95_ms'))} | {fmt(r.get('solver_median_ms'))} | {fmt(r.get('first_ms'))} | "
                     f"{fmt(r.get('ok_rate'))} | {r.get('n_timed', '—')} |")
        L.append("")
        facts = []
        for m in dict.fromkeys(r["method"] for r in rows):
            rs = [r for r in rows if r["method"] == m]
            small, large = min(rs, key=lambda r: r["hidden"]), max(rs, key=lambda r: r["hidden"])
            if small is not large:
                facts.append(f"`{m}` {fmt(small['median_ms'])} ms at {small['width']}×{small['depth']} → "
                             f"{fmt(large['median_ms'])} ms at {large['width']}×{large['depth']}")
        if facts:
            L += ["**Reading.** Median solve time from the smallest to the largest net: " + "; ".join(facts) + ".", ""]
        for title, rel in figures.get("scaling", []):
            L.append(f"* [{title}]({rel})")
        L.append("")
    return "\n".join(L).rstrip() + "\n"


__all__ = ["bench", "plan", "Job", "run_job", "is_finished", "config_key", "write_trajectories",
           "read_trajectories", "load_rows", "aggregate", "first_collisions", "markdown_table", "reading", "fmt",
           "write_report", "QUICK_STEPS", "SWEEP_METHODS"]
