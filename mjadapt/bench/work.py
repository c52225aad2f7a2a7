"""What a bench worker does: train a shared artifact, run one job, time the SDPs.

Every unit of work is a module-level function ``fn(item, shared) -> dict`` that takes
everything by value and returns everything by value, so the same code runs in this
process, in a local process pool or as a Ray task on another machine. Workers that do
not share this machine's files get the cache files a job reads in ``shared`` (once per
file) and send the run folder's files back (``item["runs_dir"] is None``).

Run folder (``runs/<job.name>/``)::

    metrics.json          written by run.execute (atomically)
    trajectories.npz      tau_opt and every method's states, actions, errors, solve times
    bench_config.json     written LAST: the run's config key + hashes of the two files above
"""

from __future__ import annotations

import ctypes
import hashlib
import io
import os
import shutil
import signal
import subprocess
import tempfile
import threading
import time
import traceback
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

from mjadapt import cache
from mjadapt import policy as policy_mod
from mjadapt import run as run_mod
from mjadapt import surrogates as sur_mod
from mjadapt.bench.jobs import CONFIG_FILE, RUN_FILES, Job, method_order, sha256
from mjadapt.paths import ROOT
from mjadapt.safety import tubes as tubes_mod
from mjadapt.sdp.scaling import scaling_table
from mjadapt.tasks import load_task
from mjadapt.threads import count

#: Thread counts fixed per worker (mjadapt.threads, default one): two workers on two cores,
#: not two times N threads.
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MJADAPT_TORCH_THREADS")


# --------------------------------------------------------------------------- worker set-up

def init_worker(quiet: bool = True) -> None:
    """One thread per worker, and exit when the parent dies (SIGKILL of ``bench`` included)."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    os.environ.setdefault("MUJOCO_GL", "disable")
    torch.set_num_threads(count())  # mjadapt.threads: the one thread setting
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    if quiet:
        warnings.simplefilter("ignore")
    die_with_parent()


def die_with_parent(poll_s: float = 1.0) -> None:
    """Linux: PR_SET_PDEATHSIG (SIGKILL); everywhere: a daemon thread that exits the
    process once its parent process is gone (re-parented to another pid)."""
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_PDEATHSIG = 1
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(poll_s)

    threading.Thread(target=watch, name="mjadapt-parent-watchdog", daemon=True).start()
    if os.getppid() != parent:   # the parent died before the signal was armed
        os._exit(1)


# --------------------------------------------------------------------------- shared artifacts

def artifact_files(task_id: str, surrogate_variants: Iterable, policy: str | None = None) -> list[str]:
    """Cache files (relative to the cache folder) that hold pi*, these surrogates and their tube
    calibrations, where they exist (artifacts shipped inside the package are found by every
    worker anyway). policy: a user's pi* (not cached: its file or module must be there for the worker)."""
    task = load_task(task_id)
    key = _policy_key(task, policy)
    paths = [cache.artifact_path("policy", task.id, "training", key)] if policy is None else []
    for v in surrogate_variants:
        v = sur_mod.resolve_variant(task, _variant(task, v))
        skey = sur_mod.surrogate_key(task, v, policy=key)
        paths.append(cache.artifact_path(sur_mod.KIND, task.id, v.name, skey))
        if task.safety is not None:
            paths.append(cache.artifact_path(tubes_mod.KIND, task.id, v.name, tubes_mod.tube_key(task, skey)))
    return [p.relative_to(cache.CACHE_DIR).as_posix() for p in paths if p.is_file()]


def read_files(rel_paths: Iterable[str]) -> dict[str, bytes]:
    return {rel: (cache.CACHE_DIR / rel).read_bytes() for rel in rel_paths}


def install_files(files: dict[str, bytes] | None) -> None:
    """Put cache files sent by the driver into this worker's cache (unless already there)."""
    for rel, data in (files or {}).items():
        path = cache.CACHE_DIR / rel
        if not (path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data):
            cache.atomic_write_bytes(path, data)


