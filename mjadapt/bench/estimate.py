"""How long a bench will take, before it runs (``mjadapt bench --estimate``).

A bench is many (task, variant, seed) runs, each stepping every method of its roster
``steps`` times. A method's cost per step depends on the task far more than on the seed,
so the model is: per-step seconds of (task, method) measured in a finished bench folder
(the median over its rows of ``wall_s / steps`` in summary.csv, maps.csv and sweep.csv),
falling back to the same method on another task scaled by the tasks' ratio, then to the
rough per-optimiser table the scheduler orders unseen jobs by; plus a fixed set-up per run
and the workers' start.
The runs are then scheduled as the bench schedules them (longest first onto ``jobs``
workers), which gives the wall time. The scaling table is left out (its own ``wall_s``
in scaling.json when the configuration matches).
"""

from __future__ import annotations

import csv
import heapq
import json
import statistics
from dataclasses import dataclass, field
from pathlib import Path

from mjadapt.bench.jobs import Job, Plan, method_cost_ms

#: The CSVs of a bench folder whose rows carry a method's ``wall_s`` over ``steps``.
COST_FILES = ("summary.csv", "maps.csv", "sweep.csv")
#: Set-up seconds per run (tau_opt, loading pi* and the surrogates; measured ~3-5 s).
RUN_SETUP_S = 4.0
#: Seconds a worker takes to start (importing torch, MuJoCo, the solvers: 10-20 s measured).
WORKER_START_S = 15.0


@dataclass
class StepCosts:
    """Seconds per step of (task, method), measured; ``source`` names the folder."""

    per_step: dict[tuple[str, str], float] = field(default_factory=dict)
    source: str | None = None

    @classmethod
    def from_folder(cls, folder: Path) -> "StepCosts":
        samples: dict[tuple[str, str], list[float]] = {}
        for name in COST_FILES:
            path = Path(folder) / name
            if not path.is_file():
                continue
            with path.open(newline="") as fh:
                for row in csv.DictReader(fh):
                    try:
                        s = float(row["wall_s"]) / float(row["steps"])
                    except (KeyError, TypeError, ValueError, ZeroDivisionError):
                        continue
                    samples.setdefault((row["task"], row["method"]), []).append(s)
        return cls({k: statistics.median(v) for k, v in samples.items()},
                   str(folder) if samples else None)

    def seconds(self, task: str, method: str) -> tuple[float, str]:
        """(seconds per step, how it was found: measured | other task | default)."""
        if (task, method) in self.per_step:
            return self.per_step[(task, method)], "measured"
        scale = self._task_scale(task)
        others = [v for (t, m), v in self.per_step.items() if m == method]
        if others and scale is not None:
            return statistics.median(others) * scale, "other task"
        return method_cost_ms(method) / 1000.0, "default"

    def _task_scale(self, task: str) -> float | None:
        """How much dearer a step of ``task`` is than the median task (``none``'s step excluded:
        pi* alone is all physics); from the methods both were measured on."""
        mine = {m: v for (t, m), v in self.per_step.items() if t == task}
        ratios = []
        for (t, m), v in self.per_step.items():
            if t != task and m in mine and v > 0:
                ratios.append(mine[m] / v)
        return statistics.median(ratios) if ratios else (1.0 if self.per_step else None)


@dataclass
class Estimate:
    runs: int
    compute_s: float
    wall_s: float
    jobs: int
    by_task: dict[str, tuple[int, float]]       # task: (runs, compute seconds)
    unmeasured: dict[str, str]                  # "task method": how its cost was found

    def text(self) -> str:
        lines = [f"bench estimate: {self.runs} runs, {duration(self.compute_s)} of compute, "
                 f"about {duration(self.wall_s)} wall on {self.jobs} workers (longest first)"]
        for task, (n, s) in sorted(self.by_task.items(), key=lambda kv: -kv[1][1]):
            lines.append(f"  {task}: {n} run{'s' if n != 1 else ''}, {duration(s)}")
        if self.unmeasured:
            lines.append(f"  {len(self.unmeasured)} (task, method) costs not measured in the folder "
                         f"(estimated from another task or the default table): "
                         + ", ".join(sorted(self.unmeasured)[:6]) + (" ..." if len(self.unmeasured) > 6 else ""))
        return "\n".join(lines)


def job_seconds(job: Job, costs: StepCosts, unmeasured: dict[str, str] | None = None) -> float:
    total = RUN_SETUP_S
    for m in job.methods:
        s, how = costs.seconds(job.task, m)
        if how != "measured" and unmeasured is not None:
            unmeasured[f"{job.task} {m}"] = how
        total += s * job.steps
    return total


def schedule_wall(durations: list[float], jobs: int) -> float:
    """Wall time of running ``durations`` longest first on ``jobs`` workers (the bench's order)."""
    workers = [0.0] * max(1, int(jobs))
    for d in sorted(durations, reverse=True):
        heapq.heapreplace(workers, workers[0] + d)
    return max(workers)


def estimate(plan: Plan, costs: StepCosts, jobs: int) -> Estimate:
    unmeasured: dict[str, str] = {}
    durations, by_task = [], {}
    for job in plan.jobs:
        d = job_seconds(job, costs, unmeasured)
        durations.append(d)
        n, s = by_task.get(job.task, (0, 0.0))
        by_task[job.task] = (n + 1, s + d)
    wall = schedule_wall(durations, jobs) + (WORKER_START_S if durations else 0.0)
    return Estimate(len(durations), sum(durations), wall, jobs, by_task, unmeasured)


def scaling_seconds(folder: Path, config: dict) -> float | None:
    """The scaling table's measured wall time in ``folder`` if it ran this configuration."""
    try:
        d = json.loads((Path(folder) / "scaling.json").read_text())
    except (OSError, ValueError):
        return None
    same = all(d.get("config", {}).get(k) == (list(v) if isinstance(v, tuple) else v) for k, v in config.items())
    return float(d["wall_s"]) if same and "wall_s" in d else None


def duration(s: float) -> str:
    """A duration the way a person plans with it: seconds, minutes or hours."""
    if s < 90:
        return f"{s:.0f} s"
    return f"{s / 3600:.1f} h" if s >= 5400 else f"{s / 60:.0f} min"
