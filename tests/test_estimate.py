"""`mjadapt bench --estimate`: the size model predicts from measured per-step costs and runs nothing."""

from __future__ import annotations

import csv
import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mjadapt.bench.estimate import RUN_SETUP_S, WORKER_START_S, StepCosts, estimate, schedule_wall
from mjadapt.bench.jobs import Job, Plan


def _summary(folder, rows):
    with (folder / "summary.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["task", "method", "steps", "wall_s"])
        w.writeheader()
        w.writerows(rows)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 1e4), min_size=1, max_size=30), st.integers(1, 8))
def test_longest_first_wall_is_between_the_lower_bounds_and_graham_bound(durations, jobs):
    wall = schedule_wall(durations, jobs)
    lower = max(max(durations), sum(durations) / jobs)
    assert lower - 1e-6 <= wall <= sum(durations) / jobs + max(durations) + 1e-6
    assert schedule_wall(durations, 1) == pytest.approx(sum(durations))


def test_costs_are_the_median_per_step_and_fall_back_by_task_ratio(tmp_path):
    _summary(tmp_path, [
        dict(task="car", method="grid", steps=100, wall_s=1.0),     # 0.01 s/step
        dict(task="car", method="grid", steps=100, wall_s=3.0),     # 0.03
        dict(task="car", method="grid", steps=100, wall_s=2.0),     # 0.02: the median
        dict(task="car", method="cem", steps=10, wall_s=1.0),       # 0.1
        dict(task="cruise", method="grid", steps=100, wall_s=20.0), # cruise 10x the car
        dict(task="cruise", method="bad", steps=0, wall_s=1.0),     # unusable rows are skipped
    ])
    c = StepCosts.from_folder(tmp_path)
    assert c.seconds("car", "grid") == (pytest.approx(0.02), "measured")
    s, how = c.seconds("cruise", "cem")                # cem never ran on cruise: car's x 10
    assert how == "other task" and s == pytest.approx(1.0)
    assert ("cruise", "bad") not in c.per_step

    jobs = [Job("car", "deploy", seed, 50, ("grid", "cem")) for seed in range(3)]
    e = estimate(Plan(main=jobs, sweep=[], methods=["grid", "cem"], skipped_methods={}), c, jobs=2)
    one = RUN_SETUP_S + 50 * (0.02 + 0.1)
    assert e.runs == 3 and e.compute_s == pytest.approx(3 * one)
    assert e.wall_s == pytest.approx(2 * one + WORKER_START_S)   # three equal runs on two workers
    assert not e.unmeasured


@pytest.mark.slow
def test_the_cli_estimate_prints_the_plan_and_writes_nothing(tmp_path):
    _summary(tmp_path, [dict(task="linear-car", method="none", steps=60, wall_s=0.6)])
    before = set(tmp_path.iterdir())
    out = subprocess.run([sys.executable, "-m", "mjadapt.cli", "bench", "--quick", "--tasks", "linear-car",
                          "--estimate", str(tmp_path)], capture_output=True, text=True, cwd=tmp_path,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert "bench estimate:" in out.stdout and "linear-car:" in out.stdout
    assert f"costs per step from {tmp_path}" in out.stdout
    assert set(tmp_path.iterdir()) == before           # no bench folder, no runs
