"""Interval estimates over seeds, as the field reports them (rliable's practice).

A handful of seeds makes a single mean a poor summary: every table cell is a point
estimate with a 95 % percentile-bootstrap confidence interval over the seeds, the
interquartile mean (IQM) beside the mean where a metric is skewed, and each method's
probability of improving on pi* (Agarwal et al., NeurIPS 2021, "Deep RL at the edge of the
statistical precipice"). Two methods whose intervals overlap are a tie: a table never
orders them.

Everything is deterministic: the bootstrap draws from a fixed seed. Runs of one task
are the strata; a figure that pools tasks (the mean ratio to pi* over tasks) resamples
seeds within each task (stratified bootstrap), never across tasks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy import stats

BOOTSTRAP_REPS = 2000
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 20211206     # the rliable paper's NeurIPS date: any fixed seed would do


@dataclass(frozen=True)
class Interval:
    """A point estimate and its bootstrap confidence interval (None bounds: one sample)."""

    point: float
    low: float | None
    high: float | None
    n: int

    def overlaps(self, other: "Interval") -> bool:
        if None in (self.low, self.high, other.low, other.high):
            return True
        return not (self.high < other.low or other.high < self.low)


def iqm(values) -> float:
    """Interquartile mean: the mean of the middle 50 % (robust to one bad seed, unlike the
    mean; more efficient than the median): scipy's trim_mean cutting 25 % at each end, as
    rliable computes it."""
    return float(stats.trim_mean(np.asarray(values, float), 0.25))


def _rng(salt: int = 0) -> np.random.Generator:
    return np.random.default_rng([BOOTSTRAP_SEED, salt])


def interval(values: Sequence[float], statistic: Callable = np.mean, reps: int = BOOTSTRAP_REPS,
             salt: int = 0) -> Interval | None:
    """``statistic`` of the finite ``values`` (one per seed) with its percentile-bootstrap
    interval; None without a finite value."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if not len(x):
        return None
    point = float(statistic(x))
    if len(x) == 1:
        return Interval(point, None, None, 1)
    idx = _rng(salt).integers(0, len(x), size=(reps, len(x)))
    try:   # numpy reductions (mean, median, min, max, trim_mean) in one call over the resamples
        boot = np.asarray(statistic(x[idx], axis=1), float)
    except TypeError:
        boot = np.array([statistic(x[i]) for i in idx])
    a = (1 - CONFIDENCE) / 2
    return Interval(point, float(np.quantile(boot, a)), float(np.quantile(boot, 1 - a)), len(x))


def ratio_interval(values: Sequence[float], reference: Sequence[float], reps: int = BOOTSTRAP_REPS,
                   salt: int = 0) -> Interval | None:
    """mean(values) / mean(reference) over PAIRED seeds (the same seed's runs share tau_opt
    and noise), with a paired bootstrap: seeds are resampled jointly."""
    pairs = [(v, r) for v, r in zip(values, reference)
             if v is not None and r is not None and np.isfinite(v) and np.isfinite(r)]
    if not pairs:
        return None
    x, y = (np.asarray(c, float) for c in zip(*pairs))
    if y.mean() == 0:
        return None
    point = float(x.mean() / y.mean())
    if len(x) == 1:
        return Interval(point, None, None, 1)
    idx = _rng(salt).integers(0, len(x), size=(reps, len(x)))
    den = y[idx].mean(1)
    boot = x[idx].mean(1) / np.where(den == 0, np.nan, den)
    boot = boot[np.isfinite(boot)]
    a = (1 - CONFIDENCE) / 2
    return Interval(point, float(np.quantile(boot, a)), float(np.quantile(boot, 1 - a)), len(x))


def probability_of_improvement(values: Sequence[float], reference: Sequence[float],
                               lower_is_better: bool = True) -> float | None:
    """P(a run of the method beats a run of the reference), over all pairs of runs, ties
    counting half (the Mann-Whitney statistic normalised, as rliable defines it)."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    y = np.asarray([v for v in reference if v is not None and np.isfinite(v)], float)
    if not len(x) or not len(y):
        return None
    d = x[:, None] - y[None, :]
    better = (d < 0) if lower_is_better else (d > 0)
    return float(better.mean() + 0.5 * (d == 0).mean())


def paired_improvement(values: dict, reference: dict, lower_is_better: bool = True) -> float | None:
    """P(the method's run beats the reference's run of the SAME seed): the fraction of the
    seeds both finished (``{seed: value}``) where the method is better, ties counting half.
    Pairing by seed compares runs that share tau_opt and the noise, so a method is not
    credited for a lucky seed of its own."""
    seeds = [s for s in values if s in reference and values[s] is not None and reference[s] is not None
             and np.isfinite(values[s]) and np.isfinite(reference[s])]
    if not seeds:
        return None
    d = np.array([values[s] - reference[s] for s in seeds], float)
    better = (d < 0) if lower_is_better else (d > 0)
    return float(better.mean() + 0.5 * (d == 0).mean())


def stratified_ratio(per_task: dict[str, tuple[Sequence[float], Sequence[float]]],
                     reps: int = BOOTSTRAP_REPS, salt: int = 0) -> Interval | None:
    """The mean over tasks of each task's paired ratio mean(values)/mean(reference), with a
    stratified bootstrap (seeds resampled within each task, tasks kept)."""
    strata = []
    for values, reference in per_task.values():
        pairs = [(v, r) for v, r in zip(values, reference)
                 if v is not None and r is not None and np.isfinite(v) and np.isfinite(r)]
        if pairs:
            strata.append(tuple(np.asarray(c, float) for c in zip(*pairs)))
    if not strata:
        return None
    point = float(np.mean([x.mean() / y.mean() for x, y in strata]))
    if all(len(x) == 1 for x, _ in strata):
        return Interval(point, None, None, len(strata))
    rng = _rng(salt)
    boot = np.zeros(reps)
    for x, y in strata:
        idx = rng.integers(0, len(x), size=(reps, len(x)))
        boot += x[idx].mean(1) / y[idx].mean(1)
    boot /= len(strata)
    a = (1 - CONFIDENCE) / 2
    return Interval(point, float(np.quantile(boot, a)), float(np.quantile(boot, 1 - a)),
                    sum(len(x) for x, _ in strata))


def tie_groups(intervals: dict[str, Interval | None], lower_is_better: bool = True) -> list[list[str]]:
    """Methods ordered by their point estimate, grouped where the ordering is not supported:
    a method joins the previous group while its interval overlaps that group's leader's."""
    known = sorted(((m, iv) for m, iv in intervals.items() if iv is not None),
                   key=lambda kv: kv[1].point if lower_is_better else -kv[1].point)
    groups: list[list[str]] = []
    leader: Interval | None = None
    for m, iv in known:
        if leader is not None and iv.overlaps(leader):
            groups[-1].append(m)
        else:
            groups.append([m])
            leader = iv
    return groups


def cell(iv: Interval | None, digits: int = 3) -> str:
    """``mean [low, high]`` for a table cell (— without data; no interval for one seed)."""
    if iv is None:
        return "—"
    f = lambda v: f"{v:.{digits}g}"
    if iv.low is None:
        return f(iv.point)
    return f"{f(iv.point)} [{f(iv.low)}, {f(iv.high)}]"
