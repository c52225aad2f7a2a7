"""Declared safety constraints, checked on points and soundly on ellipsoids.

Each constraint has a value g(s) that is > 0 exactly where s violates it, and
``sup(centres, shapes)``, an upper bound of max g over each ellipsoid
E(c, S) = {s : (s - c)' S^-1 (s - c) <= 1}: an ellipsoid with ``sup <= 0`` lies inside
the constraint. Batched over any leading dimensions (a tube is (B, H) ellipsoids).

* :class:`Halfspace`: a . s <= b. ``sup`` is exact: a . c + sqrt(a' S a) - b.
* :class:`RoadBand`: |y - y_r(x)| <= w around the road curve of the car scenarios.
  The vertical offset, not the distance to the curve: the perpendicular distance is
  (y - y_r) cos psi_r <= |y - y_r|, so the vertical band is the conservative one. Over
  an ellipsoid the curve is linearised at the centre's x (slope m = y_r'(c_x)); the
  remainder |y_r(x) - y_r(c_x) - m (x - c_x)| <= K/2 (x - c_x)^2 <= K/2 S_xx with
  K = sup |y_r''| (Taylor), and the linear part's range over the ellipsoid is exact,
  sqrt(u' S u) with u = (-m, 1) on (x, y). So
      max_E |y - y_r(x)| <= |c_y - y_r(c_x)| + sqrt(u' S u) + K/2 S_xx,
  a sound (not exact) bound; it is tight to O(S_xx) and the tests check it on samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from mjadapt.safety.spec import ConstraintSpec, SafetySpec
from mjadapt.scenarios import scenario_module


@dataclass(frozen=True)
class RoadCurve:
    """A road centreline y_r(x) as a scenario declares it (``safety_road(task)``)."""

    x: str                                   # state names of the position
    y: str
    centre: Callable[[np.ndarray], np.ndarray]   # y_r(x)
    slope: Callable[[np.ndarray], np.ndarray]    # y_r'(x)
    curvature_bound: float                   # sup_x |y_r''(x)|


class Halfspace:
    """a . s <= b; g(s) = a . s - b. ``arrest``: a tube checked against it must also end with
    g no longer rising along its centres (world.WorldSets.margins: the braking-distance condition)."""

    def __init__(self, name: str, a: np.ndarray, b: float, hard: bool, arrest: bool = False,
                 clearance: float = 0.0):
        self.name, self.a, self.b, self.hard = name, np.asarray(a, float), float(b), bool(hard)
        self.arrest, self.clearance = bool(arrest), float(clearance)

    @property
    def indices(self) -> tuple[int, ...]:
        """The state indices g reads (its tube is calibrated on their marginal, tubes.fit)."""
        return tuple(int(i) for i in np.flatnonzero(self.a))

    def values(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states, float) @ self.a - self.b

    def sup(self, centres: np.ndarray, shapes: np.ndarray) -> np.ndarray:
        quad = np.einsum("i,...ij,j->...", self.a, shapes, self.a)
        return np.asarray(centres, float) @ self.a + np.sqrt(np.clip(quad, 0.0, None)) - self.b


class RoadBand:
    """|y - y_r(x)| <= w (see the module doc for the sound bound over an ellipsoid)."""

    arrest = False

    def __init__(self, name: str, ix: int, iy: int, road: RoadCurve, half_width: float, hard: bool,
                 clearance: float = 0.0):
        self.name, self.ix, self.iy, self.road = name, int(ix), int(iy), road
        self.w, self.hard, self.clearance = float(half_width), bool(hard), float(clearance)

    @property
    def indices(self) -> tuple[int, ...]:
        """The state indices g reads: the position (x, y)."""
        return tuple(sorted((self.ix, self.iy)))

    def offset(self, states: np.ndarray) -> np.ndarray:
        """y - y_r(x) (vertical offset from the centreline)."""
        s = np.asarray(states, float)
        return s[..., self.iy] - self.road.centre(s[..., self.ix])

    def values(self, states: np.ndarray) -> np.ndarray:
        return np.abs(self.offset(states)) - self.w

    def sup(self, centres: np.ndarray, shapes: np.ndarray) -> np.ndarray:
        c = np.asarray(centres, float)
        ix, iy = self.ix, self.iy
        m = self.road.slope(c[..., ix])
        sxx, sxy, syy = shapes[..., ix, ix], shapes[..., ix, iy], shapes[..., iy, iy]
        linear = np.sqrt(np.clip(m * m * sxx - 2.0 * m * sxy + syy, 0.0, None))
        remainder = 0.5 * self.road.curvature_bound * np.clip(sxx, 0.0, None)
        return np.abs(self.offset(c)) + linear + remainder - self.w


Constraint = Halfspace | RoadBand


def constraint_groups(constraints) -> tuple[tuple[int, ...], ...]:
    """The distinct state-index sets of the hard constraints, in order (one marginal tube each)."""
    out: list[tuple[int, ...]] = []
    for c in constraints:
        if c.hard and c.indices not in out:
            out.append(c.indices)
    return tuple(out)


def build_constraints(task, spec: SafetySpec | None = None) -> list[Constraint]:
    """The runtime constraints of a task's ``[safety]`` table (hard ones first, as declared)."""
    spec = spec if spec is not None else task.safety
    names = list(task.episode.state_names)
    out = [_one(task, c, names) for c in spec.constraints]
    return [c for c in out if c.hard] + [c for c in out if not c.hard]


def _one(task, c: ConstraintSpec, names: list[str]) -> Constraint:
    if c.kind == "halfspace":
        a = np.zeros(len(names))
        for key, value in c.coefficients:
            a[names.index(key)] = value
        return Halfspace(c.name, a, c.bound, c.hard, c.arrest, c.clearance)
    road: RoadCurve = scenario_module(task.scenario).safety_road(task)
    return RoadBand(c.name, names.index(road.x), names.index(road.y), road, c.half_width, c.hard, c.clearance)


def violation_metrics(task, states: np.ndarray) -> dict:
    """Measured on the real states s_1..s_T: steps violating each declared constraint, and the
    time (s) some hard / some soft constraint was violated (null without a [safety] table)."""
    S = np.asarray(states, float)[1:]
    if task.safety is None or S.ndim != 2 or S.shape[1] != len(task.episode.state_names):
        return {"constraint_violation_steps": None, "hard_violation_s": None, "soft_violation_s": None}
    flags = {c.name: (c.values(S) > 0) if len(S) else np.zeros(0, bool) for c in build_constraints(task)}
    spec, dt = task.safety, task.episode.dt

    def time_of(group) -> float:
        if not group or not len(S):
            return 0.0
        return float(np.any([flags[c.name] for c in group], axis=0).sum() * dt)

    return {"constraint_violation_steps": {k: int(v.sum()) for k, v in flags.items()},
            "hard_violation_s": time_of(spec.hard), "soft_violation_s": time_of(spec.soft) if spec.soft else None}
