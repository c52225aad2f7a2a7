"""Derivative-free minimisers over the action box, batched over candidates.

``grid_search`` is exhaustive at a stated resolution then refines locally, so
for m <= 2 it is the global minimiser up to that resolution. ``particle_swarm``
is a standard inertia-weight PSO (Kennedy & Eberhart) with a fixed iteration
count and a wall-time cap; the count keeps runs deterministic under a seed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

Objective = Callable[[np.ndarray], np.ndarray]   # (B, m) actions -> (B,) costs


@dataclass
class SearchResult:
    action: np.ndarray
    cost: float
    evaluations: int
    iterations: int = 0
    budget_hit: bool = False


def _finite(cost: np.ndarray) -> np.ndarray:
    """NaN/inf costs rank last, so argmin never picks them over a finite one."""
    cost = np.asarray(cost, dtype=np.float64)
    return np.where(np.isfinite(cost), cost, np.inf)


def _none_finite(m: int, evaluations: int) -> SearchResult:
    """No finite cost anywhere: a NaN action, which the episode loop replaces by pi*'s."""
    return SearchResult(np.full(m, np.nan), float("inf"), evaluations)


def _mesh(low: np.ndarray, high: np.ndarray, points: int) -> np.ndarray:
    axes = [np.linspace(lo, hi, points) for lo, hi in zip(low, high)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(low))


