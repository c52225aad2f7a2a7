"""Where the bench's work runs: this process, a local process pool, or a Ray cluster.

A backend has one method, ``map(fn, items, shared) -> iterator of (item, result)`` in
completion order, where ``fn`` is one of :mod:`mjadapt.bench.work`'s functions. A result
is always a dict; a call that raised, or a worker that died, yields
``{"ok": False, "error": ...}``. ``shares_files`` says whether workers see this
machine's cache and output folder; when they do not, ``shared`` holds the cache files
(relative path -> bytes) the items may read (each item lists its own in
``item["needs"]``), sent once per file.
"""

from __future__ import annotations

import concurrent.futures as cf
import importlib.util
import multiprocessing
import os
import warnings
from typing import Any, Callable, Iterable, Iterator

import torch

from mjadapt.bench import work
from mjadapt.paths import ROOT
from mjadapt.schema import TaskError
from mjadapt.threads import count, pinned

BACKENDS = ("local", "ray")


def _failed(err: BaseException) -> dict:
    return {"ok": False, "wall_s": 0.0, "error": f"{err.__class__.__name__}: {err}"}


class LocalBackend:
    """``workers`` spawned processes (one thread each, dying with this process), or with
    ``workers=1`` everything in this process."""

    name = "local"
    shares_files = True

    def __init__(self, workers: int, quiet: bool = True):
        self.workers = max(1, int(workers))
        self.quiet = quiet
        self._pool: cf.ProcessPoolExecutor | None = None

    def map(self, fn: Callable, items: Iterable, shared: dict | None = None) -> Iterator[tuple[Any, dict]]:
        items = list(items)
        if self.workers == 1:
            yield from self._inline(fn, items)
            return
        if self._pool is None:
            for var in work.THREAD_VARS:  # spawned workers inherit them before numpy loads
                os.environ.setdefault(var, "1")
            self._pool = cf.ProcessPoolExecutor(self.workers, multiprocessing.get_context("spawn"),
                                                initializer=work.init_worker, initargs=(self.quiet,))
        futures = {self._pool.submit(fn, item): item for item in items}
        try:
            for f in cf.as_completed(futures):
                try:
                    yield futures[f], f.result()
                except Exception as err:  # noqa: BLE001 - e.g. a worker died
                    yield futures[f], _failed(err)
        except BaseException:
            self.close(kill=True)   # Ctrl-C: unfinished runs have no bench_config.json
            raise

    def _inline(self, fn, items) -> Iterator[tuple[Any, dict]]:
        with pinned():
            for item in items:
                with warnings.catch_warnings():
                    if self.quiet:
                        warnings.simplefilter("ignore")
                    try:
                        result = fn(item)
                    except Exception as err:  # noqa: BLE001
                        result = _failed(err)
                yield item, result

    def close(self, kill: bool = False) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        procs = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=not kill, cancel_futures=kill)
        if kill:
            for proc in procs:
                if proc.is_alive():
                    proc.terminate()


def _ray_call(fn: Callable, item: Any, names: list[str], *files: bytes) -> dict:
    """A unit of work inside a Ray worker: one thread, the driver's cache files installed."""
    torch.set_num_threads(count())
    warnings.simplefilter("ignore")
    return fn(item, dict(zip(names, files)))


class RayBackend:
    """Each item as a Ray task (one CPU) on the cluster at ``address``, or on a local Ray
    instance of ``workers`` CPUs. Workers need not share files with this machine: cache
    files go through the object store and run folders come back as bytes."""

    name = "ray"
    shares_files = False

    def __init__(self, address: str | None = None, workers: int | None = None, quiet: bool = True):
        try:
            import ray  # optional (pip install -e '.[ray]'): only this backend needs it
        except ImportError:
            raise TaskError("--backend ray needs Ray: pip install -e '.[ray]'") from None
        self._ray = ray
        self.address = address
        env = {"env_vars": {var: "1" for var in work.THREAD_VARS} | {"MUJOCO_GL": "disable"}}
        if address:   # a remote cluster runs this checkout's code and task files
            env.update(working_dir=str(ROOT), excludes=[".git", ".cache", "results", "runs", "*.rrd"])
        self._started = not ray.is_initialized()
        if self._started:
            kwargs = dict(address=address, runtime_env=env, log_to_driver=not quiet)
            if not address:
                kwargs.update(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False)
            try:
                ray.init(**kwargs)
            except ConnectionError as err:
                raise TaskError(f"--address {address}: cannot connect to a Ray cluster ({err})") from None
        self.workers = int(ray.cluster_resources().get("CPU", 1))
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)

    def map(self, fn: Callable, items: Iterable, shared: dict | None = None) -> Iterator[tuple[Any, dict]]:
        """At most one task per CPU in flight, submitted in the items' order: Ray does not
        promise FIFO, and a queue behind a leased worker would wait for its long job."""
        ray = self._ray
        shared = shared or {}
        refs = {name: ray.put(data) for name, data in shared.items()}
        queue, pending = list(items), {}

        def submit(item) -> None:
            wanted = item.get("needs", list(shared)) if isinstance(item, dict) else list(shared)
            names = [n for n in wanted if n in refs]
            pending[self._remote.remote(fn, item, names, *(refs[n] for n in names))] = item

        try:
            while queue or pending:
                while queue and len(pending) < self.workers:
                    submit(queue.pop(0))
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    item = pending.pop(ref)
                    try:
                        yield item, ray.get(ref)
                    except Exception as err:  # noqa: BLE001 - a task raised or its worker died
                        yield item, _failed(err)
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise

    def close(self, kill: bool = False) -> None:
        if self._started and self._ray.is_initialized():
            self._ray.shutdown()
        self._started = False


def check(name: str, address: str | None = None) -> None:
    """One-line errors for a backend that cannot work, before anything runs."""
    if name not in BACKENDS:
        raise TaskError(f"--backend {name!r}: unknown (known: {', '.join(BACKENDS)})")
    if name == "local" and address:
        raise TaskError("--address needs --backend ray")
    if name == "ray" and importlib.util.find_spec("ray") is None:
        raise TaskError("--backend ray needs Ray: pip install -e '.[ray]'")


def make_backend(name: str = "local", workers: int = 1, address: str | None = None,
                 quiet: bool = True):
    check(name, address)
    if name == "ray":
        return RayBackend(address, workers, quiet)
    return LocalBackend(workers, quiet)