def train(unit: dict, shared=None) -> dict:
    """Train (or load) pi* of ``unit["task"]``, or with ``unit["variants"]`` those surrogates
    and their tube calibrations (pi* must be cached); ``unit["ship"]``: return the cache files
    for the driver."""
    t0 = time.perf_counter()
    install_files(shared)
    task = load_task(unit["task"])
    variants = [_variant(task, v) for v in unit.get("variants", ())]
    pi = policy_mod.load(task, unit.get("policy"), progress=False)
    for v in variants:
        sur = sur_mod.load_or_train(task, v, pi, progress=False)
        if task.safety is not None:
            tubes_mod.load_or_calibrate(task, sur_mod.resolve_variant(task, v), pi, sur)
    out = {"ok": True, "wall_s": time.perf_counter() - t0}
    if unit.get("ship"):
        out["files"] = read_files(artifact_files(task.id, variants, unit.get("policy")))
    return out


def _variant(task, v):
    """A variant name or Variant, or a shift-map point ((param, value), ...) as its own Variant."""
    if isinstance(v, (list, tuple)):
        return task.point_variant(tuple(tuple(p) for p in v))
    return v


def trained(task_id: str, variants: Iterable, policy: str | None = None) -> tuple[bool, list[bool]]:
    """Whether pi* (always, for a user's ``policy``: nothing to train) and each of these
    surrogates (with their tube calibration) are already in a cache."""
    task = load_task(task_id)
    key = _policy_key(task, policy)
    pol = policy is not None or cache.load_any("policy", task.id, "training", key) is not None
    out = []
    for v in variants:
        v = sur_mod.resolve_variant(task, _variant(task, v))
        skey = sur_mod.surrogate_key(task, v, policy=key)
        ok = cache.load_any(sur_mod.KIND, task.id, v.name, skey) is not None
        if ok and task.safety is not None:
            ok = cache.load_any(tubes_mod.KIND, task.id, v.name, tubes_mod.tube_key(task, skey)) is not None
        out.append(ok)
    return pol, out


def _policy_key(task, policy: str | None) -> str:
    """The key of mjadapt's pi* or of a user's policy (what the surrogates are keyed by)."""
    if policy is None:
        return policy_mod.policy_key(task)
    return policy_mod.user_policy_key(task, policy_mod.resolve_source(policy))


# --------------------------------------------------------------------------- one run

def run(item: dict, shared=None) -> dict:
    """Run ``item["job"]`` into ``item["runs_dir"]``, or (None) into a scratch folder whose
    files come back in ``result["files"]``; never raises."""
    job: Job = item["job"]
    try:
        install_files(shared)
    except OSError as err:
        return {"name": job.name, "ok": False, "wall_s": 0.0, "error": f"cache: {err}"}
    if item.get("runs_dir") is not None:
        return run_job(job, Path(item["runs_dir"]), item.get("concurrency", 1))
    with tempfile.TemporaryDirectory(prefix="mjadapt-bench-") as tmp:
        result = run_job(job, Path(tmp), item.get("concurrency", 1))
        folder = Path(tmp) / job.name
        if result["ok"]:
            result["files"] = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    return result


def store_files(folder: Path, files: dict[str, bytes]) -> None:
    """Write a run folder sent back by a remote worker; bench_config.json last."""
    folder = Path(folder)
    if folder.exists():
        shutil.rmtree(folder)
    for name in sorted(files, key=lambda n: n == CONFIG_FILE):
        cache.atomic_write_bytes(folder / name, files[name])