def grid_search(f: Objective, low: np.ndarray, high: np.ndarray, points: int,
                refine_rounds: int = 3, refine_points: int = 11, max_points: int = 60_000) -> SearchResult:
    """Dense grid of ``points`` per dimension (capped at ``max_points`` in all), then zoom in."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    m = len(low)
    per_dim = max(3, min(points, int(max_points ** (1.0 / m))))
    cand = _mesh(low, high, per_dim)
    cost = _finite(f(cand))
    best = int(np.argmin(cost))
    if not np.isfinite(cost[best]):
        return _none_finite(m, len(cand))
    a, c, evals = cand[best], float(cost[best]), len(cand)
    half = (high - low) / (per_dim - 1)
    for _ in range(refine_rounds):
        lo, hi = np.maximum(low, a - half), np.minimum(high, a + half)
        cand = _mesh(lo, hi, refine_points)
        cost = _finite(f(cand))
        evals += len(cand)
        i = int(np.argmin(cost))
        if cost[i] < c:
            a, c = cand[i], float(cost[i])
        half = half * 2 / (refine_points - 1)
    return SearchResult(a.copy(), c, evals)


class _Lattice:
    """One round's grid (the ``_mesh`` of ``grid_search``), evaluated point by point on demand.

    Points are index tuples; ``best`` ranks by (cost, flat C-order index), so among equal
    costs it picks the point ``argmin`` over the whole mesh would pick."""

    def __init__(self, f: Objective, low: np.ndarray, high: np.ndarray, points: int):
        self.f = f
        self.axes = [np.linspace(lo, hi, points) for lo, hi in zip(low, high)]
        self.shape = (points,) * len(low)
        self.cost: dict[int, float] = {}

    def evaluate(self, index: np.ndarray) -> None:
        """Cost of the points ``index`` (k, m) not yet evaluated, in one batch of ``f``."""
        flat = np.unique(np.ravel_multi_index(tuple(np.asarray(index).T), self.shape))
        flat = np.array([i for i in flat if int(i) not in self.cost], dtype=int)
        if not len(flat):
            return
        idx = np.unravel_index(flat, self.shape)
        cand = np.stack([ax[i] for ax, i in zip(self.axes, idx)], -1)
        for i, c in zip(flat, _finite(self.f(cand))):
            self.cost[int(i)] = float(c)

    def best(self) -> int:
        return min(self.cost, key=lambda i: (self.cost[i], i))

    def point(self, flat: int) -> np.ndarray:
        idx = np.unravel_index(flat, self.shape)
        return np.array([ax[i] for ax, i in zip(self.axes, idx)])

    def descend(self) -> int:
        """Walk from the best point so far to a lattice point no neighbour (Chebyshev distance 1,
        all 3^m - 1 of them) improves on; returns its flat index."""
        m = len(self.shape)
        steps = np.stack(np.meshgrid(*[[-1, 0, 1]] * m, indexing="ij"), -1).reshape(-1, m)
        b = self.best()
        while True:
            near = np.array(np.unravel_index(b, self.shape)) + steps
            self.evaluate(near[np.all((near >= 0) & (near < self.shape[0]), axis=1)])
            nb = self.best()
            if nb == b:
                return b
            b = nb


def _sublattice(points: int, stride: int, m: int) -> np.ndarray:
    """Every ``stride``-th index per dimension and the last one, (k, m)."""
    axis = np.unique(np.r_[np.arange(0, points, stride), points - 1])
    return np.stack(np.meshgrid(*[axis] * m, indexing="ij"), -1).reshape(-1, m)


def lattice_search(f: Objective, low: np.ndarray, high: np.ndarray, points: int,
                   refine_rounds: int = 3, refine_points: int = 11, max_points: int = 60_000,
                   stride: int = 4) -> SearchResult:
    """``grid_search``'s rounds (the same meshes, the same zoom) with far fewer evaluations.

    Each round's mesh argmin is found by descent instead of exhaustively: the first round
    evaluates every ``stride``-th point per dimension, the refinements start at the mesh
    point nearest the previous best, and both walk to a point no lattice neighbour improves on.
    When each round's cost is unimodal on its mesh (the oracle's smooth physical costs:
    checked step by step against ``grid_search`` by ``python -m mjadapt.profile --oracle-search``)
    that is the mesh's argmin, so the action, its cost and the chosen point among ties are
    ``grid_search``'s bit for bit; a cheap objective should call ``grid_search`` itself.
    """
    low, high = np.asarray(low, float), np.asarray(high, float)
    m = len(low)
    per_dim = max(3, min(points, int(max_points ** (1.0 / m))))
    lat = _Lattice(f, low, high, per_dim)
    lat.evaluate(_sublattice(per_dim, max(1, stride), m))
    if not np.isfinite(lat.cost[lat.best()]):     # nothing to descend from: the whole mesh
        lat.evaluate(_sublattice(per_dim, 1, m))
    if not np.isfinite(lat.cost[lat.best()]):
        return _none_finite(m, len(lat.cost))
    b = lat.descend()
    a, c, evals = lat.point(b), lat.cost[b], len(lat.cost)
    half = (high - low) / (per_dim - 1)
    for _ in range(refine_rounds):
        lo, hi = np.maximum(low, a - half), np.minimum(high, a + half)
        lat = _Lattice(f, lo, hi, refine_points)
        lat.evaluate(np.array([[int(np.argmin(np.abs(ax - x))) for ax, x in zip(lat.axes, a)]]))
        b = lat.descend()
        evals += len(lat.cost)
        if lat.cost[b] < c:
            a, c = lat.point(b), lat.cost[b]
        half = half * 2 / (refine_points - 1)
    return SearchResult(a.copy(), c, evals)


def particle_swarm(f: Objective, low: np.ndarray, high: np.ndarray, rng: np.random.Generator,
                   particles: int = 24, iterations: int = 30, budget_s: float | None = None,
                   seed_points: np.ndarray | None = None, inertia: float = 0.7,
                   cognitive: float = 1.5, social: float = 1.5) -> SearchResult:
    """Inertia-weight PSO in the box; ``seed_points`` (e.g. pi*'s action) join the swarm."""
    low, high = np.asarray(low, float), np.asarray(high, float)
    start = time.perf_counter()
    x = rng.uniform(low, high, size=(particles, len(low)))
    if seed_points is not None:
        seeds = np.atleast_2d(seed_points)[:particles]
        x[: len(seeds)] = np.clip(seeds, low, high)
    v = rng.uniform(-(high - low), high - low, size=x.shape) * 0.1
    cost = _finite(f(x))
    pbest, pcost = x.copy(), cost.copy()
    g = int(np.argmin(pcost))
    evals, it, hit = particles, 0, False
    for it in range(1, iterations + 1):
        if budget_s is not None and time.perf_counter() - start > budget_s:
            hit, it = True, it - 1
            break
        r1, r2 = rng.random(x.shape), rng.random(x.shape)
        v = inertia * v + cognitive * r1 * (pbest - x) + social * r2 * (pbest[g] - x)
        x = np.clip(x + v, low, high)
        cost = _finite(f(x))
        evals += particles
        better = cost < pcost
        pbest[better], pcost[better] = x[better], cost[better]
        g = int(np.argmin(pcost))
    if not np.isfinite(pcost[g]):
        return SearchResult(np.full(len(low), np.nan), float("inf"), evals, it, hit)
    return SearchResult(pbest[g].copy(), float(pcost[g]), evals, it, hit)
