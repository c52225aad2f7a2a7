"""The Ray backend gives the local backend's answers, and the two resume each other's runs.

A local Ray instance of two CPUs runs a tiny bench (linear-car, two deterministic
methods, two seeds, a few steps); its summary.csv must equal the in-process bench's,
timing columns aside. Skipped when Ray is not installed (``pip install -e '.[ray]'``).
"""

from __future__ import annotations

import csv
import json
import re

import pytest

ray = pytest.importorskip("ray")

from mjadapt.bench import bench  # noqa: E402

TINY = dict(tasks=["linear-car"], methods=["none", "grid"], seeds=2, steps=5, sweep=False, maps=False,
            scaling=False, progress=False, variants=["deploy"])
TIMING = re.compile(r"(^|_)ms(_|$)|(^|_)wall_s$")


def _rows(out):
    with open(out / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    return sorted(({k: v for k, v in r.items() if not TIMING.search(k)} for r in rows),
                  key=lambda r: (r["seed"], r["method"]))


def _status(out):
    return json.loads((out / "bench_status.json").read_text())


@pytest.mark.slow
def test_ray_backend_matches_local_and_resumes_across_backends(tmp_path, monkeypatch):
    from mjadapt.bench import report

    monkeypatch.setattr(report, "_make_plots", lambda *a: ({}, []))   # figures are not compared here
    local, remote = tmp_path / "local", tmp_path / "ray"
    bench(out=local, jobs=1, **TINY)
    bench(out=remote, jobs=2, backend="ray", **TINY)   # a local Ray instance, num_cpus=2
    assert not ray.is_initialized()                    # the bench shuts down what it started
    status = _status(remote)
    assert status["backend"] == "ray" and status["failures"] == {} and status["runs_executed"] == 2
    rows = _rows(remote)
    assert len(rows) == 4 and rows == _rows(local)
    assert {r["tracking_error_mean"] for r in rows} and all(float(r["tracking_error_mean"]) > 0 for r in rows)
    assert "Ray backend, local Ray instance" in (remote / "README.md").read_text()

    # run folders written by Ray workers are finished runs for the local backend
    bench(out=remote, jobs=1, **TINY)
    assert _status(remote)["runs_executed"] == 0 and _status(remote)["runs_reused"] == 2