def run_job(job: Job, runs_dir: Path, concurrency: int = 1) -> dict:
    """Run one job into ``runs_dir/<job.name>`` from scratch; bench_config.json goes last.

    concurrency: how many runs shared the machine (recorded: it inflates solve times)."""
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
        tau = policy_mod.load(task, job.policy, progress=False).tau_opt[: job.steps + 1]
        write_trajectories(folder / "trajectories.npz", tau, traces, task.episode.dt,
                           task.episode.state_names)
        wall = time.perf_counter() - t0
        if code_hash() != code_start:
            code_start = None   # the sources changed while the run ran: provenance unknown
        cache.atomic_write_json(folder / CONFIG_FILE, {
            "key": job.key, "config": config, "job": asdict(job), "wall_s": wall,
            "concurrency": concurrency, "cores": os.cpu_count(),
            "finished": time.strftime("%Y-%m-%d %H:%M:%S"), "git": git_revision(),
            "code_sha": code_start, "host": os.uname().nodename,
            "sha256": {name: sha256(folder / name) for name in RUN_FILES}})
        return {"name": job.name, "ok": True, "wall_s": wall}
    except Exception as err:
        tb = traceback.format_exc(limit=6)
        return {"name": job.name, "ok": False, "wall_s": time.perf_counter() - t0,
                "error": f"{err.__class__.__name__}: {err}", "traceback": tb}


def _execute(job: Job, task, folder: Path, on_trace) -> dict:
    """run.execute with the job's deployment params, surrogates and a trace callback."""
    extra = {"surrogate_variant": job.surrogate_variant(task)} if job.retrain else {}
    if job.reference:
        extra["reference_variant"] = job.reference_variant(task)
    _, result = run_mod.execute(task, job.variant, "deployment", list(job.methods), job.seed,
                            job.steps, folder, record=job.record, progress=False,
                            on_trace=on_trace, params=job.params(task), policy=job.policy, **extra)
    return result


def scaling(conf: dict, shared=None) -> dict:
    """The SDP scaling table (mjadapt.sdp.scaling), or the error that stopped it."""
    t0 = time.perf_counter()
    try:
        rows = scaling_table(conf["repeats"], tuple(conf["widths"]), tuple(conf["depths"]), conf["seed"])
    except Exception as err:  # noqa: BLE001 - a failed table must not lose the bench's other results
        return {"error": f"{err.__class__.__name__}: {err}"}
    return {"rows": rows, "wall_s": time.perf_counter() - t0}


# --------------------------------------------------------------------------- trajectories

def write_trajectories(path: Path, tau_opt, traces: Iterable, dt: float, state_names) -> None:
    """tau_opt and each method's arrays, as ``<method>:states`` etc., atomically."""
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
    with np.load(path, allow_pickle=False) as data:
        out = {"tau_opt": data["tau_opt"], "dt": float(data["dt"]),
               "state_names": [str(s) for s in data["state_names"]], "methods": {}}
        for m in method_order(str(s) for s in data["methods"]):
            out["methods"][m] = {k: data[f"{m}:{k}"] for k in ("states", "actions", "errors", "solve_ms")}
            prefix = f"{m}:extra:"
            out["methods"][m]["extras"] = {k[len(prefix):]: data[k] for k in data.files if k.startswith(prefix)}
    return out


# --------------------------------------------------------------------------- provenance

def code_hash() -> str:
    """SHA-256 of the package sources that shape a run (all but bench/ and plots.py):
    recorded per run, so a change of code between runs can be seen."""
    pkg = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(pkg.rglob("*.py")):
        rel = path.relative_to(pkg)
        if rel.parts[0] == "bench" or rel.as_posix() in ("bench.py", "plots.py"):
            continue
        h.update(rel.as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()[:16]


def sdp_source_hash() -> str:
    h = hashlib.sha256()
    for path in sorted((Path(__file__).resolve().parents[1] / "sdp").glob("*.py")):
        h.update(path.name.encode() + path.read_bytes())
    return h.hexdigest()[:16]


def git_revision() -> str | None:
    try:
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10).stdout.strip()
        # the committed results/ are the bench's own output, not the code that makes them
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no",
                                "--", ".", ":(exclude)results"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (rev + ("-dirty" if dirty else "")) or None
    except (OSError, subprocess.SubprocessError):
        return None
